"""Exact Ferrari–Canny quality ``Q = min over ||u|| = 1 of h(u)``, batched and differentiable.

The solver, for one grasp (vmapped over the batch):

1. *Seeds* (:mod:`jaxgws.starts`): screws about every contact and about every pair of contacts,
   plus random directions, ranked by the exact support value.
2. *Descent* (:mod:`jaxgws.descent`): preconditioned, smoothed Newton with continuation from the
   best seeds in parallel.
3. *Polish* (:mod:`jaxgws.polish`): an active-set Newton solve of the optimality system that lands
   on the kinked minimiser exactly. With concrete inputs the best descent result is polished with
   one state tolerance after another until a polish lands on a KKT point; only the grasps where
   none does run every polish (:func:`polish_schedule`). Traced inputs run every polish.

Every candidate direction met on the way is scored with the exact support function and the lowest
wins, so the returned ``q = h(u)`` is always an upper bound on the true Q, attained to rounding when
the minimiser was found. By Danskin's theorem the gradient of Q with respect to the grasp is the
gradient of ``h(u*)`` with ``u*`` held fixed: the solve runs under ``stop_gradient`` and the final
value is re-evaluated differentiably, so ``jax.grad`` needs no differentiation through iterations.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws import starts
from jaxgws.descent import DescentOptions, descend, descend_steps, exact_value
from jaxgws.grasp import CONTACT_MODELS, NORMS, ArrayLike, Grasp, check_option, make_grasp
from jaxgws.polish import multipliers, polish, polish_certified
from jaxgws.support import combine, contact_matrices, lever_arms, matrix_values, safe_norm
from jaxgws.xla_options import options_for

METHODS = ("exact", "cbf", "qhull")


class SolverOptions(NamedTuple):
    """Static options of the exact solver (hashable: changing them recompiles).

    Attributes:
      random_directions: random seeds scored per grasp.
      screw_axes: axes per contact for the contact-screw seeds.
      screw_starts: seeds kept per contact from its best screws.
      random_starts: seeds kept from the best random directions.
      descent_starts: descents run from the best seeds (all pair screws are seeds too).
      descent: options of the smoothed Newton descent.
      merge_at: descent steps after which the staged solve (concrete inputs) merges starts: a
        start that lies within ``merge_distance`` (in preconditioned unit coordinates) of a
        better-seeded start of its grasp is dropped, since from there on the two follow the same
        path. Traced inputs descend every start to the end.
      merge_distance: see ``merge_at``.
      polish_candidates: best descent results that are polished.
      polish_thresholds: state-detection tolerances tried for each polished candidate.
      polish_iterations: damped Newton steps of each polish.
      force_closure_tol: Q at or below this (in units of unit normal force) is reported as 0; so is
        Q within the dtype's rounding of the support function's terms (:func:`rounding_level`).
    """

    random_directions: int = 256
    screw_axes: int = 256
    screw_starts: int = 2
    random_starts: int = 2
    descent_starts: int = 12
    descent: DescentOptions = DescentOptions()
    merge_at: tuple[int, ...] = (10, 15, 20, 25)
    merge_distance: float = 1e-4
    polish_candidates: int = 3
    polish_thresholds: tuple[float, ...] = (0.3, 0.1, 0.03, 0.003)
    polish_iterations: int = 6
    force_closure_tol: float = 1e-12


class QualityResult(NamedTuple):
    """Ferrari–Canny quality of a batch of grasps with batch shape ``B``.

    Attributes:
      q: ``B`` quality Q (0 when not force closure).
      direction: ``B + (6,)`` unit direction ``u*`` with ``h(u*) = Q``: the normal of the wrench-space
        facet nearest to the origin (all zeros for methods that do not provide one).
      force_closure: ``B`` whether the grasp is force closure (``Q > 0``).
    """

    q: jax.Array
    direction: jax.Array
    force_closure: jax.Array


# A Q within this many units of the dtype's rounding of h's terms is noise, not force closure:
# float32 left Q of 1e-11 .. 6e-9 on grasps that are not force closure.
ROUNDING_UNITS = 16.0


def rounding_level(u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """Scalar: ``ROUNDING_UNITS`` rounding units of the dtype times the size of the terms of ``h(u)``,
    ``sum_i sum_k |c_ik u_k| + |B_ijk u_k|`` (``u``: ``(6,)``; :func:`contact_matrices`' ``c``, ``B``).

    A computed ``h(u)`` at or below it cannot be told from 0: the products that make up each
    contact value round to this order whatever the torque scale or the object size.
    """
    terms = jnp.sum(jnp.abs(c * u)) + jnp.sum(jnp.abs(B * u))
    return ROUNDING_UNITS * jnp.finfo(u.dtype).eps * terms


def _above_rounding(q: jax.Array, u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """``q`` where it exceeds :func:`rounding_level` at ``u``, else 0."""
    return jnp.where(q > rounding_level(u, c, B), q, 0.0)


def _precondition(arms: jax.Array) -> jax.Array:
    """``(6,)`` scale ``s`` with ``u = s * y``: torque coordinates scaled by the rms lever arm."""
    length = jnp.sqrt(jnp.mean(jnp.sum(arms**2, axis=-1)))
    length = jnp.where(length > 0, length, 1.0)
    return jnp.concatenate([jnp.ones(3, arms.dtype), jnp.full(3, 1.0 / length, arms.dtype)])


def _unit(x: jax.Array) -> jax.Array:
    """Rows of ``x`` ``(..., 6)`` scaled to unit length (a zero row becomes ``e_1``)."""
    length = jnp.linalg.norm(x, axis=-1, keepdims=True)
    ok = length > 0
    return jnp.where(ok, x / jnp.where(ok, length, 1.0), jnp.eye(6, dtype=x.dtype)[0])


def _lowest(values: jax.Array, k: int) -> jax.Array:
    """Indices ``(k,)`` of the ``k`` lowest of ``values`` ``(m,)``, lowest first (ties: lower index).

    Repeated argmins rather than ``lax.top_k``: XLA's SPMD partitioner gathers the whole batch
    before a batched sort or top-k, so a caller's ``jit`` over batch-sharded grasps would not stay
    data parallel; an argmin partitions along the batch like any reduction. ``k`` is small here,
    and on CPU the seed stage runs twice as fast as with ``top_k`` (measured on 1,024 drill grasps).
    """
    big = jnp.finfo(values.dtype).max
    values = jnp.where(jnp.isfinite(values), jnp.minimum(values, big), big)
    index = jnp.arange(values.shape[0])
    picked = []
    for _ in range(k):
        # argmin as two plain reductions: XLA's CPU code for the variadic (value, index) reduce
        # of argmin is several times slower.
        i = jnp.min(jnp.where(values == jnp.min(values), index, values.shape[0]))
        picked.append(i)
        values = values.at[i].set(jnp.inf)  # above ``big``: never picked again while others remain
    return jnp.stack(picked)


def _best(directions: jax.Array, c: jax.Array, B: jax.Array, norm: str, k: int) -> jax.Array:
    """The ``k`` directions ``(k, 6)`` of ``directions`` ``(m, 6)`` with the lowest exact value."""
    values = jax.vmap(lambda u: exact_value(u, c, B, norm))(directions)
    return directions[_lowest(values, min(k, directions.shape[0]))]


def seed_directions(grasp: Grasp, norm: str, soft: bool, options: SolverOptions) -> jax.Array:
    """Candidate directions ``(k, 6)`` for ONE grasp: pair screws, best contact screws, best randoms.

    ``k = n (n - 1) + n * screw_starts + random_starts``.
    """
    c, B = contact_matrices(grasp, soft=soft)
    arms = lever_arms(grasp)
    randoms = starts.random_directions(options.random_directions, c.dtype)
    axes = starts.lattice_axes(options.screw_axes, c.dtype)
    rows, n = jnp.concatenate([c, B.reshape(-1, 6)]), c.shape[0]

    def best_screws(arm: jax.Array) -> jax.Array:
        """The best ``screw_starts`` unit screws about the contact at lever ``arm``."""
        products, size = starts.screw_products(rows, arm, axes)
        values = products[:, :n] + safe_norm(products[:, n:].reshape(axes.shape[0], n, -1))
        h = jax.vmap(lambda v: combine(v, norm))(values) / size
        picked = _lowest(h, min(options.screw_starts, axes.shape[0]))
        return _unit(jax.vmap(lambda e: starts.screw(e, arm))(axes[picked]))

    return jnp.concatenate(
        [
            _unit(starts.pair_axes(arms)),
            jax.vmap(best_screws)(arms).reshape(-1, 6),
            _best(randoms, c, B, norm, options.random_starts),
        ]
    )


def _start_order(values: jax.Array, options: SolverOptions) -> jax.Array:
    """Indices ``(S,)`` of the seeds the descents start from, by their exact ``values`` ``(k,)``,
    best first; the descents run in ``y = u / s`` (``_unit(seeds[order] / scale)``)."""
    return _lowest(values, min(options.descent_starts, values.shape[0]))


def pick_candidates(
    grasp: Grasp, seeds: jax.Array, y: jax.Array, norm: str, soft: bool, options: SolverOptions
) -> jax.Array:
    """The directions to polish ``(p, 6)``, the best first, among ``seeds`` ``(k, 6)`` and the
    descended ``y`` ``(S, 6)`` (preconditioned; a non-finite row is a dropped start)."""
    c, B = contact_matrices(grasp, soft=soft)
    scale = _precondition(lever_arms(grasp))
    kept = jnp.all(jnp.isfinite(y), axis=-1, keepdims=True)
    found = jnp.concatenate([seeds, jnp.where(kept, _unit(scale * y), jnp.nan)])
    return _best(found, c, B, norm, options.polish_candidates)


def descend_candidates(
    grasp: Grasp, seeds: jax.Array, norm: str, soft: bool, options: SolverOptions
) -> jax.Array:
    """Descend from the best of ``seeds`` ``(k, 6)``; the directions to polish ``(p, 6)``, the best
    direction met first (``p = polish_candidates``)."""
    c, B = contact_matrices(grasp, soft=soft)
    scale = _precondition(lever_arms(grasp))
    values = jax.vmap(lambda u: exact_value(u, c, B, norm))(seeds)
    y0 = _unit(seeds[_start_order(values, options)] / scale)
    y = jax.vmap(lambda y0: descend(y0, c, B, scale, norm, options.descent))(y0)
    return pick_candidates(grasp, seeds, y, norm, soft, options)


def _value_or_inf(u: jax.Array, c: jax.Array, B: jax.Array, norm: str) -> jax.Array:
    v = exact_value(u, c, B, norm)
    return jnp.where(jnp.isfinite(v), v, jnp.inf)


BEST, LAST = -1, -2  # polish sources besides the candidates: the best point so far, the last result


def polish_schedule(candidates: int, options: SolverOptions) -> tuple[tuple[int, float, bool], ...]:
    """The solver's polishes as ``(source, threshold, local)``, in order.

    Every candidate (``source`` its index, best first) with every threshold, then two polishes with
    contact-relative tolerances (``local``), the first from the best point so far, the second from
    the first's result: they land grasps at the boundary of force closure (tiny h, all contacts
    nearly hinged) on h = 0 exactly. The first rounds (candidate 0 with each threshold) are the
    ones the staged solve runs until a KKT point.
    """
    rounds = [(k, t, False) for k in range(candidates) for t in options.polish_thresholds]
    return (*rounds, (BEST, 0.01, True), (LAST, 0.01, True))


def polish_rounds(
    grasp: Grasp,
    polish_from: jax.Array,
    best: jax.Array,
    norm: str,
    soft: bool,
    options: SolverOptions,
) -> jax.Array:
    """Every polish of :func:`polish_schedule` from ``polish_from`` ``(p, 6)``; the best of them
    and ``best``."""
    c, B = contact_matrices(grasp, soft=soft)
    # One after another in a single scan, so that one polish body is compiled (two copies, for the
    # parallel polishes and the edge polishes, cost 2 s more to compile; the parallel width gained
    # no speed).
    source, threshold, local = zip(*polish_schedule(polish_from.shape[0], options), strict=True)

    def one_round(carry, x):
        best, best_value, last = carry
        source, threshold, local = x
        candidate = polish_from[jnp.maximum(source, 0)]
        u0 = jnp.where(source >= 0, candidate, jnp.where(source == BEST, best, last))
        u = polish(u0, c, B, norm, threshold, options.polish_iterations, local=local)
        v = _value_or_inf(u, c, B, norm)
        better = v < best_value
        return (jnp.where(better, u, best), jnp.where(better, v, best_value), u), None

    xs = (jnp.asarray(source), jnp.asarray(threshold, c.dtype), jnp.asarray(local))
    start = (best, _value_or_inf(best, c, B, norm), best)
    (best, _, _), _ = jax.lax.scan(one_round, start, xs)
    return best


def refine_direction(
    grasp: Grasp, seeds: jax.Array, norm: str, soft: bool, options: SolverOptions
) -> jax.Array:
    """Descend from the best of ``seeds`` ``(k, 6)`` and polish; the best unit direction ``(6,)``."""
    polish_from = descend_candidates(grasp, seeds, norm, soft, options)
    return polish_rounds(grasp, polish_from, polish_from[0], norm, soft, options)


def solve_direction(grasp: Grasp, norm: str, soft: bool, options: SolverOptions) -> jax.Array:
    """The minimising unit direction ``(6,)`` for ONE grasp (``contacts``: ``(n, 3)``)."""
    return refine_direction(grasp, seed_directions(grasp, norm, soft, options), norm, soft, options)


def _finish_one(grasp: Grasp, u: jax.Array, norm: str, soft: bool, options: SolverOptions):
    """``(q, u, closure)`` at the direction ``u``, with the envelope-theorem gradient of q."""
    u = jax.lax.stop_gradient(u)
    c, B = contact_matrices(grasp, soft=soft)
    q = combine(matrix_values(u, c, B), norm)
    # Envelope theorem: dQ = u* . dg with the contact forces of the optimal subgradient held fixed
    # (q = u* . g at the optimum). Differentiating h itself would be wrong at the kinks where the
    # minimiser sits: a hinged contact contributes a share s_i in [0, 1], not 0 or 1.
    s, tau = jax.lax.stop_gradient(multipliers(u, c, B, norm))
    lagrangian = u @ (jnp.sum(s[:, None] * c, axis=0) + jnp.einsum("nmk,nm->k", B, tau))
    q = jax.lax.stop_gradient(q) + (lagrangian - jax.lax.stop_gradient(lagrangian))
    closure = (q > options.force_closure_tol) & (q > rounding_level(u, c, B))
    return jnp.where(closure, q, 0.0), u, closure


def _quality_one(grasp: Grasp, norm: str, soft: bool, options: SolverOptions):
    return _finish_one(grasp, solve_direction(grasp, norm, soft, options), norm, soft, options)


def _quality_batch(grasp: Grasp, norm: str, soft: bool, options: SolverOptions):
    """The whole solve in one program (used when the inputs are traced: grad, jit, vmap)."""
    return jax.vmap(lambda g: _quality_one(g, norm, soft, options))(grasp)


def _seed_batch(grasp: Grasp, norm: str, soft: bool, options: SolverOptions):
    """Seeds ``(b, k, 6)``, the best one ``(b, 6)`` and its exact value ``(b,)``, and the descents'
    starts ``(b, S, 6)`` (preconditioned)."""

    def one(g: Grasp):
        seeds = seed_directions(g, norm, soft, options)
        c, B = contact_matrices(g, soft=soft)
        values = jax.vmap(lambda u: exact_value(u, c, B, norm))(seeds)
        order = _start_order(values, options)  # its first is the best seed
        y0 = _unit(seeds[order] / _precondition(lever_arms(g)))
        best = seeds[order[0]]
        # A best seed at rounding level certifies Q = 0: the grasp skips the descent.
        return (
            seeds,
            best,
            _above_rounding(combine(matrix_values(best, c, B), norm), best, c, B),
            y0,
        )

    return jax.vmap(one)(grasp)


def _descent_batch(
    grasp: Grasp,
    y: jax.Array,
    level: jax.Array,
    span: jax.Array,
    norm: str,
    soft: bool,
    options: SolverOptions,
):
    """Descent steps ``span[0, 0]`` to ``span[0, 1] - 1`` (``span``: ``(b, 2)``, all rows equal)
    of one start ``y`` ``(b, 6)`` at continuation ``level`` ``(b,)`` per row (``grasp``: the
    start's grasp, one row per start): the new ``y`` and ``level``."""
    # One step range for the whole call: the loop's trip count stays a scalar.
    start, stop = span[0, 0], span[0, 1]

    def one(g: Grasp, y: jax.Array, level: jax.Array):
        c, B = contact_matrices(g, soft=soft)
        scale = _precondition(lever_arms(g))
        return descend_steps(y, level, c, B, scale, norm, options.descent, start, stop - start)

    return jax.vmap(one)(grasp, y, level)


def _candidates_batch(
    grasp: Grasp, seeds: jax.Array, y: jax.Array, norm: str, soft: bool, options: SolverOptions
):
    """Directions to polish ``(b, p, 6)``, best first, from the seeds and the descended ``y``
    ``(b, S, 6)``, and the best's value ``(b,)``."""

    def one(g: Grasp, s: jax.Array, y: jax.Array):
        polish_from = pick_candidates(g, s, y, norm, soft, options)
        c, B = contact_matrices(g, soft=soft)
        return polish_from, _value_or_inf(polish_from[0], c, B, norm)

    return jax.vmap(one)(grasp, seeds, y)


def _polish_batch(
    grasp: Grasp,
    u0: jax.Array,
    threshold: jax.Array,
    local: jax.Array,
    norm: str,
    soft: bool,
    options: SolverOptions,
):
    """One polish per grasp from ``u0`` ``(b, 6)`` with per-grasp ``threshold`` and ``local``
    ``(b,)``: the direction, its value and whether it is a KKT point."""

    def one(g: Grasp, u0: jax.Array, t: jax.Array, local: jax.Array):
        c, B = contact_matrices(g, soft=soft)
        u, kkt = polish_certified(u0, c, B, norm, t, options.polish_iterations, local)
        return u, _value_or_inf(u, c, B, norm), kkt

    return jax.vmap(one)(grasp, u0, threshold, local)


def _value_batch(grasp: Grasp, u: jax.Array, norm: str, soft: bool) -> jax.Array:
    def one(g: Grasp, u: jax.Array) -> jax.Array:
        c, B = contact_matrices(g, soft=soft)
        return _above_rounding(combine(matrix_values(u, c, B), norm), u, c, B)

    return jax.vmap(one)(grasp, u)


_STATIC = ("norm", "soft", "options")
_STAGE_FUNCTIONS = {
    "quality": (_quality_batch, _STATIC),
    "seed": (_seed_batch, _STATIC),
    "descent": (_descent_batch, _STATIC),
    "candidates": (_candidates_batch, _STATIC),
    "polish": (_polish_batch, _STATIC),
    "value": (_value_batch, ("norm", "soft")),
}


@functools.cache
def _program(stage: str, platform: str):
    """The jitted program of ``stage`` with the solver's compile options for ``platform``."""
    fn, static = _STAGE_FUNCTIONS[stage]
    return jax.jit(fn, static_argnames=static, compiler_options=options_for(platform))


# Grasps per device per chunk of the candidates and polish programs: each call loops over chunks
# of its rows and skips those past its count of rows (``_chunked``). Measured against 256 (when each
# call was one chunk): sampled batches up to 37% faster (banana), force-closure-only ones 7-12%
# slower.
REFINE_BLOCK = 128
# Starts per device per descent chunk (one row per start). Measured on 4,096 force-closure drill
# grasps on 2 CPU devices, each call one chunk: 3-4% faster than 1536, and faster than 6144.
DESCENT_BLOCK = 3072
# A piece with fewer starts than half a chunk runs in chunks this many times smaller: sampled
# batches leave few open grasps (4,096 drill candidates: about 4,000 starts, 1,000 after merging).
DESCENT_SHRINK = 8
DESCENT_SMALL = max(DESCENT_BLOCK // DESCENT_SHRINK, 1)
# Grasps per device per seed chunk. The seed scoring's intermediates (chunk, ~1300 directions, n)
# then stay in cache: 4,096 drill grasps on 2 CPU devices took 113 ms at 128, 261 ms at 1024.
SEED_BLOCK = 128
# Rows per device per call, at most. Each call costs about 1 ms of host time on 2 CPU devices, on
# the cores the devices compute on: 4,096 force-closure drill grasps took 103 calls of one chunk
# each, 14 calls of up to this many rows (+5 % in alternating timings).
CALL_ROWS = 1 << 15


def _pow2(size: int) -> int:
    return 1 << max(size - 1, 0).bit_length()


def _pad_rows(tree, size: int, padded: int | None = None):
    """``tree`` with its leading axis padded (repeating rows) to ``padded`` or the next power of two.

    Nearby batch sizes then share one compiled program (the CLI's last chunk, small test sets).
    """
    padded = _pow2(size) if padded is None else padded
    if padded == size:  # no gather: under a caller's jit it would undo a batch sharding
        return tree
    index = np.arange(padded) % max(size, 1)
    return jax.tree_util.tree_map(lambda x: x[index], tree)


def _is_traced(grasp: Grasp) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(grasp))


def _chunked(fn, chunk: int):
    """``run(count, *arrays)``: the row-wise batch function ``fn(*arrays)`` on ``chunk`` rows at a
    time, skipping the chunks past the first ``count[0]`` rows (``count``: ``(r,)`` int32, all
    equal; ``arrays``: ``r`` rows, a multiple of ``chunk`` or fewer).

    One program then serves every count up to ``r``: the staged solver's rounds shrink as grasps
    finish. Outputs of the rows past ``count`` are unspecified.
    """

    # Jitted (inlined into the caller's program) so that tracing the chunk's shapes and its loop
    # body share one trace: tracing the polish twice cost 0.35 s of compilation.
    one = jax.jit(fn)

    def run(count: jax.Array, *arrays):
        rows = jax.tree_util.tree_leaves(arrays)[0].shape[0]
        if rows <= chunk:
            return fn(*arrays)
        split = jax.tree_util.tree_map(
            lambda x: x.reshape((rows // chunk, chunk) + x.shape[1:]), arrays
        )

        def part(i):
            return one(*jax.tree_util.tree_map(lambda x: x[i], split))

        outs = jax.tree_util.tree_map(
            lambda s: jnp.zeros((rows // chunk,) + s.shape, s.dtype), jax.eval_shape(part, 0)
        )

        def body(i, outs):
            return jax.tree_util.tree_map(lambda o, p: o.at[i].set(p), outs, part(i))

        outs = jax.lax.fori_loop(0, (count[0] + chunk - 1) // chunk, body, outs)
        return jax.tree_util.tree_map(lambda y: y.reshape((rows,) + y.shape[2:]), outs)

    return run


def _layout(count: int, share: int, parts: int) -> tuple[list[int], np.ndarray, np.ndarray]:
    """How a call of ``count <= parts * share`` rows fills ``parts`` shares of ``share`` rows:
    the rows per share (spread evenly, so that every device skips the same padding), the row
    each slot takes (padding repeats its share's first row), and the slots holding the rows."""
    counts = [count // parts + (d < count % parts) for d in range(parts)]
    firsts = np.cumsum([0, *counts[:-1]])
    slot = np.arange(share)
    take = np.concatenate(
        [first + np.where(slot < m, slot, 0) for first, m in zip(firsts, counts, strict=True)]
    )
    held = np.concatenate([d * share + np.arange(m) for d, m in enumerate(counts)])
    return counts, np.minimum(take, max(count - 1, 0)), held


def _dispatch(fn, size: int, gather, block: int, parts: int) -> list:
    """Start ``fn(count, *gather(rows))`` over ``size`` rows in calls of ``block`` rows (``parts``
    shares, one per device), without waiting; :func:`_collect` waits for the outputs.

    ``gather(rows)``: the arrays of those rows (an index array, or a slice for a full call).
    """
    share = block // parts
    calls = []
    for start in range(0, size, block):
        count = min(block, size - start)
        if count == block:
            counts, rows, held = [share] * parts, slice(start, start + block), None
        else:
            counts, take, held = _layout(count, share, parts)
            rows = start + take
        calls.append((held, fn(np.repeat(np.asarray(counts, np.int32), share), *gather(rows))))
    return calls


def _collect(calls: list) -> tuple:
    """The outputs of :func:`_dispatch`'s calls as NumPy arrays, in row order."""
    parts = [
        [np.asarray(y) if held is None else np.asarray(y)[held] for y in out] for held, out in calls
    ]
    return tuple(np.concatenate(ys) for ys in zip(*parts, strict=True))


def _rows_of(arrays: tuple):
    """``gather`` for :func:`_dispatch`: the rows of every array of ``arrays`` (NumPy pytrees)."""
    return lambda rows: jax.tree_util.tree_map(lambda x: x[rows], arrays)


def _in_blocks(fn, arrays: tuple, block: int, parts: int) -> tuple:
    """``fn(count, *arrays)`` over the leading axis of ``arrays`` in calls of ``block`` rows
    (see :func:`_dispatch`); outputs as NumPy arrays, in input order."""
    size = jax.tree_util.tree_leaves(arrays)[0].shape[0]
    return _collect(_dispatch(fn, size, _rows_of(arrays), block, parts))


class _Stages:
    """The staged solver's programs on ``devices``, in calls of a fixed block of rows.

    ``seed`` scores the seeds, ``descent`` runs a piece of the descents (one row per start; a
    second program, in smaller chunks, serves short pieces), ``candidates`` picks the directions
    to polish, ``polish`` one polish with its KKT test (every round of :func:`polish_schedule`
    runs through it), ``value`` the final exact value. Each program loops over chunks of its
    block and stops after the rows it is given (:func:`_chunked`), so that one program per batch
    size serves every round and piece, however few rows remain open.

    On one device the jitted programs run as they are. On several, each block is split evenly
    over a 1-D mesh and every device runs the single-device program on its share
    (:mod:`jaxgws.sharding`), concurrently: the solver makes no LAPACK call, so forced CPU devices
    are safe to run at once too, and each of them gets a core. Inputs and outputs are NumPy arrays.
    """

    def __init__(self, norm: str, soft: bool, options: SolverOptions, devices: tuple):
        self.norm, self.soft, self.options, self.devices = norm, soft, options, devices
        self.parts = len(devices)
        self.sharded: list = []  # the ShardedBatchFn of each stage, when there are several devices
        self.programs: dict = {}  # the jitted program of each stage, on one device
        self.sizes: set[int] = set()  # batch sizes whose programs are compiled
        static = (norm, soft, options)
        self._seed = self._place("seed", SEED_BLOCK, lambda f, g: f(g, *static))

        def descent(f, g, y, level, span):
            return f(g, y, level, span, *static)

        self._descent = self._place("descent", DESCENT_BLOCK, descent)
        self._descent_small = self._place("descent", DESCENT_SMALL, descent, "descent_small")
        self._candidates = self._place(
            "candidates", REFINE_BLOCK, lambda f, g, s, y: f(g, s, y, *static)
        )
        self._polish = self._place(
            "polish", REFINE_BLOCK, lambda f, g, u, t, local: f(g, u, t, local, *static)
        )
        self._value = self._place("value", SEED_BLOCK, lambda f, g, u: (f(g, u, norm, soft),))

    def _place(self, stage: str, chunk: int, call, name: str | None = None):
        """``stage`` on the devices, in chunks of ``chunk`` rows: ``call(fn, grasp, *arrays)``
        runs its batch function on one chunk. The placed function takes ``(count, grasp, *arrays)``
        (see :func:`_chunked`)."""
        platform = self.devices[0].platform
        fn = _STAGE_FUNCTIONS[stage][0]
        body = _chunked(lambda g, *rest: call(fn, g, *rest), chunk)
        if len(self.devices) == 1:
            (device,) = self.devices
            program = jax.jit(body, compiler_options=options_for(platform))
            self.programs[name or stage] = program
            return lambda count, g, *rest: program(*jax.device_put((count, g, *rest), device))
        from jaxgws.sharding import sharded

        width = len(Grasp._fields)
        # Concurrent even on CPU devices: safe without LAPACK (see the class docstring).
        run = sharded(
            lambda count, *xs: body(count, Grasp(*xs[:width]), *xs[width:]),
            devices=self.devices,
            serial=False,
            compiler_options=options_for(platform),
        )
        self.sharded.append(run)
        return lambda count, g, *rest: run.dispatch(count, *g, *rest)

    def block(self, size: int, chunk: int) -> int:
        """Rows per call for a batch of ``size`` rows in chunks of ``chunk``: the same number on
        every device, a power of two up to one chunk, a power of two of chunks beyond (at most
        ``CALL_ROWS`` rows)."""
        rows = -(-size // self.parts)
        if rows <= chunk:
            return self.parts * min(_pow2(rows), chunk)
        chunks = min(_pow2(-(-rows // chunk)), max(CALL_ROWS // chunk, 1))
        return self.parts * chunk * chunks

    def size_for(self, size: int) -> int:
        """The batch size whose programs a batch of ``size`` grasps runs: the smallest compiled
        one that is at least ``size`` and at most 4x it, else ``size`` itself. Block sizes only
        change speed, never results: a short last chunk (the CLI's) then compiles nothing."""
        fits = [s for s in self.sizes if size <= s <= 4 * size]
        if fits:
            return min(fits)
        self.sizes.add(size)
        return size

    def seed(self, grasp: Grasp, size: int) -> tuple:
        return _in_blocks(self._seed, (grasp,), self.block(size, SEED_BLOCK), self.parts)

    def descend(self, grasp: Grasp, starts: np.ndarray, size: int) -> np.ndarray:
        """The descended starts ``(b, S, 6)`` of ``starts`` ``(b, S, 6)``; NaN rows: dropped ones.

        The descents run on the starts still kept, one row per start, in pieces that end at
        the steps of ``merge_at``; after each piece, :func:`merge_starts` drops the starts that
        have joined the path of a better-seeded start of their grasp.
        """
        y, kept = starts.copy(), np.ones(starts.shape[:2], bool)
        level = np.zeros(starts.shape[:2], starts.dtype)
        total = size * starts.shape[1]
        big, small = self.block(total, DESCENT_BLOCK), self.block(total, DESCENT_SMALL)
        steps = self.options.descent.iterations
        merges = {min(max(k, 1), steps) for k in self.options.merge_at} - {steps}
        # A piece ends where the float32 steps do, so that the pieces compose into descend's run.
        coarse = min(max(self.options.descent.coarse_steps, 0), steps)
        ends = sorted(merges | {coarse, steps} - {0})
        for start, stop in zip([0, *ends[:-1]], ends, strict=True):
            rows, cols = np.nonzero(kept)
            span = np.array([[start, stop]], np.int32)

            def gather(take, rows=rows, cols=cols, span=span):
                r, s = rows[take], cols[take]  # one gather per call, into the call's layout
                lanes = jax.tree_util.tree_map(lambda x: x[r], grasp)
                return lanes, y[r, s], level[r, s], np.broadcast_to(span, (r.size, 2))

            # A short piece (sampled batches leave few open grasps) runs in smaller chunks.
            few = 2 * rows.size < DESCENT_BLOCK * self.parts
            run, block = (self._descent_small, small) if few else (self._descent, big)
            y[rows, cols], level[rows, cols] = _collect(
                _dispatch(run, rows.size, gather, block, self.parts)
            )
            if stop in merges:
                kept = merge_starts(y, kept, self.options.merge_distance)
        return np.where(kept[..., None], y, np.nan)

    def refine(self, grasp: Grasp, seeds: np.ndarray, starts: np.ndarray, size: int) -> np.ndarray:
        """The solver's direction ``(b, 6)`` for every grasp, polishing only while it pays.

        The best descent result is polished with each threshold in turn until a polish lands on
        a KKT point; only the grasps where none does run the rest of :func:`polish_schedule`
        (up to about 20% of force-closure grasps on the YCB pools): 1.4-3.2 polishes per grasp
        instead of 11. On up to 512 force-closure grasps per object (L-inf, L1, lam = 10, soft
        fingers), Q stays within 1.2e-8 relative of running every polish on every grasp. The
        rounds after those that start from fixed candidates do not depend on each other and run
        as one call; results are taken in schedule order, as if they ran one by one.
        """
        # The block size follows the whole batch, not the open count: one program per batch size,
        # and each round runs only the chunks that hold its pending grasps.
        block = self.block(size, REFINE_BLOCK)
        found = self.descend(grasp, starts, size)
        polish_from, value = _in_blocks(self._candidates, (grasp, seeds, found), block, self.parts)
        best, last = polish_from[:, 0].copy(), polish_from[:, 0].copy()
        schedule = polish_schedule(polish_from.shape[1], self.options)
        first = len(self.options.polish_thresholds)  # candidate 0 with every threshold
        pending = np.arange(best.shape[0])
        i = 0
        while i < len(schedule) and pending.size:
            # After the first rounds, consecutive rounds from fixed candidates are independent:
            # they run as one call (the grasps left open then cost one call, not one per round).
            group = [schedule[i]]
            if i >= first and schedule[i][0] >= 0:
                while i + len(group) < len(schedule) and schedule[i + len(group)][0] >= 0:
                    group.append(schedule[i + len(group)])
            u0 = []
            for source, _, _ in group:
                start = {BEST: best, LAST: last}.get(source)
                u0.append(polish_from[pending, source] if start is None else start[pending])
            u0 = np.concatenate(u0)
            threshold = np.repeat([t for _, t, _ in group], pending.size).astype(best.dtype)
            local = np.repeat([flag for _, _, flag in group], pending.size)
            rows = np.tile(pending, len(group))

            def gather(take, rows=rows, u0=u0, threshold=threshold, local=local):
                g = jax.tree_util.tree_map(lambda x: x[rows[take]], grasp)
                return g, u0[take], threshold[take], local[take]

            calls = _dispatch(self._polish, rows.size, gather, block, self.parts)
            u, v, kkt = _collect(calls)
            for k in range(len(group)):  # in schedule order: ties keep the earlier polish
                part = slice(k * pending.size, (k + 1) * pending.size)
                better = v[part] < value[pending]
                best[pending[better]], value[pending[better]] = u[part][better], v[part][better]
                last[pending] = u[part]
            if i < first:
                pending = pending[~kkt]
            i += len(group)
        return best

    def value(self, grasp: Grasp, u: np.ndarray, size: int) -> np.ndarray:
        return _in_blocks(self._value, (grasp, u), self.block(size, SEED_BLOCK), self.parts)[0]

    def compile(self, one: Grasp, size: int) -> None:
        """Compile the programs a batch of ``size`` uses, from one grasp ``one`` (leaves ``(1, ...)``)."""
        size = self.size_for(size)
        # Stand-ins of the right shapes for every stage's arrays after the grasp, in _place order.
        dtype = np.asarray(one.contacts).dtype
        static = (self.norm, self.soft, self.options)
        shapes = jax.eval_shape(lambda g: _seed_batch(g, *static), one)
        seeds, starts = np.zeros(shapes[0].shape, dtype), np.zeros(shapes[3].shape, dtype)
        u, level = np.eye(1, 6, dtype=dtype), np.zeros(1, dtype)
        count = starts.shape[1]
        span = np.array([[0, 1]], np.int32)
        flags = (np.full(1, self.options.polish_thresholds[0], dtype), np.zeros(1, bool))
        found = np.full(starts.shape, 1.0 / 6**0.5, dtype)
        runs = (
            (self._seed, (), self.block(size, SEED_BLOCK)),
            (self._descent, (u, level, span), self.block(size * count, DESCENT_BLOCK)),
            (self._descent_small, (u, level, span), self.block(size * count, DESCENT_SMALL)),
            (self._candidates, (seeds, found), self.block(size, REFINE_BLOCK)),
            (self._polish, (u, *flags), self.block(size, REFINE_BLOCK)),
            (self._value, (u,), self.block(size, SEED_BLOCK)),
        )
        for i, (run, extra, block) in enumerate(runs):
            if not self.sharded:  # one device: run the program once on padded copies
                _in_blocks(run, (one, *extra), block, 1)
            else:  # several: compile ahead of time, without running
                rows = np.full(block, 1, np.int32)
                g, *arrays = _pad_rows((one, *extra), 1, block)
                self.sharded[i].compile(rows, *g, *arrays)


def merge_starts(y: np.ndarray, kept: np.ndarray, distance: float) -> np.ndarray:
    """``kept`` ``(b, S)`` less every start whose ``y`` ``(b, S, 6)`` lies within ``distance`` of
    a kept start of its grasp ranked before it (starts are ranked by their seed's value)."""
    # The y are unit vectors: ||y_s - y_r||^2 = 2 - 2 y_s . y_r, from one batched Gram product.
    near = 1.0 - np.matmul(y, np.swapaxes(y, 1, 2)) < 0.5 * distance**2
    kept = kept.copy()
    for s in range(1, y.shape[1]):
        kept[:, s] &= ~np.any(near[:, s, :s] & kept[:, :s], axis=1)
    return kept


@functools.lru_cache(maxsize=32)
def _stages(norm: str, soft: bool, options: SolverOptions, devices: tuple) -> _Stages:
    return _Stages(norm, soft, options, devices)


def _device_list(devices) -> tuple:
    if devices is None:
        return tuple(jax.local_devices())
    devices = tuple(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be a non-empty sequence of jax.Device, got {devices!r}")
    return devices


def _solve_flat(grasp: Grasp, norm: str, soft: bool, options: SolverOptions, devices: tuple):
    """``(q, u, closure)`` of a flat batch, descending only on the grasps the seeds leave open.

    Most candidate grasps sampled on a mesh are not force closure, and for nearly all of them some
    seed already has support value 0 (up to ``force_closure_tol``): that seed certifies Q = 0. Those
    grasps are dropped on the host before the expensive descent, which runs on the rest only, in
    blocks of a fixed size so that one program serves any number of open grasps. Traced inputs
    (grad, jit, vmap) run the whole solve as one program on the caller's device instead.
    """
    size = grasp.mu.shape[0]
    if _is_traced(grasp):
        # Padded to a power of two, so that eager grad/vmap calls on nearby sizes share a program;
        # a power-of-two batch is passed as it is, which keeps a caller's batch sharding intact.
        padded = _pow2(size)
        # No compile options here: JAX stages this program into the caller's (jit, and the
        # linearisation of grad), where the caller's options apply.
        program = _program("quality", "")
        if padded == size:
            return program(grasp, norm, soft, options)
        q, u, closure = program(_pad_rows(grasp, size, padded), norm, soft, options)
        return q[:size], u[:size], closure[:size]
    stages = _stages(norm, soft, options, devices)
    # Host-side gathers in NumPy: indexing device arrays would compile a program per shape.
    grasp = jax.tree_util.tree_map(np.asarray, grasp)
    blocks = stages.size_for(size)  # the batch size the programs are compiled for
    seeds, u, value, starts = stages.seed(grasp, blocks)
    open_ = np.flatnonzero(~(value <= options.force_closure_tol))
    if open_.size:
        sub = jax.tree_util.tree_map(lambda x: x[open_], (grasp, seeds, starts))
        u[open_] = stages.refine(*sub, blocks)
    q = stages.value(grasp, u, blocks)
    closure = q > options.force_closure_tol
    return jnp.asarray(np.where(closure, q, 0.0)), jnp.asarray(u), jnp.asarray(closure)


def compile_for(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    size: int,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> None:
    """Compile, by running them once, the programs :func:`quality` uses on ``size`` grasps like these.

    Arguments as for :func:`quality` (hard fingers), for at least one grasp; its first grasp is
    repeated. For callers that time compilation apart from scoring (the CLI, benchmarks).
    """
    options = SolverOptions() if options is None else options
    stages = _stages(norm, False, options, _device_list(devices))
    grasp = _hard_grasp(contacts, normals, com, mu, torque_scale).flatten()
    one = jax.tree_util.tree_map(lambda x: np.asarray(x)[:1], grasp)
    stages.compile(one, size)


def _hard_grasp(contacts, normals, com, mu, torque_scale) -> Grasp:
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=0.0)
    return grasp._replace(torsion=jnp.zeros_like(grasp.torsion))


def quality(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    contact_model: str = "hard",
    torsion: ArrayLike = 0.0,
    method: str = "exact",
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> QualityResult:
    """Ferrari–Canny quality with its minimising direction, for any batch shape ``B``.

    Args:
      contacts: ``B + (n, 3)`` contact points (m), ``n >= 2``.
      normals: ``B + (n, 3)`` inward surface normals (normalised here).
      com: ``(3,)`` or ``B + (3,)`` centre of mass.
      mu: friction coefficient, scalar or ``B``.
      norm: ``"linf"`` (each normal force <= 1: Minkowski sum) or ``"l1"`` (sum of normal forces
        <= 1: hull of the union).
      torque_scale: lam in ``w = (f, lam (p - com) x f)`` (1/m), scalar or ``B``.
      contact_model: ``"hard"`` (point contact with friction) or ``"soft"`` (adds torsional friction).
      torsion: torsional coefficient gamma (m) of soft fingers, ``|tau_n| <= gamma f_n``.
      method: ``"exact"`` (this library's solver), ``"cbf"`` (the seed paper's continuous boundary
        formulation, a relaxation kept for reproduction) or ``"qhull"`` (the paper's Qhull-8 baseline,
        CPU, L-inf/L1 with an 8-sided pyramid).
      options: solver options for ``method="exact"``.
      devices: devices the batch is split over (default: all local devices). Concrete inputs
        only: under ``jit``/``grad``/``vmap`` the solve runs where the caller's program runs.

    Returns:
      :class:`QualityResult` with fields of batch shape ``B``.
    """
    check_option("norm", norm, NORMS)
    check_option("contact_model", contact_model, CONTACT_MODELS)
    check_option("method", method, METHODS)
    soft = contact_model == "soft"
    if not soft and not isinstance(torsion, jax.core.Tracer) and np.any(np.asarray(torsion) != 0):
        raise ValueError("torsion is used by contact_model='soft' only; set contact_model='soft'")
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)
    batch = grasp.batch_shape
    if method != "exact":
        q = _baseline(grasp, norm, soft, method)
        zeros = jnp.zeros(batch + (6,), q.dtype)
        return QualityResult(q, zeros, q > 0)
    options = SolverOptions() if options is None else options
    if not soft:
        grasp = grasp._replace(torsion=jnp.zeros_like(grasp.torsion))
    q, u, closure = _solve_flat(grasp.flatten(), norm, soft, options, _device_list(devices))
    return QualityResult(q.reshape(batch), u.reshape(batch + (6,)), closure.reshape(batch))


def ferrari_canny(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    contact_model: str = "hard",
    torsion: ArrayLike = 0.0,
    method: str = "exact",
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> jax.Array:
    """Ferrari–Canny Q with the batch shape ``B`` of the input; see :func:`quality`.

    Differentiable (``jax.grad``/``jacrev``, under ``jit`` and ``vmap``) with respect to
    ``contacts``, ``normals``, ``com`` and ``mu`` for ``method="exact"``.
    """
    return quality(
        contacts,
        normals,
        com,
        mu=mu,
        norm=norm,
        torque_scale=torque_scale,
        contact_model=contact_model,
        torsion=torsion,
        method=method,
        options=options,
        devices=devices,
    ).q


def _baseline(grasp: Grasp, norm: str, soft: bool, method: str) -> jax.Array:
    """The seed paper's reproduction paths (not differentiable here, never the default)."""
    if soft:
        raise ValueError(f"method={method!r} supports contact_model='hard' only")
    if method == "cbf":
        from jaxgws.cbf import q_distance

        if norm != "linf":
            raise ValueError(
                "method='cbf' is defined for norm='linf' only (the seed paper's metric)"
            )
        return jnp.asarray(
            q_distance(
                grasp.contacts,
                grasp.normals,
                grasp.com,
                mu=grasp.mu,
                torque_scale=grasp.torque_scale,
            ).q
        )
    from jaxgws.reference import qhull_q

    return jnp.asarray(
        qhull_q(
            grasp.contacts,
            grasp.normals,
            grasp.com,
            mu=grasp.mu,
            m=8,
            norm=norm,
            torque_scale=grasp.torque_scale,
        )
    )
