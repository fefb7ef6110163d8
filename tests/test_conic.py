"""jaxgws.conic against brute force (projections) and cvxpy/Clarabel (whole problems), float64."""

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.paper import conic

# ------------------------------------------------------------------------------------------------
# Projections.


def _sample_cone(rng, d, mu, lo, hi, count):
    """Points of K(mu, lo, hi) in R^d: interior, generators, base/top circles, the axis."""
    top = hi if np.isfinite(hi) else lo + 10.0
    xn = rng.uniform(lo, top, count)
    xn[: count // 8] = lo
    xn[count // 8 : count // 4] = top
    direction = rng.normal(size=(count, d - 1))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = mu * xn * rng.uniform(0.0, 1.0, count) ** (1.0 / (d - 1))
    radius[count // 4 : count // 2] = mu * xn[count // 4 : count // 2]
    radius[-count // 16 :] = 0.0
    return np.concatenate([direction * radius[:, None], xn[:, None]], axis=1)


def _in_cone(x, mu, lo, hi, tol=1e-12):
    xn, r = x[..., -1], np.linalg.norm(x[..., :-1], axis=-1)
    return (r <= mu * xn + tol) & (xn >= lo - tol) & (xn <= hi + tol)


CONE_CASES = [
    (3, 0.3, 1e-3, 1.0),
    (3, 0.3, 0.0, np.inf),
    (3, 1.7, 0.5, 0.8),
    (4, 1.0, 0.0, np.inf),
    (5, 0.6, 0.2, 3.0),
    (2, 0.5, 0.0, 2.0),
]


@pytest.mark.parametrize("d,mu,lo,hi", CONE_CASES)
def test_project_cone_matches_brute_force(d, mu, lo, hi):
    rng = np.random.default_rng(d + int(10 * mu))
    samples = _sample_cone(rng, d, mu, lo, hi, 20000)
    assert np.all(_in_cone(samples, mu, lo, hi))
    # Points everywhere: inside, beyond the top and the bottom, near the polar cone, on the axis.
    y = 2.0 * rng.normal(size=(60, d))
    y[:5, :-1] = 0.0
    y[5:10] = -y[5:10] * np.array([0.1] * (d - 1) + [1.0])
    y[10:15] *= 0.01
    p = np.asarray(jax.jit(conic.project_cone)(jnp.asarray(y), mu, lo, hi))
    assert np.all(_in_cone(p, mu, lo, hi))
    dist = np.linalg.norm(y - p, axis=1)
    brute = np.min(np.linalg.norm(y[:, None, :] - samples[None], axis=-1), axis=1)
    assert np.all(dist <= brute + 1e-12)
    # Variational inequality of a projection: (y - p) . (x - p) <= 0 for every x in the set.
    vi = np.einsum("kd,ksd->ks", y - p, samples[None] - p[:, None, :])
    assert np.max(vi) <= 1e-10
    # Idempotent on points of the set.
    inside = samples[:500]
    assert np.allclose(np.asarray(conic.project_cone(jnp.asarray(inside), mu, lo, hi)), inside)


def test_project_soc_standard_ordering():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(200, 4))
    p = np.asarray(conic.project_soc(jnp.asarray(v)))
    t, x = p[:, 0], p[:, 1:]
    assert np.all(np.linalg.norm(x, axis=1) <= t + 1e-12)
    samples = _sample_cone(rng, 4, 1.0, 0.0, np.inf, 10000)
    samples = np.concatenate([samples[:, -1:], samples[:, :-1]], axis=1)  # t first
    vi = np.einsum("kd,ksd->ks", v - p, samples[None] - p[:, None, :])
    assert np.max(vi) <= 1e-10
    # Known cases: inside stays, polar goes to 0, the rest lands on the boundary.
    assert np.allclose(conic.project_soc(jnp.array([2.0, 1.0, 0.0, 0.0])), [2.0, 1.0, 0.0, 0.0])
    assert np.allclose(conic.project_soc(jnp.array([-2.0, 1.0, 0.0, 0.0])), 0.0)
    assert np.allclose(conic.project_soc(jnp.array([0.0, 2.0, 0.0, 0.0])), [1.0, 1.0, 0.0, 0.0])


def test_project_cone_gradient_finite_at_axis():
    g = jax.grad(lambda y: jnp.sum(conic.project_cone(y, 0.3, 0.0, jnp.inf) ** 2))
    assert np.all(np.isfinite(g(jnp.array([0.0, 0.0, 1.0]))))
    assert np.all(np.isfinite(g(jnp.array([0.0, 0.0, -1.0]))))


# ------------------------------------------------------------------------------------------------
# Random problems. One structure (2 equalities, 3 box rows, cones of dims 3, 3, 4) so that one
# compilation serves every instance; instances are vmapped.

N = 9
CONES = conic.Cones(zero=2, box=3, cones=(3, 3, 4))
M = CONES.rows


def _random_feasible(rng):
    A = rng.normal(size=(M, N))
    x0 = rng.normal(size=N)
    v = A @ x0
    b = v[:2]
    box_lo = v[2:5] - rng.uniform(0.1, 1.0, 3)
    box_hi = v[2:5] + rng.uniform(0.1, 1.0, 3)
    box_lo[0], box_hi[1] = -np.inf, np.inf
    mu = rng.uniform(0.2, 1.5, 3)
    lo, hi = np.zeros(3), np.zeros(3)
    row = 5
    for k, d in enumerate(CONES.cones):
        axis = row + d - 1
        want = np.linalg.norm(v[row:axis]) / mu[k] + rng.uniform(0.1, 1.0)
        A[axis] += (want - v[axis]) * x0 / (x0 @ x0)
        lo[k] = rng.uniform(0.0, 0.5) * want
        hi[k] = want + rng.uniform(0.1, 2.0) if k != 1 else np.inf
        row += d
    L = rng.normal(size=(N, N - 3))
    P = L @ L.T + 0.05 * np.eye(N)
    q = rng.normal(size=N)
    return conic.Problem(P, q, A, b, box_lo, box_hi, mu, lo, hi)


def _random_infeasible(rng):
    """A problem with a Farkas certificate y by construction: A'y = 0, sigma_C(y) = -1."""
    prob = _random_feasible(rng)
    y = np.zeros(M)
    y[0] = rng.normal()
    y[1] = 1.0
    # Box rows: row 0 has lo = -inf (so y >= 0 there), row 1 has hi = inf (y <= 0).
    y[2:5] = rng.normal(size=3)
    y[2], y[3] = abs(y[2]), -abs(y[3])
    sigma = y[0] * prob.b[0] + sum(
        prob.box_hi[i] * y[2 + i] if y[2 + i] > 0 else prob.box_lo[i] * y[2 + i] for i in range(3)
    )
    for k, (r, d) in enumerate(_blocks()):
        # y in the polar cone, ||y_t|| <= -y_n / mu: support lo * (y_n + mu ||y_t||) <= 0.
        yn = -rng.uniform(0.5, 2.0)
        yt = rng.normal(size=d - 1)
        yt *= rng.uniform(0.0, 1.0) * (-yn / prob.mu[k]) / np.linalg.norm(yt)
        y[r : r + d] = np.concatenate([yt, [yn]])
        sigma += prob.lo[k] * (yn + prob.mu[k] * np.linalg.norm(yt))
    A = prob.A.copy()
    others = [i for i in range(M) if i != 1]
    A[1] = -(A[others].T @ y[others])
    b = prob.b.copy()
    b[1] = -1.0 - sigma
    return prob._replace(A=A, b=b)


def _blocks():
    row, out = 5, []
    for d in CONES.cones:
        out.append((row, d))
        row += d
    return out


def _cvxpy(prob):
    x = cp.Variable(N)
    A = prob.A
    cons = [A[:2] @ x == prob.b]
    for i in range(3):
        if np.isfinite(prob.box_lo[i]):
            cons.append(A[2 + i] @ x >= prob.box_lo[i])
        if np.isfinite(prob.box_hi[i]):
            cons.append(A[2 + i] @ x <= prob.box_hi[i])
    for k, (r, d) in enumerate(_blocks()):
        axis = A[r + d - 1] @ x
        cons += [cp.norm(A[r : r + d - 1] @ x) <= prob.mu[k] * axis, axis >= prob.lo[k]]
        if np.isfinite(prob.hi[k]):
            cons.append(axis <= prob.hi[k])
    obj = 0.5 * cp.quad_form(x, cp.psd_wrap(prob.P)) + prob.q @ x
    problem = cp.Problem(cp.Minimize(obj), cons)
    problem.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return problem.status, problem.value


def _violation(prob, x):
    v = prob.A @ x
    viol = [np.abs(v[:2] - prob.b)]
    viol.append(np.maximum(prob.box_lo - v[2:5], 0.0))
    viol.append(np.maximum(v[2:5] - prob.box_hi, 0.0))
    for k, (r, d) in enumerate(_blocks()):
        axis = v[r + d - 1]
        viol.append(
            np.array(
                [
                    np.linalg.norm(v[r : r + d - 1]) - prob.mu[k] * axis,
                    prob.lo[k] - axis,
                    axis - prob.hi[k],
                ]
            ).clip(0.0)
        )
    return float(np.max(np.concatenate(viol)))


def _stack(problems):
    return conic.Problem(*(jnp.asarray(np.stack(f)) for f in zip(*problems, strict=True)))


SOLVE = jax.jit(jax.vmap(lambda p: conic.solve(p, CONES)))


def test_random_feasible_matches_cvxpy():
    rng = np.random.default_rng(0)
    problems = [_random_feasible(rng) for _ in range(12)]
    sol = SOLVE(_stack(problems))
    for i, prob in enumerate(problems):
        status, value = _cvxpy(prob)
        assert status == "optimal"
        assert int(sol.status[i]) == conic.SOLVED
        x = np.asarray(sol.x[i])
        assert _violation(prob, x) <= 1e-8
        assert abs(float(sol.objective[i]) - value) <= 1e-6 * max(abs(value), 1e-3)
        # The reported objective is the objective of the returned x.
        assert np.isclose(float(sol.objective[i]), 0.5 * x @ prob.P @ x + prob.q @ x, rtol=1e-12)


def test_random_infeasible_detected():
    rng = np.random.default_rng(1)
    problems = [_random_infeasible(rng) for _ in range(8)]
    sol = SOLVE(_stack(problems))
    for i, prob in enumerate(problems):
        status, _ = _cvxpy(prob)
        assert status == "infeasible"
        assert int(sol.status[i]) == conic.PRIMAL_INFEASIBLE
        assert float(sol.objective[i]) == np.inf


def test_lp_over_bounded_cones_matches_cvxpy():
    # P = 0: a linear objective over truncated cones with one equality.
    rng = np.random.default_rng(5)
    cones = conic.Cones(zero=1, cones=(3, 3))
    for _ in range(4):
        q = rng.normal(size=6)
        A = np.concatenate([rng.uniform(0.5, 1.0, (1, 6)), np.eye(6)])
        mu, lo, hi = np.array([0.3, 0.8]), np.array([1e-3, 0.1]), np.array([1.0, 2.0])
        prob = conic.Problem(
            np.zeros((6, 6)), q, A, np.array([1.0]), np.zeros(0), np.zeros(0), mu, lo, hi
        )
        sol = conic.solve(conic.Problem(*map(jnp.asarray, prob)), cones)
        x = cp.Variable(6)
        cons = [A[0] @ x == 1.0]
        for k in range(2):
            blk = x[3 * k : 3 * k + 3]
            cons += [cp.norm(blk[:2]) <= mu[k] * blk[2], blk[2] >= lo[k], blk[2] <= hi[k]]
        ref = cp.Problem(cp.Minimize(q @ x), cons)
        ref.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        assert ref.status == "optimal" and int(sol.status) == conic.SOLVED
        assert abs(float(sol.objective) - ref.value) <= 1e-6 * max(abs(ref.value), 1e-3)


def test_unbounded_detected():
    # minimise -x_n over the (untruncated) friction cone: unbounded below.
    cones = conic.Cones(cones=(3,))
    prob = conic.Problem(
        jnp.zeros((3, 3)),
        jnp.array([0.1, 0.0, -1.0]),
        jnp.eye(3),
        jnp.zeros(0),
        jnp.zeros(0),
        jnp.zeros(0),
        jnp.array([0.3]),
        jnp.array([0.0]),
        jnp.array([jnp.inf]),
    )
    sol = conic.solve(prob, cones)
    assert int(sol.status) == conic.DUAL_INFEASIBLE
    assert float(sol.objective) == -np.inf
    # With a height the same problem is bounded: optimum at the rim, -h + 0.1 * (-mu h).
    sol = conic.solve(prob._replace(hi=jnp.array([2.0])), cones)
    assert int(sol.status) == conic.SOLVED
    assert np.isclose(float(sol.objective), -2.0 - 0.1 * 0.3 * 2.0, rtol=1e-8)


def test_least_squares_helper_and_max_iter_status():
    # One cone, min 1/2 (x_t1 + x_n)^2: x_t1 = -mu x_n at the floor x_n = lo.
    prob, cones = conic.least_squares(jnp.array([[1.0, 0.0, 1.0]]), 0.5, 0.2, 1.0)
    sol = conic.solve(prob, cones)
    assert int(sol.status) == conic.SOLVED
    assert np.isclose(float(sol.objective), 0.5 * 0.1**2, rtol=1e-8)
    np.testing.assert_allclose(np.asarray(sol.z), [-0.1, 0.0, 0.2], atol=1e-9)
    # Two cones, M x = (x_1t1 + x_2t1, x_1n + x_2n): the tangential parts cancel, axes at 0.2.
    Mx = jnp.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 1.0]])
    prob, cones = conic.least_squares(Mx, 0.5, 0.2, 1.0)
    sol = conic.solve(prob, cones)
    assert int(sol.status) == conic.SOLVED
    assert np.isclose(float(sol.objective), 0.5 * 0.4**2, rtol=1e-8)
    short = conic.solve(prob, cones, max_iter=5, check_every=5)
    assert int(short.status) == conic.MAX_ITER and int(short.iterations) == 5


def test_vmap_equals_python_loop():
    rng = np.random.default_rng(7)
    problems = [_random_feasible(rng) for _ in range(4)] + [_random_infeasible(rng)]
    batched = SOLVE(_stack(problems))
    one = jax.jit(lambda p: conic.solve(p, CONES))
    for i, prob in enumerate(problems):
        s = one(conic.Problem(*map(jnp.asarray, prob)))
        assert int(s.status) == int(batched.status[i])
        assert int(s.iterations) == int(batched.iterations[i])
        np.testing.assert_allclose(np.asarray(s.x), np.asarray(batched.x[i]), rtol=1e-7, atol=1e-9)


def test_float32_and_no_recompile():
    rng = np.random.default_rng(9)
    prob = conic.Problem(*(jnp.asarray(v, jnp.float32) for v in _random_feasible(rng)))
    sol = conic.solve(prob, CONES)
    assert sol.x.dtype == jnp.float32 and int(sol.status) == conic.SOLVED
    before = conic.solve._cache_size()
    conic.solve(conic.Problem(*(jnp.asarray(v, jnp.float32) for v in _random_feasible(rng))), CONES)
    assert conic.solve._cache_size() == before


def test_float32_batch_solved_near_float64():
    """float32 reaches its tolerance on every problem (not only where rounding is kind)."""
    problems = [_random_feasible(np.random.default_rng(100 + i)) for i in range(16)]
    ref = SOLVE(_stack(problems))
    batch = conic.Problem(
        *(jnp.asarray(np.stack(f), jnp.float32) for f in zip(*problems, strict=True))
    )
    sol = jax.jit(jax.vmap(lambda p: conic.solve(p, CONES)))(batch)
    assert np.all(np.asarray(sol.status) == conic.SOLVED)
    obj, obj64 = np.asarray(sol.objective, float), np.asarray(ref.objective)
    assert np.all(np.abs(obj - obj64) <= 2e-3 * np.maximum(np.abs(obj64), 1.0))


def test_bad_structure_raises():
    prob = conic.Problem(*map(jnp.asarray, _random_feasible(np.random.default_rng(0))))
    with pytest.raises(ValueError):
        conic.solve(prob, conic.Cones(zero=2, box=3, cones=(3, 3)))
    with pytest.raises(ValueError):
        conic.least_squares(jnp.ones((3, 7)), 0.3, 0.0, 1.0)
