"""A small batched conic solver: OSQP-style ADMM with closed-form cone projections.

Problem format (one problem; batch with ``jax.vmap`` outside)::

    minimise    1/2 x' P x + q' x
    subject to  A x in C = {b}  x  [lo, hi]  x  K_1 x ... x K_k

``A`` has ``m = cones.zero + cones.box + sum(cones.cones)`` rows, taken in that order: ``zero``
equality rows (``A x = b``), ``box`` rows (``box_lo <= A x <= box_hi``, bounds may be infinite) and
then one block of rows per truncated second-order ("friction") cone

    K(mu, lo, hi) = {(x_t, x_n) : ||x_t|| <= mu x_n,  lo <= x_n <= hi},    0 <= lo <= hi <= inf,

of dimension ``d`` (``d - 1`` tangential rows, then the axis row ``x_n``). A plain second-order
cone ``||x|| <= t`` is ``K(1, 0, inf)`` with ``t`` as the block's *last* row, a Coulomb friction
cone ``K(mu, 0, inf)`` and the paper's cone of height ``h`` with an ``eps`` floor ``K(mu, eps, h)``.
Least squares ``min 1/2 ||M x||^2, x in K`` is ``P = M'M``, ``q = 0``, ``A = I``
(:func:`least_squares`).

Algorithm: the ADMM of OSQP (Stellato et al., Math. Prog. Comp. 2020) with a general convex set,
whose only set-dependent steps are a Euclidean projection onto ``C`` and its support function.
The problem is Ruiz-equilibrated (cone blocks get one scale each, so that the scaled set is again a
truncated cone), ``rho`` is adapted from the residual ratio every ``check_every`` iterations (the
``n x n`` matrix is refactorised then), and termination is on the unscaled residuals

    ||A x - z||_inf      <= eps_abs + eps_rel max(||A x||, ||z||)
    ||P x + q + A' y||   <= eps_abs + eps_rel max(||P x||, ||A' y||, ||q||),

with ``z`` in ``C`` exactly. Infeasibility is detected from the iterate differences (Banjac et al.,
JOTA 2019): ``dy`` with ``A' dy ~ 0`` and support ``sigma_C(dy) < 0`` certifies primal
infeasibility; ``dx`` with ``P dx ~ 0``, ``q' dx < 0`` and ``A dx`` in the recession cone of ``C``
certifies an unbounded objective. Everything runs in bounded ``lax`` loops; the structure
(:class:`Cones`) and the options are static, the data (:class:`Problem`) is traced.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

SOLVED = 0
MAX_ITER = 1
PRIMAL_INFEASIBLE = 2
DUAL_INFEASIBLE = 3
STATUS_NAMES = ("solved", "max_iter", "primal_infeasible", "dual_infeasible")
_RUNNING = -1


class Cones(NamedTuple):
    """Static structure of ``C``: row counts of each block, in row order.

    Attributes:
      zero: number of equality rows ``(A x)_i = b_i``.
      box: number of rows with ``box_lo_i <= (A x)_i <= box_hi_i``.
      cones: dimension ``d >= 2`` of each truncated cone block (axis row last).
    """

    zero: int = 0
    box: int = 0
    cones: tuple[int, ...] = ()

    @property
    def rows(self) -> int:
        return self.zero + self.box + sum(self.cones)


class Problem(NamedTuple):
    """Data of one problem with ``n`` variables, ``m`` rows and ``k = len(cones.cones)`` cones.

    Attributes:
      P: ``(n, n)`` symmetric positive semidefinite.
      q: ``(n,)``.
      A: ``(m, n)``.
      b: ``(zero,)`` right-hand side of the equality rows.
      box_lo, box_hi: ``(box,)`` bounds of the box rows (``-inf``/``inf`` allowed).
      mu, lo, hi: ``(k,)`` slope, lower and upper bound of the axis of each cone
        (``mu > 0``, ``0 <= lo <= hi``, ``hi`` may be ``inf``).
    """

    P: jax.Array
    q: jax.Array
    A: jax.Array
    b: jax.Array
    box_lo: jax.Array
    box_hi: jax.Array
    mu: jax.Array
    lo: jax.Array
    hi: jax.Array


class Solution(NamedTuple):
    """Result for one problem (a batch adds leading axes to every field).

    Attributes:
      x: ``(n,)`` primal solution.
      z: ``(m,)`` the point of ``C`` paired with ``A x`` (exactly in ``C``).
      y: ``(m,)`` dual variables of the rows (normal-cone multipliers of ``C`` at ``z``).
      objective: ``()`` ``1/2 x'Px + q'x``; ``inf`` if primal infeasible, ``-inf`` if unbounded.
      status: ``()`` int32: ``SOLVED``, ``MAX_ITER``, ``PRIMAL_INFEASIBLE`` or ``DUAL_INFEASIBLE``.
      iterations: ``()`` int32 ADMM iterations done.
      primal_residual: ``()`` ``||A x - z||_inf``.
      dual_residual: ``()`` ``||P x + q + A'y||_inf``.
      rho: ``()`` the final ADMM step parameter (of the scaled problem).
    """

    x: jax.Array
    z: jax.Array
    y: jax.Array
    objective: jax.Array
    status: jax.Array
    iterations: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array
    rho: jax.Array


# ----------------------------------------------------------------------------------------------
# Cone projections (closed form), support functions.


def _safe_norm(x: jax.Array) -> jax.Array:
    sq = jnp.sum(x * x, axis=-1)
    ok = sq > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)


def project_cone(y: jax.Array, mu: jax.Array, lo: jax.Array, hi: jax.Array) -> jax.Array:
    """Euclidean projection of ``y`` (``(..., d)``, axis last) onto ``K(mu, lo, hi)``.

    Derivation: for a fixed axis value ``x_n`` the nearest tangential part is ``y_t`` pulled into
    the disk of radius ``mu x_n``, i.e. of length ``min(s, mu x_n)`` with ``s = ||y_t||``. What is
    left is the 1-D convex problem ``min_{lo <= x_n <= hi} max(0, s - mu x_n)^2 + (x_n - y_n)^2``.
    Its unconstrained minimiser is ``y_n`` when ``mu y_n >= s`` (``y`` inside the cone) and the foot
    ``(y_n + mu s) / (1 + mu^2)`` on the cone's generator otherwise, i.e.
    ``max(y_n, (y_n + mu s) / (1 + mu^2))``; a convex function of one variable is minimised over an
    interval by clipping, so ``x_n = clip(max(y_n, (y_n + mu s)/(1 + mu^2)), lo, hi)`` and
    ``x_t = y_t min(1, mu x_n / s)``. With ``lo = 0, hi = inf`` this is the usual second-order cone
    projection (including the apex when ``y`` is in the polar cone).
    """
    yt, yn = y[..., :-1], y[..., -1]
    mu, lo, hi = (jnp.asarray(v, y.dtype) for v in (mu, lo, hi))
    s = _safe_norm(yt)
    xn = jnp.clip(jnp.maximum(yn, (yn + mu * s) / (1.0 + mu * mu)), lo, hi)
    ok = s > mu * xn
    shrink = jnp.where(ok, mu * xn / jnp.where(ok, s, 1.0), 1.0)
    return jnp.concatenate([yt * shrink[..., None], xn[..., None]], axis=-1)


def project_soc(v: jax.Array) -> jax.Array:
    """Projection onto the second-order cone ``{(t, x) : ||x|| <= t}`` (``v``: ``(..., d)``)."""
    rolled = jnp.concatenate([v[..., 1:], v[..., :1]], axis=-1)
    one = jnp.ones((), v.dtype)
    p = project_cone(rolled, one, 0.0 * one, jnp.inf * one)
    return jnp.concatenate([p[..., -1:], p[..., :-1]], axis=-1)


def _bounded_dot(bound: jax.Array, g: jax.Array, tol: jax.Array) -> jax.Array:
    """``bound * g`` with ``inf * (|g| <= tol) = 0`` and ``inf * (g > tol) = inf``."""
    finite = jnp.isfinite(bound)
    val = jnp.where(finite, jnp.where(finite, bound, 0.0) * g, jnp.where(g > tol, jnp.inf, 0.0))
    return val


def _cone_runs(dims: tuple[int, ...]) -> list[tuple[int, int, int, int]]:
    """Runs of equal cone dimensions: ``(row offset, first cone, count, dim)``."""
    runs, row, first = [], 0, 0
    while first < len(dims):
        d, count = dims[first], 1
        while first + count < len(dims) and dims[first + count] == d:
            count += 1
        runs.append((row, first, count, d))
        row += count * d
        first += count
    return runs


def _split(v: jax.Array, cones: Cones) -> tuple[jax.Array, jax.Array, list[jax.Array]]:
    """Zero rows, box rows and one ``(count, d)`` array per run of equal cone dimensions."""
    zero, box = v[: cones.zero], v[cones.zero : cones.zero + cones.box]
    base = cones.zero + cones.box
    blocks = [
        v[base + row : base + row + count * d].reshape(count, d)
        for row, _, count, d in _cone_runs(cones.cones)
    ]
    return zero, box, blocks


def _cone_params(prob: Problem, cones: Cones, first: int, count: int):
    sl = slice(first, first + count)
    return prob.mu[sl], prob.lo[sl], prob.hi[sl]


def project(v: jax.Array, prob: Problem, cones: Cones) -> jax.Array:
    """Projection of ``v`` (``(m,)``) onto ``C``."""
    _, box, blocks = _split(v, cones)
    parts = [jnp.broadcast_to(prob.b, (cones.zero,)).astype(v.dtype)]
    parts.append(jnp.clip(box, prob.box_lo, prob.box_hi))
    for (_, first, count, _), blk in zip(_cone_runs(cones.cones), blocks, strict=True):
        mu, lo, hi = _cone_params(prob, cones, first, count)
        parts.append(project_cone(blk, mu, lo, hi).reshape(-1))
    return jnp.concatenate(parts)


def support(v: jax.Array, prob: Problem, cones: Cones, tol: jax.Array) -> jax.Array:
    """Support function ``sigma_C(v) = sup_{c in C} v'c``; infinite terms count beyond ``tol``."""
    zero, box, blocks = _split(v, cones)
    total = jnp.sum(prob.b * zero)
    total += jnp.sum(_bounded_dot(prob.box_hi, jnp.maximum(box, 0.0), tol))
    total += jnp.sum(_bounded_dot(-prob.box_lo, jnp.maximum(-box, 0.0), tol))
    for (_, first, count, _), blk in zip(_cone_runs(cones.cones), blocks, strict=True):
        mu, lo, hi = _cone_params(prob, cones, first, count)
        g = blk[:, -1] + mu * _safe_norm(blk[:, :-1])
        total += jnp.sum(_bounded_dot(hi, jnp.maximum(g, 0.0), tol) + lo * jnp.minimum(g, 0.0))
    return total


def _recession_violation(v: jax.Array, prob: Problem, cones: Cones) -> jax.Array:
    """``||v - Pi_{rec C}(v)||_inf``: distance of a direction from the recession cone of ``C``."""
    zero, box, blocks = _split(v, cones)
    viol = [jnp.abs(zero)]
    up = jnp.where(jnp.isfinite(prob.box_hi), jnp.maximum(box, 0.0), 0.0)
    down = jnp.where(jnp.isfinite(prob.box_lo), jnp.maximum(-box, 0.0), 0.0)
    viol.append(jnp.maximum(up, down))
    for (_, first, count, _), blk in zip(_cone_runs(cones.cones), blocks, strict=True):
        mu, _, hi = _cone_params(prob, cones, first, count)
        zero_k = jnp.zeros_like(mu)
        rec = project_cone(blk, mu, zero_k, jnp.where(jnp.isfinite(hi), zero_k, jnp.inf))
        viol.append(jnp.abs(blk - rec).reshape(-1))
    return jnp.max(jnp.concatenate([jnp.zeros((1,), v.dtype)] + viol))


# ----------------------------------------------------------------------------------------------
# Scaling.


class _Scaling(NamedTuple):
    D: jax.Array  # (n,) variable scaling, x = D xs
    E: jax.Array  # (m,) row scaling (constant on each cone block), zs = E z
    c: jax.Array  # () cost scaling


def _block_max(row_values: jax.Array, cones: Cones) -> jax.Array:
    """Replace the values of every cone block by their maximum (keeps the cones' shape)."""
    base = cones.zero + cones.box
    parts = [row_values[:base]]
    for row, _, count, d in _cone_runs(cones.cones):
        blk = row_values[base + row : base + row + count * d].reshape(count, d)
        parts.append(jnp.repeat(jnp.max(blk, axis=1), d))
    return jnp.concatenate(parts)


def _equilibrate(prob: Problem, cones: Cones, passes: int) -> _Scaling:
    n, m = prob.q.shape[0], cones.rows
    dtype = prob.q.dtype

    def clamp(s):
        return jnp.where(s < 1e-4, 1.0, jnp.minimum(s, 1e4))

    def body(_, carry):
        D, E = carry
        Ps = D[:, None] * prob.P * D[None, :]
        As = E[:, None] * prob.A * D[None, :]
        col = jnp.maximum(jnp.max(jnp.abs(Ps), axis=0), jnp.max(jnp.abs(As), axis=0, initial=0.0))
        row = _block_max(jnp.max(jnp.abs(As), axis=1, initial=0.0), cones)
        return D / jnp.sqrt(clamp(col)), E / jnp.sqrt(clamp(row))

    D, E = jax.lax.fori_loop(0, passes, body, (jnp.ones(n, dtype), jnp.ones(m, dtype)))
    Ps = D[:, None] * prob.P * D[None, :]
    qs = D * prob.q
    cost = jnp.maximum(jnp.mean(jnp.max(jnp.abs(Ps), axis=0)), jnp.max(jnp.abs(qs), initial=0.0))
    return _Scaling(D, E, 1.0 / clamp(cost))


def _scaled_problem(prob: Problem, cones: Cones, s: _Scaling) -> Problem:
    base = cones.zero + cones.box
    e_cone = s.E[base:]
    starts = []
    row = 0
    for d in cones.cones:
        starts.append(row)
        row += d
    e_k = e_cone[jnp.asarray(starts, dtype=jnp.int32)] if cones.cones else e_cone[:0]
    return Problem(
        P=s.c * s.D[:, None] * prob.P * s.D[None, :],
        q=s.c * s.D * prob.q,
        A=s.E[:, None] * prob.A * s.D[None, :],
        b=s.E[: cones.zero] * prob.b,
        box_lo=s.E[cones.zero : base] * prob.box_lo,
        box_hi=s.E[cones.zero : base] * prob.box_hi,
        mu=prob.mu,
        lo=e_k * prob.lo,
        hi=e_k * prob.hi,
    )


# ----------------------------------------------------------------------------------------------
# ADMM.


class _State(NamedTuple):
    x: jax.Array
    z: jax.Array
    y: jax.Array
    dx: jax.Array
    dy: jax.Array
    rho: jax.Array
    k: jax.Array
    status: jax.Array
    r_prim: jax.Array
    r_dual: jax.Array


def _inf_norm(v: jax.Array) -> jax.Array:
    return jnp.max(jnp.abs(v), initial=0.0)


@functools.partial(
    jax.jit,
    static_argnames=(
        "cones",
        "max_iter",
        "check_every",
        "eps_abs",
        "eps_rel",
        "eps_infeasible",
        "rho",
        "sigma",
        "alpha",
        "scaling_passes",
        "adaptive_rho",
    ),
)
def solve(
    prob: Problem,
    cones: Cones,
    *,
    max_iter: int = 20000,
    check_every: int = 25,
    eps_abs: float | None = None,
    eps_rel: float | None = None,
    eps_infeasible: float | None = None,
    rho: float = 0.1,
    sigma: float = 1e-6,
    alpha: float = 1.6,
    scaling_passes: int = 10,
    adaptive_rho: bool = True,
    x0: jax.Array | None = None,
) -> Solution:
    """Solve one problem (jitted, vmap-compatible; ``cones`` and the options are static).

    Args:
      prob: the :class:`Problem` data (float32 or float64).
      cones: the static :class:`Cones` structure; ``cones.rows`` must equal ``prob.A.shape[0]``.
      max_iter: cap on ADMM iterations (rounded up to a multiple of ``check_every``).
      check_every: iterations between residual checks, infeasibility checks and ``rho`` updates.
      eps_abs, eps_rel: residual tolerances (default ``1e-10`` in float64, ``1e-5`` in float32).
      eps_infeasible: tolerance of the infeasibility certificates (default ``1e-7`` / ``1e-4``).
      rho, sigma, alpha: ADMM step (initial), proximal weight and relaxation.
      scaling_passes: Ruiz equilibration passes (0: none).
      adaptive_rho: adapt ``rho`` to the residual ratio at every check.
      x0: optional ``(n,)`` warm start.

    Returns:
      A :class:`Solution`.
    """
    n, m = prob.q.shape[0], prob.A.shape[0]
    if prob.A.shape != (m, n) or prob.P.shape != (n, n):
        raise ValueError(f"shapes: P {prob.P.shape}, q {prob.q.shape}, A {prob.A.shape}")
    if m != cones.rows:
        raise ValueError(f"A has {m} rows but cones {cones} describe {cones.rows}")
    if any(d < 2 for d in cones.cones):
        raise ValueError(f"cone dimensions must be >= 2, got {cones.cones}")
    dtype = jnp.result_type(prob.P, prob.q, prob.A, float)
    prob = Problem(*(jnp.asarray(v, dtype) for v in prob))
    f64 = dtype == jnp.float64
    # Equality rows get a stiffer rho (OSQP's 1e3), less in float32: the factor multiplies the
    # condition of the x-system, and float32's Cholesky error then holds the iterates ~1e-4 off.
    eq_factor = 1e3 if f64 else 10.0
    eps_abs = (1e-10 if f64 else 1e-5) if eps_abs is None else eps_abs
    eps_rel = (1e-10 if f64 else 1e-5) if eps_rel is None else eps_rel
    eps_inf = (1e-7 if f64 else 1e-4) if eps_infeasible is None else eps_infeasible
    segments = max(1, -(-max_iter // check_every))

    scale = _equilibrate(prob, cones, scaling_passes) if scaling_passes > 0 else None
    if scale is None:
        scale = _Scaling(jnp.ones(n, dtype), jnp.ones(m, dtype), jnp.ones((), dtype))
    sp = _scaled_problem(prob, cones, scale)
    eq_rows = jnp.arange(m) < cones.zero
    eye = jnp.eye(n, dtype=dtype)

    def rho_vector(r):
        return jnp.where(eq_rows, eq_factor * r, r)

    def admm_step(_, carry):
        x, z, y, _, _, chol, rv = carry
        rhs = sigma * x - sp.q + sp.A.T @ (rv * z - y)
        xt = cho_solve((chol, True), rhs)
        zt = sp.A @ xt
        x_new = alpha * xt + (1.0 - alpha) * x
        z_relax = alpha * zt + (1.0 - alpha) * z
        z_new = project(z_relax + y / rv, sp, cones)
        y_new = y + rv * (z_relax - z_new)
        return x_new, z_new, y_new, x_new - x, y_new - y, chol, rv

    def segment(state: _State) -> _State:
        rv = rho_vector(state.rho)
        chol = jnp.linalg.cholesky(sp.P + sigma * eye + sp.A.T @ (rv[:, None] * sp.A))
        x, z, y, dx, dy, _, _ = jax.lax.fori_loop(
            0, check_every, admm_step, (state.x, state.z, state.y, state.dx, state.dy, chol, rv)
        )
        k = state.k + check_every
        # Unscaled quantities.
        xu, zu, yu = scale.D * x, z / scale.E, scale.E * y / scale.c
        Ax, Px, Aty = prob.A @ xu, prob.P @ xu, prob.A.T @ yu
        r_prim = _inf_norm(Ax - zu)
        r_dual = _inf_norm(Px + prob.q + Aty)
        prim_scale = jnp.maximum(_inf_norm(Ax), _inf_norm(zu))
        dual_scale = jnp.maximum(jnp.maximum(_inf_norm(Px), _inf_norm(Aty)), _inf_norm(prob.q))
        converged = (r_prim <= eps_abs + eps_rel * prim_scale) & (
            r_dual <= eps_abs + eps_rel * dual_scale
        )
        # Infeasibility certificates from the last iterate differences.
        dyu = scale.E * dy
        ny = _inf_norm(dyu)
        tol_y = eps_inf * ny
        p_inf = (
            (ny > 0)
            & (_inf_norm(prob.A.T @ dyu) <= tol_y)
            & (support(dyu, prob, cones, tol_y) <= -tol_y)
        )
        dxu = scale.D * dx
        nx = _inf_norm(dxu)
        tol_x = eps_inf * nx
        d_inf = (
            (nx > 0)
            & (_inf_norm(prob.P @ dxu) <= tol_x)
            & (jnp.dot(prob.q, dxu) <= -tol_x)
            & (_recession_violation(prob.A @ dxu, prob, cones) <= tol_x)
        )
        status = jnp.where(
            converged,
            SOLVED,
            jnp.where(p_inf, PRIMAL_INFEASIBLE, jnp.where(d_inf, DUAL_INFEASIBLE, _RUNNING)),
        ).astype(jnp.int32)
        status = jnp.where((status == _RUNNING) & (k >= segments * check_every), MAX_ITER, status)
        # Residual-balancing rho update (OSQP), applied when it changes rho by more than 5x.
        tiny = jnp.finfo(dtype).tiny
        ratio = (r_prim / jnp.maximum(prim_scale, tiny)) / jnp.maximum(
            r_dual / jnp.maximum(dual_scale, tiny), tiny
        )
        new_rho = jnp.clip(state.rho * jnp.sqrt(jnp.maximum(ratio, tiny)), 1e-6, 1e6)
        change = (new_rho > 5.0 * state.rho) | (new_rho < 0.2 * state.rho)
        # Only at checks 1, 2, 4, 8, ...: finitely many changes in any window keep ADMM's
        # convergence (updating at every check can cycle on LP-like problems).
        seg = k // check_every
        change = change & adaptive_rho & ((seg & (seg - 1)) == 0)
        rho_next = jnp.where(change & jnp.isfinite(new_rho), new_rho, state.rho)
        return _State(x, z, y, dx, dy, rho_next, k, status, r_prim, r_dual)

    x_init = jnp.zeros(n, dtype) if x0 is None else jnp.asarray(x0, dtype) / scale.D
    z_init = project(sp.A @ x_init, sp, cones)
    init = _State(
        x=x_init,
        z=z_init,
        y=jnp.zeros(m, dtype),
        dx=jnp.zeros(n, dtype),
        dy=jnp.zeros(m, dtype),
        rho=jnp.asarray(rho, dtype),
        k=jnp.zeros((), jnp.int32),
        status=jnp.asarray(_RUNNING, jnp.int32),
        r_prim=jnp.asarray(jnp.inf, dtype),
        r_dual=jnp.asarray(jnp.inf, dtype),
    )
    out = jax.lax.while_loop(lambda s: s.status == _RUNNING, segment, init)
    x, z, y = scale.D * out.x, out.z / scale.E, scale.E * out.y / scale.c
    obj = 0.5 * x @ (prob.P @ x) + prob.q @ x
    obj = jnp.where(out.status == PRIMAL_INFEASIBLE, jnp.inf, obj)
    obj = jnp.where(out.status == DUAL_INFEASIBLE, -jnp.inf, obj)
    return Solution(x, z, y, obj, out.status, out.k, out.r_prim, out.r_dual, out.rho)


def least_squares(
    M: jax.Array, mu: jax.Array, lo: jax.Array, hi: jax.Array, dim: int = 3
) -> tuple[Problem, Cones]:
    """``min 1/2 ||M x||^2`` over a product of ``k`` truncated cones of dimension ``dim``.

    Args:
      M: ``(r, k * dim)``; the variables are the ``k`` cone blocks, axis last in each.
      mu, lo, hi: ``(k,)`` cone parameters.
      dim: dimension of each cone.

    Returns:
      ``(problem, cones)`` for :func:`solve`, with ``P = M'M``, ``q = 0`` and ``A = I``.
    """
    n = M.shape[-1]
    k = n // dim
    if k * dim != n:
        raise ValueError(f"M has {n} columns, not a multiple of dim = {dim}")
    dtype = M.dtype
    empty = jnp.zeros((0,), dtype)
    prob = Problem(
        P=M.T @ M,
        q=jnp.zeros(n, dtype),
        A=jnp.eye(n, dtype=dtype),
        b=empty,
        box_lo=empty,
        box_hi=empty,
        mu=jnp.broadcast_to(jnp.asarray(mu, dtype), (k,)),
        lo=jnp.broadcast_to(jnp.asarray(lo, dtype), (k,)),
        hi=jnp.broadcast_to(jnp.asarray(hi, dtype), (k,)),
    )
    return prob, Cones(cones=(dim,) * k)
