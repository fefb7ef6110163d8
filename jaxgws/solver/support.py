"""Support values and support points of the grasp wrench space, one grasp at a time.

For a direction ``u = (u_f, u_t)`` in R^6, contact ``i`` sees the force direction
``v_i = u_f + lam * (u_t x r_i)`` with ``r_i = p_i - com``: a force ``f`` at contact ``i`` has wrench
``(f, lam r_i x f)`` and ``u . w = v_i . f``. Over the truncated Coulomb cone
``{||f_t|| <= mu f_n, f_n <= 1}`` the largest value is attained on the base circle, and

    a_i(u) = n_i . v_i + mu ||v_i - (n_i . v_i) n_i||,      h_i(u) = max(0, a_i(u)).

A soft finger adds a torsional moment ``tau`` about ``n_i`` with the elliptic cone
``||f_t||^2 / mu^2 + tau^2 / gamma^2 <= f_n^2``; its wrench is ``(f, lam (r_i x f + tau n_i))`` and

    a_i(u) = n_i . v_i + || (mu v_t, gamma lam (u_t . n_i)) ||.

The support function of the L-inf set (Minkowski sum) is ``sum_i h_i``, of the L1 set (hull of the
union) ``max_i h_i``. Every function here takes one grasp (``contacts``: ``(n, 3)``); batch with vmap.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxgws.grasp import Grasp, tangent_frame
from jaxgws.solver.norms import HARD, LINF, ContactModel, Norm, as_norm
from jaxgws.solver.numerics import safe_norm


def lever_arms(grasp: Grasp) -> jax.Array:
    """``(n, 3)`` scaled lever arms ``lam (p_i - com)``."""
    return grasp.torque_scale * (grasp.contacts - grasp.com)


def contact_parts(u: jax.Array, grasp: Grasp) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Normal part ``(n,)``, tangential part ``(n, 3)`` of ``v_i`` and the torsion term ``(n,)``.

    The torsion term is ``gamma lam (u_t . n_i)`` (zero for hard fingers).
    """
    arms = lever_arms(grasp)
    v = u[:3] + jnp.cross(u[3:], arms)
    vn = jnp.sum(v * grasp.normals, axis=-1)
    vt = v - vn[:, None] * grasp.normals
    twist = grasp.torsion * grasp.torque_scale * (grasp.normals @ u[3:])
    return vn, vt, twist


def contact_matrices(grasp: Grasp, model: ContactModel = HARD) -> tuple[jax.Array, jax.Array]:
    """The linear maps behind the contact values: ``a_i(u) = c_i . u + ||B_i u||``.

    ``c_i = (n_i, lam r_i x n_i)`` is the wrench of a unit normal force; the rows of ``B_i`` are the
    wrenches of the tangential forces ``mu t_1``, ``mu t_2`` (and, for soft fingers, of the torsional
    moment ``gamma n_i``). Returns ``c``: ``(n, 6)`` and ``B``: ``(n, m, 6)`` with ``m = 2`` (hard) or
    ``3`` (soft, ``model``). Built once per grasp: the solver's inner loop is two small products.
    """
    arms = lever_arms(grasp)
    normals = grasp.normals
    t1, t2 = jax.vmap(tangent_frame)(normals)
    c = jnp.concatenate([normals, jnp.cross(arms, normals)], axis=-1)
    return c, jnp.stack(model.tangential_rows(grasp, arms, t1, t2), axis=1)


def matrix_values(u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """``(n,)`` contact values ``c_i . u + ||B_i u||`` from :func:`contact_matrices`."""
    # Products written as multiply-and-sum: XLA fuses them, where batched small dots become one
    # library call per batch row on CPU.
    return jnp.sum(c * u, axis=-1) + safe_norm(jnp.sum(B * u, axis=-1))


def contact_values(u: jax.Array, grasp: Grasp) -> jax.Array:
    """``(n,)`` values ``a_i(u)`` (may be negative); ``u``: ``(6,)``."""
    vn, vt, twist = contact_parts(u, grasp)
    tangential = jnp.concatenate([grasp.mu * vt, twist[:, None]], axis=-1)
    return vn + safe_norm(tangential)


def support_value(u: jax.Array, grasp: Grasp, norm: str | Norm = LINF) -> jax.Array:
    """Scalar support function ``h(u)`` of the grasp wrench space (``u`` need not be unit)."""
    return as_norm(norm).combine(contact_values(u, grasp))


def support_forces(
    u: jax.Array, grasp: Grasp, norm: str | Norm = LINF
) -> tuple[jax.Array, jax.Array]:
    """Contact forces ``(n, 3)`` and torsional moments ``(n,)`` of a support point in direction u.

    Each active contact pushes with unit normal force on its cone's base circle toward the tangential
    part of ``v_i``; inactive contacts (``a_i <= 0``) push nothing. For L1 only the best contact acts.
    Where ``v_t = 0`` any base-circle point is a maximiser; the centre is returned.
    """
    vn, vt, twist = contact_parts(u, grasp)
    tangential = jnp.concatenate([grasp.mu * vt, twist[:, None]], axis=-1)
    size = safe_norm(tangential)
    direction = jnp.where(
        size[:, None] > 0, tangential / jnp.where(size > 0, size, 1.0)[:, None], 0.0
    )
    scale = as_norm(norm).active(vn + size).astype(u.dtype)
    forces = scale[:, None] * (grasp.normals + grasp.mu * direction[:, :3])
    safe_torsion = jnp.where(grasp.torsion > 0, grasp.torsion, 1.0)
    moments = scale * jnp.where(grasp.torsion > 0, safe_torsion * direction[:, 3], 0.0)
    return forces, moments


def wrench(forces: jax.Array, moments: jax.Array, grasp: Grasp) -> jax.Array:
    """Total wrench ``(6,)`` of contact forces ``(n, 3)`` and torsional moments ``(n,)``."""
    arms = lever_arms(grasp)
    torque = jnp.sum(jnp.cross(arms, forces), axis=0)
    torque = torque + grasp.torque_scale * jnp.sum(moments[:, None] * grasp.normals, axis=0)
    return jnp.concatenate([jnp.sum(forces, axis=0), torque])
