"""jaxgws.resist against cvxpy/Clarabel (world-frame formulation), float64."""

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_certified

from jaxgws.paper import conic
from jaxgws.paper.resist import resist

MU = 0.5


def _cvxpy(contacts, normals, com, wrench, mu, lam=1.0):
    n = len(contacts)
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    f, t = cp.Variable((n, 3)), cp.Variable()
    cons, force, torque = [], 0, 0
    for i in range(n):
        fn = f[i] @ normals[i]
        cons += [cp.norm(f[i] - fn * normals[i]) <= mu * fn, fn <= t]
        force = force + f[i]
        torque = torque + lam * cp.hstack(
            [
                (contacts[i] - com)[1] * f[i][2] - (contacts[i] - com)[2] * f[i][1],
                (contacts[i] - com)[2] * f[i][0] - (contacts[i] - com)[0] * f[i][2],
                (contacts[i] - com)[0] * f[i][1] - (contacts[i] - com)[1] * f[i][0],
            ]
        )
    cons += [force == -wrench[:3], torque == -wrench[3:]]
    prob = cp.Problem(cp.Minimize(t), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return prob.status, prob.value


def _violation(contacts, normals, com, wrench, forces, bound, mu, lam=1.0):
    normals = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    fn = np.sum(forces * normals, axis=1)
    ft = np.linalg.norm(forces - fn[:, None] * normals, axis=1)
    torque = lam * np.sum(np.cross(contacts - com, forces), axis=0)
    balance = np.concatenate([forces.sum(0), torque]) + wrench
    return max(
        np.max(np.abs(balance)), np.max(ft - mu * fn, initial=0.0), np.max(fn - bound, initial=0.0)
    )


@pytest.fixture(scope="module")
def drill():
    d = load_certified("035_power_drill_n4_linf_ts1")
    rng = np.random.default_rng(0)
    k = 8
    wrench = rng.normal(size=(k, 6)) * np.array([5.0, 5.0, 5.0, 0.2, 0.2, 0.2])
    return d["contacts"][:k], d["normals"][:k], d["com"], wrench


def test_matches_cvxpy_on_force_closure_grasps(drill):
    c, n, com, w = drill
    res = resist(c, n, com, w, mu=MU)
    for i in range(len(c)):
        status, value = _cvxpy(c[i], n[i], com, w[i], MU)
        assert status == "optimal"  # force closure: every wrench can be resisted
        assert bool(res.feasible[i]) and int(res.status[i]) == conic.SOLVED
        bound = float(res.bound[i])
        assert abs(bound - value) <= 1e-6 * value
        forces = np.asarray(res.forces[i])
        assert _violation(c[i], n[i], com, w[i], forces, bound, MU) <= 1e-8


def test_random_grasps_feasible_and_infeasible_match_cvxpy():
    rng = np.random.default_rng(3)
    k, n = 10, 3
    c = rng.normal(size=(k, n, 3))
    c = 0.05 * c / np.linalg.norm(c, axis=-1, keepdims=True)
    normals = -c / 0.05 + 0.3 * rng.normal(size=(k, n, 3))
    w = rng.normal(size=(k, 6)) * np.array([1.0, 1.0, 1.0, 0.05, 0.05, 0.05])
    res = resist(c, normals, np.zeros(3), w, mu=MU, torque_scale=2.0)
    seen = set()
    for i in range(k):
        status, value = _cvxpy(c[i], normals[i], np.zeros(3), w[i], MU, lam=2.0)
        seen.add(status)
        if status == "optimal":
            assert bool(res.feasible[i])
            assert abs(float(res.bound[i]) - value) <= 1e-6 * max(value, 1e-6)
            viol = _violation(
                c[i],
                normals[i],
                np.zeros(3),
                w[i],
                np.asarray(res.forces[i]),
                float(res.bound[i]),
                MU,
                lam=2.0,
            )
            assert viol <= 1e-8
        else:
            assert status == "infeasible"
            assert not bool(res.feasible[i]) and float(res.bound[i]) == np.inf
            assert int(res.status[i]) == conic.PRIMAL_INFEASIBLE
            assert np.all(np.asarray(res.forces[i]) == 0)
    assert seen == {"optimal", "infeasible"}  # both kinds occurred


def test_same_normals_opposing_wrench_is_infeasible():
    c = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.03, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))  # every finger pushes up (+z)
    down = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.0])  # needs an upward push: possible
    up = -down  # needs a downward push: impossible
    res = resist(c, n, np.array([0.01, 0.01, 0.0]), np.stack([down, up]), mu=MU)
    assert res.feasible.tolist() == [True, False]
    assert np.isfinite(float(res.bound[0])) and float(res.bound[1]) == np.inf
    assert _cvxpy(c, n, np.array([0.01, 0.01, 0.0]), up, MU)[0] == "infeasible"


def test_gravity_example_sign_convention():
    # Two fingers squeezing a 0.5 kg object sideways against gravity (z up).
    c = np.array([[0.04, 0.0, 0.0], [-0.04, 0.0, 0.0]])
    n = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    weight = np.array([0.0, 0.0, -0.5 * 9.81, 0.0, 0.0, 0.0])
    res = resist(c, n, np.zeros(3), weight, mu=MU)
    assert bool(res.feasible)
    np.testing.assert_allclose(np.asarray(res.forces).sum(0), [0.0, 0.0, 0.5 * 9.81], atol=1e-8)
    # Each finger carries half the weight by friction: normal force 0.5 * 9.81 / 2 / mu.
    assert np.isclose(float(res.bound), 0.5 * 9.81 / 2 / MU, rtol=1e-6)
    zero = resist(c, n, np.zeros(3), np.zeros(6), mu=MU)
    assert abs(float(zero.bound)) <= 1e-8


@jax.jit
def _one_bound(c, n, com, w):
    return resist(c, n, com, w, mu=MU).bound


def test_batch_broadcast_jit_and_vmap_equals_loop(drill):
    c, n, com, w = drill
    batched = resist(c[:4].reshape(2, 2, 4, 3), n[:4].reshape(2, 2, 4, 3), com, w[0], mu=MU)
    assert batched.forces.shape == (2, 2, 4, 3) and batched.bound.shape == (2, 2)
    for i in range(4):
        one = _one_bound(jnp.asarray(c[i]), jnp.asarray(n[i]), jnp.asarray(com), jnp.asarray(w[0]))
        assert one.shape == ()
        np.testing.assert_allclose(float(one), float(batched.bound.reshape(-1)[i]), rtol=1e-7)


def test_bad_input(drill):
    c, n, com, w = drill
    with pytest.raises(ValueError):
        resist(c, n, com, w[:, :5], mu=MU)
    with pytest.raises(ValueError):
        resist(c, n, com, w[:3], mu=MU)
    with pytest.raises(ValueError):
        resist(c, n, com, w, mu=0.0)
    with pytest.raises(TypeError):
        resist(c, n, com, w, mu="0.5")
