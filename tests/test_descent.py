"""The descent's closed-form pieces against autodiff and NumPy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.descent import smoothed_derivatives, smoothed_value, spd_solve


@pytest.mark.parametrize("norm", ["linf", "l1"])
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


def test_spd_solve_matches_numpy():
    rng = np.random.default_rng(1)
    for k in (1, 3, 6):
        m = rng.normal(size=(k, k))
        a = m @ m.T + 0.1 * np.eye(k)
        b = rng.normal(size=k)
        np.testing.assert_allclose(
            spd_solve(jnp.asarray(a), jnp.asarray(b)), np.linalg.solve(a, b), rtol=1e-10
        )
