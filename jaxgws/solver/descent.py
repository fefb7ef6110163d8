"""Smoothed Newton descent of the support function on the unit sphere, one start at a time.

The support function ``h(u) = sum_i max(0, c_i . u + ||B_i u||)`` (L-inf; ``max_i`` for L1) is
convex, positively homogeneous and kinked exactly where its minimiser on the sphere lies. The descent
minimises a smooth upper bound of it,

    h_delta(u) = sum_i delta softplus((c_i . u + sqrt(||B_i u||^2 + delta^2)) / delta)

(L1: ``delta logsumexp``), with the width ``delta`` following the current value and shrinking
geometrically (continuation), so that each Newton step sees a function smooth on the scale of the step.

Three details matter on real grasps:

* Preconditioning: torques are about 0.05 of forces on YCB objects (lam = 1), so the descent works in
  ``y`` with ``u = s * y``, ``s = (1, 1, 1, 1/l, 1/l, 1/l)``, ``l`` the rms lever arm.
* The step is a Newton step of the *convex* model: ``h`` is convex, and minimising it on the plane
  tangent to the sphere at ``y`` (``y . d = 0``) is the convex-concave step for ``min h`` subject to
  ``||y|| >= 1``. Its curvature ``P H P`` (``H`` the Hessian of ``h_delta``, ``P`` the tangent
  projection) is positive semidefinite, so a Cholesky-sized 6x6 solve replaces the eigendecomposition
  a saddle-free step would need. ``H`` is rank deficient (flat along the cone generators) and its large
  eigenvalues grow like ``1 / delta``; the added ``floor * h`` keeps flat directions to a step of the
  right size as ``delta -> 0``; it found the best basin more often than a saddle-free step, at
  half the cost.
* The continuation advances one level per step and gives ``backtrack`` levels back after a step
  whose line-search trials all lie clearly above the value. On grasps barely in force closure the
  value falls by orders of magnitude in a few steps and the width with it: a schedule tied to the
  step count left every start stalled at a kink far from the minimiser, its Newton step hundreds
  of times longer than the distance to the minimiser and every line-search trial higher.

(Figures behind these choices: ``benchmarks/results/design_measurements.md``.)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.solver.norms import Norm
from jaxgws.solver.numerics import exp_nonpositive, ldl_solve, safe_norm
from jaxgws.solver.support import matrix_values

_FLAT = 1e-9  # line-search trials within this relative margin above the value count as level
_STEPS = 2.0 ** -np.arange(8)  # NumPy: importing jaxgws must not start a JAX backend


class DescentOptions(NamedTuple):
    """Static options of the smoothed Newton descent.

    Attributes:
      iterations: Newton steps per start.
      width_start: smoothing width at continuation level 0, relative to the current value.
      width_end: the same at level ``iterations - 1``, which a start reaches at its last step if
        no step stalled; the width moves geometrically between the two.
      floor: curvature added in every tangent direction, relative to the current value, at
        level 0; it moves geometrically to ``floor_end`` with the level.
      floor_end: the same at level ``iterations - 1``.
      max_step: largest step on the sphere (radians, in preconditioned coordinates).
      backtrack: continuation levels given back (down to 0) after a stalled step, one whose
        line-search trials all lie clearly above the value; every other step advances one level.
      coarse_steps: first Newton steps run in float32 when the inputs are float64. Their widths
        stay above 1% of the value, above float32's rounding of the terms of ``h`` (about 1e-7
        of a unit normal force) on all but the smallest Q, and on CPU they cost about 0.6 of a
        float64 step. The float64 steps after them resolve the kinks.
      coarse_rounding: the float32 steps keep the width at least this many float32 rounding
        units times the size of the terms of ``h`` (``sum_i |c_i . u| + ||B_i u||``): on grasps
        barely in force closure a width of 1% of the value lies below that rounding, and the
        float32 steps descend on noise into another basin.
    """

    iterations: int = 40
    width_start: float = 0.5
    width_end: float = 1e-6
    floor: float = 3.0
    floor_end: float = 1.0
    max_step: float = 0.5
    backtrack: float = 2.0
    coarse_steps: int = 10
    coarse_rounding: float = 256.0


def _smoothed_from(cu: jax.Array, bu: jax.Array, width: jax.Array, norm: Norm) -> jax.Array:
    """:func:`smoothed_value` from ``c_i . u`` ``(..., n)`` and ``B_i u`` ``(..., n, m)``."""
    return norm.smoothed(cu + jnp.sqrt(jnp.sum(bu * bu, axis=-1) + width**2), width)


def smoothed_value(
    u: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: Norm
) -> jax.Array:
    """Smooth upper bound ``h_delta(u) >= h(u)`` of the support function (``u``: ``(6,)``)."""
    return _smoothed_from(jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1), width, norm)


def exact_value(u: jax.Array, c: jax.Array, B: jax.Array, norm: Norm) -> jax.Array:
    """Exact ``h(u / ||u||)``: the support function at the unit direction of ``u``."""
    return norm.combine(matrix_values(u, c, B)) / jnp.linalg.norm(u)


def _derivatives_from(
    cu: jax.Array, bu: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: Norm
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`smoothed_derivatives` from ``c_i . u`` ``(n,)`` and ``B_i u`` ``(n, m)``."""
    r = jnp.sqrt(jnp.sum(bu * bu, axis=-1) + width**2)
    a = cu + r
    bb = jnp.sum(B * bu[:, :, None], axis=1)  # B_i^T b_i
    g = c + bb / r[:, None]
    value, grad, weight, rows, extra = norm.smoothed_terms(a, width, g)
    m = B.shape[1]
    x = jnp.concatenate(rows + [B.reshape(-1, 6), bb])
    w = jnp.concatenate(extra + [jnp.repeat(weight / r, m), -weight / r**3])
    return value, grad, jnp.sum((x * w[:, None])[:, :, None] * x[:, None, :], axis=0)


def smoothed_derivatives(
    u: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: Norm
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Value, gradient ``(6,)`` and Hessian ``(6, 6)`` of :func:`smoothed_value`, in closed form.

    With ``b_i = B_i u``, ``r_i = sqrt(||b_i||^2 + delta^2)`` and ``g_i = c_i + B_i^T b_i / r_i``:
    ``grad a_i = g_i`` and ``hess a_i = (B_i^T B_i - B_i^T b_i b_i^T B_i / r_i^2) / r_i``. The Hessian
    is a weighted sum of outer products, formed as one ``X^T diag(w) X``; autodiff's Hessian of the
    same graph costs about twice as much.
    """
    cu, bu = jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1)
    return _derivatives_from(cu, bu, c, B, width, norm)


def _trials(y, step, u, cu, bu, c, B, scale, width, norm):
    """Line-search trials ``(T, 6)`` on the sphere and their values ``h_delta(s t) / ||s t||``.

    The trials are ``(y + t d) / ||y + t d||`` for the steps ``t`` of ``_STEPS``. ``c_i . u`` and
    ``B_i u`` are linear in ``u``, so they follow from their values at ``u = s y`` (``cu``, ``bu``)
    and at ``s d``: each trial costs O(n m) instead of O(n m 6).
    """
    steps = _STEPS.astype(y.dtype)
    sd = scale * step
    cd, bd = jnp.sum(c * sd, axis=-1), jnp.sum(B * sd, axis=-1)
    trial = y[None] + steps[:, None] * step[None]
    size = jnp.linalg.norm(trial, axis=1)
    trial = trial / size[:, None]
    t = (steps / size)[:, None]
    cu_t, bu_t = cu / size[:, None] + t * cd, bu / size[:, None, None] + t[:, :, None] * bd
    rho_t = jnp.sqrt(jnp.sum(u * u) + 2.0 * steps * jnp.sum(u * sd) + steps**2 * jnp.sum(sd * sd))
    return trial, _smoothed_from(cu_t, bu_t, width, norm) / (rho_t / size)


def _exp_schedule(x: jax.Array) -> jax.Array:
    """``exp(x)`` of a schedule exponent; ``x <= 0`` unless the options grow the width or floor."""
    if x.dtype == jnp.float64:
        return jnp.where(x <= 0, exp_nonpositive(jnp.minimum(x, 0.0)), jnp.exp(x))
    return jnp.exp(x)


def _newton(
    y: jax.Array,
    level: jax.Array,
    c: jax.Array,
    B: jax.Array,
    scale: jax.Array,
    norm: Norm,
    options: DescentOptions,
    rounding: float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """One Newton step of the continuation at ``level``: the new unit ``y`` and level; the width
    stays at least ``rounding`` times the size of the terms of ``h``."""
    last = max(options.iterations - 1, 1)
    # Per-row powers of the schedule's ratios, as exponentials (XLA's pow is a scalar call).
    log_ratio = math.log(options.width_end / options.width_start) / last
    log_floor_ratio = math.log(options.floor_end / options.floor) / last
    # c_i . u and B_i u at u = s y serve the exact value, the derivatives and the line search.
    u = scale * y
    cu, bu = jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1)
    rho = jnp.sqrt(jnp.sum(u * u))
    exact = norm.combine(cu + safe_norm(bu)) / rho
    # The width applies to c_i . u and B_i u at u = s y, whose length is rho: relative to h(u),
    # not to h(u / rho), or the smoothing would shrink with the torque scale times the object size.
    width = options.width_start * _exp_schedule(level * log_ratio) * exact * rho
    # A zero value means y already certifies Q = 0; keep the width positive for the algebra.
    width = jnp.maximum(width, jnp.finfo(y.dtype).tiny)
    if rounding > 0:
        terms = jnp.sum(jnp.abs(cu)) + jnp.sum(safe_norm(bu))
        width = jnp.maximum(width, rounding * terms)
    # Value and gradient in y of f(y) = h_delta(s y) / ||s y||, and the curvature of the convex
    # model h_delta(s y) / ||s y|| with the norm frozen.
    h, gh, hh = _derivatives_from(cu, bu, c, B, width, norm)
    value = h / rho
    grad = scale * (gh / rho - h * u / rho**3)
    hess = scale[:, None] * (hh / rho) * scale[None, :]
    project = jnp.eye(6, dtype=y.dtype) - jnp.outer(y, y)
    # P grad and P H P with P = I - y y^T, written out (see ``support.matrix_values``).
    g = grad - y * jnp.sum(y * grad)
    hy = jnp.sum(hess * y, axis=1)
    curvature = hess - jnp.outer(y, hy) - jnp.outer(hy, y) + jnp.outer(y, y) * jnp.sum(y * hy)
    floor = options.floor * _exp_schedule(level * log_floor_ratio)
    system = curvature + floor * value * project + jnp.outer(y, y)
    step = -ldl_solve(system, g)
    length = jnp.linalg.norm(step)
    step = step * jnp.minimum(1.0, options.max_step / jnp.maximum(length, 1e-300))
    trial, values = _trials(y, step, u, cu, bu, c, B, scale, width, norm)
    best = jnp.argmin(values)
    finite = jnp.all(jnp.isfinite(trial[best]))
    better = (values[best] < value) & finite
    # Every trial clearly higher: y sits at a kink the width no longer resolves, so smooth more
    # (the width grows back) instead of stalling. Trials level with y within rounding mean y has
    # converged at this width: go on, so that rounding cannot move the schedule.
    stalled = ~(values[best] <= value * (1.0 + _FLAT)) | ~finite
    level = jnp.where(stalled, jnp.maximum(level - options.backtrack, 0.0), level + 1.0)
    return jnp.where(better, trial[best], y), level


def _run(y, level, c, B, scale, norm, options, first, count, rounding=0.0):
    """Newton steps ``first, ..., first + count - 1``; steps past the schedule's end change
    nothing."""

    def step(j: jax.Array, state):
        new = _newton(*state, c, B, scale, norm, options, rounding)
        done = first + j >= options.iterations
        return tuple(jnp.where(done, old, x) for old, x in zip(state, new, strict=True))

    return jax.lax.fori_loop(0, count, step, (y, level))


def descend_steps(
    y: jax.Array,
    level: jax.Array | float,
    c: jax.Array,
    B: jax.Array,
    scale: jax.Array,
    norm: Norm,
    options: DescentOptions,
    start: int | jax.Array,
    steps: int | jax.Array,
    coarse: bool | jax.Array = True,
) -> tuple[jax.Array, jax.Array]:
    """Newton steps ``start, ..., start + steps - 1`` of :func:`descend` (either may be traced)
    from the unit ``y`` ``(6,)`` at continuation ``level`` ``()`` (0 at the first step); returns
    the new ``y`` and level. Steps past the schedule's end leave both as they are.

    With float64 inputs and ``coarse`` (a scalar, not per row), a piece that starts before
    ``options.coarse_steps`` runs in float32 (the casts of ``y`` and the level are exact both
    ways). Pieces compose into the whole run when one of them ends at ``coarse_steps``, as the
    staged solver's do.
    """
    level = jnp.asarray(level, y.dtype)
    first_fine = min(options.coarse_steps, options.iterations) if y.dtype == jnp.float64 else 0

    def run(dtype):
        def steps_in(state):
            cast = (x.astype(dtype) for x in (*state, c, B, scale))
            rounding = options.coarse_rounding * float(np.finfo(np.float32).eps)
            rounding = rounding if dtype == jnp.float32 else 0.0
            got = _run(*cast, norm, options, start, steps, rounding)
            return tuple(x.astype(y.dtype) for x in got)

        return steps_in

    if first_fine <= 0 or coarse is False:
        return _run(y, level, c, B, scale, norm, options, start, steps)
    if isinstance(start, int) and coarse is True:
        return run(jnp.float32 if start < first_fine else y.dtype)((y, level))
    # One loop per branch: a float32 loop left idle beside the float64 one (or the reverse)
    # slowed every piece by about 17% (4,096 drill grasps), its operands copied in and out.
    in_float32 = (start < first_fine) & coarse
    return jax.lax.cond(in_float32, run(jnp.float32), run(y.dtype), (y, level))


def level_for_width(width: float, options: DescentOptions) -> float:
    """The continuation level at which the schedule's width is ``width`` (relative to the value):
    0 for ``options.width_start``, ``iterations - 1`` for ``options.width_end``."""
    last = max(options.iterations - 1, 1)
    return (
        last
        * math.log(width / options.width_start)
        / math.log(options.width_end / options.width_start)
    )


def descend(
    y0: jax.Array,
    c: jax.Array,
    B: jax.Array,
    scale: jax.Array,
    norm: Norm,
    options: DescentOptions,
    level: float | jax.Array = 0.0,
    coarse: bool | jax.Array = True,
) -> jax.Array:
    """Run the whole continuation from the unit start ``y0`` ``(6,)`` at continuation ``level``
    (0: the first width is ``options.width_start``); returns the final unit ``y``. Without
    ``coarse``, float64 inputs run every step in float64.

    ``scale``: ``(6,)`` preconditioner ``s`` with ``u = s * y``.
    """
    first = min(max(options.coarse_steps, 0), options.iterations)
    rest = options.iterations - first
    y, level = descend_steps(y0, level, c, B, scale, norm, options, 0, first, coarse)
    return descend_steps(y, level, c, B, scale, norm, options, first, rest)[0]
