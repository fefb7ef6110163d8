"""The convex set ``C`` of the conic solver (:mod:`jaxgws.paper.conic`): its static structure
and traced data, closed-form projections, support function, recession cone and equilibration."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgws.solver.numerics import safe_norm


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


# ----------------------------------------------------------------------------------------------
# Cone projections (closed form), support functions.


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
    s = safe_norm(yt)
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
        g = blk[:, -1] + mu * safe_norm(blk[:, :-1])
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
