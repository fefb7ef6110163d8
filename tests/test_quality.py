"""The exact solver against independent references: certified YCB intervals, the CPU certified
reference, provable zeros, exact identities (rigid motion, scaling, orderings), finite differences.

Batches are kept at sizes that pad to 16 or 32 grasps, so the whole file compiles few programs.
"""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import DATA, load_certified
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxgws.reference import certified_q
from jaxgws.solver import SolverOptions, compile_for, ferrari_canny, quality, solve_direction
from jaxgws.solver.norms import HARD, L1, LINF
from jaxgws.solver.per_grasp import (
    _start_order,
    below_coarse,
    escalates,
    escalation_count,
    escalation_order,
    screws_per_contact,
    start_levels,
)
from jaxgws.solver.program import _engine, _inlined, merge_starts
from jaxgws.solver.rows import _compact, _over_open
from jaxgws.solver.support import support_value
from jaxgws.solver.xla_options import cpu_options

SETS = [
    "011_banana_n3_linf_ts1",
    "035_power_drill_n4_linf_ts1",
    "021_bleach_cleanser_n5_linf_ts1",
    "005_tomato_soup_can_n3_linf_ts10",
    "004_sugar_box_n4_l1_ts1",
]


def _kwargs(d: dict) -> dict:
    return dict(mu=float(d["mu"]), torque_scale=float(d["torque_scale"]), norm=str(d["norm"]))


@pytest.fixture(scope="module")
def drill() -> dict:
    return load_certified("035_power_drill_n4_linf_ts1")


@pytest.fixture(scope="module")
def banana() -> dict:
    return load_certified("011_banana_n3_linf_ts1")


@pytest.mark.parametrize("name", SETS)
def test_matches_certified_intervals(name):
    """Every shipped force-closure grasp: q inside [lower, upper], up to 1e-6 relative."""
    d = load_certified(name)
    res = quality(d["contacts"], d["normals"], d["com"], **_kwargs(d))
    q = np.asarray(res.q)
    assert np.all(q >= d["q_lower"] * (1 - 1e-9)), "q below the certified lower bound"
    rel = np.abs(q - d["q_upper"]) / d["q_upper"]
    assert rel.max() <= 1e-6, f"max relative error {rel.max():.2e}"
    assert np.all(np.asarray(res.force_closure))
    # q is h at the returned direction, evaluated exactly.
    u = np.asarray(res.direction)
    np.testing.assert_allclose(np.linalg.norm(u, axis=-1), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    "name, key",
    [
        ("011_banana_n3_linf_ts1", "banana"),
        ("035_power_drill_n4_linf_ts1", "drill"),
        ("021_bleach_cleanser_n5_linf_ts1", "cleanser"),
    ],
)
def test_antipodal_pool_misses_within_1e3(name, key):
    """The antipodal pool's grasps that the solver once left 1-4% high (``antipodal_pool_misses``,
    same com, mu and torque scale as the set), in one batch with the set's non-force-closure
    grasps (a program the set's tests compile anyway): within 1e-3 of Q, proved by the certified
    lower bound since q >= Q; the others stay exactly 0. The drill's and the cleanser's need the
    second round of descents (another local minimum; the banana's, the float32 width floor)."""
    d, m = load_certified(name), np.load(DATA / "antipodal_pool_misses.npz")
    np.testing.assert_allclose(m[f"{key}_com"], d["com"], rtol=0, atol=1e-15)
    c = np.concatenate([m[f"{key}_contacts"], d["nonfc_contacts"]])
    n = np.concatenate([m[f"{key}_normals"], d["nonfc_normals"]])
    q = np.asarray(quality(c, n, d["com"], **_kwargs(d)).q)
    k, lower = len(m[f"{key}_q_lower"]), m[f"{key}_q_lower"]
    assert np.all(m[f"{key}_q_before"] > lower * (1 + 1e-2))  # they were misses
    assert np.all((q[:k] - lower) / lower <= 1e-3), (q[:k] - lower) / lower
    assert np.all(q[k:] == 0.0)


@pytest.mark.parametrize("name", SETS[:2] + SETS[4:])
def test_non_force_closure_exactly_zero(name):
    d = load_certified(name)
    res = quality(d["nonfc_contacts"], d["nonfc_normals"], d["com"], **_kwargs(d))
    assert np.all(np.asarray(res.q) == 0.0)
    assert not np.any(np.asarray(res.force_closure))


def test_provable_zeros():
    """Two contacts (rotation about their line is free), and all normals alike (pull away)."""
    rng = np.random.default_rng(0)
    two = rng.normal(size=(16, 2, 3)) * 0.05
    n_two = -two / np.linalg.norm(two, axis=-1, keepdims=True)
    assert np.all(np.asarray(ferrari_canny(two, n_two, np.zeros(3), mu=0.5)) == 0.0)
    pts = rng.normal(size=(16, 4, 3)) * 0.05
    same = np.broadcast_to([0.0, 0.0, 1.0], pts.shape)
    assert np.all(np.asarray(ferrari_canny(pts, same, np.zeros(3), mu=0.9)) == 0.0)


def test_cube_faces_against_closed_form():
    """Six contacts at the face centres of a cube, com at its centre: an FC grasp whose Q is
    bracketed in closed form (tests/test_reference.py derives the brackets and certifies them):
    L-inf ``4 mu b`` and L1 ``mu b sqrt(2/3)`` from above (directions that attain them, which the
    solver must find), the certified lower bounds ``(1 - 5e-5)`` and ``(1 - 2e-5)`` times them."""
    a, mu = 0.05, 0.3
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    b = 1.0 * a  # torque_scale x half-width
    for norm, upper, gap in (("linf", 4 * mu * b, 5e-5), ("l1", mu * b * np.sqrt(2 / 3), 2e-5)):
        q = float(ferrari_canny(a * axes, -axes, np.zeros(3), mu=mu, norm=norm))
        assert upper * (1 - gap) <= q <= upper * (1 + 1e-9), (norm, q / upper)


def test_rigid_motion_and_scaling(drill):
    """Q is invariant under rotation/translation of the whole grasp, under reordering of the
    contacts, and under scaling the object by s with torque_scale / s."""
    c, n, com = drill["contacts"][:16], drill["normals"][:16], drill["com"]
    q0 = np.asarray(ferrari_canny(c, n, com, mu=0.3))
    rot, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    shift = np.array([0.3, -0.2, 0.1])
    q_rot = np.asarray(ferrari_canny(c @ rot.T + shift, n @ rot.T, com @ rot.T + shift, mu=0.3))
    np.testing.assert_allclose(q_rot, q0, rtol=1e-7)
    perm = [2, 0, 3, 1]
    np.testing.assert_allclose(
        np.asarray(ferrari_canny(c[:, perm], n[:, perm], com, mu=0.3)), q0, rtol=1e-7
    )
    s = 3.0
    q_big = np.asarray(ferrari_canny(s * c, n, s * com, mu=0.3, torque_scale=1 / s))
    np.testing.assert_allclose(q_big, q0, rtol=1e-7)


def test_orderings(drill):
    """L1 <= L-inf <= n L1; more friction never lowers Q; a duplicated contact leaves L1 unchanged."""
    c, n, com = drill["contacts"][:16], drill["normals"][:16], drill["com"]
    q_inf = np.asarray(ferrari_canny(c, n, com, mu=0.3))
    q_1 = np.asarray(ferrari_canny(c, n, com, mu=0.3, norm="l1"))
    assert np.all(q_1 <= q_inf * (1 + 1e-9))
    assert np.all(q_inf <= 4 * q_1 * (1 + 1e-9))
    q_more = np.asarray(ferrari_canny(c, n, com, mu=0.5))
    assert np.all(q_more >= q_inf * (1 - 1e-9))
    assert np.all(q_more > q_inf * 1.01)  # strictly more on these grasps
    dup_c = np.concatenate([c, c[:, :1]], axis=1)
    dup_n = np.concatenate([n, n[:, :1]], axis=1)
    q_1_dup = np.asarray(ferrari_canny(dup_c, dup_n, com, mu=0.3, norm="l1"))
    np.testing.assert_allclose(q_1_dup, q_1, rtol=1e-6)
    # A duplicated contact doubles its force set in the Minkowski sum: L-inf can only grow.
    assert np.all(np.asarray(ferrari_canny(dup_c, dup_n, com, mu=0.3)) >= q_inf * (1 - 1e-9))


def test_l1_basin_regression(drill):
    """Drill grasp 0 under L1 once stopped at a local minimum 13% above the certified value."""
    c, n, com = drill["contacts"][0], drill["normals"][0], drill["com"]
    q = float(ferrari_canny(c, n, com, mu=0.3, norm="l1"))
    up = float(certified_q(c, n, com, mu=0.3, norm="l1", tol=1e-8).upper)
    assert q <= up * (1 + 1e-6)


def test_barely_force_closure_grasps_reach_certified_q():
    """Grasps with Q at 0.04-3.5% of their pool's median: a continuation tied to the step count
    once left every start stalled at a kink, 3% to 194% above Q."""
    d = np.load(pathlib.Path(__file__).parent / "data" / "barely_fc.npz")
    groups: dict = {}
    for j in range(len(d.files) // 8):
        key = (
            str(d[f"g{j:02d}_object"]),
            str(d[f"g{j:02d}_norm"]),
            float(d[f"g{j:02d}_torque_scale"]),
        )
        groups.setdefault(key, []).append(j)
    for (_, norm, torque_scale), rows in groups.items():
        take = np.resize(rows, 16)  # one padded size: the file's other tests compiled it
        c, n, lower, upper = (
            np.stack([d[f"g{j:02d}_{field}"] for j in take])
            for field in ("contacts", "normals", "q_lower", "q_upper")
        )
        com = d[f"g{rows[0]:02d}_com"]
        q = np.asarray(ferrari_canny(c, n, com, mu=0.3, norm=norm, torque_scale=torque_scale))
        assert np.all(q >= lower * (1 - 1e-9))
        rel = q / upper - 1
        assert rel.max() <= 1e-4, f"{norm}, torque_scale {torque_scale}: {rel.max():.2e}"


def test_batch_shapes_and_vmap_equal_loop(banana):
    c, n, com = banana["contacts"][:4], banana["normals"][:4], banana["com"]
    flat = np.asarray(ferrari_canny(c, n, com, mu=0.3))
    loop = np.array([float(ferrari_canny(c[i], n[i], com, mu=0.3)) for i in range(4)])
    np.testing.assert_allclose(flat, loop, rtol=1e-12)
    grid = np.asarray(ferrari_canny(c.reshape(2, 2, 3, 3), n.reshape(2, 2, 3, 3), com, mu=0.3))
    assert grid.shape == (2, 2)
    np.testing.assert_allclose(grid.ravel(), flat, rtol=1e-12)
    # Per-grasp mu and com broadcast against the batch.
    per = np.asarray(ferrari_canny(c, n, np.broadcast_to(com, (4, 3)), mu=np.full(4, 0.3)))
    np.testing.assert_allclose(per, flat, rtol=1e-12)


def _compiled():
    """Compiled batch shapes of the solver program (one CPU device, hard fingers, L-inf)."""
    return set(_engine(LINF, HARD, SolverOptions(), tuple(jax.local_devices())).executables)


def test_no_recompile_for_same_shapes(drill):
    c, n, com = drill["contacts"][:16], drill["normals"][:16], drill["com"]
    ferrari_canny(c, n, com, mu=0.3).block_until_ready()
    before = _compiled()
    assert before
    ferrari_canny(c + 1e-3, n, com + 1e-3, mu=0.35).block_until_ready()
    ferrari_canny(c[:12], n[:12], com, mu=0.3).block_until_ready()  # pads to 16 as well
    assert _compiled() == before
    # An eager gradient solves with the same program; only h(u*) is differentiated apart.
    inlined = _inlined._cache_size()
    grad = jax.grad(lambda p: ferrari_canny(p, n, com, mu=0.3).sum())(jnp.asarray(c))
    assert _compiled() == before and _inlined._cache_size() == inlined
    assert np.all(np.isfinite(np.asarray(grad)))


def test_chunks_run_the_listed_rows_in_order_and_skip_the_rest():
    mask = jnp.asarray([False, True, True, False, True, False, False, False, False, False])
    index, count = _compact(mask, 4)
    assert int(count) == 3 and index.tolist() == [1, 2, 4] + [10] * 9  # 10: past the end
    calls = []

    def body(rows, part):
        calls.append(rows.shape)
        return (part[0] + 100.0 * rows.astype(float), part[1] + 1)

    x, runs = jnp.arange(10.0), jnp.zeros(10, jnp.int32)
    out, seen = jax.jit(lambda i, c, s: _over_open(i, c, 4, body, s))(index, count, (x, runs))
    np.testing.assert_array_equal(out, np.arange(10.0) + 100.0 * np.asarray(mask) * np.arange(10))
    # The listed rows ran once each; the others, and the two chunks after the count, never ran.
    assert seen.tolist() == np.asarray(mask, int).tolist() and calls == [(4,)]
    none, zero = _compact(jnp.zeros(10, bool), 4)
    out, seen = _over_open(none, zero, 4, body, (x, runs))
    assert int(zero) == 0 and not np.any(np.asarray(seen))


def test_compile_for_leaves_nothing_to_compile(drill):
    """A batch size no other test uses (100 pads to 128), so the program cannot be cached already."""
    index = np.arange(100) % len(drill["contacts"])
    c, n, com = drill["contacts"][index], drill["normals"][index], drill["com"]
    compile_for(c[:1], n[:1], com, mu=0.31, size=100)
    before = _compiled()
    ferrari_canny(c, n, com, mu=0.3).block_until_ready()
    assert _compiled() == before
    # A shorter batch (a last chunk) runs the program compiled for 100 rather than its own.
    short = np.asarray(ferrari_canny(c[:60], n[:60], com, mu=0.3))
    assert _compiled() == before
    # Its padding rows skip the solve and never reach the results.
    np.testing.assert_allclose(short, np.asarray(ferrari_canny(c, n, com, mu=0.3))[:60], rtol=1e-12)


def test_jit_equals_eager(drill):
    """One program: under the caller's jit (with the solver's CPU options) it gives the eager
    results, seed-certified non-FC grasps included, and its gradient is finite."""
    c = np.concatenate([drill["contacts"][:6], drill["nonfc_contacts"][:6]])
    n = np.concatenate([drill["normals"][:6], drill["nonfc_normals"][:6]])
    eager = np.asarray(ferrari_canny(c, n, drill["com"], mu=0.3))

    def total(c):
        q = ferrari_canny(c, n, drill["com"], mu=0.3)
        return q.sum(), q

    # One program for the values and the gradient (each compile of it takes seconds).
    (value, q), grad = jax.jit(
        jax.value_and_grad(total, has_aux=True), compiler_options=cpu_options()
    )(c)
    assert np.all(eager[:6] > 0) and np.all(eager[6:] == 0)
    np.testing.assert_allclose(np.asarray(q), eager, rtol=1e-12, atol=0)
    np.testing.assert_allclose(float(value), eager.sum(), rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)


def test_kkt_stop_and_merging_match_every_polish_l1(drill):
    """The program merges descents and stops polishing at a KKT point; ``solve_direction`` runs
    every start to the end and every polish. With L1 (where ties make the contact states hardest
    to read) both give the same Q."""
    c, n, com = drill["contacts"], drill["normals"], drill["com"]
    res = quality(c, n, com, mu=0.3, norm="l1")
    from jaxgws.grasp import make_grasp

    g = make_grasp(c, n, com, mu=0.3)
    u = jax.jit(jax.vmap(lambda g: solve_direction(g, L1(), HARD, SolverOptions())))(g)
    every = np.asarray(jax.vmap(lambda u, g: support_value(u, g, norm="l1"))(u, g))
    assert np.all(np.asarray(res.q) > 0)
    np.testing.assert_allclose(np.asarray(res.q), every, rtol=1e-8, atol=0)


def test_merge_starts_drops_followers_of_kept_starts_only():
    """A start is dropped when it is within the distance of a kept start ranked before it; a start
    near a dropped one only is kept, and a start dropped before stays dropped."""

    def unit(x):
        return np.asarray(x, float) / np.linalg.norm(x)

    e = np.eye(6)
    y = np.stack([e[0], unit(e[0] + 6e-5 * e[1]), e[2], unit(e[0] + 1.2e-4 * e[1]), e[3]])[None]
    kept = np.array([[True, True, True, True, False]])
    merged = merge_starts(y, kept, 1e-4)
    assert merged.tolist() == [[True, False, True, True, False]]
    assert merge_starts(y, kept, 1e-5).tolist() == kept.tolist()
    assert merge_starts(y, kept, 2.0).tolist() == [[True, False, False, False, False]]


def test_narrow_starts_repeat_the_best_seeds_at_the_narrow_width():
    """The last ``narrow_starts`` descents start from the best seeds again, at a level whose
    width is ``narrow_width``; two contacts get enough screw seeds to fill the starts."""
    o = SolverOptions()
    values = jnp.asarray([5.0, 1.0, 4.0, 2.0, 3.0] + [9.0] * 20)
    order = np.asarray(_start_order(values, o))
    wide = o.descent_starts - o.narrow_starts
    assert order[:4].tolist() == [1, 3, 4, 2] and len(set(order[:wide].tolist())) == wide
    assert order[wide:].tolist() == order[: o.narrow_starts].tolist()
    levels = start_levels(o.descent_starts, o)
    assert np.all(levels[:wide] == 0.0)
    d = o.descent
    ratio = (d.width_end / d.width_start) ** (levels[wide:] / (d.iterations - 1))
    np.testing.assert_allclose(d.width_start * ratio, o.narrow_width, rtol=1e-12)
    assert start_levels(1, o).tolist() == [0.0]  # a single start stays wide
    seeds = lambda n: n * (n - 1) + n * screws_per_contact(n, o) + o.random_starts  # noqa: E731
    assert seeds(2) >= o.descent_starts and screws_per_contact(4, o) == o.screw_starts


def test_start_spacing_skips_seeds_near_taken_ones():
    """With ``start_spacing``, a wide start after the best ``start_best`` skips a seed near a seed
    taken before it; skipped seeds fill up the starts, best first, where too few remain."""
    e = np.eye(6)
    # Ranked by value: 0, 1 (next to 0), 2, 3 (next to 2), 4.
    y = jnp.asarray(np.stack([e[0], e[0] + 0.01 * e[1], e[2], e[2] + 0.01 * e[3], e[4]]))
    values = jnp.asarray([1.0, 2.0, 3.0, 4.0, 5.0])
    o = SolverOptions(descent_starts=3, narrow_starts=0, start_spacing=0.1)

    def order(**changes):
        return np.asarray(_start_order(values, o._replace(**changes), y)).tolist()

    assert order() == [0, 2, 4]
    assert order(start_best=2) == [0, 1, 2]
    assert order(descent_starts=4) == [0, 2, 4, 1]
    assert order(start_spacing=0.0) == [0, 1, 2]


def test_escalation_starts_from_the_best_seeds_no_wide_start_took():
    """The second round takes the best seeds outside the wide starts (the narrow starts repeat
    wide ones), at most ``escalation_starts`` and as many as remain."""
    o = SolverOptions(descent_starts=4, narrow_starts=1, escalation_starts=3)
    values = jnp.asarray([5.0, 1.0, 4.0, 2.0, 3.0, 0.5, 7.0])
    order = _start_order(values, o)  # wide: 5, 1, 3; narrow: 5 again
    assert np.asarray(order).tolist() == [5, 1, 3, 5]
    assert np.asarray(escalation_order(values, order, o)).tolist() == [4, 2, 0]
    assert escalation_count(7, o._replace(escalation_starts=9)) == 4  # up to descent_starts
    assert escalation_count(5, o._replace(escalation_starts=9)) == 2  # the seeds left
    assert escalation_count(7, o._replace(escalation_starts=0)) == 0


def test_escalates_on_distinct_descents_of_close_value():
    """The cube grasp (six face-centre contacts, com at the centre) is symmetric: the torque
    directions about x and y have the same value, the lowest. Two descents ending there
    escalate; the same point twice does not, nor a second point whose value lies beyond the
    margin, nor a dropped (NaN) row."""
    from jaxgws.grasp import make_grasp
    from jaxgws.solver.descent import exact_value
    from jaxgws.solver.numerics import torque_preconditioner
    from jaxgws.solver.support import contact_matrices, lever_arms

    axes = np.concatenate([np.eye(3), -np.eye(3)])
    g = make_grasp(0.05 * axes, -axes, np.zeros(3), mu=0.3)
    c, B = contact_matrices(g, HARD)
    scale = torque_preconditioner(lever_arms(g))
    e = np.eye(6)
    o = SolverOptions()

    def signal(*rows, **changes):
        y = jnp.asarray(np.stack(rows))
        return bool(escalates(y, c, B, scale, LINF, o._replace(**changes)))

    def value(y):
        return float(exact_value(scale * jnp.asarray(y), c, B, LINF))

    assert np.isclose(value(e[3]), value(e[4]), rtol=1e-12, atol=0)
    assert signal(e[3], e[4]) and not signal(e[3], e[3])
    assert not signal(e[3], np.full(6, np.nan)) and signal(e[3], np.full(6, np.nan), e[4])
    other = (e[3] + 0.1 * e[0]) / np.linalg.norm(e[3] + 0.1 * e[0])
    gap = value(other) / value(e[3]) - 1
    assert gap > 0.05
    assert not signal(e[3], other) and signal(e[3], other, escalation_margin=2 * gap)
    assert not signal(e[3], e[4], escalation_distance=2.0)  # sqrt(2) apart


def test_below_coarse_descends_again_in_float64():
    """A banana grasp with Q ~ 7.6e-8 ends below the float32 steps' width floor (the second
    round descends its starts again in float64); the cube grasp does not. Q lies in the
    certified bracket (on two CPU devices it once came out 9.5e-8, above it)."""
    from jaxgws.grasp import make_grasp
    from jaxgws.solver.numerics import torque_preconditioner
    from jaxgws.solver.support import contact_matrices, lever_arms

    d = np.load(DATA / "below_coarse.npz")
    c, n, com = np.repeat(d["contacts"], 16, 0), np.repeat(d["normals"], 16, 0), d["com"]
    res = quality(c, n, com, mu=0.3)
    q = np.asarray(res.q)
    assert np.all(q >= d["q_lower"]) and np.all(q <= d["q_upper"]), q[0]

    axes = np.concatenate([np.eye(3), -np.eye(3)])
    cube = make_grasp(0.05 * axes, -axes, np.zeros(3), mu=0.3)
    tiny = make_grasp(d["contacts"][0], d["normals"][0], com, mu=0.3)
    o = SolverOptions()
    for g, u, expected in ((tiny, np.asarray(res.direction)[0], True), (cube, np.eye(6)[3], False)):
        cm, B = contact_matrices(g, HARD)
        scale = torque_preconditioner(lever_arms(g))
        y = jnp.asarray(u) / scale
        y = jnp.stack([y / jnp.linalg.norm(y), jnp.full(6, jnp.nan)])
        assert bool(below_coarse(y, cm, B, scale, LINF, o)) is expected
        assert not bool(
            below_coarse(y.astype(jnp.float32), cm.astype(jnp.float32), B, scale, LINF, o)
        )


def test_gradient_matches_finite_differences(banana):
    """Envelope-theorem gradient vs central differences of the solver and of the CPU reference."""
    k = 0
    c, n, com = banana["contacts"][k], banana["normals"][k], banana["com"]
    grad = np.asarray(jax.grad(lambda p: ferrari_canny(p, n, com, mu=0.3))(jnp.asarray(c)))
    assert np.all(np.isfinite(grad)) and np.linalg.norm(grad) > 0
    step = 1e-6
    basis = np.eye(9).reshape(9, 3, 3)
    plus = np.asarray(ferrari_canny(c + step * basis, np.broadcast_to(n, (9, 3, 3)), com, mu=0.3))
    minus = np.asarray(ferrari_canny(c - step * basis, np.broadcast_to(n, (9, 3, 3)), com, mu=0.3))
    fd = ((plus - minus) / (2 * step)).reshape(3, 3)
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6 * np.abs(fd).max())
    # Two coordinates against the independent CPU reference.
    for i, j in [(0, 0), (2, 1)]:
        e = np.zeros((3, 3))
        e[i, j] = step
        up = certified_q(c + e, n, com, mu=0.3, tol=1e-9).upper
        down = certified_q(c - e, n, com, mu=0.3, tol=1e-9).upper
        assert abs((up - down) / (2 * step) - grad[i, j]) <= 1e-3 * np.abs(grad).max()


def test_gradient_under_jit_and_vmap(drill):
    c, n, com = drill["contacts"][:16], drill["normals"][:16], drill["com"]

    def q_one(p, nn):
        return ferrari_canny(p, nn, com, mu=0.3)

    g_vmap = jax.jit(jax.vmap(jax.grad(q_one)))(jnp.asarray(c), jnp.asarray(n))
    g_sum = jax.grad(lambda p: jnp.sum(ferrari_canny(p, n, com, mu=0.3)))(jnp.asarray(c))
    np.testing.assert_allclose(np.asarray(g_vmap), np.asarray(g_sum), rtol=1e-7, atol=1e-12)
    g_com = jax.grad(lambda x: jnp.sum(ferrari_canny(c, n, x, mu=0.3)))(jnp.asarray(com))
    assert np.all(np.isfinite(np.asarray(g_com)))


def test_degenerate_inputs_are_finite():
    """Duplicate, coplanar and two-contact grasps: correct values, finite values and gradients."""
    p = np.array([[0.05, 0, 0], [-0.05, 0, 0], [0, 0.05, 0], [0, 0.05, 0]])
    nrm = -p / np.linalg.norm(p, axis=1, keepdims=True)
    cases = [
        (np.repeat(p[:1], 4, axis=0), np.repeat(nrm[:1], 4, axis=0)),  # one point, four times
        (p, nrm),  # coplanar, with a duplicate
        (p[:2].copy(), nrm[:2].copy()),  # two antipodal contacts
    ]
    for pts, nn in cases:
        val, grad = jax.value_and_grad(lambda x, nn=nn: ferrari_canny(x, nn, np.zeros(3), mu=0.5))(
            jnp.asarray(pts)
        )
        assert np.isfinite(float(val)) and np.all(np.isfinite(np.asarray(grad)))
    # Two contacts can never resist a torque about the line through them.
    assert float(ferrari_canny(p[:2], nrm[:2], np.zeros(3), mu=0.5)) == 0.0


def test_soft_fingers_against_reference(banana):
    c, n, com = banana["contacts"][:2], banana["normals"][:2], banana["com"]
    hard = np.asarray(ferrari_canny(c, n, com, mu=0.3))
    soft = np.asarray(ferrari_canny(c, n, com, mu=0.3, contact_model="soft", torsion=0.01))
    assert np.all(soft >= hard * (1 - 1e-9))
    lo, up = certified_q(c, n, com, mu=0.3, torsion=0.01, tol=1e-6)
    assert np.all(soft >= lo * (1 - 1e-9)) and np.all(soft <= up * (1 + 1e-5))


def test_direction_attains_q(drill):
    c, n, com = drill["contacts"][:16], drill["normals"][:16], drill["com"]
    res = quality(c, n, com, mu=0.3)
    from jaxgws.grasp import make_grasp

    g = make_grasp(c, n, com, mu=0.3)
    h = jax.vmap(support_value)(res.direction, g)
    np.testing.assert_allclose(np.asarray(h), np.asarray(res.q), rtol=1e-12)


def test_float32_runs(drill):
    """float32 cannot resolve small Q exactly (a_i's terms cancel) but stays finite and close."""
    c = drill["contacts"][:16].astype(np.float32)
    n = drill["normals"][:16].astype(np.float32)
    q = np.asarray(ferrari_canny(c, n, drill["com"].astype(np.float32), mu=np.float32(0.3)))
    assert q.dtype == np.float32 and np.all(np.isfinite(q))
    rel = np.abs(q - drill["q_upper"][:16]) / drill["q_upper"][:16]
    assert np.median(rel) < 1e-2


BAD = [
    (dict(contacts=np.zeros((4, 2))), "contacts"),
    (dict(contacts=np.zeros((1, 3))), "at least 2"),
    (dict(normals=np.zeros((4, 3))), "zero-length normal"),
    (dict(normals=np.ones((3, 3))), "normals"),
    (dict(com=np.zeros(2)), "com"),
    (dict(mu=0.0), "mu"),
    (dict(mu=-1.0), "mu"),
    (dict(torque_scale=-1.0), "torque_scale"),
    (dict(norm="l2"), "norm"),
    (dict(contact_model="sticky"), "contact_model"),
    (dict(torsion=0.1), "torsion"),
    (dict(contacts=np.full((4, 3), np.nan)), "NaN"),
    (dict(com=np.array([0.0, np.inf, 0.0])), "NaN or inf"),
]


@pytest.mark.parametrize("devices", [[], ["cpu"], [0], "cpu"])
def test_bad_devices_raise(devices):
    with pytest.raises(TypeError, match="devices must be a non-empty sequence of jax.Device"):
        ferrari_canny(np.eye(4, 3), -np.eye(4, 3) + 0.1, np.zeros(3), mu=0.3, devices=devices)


@pytest.mark.parametrize(("change", "message"), BAD)
def test_bad_input_raises(change, message):
    args = dict(
        contacts=np.eye(4, 3),
        normals=-np.eye(4, 3) + 0.1,
        com=np.zeros(3),
        mu=0.3,
    )
    args.update(change)
    with pytest.raises(ValueError, match=message):
        ferrari_canny(args.pop("contacts"), args.pop("normals"), args.pop("com"), **args)


def test_wrong_types_raise():
    with pytest.raises(TypeError, match="contacts"):
        ferrari_canny("points", np.ones((3, 3)), np.zeros(3), mu=0.3)
    with pytest.raises(TypeError, match="normals"):
        ferrari_canny(np.ones((3, 3)), np.ones((3, 3), bool), np.zeros(3), mu=0.3)


def test_half_precision_rejected_naming_the_argument():
    c, n = np.eye(3) * 0.05, -np.eye(3)
    for dtype in (jnp.float16, jnp.bfloat16):
        with pytest.raises(TypeError, match="normals has dtype .*half precision"):
            ferrari_canny(c, jnp.asarray(n, dtype), np.zeros(3), mu=0.3)
        with pytest.raises(TypeError, match="contacts has dtype"):
            quality(np.asarray(c, dtype), n, np.zeros(3), mu=0.3)


def test_lists_and_tuples_accepted():
    c = [[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0], [0.0, 0.05, 0.0]]
    n = ((-1, 0, 0), (1, 0, 0), (0, -1, 0))
    want = ferrari_canny(np.asarray(c), np.asarray(n, float), np.zeros(3), mu=0.3)
    got = ferrari_canny(c, n, (0, 0, 0), mu=0.3, torque_scale=[1.0])
    assert got.dtype == jnp.float64 and float(want) > 0
    np.testing.assert_allclose(np.asarray(got), [float(want)], rtol=1e-12)
    # A list of traced rows (built inside jit) is stacked as it is.
    from jaxgws.grasp import make_grasp

    rows = jax.jit(lambda p: make_grasp([p, -p, p[::-1]], n, (0, 0, 0), mu=0.3).contacts)
    np.testing.assert_array_equal(np.asarray(rows(jnp.asarray(c[0]))), [c[0], c[1], c[0][::-1]])
    with pytest.raises(TypeError, match="contacts must be a numeric array, got a ragged list"):
        ferrari_canny([[0.0, 0.0], [1.0]], n, (0, 0, 0), mu=0.3)


def test_empty_batch_gives_empty_results():
    r = quality(np.zeros((0, 3, 3)), np.ones((0, 3, 3)), np.zeros(3), mu=0.3)
    assert r.q.shape == (0,) and r.direction.shape == (0, 6) and r.force_closure.shape == (0,)
    q = ferrari_canny(np.zeros((2, 0, 4, 3)), np.ones((2, 0, 4, 3)), np.zeros(3), mu=0.3)
    assert q.shape == (2, 0) and q.dtype == jnp.float64


@settings(max_examples=40, deadline=None)
@given(
    shape=st.lists(st.integers(0, 4), min_size=1, max_size=4),
    nan_at=st.one_of(st.none(), st.integers(0, 2)),
)
def test_hypothesis_bad_shapes_and_values(shape, nan_at):
    """Any malformed shape or a NaN anywhere gives a ValueError before any solve."""
    shape = tuple(shape)
    # Empty batch axes are valid (an empty result); empty contact or coordinate axes are not.
    valid = len(shape) >= 2 and shape[-1] == 3 and shape[-2] >= 2
    contacts = np.ones(shape)
    normals = np.ones(shape)
    com = np.zeros(3)
    if nan_at is not None and contacts.size:
        [contacts, normals, com][nan_at].flat[0] = np.nan
    elif valid:
        return  # a valid grasp: nothing to reject
    with pytest.raises(ValueError):
        ferrari_canny(contacts, normals, com, mu=0.3)


def test_boundary_of_force_closure_gives_exact_zero():
    """Non-FC grasps whose contacts are all nearly hinged once scored 1e-6..2e-5 instead of 0."""
    d = np.load(pathlib.Path(__file__).parent / "data" / "boundary_nonfc.npz")
    for tag in ("banana", "cleanser"):
        c, n, com = d[f"{tag}_contacts"], d[f"{tag}_normals"], d[f"{tag}_com"]
        q = np.asarray(ferrari_canny(c, n, com, mu=0.3))
        np.testing.assert_array_equal(q, 0.0)
        for i in range(len(c)):
            assert certified_q(c[i], n[i], com, mu=0.3, tol=1e-8).upper == 0.0
