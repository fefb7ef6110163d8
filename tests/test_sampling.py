"""Grasp samplers: shapes, points on the surface, inward normals, statistics, ray casting."""

import numpy as np
import pytest
import trimesh

from jaxgws.geometry.mesh import load_mesh
from jaxgws.geometry.rays import cast_rays
from jaxgws.geometry.sampling import barycentric_normals, sample_grasps


@pytest.fixture(scope="module")
def banana():
    return load_mesh("011_banana")


@pytest.fixture(scope="module")
def sphere():
    return load_mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.05))


def _on_faces(mesh, points, faces, tol=1e-9):
    """Whether every point lies in the triangle of its face (barycentric coordinates in [0, 1])."""
    tri = mesh.triangles[faces]
    a, e1, e2 = tri[..., 0, :], tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]
    d = points - a
    n = np.cross(e1, e2)
    off_plane = np.abs(np.sum(d * n, -1)) / np.linalg.norm(n, axis=-1)
    g = np.stack([np.stack([np.sum(e1 * e1, -1), np.sum(e1 * e2, -1)], -1),
                  np.stack([np.sum(e1 * e2, -1), np.sum(e2 * e2, -1)], -1)], -2)  # fmt: skip
    b = np.linalg.solve(g, np.stack([np.sum(d * e1, -1), np.sum(d * e2, -1)], -1)[..., None])[
        ..., 0
    ]
    inside = (b >= -tol).all(-1) & (b.sum(-1) <= 1 + tol)
    return bool(np.all(off_plane < tol) and np.all(inside))


@pytest.mark.parametrize("method", ["uniform", "antipodal"])
@pytest.mark.parametrize("normals", ["face", "vertex"])
def test_shapes_surface_and_inward_normals(banana, method, normals):
    g = sample_grasps(banana, 3, 40, method=method, normals=normals, seed=3)
    assert g.contacts.shape == (40, 3, 3) and g.normals.shape == (40, 3, 3)
    assert g.faces.shape == (40, 3) and g.faces.dtype == np.int64
    assert _on_faces(banana, g.contacts, g.faces, tol=1e-7)
    np.testing.assert_allclose(np.linalg.norm(g.normals, axis=-1), 1.0, atol=1e-12)
    if normals == "face":
        np.testing.assert_array_equal(g.normals, -banana.face_normals[g.faces])
    else:
        # Interpolated normals stay close to the (inward) face normal on a fine scan.
        assert np.median(np.sum(g.normals * -banana.face_normals[g.faces], -1)) > 0.95


def test_seeded(banana):
    a = sample_grasps(banana, 4, 20, method="antipodal", seed=7)
    b = sample_grasps(banana, 4, 20, method="antipodal", seed=7)
    c = sample_grasps(banana, 4, 20, method="antipodal", seed=8)
    np.testing.assert_array_equal(a.contacts, b.contacts)
    assert not np.allclose(a.contacts, c.contacts)
    g = np.random.default_rng(5)
    d = sample_grasps(banana, 2, 10, seed=g)
    e = sample_grasps(banana, 2, 10, seed=g)
    assert not np.allclose(d.contacts, e.contacts)  # a Generator is advanced, not reset


def test_uniform_is_area_uniform():
    box = load_mesh(trimesh.creation.box(extents=(1.0, 2.0, 4.0)))
    g = sample_grasps(box, 1, 20000, seed=0)
    axis = np.argmax(np.abs(box.face_normals[g.faces[:, 0]]), axis=1)  # which pair of sides
    observed = np.bincount(axis, minlength=3) / len(axis)
    expected = np.array([2 * 4, 1 * 4, 1 * 2]) / 14.0
    np.testing.assert_allclose(observed, expected, atol=0.015)  # ~4 standard deviations


def test_barycentric_normals(sphere):
    # At a vertex, the vertex normal; elsewhere close to the sphere's radial direction.
    f = np.arange(10)
    corner = sphere.vertices[sphere.faces[f, 1]]
    np.testing.assert_allclose(
        barycentric_normals(sphere, f, corner), sphere.vertex_normals[sphere.faces[f, 1]], atol=1e-9
    )
    g = sample_grasps(sphere, 1, 500, normals="vertex", seed=1)
    p, n = g.contacts[:, 0], -g.normals[:, 0]
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    face_err = 1 - np.sum(sphere.face_normals[g.faces[:, 0]] * radial, axis=1)
    vertex_err = 1 - np.sum(n * radial, axis=1)
    assert vertex_err.mean() < 0.5 * face_err.mean()


def test_antipodal_pairs_lie_in_both_cones(banana):
    mu = 0.3
    g = sample_grasps(banana, 2, 200, method="antipodal", mu=mu, seed=2)
    chord = g.contacts[:, 1] - g.contacts[:, 0]
    chord /= np.linalg.norm(chord, axis=1, keepdims=True)
    cos_a = np.cos(np.arctan(mu))
    first = np.sum(chord * g.normals[:, 0], axis=1) >= cos_a - 1e-9
    second = np.sum(-chord * g.normals[:, 1], axis=1) >= cos_a - 1e-9
    assert first.all()  # by construction
    assert second.mean() > 0.95  # kept after a few redraws


def test_ray_engines_agree(banana, sphere):
    rng = np.random.default_rng(0)
    d = rng.normal(size=(60, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(banana.com, d.shape)
    p1, f1, h1 = cast_rays(banana, o, d, engine="numpy")
    p2, f2, h2 = cast_rays(banana, o, d, engine="trimesh")
    assert h1.all() and h2.all()
    np.testing.assert_array_equal(f1, f2)
    np.testing.assert_allclose(p1, p2, atol=1e-12)
    # From the centre of a sphere every ray exits at the radius; away from it, some rays miss.
    p, _, hit = cast_rays(sphere, np.zeros((60, 3)), d)
    assert hit.all()
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 0.05, rtol=2e-2)
    _, faces, hit = cast_rays(sphere, np.tile([0.2, 0.0, 0.0], (60, 1)), d)
    assert not hit.all() and np.all(faces[~hit] == -1)


def test_bad_options(banana):
    with pytest.raises(ValueError, match="method"):
        sample_grasps(banana, 3, 5, method="grid")
    with pytest.raises(ValueError, match="normals"):
        sample_grasps(banana, 3, 5, normals="smooth")
    with pytest.raises(ValueError, match="n_contacts"):
        sample_grasps(banana, 0, 5)
    with pytest.raises(ValueError, match="mu"):
        sample_grasps(banana, 3, 5, mu=0.0)


def test_antipodal_finds_force_closure_far_more_often(banana):
    """Force-closure rate (exact ferrari_canny > 0) on the banana, 3 contacts, mu = 0.3."""
    from jaxgws import ferrari_canny

    rates = {}
    for method in ("uniform", "antipodal"):
        g = sample_grasps(banana, 3, 200, method=method, seed=11)
        q = np.asarray(ferrari_canny(g.contacts, g.normals, banana.com, mu=0.3))
        rates[method] = float(np.mean(q > 0))
    # Measured: uniform ~0.02, antipodal ~0.2.
    assert rates["antipodal"] > 0.1
    assert rates["antipodal"] > 4 * rates["uniform"]


def test_numpy_ray_caster_matches_trimesh_on_sampler_rays(banana):
    """The box-tree caster finds trimesh's nearest hit: the sampler's grasps are the same ones."""
    a = sample_grasps(banana, 4, 60, method="antipodal", seed=4, engine="numpy")
    b = sample_grasps(banana, 4, 60, method="antipodal", seed=4, engine="trimesh")
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_allclose(a.contacts, b.contacts, atol=1e-12)
    np.testing.assert_array_equal(a.normals, b.normals)
    # Extra contacts are first hits from outside: the chord's side of the surface faces them.
    axis = a.contacts[:, 1] - a.contacts[:, 0]
    mid = 0.5 * (a.contacts[:, :1] + a.contacts[:, 1:2])
    radial = a.contacts[:, 2:] - mid
    radial -= (
        np.sum(radial * axis[:, None], -1, keepdims=True)
        * axis[:, None]
        / np.sum(axis * axis, -1)[:, None, None]
    )
    assert np.mean(np.sum(radial * a.normals[:, 2:], -1) < 0) > 0.9  # inward normals face in


def test_numpy_ray_caster_axis_rays_and_misses():
    """Rays along the axes (zero direction components) on a box: exact exit distances."""
    box = load_mesh(trimesh.creation.box(extents=(1.0, 2.0, 4.0)))
    d = np.concatenate([np.eye(3), -np.eye(3)])
    o = np.tile([0.1, -0.2, 0.3], (6, 1))
    p, faces, hit = cast_rays(box, o, d, engine="numpy")
    assert hit.all()
    half = np.array([0.5, 1.0, 2.0])
    np.testing.assert_allclose(p[np.arange(6), np.tile(np.arange(3), 2)], np.r_[half, -half])
    np.testing.assert_allclose(np.abs(np.sum(box.face_normals[faces] * d, 1)), 1.0)
    # From outside, pointing away: nothing; past min_distance: the far side only.
    _, faces, hit = cast_rays(box, np.tile([0.0, 0.0, 3.0], (1, 1)), [[0.0, 0.0, 1.0]])
    assert not hit.any() and faces[0] == -1
    p, _, hit = cast_rays(box, [[0.0, 0.0, 3.0]], [[0.0, 0.0, -1.0]], min_distance=1.5)
    assert hit.all()
    np.testing.assert_allclose(p[0], [0.0, 0.0, -2.0])
