"""Candidate directions that seed the exact solver, one grasp at a time.

Random directions in R^6 are poor seeds: the minimum of the support function on the sphere is sharp,
and the minimiser sits where several contacts are exactly on a kink. Measured on YCB grasps, it is
almost always close to a *screw about a contact*: a direction under which contact ``k`` sees
``v_k ~ 0``, i.e. ``u = (-e x r_k, e)`` for a unit axis ``e`` (the lever arms ``r`` already carry the
torque scale). Often it is *exactly* the screw about the line through two contacts
(``e`` parallel to ``r_l - r_k``: ``v_k = v_l = 0``). The candidates here are those two families plus a
few random directions; the caller ranks them by the exact support value.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=16)
def _sphere_points(count: int, dim: int, seed: int) -> np.ndarray:
    """``(count, dim)`` fixed unit vectors: a Fibonacci lattice on S^2, Gaussian draws otherwise."""
    if dim == 3:
        i = np.arange(count) + 0.5
        z = 1.0 - 2.0 * i / count
        phi = np.pi * (1.0 + 5**0.5) * i
        rho = np.sqrt(1.0 - z**2)
        return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    x = np.random.default_rng(seed).normal(size=(count, dim))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def screw(axis: jax.Array, arm: jax.Array) -> jax.Array:
    """``(6,)`` direction of a rotation about ``axis`` ``(3,)`` through the point at lever ``arm``."""
    return jnp.concatenate([-jnp.cross(axis, arm), axis])


def pair_axes(arms: jax.Array) -> jax.Array:
    """``(n (n - 1), 6)`` screws about the lines through every pair of contacts (both senses)."""
    n = arms.shape[0]
    i, j = np.triu_indices(n, 1)
    axis = arms[j] - arms[i]
    length = jnp.sqrt(jnp.sum(axis**2, axis=-1, keepdims=True))
    # Coincident contacts have no line through them: any axis through the point will do.
    fallback = jnp.zeros_like(axis).at[:, 0].set(1.0)
    ok = length > 1e-12 * (1.0 + jnp.max(jnp.abs(arms)))
    axis = jnp.where(ok, axis / jnp.where(ok, length, 1.0), fallback)
    axes = jnp.concatenate([axis, -axis])
    through = jnp.concatenate([arms[i], arms[i]])
    return jax.vmap(screw)(axes, through)


def lattice_axes(count: int, dtype: jnp.dtype) -> jax.Array:
    """``(count, 3)`` unit axes of the contact screws: a fixed lattice on the sphere."""
    return jnp.asarray(_sphere_points(count, 3, 0), dtype=dtype)


def screw_products(rows: jax.Array, arm: jax.Array, axes: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``a . u`` ``(count, r)`` for every row ``a`` of ``rows`` ``(r, 6)`` and every screw
    ``u = screw(e, arm)`` with ``e`` in ``axes`` ``(count, 3)``, and ``||u||`` ``(count,)``.

    With ``a = (a_f, a_t)``: ``a . u = e . (a_t - arm x a_f)``, so no screw is formed: each
    product is a 3-term dot product with a fixed axis (half the multiplications of scoring the
    6-vectors). ``||u||^2 = 1 + ||arm||^2 - (e . arm)^2`` for a unit ``e``.
    """
    w = rows[:, 3:] - jnp.cross(arm, rows[:, :3])
    products = sum(axes[:, k : k + 1] * w[None, :, k] for k in range(3))
    along = jnp.sum(axes * arm, axis=-1)
    return products, jnp.sqrt(1.0 + jnp.sum(arm * arm) - along**2)


def random_directions(count: int, dtype: jnp.dtype) -> jax.Array:
    """``(count, 6)`` fixed random unit directions (the same for every grasp: no key needed)."""
    return jnp.asarray(_sphere_points(count, 6, 1), dtype=dtype)
