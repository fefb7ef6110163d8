"""The solver's CPU compile options: probed per jaxlib, and without effect on the results."""

import jax
import numpy as np
from conftest import load_certified

from jaxgws.grasp import make_grasp
from jaxgws.quality import SolverOptions, _program
from jaxgws.xla_options import _CPU_OPTIONS, _accepted, cpu_options, options_for


def test_unknown_options_are_dropped():
    assert not _accepted("xla_cpu_no_such_option", True)
    assert set(cpu_options().items()) <= set(_CPU_OPTIONS)
    assert "xla_cpu_multi_thread_eigen" in cpu_options()  # a long-standing option
    assert options_for("gpu") is None and options_for("cpu") == cpu_options()


def test_options_do_not_change_results():
    """The staged programs with the CPU options against the same programs with XLA's defaults."""
    d = load_certified("035_power_drill_n4_linf_ts1")
    grasp = make_grasp(d["contacts"][:8], d["normals"][:8], d["com"], mu=0.3).flatten()
    grasp = jax.tree_util.tree_map(np.asarray, grasp)
    options = SolverOptions()
    seeds, _, value, starts = _program("seed", "")(grasp, "linf", False, options)
    tuned = _program("seed", "cpu")(grasp, "linf", False, options)
    np.testing.assert_allclose(tuned[2], value, rtol=1e-12)
    rows = np.repeat(np.arange(8), starts.shape[1])
    lanes = jax.tree_util.tree_map(lambda x: x[rows], grasp)
    y0, level = np.asarray(starts).reshape(-1, 6), np.zeros(rows.size)
    # The float32 coarse steps: 3 of them, 9e-7 apart; chaotic descents then amplify float32's
    # rounding differences (1e-4 after 10 steps).
    span = np.tile(np.array([[0, 3]], np.int32), (rows.size, 1))
    y, _ = _program("descent", "")(lanes, y0, level, span, "linf", False, options)
    tuned_y, _ = _program("descent", "cpu")(lanes, y0, level, span, "linf", False, options)
    np.testing.assert_allclose(np.asarray(tuned_y), np.asarray(y), atol=1e-5)
    # The float64 steps, all from the start: 20 of the 40, since a start that keeps backing off
    # at a kink later on amplifies the rounding differences too (6e-4 after 40 steps, 9e-12
    # after 20).
    fine = options._replace(descent=options.descent._replace(coarse_steps=0))
    span = np.tile(np.array([[0, 20]], np.int32), (rows.size, 1))
    y, _ = _program("descent", "")(lanes, y0, level, span, "linf", False, fine)
    tuned_y, _ = _program("descent", "cpu")(lanes, y0, level, span, "linf", False, fine)
    np.testing.assert_allclose(np.asarray(tuned_y), np.asarray(y), atol=1e-9)
    y = np.asarray(y).reshape(starts.shape)
    polish_from, _ = _program("candidates", "")(grasp, seeds, y, "linf", False, options)
    tuned_from, _ = _program("candidates", "cpu")(grasp, seeds, y, "linf", False, options)
    np.testing.assert_allclose(np.asarray(tuned_from), np.asarray(polish_from), atol=1e-9)
    flags = (polish_from[:, 0], np.full(8, 0.1), np.zeros(8, bool))
    u_plain, v_plain, _ = _program("polish", "")(grasp, *flags, "linf", False, options)
    u_tuned, v_tuned, _ = _program("polish", "cpu")(grasp, *flags, "linf", False, options)
    np.testing.assert_allclose(np.asarray(u_tuned), np.asarray(u_plain), atol=1e-9)
    np.testing.assert_allclose(np.asarray(v_tuned), np.asarray(v_plain), rtol=1e-12)
