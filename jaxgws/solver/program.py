"""Exact Ferrari–Canny quality ``Q = min over ||u|| = 1 of h(u)``, batched and differentiable.

The solver, for one grasp:

1. *Seeds* (:mod:`jaxgws.starts`): screws about every contact and about every pair of contacts,
   plus random directions, ranked by the exact support value.
2. *Descent* (:mod:`jaxgws.descent`): preconditioned, smoothed Newton with continuation from the
   best seeds in parallel; starts that join a better-seeded start's path are merged into it.
3. *Polish* (:mod:`jaxgws.polish`): an active-set Newton solve of the optimality system that lands
   on the kinked minimiser exactly. The best descent result is polished with one state tolerance
   after another until a polish lands on a KKT point; only the grasps where none does run every
   polish (:func:`polish_schedule`).

A batch runs as one program (:func:`_solve_rows`, on each device's share of the rows): the seeds
are scored on every grasp, and the grasps a seed certifies as Q = 0 skip the rest; the descent and
polish stages run over fixed chunks of the rows still open and stop after them. The same program
runs eagerly (compiled once per batch size) and inlined into a caller's ``jit``/``grad``/``vmap``.

Every candidate direction met on the way is scored with the exact support function and the lowest
wins, so the returned ``q = h(u)`` is always an upper bound on the true Q, attained to rounding when
the minimiser was found. By Danskin's theorem the gradient of Q with respect to the grasp is the
gradient of ``h(u*)`` with ``u*`` held fixed: the solve runs under ``stop_gradient`` and the final
value is re-evaluated differentiably, so ``jax.grad`` needs no differentiation through iterations.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import CONTACT_MODELS, NORMS, ArrayLike, Grasp, check_option, make_grasp
from jaxgws.solver import seeds as starts
from jaxgws.solver.descent import DescentOptions, descend, descend_steps, exact_value
from jaxgws.solver.polish import multipliers, polish, polish_certified
from jaxgws.solver.support import combine, contact_matrices, lever_arms, matrix_values, safe_norm
from jaxgws.solver.xla_options import options_for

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
      merge_at: descent steps after which the solver merges starts: a start that lies within
        ``merge_distance`` (in preconditioned unit coordinates) of a better-seeded start of its
        grasp is dropped, since from there on the two follow the same path.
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
    ones the batched solver runs until a KKT point.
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


def _seed_chunk(grasp: Grasp, norm: str, soft: bool, options: SolverOptions):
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


# Rows per chunk of each stage on one device. Seeds: the scoring's intermediates (chunk, ~1300
# directions, n) then stay in cache. Descent: one row per start.
SEED_CHUNK = 128
DESCENT_CHUNK = 512
REFINE_CHUNK = 128


def _pow2(size: int) -> int:
    return 1 << max(size - 1, 0).bit_length()


def _chunk(rows: int, chunk: int) -> int:
    """The chunk size for ``rows`` rows: ``chunk``, or fewer for a short batch."""
    return max(min(chunk, _pow2(rows)), 1)


def _in_chunks(fn, arrays, chunk: int):
    """``fn`` on every ``chunk`` rows of ``arrays`` in turn (``lax.map``): intermediates of one
    chunk stay in cache. The rows must be a multiple of ``chunk`` (or fewer)."""
    rows = jax.tree_util.tree_leaves(arrays)[0].shape[0]
    if rows <= chunk:
        return fn(arrays)
    split = jax.tree_util.tree_map(
        lambda x: x.reshape((rows // chunk, chunk) + x.shape[1:]), arrays
    )
    out = jax.lax.map(fn, split)
    return jax.tree_util.tree_map(lambda y: y.reshape((rows,) + y.shape[2:]), out)


def _compact(mask: jax.Array, chunk: int) -> tuple[jax.Array, jax.Array]:
    """The indices of the true rows of ``mask`` ``(r,)`` in order, then ``r`` up to a multiple of
    ``chunk`` (out of range: gathers clip it, scatters drop it), and their count."""
    r = mask.shape[0]
    size = -(-r // chunk) * chunk
    pos = jnp.cumsum(mask.astype(jnp.int32)) - 1
    slot = jnp.where(mask, pos, size)
    index = jnp.full(size, r, jnp.int32).at[slot].set(jnp.arange(r, dtype=jnp.int32), mode="drop")
    return index, pos[-1] + 1


def _over_open(index: jax.Array, count: jax.Array, chunk: int, body, state):
    """``state`` (a pytree of row arrays) after ``body(rows, part)`` on every chunk of the rows
    ``index`` lists that holds one of its first ``count``, in order; the chunks after those are
    skipped. ``rows``: ``(chunk,)`` row indices, ``part``: their rows of ``state``; ``body``
    returns their new values. The listed rows are gathered once, chunks are updated in place and
    written back once (rows past ``count`` are computed, on clipped indices, and dropped)."""
    packed = _take(state, index)

    def step(i, packed):
        start = i * chunk
        rows = jax.lax.dynamic_slice_in_dim(index, start, chunk)
        part = jax.tree_util.tree_map(
            lambda x: jax.lax.dynamic_slice_in_dim(x, start, chunk), packed
        )
        new = body(rows, part)
        return jax.tree_util.tree_map(
            lambda x, v: jax.lax.dynamic_update_slice_in_dim(x, v.astype(x.dtype), start, 0),
            packed,
            new,
        )

    packed = jax.lax.fori_loop(0, (count + chunk - 1) // chunk, step, packed)
    return _put(state, index, packed)


def _take(tree, rows: jax.Array):
    """The ``rows`` of every leaf of ``tree`` (an index past the end reads the last row)."""
    return jax.tree_util.tree_map(lambda x: jnp.take(x, rows, axis=0, mode="clip"), tree)


def _put(tree, rows: jax.Array, values):
    """``tree`` with ``values`` written at ``rows`` (indices past the end are dropped)."""
    return jax.tree_util.tree_map(lambda x, v: x.at[rows].set(v, mode="drop"), tree, values)


def merge_starts(y: jax.Array, kept: jax.Array, distance: float) -> jax.Array:
    """``kept`` ``(b, S)`` less every start whose ``y`` ``(b, S, 6)`` lies within ``distance`` of
    a kept start of its grasp ranked before it (starts are ranked by their seed's value)."""
    y, kept = jnp.asarray(y), jnp.asarray(kept)
    # The y are unit vectors: ||y_s - y_r||^2 = 2 - 2 y_s . y_r, products written as sums (XLA's
    # CPU dot runs one library call per grasp).
    near = 1.0 - jnp.sum(y[:, :, None, :] * y[:, None, :, :], axis=-1) < 0.5 * distance**2
    for s in range(1, y.shape[1]):
        drop = jnp.any(near[:, s, :s] & kept[:, :s], axis=1)
        kept = kept.at[:, s].set(kept[:, s] & ~drop)
    return kept


def _pieces(options: SolverOptions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The descent's pieces: first and end step ``(P,)`` of each and whether starts merge after it.

    A piece ends where the float32 steps do, so that the pieces compose into :func:`descend`'s run.
    """
    steps = options.descent.iterations
    merges = {min(max(k, 1), steps) for k in options.merge_at} - {steps}
    coarse = min(max(options.descent.coarse_steps, 0), steps)
    ends = sorted(merges | {coarse, steps} - {0})
    firsts = [0, *ends[:-1]]
    return (
        np.asarray(firsts, np.int32),
        np.asarray(ends, np.int32),
        np.asarray([e in merges for e in ends]),
    )


def _descend_open(grasp: Grasp, y0: jax.Array, open_: jax.Array, norm: str, soft: bool, options):
    """The descended starts ``(b, S, 6)`` of the open grasps (NaN rows: merged starts).

    The descents run one row per start, on the starts still kept, in pieces that end at the steps
    of ``merge_at``; after each, :func:`merge_starts` drops the starts that have joined the path
    of a better-seeded start of their grasp. Each piece runs the chunks of kept starts only.
    """
    b, count, _ = y0.shape
    chunk = _chunk(b * count, DESCENT_CHUNK)
    firsts, ends, merging = (jnp.asarray(x) for x in _pieces(options))

    def piece(k, state):
        y, level, kept = state
        first, steps = firsts[k], ends[k] - firsts[k]
        index, rows_kept = _compact(kept.reshape(-1), chunk)

        def run(rows, part):
            def one(g: Grasp, y: jax.Array, level: jax.Array):
                c, B = contact_matrices(g, soft=soft)
                scale = _precondition(lever_arms(g))
                return descend_steps(y, level, c, B, scale, norm, options.descent, first, steps)

            return jax.vmap(one)(_take(grasp, rows // count), *part)

        flat = (y.reshape(-1, 6), level.reshape(-1))
        y, level = _over_open(index, rows_kept, chunk, run, flat)
        y, level = y.reshape(b, count, 6), level.reshape(b, count)
        kept = jnp.where(merging[k], merge_starts(y, kept, options.merge_distance), kept)
        return y, level, kept

    kept = jnp.broadcast_to(open_[:, None], (b, count))
    state = (y0, jnp.zeros((b, count), y0.dtype), kept)
    y, _, kept = jax.lax.fori_loop(0, firsts.shape[0], piece, state)
    return jnp.where(kept[..., None], y, jnp.nan)


def _polish_open(grasp, polish_from, value, open_, norm: str, soft: bool, options):
    """The best direction ``(b, 6)`` of every open grasp, polishing only while it pays.

    The best descent result is polished with each threshold in turn until a polish lands on a KKT
    point; only the grasps where none does run the rest of :func:`polish_schedule` (up to about
    20% of force-closure grasps on the YCB pools): 1.4-3.2 polishes per grasp instead of 11. On
    up to 512 force-closure grasps per object (L-inf, L1, lam = 10, soft fingers), Q stays within
    1.2e-8 relative of running every polish on every grasp. Each round runs the chunks of the
    grasps it polishes only, in schedule order.
    """
    b = polish_from.shape[0]
    chunk = _chunk(b, REFINE_CHUNK)
    schedule = polish_schedule(polish_from.shape[1], options)
    first = len(options.polish_thresholds)  # candidate 0 with every threshold
    source, threshold, local = (np.asarray(x) for x in zip(*schedule, strict=True))
    source, local = jnp.asarray(source, jnp.int32), jnp.asarray(local)
    threshold = jnp.asarray(threshold, polish_from.dtype)

    def round_(k, state):
        index, pending = _compact(state[3], chunk)

        def run(rows, part):
            b_, v_, l_, _ = part
            g, from_ = _take((grasp, polish_from), rows)
            candidate = from_[:, jnp.maximum(source[k], 0)]
            u0 = jnp.where(source[k] >= 0, candidate, jnp.where(source[k] == BEST, b_, l_))

            def one(g: Grasp, u0: jax.Array):
                c, B = contact_matrices(g, soft=soft)
                u, kkt = polish_certified(
                    u0, c, B, norm, threshold[k], options.polish_iterations, local[k]
                )
                return u, _value_or_inf(u, c, B, norm), kkt

            u, v, kkt = jax.vmap(one)(g, u0)
            better = v < v_
            new = (
                jnp.where(better[:, None], u, b_),
                jnp.where(better, v, v_),
                u,
                (k >= first) | ~kkt,  # after the first rounds every open grasp runs them all
            )
            return new

        return _over_open(index, pending, chunk, run, state)

    start = polish_from[:, 0]
    state = (start, value, start, open_)
    return jax.lax.fori_loop(0, len(schedule), round_, state)[0]


def _solve_rows(grasp: Grasp, valid: jax.Array, norm: str, soft: bool, options: SolverOptions):
    """The solver's unit direction ``(b, 6)`` for the grasps of one device (``valid`` ``(b,)``:
    the rows that are grasps rather than padding), as one program.

    The seeds are scored on every row; the grasps where a seed certifies Q = 0 (most sampled
    candidates that are not force closure) and the padding skip the rest: the descent, the
    candidates and the polish run over fixed chunks of the rows still open, gathered in order, and
    stop after them.
    """
    b = grasp.mu.shape[0]
    static = (norm, soft, options)
    seeds, best, value, y0 = _in_chunks(
        lambda g: _seed_chunk(g, *static), grasp, _chunk(b, SEED_CHUNK)
    )
    open_ = valid & ~(value <= options.force_closure_tol)
    found = _descend_open(grasp, y0, open_, *static)

    chunk = _chunk(b, REFINE_CHUNK)
    index, count = _compact(open_, chunk)

    def candidates(rows, part):
        def one(g: Grasp, s: jax.Array, y: jax.Array):
            polish_from = pick_candidates(g, s, y, *static)
            c, B = contact_matrices(g, soft=soft)
            return polish_from, _value_or_inf(polish_from[0], c, B, norm)

        return jax.vmap(one)(*_take((grasp, seeds, found), rows))

    count_p = options.polish_candidates
    polish_from = jnp.broadcast_to(
        best[:, None], (b, min(count_p, seeds.shape[1] + y0.shape[1]), 6)
    )
    polish_from, start_value = _over_open(index, count, chunk, candidates, (polish_from, value))
    polished = _polish_open(grasp, polish_from, start_value, open_, *static)
    return jnp.where(open_[:, None], polished, best)


def _layout(count: int, share: int, parts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """How ``count <= parts * share`` rows fill ``parts`` shares of ``share`` rows, spread evenly
    so that every device gets the same work: the row each slot takes (padding repeats its share's
    first row), whether the slot holds a row rather than padding, and the slots holding the rows."""
    counts = [count // parts + (d < count % parts) for d in range(parts)]
    firsts = np.cumsum([0, *counts[:-1]])
    slot = np.arange(share)
    take = np.concatenate(
        [first + np.where(slot < m, slot, 0) for first, m in zip(firsts, counts, strict=True)]
    )
    valid = np.concatenate([slot < m for m in counts])
    held = np.concatenate([d * share + np.arange(m) for d, m in enumerate(counts)])
    return np.minimum(take, max(count - 1, 0)), valid, held


def _on_devices(grasp: Grasp, valid: jax.Array, norm: str, soft: bool, options, devices: tuple):
    """:func:`_solve_rows` on every device's share of the rows (``shard_map`` over a 1-D mesh of
    ``devices``, no collective), or on the rows as they are for one device."""
    static = (norm, soft, options)
    if len(devices) == 1:
        return _solve_rows(grasp, valid, *static)
    from jaxgws.solver.sharding import _shard_map, batch_mesh

    def local(valid, *leaves):
        return _solve_rows(Grasp(*leaves), valid, *static)

    return _shard_map(local, batch_mesh(devices))(valid, *grasp)


def _padding(size: int, parts: int) -> tuple[np.ndarray | None, np.ndarray, np.ndarray | None]:
    """The :func:`_layout` of a batch of ``size`` on ``parts`` devices with a power of two of
    rows each (so that nearby sizes share a program); ``None`` (no gather) where it fills them."""
    share = _pow2(-(-size // parts))
    if share * parts == size:
        return None, np.ones(size, bool), None
    return _layout(size, share, parts)


# Jitted so that an eager grad or vmap compiles the solver as one program (under a caller's jit
# it is inlined): run op by op, its loops would compile and dispatch one by one.
_inlined = jax.jit(_on_devices, static_argnames=("norm", "soft", "options", "devices"))


def _solve_traced(grasp: Grasp, norm: str, soft: bool, options: SolverOptions, devices: tuple):
    """``(q, u, closure)`` of a flat batch under ``jit``/``grad``/``vmap``: the solver program
    inlined into the caller's, under ``stop_gradient``, and ``h(u*)`` re-evaluated differentiably."""
    size = grasp.mu.shape[0]
    if size < len(devices) or jax.sharding.get_abstract_mesh().manual_axes:
        devices = devices[:1]  # inside a caller's shard_map: the rows are this device's already
    take, valid, held = _padding(size, len(devices))
    solve = jax.lax.stop_gradient(grasp)
    if take is not None:  # a gather along the batch: under a caller's jit it moves rows
        solve = jax.tree_util.tree_map(lambda x: x[take], solve)
    # The barrier keeps the caller's operations on the inputs out of the solver's fusions and
    # the padding mask from being folded in, so that the program computes what it does eagerly.
    solve, valid = jax.lax.optimization_barrier((solve, jnp.asarray(valid)))
    u = _inlined(solve, valid, norm, soft, options, devices)
    if held is not None:
        u = u[held]
    if len(devices) > 1:  # the value and its gradient along the batch too, not on every device
        from jaxgws.solver.sharding import AXIS, batch_mesh

        rows = jax.sharding.NamedSharding(batch_mesh(devices), jax.sharding.PartitionSpec(AXIS))
        grasp, u = jax.lax.with_sharding_constraint((grasp, u), rows)
    return jax.vmap(lambda g, u: _finish_one(g, u, norm, soft, options))(grasp, u)


class _Engine:
    """The solver program for one set of static options on ``devices``, compiled once per batch
    size, with the CPU compile options on CPU; inputs and outputs are NumPy arrays.

    A batch runs the program of an already compiled batch size up to 4x larger: the padding rows
    skip all but the seeds, and a short last chunk (the CLI's) compiles nothing.
    """

    def __init__(self, norm: str, soft: bool, options: SolverOptions, devices: tuple):
        self.norm, self.soft, self.options, self.devices = norm, soft, options, devices
        self.sizes: set[int] = set()  # padded batch sizes compiled (or being compiled)
        self.executables: dict = {}

        def program(valid: jax.Array, *leaves: jax.Array):
            grasp = Grasp(*leaves)
            u = _on_devices(grasp, valid, norm, soft, options, devices)
            c, B = jax.vmap(lambda g: contact_matrices(g, soft=soft))(grasp)
            q = jax.vmap(
                lambda u, c, B: _above_rounding(combine(matrix_values(u, c, B), norm), u, c, B)
            )(u, c, B)
            closure = q > options.force_closure_tol
            return jnp.where(closure, q, 0.0), u, closure

        self._jit = jax.jit(program, compiler_options=options_for(devices[0].platform))
        if len(devices) == 1:
            self.sharding = jax.sharding.SingleDeviceSharding(devices[0])
        else:
            from jaxgws.solver.sharding import AXIS, batch_mesh

            spec = jax.sharding.PartitionSpec(AXIS)
            self.sharding = jax.sharding.NamedSharding(batch_mesh(devices), spec)

    def size_for(self, size: int) -> int:
        """The padded batch size a batch of ``size`` grasps runs: the smallest compiled one that
        is at least ``size`` and at most 4x it, else its own."""
        fits = [s for s in self.sizes if size <= s <= 4 * size]
        if fits:
            return min(fits)
        padded = _pow2(-(-size // len(self.devices))) * len(self.devices)
        self.sizes.add(padded)
        return padded

    def executable(self, padded: int, leaves: list[np.ndarray]):
        """The program compiled for ``padded`` rows of arrays like ``leaves``."""
        key = (padded, *((x.shape[1:], x.dtype.str) for x in leaves))
        if key not in self.executables:
            specs = [
                jax.ShapeDtypeStruct((padded,) + x.shape[1:], x.dtype, sharding=self.sharding)
                for x in [np.zeros(1, bool), *leaves]
            ]
            self.executables[key] = self._jit.lower(*specs).compile()
        return self.executables[key]

    def __call__(self, grasp: Grasp) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        leaves = [np.asarray(x) for x in grasp]
        size = leaves[0].shape[0]
        padded = self.size_for(size)
        take, valid, held = _layout(size, padded // len(self.devices), len(self.devices))
        if size == padded:
            held = None
        else:
            leaves = [x[take] for x in leaves]
        q, u, closure = (np.asarray(x) for x in self.executable(padded, leaves)(valid, *leaves))
        if held is not None:
            q, u, closure = q[held], u[held], closure[held]
        return q, u, closure

    def compile(self, one: Grasp, size: int) -> None:
        """Compile the program a batch of ``size`` grasps like ``one`` (leaves ``(1, ...)``) runs."""
        self.executable(self.size_for(size), [np.asarray(x) for x in one])


@functools.lru_cache(maxsize=32)
def _engine(norm: str, soft: bool, options: SolverOptions, devices: tuple) -> _Engine:
    return _Engine(norm, soft, options, devices)


def _device_list(devices) -> tuple:
    if devices is None:
        return tuple(jax.local_devices())
    devices = tuple(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be a non-empty sequence of jax.Device, got {devices!r}")
    return devices


def _is_traced(grasp: Grasp) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(grasp))


def _solve_flat(grasp: Grasp, norm: str, soft: bool, options: SolverOptions, devices: tuple):
    """``(q, u, closure)`` of a flat batch: the solver program compiled for the batch size, or,
    for traced inputs (``grad``, ``jit``, ``vmap``), the same program inlined into the caller's."""
    if _is_traced(grasp):
        return _solve_traced(grasp, norm, soft, options, devices)
    q, u, closure = _engine(norm, soft, options, devices)(grasp)
    return jnp.asarray(q), jnp.asarray(u), jnp.asarray(closure)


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
    """Compile, without running it, the program :func:`quality` runs on ``size`` grasps like these.

    Arguments as for :func:`quality` (hard fingers), for at least one grasp; its first grasp sets
    the shapes. For callers that time compilation apart from scoring (the CLI, benchmarks).
    """
    options = SolverOptions() if options is None else options
    engine = _engine(norm, False, options, _device_list(devices))
    grasp = _hard_grasp(contacts, normals, com, mu, torque_scale).flatten()
    engine.compile(jax.tree_util.tree_map(lambda x: np.asarray(x)[:1], grasp), size)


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
      devices: devices the batch is split over (default: all local devices), eagerly and under
        ``jit``/``grad`` alike (each runs the program on its share under ``shard_map``); inside
        a caller's ``shard_map`` the solve keeps to the device's rows. Under a caller's ``jit``
        on inputs committed to one device, pass that device.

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
    if math.prod(batch) == 0:
        return _empty_result(batch, grasp.contacts.dtype)
    if method != "exact":
        q = _baseline(grasp, norm, soft, method)
        zeros = jnp.zeros(batch + (6,), q.dtype)
        return QualityResult(q, zeros, q > 0)
    options = SolverOptions() if options is None else options
    if not soft:
        grasp = grasp._replace(torsion=jnp.zeros_like(grasp.torsion))
    q, u, closure = _solve_flat(grasp.flatten(), norm, soft, options, _device_list(devices))
    return QualityResult(q.reshape(batch), u.reshape(batch + (6,)), closure.reshape(batch))


def _empty_result(batch: tuple[int, ...], dtype: jnp.dtype) -> QualityResult:
    """The result of an empty batch (no grasp to solve, nothing to compile)."""
    return QualityResult(
        jnp.zeros(batch, dtype), jnp.zeros(batch + (6,), dtype), jnp.zeros(batch, bool)
    )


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
        from jaxgws.paper.cbf import q_distance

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
