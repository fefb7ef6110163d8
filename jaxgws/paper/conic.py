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

from jaxgws.paper.cones import (
    Cones,
    Problem,
    _equilibrate,
    _recession_violation,
    _scaled_problem,
    _Scaling,
    project,
    project_cone,
    project_soc,
    support,
)

__all__ = [
    "DUAL_INFEASIBLE",
    "MAX_ITER",
    "PRIMAL_INFEASIBLE",
    "SOLVED",
    "STATUS_NAMES",
    "Cones",
    "Problem",
    "Solution",
    "least_squares",
    "project",
    "project_cone",
    "project_soc",
    "solve",
    "support",
]

SOLVED = 0
MAX_ITER = 1
PRIMAL_INFEASIBLE = 2
DUAL_INFEASIBLE = 3
STATUS_NAMES = ("solved", "max_iter", "primal_infeasible", "dual_infeasible")
_RUNNING = -1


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
# ADMM.


class _State(NamedTuple):
    """ADMM state of the scaled problem (``n`` variables, ``m`` rows).

    Attributes:
      x, dx: ``(n,)`` iterate and its last change; z: ``(m,)`` point of ``C``;
      y, dy: ``(m,)`` duals and their last change; rho: ``()`` step parameter;
      k: ``()`` iterations done; status: ``()`` int32 (``_RUNNING`` until done);
      r_prim, r_dual: ``()`` unscaled residuals at the last check.
    """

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


class _Settings(NamedTuple):
    """Static settings of :func:`solve`, tolerances resolved for the problem's dtype."""

    check_every: int
    segments: int
    eps_abs: float
    eps_rel: float
    eps_inf: float
    sigma: float
    alpha: float
    adaptive_rho: bool
    eq_factor: float


def _inf_norm(v: jax.Array) -> jax.Array:
    return jnp.max(jnp.abs(v), initial=0.0)


def _check_shapes(prob: Problem, cones: Cones) -> None:
    n, m = prob.q.shape[0], prob.A.shape[0]
    if prob.A.shape != (m, n) or prob.P.shape != (n, n):
        raise ValueError(f"shapes: P {prob.P.shape}, q {prob.q.shape}, A {prob.A.shape}")
    if m != cones.rows:
        raise ValueError(f"A has {m} rows but cones {cones} describe {cones.rows}")
    if any(d < 2 for d in cones.cones):
        raise ValueError(f"cone dimensions must be >= 2, got {cones.cones}")


def _admm_steps(state: _State, sp: Problem, cones: Cones, rv: jax.Array, st: _Settings):
    """``check_every`` relaxed ADMM iterations with ``rho`` vector ``rv`` ``(m,)``:
    ``(x, z, y, dx, dy)`` after them."""
    n = sp.q.shape[0]
    chol = jnp.linalg.cholesky(
        sp.P + st.sigma * jnp.eye(n, dtype=sp.q.dtype) + sp.A.T @ (rv[:, None] * sp.A)
    )

    def step(_, carry):
        x, z, y, _, _ = carry
        xt = cho_solve((chol, True), st.sigma * x - sp.q + sp.A.T @ (rv * z - y))
        x_new = st.alpha * xt + (1.0 - st.alpha) * x
        z_relax = st.alpha * (sp.A @ xt) + (1.0 - st.alpha) * z
        z_new = project(z_relax + y / rv, sp, cones)
        y_new = y + rv * (z_relax - z_new)
        return x_new, z_new, y_new, x_new - x, y_new - y

    return jax.lax.fori_loop(0, st.check_every, step, state[:5])


def _unscaled(scale: _Scaling, x, z, y):
    return scale.D * x, z / scale.E, scale.E * y / scale.c


def _residuals(prob: Problem, scale: _Scaling, x, z, y):
    """Unscaled primal and dual residuals and their scales (all ``()``)."""
    xu, zu, yu = _unscaled(scale, x, z, y)
    Ax, Px, Aty = prob.A @ xu, prob.P @ xu, prob.A.T @ yu
    prim_scale = jnp.maximum(_inf_norm(Ax), _inf_norm(zu))
    dual_scale = jnp.maximum(jnp.maximum(_inf_norm(Px), _inf_norm(Aty)), _inf_norm(prob.q))
    return _inf_norm(Ax - zu), _inf_norm(Px + prob.q + Aty), prim_scale, dual_scale


def _infeasible(prob: Problem, cones: Cones, scale: _Scaling, dx, dy, eps_inf: float):
    """Whether the last iterate differences certify primal or dual infeasibility."""
    dyu = scale.E * dy
    ny = _inf_norm(dyu)
    tol_y = eps_inf * ny
    primal = (
        (ny > 0)
        & (_inf_norm(prob.A.T @ dyu) <= tol_y)
        & (support(dyu, prob, cones, tol_y) <= -tol_y)
    )
    dxu = scale.D * dx
    nx = _inf_norm(dxu)
    tol_x = eps_inf * nx
    dual = (
        (nx > 0)
        & (_inf_norm(prob.P @ dxu) <= tol_x)
        & (jnp.dot(prob.q, dxu) <= -tol_x)
        & (_recession_violation(prob.A @ dxu, prob, cones) <= tol_x)
    )
    return primal, dual


def _next_rho(rho, r_prim, r_dual, prim_scale, dual_scale, k, st: _Settings):
    """Residual-balancing ``rho`` (OSQP), changed only by more than 5x and only at checks
    1, 2, 4, 8, ...: finitely many changes keep ADMM's convergence (LP-like problems cycle)."""
    tiny = jnp.finfo(rho.dtype).tiny
    ratio = (r_prim / jnp.maximum(prim_scale, tiny)) / jnp.maximum(
        r_dual / jnp.maximum(dual_scale, tiny), tiny
    )
    new_rho = jnp.clip(rho * jnp.sqrt(jnp.maximum(ratio, tiny)), 1e-6, 1e6)
    change = (new_rho > 5.0 * rho) | (new_rho < 0.2 * rho)
    seg = k // st.check_every
    change = change & st.adaptive_rho & ((seg & (seg - 1)) == 0)
    return jnp.where(change & jnp.isfinite(new_rho), new_rho, rho)


def _segment(state: _State, prob: Problem, sp: Problem, cones: Cones, scale, st: _Settings):
    """One check interval: the ADMM steps, then convergence, infeasibility and ``rho``."""
    eq_rows = jnp.arange(cones.rows) < cones.zero
    rv = jnp.where(eq_rows, st.eq_factor * state.rho, state.rho)
    x, z, y, dx, dy = _admm_steps(state, sp, cones, rv, st)
    k = state.k + st.check_every
    r_prim, r_dual, prim_scale, dual_scale = _residuals(prob, scale, x, z, y)
    converged = (r_prim <= st.eps_abs + st.eps_rel * prim_scale) & (
        r_dual <= st.eps_abs + st.eps_rel * dual_scale
    )
    p_inf, d_inf = _infeasible(prob, cones, scale, dx, dy, st.eps_inf)
    status = jnp.where(
        converged,
        SOLVED,
        jnp.where(p_inf, PRIMAL_INFEASIBLE, jnp.where(d_inf, DUAL_INFEASIBLE, _RUNNING)),
    ).astype(jnp.int32)
    status = jnp.where((status == _RUNNING) & (k >= st.segments * st.check_every), MAX_ITER, status)
    rho = _next_rho(state.rho, r_prim, r_dual, prim_scale, dual_scale, k, st)
    return _State(x, z, y, dx, dy, rho, k, status, r_prim, r_dual)


def _initial(sp: Problem, cones: Cones, scale: _Scaling, rho: float, x0) -> _State:
    n, m = sp.q.shape[0], cones.rows
    dtype = sp.q.dtype
    x = jnp.zeros(n, dtype) if x0 is None else jnp.asarray(x0, dtype) / scale.D
    zeros_m = jnp.zeros(m, dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    running = jnp.asarray(_RUNNING, jnp.int32)
    z = project(sp.A @ x, sp, cones)
    step = jnp.zeros((), jnp.int32)
    return _State(
        x,
        z,
        zeros_m,
        jnp.zeros(n, dtype),
        zeros_m,
        jnp.asarray(rho, dtype),
        step,
        running,
        inf,
        inf,
    )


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
    _check_shapes(prob, cones)
    n, m = prob.q.shape[0], prob.A.shape[0]
    dtype = jnp.result_type(prob.P, prob.q, prob.A, float)
    prob = Problem(*(jnp.asarray(v, dtype) for v in prob))
    f64 = dtype == jnp.float64
    st = _Settings(
        check_every=check_every,
        segments=max(1, -(-max_iter // check_every)),
        eps_abs=(1e-10 if f64 else 1e-5) if eps_abs is None else eps_abs,
        eps_rel=(1e-10 if f64 else 1e-5) if eps_rel is None else eps_rel,
        eps_inf=(1e-7 if f64 else 1e-4) if eps_infeasible is None else eps_infeasible,
        sigma=sigma,
        alpha=alpha,
        adaptive_rho=adaptive_rho,
        # Equality rows get a stiffer rho (OSQP's 1e3), less in float32: the factor multiplies
        # the condition of the x-system, and float32's Cholesky error holds iterates ~1e-4 off.
        eq_factor=1e3 if f64 else 10.0,
    )
    scale = _equilibrate(prob, cones, scaling_passes) if scaling_passes > 0 else None
    if scale is None:
        scale = _Scaling(jnp.ones(n, dtype), jnp.ones(m, dtype), jnp.ones((), dtype))
    sp = _scaled_problem(prob, cones, scale)
    out = jax.lax.while_loop(
        lambda s: s.status == _RUNNING,
        lambda s: _segment(s, prob, sp, cones, scale, st),
        _initial(sp, cones, scale, rho, x0),
    )
    x, z, y = _unscaled(scale, out.x, out.z, out.y)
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
