"""The "sampled" baseline: random feasible hand poses, fingers closed onto the surface, ranked by Q.

Random open hands around the object (the same placement as :func:`jaxgws.hands.synthesize`) close
their fingers with the synthesis loop run on the distance and penetration terms only (no quality
term), then every pose is re-scored with the exact Q and the batch is returned best first: the
feasible poses (penetration at most ``max_penetration_m``) by Q, then the others by penetration.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxgws.hands.kinematics import HandPose
from jaxgws.hands.loop import HandSynthesisOptions, HandSynthesisResult, synthesize
from jaxgws.hands.model import Hand


def _take(res: HandSynthesisResult, order: np.ndarray) -> HandSynthesisResult:
    poses = HandPose(*(np.asarray(x)[order] for x in res.poses))
    fields = {
        k: np.asarray(getattr(res, k))[order] for k in res._fields if k not in ("poses", "wall_s")
    }
    return res._replace(poses=poses, **fields)


def sample_poses(
    hand: Hand,
    mesh: Any,
    count: int,
    seed: int = 0,
    options: HandSynthesisOptions | None = None,
    max_penetration_m: float = 0.002,
) -> HandSynthesisResult:
    """``count`` random poses of ``hand`` on ``mesh``, fingers closed, feasible ones first by Q."""
    opts = HandSynthesisOptions(steps=60) if options is None else options
    res = synthesize(
        hand, mesh, batch=count, energy="frictionless", seed=seed, options=opts._replace(w_q=0.0)
    )
    feasible = res.penetration_m <= max_penetration_m
    key = np.where(feasible, res.q, -1.0 - res.penetration_m)
    return _take(res, np.argsort(-key, kind="stable"))
