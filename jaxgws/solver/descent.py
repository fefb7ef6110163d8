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
  right size as ``delta -> 0``. Measured on 2,048 YCB grasps, floor 3 found the best basin more often
  than the saddle-free step with an eigenvalue floor, at about half the cost.
* The continuation advances one level per step and gives ``backtrack`` levels back after a step
  whose line-search trials all lie clearly above the value. On grasps barely in force closure the
  value falls by orders of magnitude in a few steps and the width with it: a schedule tied to the
  step count left every start stalled at a kink far from the minimiser, its Newton step hundreds
  of times longer than the distance to the minimiser and every line-search trial higher. On the
  dev pools (512 force-closure grasps per object and case) that stall put 19 of 4,572 results
  more than 1% above Q; backing off leaves 2.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.solver.support import combine, matrix_values, safe_norm

_FLAT = 1e-9  # line-search trials within this relative margin above the value count as level
_STEPS = 2.0 ** -np.arange(8)  # NumPy: importing jaxgws must not start a JAX backend
_LOG1P_TERMS = 15  # series terms of log1p on [0, 1]: relative error below 5e-16
_EXP_TERMS = 13  # Taylor terms of exp on [-ln 2 / 2, ln 2 / 2]: relative error below 3e-16
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10  # ln 2 = hi + lo
_ROUNDING = 1.5 * 2.0**52  # adding it rounds a float64 of magnitude below 2^51 to an integer
_ROUNDING_BITS = int(np.float64(_ROUNDING).view(np.int64))


def exp_nonpositive(x: jax.Array) -> jax.Array:
    """``exp(x)`` for float64 ``x <= 0`` to within 3e-16 relative (``x`` below -708 gives
    ``exp(-708)``, not 0).

    ``2^k exp(r)`` with ``k`` the nearest integer to ``x / ln 2``, read off the bits of
    ``x / ln 2 + 1.5 * 2^52``, and ``exp(r)`` a Taylor polynomial. Every operation vectorises on
    CPU: measured at 2.3 ns per element against 3.7 ns for XLA's ``exp``. The descent evaluates it
    9 times per contact and step (its 8 line-search trials and its derivatives).
    """
    x = jnp.maximum(x, -708.0)
    k = jax.lax.bitcast_convert_type(x * (1.0 / np.log(2.0)) + _ROUNDING, jnp.int64)
    k = k - _ROUNDING_BITS
    kf = k.astype(x.dtype)
    r = (x - kf * _LN2_HI) - kf * _LN2_LO
    poly = jnp.full_like(r, 1.0 / math.factorial(_EXP_TERMS))
    for j in range(_EXP_TERMS - 1, -1, -1):
        poly = poly * r + 1.0 / math.factorial(j)
    return poly * jax.lax.bitcast_convert_type((k + 1023) << 52, x.dtype)


def _exp_neg_abs(x: jax.Array) -> jax.Array:
    """``exp(-|x|)`` in ``(0, 1]``: :func:`exp_nonpositive` in float64, XLA's ``exp`` otherwise."""
    if x.dtype == jnp.float64:
        return exp_nonpositive(-jnp.abs(x))
    return jnp.exp(-jnp.abs(x))


def _log1p_unit(e: jax.Array) -> jax.Array:
    """``log1p(e)`` for ``e`` in ``[0, 1]``: ``2 atanh(s)``, ``s = e / (2 + e) <= 1/3``, summed
    as an odd series."""
    s = e / (2.0 + e)
    s2 = s * s
    series = jnp.full_like(s, 1.0 / (2 * _LOG1P_TERMS - 1))
    for k in range(_LOG1P_TERMS - 2, -1, -1):
        series = series * s2 + 1.0 / (2 * k + 1)
    return 2.0 * s * series


@jax.custom_jvp
def softplus(x: jax.Array) -> jax.Array:
    """``log(1 + exp(x))`` to within 5e-16 relative, without a ``log`` call.

    ``max(x, 0) + log1p(e)`` with ``e = exp(-|x|)`` in ``(0, 1]``. XLA's CPU backend called the
    scalar C library for ``log1p`` (11 ns per element, against 3 ns for this form).
    """
    return jnp.maximum(x, 0.0) + _log1p_unit(_exp_neg_abs(x))


@softplus.defjvp
def _softplus_jvp(primals, tangents):
    # The logistic function; autodiff of the kinked form above would give 0 at x = 0.
    (x,), (dx,) = primals, tangents
    return softplus(x), jax.nn.sigmoid(x) * dx


def _softplus_sigmoid(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`softplus` and the logistic function of ``x``, from one exponential."""
    e = _exp_neg_abs(x)
    inverse = 1.0 / (1.0 + e)
    return jnp.maximum(x, 0.0) + _log1p_unit(e), jnp.where(x >= 0, inverse, e * inverse)


def _logsumexp0(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``log(1 + sum_i exp(x_i))`` over the last axis and the weights ``exp(x_i)`` divided by
    that sum (the softmax of ``(x, 0)`` less its last entry)."""
    top = jnp.maximum(jnp.max(x, axis=-1), 0.0)
    if x.dtype == jnp.float64:
        terms = exp_nonpositive(x - top[..., None])
        rest = exp_nonpositive(-top)
    else:
        terms, rest = jnp.exp(x - top[..., None]), jnp.exp(-top)
    total = jnp.sum(terms, axis=-1) + rest
    return top + jnp.log(total), terms / total[..., None]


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
    """

    iterations: int = 40
    width_start: float = 0.5
    width_end: float = 1e-6
    floor: float = 3.0
    floor_end: float = 1.0
    max_step: float = 0.5
    backtrack: float = 2.0
    coarse_steps: int = 10


def _smoothed_from(cu: jax.Array, bu: jax.Array, width: jax.Array, norm: str) -> jax.Array:
    """:func:`smoothed_value` from ``c_i . u`` ``(..., n)`` and ``B_i u`` ``(..., n, m)``."""
    a = cu + jnp.sqrt(jnp.sum(bu * bu, axis=-1) + width**2)
    if norm == "linf":
        return width * jnp.sum(softplus(a / width), axis=-1)
    return width * _logsumexp0(a / width)[0]


def smoothed_value(
    u: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: str
) -> jax.Array:
    """Smooth upper bound ``h_delta(u) >= h(u)`` of the support function (``u``: ``(6,)``)."""
    return _smoothed_from(jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1), width, norm)


def exact_value(u: jax.Array, c: jax.Array, B: jax.Array, norm: str) -> jax.Array:
    """Exact ``h(u / ||u||)``: the support function at the unit direction of ``u``."""
    return combine(matrix_values(u, c, B), norm) / jnp.linalg.norm(u)


def _derivatives_from(
    cu: jax.Array, bu: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: str
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """:func:`smoothed_derivatives` from ``c_i . u`` ``(n,)`` and ``B_i u`` ``(n, m)``."""
    r = jnp.sqrt(jnp.sum(bu * bu, axis=-1) + width**2)
    a = cu + r
    bb = jnp.sum(B * bu[:, :, None], axis=1)  # B_i^T b_i
    g = c + bb / r[:, None]
    if norm == "linf":
        terms, weight = _softplus_sigmoid(a / width)
        value = width * jnp.sum(terms)
        grad = jnp.sum(weight[:, None] * g, axis=0)
        rows, extra = [g], [weight * (1.0 - weight) / width]
    else:
        value, weight = _logsumexp0(a / width)
        value = width * value
        grad = jnp.sum(weight[:, None] * g, axis=0)
        rows = [g, grad[None]]
        extra = [weight / width, jnp.full((1,), -1.0, a.dtype) / width]
    m = B.shape[1]
    x = jnp.concatenate(rows + [B.reshape(-1, 6), bb])
    w = jnp.concatenate(extra + [jnp.repeat(weight / r, m), -weight / r**3])
    return value, grad, jnp.sum((x * w[:, None])[:, :, None] * x[:, None, :], axis=0)


def smoothed_derivatives(
    u: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: str
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Value, gradient ``(6,)`` and Hessian ``(6, 6)`` of :func:`smoothed_value`, in closed form.

    With ``b_i = B_i u``, ``r_i = sqrt(||b_i||^2 + delta^2)`` and ``g_i = c_i + B_i^T b_i / r_i``:
    ``grad a_i = g_i`` and ``hess a_i = (B_i^T B_i - B_i^T b_i b_i^T B_i / r_i^2) / r_i``. The Hessian
    is a weighted sum of outer products, formed as one ``X^T diag(w) X``; autodiff's Hessian of the
    same graph costs about twice as much.
    """
    cu, bu = jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1)
    return _derivatives_from(cu, bu, c, B, width, norm)


def spd_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^-1 b`` for a small symmetric positive definite ``a`` ``(k, k)``, unrolled ``L D L^T``.

    Under vmap this is a few dozen elementwise batch operations; the batched LAPACK call it replaces
    costs several times more on CPU for 6x6 systems. One reciprocal per pivot and no square root:
    XLA keeps each divide as a kernel of its own, and a Cholesky factor has 21 of them (the
    descent's step then ran in 73 kernels, 63 with this form).
    """
    k = a.shape[0]
    low = [[None] * k for _ in range(k)]
    pivot, inverse = [None] * k, [None] * k
    for j in range(k):
        pivot[j] = a[j, j] - sum(low[j][t] * low[j][t] * pivot[t] for t in range(j))
        inverse[j] = 1.0 / pivot[j]
        for i in range(j + 1, k):
            dot = sum(low[i][t] * (low[j][t] * pivot[t]) for t in range(j))
            low[i][j] = (a[i, j] - dot) * inverse[j]
    z = [None] * k
    for i in range(k):
        z[i] = b[i] - sum(low[i][t] * z[t] for t in range(i))
    x = [None] * k
    for i in reversed(range(k)):
        x[i] = z[i] * inverse[i] - sum(low[t][i] * x[t] for t in range(i + 1, k))
    return jnp.stack(x)


def _trials(y, step, u, cu, bu, c, B, scale, width, norm):
    """Line-search trials ``(T, 6)`` on the sphere and their values ``h_delta(s t) / ||s t||``.

    The trials are ``(y + t d) / ||y + t d||`` for the steps ``t`` of ``_STEPS``. ``c_i . u`` and
    ``B_i u`` are linear in ``u``, so they follow from their values at ``u = s y`` (``cu``, ``bu``)
    and at ``s d``: each trial costs O(n m) instead of O(n m 6). Measured on 128 drill grasps: 5%
    off the descent, the same directions to rounding.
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
    norm: str,
    options: DescentOptions,
) -> tuple[jax.Array, jax.Array]:
    """One Newton step of the continuation at ``level``: the new unit ``y`` and level."""
    last = max(options.iterations - 1, 1)
    # Per-row powers of the schedule's ratios, as exponentials (XLA's pow is a scalar call).
    log_ratio = math.log(options.width_end / options.width_start) / last
    log_floor_ratio = math.log(options.floor_end / options.floor) / last
    # c_i . u and B_i u at u = s y serve the exact value, the derivatives and the line search.
    u = scale * y
    cu, bu = jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1)
    rho = jnp.sqrt(jnp.sum(u * u))
    exact = combine(cu + safe_norm(bu), norm) / rho
    # The width applies to c_i . u and B_i u at u = s y, whose length is rho: relative to h(u),
    # not to h(u / rho), or the smoothing would shrink with the torque scale times the object size.
    width = options.width_start * _exp_schedule(level * log_ratio) * exact * rho
    # A zero value means y already certifies Q = 0; keep the width positive for the algebra.
    width = jnp.maximum(width, jnp.finfo(y.dtype).tiny)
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
    step = -spd_solve(system, g)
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


def _run(y, level, c, B, scale, norm, options, first, count):
    """Newton steps ``first, ..., first + count - 1``; steps past the schedule's end change
    nothing."""

    def step(j: jax.Array, state):
        new = _newton(*state, c, B, scale, norm, options)
        done = first + j >= options.iterations
        return tuple(jnp.where(done, old, x) for old, x in zip(state, new, strict=True))

    return jax.lax.fori_loop(0, count, step, (y, level))


def descend_steps(
    y: jax.Array,
    level: jax.Array | float,
    c: jax.Array,
    B: jax.Array,
    scale: jax.Array,
    norm: str,
    options: DescentOptions,
    start: int | jax.Array,
    steps: int | jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Newton steps ``start, ..., start + steps - 1`` of :func:`descend` (either may be traced)
    from the unit ``y`` ``(6,)`` at continuation ``level`` ``()`` (0 at the first step); returns
    the new ``y`` and level. Steps past the schedule's end leave both as they are.

    With float64 inputs, a piece that starts before ``options.coarse_steps`` runs in float32
    (the casts of ``y`` and the level are exact both ways). Pieces compose into the whole run
    when one of them ends at ``coarse_steps``, as the staged solver's do.
    """
    level = jnp.asarray(level, y.dtype)
    coarse = min(options.coarse_steps, options.iterations) if y.dtype == jnp.float64 else 0

    def run(dtype):
        def steps_in(state):
            cast = (x.astype(dtype) for x in (*state, c, B, scale))
            return tuple(x.astype(y.dtype) for x in _run(*cast, norm, options, start, steps))

        return steps_in

    if coarse <= 0:
        return _run(y, level, c, B, scale, norm, options, start, steps)
    if isinstance(start, int):
        return run(jnp.float32 if start < coarse else y.dtype)((y, level))
    # One loop per branch: a float32 loop left idle beside the float64 one (or the reverse)
    # slowed every piece by about 17% (4,096 drill grasps), its operands copied in and out.
    return jax.lax.cond(start < coarse, run(jnp.float32), run(y.dtype), (y, level))


def descend(
    y0: jax.Array, c: jax.Array, B: jax.Array, scale: jax.Array, norm: str, options: DescentOptions
) -> jax.Array:
    """Run the whole continuation from the unit start ``y0`` ``(6,)``; returns the final unit ``y``.

    ``scale``: ``(6,)`` preconditioner ``s`` with ``u = s * y``.
    """
    coarse = min(max(options.coarse_steps, 0), options.iterations)
    rest = options.iterations - coarse
    y, level = descend_steps(y0, 0.0, c, B, scale, norm, options, 0, coarse)
    return descend_steps(y, level, c, B, scale, norm, options, coarse, rest)[0]
