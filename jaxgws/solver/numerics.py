"""Small numerical primitives shared by the solver, the paper's reproduction and synthesis.

Every function is safe at its singular point (double-``where``: finite values and gradients) and
written as elementwise batch operations, which XLA fuses, rather than small library calls.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

_LOG1P_TERMS = 15  # series terms of log1p on [0, 1]: relative error below 5e-16
_EXP_TERMS = 13  # Taylor terms of exp on [-ln 2 / 2, ln 2 / 2]: relative error below 3e-16
_LN2_HI, _LN2_LO = 6.93147180369123816490e-01, 1.90821492927058770002e-10  # ln 2 = hi + lo
_ROUNDING = 1.5 * 2.0**52  # adding it rounds a float64 of magnitude below 2^51 to an integer
_ROUNDING_BITS = int(np.float64(_ROUNDING).view(np.int64))


def safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a zero (sub)gradient at 0 instead of NaN (double-``where``)."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def unit(x: jax.Array) -> jax.Array:
    """Rows of ``x`` ``(..., d)`` scaled to unit length (a zero row becomes ``e_1``)."""
    sq = jnp.sum(x * x, axis=-1, keepdims=True)
    ok = sq > 0
    first = jnp.zeros_like(x).at[..., 0].set(1.0)
    return jnp.where(ok, x / jnp.sqrt(jnp.where(ok, sq, 1.0)), first)


def torque_preconditioner(arms: jax.Array) -> jax.Array:
    """``(6,)`` scale ``s`` with ``u = s * y``: torque coordinates divided by the rms lever arm.

    ``arms``: ``(n, 3)`` scaled lever arms ``lam (p_i - com)``. Torques are ~0.05 of forces on
    YCB objects (lam = 1); in ``y`` both kinds of coordinates have the same scale.
    """
    length = jnp.sqrt(jnp.mean(jnp.sum(arms**2, axis=-1)))
    length = jnp.where(length > 0, length, 1.0)
    return jnp.concatenate([jnp.ones(3, arms.dtype), jnp.full(3, 1.0 / length, arms.dtype)])


def exp_nonpositive(x: jax.Array) -> jax.Array:
    """``exp(x)`` for float64 ``x <= 0`` to within 3e-16 relative (``x`` below -708 gives
    ``exp(-708)``, not 0).

    ``2^k exp(r)`` with ``k`` the nearest integer to ``x / ln 2``, read off the bits of
    ``x / ln 2 + 1.5 * 2^52``, and ``exp(r)`` a Taylor polynomial: every operation vectorises on
    CPU, where XLA's ``exp`` does not.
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


def exp_neg_abs(x: jax.Array) -> jax.Array:
    """``exp(-|x|)`` in ``(0, 1]``: :func:`exp_nonpositive` in float64, XLA's ``exp`` otherwise."""
    if x.dtype == jnp.float64:
        return exp_nonpositive(-jnp.abs(x))
    return jnp.exp(-jnp.abs(x))


def log1p_unit(e: jax.Array) -> jax.Array:
    """``log1p(e)`` for ``e`` in ``[0, 1]``: ``2 atanh(s)``, ``s = e / (2 + e) <= 1/3``, summed
    as an odd series (XLA's CPU ``log1p`` is a scalar library call)."""
    s = e / (2.0 + e)
    s2 = s * s
    series = jnp.full_like(s, 1.0 / (2 * _LOG1P_TERMS - 1))
    for k in range(_LOG1P_TERMS - 2, -1, -1):
        series = series * s2 + 1.0 / (2 * k + 1)
    return 2.0 * s * series


@jax.custom_jvp
def softplus(x: jax.Array) -> jax.Array:
    """``log(1 + exp(x))`` to within 5e-16 relative: ``max(x, 0) + log1p(exp(-|x|))``."""
    return jnp.maximum(x, 0.0) + log1p_unit(exp_neg_abs(x))


@softplus.defjvp
def _softplus_jvp(primals, tangents):
    # The logistic function; autodiff of the kinked form above would give 0 at x = 0.
    (x,), (dx,) = primals, tangents
    return softplus(x), jax.nn.sigmoid(x) * dx


def softplus_sigmoid(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`softplus` and the logistic function of ``x``, from one exponential."""
    e = exp_neg_abs(x)
    inverse = 1.0 / (1.0 + e)
    return jnp.maximum(x, 0.0) + log1p_unit(e), jnp.where(x >= 0, inverse, e * inverse)


def logsumexp0(x: jax.Array) -> tuple[jax.Array, jax.Array]:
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


def ldl_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^-1 b`` for a small symmetric positive definite ``a`` ``(k, k)``, unrolled ``L D L^T``.

    The descent's 6x6 step: one reciprocal per pivot and no square root, since XLA keeps each
    divide as a kernel of its own (a batched LAPACK call costs several times more on CPU).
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


def elimination_solve(a: jax.Array, b: jax.Array, floor: jax.Array) -> jax.Array:
    """``a^-1 b`` for a symmetric positive definite ``a`` ``(k, k)`` by Gaussian elimination
    with pivots floored at ``floor`` (rounding cannot make a NaN).

    The polish's normal equations (``k`` up to ~30): each step eliminates one unknown from the
    shrinking trailing block (static slices, unrolled), about ``k^3 / 3`` updates, and no LAPACK,
    whose batched CPU kernels deadlock concurrent device programs on a few cores.
    """
    k = a.shape[0]
    block = jnp.concatenate([a, b[:, None]], axis=1)
    rows = []  # row j of the eliminated system, scaled by its pivot: (1, l_j, z_j), k + 1 - j long
    for _ in range(k):
        row = block[0] / jnp.maximum(block[0, 0], floor)
        rows.append(row)
        block = block[1:, 1:] - block[1:, :1] * row[None, 1:]
    x = []  # x_{k-1}, ..., x_j
    for row in reversed(rows):
        later = jnp.stack(x[::-1]) if x else jnp.zeros(0, a.dtype)
        x.append(row[-1] - jnp.sum(row[1:-1] * later))
    return jnp.stack(x[::-1])
