"""Smoothed Newton descent of the support function on the unit sphere, one start at a time.

The support function ``h(u) = sum_i max(0, c_i . u + ||B_i u||)`` (L-inf; ``max_i`` for L1) is
convex, positively homogeneous and kinked exactly where its minimiser on the sphere lies. The descent
minimises a smooth upper bound of it,

    h_delta(u) = sum_i delta softplus((c_i . u + sqrt(||B_i u||^2 + delta^2)) / delta)

(L1: ``delta logsumexp``), with the width ``delta`` following the current value and shrinking
geometrically (continuation), so that each Newton step sees a function smooth on the scale of the step.

Two details matter on real grasps:

* Preconditioning: torques are about 0.05 of forces on YCB objects (lam = 1), so the descent works in
  ``y`` with ``u = s * y``, ``s = (1, 1, 1, 1/l, 1/l, 1/l)``, ``l`` the rms lever arm.
* The Hessian of a sum of cones is rank deficient (flat along the generators), and its large
  eigenvalues grow like ``1 / delta``. Eigenvalues are floored at a fraction of the current value,
  not of the largest eigenvalue, so flat directions keep a step of the right size as ``delta -> 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgws.support import combine, matrix_values

_STEPS = 2.0 ** -jnp.arange(8)


class DescentOptions(NamedTuple):
    """Static options of the smoothed Newton descent.

    Attributes:
      iterations: Newton steps per start.
      width_start: initial smoothing width, relative to the current value.
      width_end: final smoothing width, relative to the current value.
      floor: eigenvalue floor, relative to the current value.
      max_step: largest step on the sphere (radians, in preconditioned coordinates).
    """

    iterations: int = 40
    width_start: float = 10.0
    width_end: float = 1e-5
    floor: float = 0.3
    max_step: float = 0.5


def smoothed_value(
    u: jax.Array, c: jax.Array, B: jax.Array, width: jax.Array, norm: str
) -> jax.Array:
    """Smooth upper bound ``h_delta(u) >= h(u)`` of the support function (``u``: ``(6,)``)."""
    bu = jnp.einsum("nmk,k->nm", B, u)
    a = c @ u + jnp.sqrt(jnp.sum(bu * bu, axis=-1) + width**2)
    if norm == "linf":
        return width * jnp.sum(jax.nn.softplus(a / width))
    scaled = jnp.concatenate([a / width, jnp.zeros((1,), a.dtype)])
    return width * jax.nn.logsumexp(scaled)


def exact_value(u: jax.Array, c: jax.Array, B: jax.Array, norm: str) -> jax.Array:
    """Exact ``h(u / ||u||)``: the support function at the unit direction of ``u``."""
    return combine(matrix_values(u, c, B), norm) / jnp.linalg.norm(u)


def descend(
    y0: jax.Array,
    c: jax.Array,
    B: jax.Array,
    scale: jax.Array,
    norm: str,
    options: DescentOptions,
) -> jax.Array:
    """Run the continuation from the unit start ``y0`` ``(6,)``; returns the final unit ``y``.

    ``scale``: ``(6,)`` preconditioner ``s`` with ``u = s * y``.
    """

    def exact(y: jax.Array) -> jax.Array:
        return exact_value(scale * y, c, B, norm)

    def smooth(y: jax.Array, width: jax.Array) -> jax.Array:
        u = scale * y
        return smoothed_value(u, c, B, width, norm) / jnp.linalg.norm(u)

    grad = jax.grad(smooth)
    hess = jax.hessian(smooth)
    ratio = (options.width_end / options.width_start) ** (1.0 / max(options.iterations - 1, 1))

    def newton(i: jax.Array, y: jax.Array) -> jax.Array:
        width = options.width_start * ratio**i * exact(y)
        # A zero value means y already certifies Q = 0; keep the width positive for the algebra.
        width = jnp.maximum(width, jnp.finfo(y.dtype).tiny)
        value = smooth(y, width)
        project = jnp.eye(6, dtype=y.dtype) - jnp.outer(y, y)
        g = project @ grad(y, width)
        curvature = project @ hess(y, width) @ project
        lam, vecs = jnp.linalg.eigh(curvature)
        step = -vecs @ ((vecs.T @ g) / jnp.maximum(jnp.abs(lam), options.floor * value))
        length = jnp.linalg.norm(step)
        step = step * jnp.minimum(1.0, options.max_step / jnp.maximum(length, 1e-300))
        trial = y[None] + _STEPS.astype(y.dtype)[:, None] * step[None]
        trial = trial / jnp.linalg.norm(trial, axis=1, keepdims=True)
        values = jax.vmap(lambda t: smooth(t, width))(trial)
        best = jnp.argmin(values)
        better = (values[best] < value) & jnp.all(jnp.isfinite(trial[best]))
        return jnp.where(better, trial[best], y)

    return jax.lax.fori_loop(0, options.iterations, newton, y0)
