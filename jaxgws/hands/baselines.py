"""The "sampled" baseline: random feasible hand poses, fingers closed onto the surface, ranked by Q.

Random open hands around the object (the same placement as :func:`jaxgws.hands.synthesize`) close
their fingers with the synthesis loop run on the distance and penetration terms only (no quality
term), then every pose is re-scored with the exact Q and the batch is returned best first: the
feasible poses (penetration at most ``max_penetration_m``) by Q, then the others by penetration.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from jaxgws.hands.energy import FRICTIONLESS
from jaxgws.hands.loop import HandSynthesisOptions, HandSynthesisResult, synthesize, take
from jaxgws.hands.model import Hand


def sample_poses(
    hand: Hand,
    mesh: Any,
    count: int,
    seed: int = 0,
    options: HandSynthesisOptions | None = None,
    max_penetration_m: float = 0.002,
) -> HandSynthesisResult:
    """``count`` random poses of ``hand`` on ``mesh``, fingers closed, feasible ones first by Q.

    As many candidates per returned pose as the loop's ``options.starts``: ``count`` of
    ``count * starts`` random poses are kept, the best by Q.
    """
    opts = HandSynthesisOptions(steps=60) if options is None else options
    res = synthesize(
        hand,
        mesh,
        batch=count * int(opts.starts),
        energy=FRICTIONLESS,
        seed=seed,
        options=opts._replace(w_q=0.0, starts=1),
    )
    feasible = res.penetration_m <= max_penetration_m
    key = np.where(feasible, res.q, -1.0 - res.penetration_m)
    return take(res, np.argsort(-key, kind="stable")[:count])
