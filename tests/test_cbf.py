"""jaxgws.cbf against an independent NumPy/SciPy/cvxpy implementation of the paper's equations."""

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize as so
from conftest import load_certified

from jaxgws.grasp import tangent_frame
from jaxgws.paper import cbf

MU, EPS = 0.3, 1e-3

# ------------------------------------------------------------------------------------------------
# Reference: the paper's Eqs. (20), (28), (36)-(39) written out again in NumPy, solved with
# L-BFGS-B from many starts (d1f, d2t) and cvxpy/Clarabel (d1t, d2f). The tangent frames are the
# library's convention (the paper leaves them free, and Eq. (20) depends on them).


def _frames(normals):
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    out = []
    for nv in normals:
        t1, t2 = tangent_frame(jnp.asarray(nv))
        out.append(np.column_stack([np.asarray(t1), np.asarray(t2), nv]))
    return np.array(out)


def _skew(r):
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def _eq20(M, c1):
    """Eq. (20)/(28) with the paper's 1-based entries r_jk of M."""

    def r(j, k):
        return M[j - 1, k - 1]

    ci = (r(1, 1) - r(1, 2) * r(3, 1) / r(3, 2)) * c1 + (
        r(1, 2) * (r(3, 3) - 1) / r(3, 2) - r(1, 3)
    ) * MU
    si = (r(2, 1) - r(2, 2) * r(3, 1) / r(3, 2)) * c1 + (
        r(2, 2) * (r(3, 3) - 1) / r(3, 2) - r(2, 3)
    ) * MU
    return ci, si


def _trig_value(x, Bs, Ms):
    """Objective of Eq. (36)/(39) and its gradient in ``(theta_1, f)``."""
    th, f = x[0], x[1:]
    cos, sin = np.cos(th), np.sin(th)
    cols = [Bs[0] @ np.array([MU * cos, MU * sin, 1.0])]
    dcols = [Bs[0] @ np.array([-MU * sin, MU * cos, 0.0])]
    for i in range(1, len(Bs)):
        ci, si = _eq20(Ms[i], cos)
        (c0, s0), (c1, s1) = _eq20(Ms[i], 0.0), _eq20(Ms[i], 1.0)  # affine in cos(theta_1)
        cols.append(Bs[i] @ np.array([MU * ci, MU * si, 1.0]))
        dcols.append(Bs[i] @ np.array([MU * (c1 - c0), MU * (s1 - s0), 0.0]) * (-sin))
    V, dV = np.array(cols).T, np.array(dcols).T
    v = V @ f
    return 0.5 * v @ v, np.concatenate([[v @ (dV @ f)], V.T @ v])


def _trig_min(Bs, Ms, rng, starts=16):
    n, best = len(Bs), np.inf
    scale = max(np.linalg.norm(B) for B in Bs) ** 2 * EPS**2
    for _ in range(starts):
        x0 = np.concatenate([[rng.uniform(0, 2 * np.pi)], np.exp(rng.uniform(np.log(EPS), 0, n))])
        res = so.minimize(
            lambda x: tuple(v / scale for v in _trig_value(x, Bs, Ms)),
            x0,
            jac=True,
            method="L-BFGS-B",
            bounds=[(None, None)] + [(EPS, 1.0)] * n,
            options=dict(ftol=1e-20, gtol=1e-20, maxiter=2000),
        )
        best = min(best, res.fun * scale)
    return best


def _cone_min(Bs):
    # Solved in units where the problem is O(1) (x = eps y, B = s B'), then scaled back.
    n, s = len(Bs), max(np.linalg.norm(B) for B in Bs)
    y = cp.Variable((n, 3))
    cons = []
    for i in range(n):
        cons += [cp.norm(y[i, :2]) <= MU * y[i, 2], y[i, 2] >= 1.0, y[i, 2] <= 1.0 / EPS]
    v = sum((Bs[i] / s) @ y[i] for i in range(n))
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(v)), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == "optimal"
    return prob.value * (EPS * s) ** 2


def reference(contacts, normals, com, lam=1.0, seed=0):
    rng = np.random.default_rng(seed)
    R = _frames(normals)
    SR = np.array([lam * _skew(p - com) for p in contacts]) @ R
    Mf = [R[i].T @ R[0] for i in range(len(R))]
    Mt = [np.linalg.pinv(SR[i]) @ SR[0] for i in range(len(R))]  # (S_i R_i)^+ S_1 R_1
    d = dict(
        d1f=_trig_min(list(R), Mf, rng),
        d1t=_cone_min(list(SR)),
        d2f=_cone_min(list(R)),
        d2t=_trig_min(list(SR), Mt, rng),
    )
    d["q"] = np.sqrt(2 * min(d["d1f"] + d["d1t"], d["d2f"] + d["d2t"]))
    return d


def _agree(ours, ref, scale):
    """Ours is never worse than the reference; where the reference is clearly > 0, equal.

    ``scale`` is the objective's natural size (eps^2 |B|^2); the references resolve about 1e-10 of
    it (Clarabel's tolerance on the rescaled SOCP), values below 1e-4 of it are called zero.
    """
    assert ours <= ref * (1 + 1e-6) + 1e-10 * scale, (ours, ref)
    if ref > 1e-4 * scale:
        assert abs(ours - ref) <= 1e-6 * ref, (ours, ref)


# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def banana():
    d = load_certified("011_banana_n3_linf_ts1")
    return d["contacts"][:4], d["normals"][:4], d["com"]


@pytest.fixture(scope="module")
def banana_result(banana):
    c, n, com = banana
    return cbf.q_distance(c, n, com, mu=MU)


def test_matches_independent_reference_three_contacts(banana, banana_result):
    c, n, com = banana
    positive = 0
    for i in range(len(c)):
        ref = reference(c[i], n[i], com)
        # Scales of the four objectives: eps^2 for forces, eps^2 |p - c|^2 for torques.
        arm = float(np.max(np.linalg.norm(c[i] - com, axis=1)))
        for key, scale in (("d1f", 1.0), ("d2f", 1.0), ("d1t", arm**2), ("d2t", arm**2)):
            ours = float(getattr(banana_result, key)[i])
            _agree(ours, ref[key], EPS**2 * scale)
            positive += ref[key] > 1e-4 * EPS**2 * scale
        q_ref = ref["q"]
        assert float(banana_result.q[i]) <= q_ref * (1 + 1e-6) + 1e-9
    assert positive >= 3  # the comparison is not vacuous


def test_matches_independent_reference_four_contacts():
    d = load_certified("035_power_drill_n4_linf_ts1")
    c, n, com = d["contacts"][:2], d["normals"][:2], d["com"]
    res = cbf.q_distance(c, n, com, mu=MU)
    for i in range(len(c)):
        ref = reference(c[i], n[i], com, seed=1)
        arm = float(np.max(np.linalg.norm(c[i] - com, axis=1)))
        for key, scale in (("d1f", 1.0), ("d2f", 1.0), ("d1t", arm**2), ("d2t", arm**2)):
            _agree(float(getattr(res, key)[i]), ref[key], EPS**2 * scale)


def test_same_normals_closed_form():
    # All normals equal: the forces cannot cancel, d2f = 1/2 (n eps)^2 exactly (tangential parts
    # cancel, normal parts at the floor); with h = 1 and eps = 0.1 the values are well scaled.
    c = np.array([[0.05, 0.0, 0.0], [0.0, 0.04, 0.01], [-0.03, -0.02, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    res = cbf.q_distance(c, n, np.zeros(3), mu=MU, eps=0.1)
    assert np.isclose(float(res.d2f), 0.5 * (3 * 0.1) ** 2, rtol=1e-8)
    assert float(res.q) > 0


def test_q_is_eq31(banana_result):
    r = banana_result
    d = np.minimum(np.asarray(r.d1f + r.d1t), np.asarray(r.d2f + r.d2t))
    np.testing.assert_allclose(np.asarray(r.q), np.sqrt(2 * d), rtol=1e-12)


def test_pseudo_inverse_and_coupling_formula():
    rng = np.random.default_rng(0)
    r = rng.normal(size=3)
    np.testing.assert_allclose(
        np.asarray(cbf._skew_pinv(jnp.asarray(r), 2.0)), np.linalg.pinv(2.0 * _skew(r)), atol=1e-12
    )
    assert np.all(np.asarray(cbf._skew_pinv(jnp.zeros(3), 1.0)) == 0)
    M = rng.normal(size=(3, 3))
    a, b, c, d = np.asarray(cbf._coupling(jnp.asarray(M), MU, 1e-9))
    for c1 in (-0.7, 0.2, 1.0):
        ci, si = _eq20(M, c1)
        assert np.isclose(a * c1 + b, ci) and np.isclose(c * c1 + d, si)


def test_gradients_finite_and_match_finite_differences(banana):
    c, n, com = banana
    ci = jnp.asarray(c[1])

    def q(x):
        return cbf.q_distance(x, n[1], com, mu=MU).q

    g = np.asarray(jax.grad(q)(ci))
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    h = 1e-7
    for k, j in ((0, 0), (1, 2), (2, 1)):
        e = np.zeros((3, 3))
        e[k, j] = h
        fd = (float(q(ci + e)) - float(q(ci - e))) / (2 * h)
        assert abs(fd - g[k, j]) <= 1e-3 * np.max(np.abs(g)), (k, j, fd, g[k, j])


def test_degenerate_input_is_finite():
    com = np.zeros(3)
    cases = [
        # a contact at the centre of mass: S_i = 0, pseudo-inverse 0
        ([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0]], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]),
        # three coincident contacts
        ([[0.05, 0, 0]] * 3, [[-1, 0, 0]] * 3),
        # parallel normals (R_i' R_1 = I: r_32 = 0, the guard)
        ([[0.05, 0, 0], [0.05, 0.02, 0], [0.05, 0, 0.02]], [[-1, 0, 0]] * 3),
        # antipodal normals (r_32 = 0 again)
        ([[0.05, 0, 0], [-0.05, 0, 0], [0, 0.05, 0]], [[-1, 0, 0], [1, 0, 0], [0, -1, 0]]),
    ]
    for c, n in cases:
        c, n = jnp.asarray(c, float), jnp.asarray(n, float)
        res = cbf.q_distance(c, n, com, mu=MU)
        assert all(np.isfinite(float(v)) for v in res)
        for arg in (0, 1):
            g = jax.grad(lambda *a: cbf.q_distance(*a, com, mu=MU).q, argnums=arg)(c, n)
            assert np.all(np.isfinite(np.asarray(g)))


def test_batch_shape_equals_single_and_is_deterministic(banana, banana_result):
    c, n, com = banana
    cb = np.stack([c[:2], c[2:4]])  # (2, 2, 3, 3)
    nb = np.stack([n[:2], n[2:4]])
    res = cbf.q_distance(cb, nb, com, mu=MU)
    assert res.q.shape == (2, 2) and res.d2t.shape == (2, 2)
    flat = np.asarray(res.q).reshape(-1)
    np.testing.assert_allclose(flat, np.asarray(banana_result.q[:4]), rtol=1e-10, atol=1e-30)
    again = cbf.q_distance(c, n, com, mu=MU)
    np.testing.assert_array_equal(np.asarray(again.q), np.asarray(banana_result.q))


def test_bad_input_raises(banana):
    c, n, com = banana
    with pytest.raises(ValueError):
        cbf.q_distance(c[..., :2], n, com, mu=MU)
    with pytest.raises(ValueError):
        cbf.q_distance(c, n[:, :2], com, mu=MU)
    with pytest.raises(TypeError):
        cbf.q_distance("contacts", n, com, mu=MU)
    with pytest.raises(ValueError):
        cbf.q_distance(np.full_like(c, np.nan), n, com, mu=MU)
    with pytest.raises(ValueError):
        cbf.q_distance(c, n, com, mu=-0.3)
    with pytest.raises(ValueError):
        cbf.q_distance(c, n, com, mu=MU, eps=0.0)
    with pytest.raises(ValueError):
        cbf.q_distance(c, n, com, mu=MU, starts=0)
