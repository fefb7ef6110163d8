"""The solver's CPU compile options: probed per jaxlib, and without effect on the results."""

import jax
import numpy as np
from conftest import load_certified

from jaxgws.grasp import make_grasp
from jaxgws.solver import SolverOptions
from jaxgws.solver.descent import descend_steps, exact_value
from jaxgws.solver.norms import HARD, LINF
from jaxgws.solver.numerics import torque_preconditioner as _precondition
from jaxgws.solver.per_grasp import grasp_matrices, pick_candidates
from jaxgws.solver.polish import polish_certified
from jaxgws.solver.program import _seed_chunk
from jaxgws.solver.support import contact_matrices, lever_arms
from jaxgws.solver.xla_options import _CPU_OPTIONS, _accepted, cpu_options, options_for


def test_unknown_options_are_dropped():
    assert not _accepted("xla_cpu_no_such_option", True)
    assert set(cpu_options().items()) <= set(_CPU_OPTIONS)
    assert "xla_cpu_multi_thread_eigen" in cpu_options()  # a long-standing option
    assert options_for("gpu") is None and options_for("cpu") == cpu_options()


def _both(fn):
    """``fn`` jitted with XLA's defaults and with the solver's CPU options."""
    return jax.jit(fn), jax.jit(fn, compiler_options=cpu_options())


def test_options_do_not_change_results():
    """The solver's stages with the CPU options against the same stages with XLA's defaults."""
    d = load_certified("035_power_drill_n4_linf_ts1")
    grasp = make_grasp(d["contacts"][:8], d["normals"][:8], d["com"], mu=0.3).flatten()
    grasp = jax.tree_util.tree_map(np.asarray, grasp)
    options = SolverOptions()
    matrices = jax.vmap(lambda g: grasp_matrices(g, HARD))
    plain, tuned = _both(lambda g: _seed_chunk(matrices(g), LINF, options))
    seeds, _, value, starts, _ = plain(grasp)
    np.testing.assert_allclose(tuned(grasp)[2], value, rtol=1e-12)
    rows = np.repeat(np.arange(8), starts.shape[1])
    lanes = jax.tree_util.tree_map(lambda x: x[rows], grasp)
    y0 = np.asarray(starts).reshape(-1, 6)

    def descent(first, steps, options):
        def run(lanes, y0):
            def one(g, y):
                c, B = contact_matrices(g, HARD)
                scale = _precondition(lever_arms(g))
                return descend_steps(y, 0.0, c, B, scale, LINF, options.descent, first, steps)

            return jax.vmap(one)(lanes, y0)[0]

        return [np.asarray(f(lanes, y0)) for f in _both(run)]

    # The float32 coarse steps: 3 of them, 9e-7 apart; chaotic descents then amplify float32's
    # rounding differences (1e-4 after 10 steps).
    y, tuned_y = descent(0, 3, options)
    np.testing.assert_allclose(tuned_y, y, atol=1e-5)
    # The float64 steps, all from the start: 10 of the 40, since a start that keeps backing off
    # at a kink later on amplifies the rounding differences too (6e-4 after 40 steps, 1.4e-7
    # after 20 on one start of 72).
    fine = options._replace(descent=options.descent._replace(coarse_steps=0))
    y, tuned_y = descent(0, 10, fine)
    np.testing.assert_allclose(tuned_y, y, atol=1e-9)
    y = y.reshape(starts.shape)
    plain, tuned = _both(jax.vmap(lambda g, s, y: pick_candidates(g, s, y, LINF, HARD, options)))
    polish_from = np.asarray(plain(grasp, seeds, y))
    np.testing.assert_allclose(np.asarray(tuned(grasp, seeds, y)), polish_from, atol=1e-9)

    def polished(g, u0):
        c, B = contact_matrices(g, HARD)
        u, _ = polish_certified(u0, c, B, LINF, 0.1, options.polish_iterations, False)
        return u, exact_value(u, c, B, LINF)

    plain, tuned = _both(jax.vmap(polished))
    u_plain, v_plain = plain(grasp, polish_from[:, 0])
    u_tuned, v_tuned = tuned(grasp, polish_from[:, 0])
    np.testing.assert_allclose(np.asarray(u_tuned), np.asarray(u_plain), atol=1e-9)
    np.testing.assert_allclose(np.asarray(v_tuned), np.asarray(v_plain), rtol=1e-12)
