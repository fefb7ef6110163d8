"""The descent's closed-form pieces against autodiff and NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.solver.descent import _trials, smoothed_derivatives, smoothed_value
from jaxgws.solver.norms import L1, LINF
from jaxgws.solver.numerics import exp_nonpositive, logsumexp0, softplus, softplus_sigmoid
from jaxgws.solver.numerics import ldl_solve as spd_solve
from jaxgws.solver.support import matrix_values


@pytest.mark.parametrize("norm", [LINF, L1()])
@pytest.mark.parametrize("width", [1e-3, 0.1, 1.0])
def test_smoothed_derivatives_match_autodiff(norm, width):
    rng = np.random.default_rng(0)
    c = jnp.asarray(rng.normal(size=(4, 6)))
    B = jnp.asarray(rng.normal(size=(4, 2, 6)))
    u = jnp.asarray(rng.normal(size=6))
    value, grad, hess = smoothed_derivatives(u, c, B, width, norm)

    def f(v):
        return smoothed_value(v, c, B, width, norm)

    np.testing.assert_allclose(value, f(u), rtol=1e-13)
    np.testing.assert_allclose(grad, jax.grad(f)(u), rtol=1e-11, atol=1e-12)
    auto = jax.hessian(f)(u)
    np.testing.assert_allclose(hess, auto, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(auto))))


@pytest.mark.parametrize("norm", [LINF, L1()])
def test_line_search_trials_match_direct_evaluation(norm):
    """The trials' values from the pieces at s y and s d against evaluating each trial directly."""
    rng = np.random.default_rng(2)
    c = jnp.asarray(rng.normal(size=(5, 6)))
    B = jnp.asarray(rng.normal(size=(5, 3, 6)))
    scale = jnp.asarray([1.0, 1.0, 1.0, 8.0, 8.0, 8.0])
    y = jnp.asarray(rng.normal(size=6))
    y = y / jnp.linalg.norm(y)
    step = jnp.asarray(rng.normal(size=6))
    u = scale * y
    cu, bu = jnp.sum(c * u, axis=-1), jnp.sum(B * u, axis=-1)
    trial, values = _trials(y, step, u, cu, bu, c, B, scale, 0.05, norm)
    direct = [
        smoothed_value(scale * t, c, B, 0.05, norm) / jnp.linalg.norm(scale * t) for t in trial
    ]
    np.testing.assert_allclose(values, np.asarray(direct), rtol=1e-12)
    np.testing.assert_allclose(jnp.linalg.norm(trial, axis=1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(trial[0], (y + step) / jnp.linalg.norm(y + step), rtol=1e-14)


def test_spd_solve_matches_numpy():
    rng = np.random.default_rng(1)
    for k in (1, 3, 6):
        m = rng.normal(size=(k, k))
        a = m @ m.T + 0.1 * np.eye(k)
        b = rng.normal(size=k)
        np.testing.assert_allclose(
            spd_solve(jnp.asarray(a), jnp.asarray(b)), np.linalg.solve(a, b), rtol=1e-10
        )


def test_softplus_matches_log1p_to_rounding():
    """The log-free softplus against NumPy's ``logaddexp(0, x)`` over the whole float64 range."""
    x = np.concatenate(
        [
            np.linspace(-50, 50, 100_001),
            [-1e300, -745.0, -700.0, -1e-300, 0.0, 1e-300, 700.0, 1e300],
        ]
    )
    expected = np.logaddexp(0.0, x)
    got = np.asarray(softplus(jnp.asarray(x)))
    tiny = np.finfo(float).tiny
    assert np.max(np.abs(got - expected) / np.maximum(expected, tiny)) < 1e-15
    assert np.array_equal(np.asarray(softplus(jnp.asarray([-np.inf, np.inf]))), [0.0, np.inf])
    # Its autodiff gradient is the logistic function.
    grad = np.asarray(jax.vmap(jax.grad(softplus))(jnp.asarray(x[:100_001])))
    np.testing.assert_allclose(grad, 1.0 / (1.0 + np.exp(-x[:100_001])), rtol=1e-14, atol=1e-300)


def test_exp_nonpositive_matches_numpy_to_rounding():
    rng = np.random.default_rng(3)
    x = np.concatenate([-rng.uniform(0, 1, 50_000), -rng.uniform(0, 708, 50_000), [0.0, -708.0]])
    got = np.asarray(exp_nonpositive(jnp.asarray(x)))
    assert np.max(np.abs(got - np.exp(x)) / np.exp(x)) < 4e-16
    # Below -708 it stays at exp(-708) rather than going subnormal.
    np.testing.assert_allclose(exp_nonpositive(jnp.asarray([-709.0, -1e300])), np.exp(-708.0))


def test_softplus_sigmoid_and_logsumexp_helpers():
    x = np.concatenate([np.linspace(-60, 60, 20_001), [0.0, -700.0, 700.0]])
    terms, weight = softplus_sigmoid(jnp.asarray(x))
    np.testing.assert_array_equal(terms, softplus(jnp.asarray(x)))
    np.testing.assert_allclose(weight, 1.0 / (1.0 + np.exp(-x)), rtol=2e-15, atol=1e-300)
    z = np.random.default_rng(4).normal(size=(200, 5)) * 30.0
    value, weights = logsumexp0(jnp.asarray(z))
    padded = np.concatenate([z, np.zeros((200, 1))], axis=1)
    top = padded.max(axis=1, keepdims=True)
    expected = top[:, 0] + np.log(np.sum(np.exp(padded - top), axis=1))
    np.testing.assert_allclose(value, expected, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(weights, np.exp(z - expected[:, None]), rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("norm", [LINF, L1()])
def test_smoothed_value_is_a_tight_upper_bound(norm):
    """h <= h_delta <= h + 2 (n + 1) delta: the descent minimises an upper bound closing on h."""
    rng = np.random.default_rng(3)
    c = jnp.asarray(rng.normal(size=(4, 6)))
    B = jnp.asarray(rng.normal(size=(4, 2, 6)))
    for width in (1e-4, 1e-2, 1.0):
        u = jnp.asarray(rng.normal(size=(200, 6)))
        exact = jax.vmap(lambda v: norm.combine(matrix_values(v, c, B)))(u)
        smooth = jax.vmap(lambda v, w=width: smoothed_value(v, c, B, w, norm))(u)
        assert np.all(np.asarray(smooth) >= np.asarray(exact))
        assert np.all(np.asarray(smooth - exact) <= 2 * (4 + 1) * width)


def test_descent_pieces_compose_into_the_whole_run():
    """The staged solve runs the descent in pieces; they must give the whole run's direction."""
    from conftest import load_certified

    from jaxgws.grasp import make_grasp
    from jaxgws.solver.descent import DescentOptions, descend, descend_steps
    from jaxgws.solver.numerics import torque_preconditioner as _precondition
    from jaxgws.solver.support import contact_matrices, lever_arms

    d = load_certified("035_power_drill_n4_linf_ts1")
    grasp = make_grasp(d["contacts"][:6], d["normals"][:6], d["com"], mu=0.3).flatten()
    options = DescentOptions()
    y0 = jnp.asarray(np.random.default_rng(3).normal(size=6))
    y0 = y0 / jnp.linalg.norm(y0)

    def run(g, pieces):
        c, B = contact_matrices(g)
        scale = _precondition(lever_arms(g))
        y, level = y0, 0.0
        for start, steps in pieces:
            y, level = descend_steps(
                y, level, c, B, scale, LINF, options, jnp.int32(start), jnp.int32(steps)
            )
        return y, descend(y0, c, B, scale, LINF, options)

    # The last piece runs past the schedule's end: those steps must leave y as it is.
    split, whole = jax.jit(jax.vmap(lambda g: run(g, [(0, 10), (10, 5), (15, 30)])))(grasp)
    np.testing.assert_allclose(np.asarray(split), np.asarray(whole), atol=1e-12)
    short, _ = jax.jit(jax.vmap(lambda g: run(g, [(0, 10)])))(grasp)
    assert np.max(np.abs(np.asarray(short) - np.asarray(whole))) > 1e-6  # the pieces matter
    # The coarse steps run in float32: their y is a float32 vector, the later steps' is not.
    short = np.asarray(short)
    np.testing.assert_array_equal(short.astype(np.float32).astype(np.float64), short)
    assert np.any(np.asarray(whole).astype(np.float32).astype(np.float64) != np.asarray(whole))
    assert options.coarse_steps == 10
