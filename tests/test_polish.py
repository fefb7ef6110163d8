"""The active-set polish: its closed-form Jacobian and its KKT test."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_certified

from jaxgws.grasp import make_grasp
from jaxgws.solver.norms import HARD, SOFT, as_norm
from jaxgws.solver.numerics import elimination_solve as _spd_solve
from jaxgws.solver.options import SolverOptions
from jaxgws.solver.polish import _jacobian, _newton, _residual, _states, is_kkt_point
from jaxgws.solver.program import _solve_flat
from jaxgws.solver.support import contact_matrices, matrix_values

CASES = [
    ("035_power_drill_n4_linf_ts1", "linf", False),
    ("035_power_drill_n4_linf_ts1", "l1", False),
    ("021_bleach_cleanser_n5_linf_ts1", "linf", True),
    ("004_sugar_box_n4_l1_ts1", "l1", True),
]


def _grasps(name: str, soft: bool, count: int = 16):
    d = load_certified(name)
    torsion = 0.01 if soft else 0.0
    grasp = make_grasp(
        d["contacts"][:count], d["normals"][:count], d["com"], mu=0.3, torsion=torsion
    ).flatten()
    return jax.tree_util.tree_map(np.asarray, grasp)


@functools.cache
def _case(name: str, norm: str, soft: bool):
    """Grasps of a shipped set and the solver's minimising directions ``(b, 6)`` near which every
    state occurs (computed once for both tests)."""
    grasp = _grasps(name, soft)
    return grasp, _directions(grasp, norm, soft)


def _directions(grasp, norm: str, soft: bool) -> np.ndarray:
    return np.asarray(
        _solve_flat(
            grasp,
            as_norm(norm),
            SOFT if soft else HARD,
            SolverOptions(),
            tuple(jax.local_devices()),
        )[1]
    )


@pytest.mark.parametrize(("name", "norm", "soft"), CASES)
def test_jacobian_matches_autodiff(name, norm, soft):
    """The closed form against forward-mode autodiff of the residual, at points off the solution
    (non-zero multipliers), with states read at three tolerances so that all five occur."""
    grasp, u = _case(name, norm, soft)
    norm = as_norm(norm)

    def one(g, u, threshold):
        c, B = contact_matrices(g, SOFT if soft else HARD)
        states = _states(u, c, B, threshold, norm)
        n, m, _ = B.shape
        z = jnp.concatenate([u, jnp.array([0.3]), 0.1 * jnp.sin(jnp.arange(n * (m + 1)) + 1.0)])
        z = z.at[:6].add(0.01 * jnp.cos(jnp.arange(6.0)))
        closed = _jacobian(z, c, B, states, norm)
        auto = jax.jacfwd(lambda x: _residual(x, c, B, states, norm))(z)
        counts = jnp.stack([jnp.sum(s) for s in states])
        return jnp.max(jnp.abs(closed - auto)) / jnp.max(jnp.abs(auto)), counts

    seen = 0
    run = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))  # one compile for the three tolerances
    for threshold in (0.03, 0.3, 1.0):
        error, counts = run(grasp, u, threshold)
        assert float(jnp.max(error)) < 1e-13
        seen = seen + np.asarray(counts).sum(axis=0)
    # disk, hinge, inactive (and apex for L-inf) all met: the comparison covers every branch.
    assert np.all(seen[:3] > 0) and (norm.name == "l1" or seen[3] > 0)


@pytest.mark.parametrize(("name", "norm", "soft"), CASES)
def test_kkt_test_accepts_minimisers_and_rejects_others(name, norm, soft):
    """Polished from the minimiser, most points pass. Solved systems for wrong states (too wide a
    tolerance, a shifted start) must pass only with multipliers in range and Q equal to h(u)."""
    grasp, u = _case(name, norm, soft)
    norm = as_norm(norm)

    def one(g, u, threshold, shift):
        c, B = contact_matrices(g, SOFT if soft else HARD)
        z, states = _newton(
            u + shift * jnp.sin(3.0 * jnp.arange(6.0) + 1.0), c, B, norm, threshold, 6, False
        )
        disk, hinge, _, apex = states
        weight = z[7:].reshape(B.shape[0], -1)[:, 0]
        bounded = hinge | apex | (disk & (norm.name == "l1"))
        inside = ~jnp.any(bounded & (weight < -1e-6))
        if norm.name == "linf":
            inside &= ~jnp.any((hinge | apex) & (weight > 1 + 1e-6))
        h = norm.combine(matrix_values(z[:6] / jnp.linalg.norm(z[:6]), c, B))
        agrees = jnp.abs(z[6] - h) <= 1e-6 * h
        solved = jnp.linalg.norm(_residual(z, c, B, states, norm)) < 1e-13
        off = z.at[:6].add(1e-3 * jnp.arange(1.0, 7.0))  # a direction off the solution
        kkt = is_kkt_point(z, c, B, states, norm)
        return kkt, solved, inside & agrees, is_kkt_point(off, c, B, states, norm)

    rejected = 0
    run = jax.jit(jax.vmap(one, in_axes=(0, 0, None, None)))  # one compile for every pair
    for threshold, shift in [(0.1, 0.0), (0.3, 0.02), (0.6, 0.0), (1.0, 0.0)]:
        kkt, solved, valid, off = (np.asarray(x) for x in run(grasp, u, threshold, shift))
        if shift == 0.0 and threshold == 0.1:
            assert kkt.mean() >= 0.75  # polished from the minimiser
        assert np.all(valid[kkt]) and not off.any()
        rejected += np.sum(solved & ~kkt)
    assert rejected > 0  # solved systems that are not KKT points did occur


def test_elimination_solve_matches_numpy_and_stays_finite_when_singular():
    rng = np.random.default_rng(5)
    for k in (1, 2, 7, 19):
        m = rng.normal(size=(k, k))
        a = m @ m.T + 0.1 * np.eye(k)
        b = rng.normal(size=k)
        got = _spd_solve(jnp.asarray(a), jnp.asarray(b), 1e-300)
        np.testing.assert_allclose(got, np.linalg.solve(a, b), rtol=1e-9)
    # A singular matrix (rank 3) meets a zero pivot: the floor keeps the result finite.
    v = rng.normal(size=(3, 5))
    singular = v.T @ v
    assert np.all(np.isfinite(np.asarray(_spd_solve(jnp.asarray(singular), jnp.ones(5), 1e-12))))
