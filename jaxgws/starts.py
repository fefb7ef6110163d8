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


def contact_screws(arms: jax.Array, count: int) -> jax.Array:
    """``(n, count, 6)`` screws about each contact, axes on a fixed lattice of ``count`` points."""
    axes = jnp.asarray(_sphere_points(count, 3, 0), dtype=arms.dtype)
    return jax.vmap(lambda arm: jax.vmap(lambda e: screw(e, arm))(axes))(arms)


def random_directions(count: int, dtype: jnp.dtype) -> jax.Array:
    """``(count, 6)`` fixed random unit directions (the same for every grasp: no key needed)."""
    return jnp.asarray(_sphere_points(count, 6, 1), dtype=dtype)
