"""The exact Ferrari–Canny solver: seeds, smoothed descent, active-set polish, one batched program."""

from jaxgws.solver.api import compile_for, ferrari_canny, quality
from jaxgws.solver.options import QualityResult, SolverOptions
from jaxgws.solver.per_grasp import solve_direction

__all__ = [
    "QualityResult",
    "SolverOptions",
    "compile_for",
    "ferrari_canny",
    "quality",
    "solve_direction",
]
