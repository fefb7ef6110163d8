"""The batched solver program: every stage of :mod:`jaxgws.solver.per_grasp` over the rows of a
batch, as one program per batch size and options.

The seeds (:mod:`jaxgws.solver.seeds`) are scored on every row, and the grasps a seed certifies
as Q = 0 skip the rest; the descent (:mod:`jaxgws.solver.descent`, in pieces, merging starts that
join a better-seeded start's path) and the polish (:mod:`jaxgws.solver.polish`, rounds until a KKT
point) run over fixed chunks of the rows still open (:mod:`jaxgws.solver.rows`) and stop after
them. Eagerly, :class:`_Engine` runs this program compiled for the padded batch size on every
device's share (``shard_map``); under a caller's ``jit``/``grad``/``vmap`` the same program is
inlined (:func:`_solve_traced`) under ``stop_gradient``, and ``h(u*)`` is re-evaluated
differentiably (Danskin), so ``jax.grad`` needs no differentiation through iterations.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import Grasp
from jaxgws.solver.descent import descend_steps, exact_value
from jaxgws.solver.norms import ContactModel, Norm
from jaxgws.solver.numerics import unit
from jaxgws.solver.options import SolverOptions
from jaxgws.solver.per_grasp import (
    Matrices,
    _above_rounding,
    _finish_one,
    _start_order,
    _value_or_inf,
    below_coarse,
    candidates_from,
    escalates,
    escalation_count,
    escalation_order,
    grasp_matrices,
    polish_schedule,
    seeds_from,
    start_levels,
)
from jaxgws.solver.polish import polish_certified
from jaxgws.solver.rows import (
    DESCENT_CHUNK,
    REFINE_CHUNK,
    SEED_CHUNK,
    _chunk,
    _compact,
    _in_chunks,
    _over_open,
    _pow2,
    _take,
)
from jaxgws.solver.support import matrix_values
from jaxgws.solver.xla_options import options_for


class _Seeded(NamedTuple):
    """The seed stage of ``b`` grasps.

    Attributes:
      seeds: ``(b, k, 6)`` candidate directions.
      best: ``(b, 6)`` the best seed; value: ``(b,)`` its exact value (0 at rounding level).
      starts: ``(b, S, 6)`` the descents' starts (preconditioned unit coordinates).
      more: ``(b, S, 6)`` the second round's starts in their first ``E`` rows
        (:func:`escalation_count`; the rest repeat the first).
    """

    seeds: jax.Array
    best: jax.Array
    value: jax.Array
    starts: jax.Array
    more: jax.Array


class _Descents(NamedTuple):
    """The descents of ``b`` grasps with ``S`` starts each, between pieces.

    Attributes:
      y: ``(b, S, 6)`` unit points; level: ``(b, S)`` continuation levels;
      kept: ``(b, S)`` whether the start still runs (not merged, its grasp open).
    """

    y: jax.Array
    level: jax.Array
    kept: jax.Array


def _seed_chunk(matrices: Matrices, norm: Norm, options: SolverOptions) -> _Seeded:
    """Seeds ``(b, k, 6)``, the best one ``(b, 6)`` and its exact value ``(b,)``, and the descents'
    starts ``(b, S, 6)`` (preconditioned), from the :class:`Matrices` of ``b`` grasps."""

    def one(m: Matrices):
        seeds = seeds_from(m, norm, options)
        c, B = m.c, m.B
        values = jax.vmap(lambda u: exact_value(u, c, B, norm))(seeds)
        y = unit(seeds / m.scale)
        order = _start_order(values, options, y)  # its first is the best seed
        more = escalation_order(values, order, options)
        pad = jnp.broadcast_to(order[:1], (order.shape[0] - more.shape[0],))
        more = jnp.concatenate([more, pad])  # unused rows: the best seed
        best = seeds[order[0]]
        # A best seed at rounding level certifies Q = 0: the grasp skips the descent.
        value = _above_rounding(norm.combine(matrix_values(best, c, B)), best, c, B)
        return _Seeded(seeds, best, value, y[order], y[more])

    return jax.vmap(one)(matrices)


def merge_starts(y: jax.Array, kept: jax.Array, distance: float) -> jax.Array:
    """``kept`` ``(b, S)`` less every start whose ``y`` ``(b, S, 6)`` lies within ``distance`` of
    a kept start of its grasp ranked before it (starts are ranked by their seed's value)."""
    y, kept = jnp.asarray(y), jnp.asarray(kept)
    # The y are unit vectors: ||y_s - y_r||^2 = 2 - 2 y_s . y_r, products written as sums (XLA's
    # CPU dot runs one library call per grasp).
    near = 1.0 - jnp.sum(y[:, :, None, :] * y[:, None, :, :], axis=-1) < 0.5 * distance**2
    earlier = jnp.arange(y.shape[1])

    def merge(s, kept):  # a loop over the starts in rank order (unrolled, each is compiled anew)
        drop = jnp.any(near[:, s, :] & kept & (earlier < s), axis=1)
        return kept.at[:, s].set(kept[:, s] & ~drop)

    return jax.lax.fori_loop(1, y.shape[1], merge, kept)


def _merge_open(y: jax.Array, kept: jax.Array, merging: jax.Array, options) -> jax.Array:
    """:func:`merge_starts` (if ``merging``) on the grasps with a kept start, in chunks: the
    others cost nothing."""
    chunk = _chunk(y.shape[0], REFINE_CHUNK)
    index, count = _compact(jnp.any(kept, axis=1) & merging, chunk)

    def run(rows, part):
        return merge_starts(_take(y, rows), part, options.merge_distance)

    return _over_open(index, count, chunk, run, kept)


def _escalating(matrices: Matrices, y: jax.Array, open_: jax.Array, norm: Norm, options):
    """Whether each grasp's descended ``y`` ``(b, S, 6)`` :func:`escalates` and whether it ends
    :func:`below_coarse` (both ``(b,)``), on the ``open_`` grasps, in chunks; the others are
    False."""
    chunk = _chunk(y.shape[0], REFINE_CHUNK)
    index, count = _compact(open_, chunk)

    def run(rows, part):
        def one(m: Matrices, y: jax.Array) -> tuple[jax.Array, jax.Array]:
            return (
                escalates(y, m.c, m.B, m.scale, norm, options),
                below_coarse(y, m.c, m.B, m.scale, norm, options),
            )

        return jax.vmap(one)(*_take((matrices, y), rows))

    none = jnp.zeros(y.shape[0], bool)
    return _over_open(index, count, chunk, run, (none, none))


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


def _descend_open(
    matrices: Matrices, seeded: _Seeded, open_: jax.Array, norm: Norm, options: SolverOptions
):
    """The descended starts ``(b, R S, 6)`` of the open grasps (NaN rows: merged starts and those
    of rounds a grasp skips), ``R``: 1, or 2 with escalation.

    The descents run one row per start, on the starts still kept, in pieces that end at the steps
    of ``merge_at``; after each, :func:`merge_starts` drops the starts that have joined the path
    of a better-seeded start of their grasp. Each piece runs the chunks of kept starts only. The
    second round (one loop body with the first) descends ``seeded.more`` of the grasps whose first
    round :func:`escalates`, and the first round's starts again, in float64 throughout, of those
    whose first round ends :func:`below_coarse`.
    """
    y0 = seeded.starts
    b, count, _ = y0.shape
    chunk = _chunk(b * count, DESCENT_CHUNK)
    firsts, ends, merging = (jnp.asarray(x) for x in _pieces(options))

    def piece(k, state: _Descents, coarse: jax.Array | bool = True) -> _Descents:
        first, steps = firsts[k], ends[k] - firsts[k]
        index, rows_kept = _compact(state.kept.reshape(-1), chunk)

        def run(rows, part):
            def one(c: jax.Array, B: jax.Array, scale: jax.Array, y, level):
                return descend_steps(
                    y, level, c, B, scale, norm, options.descent, first, steps, coarse
                )

            m = _take(matrices, rows // count)
            return jax.vmap(one)(m.c, m.B, m.scale, *part)

        flat = (state.y.reshape(-1, 6), state.level.reshape(-1))
        y, level = _over_open(index, rows_kept, chunk, run, flat)
        y, level = y.reshape(b, count, 6), level.reshape(b, count)
        return _Descents(y, level, _merge_open(y, state.kept, merging[k], options))

    def descents(start: _Descents, coarse: jax.Array | bool = True) -> jax.Array:
        pieces = functools.partial(piece, coarse=coarse)
        state = jax.lax.fori_loop(0, firsts.shape[0], pieces, start)
        return jnp.where(state.kept[..., None], state.y, jnp.nan)

    kept = jnp.broadcast_to(open_[:, None], (b, count))
    levels = jnp.broadcast_to(jnp.asarray(start_levels(count, options), y0.dtype), (b, count))
    more = escalation_count(seeded.seeds.shape[1], options)
    if more == 0:
        return descents(_Descents(y0, levels, kept))
    second = jnp.arange(count) < more  # the rows of ``seeded.more`` that are seeds

    def round_(r, state):
        found, kept, again = state  # again: (b,) the grasps descending their starts again
        first = r == 0
        start = jnp.where(first | again[:, None, None], y0, seeded.more)
        level = jnp.where(first | again[:, None], levels, 0.0)
        y = descents(_Descents(start, level, kept), coarse=first)
        basins, fine = _escalating(matrices, y, open_ & first, norm, options)
        return found.at[r].set(y), (basins[:, None] & second) | fine[:, None], fine

    # One loop over the two rounds, so that the descent's pieces are compiled once.
    found = jnp.zeros((2, b, count, 6), y0.dtype)
    found = jax.lax.fori_loop(0, 2, round_, (found, kept, jnp.zeros(b, bool)))[0]
    return jnp.concatenate([found[0], found[1]], axis=1)


class _PolishState(NamedTuple):
    """The polish rounds' state over the rows of one device (``b`` grasps).

    Attributes:
      best: ``(b, 6)`` best direction so far.
      value: ``(b,)`` its exact value.
      last: ``(b, 6)`` the previous round's result.
      pending: ``(b,)`` whether the grasp runs the next round.
    """

    best: jax.Array
    value: jax.Array
    last: jax.Array
    pending: jax.Array


def _polish_open(matrices: Matrices, polish_from, value, open_, norm: Norm, options):
    """The best direction ``(b, 6)`` of every open grasp, polishing only while it pays.

    The best descent result is polished with each threshold in turn until a polish lands on a KKT
    point; only the grasps where none does run the rest of :func:`polish_schedule`. Each round
    runs the chunks of the grasps it polishes only, in schedule order.
    """
    b = polish_from.shape[0]
    chunk = _chunk(b, REFINE_CHUNK)
    schedule = polish_schedule(polish_from.shape[1], options)
    first = len(options.polish_thresholds)  # candidate 0 with every threshold
    local = jnp.asarray(schedule.local)
    threshold = jnp.asarray(schedule.threshold, polish_from.dtype)

    def round_(k, state: _PolishState) -> _PolishState:
        index, pending = _compact(state.pending, chunk)

        def run(rows, part: _PolishState) -> _PolishState:
            m, from_ = _take((matrices, polish_from), rows)
            u0 = schedule.start(k, from_, part.best, part.last)

            def one(c: jax.Array, B: jax.Array, u0: jax.Array):
                u, kkt = polish_certified(
                    u0, c, B, norm, threshold[k], options.polish_iterations, local[k]
                )
                return u, _value_or_inf(u, c, B, norm), kkt

            u, v, kkt = jax.vmap(one)(m.c, m.B, u0)
            better = v < part.value
            return _PolishState(
                jnp.where(better[:, None], u, part.best),
                jnp.where(better, v, part.value),
                u,
                (k >= first) | ~kkt,  # after the first rounds every open grasp runs them all
            )

        return _over_open(index, pending, chunk, run, state)

    start = polish_from[:, 0]
    state = _PolishState(start, value, start, open_)
    return jax.lax.fori_loop(0, len(schedule.local), round_, state).best


def _solve_rows(
    grasp: Grasp, valid: jax.Array, norm: Norm, model: ContactModel, options: SolverOptions
):
    """The solver's unit direction ``(b, 6)`` and its value ``(b,)`` (0 at rounding level) for the
    grasps of one device (``valid`` ``(b,)``: the rows that are grasps rather than padding), as
    one program.

    The seeds are scored on every row; the grasps where a seed certifies Q = 0 (most sampled
    candidates that are not force closure) and the padding skip the rest: the descent, the
    candidates and the polish run over fixed chunks of the rows still open, gathered in order, and
    stop after them. Every stage reads the grasps' :class:`Matrices`, built once.
    """
    b = grasp.mu.shape[0]
    matrices = jax.vmap(lambda g: grasp_matrices(g, model))(grasp)
    seed = functools.partial(_seed_chunk, norm=norm, options=options)
    seeded = _in_chunks(seed, matrices, _chunk(b, SEED_CHUNK))
    seeds, best, value = seeded.seeds, seeded.best, seeded.value
    open_ = valid & ~(value <= options.force_closure_tol)
    found = _descend_open(matrices, seeded, open_, norm, options)

    chunk = _chunk(b, REFINE_CHUNK)
    index, count = _compact(open_, chunk)

    def candidates(rows, part):
        def one(m: Matrices, s: jax.Array, y: jax.Array):
            polish_from = candidates_from(m, s, y, norm, options)
            return polish_from, _value_or_inf(polish_from[0], m.c, m.B, norm)

        return jax.vmap(one)(*_take((matrices, seeds, found), rows))

    count_p = options.polish_candidates
    polish_from = jnp.broadcast_to(
        best[:, None], (b, min(count_p, seeds.shape[1] + found.shape[1]), 6)
    )
    polish_from, start_value = _over_open(index, count, chunk, candidates, (polish_from, value))
    polished = _polish_open(matrices, polish_from, start_value, open_, norm, options)
    u = jnp.where(open_[:, None], polished, best)

    def value_at(u: jax.Array, m: Matrices) -> jax.Array:
        return _above_rounding(norm.combine(matrix_values(u, m.c, m.B)), u, m.c, m.B)

    return u, jax.vmap(value_at)(u, matrices)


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


def _on_devices(
    grasp: Grasp, valid: jax.Array, norm: Norm, model: ContactModel, options, devices: tuple
):
    """:func:`_solve_rows` (direction and value) on every device's share of the rows
    (``shard_map`` over a 1-D mesh of ``devices``, no collective), or on the rows as they are for
    one device."""
    static = (norm, model, options)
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
_inlined = jax.jit(_on_devices, static_argnames=("norm", "model", "options", "devices"))


def _solve_traced(
    grasp: Grasp, norm: Norm, model: ContactModel, options: SolverOptions, devices: tuple
):
    """``(q, u, closure)`` of a flat batch under ``jit``/``grad``/``vmap``: the directions ``u*``
    under ``stop_gradient``, and ``h(u*)`` re-evaluated differentiably (Danskin)."""
    solve = jax.lax.stop_gradient(grasp)
    if not _is_traced(solve):  # an eager grad: the eager call's program, compiled once per size
        u = jnp.asarray(_engine(norm, model, options, devices)(solve)[1])
    else:
        if solve.mu.shape[0] < len(devices) or jax.sharding.get_abstract_mesh().manual_axes:
            devices = devices[:1]  # inside a caller's shard_map: the rows are this device's
        u = _directions_inlined(solve, norm, model, options, devices)
        if len(devices) > 1:  # the value and its gradient along the batch, not on every device
            from jaxgws.solver.sharding import batch_sharding

            grasp, u = jax.lax.with_sharding_constraint((grasp, u), batch_sharding(devices))
    return _finished(grasp, u, norm, model, options)


@functools.partial(jax.jit, static_argnames=("norm", "model", "options"))
def _finished(grasp: Grasp, u: jax.Array, norm: Norm, model: ContactModel, options: SolverOptions):
    """``(q, u, closure)`` at the directions ``u`` ``(k, 6)``; jitted so that an eager grad
    compiles it as one small program (its multipliers' loops op by op compile one by one)."""
    return jax.vmap(lambda g, u: _finish_one(g, u, norm, model, options))(grasp, u)


def _directions_inlined(
    solve: Grasp, norm: Norm, model: ContactModel, options: SolverOptions, devices: tuple
) -> jax.Array:
    """``(k, 6)`` minimising directions of a traced flat batch on ``devices``, the program
    inlined."""
    take, valid, held = _padding(solve.mu.shape[0], len(devices))
    if take is not None:  # a gather along the batch: under a caller's jit it moves rows
        solve = jax.tree_util.tree_map(lambda x: x[take], solve)
    # The barrier keeps the caller's operations on the inputs out of the solver's fusions and
    # the padding mask from being folded in, so that the program computes what it does eagerly.
    solve, valid = jax.lax.optimization_barrier((solve, jnp.asarray(valid)))
    u = _inlined(solve, valid, norm, model, options, devices)[0]
    return u if held is None else u[held]


class _Engine:
    """The solver program for one set of static options on ``devices``, compiled once per batch
    size, with the CPU compile options on CPU; inputs and outputs are NumPy arrays.

    A batch runs the program of an already compiled batch size up to 4x larger: the padding rows
    skip all but the seeds, and a short last chunk (the CLI's) compiles nothing.
    """

    def __init__(self, norm: Norm, model: ContactModel, options: SolverOptions, devices: tuple):
        self.norm, self.model, self.options, self.devices = norm, model, options, devices
        self.sizes: set[int] = set()  # padded batch sizes compiled (or being compiled)
        self.executables: dict = {}

        def program(valid: jax.Array, *leaves: jax.Array):
            u, q = _on_devices(Grasp(*leaves), valid, norm, model, options, devices)
            closure = q > options.force_closure_tol
            return jnp.where(closure, q, 0.0), u, closure

        self._jit = jax.jit(program, compiler_options=options_for(devices[0].platform))
        if len(devices) == 1:
            self.sharding = jax.sharding.SingleDeviceSharding(devices[0])
        else:
            from jaxgws.solver.sharding import batch_sharding

            self.sharding = batch_sharding(devices)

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
def _engine(norm: Norm, model: ContactModel, options: SolverOptions, devices: tuple) -> _Engine:
    return _Engine(norm, model, options, devices)


def _device_list(devices) -> tuple:
    if devices is None:
        return tuple(jax.local_devices())
    devices = tuple(devices)
    if not devices or not all(isinstance(d, jax.Device) for d in devices):
        raise TypeError(f"devices must be a non-empty sequence of jax.Device, got {devices!r}")
    return devices


def _is_traced(grasp: Grasp) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(grasp))


def _solve_flat(
    grasp: Grasp, norm: Norm, model: ContactModel, options: SolverOptions, devices: tuple
):
    """``(q, u, closure)`` of a flat batch: the solver program compiled for the batch size, or,
    for traced inputs (``grad``, ``jit``, ``vmap``), the same program inlined into the caller's."""
    if _is_traced(grasp):
        return _solve_traced(grasp, norm, model, options, devices)
    q, u, closure = _engine(norm, model, options, devices)(grasp)
    return jnp.asarray(q), jnp.asarray(u), jnp.asarray(closure)
