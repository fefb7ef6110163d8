"""XLA compile options for the solver's programs on CPU.

The exact solver runs thousands of tiny vmapped kernels (6-vectors, 6x6 and 19x19 systems). XLA's
CPU defaults are tuned for large arrays and cost the solver a factor of three in its descent:

* ``xla_cpu_multi_thread_eigen=False``: every batched small ``dot`` otherwise goes through Eigen on
  the intra-op thread pool, and the pool's wake-ups and packing cost far more than the products.
* ``xla_cpu_experimental_ynn_fusion_type=""``: keeps elementwise fusions in XLA's own emitters
  instead of YNNPACK calls, which pay a per-call overhead on arrays this small.
* ``xla_cpu_use_fusion_emitters=False``: the older loop emitters compile the solver's programs
  faster, at the same speed.

(Figures: ``benchmarks/results/design_measurements.md``.) The options are passed per program
(``jax.jit(compiler_options=...)``), so the rest of a user's process keeps XLA's defaults. Option names change between jaxlib
releases; each one is tried once on a trivial program and dropped if this jaxlib rejects it.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import numpy as np

_CPU_OPTIONS: tuple[tuple[str, Any], ...] = (
    ("xla_cpu_multi_thread_eigen", False),
    ("xla_cpu_experimental_ynn_fusion_type", ""),
    ("xla_cpu_use_fusion_emitters", False),
)


def _accepted(name: str, value: Any) -> bool:
    """Whether this jaxlib compiles a trivial CPU program with ``name=value``."""
    try:
        device = jax.devices("cpu")[0]
        x = jax.device_put(np.zeros(2), device)
        jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(x).compile()
    except Exception:  # unknown option names raise various XLA errors
        return False
    return True


@functools.cache
def _cpu_accepted() -> tuple[tuple[str, Any], ...]:
    return tuple((name, value) for name, value in _CPU_OPTIONS if _accepted(name, value))


def cpu_options() -> dict[str, Any]:
    """The solver's CPU compile options that this jaxlib accepts, as ``jax.jit`` takes them.

    Pass them to your own ``jax.jit`` around the solver on CPU: inside a caller's ``jit`` the
    solver's programs are inlined, and the caller's options apply.
    """
    return dict(_cpu_accepted())


def options_for(platform: str) -> dict[str, Any] | None:
    """Compile options for the solver's programs on ``platform`` (``"cpu"``, ``"gpu"``, ...)."""
    return cpu_options() if platform == "cpu" else None
