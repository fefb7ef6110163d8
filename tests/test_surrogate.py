"""Signed surrogate: equal to Q on force closure, negative outside, Danskin gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_certified
from scipy.optimize import nnls

from jaxgws.grasp import make_grasp
from jaxgws.reference import certified_q, certified_solve
from jaxgws.solver.norms import LINF
from jaxgws.solver.support import contact_values, support_value
from jaxgws.synthesis.surrogate import (
    _signed_kernel,
    random_starts,
    signed_quality,
    surrogate_value,
)


def hull_distance(contacts, normals, com, mu, lam, sides=256):
    """Distance from the origin to the hull of the base disks (polygons, inscribed): NNLS."""
    cols = []
    for p, n in zip(contacts, normals, strict=True):
        t1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        for a in np.linspace(0, 2 * np.pi, sides, endpoint=False):
            f = n + mu * (np.cos(a) * t1 + np.sin(a) * t2)
            cols.append(np.concatenate([f, lam * np.cross(p - com, f)]))
    W = np.array(cols).T
    rho = 1e3
    A = np.vstack([W, rho * np.ones((1, W.shape[1]))])
    b = np.concatenate([np.zeros(6), [rho]])
    lam_, _ = nnls(A, b, maxiter=50 * W.shape[1])
    return np.linalg.norm(W @ lam_)


@pytest.fixture(scope="module")
def banana():
    return load_certified("011_banana_n3_linf_ts1")


def test_surrogate_equals_support_pointwise_on_force_closure(banana):
    d = banana
    g = make_grasp(d["contacts"][:5], d["normals"][:5], d["com"], mu=float(d["mu"]))
    u = np.random.default_rng(0).normal(size=(5, 200, 6))
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    u = jnp.asarray(u)

    def both(uk, gk):
        return surrogate_value(uk, gk), support_value(uk, gk)

    s, h = jax.jit(jax.vmap(jax.vmap(both, in_axes=(0, None))))(u, g)
    np.testing.assert_array_equal(np.asarray(s), np.asarray(h))


@pytest.mark.parametrize(
    "name", ["011_banana_n3_linf_ts1", "021_bleach_cleanser_n5_linf_ts1", "004_sugar_box_n4_l1_ts1"]
)
def test_signed_quality_matches_certified_q(name):
    d = load_certified(name)
    k = 8
    res = signed_quality(
        d["contacts"][:k],
        d["normals"][:k],
        d["com"],
        mu=float(d["mu"]),
        norm=str(d["norm"]),
        torque_scale=float(d["torque_scale"]),
    )
    v = np.asarray(res.value)
    lo, hi = d["q_lower"][:k], d["q_upper"][:k]
    # s of a unit direction is an upper bound on min s = Q (exactly, for force-closure grasps).
    assert np.all(v >= lo * (1 - 1e-9))
    rel = (v - hi) / hi
    assert np.median(rel) < 1e-2
    assert np.mean(rel < 5e-2) >= 0.75
    assert np.all(np.asarray(res.force_closure))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(res.direction), axis=-1), 1.0, atol=1e-12)


def test_signed_quality_negative_outside_force_closure(banana):
    d = banana
    res = signed_quality(d["nonfc_contacts"], d["nonfc_normals"], d["com"], mu=float(d["mu"]))
    v = np.asarray(res.value)
    assert np.all(v < 0)
    assert not np.any(np.asarray(res.force_closure))
    # -S is the distance from the origin to the hull of the base disks (convex: found exactly).
    for i in range(3):
        want = hull_distance(d["nonfc_contacts"][i], d["nonfc_normals"][i], d["com"], 0.3, 1.0)
        np.testing.assert_allclose(-v[i], want, rtol=2e-3)


def test_gradient_is_an_ascent_direction_outside_force_closure(banana):
    # Outside force closure S = -dist(0, K); a step along jax.grad(S) must reduce that distance,
    # computed independently (NNLS over finely inscribed polygons).
    d = banana
    for i in range(2):
        c0, n0 = d["nonfc_contacts"][i], d["nonfc_normals"][i]
        g = jax.grad(lambda c, n0=n0: signed_quality(c, n0, d["com"], mu=0.3).value)(
            jnp.asarray(c0)
        )
        g = np.asarray(g)
        step = 1e-3 * g / np.linalg.norm(g)
        before = hull_distance(c0, n0, d["com"], 0.3, 1.0, sides=512)
        after = hull_distance(c0 + step, n0, d["com"], 0.3, 1.0, sides=512)
        assert after < before - 1e-5


def test_gradient_step_increases_q_on_force_closure(banana):
    # Danskin gradient at the certified minimiser; a small step along it raises the certified Q.
    d = banana
    i = 4
    c0, n0 = d["contacts"][i], d["normals"][i]
    sol = certified_solve(c0, n0, d["com"], mu=0.3)
    u = jnp.asarray(sol.direction)
    g = jax.grad(lambda c: surrogate_value(u, make_grasp(c, n0, d["com"], mu=0.3)))(jnp.asarray(c0))
    g = np.asarray(g)
    step = 2e-4 * g / np.linalg.norm(g)
    q0 = certified_q(c0, n0, d["com"], mu=0.3).lower
    q1 = certified_q(c0 + step, n0, d["com"], mu=0.3).lower
    assert q1 > q0 * (1 + 1e-3)


def test_finite_values_and_gradients_at_singular_points():
    # Contact 0 at the centre of mass (no lever arm), two coincident contacts, and u with v_t = 0.
    contacts = jnp.array([[0.0, 0, 0], [0.0, 0, 0.05], [0.0, 0, 0.05]])
    normals = jnp.array([[0.0, 0, 1], [0.0, 0, -1], [0.0, 0, -1]])
    com = jnp.zeros(3)
    u = jnp.array([0.0, 0, 1, 0, 0, 0])

    def f(c, n):
        return surrogate_value(u, make_grasp(c, n, com, mu=0.3))

    val = f(contacts, normals)
    gc, gn = jax.grad(f, argnums=(0, 1))(contacts, normals)
    assert np.isfinite(float(val))
    assert np.all(np.isfinite(np.asarray(gc))) and np.all(np.isfinite(np.asarray(gn)))
    a = contact_values(u, make_grasp(contacts, normals, com, mu=0.3))
    assert np.all(np.isfinite(np.asarray(a)))
    res = signed_quality(contacts, normals, com, mu=0.3, starts=4, iters=10)
    g2 = jax.grad(lambda c: signed_quality(c, normals, com, mu=0.3, starts=4, iters=10).value)(
        contacts
    )
    assert np.isfinite(float(res.value)) and np.all(np.isfinite(np.asarray(g2)))


def test_vmap_matches_loop(banana):
    d = banana
    g = make_grasp(d["contacts"][:3], d["normals"][:3], d["com"], mu=0.3)
    z0 = jax.vmap(lambda k: random_starts(k, 8, jnp.float64))(
        jax.random.split(jax.random.PRNGKey(0), 3)
    )
    batched = _signed_kernel(g, z0, LINF, 40)
    for i in range(3):
        gi = jax.tree_util.tree_map(lambda x, i=i: x[i : i + 1], g)
        one = _signed_kernel(gi, z0[i : i + 1], LINF, 40)
        np.testing.assert_allclose(float(one.value[0]), float(batched.value[i]), rtol=1e-12)


def test_validation():
    c = np.zeros((3, 3))
    n = np.tile([0.0, 0, 1], (3, 1))
    with pytest.raises(ValueError):
        signed_quality(c, n, np.zeros(3), mu=0.3, norm="l2")
    with pytest.raises(ValueError):
        signed_quality(c, n, np.zeros(3), mu=0.3, starts=0)
    with pytest.raises(ValueError):
        signed_quality(c, n, np.zeros(3), mu=-1.0)


def test_danskin_gradient_matches_finite_differences_outside_force_closure(banana):
    # Outside force closure S = -dist(0, K): compare with central differences of that distance,
    # computed independently (NNLS over finely inscribed polygons).
    d = banana
    c0, n0 = d["nonfc_contacts"][0], d["nonfc_normals"][0]
    g = jax.grad(lambda c: signed_quality(c, n0, d["com"], mu=0.3).value)(jnp.asarray(c0))
    rng = np.random.default_rng(1)
    for _ in range(2):
        e = rng.normal(size=c0.shape)
        e /= np.linalg.norm(e)
        h = 1e-3
        dist = [hull_distance(c0 + s * h * e, n0, d["com"], 0.3, 1.0, sides=512) for s in (1, -1)]
        fd = -(dist[0] - dist[1]) / (2 * h)
        np.testing.assert_allclose(float(np.sum(np.asarray(g) * e)), fd, rtol=5e-2, atol=1e-3)
