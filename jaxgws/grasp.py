"""Grasp arrays, their validation at the Python boundary, and contact frames.

Every public entry point turns user input into a :class:`Grasp` with :func:`make_grasp`. Shapes,
dtypes and option values are checked there; values (NaN, zero normals, ``mu <= 0``) are checked only
when the input is concrete, so that the same functions stay usable under ``jit``/``grad``, where
nothing may raise on a traced value.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

ArrayLike = Any


class Grasp(NamedTuple):
    """A batch of grasps with batch shape ``B = (...)`` and ``n`` contacts each.

    Attributes:
      contacts: ``B + (n, 3)`` contact points (m).
      normals: ``B + (n, 3)`` unit normals pointing **into** the object.
      com: ``B + (3,)`` centre of mass (m).
      mu: ``B`` Coulomb friction coefficient (> 0).
      torque_scale: ``B`` torque scale lam (1/m) of the wrench ``(f, lam (p - com) x f)``.
      torsion: ``B`` torsional friction coefficient gamma (m) of soft fingers; 0 for hard ones.
    """

    contacts: jax.Array
    normals: jax.Array
    com: jax.Array
    mu: jax.Array
    torque_scale: jax.Array
    torsion: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.contacts.shape[:-2])

    @property
    def n_contacts(self) -> int:
        return int(self.contacts.shape[-2])

    def flatten(self) -> Grasp:
        """The same grasps with the batch flattened to one axis of size ``prod(B)``."""
        n = self.n_contacts
        return Grasp(
            self.contacts.reshape(-1, n, 3),
            self.normals.reshape(-1, n, 3),
            self.com.reshape(-1, 3),
            self.mu.reshape(-1),
            self.torque_scale.reshape(-1),
            self.torsion.reshape(-1),
        )


def check_option(name: str, value: object, allowed: Sequence[str]) -> str:
    """Return ``value`` if it is one of ``allowed``, else raise a ``ValueError`` naming ``name``."""
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    return value


def _concrete(x: ArrayLike) -> np.ndarray | None:
    """``x`` as a NumPy array, or None when it is traced (no value checks possible)."""
    if isinstance(x, jax.core.Tracer):
        return None
    return np.asarray(x)


_HALF = (jnp.float16, jnp.bfloat16)


def _as_float_array(name: str, x: ArrayLike) -> jax.Array:
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a numeric array, got {type(x).__name__}")
    if isinstance(x, (list, tuple)) and any(
        isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x)
    ):
        x = jnp.stack([jnp.asarray(v) for v in x])  # traced entries (a list built under jit)
    elif isinstance(x, (list, tuple)):
        kind = type(x).__name__
        # Nested sequences of numbers, as NumPy reads them (ragged or non-numeric ones fail here).
        try:
            x = np.asarray(x)
        except ValueError as err:
            raise TypeError(f"{name} must be a numeric array, got a ragged {kind}") from err
        if x.dtype == object or x.dtype.kind in "USV":
            raise TypeError(f"{name} must be a numeric array, got a {kind} of {x.dtype}")
        if x.dtype == np.float64:
            x = x.astype(jnp.result_type(float))  # Python floats follow JAX's default float
    try:
        dtype = jnp.result_type(x)
    except TypeError as err:
        raise TypeError(f"{name} must be a numeric array, got {type(x).__name__}") from err
    if dtype == jnp.bool_ or jnp.issubdtype(dtype, jnp.complexfloating):
        raise TypeError(f"{name} must be real floating point, got dtype {dtype}")
    if not (jnp.issubdtype(dtype, jnp.floating) or jnp.issubdtype(dtype, jnp.integer)):
        raise TypeError(f"{name} must be real floating point, got dtype {dtype}")
    if dtype in _HALF:
        # Half precision rounds a_i's cancelling terms to ~1e-3 relative: Q and its flag are noise.
        raise TypeError(
            f"{name} has dtype {dtype}; half precision is not supported, use float32 or float64"
        )
    return jnp.asarray(
        x, dtype=jnp.result_type(float) if jnp.issubdtype(dtype, jnp.integer) else dtype
    )


def _check_finite(name: str, x: ArrayLike) -> None:
    v = _concrete(x)
    if v is not None and not np.all(np.isfinite(v)):
        raise ValueError(f"{name} contains NaN or inf")


def _check_positive(name: str, x: ArrayLike, *, allow_zero: bool) -> None:
    v = _concrete(x)
    if v is None:
        return
    bad = v < 0 if allow_zero else v <= 0
    if np.any(bad):
        rel = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {rel}, got {np.asarray(v)[bad].ravel()[0]!r}")


def make_grasp(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    torque_scale: ArrayLike = 1.0,
    torsion: ArrayLike = 0.0,
) -> Grasp:
    """Validate user input and broadcast it to one batch shape.

    Every array argument may be a NumPy or JAX array, a scalar or a (nested) list or tuple.

    Args:
      contacts: ``(..., n, 3)`` contact points, ``n >= 2``.
      normals: ``(..., n, 3)`` inward normals (any non-zero length; normalised here).
      com: ``(3,)`` or ``(..., 3)`` centre of mass.
      mu: scalar or batch-shaped friction coefficient, ``> 0``.
      torque_scale: scalar or batch-shaped, ``>= 0``.
      torsion: scalar or batch-shaped, ``>= 0``.

    Raises:
      TypeError: non-numeric, boolean, complex or half-precision (float16, bfloat16) input.
      ValueError: wrong shapes, NaN/inf, zero normals, out-of-range coefficients.
    """
    contacts = _as_float_array("contacts", contacts)
    normals = _as_float_array("normals", normals)
    com = _as_float_array("com", com)
    mu = _as_float_array("mu", mu)
    torque_scale = _as_float_array("torque_scale", torque_scale)
    torsion = _as_float_array("torsion", torsion)
    # The geometry decides the dtype; the coefficients follow it.
    dtype = jnp.result_type(contacts, normals, com)

    if contacts.ndim < 2 or contacts.shape[-1] != 3:
        raise ValueError(f"contacts must have shape (..., n, 3), got {contacts.shape}")
    if contacts.shape[-2] < 2:
        raise ValueError(f"contacts must hold at least 2 contacts, got n = {contacts.shape[-2]}")
    if normals.ndim < 2 or normals.shape[-1] != 3:
        raise ValueError(f"normals must have shape (..., n, 3), got {normals.shape}")
    if normals.shape[-2] != contacts.shape[-2]:
        raise ValueError(
            f"normals must have one row per contact: contacts {contacts.shape}, "
            f"normals {normals.shape}"
        )
    if com.ndim < 1 or com.shape[-1] != 3:
        raise ValueError(f"com must have shape (3,) or (..., 3), got {com.shape}")

    shapes = {
        "contacts": contacts.shape[:-2],
        "normals": normals.shape[:-2],
        "com": com.shape[:-1],
        "mu": mu.shape,
        "torque_scale": torque_scale.shape,
        "torsion": torsion.shape,
    }
    try:
        batch = np.broadcast_shapes(*shapes.values())
    except ValueError as err:
        desc = ", ".join(f"{k} {v}" for k, v in shapes.items())
        raise ValueError(f"batch shapes do not broadcast: {desc}") from err

    for name, x in (
        ("contacts", contacts),
        ("normals", normals),
        ("com", com),
        ("mu", mu),
        ("torque_scale", torque_scale),
        ("torsion", torsion),
    ):
        _check_finite(name, x)
    _check_positive("mu", mu, allow_zero=False)
    _check_positive("torque_scale", torque_scale, allow_zero=True)
    _check_positive("torsion", torsion, allow_zero=True)
    nv = _concrete(normals)
    if nv is not None and np.any(np.linalg.norm(nv, axis=-1) <= 1e-12):
        raise ValueError("normals contains a zero-length normal")

    n = contacts.shape[-2]
    # Normalise with a floor so that traced zero normals give finite values and gradients.
    length = jnp.sqrt(jnp.maximum(jnp.sum(normals**2, axis=-1, keepdims=True), 1e-30))
    normals = normals / length

    def cast(x: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        return jnp.broadcast_to(x.astype(dtype), shape)

    return Grasp(
        contacts=cast(contacts, batch + (n, 3)),
        normals=cast(normals, batch + (n, 3)),
        com=cast(com, batch + (3,)),
        mu=cast(mu, batch),
        torque_scale=cast(torque_scale, batch),
        torsion=cast(torsion, batch),
    )


def tangent_frame(normal: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Two unit tangents ``(t1, t2)`` with ``(t1, t2, normal)`` right-handed; ``normal``: ``(3,)``.

    Uses the branch-free construction of Duff et al. (2017): a sign switch on ``n_z`` keeps it well
    defined for every unit normal.
    """
    x, y, z = normal[0], normal[1], normal[2]
    s = jnp.where(z >= 0, 1.0, -1.0).astype(normal.dtype)
    a = -1.0 / (s + z)
    b = x * y * a
    t1 = jnp.stack([1.0 + s * x * x * a, s * b, -s * x])
    t2 = jnp.stack([b, s + y * y * a, -y])
    return t1, t2


def contact_frames(normals: jax.Array) -> jax.Array:
    """``(n, 3, 3)`` contact frames ``R_i = [t1_i, t2_i, n_i]`` (columns) for ``normals`` ``(n, 3)``."""
    t1, t2 = jax.vmap(tangent_frame)(normals)
    return jnp.stack([t1, t2, normals], axis=-1)


def skew(r: jax.Array) -> jax.Array:
    """``(..., 3, 3)`` cross-product matrices: ``skew(r) @ f = r x f``."""
    z = jnp.zeros_like(r[..., 0])
    x, y, w = r[..., 0], r[..., 1], r[..., 2]
    return jnp.stack(
        [jnp.stack([z, -w, y], -1), jnp.stack([w, z, -x], -1), jnp.stack([-y, x, z], -1)], -2
    )
