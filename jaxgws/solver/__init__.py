"""The exact Ferrari–Canny solver: seeds, smoothed descent, active-set polish, one batched program.

Norms and contact models are values (:mod:`jaxgws.solver.norms`): ``norm="l1"`` and
``norm=L1()`` are the same call.
"""

from jaxgws.solver.api import compile_for, ferrari_canny, quality
from jaxgws.solver.norms import L1, HardFinger, LInf, SoftFinger
from jaxgws.solver.options import QualityResult, SolverOptions
from jaxgws.solver.per_grasp import solve_direction

__all__ = [
    "L1",
    "HardFinger",
    "LInf",
    "QualityResult",
    "SoftFinger",
    "SolverOptions",
    "compile_for",
    "ferrari_canny",
    "quality",
    "solve_direction",
]
