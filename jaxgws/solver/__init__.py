"""The exact Ferrari–Canny solver: seeds, smoothed descent, active-set polish, one batched program."""

from jaxgws.solver.program import (
    QualityResult,
    SolverOptions,
    compile_for,
    ferrari_canny,
    quality,
    solve_direction,
)

__all__ = [
    "QualityResult",
    "SolverOptions",
    "compile_for",
    "ferrari_canny",
    "quality",
    "solve_direction",
]
