"""Grasp synthesis with a real hand: MJCF models, MJX kinematics, exact Q in the loop.

::

    hand = jaxgws.hands.load("allegro")                  # or "parallel-jaw", or any MJCF path
    mesh = jaxgws.load_mesh("006_mustard_bottle")
    res = jaxgws.hands.synthesize(hand, mesh, batch=256)  # poses, contacts, exact q, penetration
    base = jaxgws.hands.sample_poses(hand, mesh, 256, seed=0)

Needs the ``hands`` extra (``pip install 'jaxgws[hands]'``: mujoco, mujoco-mjx, coacd). Names load
on first use, so importing the package (e.g. to build the CLI parser) stays cheap.
"""

import importlib

_NAMES = {
    "Hand": "model",
    "load": "model",
    "HandPose": "kinematics",
    "forward": "kinematics",
    "geom_frames": "kinematics",
    "quat_to_mat": "kinematics",
    "Energy": "energy",
    "EXACT_Q": "energy",
    "FRICTIONLESS": "energy",
    "HandSynthesisOptions": "loop",
    "HandSynthesisResult": "loop",
    "synthesize": "loop",
    "sample_poses": "baselines",
}


def __getattr__(name: str):
    if name in _NAMES:
        return getattr(importlib.import_module(f"jaxgws.hands.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'jaxgws.hands' has no attribute {name!r}")


__all__ = sorted(_NAMES)
