"""Contact forces that resist an external wrench with the smallest largest normal force.

For a grasp (inward normals ``n_i``, hard-finger Coulomb cones) and an external wrench ``w`` acting
on the object, find forces ``f_i`` in the cones whose wrenches balance it,

    minimise t   subject to   sum_i (f_i, lam (p_i - c) x f_i) = -w,
                              ||f_i - (f_i . n_i) n_i|| <= mu f_i . n_i,   f_i . n_i <= t,

the second-order cone program of Boyd & Wegbreit ("Fast computation of optimal contact forces",
IEEE T-RO 2007) with the L-inf bound on the normal forces. It is solved with :mod:`jaxgws.conic`
in the contact frames ``(t1_i, t2_i, n_i)``; one grasp per kernel, vmapped over the batch.

Sign convention: ``wrench`` is the wrench that the *environment* applies to the object (gravity,
a push), in the library's scaled coordinates ``(force, lam * torque about com)`` (the same as
:func:`jaxgws.solver.support.wrench`; with the default ``lam = 1`` they are plain N and N m). The
returned forces are those the fingers apply to the object, and they satisfy
``support.wrench(forces, 0, grasp) = -wrench``. Example: a 0.5 kg object held against gravity
(``z`` up, gravity acting at the centre of mass, so no torque about it)::

    res = resist(contacts, normals, com, [0.0, 0.0, -0.5 * 9.81, 0.0, 0.0, 0.0], mu=0.5)
    res.forces.sum(-2)   # ~ (0, 0, +4.905): the fingers push the object up
    res.bound            # the largest normal force any finger must apply (N)

If no forces in the cones balance the wrench, ``feasible`` is False, ``bound`` is ``inf`` and
``forces`` are zero. A wrench that the grasp can balance only in the limit (on the boundary of the
set of balanceable wrenches) may be reported either way within the solver tolerance.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgws.grasp import ArrayLike, Grasp, contact_frames, make_grasp, skew
from jaxgws.paper import conic


class ResistResult(NamedTuple):
    """Optimal contact forces for a batch with batch shape ``B``, ``n`` contacts.

    Attributes:
      forces: ``B + (n, 3)`` world-frame forces applied by the fingers; zero if infeasible.
      bound: ``B`` the smallest achievable largest normal force ``max_i f_i . n_i``; ``inf`` if
        infeasible.
      feasible: ``B`` bool, whether the wrench can be resisted.
      status: ``B`` int32 solver status (:data:`jaxgws.conic.STATUS_NAMES`).
    """

    forces: jax.Array
    bound: jax.Array
    feasible: jax.Array
    status: jax.Array


def resist_problem(grasp: Grasp, wrench: jax.Array) -> tuple[conic.Problem, conic.Cones]:
    """The conic problem of one grasp (``grasp`` unbatched): variables ``(x_1, ..., x_n, t)``.

    ``x_i = R_i' f_i`` are the forces in the contact frames (tangential, tangential, normal).
    Rows: 6 equalities (balance), ``n`` box rows ``t - x_in >= 0``, ``n`` friction cones.
    """
    n = grasp.contacts.shape[0]
    dtype = grasp.contacts.dtype
    R = contact_frames(grasp.normals)  # (n, 3, 3)
    S = grasp.torque_scale * skew(grasp.contacts - grasp.com)  # (n, 3, 3)
    G = jnp.concatenate([R, S @ R], axis=1)  # (n, 6, 3)
    G = jnp.transpose(G, (1, 0, 2)).reshape(6, 3 * n)
    nv = 3 * n + 1
    eq = jnp.concatenate([G, jnp.zeros((6, 1), dtype)], axis=1)
    pick_n = jnp.zeros((n, 3 * n), dtype).at[jnp.arange(n), 3 * jnp.arange(n) + 2].set(1.0)
    box = jnp.concatenate([-pick_n, jnp.ones((n, 1), dtype)], axis=1)
    cone = jnp.eye(3 * n, nv, dtype=dtype)
    prob = conic.Problem(
        P=jnp.zeros((nv, nv), dtype),
        q=jnp.zeros(nv, dtype).at[-1].set(1.0),
        A=jnp.concatenate([eq, box, cone], axis=0),
        b=-wrench.astype(dtype),
        box_lo=jnp.zeros(n, dtype),
        box_hi=jnp.full(n, jnp.inf, dtype),
        mu=jnp.broadcast_to(grasp.mu, (n,)),
        lo=jnp.zeros(n, dtype),
        hi=jnp.full(n, jnp.inf, dtype),
    )
    return prob, conic.Cones(zero=6, box=n, cones=(3,) * n)


@functools.partial(jax.jit, static_argnames="options")
def _resist_batch(grasp: Grasp, wrench: jax.Array, options: tuple) -> ResistResult:
    return jax.vmap(lambda g, w: _resist_one(g, w, options))(grasp, wrench)


def _resist_one(grasp: Grasp, wrench: jax.Array, options: tuple) -> ResistResult:
    prob, cones = resist_problem(grasp, wrench)
    sol = conic.solve(prob, cones, **dict(options))
    n = grasp.contacts.shape[0]
    local = sol.x[: 3 * n].reshape(n, 3)
    forces = jnp.einsum("ijk,ik->ij", contact_frames(grasp.normals), local)
    feasible = sol.status == conic.SOLVED
    forces = jnp.where(feasible, forces, 0.0)
    bound = jnp.where(feasible, jnp.max(local[:, 2]), jnp.inf)
    return ResistResult(forces, bound, feasible, sol.status)


def resist(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    wrench: ArrayLike,
    *,
    mu: ArrayLike,
    torque_scale: ArrayLike = 1.0,
    **solver_options,
) -> ResistResult:
    """Forces in the friction cones that balance ``wrench`` with the least L-inf normal force.

    Args:
      contacts: ``(..., n, 3)`` contact points.
      normals: ``(..., n, 3)`` inward normals.
      com: ``(3,)`` or ``(..., 3)`` centre of mass (the torque reference point).
      wrench: ``(6,)`` or ``(..., 6)`` external wrench on the object, ``(force, lam * torque)``.
      mu: friction coefficient (scalar or batch-shaped).
      torque_scale: ``lam`` of the wrench convention.
      **solver_options: static options of :func:`jaxgws.conic.solve` (``eps_abs``, ...);
        ``max_iter`` defaults to 100000 here: the problem is an LP-like SOCP (no quadratic term)
        on which ADMM can need tens of thousands of iterations when the optimum is degenerate.

    Returns:
      A :class:`ResistResult` with batch shape ``B`` (the broadcast batch shape of the inputs).
    """
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    wrench = jnp.asarray(wrench, grasp.contacts.dtype)
    if wrench.ndim < 1 or wrench.shape[-1] != 6:
        raise ValueError(f"wrench must have shape (6,) or (..., 6), got {wrench.shape}")
    try:
        batch = jnp.broadcast_shapes(grasp.batch_shape, wrench.shape[:-1])
    except ValueError as err:
        raise ValueError(
            f"wrench batch {wrench.shape[:-1]} does not broadcast with {grasp.batch_shape}"
        ) from err
    if batch != grasp.batch_shape:
        grasp = make_grasp(
            jnp.broadcast_to(grasp.contacts, batch + grasp.contacts.shape[-2:]),
            grasp.normals,
            grasp.com,
            mu=grasp.mu,
            torque_scale=grasp.torque_scale,
        )
    wrench = jnp.broadcast_to(wrench, batch + (6,)).reshape(-1, 6)
    flat = grasp.flatten()
    solver_options.setdefault("max_iter", 100_000)
    options = tuple(sorted(solver_options.items()))
    out = _resist_batch(flat, wrench, options)
    n = grasp.n_contacts
    return ResistResult(
        forces=out.forces.reshape(batch + (n, 3)),
        bound=out.bound.reshape(batch),
        feasible=out.feasible.reshape(batch),
        status=out.status.reshape(batch),
    )
