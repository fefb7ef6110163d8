"""Grasp synthesis: contacts stay on the surface, Q rises, results match the certified reference."""

import jax
import numpy as np
import pytest
import trimesh

from jaxgws.geometry.mesh import load_mesh
from jaxgws.reference import certified_q
from jaxgws.synthesis import SynthesisResult, optimize

BATCH, STEPS = 8, 40
# Light settings: the exact solver only re-scores at the end (compiling it inside the loop as well
# would double the test time; the exact steps' gradient is tested on its own below); the benchmark
# runs the defaults.
LIGHT = {"exact_every": 0, "exact_phase": 0.0, "reseed_starts": 8, "lr": 0.005}


def surface_distance(tm: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact distance of each point to the mesh (every triangle tested)."""
    tris = tm.triangles
    out = []
    for p in points.reshape(-1, 3):
        q = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), axis=0))
        out.append(np.linalg.norm(q - p, axis=1).min())
    return np.array(out).reshape(points.shape[:-1])


@pytest.fixture(scope="module")
def sphere():
    return load_mesh(trimesh.creation.icosphere(subdivisions=2, radius=0.05))


@pytest.fixture(scope="module")
def sphere_run(sphere) -> SynthesisResult:
    return optimize(sphere, 3, batch=BATCH, steps=STEPS, seed=0, **LIGHT)


def test_result_shapes(sphere_run):
    r = sphere_run
    assert r.contacts.shape == (BATCH, 3, 3) and r.normals.shape == (BATCH, 3, 3)
    assert r.faces.shape == (BATCH, 3) and r.q.shape == (BATCH,)
    assert r.q_history.shape == (STEPS, BATCH)
    assert r.force_closure.dtype == bool and r.feasible.all()
    np.testing.assert_allclose(np.linalg.norm(r.normals, axis=-1), 1.0, atol=1e-12)


def test_contacts_stay_on_the_surface(sphere, sphere_run):
    d = surface_distance(sphere.trimesh, sphere_run.contacts)
    assert d.max() < 1e-6
    # ... on the face they report.
    tri = sphere.triangles[sphere_run.faces]
    from_face = surface_distance_to_faces(tri, sphere_run.contacts)
    assert from_face.max() < 1e-9


def surface_distance_to_faces(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    flat_t = tri.reshape(-1, 3, 3)
    flat_p = points.reshape(-1, 3)
    q = trimesh.triangles.closest_point(flat_t, flat_p)
    return np.linalg.norm(q - flat_p, axis=1)


def test_optimisation_reaches_symmetric_force_closure_on_sphere(sphere_run):
    r = sphere_run
    assert r.force_closure.all()
    # The surrogate rose from the random starts (some of which were not force closure).
    assert np.median(r.q_history[-1]) > np.median(r.q_history[0])
    assert np.min(r.q_history[-1]) > 0.5 * np.max(r.q_history[0])
    # Symmetric optimum: three contacts spread on a great circle, the normals cancel out.
    assert np.all(np.linalg.norm(r.normals.sum(axis=1), axis=-1) < 0.5)
    u = r.contacts / np.linalg.norm(r.contacts, axis=-1, keepdims=True)
    cos = np.einsum("bid,bjd->bij", u, u)[:, [0, 0, 1], [1, 2, 2]]
    assert np.all(cos < np.cos(np.radians(90)))


def test_rescored_q_matches_certified_reference(sphere, sphere_run):
    r = sphere_run
    cert = certified_q(r.contacts[:3], r.normals[:3], sphere.com, mu=0.3)
    np.testing.assert_allclose(r.q[:3], cert.upper, rtol=1e-6)


def test_box_with_face_normals_region_and_min_distance():
    box = load_mesh(trimesh.creation.box(extents=(0.06, 0.08, 0.1)))
    lo, hi = np.array([-0.05, -0.05, -0.03]), np.array([0.05, 0.05, 0.03])
    r = optimize(
        box,
        3,
        batch=4,
        steps=40,
        normals="face",
        min_distance=0.02,
        region=(lo, hi),
        seed=1,
        exact=False,
        **LIGHT,
    )
    assert r.feasible.all()
    assert np.all((r.contacts >= lo - 1e-9) & (r.contacts <= hi + 1e-9))
    i, j = np.triu_indices(3, 1)
    assert np.linalg.norm(r.contacts[:, i] - r.contacts[:, j], axis=-1).min() >= 0.02 - 1e-9
    assert np.median(r.q_history[-1]) > np.median(r.q_history[0])
    # Face normals of the box are axis-aligned.
    assert np.allclose(np.abs(r.normals).max(axis=-1), 1.0)
    assert surface_distance(box.trimesh, r.contacts).max() < 1e-6


def test_no_recompile_for_new_seed_lr_or_mesh_of_same_size(sphere, sphere_run):
    from jaxgws.synthesis.loop import _chunk_program

    program = _chunk_program(jax.default_backend())
    before = program._cache_size()
    other = load_mesh(trimesh.creation.icosphere(subdivisions=2, radius=0.08))
    r = optimize(other, 3, batch=BATCH, steps=STEPS, seed=3, **{**LIGHT, "lr": 0.008})
    assert program._cache_size() == before
    assert r.q.shape == (BATCH,)


def test_validation(sphere):
    with pytest.raises(ValueError):
        optimize(sphere, 1, batch=2, steps=2)
    with pytest.raises(ValueError):
        optimize(sphere, 3, batch=2, steps=2, norm="l2")
    with pytest.raises(ValueError):
        optimize(sphere, 3, batch=2, steps=2, region=([0, 0, 0],))
    with pytest.raises(ValueError):
        optimize(sphere, 3, batch=2, steps=2, region=([0, 0, 0], -1.0))
    with pytest.raises(ValueError):
        optimize(sphere, 3, batch=2, steps=2, min_distance=-1.0)
    with pytest.raises(ValueError):
        optimize(sphere, 3, batch=2, steps=2, normals="flat")


def test_cli_synth_writes_npz_and_figures(tmp_path, sphere):
    from jaxgws.cli import main

    mesh_file = tmp_path / "ball.ply"
    sphere.trimesh.export(mesh_file)
    out = tmp_path / "best.npz"
    argv = ["synth", "--mesh", str(mesh_file), "--contacts", "3", "--batch", str(BATCH)]
    argv += ["--steps", str(STEPS), "--keep", "2", "-o", str(out), "--quiet"]
    argv += ["--exact-every", "0", "--exact-phase", "0", "--reseed-starts", "8", "--lr", "0.005"]
    assert main(argv) == 0
    with np.load(out) as d:
        assert d["contacts"].shape == (2, 3, 3) and d["normals"].shape == (2, 3, 3)
        assert d["q"][0] >= d["q"][1] > 0
    assert (tmp_path / "best.png").stat().st_size > 0
    assert (tmp_path / "best_q.png").stat().st_size > 0
    assert main(["synth", "--mesh", str(mesh_file), "--contacts", "1", "-o", str(out)]) == 2


def test_restart_clones_the_best_grasps(sphere):
    """The worst quarter becomes the best quarter's contacts moved by at most one step, on the mesh,
    with the parents' tracked directions and optimiser moments; the other rows are untouched."""
    import jax
    import jax.numpy as jnp
    import optax

    from jaxgws.solver.norms import LINF
    from jaxgws.synthesis import loop as syn
    from jaxgws.synthesis.driver import _surface_cache
    from jaxgws.synthesis.surrogate import init_track, random_starts

    surf = _surface_cache(sphere)
    start = optimize(sphere, 3, batch=BATCH, steps=1, seed=4, exact=False, **LIGHT)
    contacts, faces = jnp.asarray(start.contacts), jnp.asarray(start.faces, jnp.int32)
    opt = optax.adam(1.0)
    opt_state = opt.init(contacts)
    opt_state = jax.tree_util.tree_map(
        lambda x: x + jnp.arange(BATCH).reshape((-1,) + (1,) * (x.ndim - 1)) if x.ndim else x,
        opt_state,
    )
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    track = jax.vmap(init_track)(jax.vmap(lambda k: random_starts(k, 4, jnp.float64))(keys))
    state = syn._State(contacts, faces, opt_state, track, jax.random.PRNGKey(1), jnp.asarray(7))
    cfg = syn._Config(LINF, "smooth", 4, 0.02, 0.02, 2.0, "none", 3, 5, 8, 40, 0)
    zero = jnp.zeros(())
    prm = syn._Params(jnp.asarray(sphere.com), zero + 0.3, zero + 1.0, zero, jnp.zeros(3), zero,
                      surf.edge, zero + 0.01)  # fmt: skip
    values = np.array([5.0, 1.0, 7.0, 3.0, 0.5, 6.0, 2.0, 4.0])  # worst 4, 1; best 2, 5
    new = syn._restart(state, values, 0.25, cfg, surf, prm)
    worst, best = np.array([4, 1]), np.array([2, 5])
    kept = np.setdiff1d(np.arange(BATCH), worst)
    np.testing.assert_array_equal(np.asarray(new.contacts)[kept], start.contacts[kept])
    moved = np.linalg.norm(np.asarray(new.contacts)[worst] - start.contacts[best], axis=-1)
    assert np.all(moved > 0) and np.all(moved <= float(surf.edge) * 1.01)
    assert surface_distance(sphere.trimesh, np.asarray(new.contacts)).max() < 1e-6
    leaves = [jax.tree_util.tree_leaves((x.track, x.opt_state)) for x in (state, new)]
    for old, cloned in zip(*leaves, strict=True):
        if np.ndim(old) and np.shape(old)[0] == BATCH:
            np.testing.assert_array_equal(np.asarray(cloned)[worst], np.asarray(old)[best])
            np.testing.assert_array_equal(np.asarray(cloned)[kept], np.asarray(old)[kept])


def test_restarts_leave_the_run_alone_until_the_restart(sphere):
    kw = dict(batch=BATCH, steps=STEPS, seed=3, chunk=20, **LIGHT)
    off = optimize(sphere, 3, restarts=0, **kw)
    on = optimize(sphere, 3, restarts=1, restart_fraction=0.25, **kw)  # restart at step 20
    np.testing.assert_array_equal(on.q_history[:20], off.q_history[:20])
    kept = np.argsort(on.q_history[19], kind="stable")[2:]
    np.testing.assert_allclose(on.q_history[20][kept], off.q_history[20][kept], rtol=1e-9)
    assert not np.allclose(on.q_history[20], off.q_history[20])


def test_soft_fingers_are_optimised(sphere, sphere_run):
    """The loop climbs the soft surrogate: it tracks the certified soft Q, above the hard Q."""
    from jaxgws import ferrari_canny

    gamma = 0.02
    kw = dict(batch=BATCH, steps=STEPS, seed=0, contact_model="soft", torsion=gamma, exact=False)
    r = optimize(sphere, 3, **kw, **LIGHT)  # exact=False: the soft solver is tested elsewhere
    assert np.mean(r.surrogate > 0) >= 0.5
    top = int(np.argmax(r.surrogate))
    # A loose bracket: the soft reference is slow (seconds per grasp) at tight tolerances.
    cert = certified_q(r.contacts[top], r.normals[top], sphere.com, mu=0.3, torsion=gamma, tol=1e-2)
    # The surrogate is an upper bound from a multistart descent (light settings: within a few %).
    assert cert.lower * (1 - 1e-9) <= r.surrogate[top] <= 1.05 * cert.upper
    hard = np.asarray(ferrari_canny(r.contacts, r.normals, sphere.com, mu=0.3))
    assert hard[top] < 0.95 * cert.lower
    with pytest.raises(ValueError, match="contact_model"):
        optimize(sphere, 3, batch=2, steps=2, torsion=gamma)


def test_exact_steps_gradient_matches_finite_differences(sphere):
    """The exact-Q steps (``exact_phase``) climb the exact Q with its Danskin gradient, the normals
    following the contacts: against ``ferrari_canny`` itself and its central differences along
    tangent moves (faces held), on force-closure grasps of the sphere."""
    import jax.numpy as jnp

    from jaxgws import ferrari_canny
    from jaxgws.geometry.sampling import sample_grasps
    from jaxgws.geometry.surface import surface_arrays
    from jaxgws.solver import SolverOptions
    from jaxgws.synthesis.driver import SynthesisOptions, _as_region, _loop_setup
    from jaxgws.synthesis.loop import _normals_of, _tangent, exact_objective

    surf = surface_arrays(sphere, dtype=jnp.float64)
    o = SynthesisOptions(exact_phase=1.0, exact_solver=SolverOptions())
    prm, cfg = _loop_setup(o, _as_region(None), sphere, surf, 0.005, jnp.float64)
    g = sample_grasps(sphere, 3, 16, method="antipodal", seed=2, mu=0.3)  # 16: shared programs
    faces = jnp.asarray(g.faces, jnp.int32)
    contacts = jnp.asarray(g.contacts, jnp.float64)

    def normals(c):
        return jax.vmap(lambda ci, fi: _normals_of(ci, fi, surf, cfg.normals))(c, faces)

    def q_of(c):
        return np.asarray(ferrari_canny(c, normals(c), sphere.com, mu=0.3))

    q, closure, grad = jax.jit(exact_objective, static_argnums=(4,))(
        contacts, faces, surf, prm, cfg
    )
    fc = np.flatnonzero(q_of(contacts) > 1e-3)  # the batch keeps one shape: one compile each
    assert fc.size >= 4
    np.testing.assert_allclose(q, q_of(contacts), rtol=1e-9, atol=1e-15)
    assert np.all(np.asarray(closure)[fc])
    # A random tangent move of every contact (Q is smooth there away from the rare kink changes).
    rng = np.random.default_rng(0)
    move = np.asarray(_tangent(jnp.asarray(rng.normal(size=contacts.shape)), normals(contacts)))
    h = 1e-6
    fd = (q_of(contacts + h * move) - q_of(contacts - h * move)) / (2 * h)
    ad = np.sum(np.asarray(grad) * move, axis=(1, 2))
    assert np.all(np.isfinite(np.asarray(grad)))
    np.testing.assert_allclose(ad[fc], fd[fc], rtol=1e-4, atol=1e-6 * np.abs(fd[fc]).max())
