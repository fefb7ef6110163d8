"""The solver for ONE grasp, composed of its stages (seeds, descent, polish); the batched program
(:mod:`jaxgws.solver.program`) runs the same stages over chunks of rows."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import Grasp
from jaxgws.solver.descent import descend, exact_value, level_for_width
from jaxgws.solver.norms import ContactModel, Norm
from jaxgws.solver.numerics import safe_norm, torque_preconditioner, unit
from jaxgws.solver.options import SolverOptions
from jaxgws.solver.polish import multipliers, polish_certified
from jaxgws.solver.seeds import lattice_axes, pair_axes, random_directions, screw, screw_products
from jaxgws.solver.support import contact_matrices, lever_arms, matrix_values

# A Q within this many units of the dtype's rounding of h's terms is noise, not force closure:
# float32 left Q of 1e-11 .. 6e-9 on grasps that are not force closure.
ROUNDING_UNITS = 16.0


def rounding_level(u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """Scalar: ``ROUNDING_UNITS`` rounding units of the dtype times the size of the terms of ``h(u)``,
    ``sum_i sum_k |c_ik u_k| + |B_ijk u_k|`` (``u``: ``(6,)``; :func:`contact_matrices`' ``c``, ``B``).

    A computed ``h(u)`` at or below it cannot be told from 0: the products that make up each
    contact value round to this order whatever the torque scale or the object size.
    """
    return ROUNDING_UNITS * jnp.finfo(u.dtype).eps * _terms(u, c, B)


def _terms(u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """The size of the terms of ``h(u)``: ``sum_i sum_k |c_ik u_k| + |B_ijk u_k|``."""
    return jnp.sum(jnp.abs(c * u)) + jnp.sum(jnp.abs(B * u))


def _above_rounding(q: jax.Array, u: jax.Array, c: jax.Array, B: jax.Array) -> jax.Array:
    """``q`` where it exceeds :func:`rounding_level` at ``u``, else 0."""
    return jnp.where(q > rounding_level(u, c, B), q, 0.0)


def _lowest(values: jax.Array, k: int) -> jax.Array:
    """Indices ``(k,)`` of the ``k`` lowest of ``values`` ``(m,)``, lowest first (ties: lower index).

    Repeated argmins rather than ``lax.top_k``: XLA's SPMD partitioner gathers the whole batch
    before a batched sort or top-k, so a caller's ``jit`` over batch-sharded grasps would not stay
    data parallel; an argmin partitions along the batch like any reduction, and ``k`` is small.
    """
    index = jnp.arange(values.shape[0])
    if k == 0:
        return index[:0]
    big = jnp.finfo(values.dtype).max
    values = jnp.where(jnp.isfinite(values), jnp.minimum(values, big), big)

    def pick(j, state):  # a loop, not unrolled: each unrolled pick is compiled code of its own
        values, picked = state
        # argmin as two plain reductions: XLA's CPU code for the variadic (value, index) reduce
        # of argmin is several times slower.
        i = jnp.min(jnp.where(values == jnp.min(values), index, values.shape[0]))
        # inf is above ``big``: never picked again while others remain. Selects, not scatters:
        # a scatter at a per-grasp index becomes a loop over the batch of its own under vmap.
        values = jnp.where(index == i, jnp.inf, values)
        return values, jnp.where(slots == j, i, picked)

    slots = jnp.arange(k)
    return jax.lax.fori_loop(0, k, pick, (values, jnp.zeros(k, index.dtype)))[1]


def _best(directions: jax.Array, c: jax.Array, B: jax.Array, norm: Norm, k: int) -> jax.Array:
    """The ``k`` directions ``(k, 6)`` of ``directions`` ``(m, 6)`` with the lowest exact value."""
    values = jax.vmap(lambda u: exact_value(u, c, B, norm))(directions)
    return directions[_lowest(values, min(k, directions.shape[0]))]


def screws_per_contact(n: int, options: SolverOptions) -> int:
    """Contact screws kept per contact of an ``n``-contact grasp: ``screw_starts``, or more where
    the seeds would not fill the descent starts (two contacts have 2 pair screws; with 2 screws
    each, 8 seeds for 12 starts left a two-finger soft grasp 1.6e-3 above Q)."""
    missing = options.descent_starts - n * (n - 1) - options.random_starts
    return max(options.screw_starts, -(-missing // max(n, 1)))


class Matrices(NamedTuple):
    """What every stage reads of ONE grasp, built once (:func:`grasp_matrices`).

    Attributes:
      arms: ``(n, 3)`` scaled lever arms; c: ``(n, 6)``, B: ``(n, m, 6)``: the contact matrices
        (:func:`contact_matrices`); scale: ``(6,)`` the descent's torque preconditioner.
    """

    arms: jax.Array
    c: jax.Array
    B: jax.Array
    scale: jax.Array


def grasp_matrices(grasp: Grasp, model: ContactModel) -> Matrices:
    """The :class:`Matrices` of ONE grasp."""
    arms = lever_arms(grasp)
    c, B = contact_matrices(grasp, model)
    return Matrices(arms, c, B, torque_preconditioner(arms))


def seed_directions(
    grasp: Grasp, norm: Norm, model: ContactModel, options: SolverOptions
) -> jax.Array:
    """Candidate directions ``(k, 6)`` for ONE grasp: pair screws, best contact screws, best randoms.

    ``k = n (n - 1) + n * m + random_starts``, ``m`` from :func:`screws_per_contact`.
    """
    return seeds_from(grasp_matrices(grasp, model), norm, options)


def seeds_from(matrices: Matrices, norm: Norm, options: SolverOptions) -> jax.Array:
    """:func:`seed_directions` from the grasp's :class:`Matrices`."""
    arms, c, B = matrices.arms, matrices.c, matrices.B
    randoms = random_directions(options.random_directions, c.dtype)
    axes = lattice_axes(options.screw_axes, c.dtype)
    rows, n = jnp.concatenate([c, B.reshape(-1, 6)]), c.shape[0]

    def best_screws(arm: jax.Array) -> jax.Array:
        """The best ``m`` unit screws about the contact at lever ``arm``."""
        products, size = screw_products(rows, arm, axes)
        values = products[:, :n] + safe_norm(products[:, n:].reshape(axes.shape[0], n, -1))
        h = jax.vmap(lambda v: norm.combine(v))(values) / size
        picked = _lowest(h, min(screws_per_contact(n, options), axes.shape[0]))
        return unit(jax.vmap(lambda e: screw(e, arm))(axes[picked]))

    return jnp.concatenate(
        [
            unit(pair_axes(arms)),
            jax.vmap(best_screws)(arms).reshape(-1, 6),
            _best(randoms, c, B, norm, options.random_starts),
        ]
    )


def _narrow_count(starts: int, options: SolverOptions) -> int:
    """How many of ``starts`` descents are narrow starts (at least one wide start remains)."""
    return min(max(options.narrow_starts, 0), starts - 1)


def _start_order(
    values: jax.Array, options: SolverOptions, y: jax.Array | None = None
) -> jax.Array:
    """Indices ``(S,)`` of the seeds the descents start from, by their exact ``values`` ``(k,)``:
    the best seeds, best first, then the best ``narrow_starts`` again (:func:`start_levels`); the
    descents run in ``y = u / s`` (``unit(seeds[order] / scale)``, ``y`` ``(k, 6)``).

    With ``start_spacing > 0`` (and ``y``), the wide starts after the best ``start_best`` skip
    every seed within ``start_spacing`` of a seed taken before it (in rank order), filling up
    from the skipped ones, best first, where too few remain.
    """
    starts = min(options.descent_starts, values.shape[0])
    narrow = _narrow_count(starts, options)
    wide = starts - narrow
    if options.start_spacing <= 0 or y is None:
        order = _lowest(values, wide)
        return jnp.concatenate([order, order[:narrow]])
    k = values.shape[0]
    ranked = _lowest(values, k)
    yr = y[ranked]
    near = jnp.sum((yr[:, None, :] - yr[None, :, :]) ** 2, axis=-1) < options.start_spacing**2
    first = min(options.start_best, wide)

    def take(j, taken):  # seeds in rank order: taken unless near one taken before it
        clash = jnp.any(near[j] & taken & (jnp.arange(k) < j))
        return taken.at[j].set(~clash | (j < first))

    taken = jax.lax.fori_loop(0, k, take, jnp.zeros(k, bool))
    position = jnp.arange(k, dtype=values.dtype)
    order = ranked[_lowest(jnp.where(taken, position, position + k), wide)]
    return jnp.concatenate([order, order[:narrow]])


def start_levels(starts: int, options: SolverOptions) -> np.ndarray:
    """First continuation levels ``(S,)`` of the ``S = starts`` descents of :func:`_start_order`:
    0 (the first width ``descent.width_start``), then the narrow starts' level."""
    narrow = _narrow_count(starts, options)
    level = level_for_width(options.narrow_width, options.descent)
    return np.asarray([0.0] * (starts - narrow) + [level] * narrow)


def escalation_count(seeds: int, options: SolverOptions) -> int:
    """Starts of the second round of descents for a grasp with ``seeds`` seeds: at most
    ``escalation_starts`` and the first round's count, and no more seeds than its wide starts
    left."""
    starts = min(options.descent_starts, seeds)
    wide = starts - _narrow_count(starts, options)
    return max(min(options.escalation_starts, starts, seeds - wide), 0)


def escalation_order(values: jax.Array, order: jax.Array, options: SolverOptions) -> jax.Array:
    """Indices ``(E,)`` of the seeds the second round starts from (``E``:
    :func:`escalation_count`): the best by their ``values`` ``(k,)`` that no wide start of
    ``order`` (:func:`_start_order`) took, best first."""
    wide = order.shape[0] - _narrow_count(order.shape[0], options)
    seeds = jnp.arange(values.shape[0])
    taken = jnp.any(seeds[:, None] == order[None, :wide], axis=1)
    return _lowest(jnp.where(taken, jnp.inf, values), escalation_count(values.shape[0], options))


class _Ends(NamedTuple):
    """Where ONE grasp's descents ended: ``kept`` ``(S,)`` (not dropped), their points ``y``
    ``(S, 6)`` (dropped rows filled), exact ``values`` ``(S,)`` (inf where dropped), the lowest
    ``low``, its unit point ``best`` ``(6,)`` (preconditioned) and its direction ``u`` ``(6,)``."""

    kept: jax.Array
    y: jax.Array
    values: jax.Array
    low: jax.Array
    best: jax.Array
    u: jax.Array


def _ends(y: jax.Array, c, B, scale: jax.Array, norm: Norm) -> _Ends:
    kept = jnp.all(jnp.isfinite(y), axis=-1)
    y = jnp.where(kept[:, None], y, 1.0)
    values = jax.vmap(lambda y: exact_value(scale * y, c, B, norm))(y)
    values = jnp.where(kept & jnp.isfinite(values), values, jnp.inf)
    low = jnp.min(values)
    at_best = jnp.cumsum(values == low) == 1  # the first start at the lowest value
    best = jnp.sum(jnp.where((at_best & (values == low))[:, None], y, 0.0), axis=0)
    return _Ends(kept, y, values, low, best, unit(scale * best))


def _closure(ends: _Ends, c, B, options: SolverOptions) -> jax.Array:
    # Not on a grasp whose best value is noise: h vanishes on a whole cone of directions there.
    low = ends.low
    return (
        jnp.isfinite(low) & (low > rounding_level(ends.u, c, B)) & (low > options.force_closure_tol)
    )


def escalates(
    y: jax.Array, c: jax.Array, B: jax.Array, scale: jax.Array, norm: Norm, options: SolverOptions
) -> jax.Array:
    """Whether ONE grasp's descended ``y`` ``(S, 6)`` (preconditioned; a non-finite row is a
    dropped start) end in distinct basins of close value, which calls for a second round from
    further seeds: a kept descent more than ``escalation_distance`` from the best one, within
    ``escalation_margin`` of its value, the best value above rounding (:func:`rounding_level`)
    and ``force_closure_tol``."""
    e = _ends(y, c, B, scale, norm)
    far = jnp.sum((e.y - e.best) ** 2, axis=-1) > options.escalation_distance**2
    close = e.values <= e.low * (1.0 + options.escalation_margin)
    return _closure(e, c, B, options) & jnp.any(e.kept & far & close)


def below_coarse(
    y: jax.Array, c: jax.Array, B: jax.Array, scale: jax.Array, norm: Norm, options: SolverOptions
) -> jax.Array:
    """Whether ONE float64 grasp's best descended value (``y`` as for :func:`escalates`) lies
    below the float32 steps' width floor (``descent.coarse_rounding`` float32 rounding units of
    the terms of ``h``): those steps descended a function smoothed wider than Q, and a second
    round runs the same starts in float64 throughout (a banana grasp with Q = 7.6e-8 ended 25 %
    high on two CPU devices)."""
    if c.dtype != jnp.float64 or options.descent.coarse_steps <= 0:
        return jnp.zeros((), bool)
    e = _ends(y, c, B, scale, norm)
    eps32 = float(np.finfo(np.float32).eps)
    floor = options.descent.coarse_rounding * eps32 * _terms(e.u, c, B)
    return _closure(e, c, B, options) & (e.low < floor)


def pick_candidates(
    grasp: Grasp,
    seeds: jax.Array,
    y: jax.Array,
    norm: Norm,
    model: ContactModel,
    options: SolverOptions,
) -> jax.Array:
    """The directions to polish ``(p, 6)``, the best first, among ``seeds`` ``(k, 6)`` and the
    descended ``y`` ``(S, 6)`` (preconditioned; a non-finite row is a dropped start)."""
    return candidates_from(grasp_matrices(grasp, model), seeds, y, norm, options)


def candidates_from(
    matrices: Matrices, seeds: jax.Array, y: jax.Array, norm: Norm, options: SolverOptions
) -> jax.Array:
    """:func:`pick_candidates` from the grasp's :class:`Matrices`."""
    c, B, scale = matrices.c, matrices.B, matrices.scale
    kept = jnp.all(jnp.isfinite(y), axis=-1, keepdims=True)
    found = jnp.concatenate([seeds, jnp.where(kept, unit(scale * y), jnp.nan)])
    return _best(found, c, B, norm, options.polish_candidates)


def descend_candidates(
    grasp: Grasp, seeds: jax.Array, norm: Norm, model: ContactModel, options: SolverOptions
) -> jax.Array:
    """Descend from the best of ``seeds`` ``(k, 6)``, and again from the next best where
    :func:`escalates` (from the same, in float64, where :func:`below_coarse`); the directions
    to polish ``(p, 6)``, the best direction met first (``p = polish_candidates``)."""
    m = grasp_matrices(grasp, model)
    c, B, scale = m.c, m.B, m.scale
    values = jax.vmap(lambda u: exact_value(u, c, B, norm))(seeds)
    y = unit(seeds / scale)
    order = _start_order(values, options, y)
    levels = jnp.asarray(start_levels(order.shape[0], options), y.dtype)

    def descents(y0: jax.Array, levels: jax.Array, coarse: bool = True) -> jax.Array:
        return jax.vmap(lambda y0, l0: descend(y0, c, B, scale, norm, options.descent, l0, coarse))(
            y0, levels
        )

    found = descents(y[order], levels)
    if escalation_count(seeds.shape[0], options) > 0:
        more = y[escalation_order(values, order, options)]
        pad = jnp.full((order.shape[0] - more.shape[0], 6), jnp.nan, y.dtype)
        branch = jnp.where(
            below_coarse(found, c, B, scale, norm, options),
            1,
            jnp.where(escalates(found, c, B, scale, norm, options), 2, 0),
        )
        again = jax.lax.switch(
            branch,
            [
                lambda: jnp.full((order.shape[0], 6), jnp.nan, y.dtype),
                lambda: descents(y[order], levels, coarse=False),
                lambda: jnp.concatenate([descents(more, jnp.zeros(more.shape[0], y.dtype)), pad]),
            ],
        )
        found = jnp.concatenate([found, again])
    return candidates_from(m, seeds, found, norm, options)


def _value_or_inf(u: jax.Array, c: jax.Array, B: jax.Array, norm: Norm) -> jax.Array:
    v = exact_value(u, c, B, norm)
    return jnp.where(jnp.isfinite(v), v, jnp.inf)


class PolishSchedule(NamedTuple):
    """The solver's polishes in order, one entry per round (every field ``(R,)``, NumPy).

    Attributes:
      candidate: the descent candidate a round starts from (used where ``from_candidate``).
      from_candidate: whether the round starts from a candidate; else from the best point so far
        or, with ``from_last``, from the previous round's result.
      from_last: see ``from_candidate``.
      threshold: the state-detection tolerance.
      local: whether the tolerances are contact-relative.
    """

    candidate: np.ndarray
    from_candidate: np.ndarray
    from_last: np.ndarray
    threshold: np.ndarray
    local: np.ndarray

    def start(self, k, candidates: jax.Array, best: jax.Array, last: jax.Array) -> jax.Array:
        """The start of round ``k`` (``candidates`` ``(..., p, 6)``, ``best``/``last`` ``(..., 6)``)."""
        take = jnp.asarray(self.candidate)[k]
        candidate = jnp.take(candidates, take, axis=-2)
        other = jnp.where(jnp.asarray(self.from_last)[k], last, best)
        return jnp.where(jnp.asarray(self.from_candidate)[k], candidate, other)


def polish_schedule(candidates: int, options: SolverOptions) -> PolishSchedule:
    """Every candidate (best first) with every threshold, then two polishes with
    contact-relative tolerances, the first from the best point so far, the second from the
    first's result: they land grasps at the boundary of force closure (tiny h, all contacts
    nearly hinged) on h = 0 exactly. The first rounds (candidate 0 with each threshold) are the
    ones the batched solver runs until a KKT point.
    """
    thresholds = options.polish_thresholds
    rounds = candidates * len(thresholds)
    edge = np.ones(2, bool)  # the two contact-relative rounds
    return PolishSchedule(
        candidate=np.concatenate([np.repeat(np.arange(candidates), len(thresholds)), [0, 0]]),
        from_candidate=np.concatenate([np.ones(rounds, bool), ~edge]),
        from_last=np.concatenate([np.zeros(rounds, bool), [False, True]]),
        threshold=np.asarray(list(thresholds) * candidates + [0.01, 0.01]),
        local=np.concatenate([np.zeros(rounds, bool), edge]),
    )


def polish_rounds(
    grasp: Grasp,
    polish_from: jax.Array,
    best: jax.Array,
    norm: Norm,
    model: ContactModel,
    options: SolverOptions,
) -> jax.Array:
    """Every polish of :func:`polish_schedule` from ``polish_from`` ``(p, 6)``; the best of them
    and ``best``."""
    c, B = contact_matrices(grasp, model)
    # One after another in a single scan, so that one polish body is compiled.
    schedule = polish_schedule(polish_from.shape[0], options)
    threshold = jnp.asarray(schedule.threshold, c.dtype)

    def one_round(carry, k):
        best, best_value, last = carry
        u0 = schedule.start(k, polish_from, best, last)
        local = jnp.asarray(schedule.local)[k]
        u = polish_certified(u0, c, B, norm, threshold[k], options.polish_iterations, local)[0]
        v = _value_or_inf(u, c, B, norm)
        better = v < best_value
        return (jnp.where(better, u, best), jnp.where(better, v, best_value), u), None

    start = (best, _value_or_inf(best, c, B, norm), best)
    (best, _, _), _ = jax.lax.scan(one_round, start, jnp.arange(len(schedule.local)))
    return best


def refine_direction(
    grasp: Grasp, seeds: jax.Array, norm: Norm, model: ContactModel, options: SolverOptions
) -> jax.Array:
    """Descend from the best of ``seeds`` ``(k, 6)`` and polish; the best unit direction ``(6,)``."""
    polish_from = descend_candidates(grasp, seeds, norm, model, options)
    return polish_rounds(grasp, polish_from, polish_from[0], norm, model, options)


def solve_direction(
    grasp: Grasp, norm: Norm, model: ContactModel, options: SolverOptions
) -> jax.Array:
    """The minimising unit direction ``(6,)`` for ONE grasp (``contacts``: ``(n, 3)``)."""
    return refine_direction(
        grasp, seed_directions(grasp, norm, model, options), norm, model, options
    )


def _finish_one(
    grasp: Grasp, u: jax.Array, norm: Norm, model: ContactModel, options: SolverOptions
):
    """``(q, u, closure)`` at the direction ``u``, with the envelope-theorem gradient of q."""
    u = jax.lax.stop_gradient(u)
    c, B = contact_matrices(grasp, model)
    q = norm.combine(matrix_values(u, c, B))
    # Envelope theorem: dQ = u* . dg with the contact forces of the optimal subgradient held fixed
    # (q = u* . g at the optimum). Differentiating h itself would be wrong at the kinks where the
    # minimiser sits: a hinged contact contributes a share s_i in [0, 1], not 0 or 1.
    s, tau = jax.lax.stop_gradient(multipliers(u, c, B, norm))
    lagrangian = u @ (jnp.sum(s[:, None] * c, axis=0) + jnp.einsum("nmk,nm->k", B, tau))
    q = jax.lax.stop_gradient(q) + (lagrangian - jax.lax.stop_gradient(lagrangian))
    closure = (q > options.force_closure_tol) & (q > rounding_level(u, c, B))
    return jnp.where(closure, q, 0.0), u, closure
