"""Grasp synthesis with a real hand: MJCF models, MJX kinematics, exact Q in the loop.

::

    hand = jaxgws.hands.load("allegro")                  # or "parallel-jaw", or any MJCF path
    mesh = jaxgws.load_mesh("006_mustard_bottle")
    res = jaxgws.hands.synthesize(hand, mesh, batch=256)  # poses, contacts, exact q, penetration
    base = jaxgws.hands.sample_poses(hand, mesh, 256, seed=0)

Needs the ``hands`` extra (``pip install 'jaxgws[hands]'``: mujoco, mujoco-mjx, coacd).
"""

from jaxgws.hands.baselines import sample_poses
from jaxgws.hands.kinematics import HandPose, geom_frames, quat_to_mat
from jaxgws.hands.loop import HandSynthesisOptions, HandSynthesisResult, synthesize
from jaxgws.hands.model import Hand, load

__all__ = [
    "Hand",
    "HandPose",
    "HandSynthesisOptions",
    "HandSynthesisResult",
    "geom_frames",
    "load",
    "quat_to_mat",
    "sample_poses",
    "synthesize",
]
