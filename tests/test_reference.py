"""CPU references: certified inner-polytope Q and the seed paper's Qhull-m baseline."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.grasp import make_grasp
from jaxgws.paper.qhull import QhullDegenerateWarning, qhull_q
from jaxgws.reference import (
    CertifiedQ,
    _contact_support,
    _prepare,
    _support,
    certified_q,
    certified_solve,
)
from jaxgws.solver.norms import LINF, as_norm
from jaxgws.solver.support import contact_values, support_value

SETS = [
    "011_banana_n3_linf_ts1",
    "035_power_drill_n4_linf_ts1",
    "021_bleach_cleanser_n5_linf_ts1",
    "004_sugar_box_n4_l1_ts1",
    "005_tomato_soup_can_n3_linf_ts10",
]


def _opts(d: dict) -> dict:
    return dict(mu=float(d["mu"]), norm=str(d["norm"]), torque_scale=float(d["torque_scale"]))


def _cube(half: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Six contacts at the face centres of a cube of half-width ``half``, inward normals."""
    eye = np.eye(3)
    contacts = np.concatenate([half * eye, -half * eye])
    return contacts, -contacts / half


# ------------------------------------------------------------------------------------------------
# The NumPy support function is an independent implementation: check it against the JAX one.


@pytest.mark.parametrize("torsion", [0.0, 0.02])
@pytest.mark.parametrize("norm", ["linf", "l1"])
def test_support_matches_jax_support(certified_sets, norm, torsion):
    d = certified_sets["035_power_drill_n4_linf_ts1"]
    g = make_grasp(d["contacts"][0], d["normals"][0], d["com"], mu=0.3, torsion=torsion)
    c = _prepare(*[np.asarray(x, dtype=np.float64) for x in g], as_norm(norm))
    u = np.random.default_rng(0).standard_normal((16, 6))
    h, points = _support(u, c)
    a, _ = _contact_support(u, c)
    for k in range(u.shape[0]):
        np.testing.assert_allclose(a[k], contact_values(jnp.asarray(u[k]), g), atol=1e-14)
        np.testing.assert_allclose(h[k], support_value(jnp.asarray(u[k]), g, norm), atol=1e-14)
    # A support point attains h (u . s = h(u)) and lies in W (u' . s <= h(u') for every u').
    np.testing.assert_allclose(np.sum(u * points, axis=1), h, atol=1e-13)
    assert np.all(u @ points.T <= h[:, None] + 1e-13)


# ------------------------------------------------------------------------------------------------
# Certified Q against the shipped certified intervals.


@pytest.mark.parametrize("name", SETS)
def test_certified_matches_shipped_intervals(certified_sets, name):
    d = certified_sets[name]
    idx = [0, 1] if "n5" not in name else [0, 2]
    res = certified_q(d["contacts"][idx], d["normals"][idx], d["com"], tol=1e-7, **_opts(d))
    assert isinstance(res, CertifiedQ) and res.lower.shape == (2,)
    lo, hi = d["q_lower"][idx], d["q_upper"][idx]
    assert np.all(res.lower > 0)
    assert np.all(res.lower <= res.upper)
    assert np.all(res.upper - res.lower <= 1e-7 * res.upper)
    # The two brackets overlap (up to the 1e-6 agreement asked of the reference).
    assert np.all(res.lower <= hi * (1 + 1e-6))
    assert np.all(res.upper >= lo * (1 - 1e-6))


@pytest.mark.parametrize("name", SETS)
def test_certified_non_force_closure_is_exactly_zero(certified_sets, name):
    d = certified_sets[name]
    res = certified_q(d["nonfc_contacts"][:4], d["nonfc_normals"][:4], d["com"], **_opts(d))
    np.testing.assert_array_equal(res.lower, 0.0)
    np.testing.assert_array_equal(res.upper, 0.0)


def test_certified_solve_direction_attains_upper(certified_sets):
    d = certified_sets["011_banana_n3_linf_ts1"]
    sol = certified_solve(d["contacts"][3], d["normals"][3], d["com"], mu=0.3, tol=1e-8)
    assert sol.converged and 0 < sol.lower <= sol.upper
    assert sol.upper - sol.lower <= 1e-8 * sol.upper
    np.testing.assert_allclose(np.linalg.norm(sol.direction), 1.0, atol=1e-12)
    g = make_grasp(d["contacts"][3], d["normals"][3], d["com"], mu=0.3)
    h = float(support_value(jnp.asarray(sol.direction), g, "linf"))
    np.testing.assert_allclose(h, sol.upper, rtol=1e-13)
    assert abs(sol.upper - d["q_lower"][3]) <= 1e-7 * d["q_lower"][3]


def test_certified_batch_shape_matches_loop(certified_sets):
    d = certified_sets["035_power_drill_n4_linf_ts1"]
    contacts = d["contacts"][:4].reshape(2, 2, 4, 3)
    normals = d["normals"][:4].reshape(2, 2, 4, 3)
    res = certified_q(contacts, normals, d["com"], mu=0.3, tol=1e-6)
    assert res.lower.shape == (2, 2) and res.upper.shape == (2, 2)
    one = certified_q(d["contacts"][2], d["normals"][2], d["com"], mu=0.3, tol=1e-6)
    assert one.lower.shape == () and one.upper.shape == ()
    assert res.lower[1, 0] == one.lower and res.upper[1, 0] == one.upper


# ------------------------------------------------------------------------------------------------
# Regressions (banana, mu = 0.3, x64; grasps stored at full precision).

# sample_grasps(load_mesh("011_banana"), 3, 200, "uniform", seed=0), grasp 121: not force closure.
# Incremental Qhull (ConvexHull(incremental=True).add_points) aborted the whole process on it
# (exit status 7, no traceback) while refining the inner polytope. Lists: the subprocess gets them
# as literals.
_CRASH = dict(
    contacts=[
        [-0.006720293124778596, -0.05469278389408984, 0.016593509112874567],
        [-0.03747994709605218, -0.06180563563937088, 0.023863604974044213],
        [-0.038096328078239164, -0.05149394299302949, 0.0074875024785070205],
    ],
    normals=[
        [-0.9996032037805201, -0.007821969125045385, 0.027060151343385772],
        [0.86119021280549, 0.23262664631411653, -0.4519250610363203],
        [0.8359155812669388, 0.08134479682351972, 0.5427966147876165],
    ],
    com=[-0.004306629742288726, 0.006047687340226791, 0.016531559930053785],
)

# sample_grasps(load_mesh("011_banana"), 3, 128, method="antipodal", seed=0), grasp 72, and the
# direction jaxgws.quality returned for it: h(_KINK_U) = 0.004088923929232129 is an upper bound on
# Q, and the certified lower bound used to be 0.0040889240620 (3e-8 relative above it). At this
# minimiser contact 0 has v_t ~ 1e-10, and the support points of nearby directions had a normal
# force 1 + 3e-8: they lay outside W, so the "inner" polytope was not inside W.
_KINK = dict(
    contacts=[
        [0.004405615970187338, 0.015121061324185258, 0.018736482472816302],
        [-0.026190697567169487, 0.03127496130004451, 0.027360551166080122],
        [-0.020812797144834735, 0.02683736735982577, 0.0022801856477857596],
    ],
    normals=[
        [-0.9130735736967242, 0.3983521693574951, 0.08724791220923461],
        [0.8122692262386698, -0.3498830188643684, -0.46669109399686276],
        [0.6115854338745198, -0.2805834845146334, 0.7397541248888997],
    ],
    com=[-0.00993610247822554, 0.004072679184523742, 0.017126889230838393],
)
_KINK = {k: np.asarray(v) for k, v in _KINK.items()}
_KINK_U = [
    -0.0003141719504674486,
    -0.00049961349099573,
    -0.01550004957495628,
    0.8634692879353624,
    -0.44045356312875555,
    0.24531785027816574,
]


def test_certified_does_not_abort_the_process():
    """Run in a subprocess: a Qhull abort kills the interpreter, which must fail this test only."""
    code = textwrap.dedent(
        f"""
        import json
        import jax
        jax.config.update("jax_enable_x64", True)
        import numpy as np
        from jaxgws.reference import _prepare, _support, certified_solve
        from jaxgws.grasp import make_grasp
        from jaxgws.solver.norms import LINF
        case = {{k: np.asarray(v) for k, v in {_CRASH!r}.items()}}
        s = certified_solve(case["contacts"], case["normals"], case["com"], mu=0.3, tol=1e-6)
        g = make_grasp(case["contacts"], case["normals"], case["com"], mu=0.3)
        c = _prepare(*[np.asarray(x, dtype=np.float64) for x in g], LINF)
        h = float(_support(np.asarray(s.direction)[None], c)[0][0])
        print(json.dumps(dict(lower=s.lower, upper=s.upper, converged=s.converged, h=h)))
        """
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    run = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=root, env=env
    )
    assert run.returncode == 0, f"exit status {run.returncode}\n{run.stderr[-2000:]}"
    res = json.loads(run.stdout.strip().splitlines()[-1])
    # Not force closure, proved by a unit direction every contact pushes against (h = 0).
    assert res == dict(lower=0.0, upper=0.0, converged=True, h=0.0)


def test_support_points_stay_in_the_cones_near_a_kink():
    """Support points of directions where ``|v_t| << |v|`` lie in W to roundoff.

    The tangential part of ``v`` was projected once, leaving a normal component ~1e-16 |v| that the
    normalisation turned into a normal force ``1 + 3e-8`` at ``|v_t| ~ 1e-10``.
    """
    g = make_grasp(_KINK["contacts"], _KINK["normals"], _KINK["com"], mu=0.3)
    c = _prepare(*[np.asarray(x, dtype=np.float64) for x in g], LINF)
    u0 = np.asarray(_KINK_U)
    rng = np.random.default_rng(0)
    du = rng.standard_normal((200, 6)) * np.logspace(-13, -7, 200)[:, None]
    u = (u0 + du) / np.linalg.norm(u0 + du, axis=1, keepdims=True)
    a, w = _contact_support(u, c)
    force = w[..., :3]  # gen = [I; skew(r)]: the first three coordinates are the contact force
    fn = np.einsum("kni,ni->kn", force, c.normals)
    ft = np.linalg.norm(force - fn[..., None] * c.normals, axis=-1)
    assert np.min(np.abs(np.linalg.norm(u - u0, axis=1))) < 1e-12
    np.testing.assert_allclose(fn, 1.0, rtol=0, atol=1e-14)
    assert np.all(ft <= 0.3 * (1 + 1e-14))
    # ... so they stay below the support function of every other direction, u0 included.
    h0, _ = _support(u0[None], c)
    _, points = _support(u, c)
    assert np.all(points @ u0 <= h0[0] + 1e-16)


def test_certified_lower_bound_below_a_known_upper_bound():
    g = make_grasp(_KINK["contacts"], _KINK["normals"], _KINK["com"], mu=0.3)
    h = float(support_value(jnp.asarray(_KINK_U), g, "linf"))
    np.testing.assert_allclose(h, 0.004088923929232129, rtol=1e-14)
    sol = certified_solve(_KINK["contacts"], _KINK["normals"], _KINK["com"], mu=0.3, tol=1e-8)
    assert sol.converged and sol.upper - sol.lower <= 1e-8 * sol.upper
    assert 0 < sol.lower <= h <= sol.upper * (1 + 1e-8)


# ------------------------------------------------------------------------------------------------
# Analytic cases.


def test_two_antipodal_hard_contacts_are_never_force_closure():
    """Two hard contacts: every wrench has a zero torque component along the axis through them.

    With ``r_2 = r_1 + t a`` (``a`` the unit axis), ``a . (r_1 x f_1 + r_2 x f_2) = a . (r_1 x F)``
    for the total force ``F``: W lies in a hyperplane through 0, so Q = 0 whatever mu is.
    """
    contacts = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    normals = -contacts / 0.05
    for mu in (0.3, 1.0, 3.0):
        res = certified_q(contacts, normals, np.zeros(3), mu=mu)
        assert res.lower == 0.0 and res.upper == 0.0


def test_cube_face_centres_bracket_and_value():
    """Six contacts at the face centres ``+-a e_k`` of a cube, normals ``-+e_k``, com at the centre.

    Write ``u = (x, y)``, ``b = lam a``. Contact ``(k, s)`` (``s = +-1``) sees
    ``a_ks = -s x_k + mu |P_k x + s b (y x e_k)|`` (``P_k`` projects off ``e_k``). Hand derivation:

    * upper bound: for ``u = (0, e_1)``, ``a_1s = 0`` and ``a_2s = a_3s = mu b``, so ``Q <= 4 mu b``.
    * ``h(x, y) >= h(0, y)``: the grasp is symmetric under the point reflection through the centre,
      which maps ``(f, tau)`` to ``(-f, tau)``; ``h`` is convex and even in ``x``.
    * ``h(0, y) >= 4 mu b |y|``: the pair ``s = +-1`` gives at least ``2 mu b |P_k y|``, and
      ``sum_k |P_k y| = sum_k sqrt(|y|^2 - y_k^2) >= 2 |y|`` (concave in ``y_k^2``: least at a vertex).
    * ``h(x, y) >= |x|``: the pair gives at least ``|x_k|`` and ``sum_k |x_k| >= |x|``.

    So ``4 mu b / sqrt(1 + 16 mu^2 b^2) <= Q <= 4 mu b`` (min of ``max(4 mu b |y|, |x|)`` on the
    unit sphere). The certified solver must land in this proved bracket; it lands on the upper end
    (the pure torque about a face axis is the minimiser); the loose tol keeps the 6-contact hull
    small, the bracket it proves, [0.99995, 1] x 4 mu b, is still inside the analytic one.
    """
    mu, half, lam = 0.3, 0.05, 1.0
    contacts, normals = _cube(half)
    res = certified_q(contacts, normals, np.zeros(3), mu=mu, torque_scale=lam, tol=5e-5)
    b = lam * half
    np.testing.assert_allclose(res.upper, 4 * mu * b, rtol=1e-12)
    assert res.upper - res.lower <= 5e-5 * res.upper
    assert res.lower >= 4 * mu * b / np.sqrt(1 + 16 * mu**2 * b**2)


def test_cube_l1_bracket():
    """L1 on the cube grasp (the certified value lands on the upper bound). Upper: the torque direction ``y = (1, 1, 1) / sqrt(3)`` gives every
    contact ``a = mu b |P_k y| = mu b sqrt(2/3)``, so ``Q_1 <= mu b sqrt(2/3)``. Lower: ``h_1`` is the
    max of six terms whose sum is ``h_inf``, so ``Q_1 >= Q_inf / 6 >= (4 mu b / 6) / sqrt(1 + 16 mu^2 b^2)``
    with the proved L-inf lower bound above.
    """
    mu, half = 0.3, 0.05
    contacts, normals = _cube(half)
    q1 = certified_q(contacts, normals, np.zeros(3), mu=mu, norm="l1", tol=1e-5)
    assert q1.lower <= mu * half * np.sqrt(2 / 3) * (1 + 1e-9)
    np.testing.assert_allclose(q1.upper, mu * half * np.sqrt(2 / 3), rtol=1e-5)
    assert q1.lower >= 4 * mu * half / 6 / np.sqrt(1 + 16 * mu**2 * half**2)


# ------------------------------------------------------------------------------------------------
# Soft fingers.


def test_soft_fingers_dominate_hard_fingers(certified_sets):
    """Torsional friction only enlarges each contact's wrench set, so Q can only grow."""
    d = certified_sets["011_banana_n3_linf_ts1"]
    hard = certified_q(d["contacts"][:2], d["normals"][:2], d["com"], mu=0.3, tol=1e-7)
    soft = certified_q(
        d["contacts"][:2], d["normals"][:2], d["com"], mu=0.3, torsion=0.01, tol=1e-7
    )
    assert np.all(soft.lower >= hard.upper * (1 - 1e-7))
    assert np.all(soft.upper > hard.upper * (1 + 1e-6))  # and strictly, on these grasps


def test_two_antipodal_soft_contacts_are_force_closure():
    """Torsion about the contact axis supplies the torque two hard contacts lack (Q_hard = 0).

    For the pure torque ``u = (0, e_1)`` both contacts see ``v = 0`` and a spin of ``lam``, so
    ``a_i = gamma lam`` and ``Q <= 2 gamma lam``. (The curved elliptic cone makes this a slow case
    for the inner polytope, hence the loose tol.)
    """
    contacts = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    normals = -contacts / 0.05
    hard = certified_q(contacts, normals, np.zeros(3), mu=0.5)
    soft = certified_q(contacts, normals, np.zeros(3), mu=0.5, torsion=0.01, tol=1e-2)
    assert hard.upper == 0.0
    assert soft.lower > 0.0 and soft.upper - soft.lower <= 1e-2 * soft.upper
    assert soft.upper <= 2 * 0.01 * (1 + 1e-12)


# ------------------------------------------------------------------------------------------------
# Qhull-m baseline.


@pytest.mark.parametrize(
    "name, idx, ms, floor",
    [
        ("004_sugar_box_n4_l1_ts1", 1, (4, 8, 16, 32), 0.99),
        ("004_sugar_box_n4_l1_ts1", 2, (4, 8, 16, 32), 0.99),
        ("005_tomato_soup_can_n3_linf_ts10", 1, (4, 8), 0.9),
        ("005_tomato_soup_can_n3_linf_ts10", 2, (4, 8), 0.7),
    ],
)
def test_qhull_below_certified_and_rising_with_m(certified_sets, name, idx, ms, floor):
    """Pyramids with m = 4, 8, 16, 32 sides are nested inscribed sets: Q_m rises toward Q.

    (The L-inf hull has (m + 1)^n points, so L-inf stops at m = 8 to keep the test short.)
    """
    d = certified_sets[name]
    q = [
        float(qhull_q(d["contacts"][idx], d["normals"][idx], d["com"], m=m, **_opts(d))) for m in ms
    ]
    assert all(b >= a * (1 - 1e-9) for a, b in zip(q[:-1], q[1:], strict=False))
    assert q[-1] <= d["q_upper"][idx] * (1 + 1e-9)
    assert q[-1] > q[0] and q[-1] >= floor * d["q_lower"][idx]


@pytest.mark.parametrize("name, i", [("004_sugar_box_n4_l1_ts1", 1), ("011_banana_n3_linf_ts1", 0)])
def test_qhull_invariant_under_contact_order(certified_sets, name, i):
    d = certified_sets[name]
    perm = [2, 0, 1] + list(range(3, d["contacts"].shape[1]))
    q = qhull_q(d["contacts"][i], d["normals"][i], d["com"], m=8, **_opts(d))
    qp = qhull_q(d["contacts"][i][perm], d["normals"][i][perm], d["com"], m=8, **_opts(d))
    assert q > 0
    np.testing.assert_allclose(qp, q, rtol=1e-9)


def test_qhull_non_force_closure_is_zero(certified_sets):
    for name in ("011_banana_n3_linf_ts1", "004_sugar_box_n4_l1_ts1"):
        d = certified_sets[name]
        q = qhull_q(d["nonfc_contacts"][:4], d["nonfc_normals"][:4], d["com"], m=6, **_opts(d))
        assert q.shape == (4,)
        np.testing.assert_array_equal(q, 0.0)


def test_qhull_batch_shape(certified_sets):
    d = certified_sets["004_sugar_box_n4_l1_ts1"]
    q = qhull_q(
        d["contacts"][:6].reshape(3, 2, 4, 3),
        d["normals"][:6].reshape(3, 2, 4, 3),
        d["com"],
        mu=0.3,
        m=8,
        norm="l1",
    )
    assert q.shape == (3, 2)
    one = qhull_q(d["contacts"][3], d["normals"][3], d["com"], mu=0.3, m=8, norm="l1")
    assert one.shape == () and q[1, 1] == one


@pytest.mark.parametrize("norm", ["linf", "l1"])
def test_qhull_degenerate_grasps_warn_and_give_zero(norm):
    # Duplicate contacts: every wrench lies in one 3-D subspace.
    contacts = np.tile([[0.05, 0.0, 0.0]], (3, 1))
    normals = np.tile([[-1.0, 0.0, 0.0]], (3, 1))
    with pytest.warns(QhullDegenerateWarning):
        q = qhull_q(contacts, normals, np.zeros(3), mu=0.3, m=6, norm=norm)
    assert q == 0.0
    # Two antipodal contacts: W is flat (see the certified test above).
    contacts = np.array([[0.05, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    with pytest.warns(QhullDegenerateWarning):
        q = qhull_q(contacts, -contacts / 0.05, np.zeros(3), mu=0.3, m=6, norm=norm)
    assert q == 0.0


def test_qhull_cube_below_certified():
    """Cube grasp, L1 (L-inf would need (m + 1)^6 points): 0 < Q_m <= certified Q."""
    contacts, normals = _cube(0.05)
    exact = certified_q(contacts, normals, np.zeros(3), mu=0.3, norm="l1", tol=1e-5)
    for m in (4, 8, 16):
        q = float(qhull_q(contacts, normals, np.zeros(3), mu=0.3, m=m, norm="l1"))
        assert 0 < q <= exact.upper * (1 + 1e-9)


# ------------------------------------------------------------------------------------------------
# Input validation goes through make_grasp.


def test_invalid_input_raises():
    contacts, normals = _cube(0.05)
    with pytest.raises(ValueError):
        certified_q(contacts, normals, np.zeros(3), mu=-1.0)
    with pytest.raises(ValueError):
        certified_q(contacts[:, :2], normals, np.zeros(3), mu=0.3)
    with pytest.raises(ValueError):
        certified_q(contacts, normals, np.zeros(3), mu=0.3, norm="l2")
    with pytest.raises(TypeError):
        qhull_q("contacts", normals, np.zeros(3), mu=0.3)
    with pytest.raises(ValueError):
        qhull_q(contacts, normals, np.zeros(3), mu=0.3, m=2)
    with pytest.raises(ValueError):
        certified_solve(
            contacts[None].repeat(2, 0), normals[None].repeat(2, 0), np.zeros(3), mu=0.3
        )
