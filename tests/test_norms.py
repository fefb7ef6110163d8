"""Norms and contact models as values: the boundary's mapping, static under jit, and each norm's
pieces against NumPy and each other."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.grasp import make_grasp
from jaxgws.solver.norms import (
    HARD,
    L1,
    LINF,
    SOFT,
    HardFinger,
    LInf,
    SoftFinger,
    as_contact_model,
    as_norm,
)
from jaxgws.solver.support import contact_matrices, contact_values, matrix_values

VALUES = np.array([0.3, -0.2, 0.05, -1.0])


def test_names_map_to_objects_and_unknown_names_raise():
    assert as_norm("linf") == LInf() and as_norm("l1") == L1() and as_norm(LINF) is LINF
    assert as_contact_model("hard") == HardFinger() and as_contact_model("soft") == SoftFinger()
    with pytest.raises(ValueError, match="norm must be one of"):
        as_norm("l2")
    with pytest.raises(ValueError, match="contact_model must be one of"):
        as_contact_model("sticky")
    with pytest.raises(ValueError, match="weights must be one of"):
        as_norm(None, "weights")


def test_norm_objects_are_static_under_jit():
    traces = []

    def h(values, norm):
        traces.append(norm)
        return norm.combine(values)

    h = jax.jit(h, static_argnums=1)
    for norm in (LInf(), LInf(), L1(), L1()):
        h(jnp.asarray(VALUES), norm)
    assert len(traces) == 2  # equal objects share one compiled program


def test_combine_and_active_against_numpy():
    v = jnp.asarray(VALUES)
    assert float(LINF.combine(v)) == pytest.approx(np.sum(np.maximum(VALUES, 0.0)))
    assert float(L1().combine(v)) == pytest.approx(np.max(VALUES))
    np.testing.assert_array_equal(LINF.active(v), VALUES > 0)
    np.testing.assert_array_equal(L1().active(v), [True, False, False, False])
    assert float(L1().combine(-jnp.abs(v))) == 0.0  # no contact pushes: the support is 0


@pytest.mark.parametrize("norm", [LINF, L1()])
def test_reference_support_matches_combine(norm):
    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 4))
    w = rng.normal(size=(5, 4, 6))
    h, point = norm.reference_support(a, w)
    np.testing.assert_allclose(h, [float(norm.combine(jnp.asarray(x))) for x in a], rtol=1e-15)
    weights = np.asarray([np.asarray(norm.active(jnp.asarray(x))) for x in a], float)
    np.testing.assert_allclose(point, np.einsum("kn,knj->kj", weights, w), rtol=1e-15)


@pytest.mark.parametrize("norm", [LINF, L1()])
def test_smoothed_value_bounds_the_support(norm):
    a = jnp.asarray(VALUES)
    for width in (1e-3, 1e-1):
        smooth = float(norm.smoothed(a, width))
        assert float(norm.combine(a)) <= smooth <= float(norm.combine(a)) + 5 * width


def test_pyramid_points():
    prim = np.random.default_rng(1).normal(size=(3, 4, 6))
    assert LINF.pyramid_points(prim).shape == (5**3, 6)  # (m + 1)^n Minkowski sums
    assert L1().pyramid_points(prim).shape == (1 + 12, 6)  # the origin and every edge


def test_contact_models_build_their_rows_and_check_torsion():
    rng = np.random.default_rng(2)
    g = make_grasp(rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), np.zeros(3), mu=0.4)
    g = g._replace(torsion=jnp.asarray(0.02))
    c, b_hard = contact_matrices(g, HARD)
    _, b_soft = contact_matrices(g, SOFT)
    assert b_hard.shape == (3, 2, 6) and b_soft.shape == (3, 3, 6)
    u = jnp.asarray(rng.normal(size=6))
    np.testing.assert_allclose(matrix_values(u, c, b_soft), contact_values(u, g), rtol=1e-12)
    with pytest.raises(ValueError, match="torsion"):
        HARD.check_torsion(0.1)
    HARD.check_torsion(0.0)
    SOFT.check_torsion(0.1)
