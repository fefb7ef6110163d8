"""Active-set polish: land exactly on the kinked minimiser of the support function.

At a minimiser ``u*`` of ``h`` on the unit sphere, ``Q u* = g`` for a subgradient ``g`` of ``h`` at
``u*`` (the nearest boundary point of the wrench space is ``Q u*``). Each contact contributes a piece
of ``g`` fixed by its *state*:

======== ======================== =============================== ==========================
state    condition at u*           its part of g                   unknowns / equations
======== ======================== =============================== ==========================
active   a_i > 0, B_i u != 0      c_i + B_i^T B_i u / ||B_i u||    none
inactive a_i < 0                  0                               none
hinge    a_i = 0 (L-inf)           s_i (c_i + B_i^T B_i u/||.||)   s_i in [0, 1] / a_i = 0
disk     B_i u = 0                 c_i + B_i^T p_i                 p_i, ||p_i|| <= 1 / B_i u = 0
apex     B_i u = 0, a_i = 0        s_i c_i + B_i^T p_i             ||p_i|| <= s_i <= 1 / both
======== ======================== =============================== ==========================

For L1 the subgradient is a convex combination over the contacts tied at the maximum
(``a_i = Q``) with weights ``l_i >= 0``. Given the states read off an approximate minimiser, these
conditions with ``||u|| = 1`` form a square nonlinear system in ``(u, Q, multipliers)``; a damped
Newton iteration solves it to machine precision. The caller keeps the result only if the exact support
value at the new direction is lower, so a wrong guess of the states costs time, never accuracy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgws.solver.norms import ContactStates, Norm
from jaxgws.solver.numerics import elimination_solve, safe_norm
from jaxgws.solver.support import matrix_values

_DAMPING = (1.0, 0.5, 0.25, 0.1, 0.03)


def _pieces(u: jax.Array, c: jax.Array, B: jax.Array):
    # Products as multiply-and-sum, which XLA fuses (see ``support.matrix_values``).
    bu = jnp.sum(B * u, axis=-1)
    t = safe_norm(bu)
    unit = bu / jnp.where(t > 0, t, 1.0)[:, None]
    smooth = c + jnp.sum(B * unit[:, :, None], axis=1)
    return bu, t, jnp.sum(c * u, axis=-1) + t, smooth


def _states(
    u: jax.Array,
    c: jax.Array,
    B: jax.Array,
    threshold: float | jax.Array,
    norm: Norm,
    local: bool | jax.Array = False,
):
    bu, t, a, _ = _pieces(u, c, B)
    value = norm.combine(a)
    # Tolerances relative to h, or (local) to each contact's own tangential size: near the boundary
    # of force closure h is tiny while every contact is close to, not on, its hinge.
    tol = threshold * jnp.where(local, jnp.maximum(value, t), value)
    return norm.states(a, t, value, tol)


def _residual(z, c, B, states: ContactStates, norm: Norm):
    """Residual ``(N,)`` of the optimality system at ``z = (u, Q, multipliers)``."""
    n, m, _ = B.shape
    u, q = z[:6], z[6]
    bu, t, a, smooth = _pieces(u, c, B)
    p = z[7:].reshape(n, m + 1)
    spread = jnp.sum(B * p[:, 1:, None], axis=1)
    cu = jnp.sum(c * u, axis=-1)
    g, local = norm.optimality(states, c, smooth, spread, p, a, cu, bu, q)
    stationary = q * u - jnp.sum(g, axis=0)
    return jnp.concatenate([stationary, (jnp.sum(u * u) - 1.0)[None], local.reshape(-1)])


def _jacobian(z, c, B, states, norm):
    """Jacobian ``(N, N)`` of :func:`_residual` in closed form (``N = 7 + n (m + 1)``).

    Forward-mode autodiff of the residual would push ``N`` tangents through the state
    selections. The pieces: the Hessian of a smooth contact value
    ``B_i^T (I - e_i e_i^T) B_i / ||B_i u||`` (``e_i`` the unit ``B_i u``), the gradient of
    ``a_i``, which is ``c_i + B_i^T e_i``, the rows of ``B_i``, and a 0/1 diagonal for the
    multipliers a state fixes at 0.
    """
    n, m, _ = B.shape
    u, q = z[:6], z[6]
    bu, t, _, smooth = _pieces(u, c, B)
    p = z[7:].reshape(n, m + 1)
    weight = p[:, 0]
    dtype = u.dtype
    # Hessians of the contact values: B^T (I - e e^T) B / t with e = B u / t (0 where t = 0).
    bt = jnp.sum(B * (bu / jnp.where(t > 0, t, 1.0)[:, None])[:, :, None], axis=1)
    gram = jnp.sum(B[:, :, :, None] * B[:, :, None, :], axis=1) - bt[:, :, None] * bt[:, None, :]
    curv = jnp.where(t > 0, 1.0 / jnp.where(t > 0, t, 1.0), 0.0)[:, None, None] * gram
    coef, wcol, spread, row0_u, row0_q, row0_d, rows_b = norm.jacobian_terms(
        states, c, smooth, weight
    )
    eye = jnp.eye(6, dtype=dtype)
    top_u = q * eye - jnp.sum(coef[:, None, None] * curv, axis=0)
    tcols = jnp.where(spread[:, None, None], B, 0.0)  # (n, m, 6): the rows of B_i^T's columns
    top_p = -jnp.concatenate([wcol[:, None, :], tcols], axis=1).reshape(n * (m + 1), 6).T
    top = jnp.concatenate([top_u, u[:, None], top_p], axis=1)
    norm_row = jnp.concatenate([2.0 * u, jnp.zeros(1 + n * (m + 1), dtype)])[None]
    local_u = jnp.concatenate(
        [row0_u[:, None, :], jnp.where(rows_b[:, None, None], B, 0.0)], axis=1
    ).reshape(n * (m + 1), 6)
    local_q = jnp.concatenate([row0_q[:, None], jnp.zeros((n, m), dtype)], axis=1).reshape(-1, 1)
    diag = jnp.concatenate(
        [row0_d[:, None], jnp.broadcast_to(jnp.where(rows_b, 0.0, 1.0)[:, None], (n, m))], axis=1
    ).reshape(-1)
    local = jnp.concatenate([local_u, local_q, jnp.diag(diag)], axis=1)
    return jnp.concatenate([top, norm_row, local], axis=0).astype(dtype)


def _least_squares(a: jax.Array, b: jax.Array) -> jax.Array:
    """Minimum-norm-like solution of ``a x = b`` by regularised normal equations.

    A batched SVD (``lstsq``) costs more than the whole Newton polish on CPU; the tiny ridge keeps
    the normal equations solvable when the multipliers are not unique.
    """
    # Rows and columns equilibrated first: with a small torque scale times object size the force
    # and torque blocks differ by many orders of magnitude, and the normal equations square that.
    rows = jnp.sqrt(jnp.sum(a * a, axis=1))
    a, b = (x / jnp.where(rows > 0, rows, 1.0).reshape((-1,) + (1,) * (x.ndim - 1)) for x in (a, b))
    cols = jnp.sqrt(jnp.sum(a * a, axis=0))
    cols = jnp.where(cols > 0, cols, 1.0)
    a = a / cols
    ata = a.T @ a
    ridge = 1e-12 * (jnp.trace(ata) + jnp.finfo(a.dtype).tiny)
    regular = ata + ridge * jnp.eye(a.shape[1], dtype=a.dtype)
    return elimination_solve(regular, a.T @ b, ridge) / cols


def _newton(u0, c, B, norm, threshold, iterations, local):
    """Damped Newton on the optimality system of the states read off ``u0``; ``(z, states)``."""
    return _newton_residual(u0, c, B, norm, threshold, iterations, local)[:2]


def _newton_residual(u0, c, B, norm, threshold, iterations, local):
    """:func:`_newton`, and the residual ``(N,)`` at its ``z``.

    Each step keeps the residual of the trial it accepts, so that no residual is evaluated
    twice (a copy of the residual in the program costs compile time as well as run time).
    """
    n, m, _ = B.shape
    u0 = u0 / jnp.linalg.norm(u0)
    states = _states(u0, c, B, threshold, norm, local)

    def residual(z: jax.Array) -> jax.Array:
        return _residual(z, c, B, states, norm)

    value = norm.combine(matrix_values(u0, c, B))
    z = jnp.concatenate([u0, value[None], jnp.zeros(n * (m + 1), u0.dtype)])
    damping = jnp.asarray(_DAMPING, u0.dtype)
    fixed_u = jnp.arange(z.shape[0]) < 6

    def step(carry, first):
        z, r = carry
        jac = _jacobian(z, c, B, states, norm)
        # The system is linear in (Q, multipliers) for a fixed u: the first step takes their
        # least-squares values, the same solve with the columns of u zeroed (their unknowns then
        # come out 0), so that one solve is compiled, not two.
        jac = jnp.where(first & fixed_u[None, :], 0.0, jac)
        # Least squares rather than a plain solve: tied duplicates (equal contacts) make the
        # system singular.
        dz = _least_squares(jac, r)
        dz = jnp.where(first | jnp.all(jnp.isfinite(dz)), dz, 0.0)
        # Keep each step local: the states are only valid near u0.
        dz = dz * jnp.minimum(1.0, 0.2 / jnp.maximum(jnp.linalg.norm(dz[:6]), 1e-300))
        trial = z[None] - damping[:, None] * dz[None]
        residuals = jax.vmap(residual)(trial)
        size = jnp.linalg.norm(residuals, axis=1)
        # The first step is taken whole (damping 1), the others only where they lower the residual.
        best = jnp.where(first, 0, jnp.argmin(size))
        better = first | (size[best] < jnp.linalg.norm(r))
        return (jnp.where(better, trial[best], z), jnp.where(better, residuals[best], r)), None

    firsts = jnp.arange(iterations + 1) == 0
    (z, r), _ = jax.lax.scan(step, (z, residual(z)), firsts)
    return z, states, r


def _direction(z: jax.Array, u0: jax.Array) -> jax.Array:
    u = z[:6]
    ok = jnp.all(jnp.isfinite(u)) & (jnp.linalg.norm(u) > 0)
    return jnp.where(ok, u / jnp.where(ok, jnp.linalg.norm(u), 1.0), u0 / jnp.linalg.norm(u0))


# A polished point is a KKT point when its residual is at rounding level (relative to the size of
# the contact wrenches), its Newton Q matches h(u), and its multipliers are feasible.
_KKT_RESIDUAL = 1e-12
_KKT_SLACK = 1e-9


def is_kkt_point(
    z: jax.Array, c: jax.Array, B: jax.Array, states, norm: Norm, residual: jax.Array | None = None
) -> jax.Array:
    """Whether ``z = (u, Q, multipliers)`` solves the optimality system with feasible multipliers
    (``residual``: the system's residual at ``z`` where the caller has it).

    Then ``Q u`` is a subgradient of ``h`` at ``u``: a convex combination of support points of
    the contacts (hinge weights in [0, 1], tangential forces inside their cones), so ``u`` is a
    stationary point of ``h`` on the sphere; which stationary point is found is decided by the
    descents' starts, not by the polish.
    """
    n, m, _ = B.shape
    u = z[:6] / jnp.linalg.norm(z[:6])
    value = norm.combine(matrix_values(u, c, B))
    size = jnp.maximum(1.0, jnp.maximum(jnp.max(jnp.abs(c)), jnp.max(jnp.abs(B))))
    p = z[7:].reshape(n, m + 1)
    weight, tangential = p[:, 0], safe_norm(p[:, 1:])
    feasible = norm.feasible(states, weight, tangential, _KKT_SLACK)
    residual = _residual(z, c, B, states, norm) if residual is None else residual
    solved = jnp.linalg.norm(residual) <= _KKT_RESIDUAL * size
    agrees = jnp.abs(z[6] - value) <= _KKT_SLACK * value
    return jnp.all(feasible) & solved & agrees & jnp.all(jnp.isfinite(z))


def polish_certified(
    u0: jax.Array,
    c: jax.Array,
    B: jax.Array,
    norm: Norm,
    threshold: float | jax.Array,
    iterations: int = 10,
    local: bool | jax.Array = False,
) -> tuple[jax.Array, jax.Array]:
    """Newton-solve the optimality system for the contact states read off ``u0`` ``(6,)``; the
    unit direction found ``(6,)`` (possibly no better than ``u0``) and whether it is a KKT point
    (:func:`is_kkt_point`).

    ``threshold``: relative tolerance that decides the states (e.g. ``|a_i| <= threshold * h`` is a
    hinge; with ``local``, ``threshold * max(h, ||B_i u||)``). Both may be traced, so that one
    compiled polish serves every tolerance.
    """
    z, states, residual = _newton_residual(u0, c, B, norm, threshold, iterations, local)
    return _direction(z, u0), is_kkt_point(z, c, B, states, norm, residual)


def multipliers(
    u: jax.Array, c: jax.Array, B: jax.Array, norm: Norm, threshold: float = 1e-4
) -> tuple[jax.Array, jax.Array]:
    """Contact multipliers at a minimiser ``u`` ``(6,)``: ``(s (n,), tau (n, m))``.

    The subgradient that certifies optimality is ``g = sum_i s_i c_i + B_i^T tau_i`` (contact ``i``
    pushes with normal force ``s_i`` and tangential force ``tau_i`` in its frame). The multipliers
    come from the optimality system of :func:`polish_certified` solved by least squares with ``u`` fixed;
    they are what the envelope theorem differentiates when contacts sit on kinks.
    """
    n, m, _ = B.shape
    u = u / jnp.linalg.norm(u)
    states = _states(u, c, B, threshold, norm)

    def residual(z: jax.Array) -> jax.Array:
        return _residual(z, c, B, states, norm)

    z = jnp.concatenate(
        [u, norm.combine(matrix_values(u, c, B))[None], jnp.zeros(n * (m + 1), u.dtype)]
    )
    jac = _jacobian(z, c, B, states, norm)
    z = z.at[6:].add(-_least_squares(jac[:, 6:], residual(z)))
    p = z[7:].reshape(n, m + 1)
    bu = jnp.einsum("nmk,k->nm", B, u)
    t = safe_norm(bu)
    unit = bu / jnp.where(t > 0, t, 1.0)[:, None]
    return norm.forces(states, p[:, 0], p[:, 1:], unit)
