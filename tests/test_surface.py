"""Surface geometry: exact closest points on triangles, projection, interpolated normals."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxgws.geometry.mesh import load_mesh
from jaxgws.geometry.surface import (
    closest_point_mesh,
    closest_point_triangle,
    interpolated_normal,
    plane_barycentric,
    project,
    surface_arrays,
)


def brute_closest(mesh_tm: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """Exact closest distances by testing every triangle (trimesh's per-triangle routine).

    ``trimesh.proximity.closest_point`` is not used as the reference: its candidate search can
    miss the nearest triangle (seen on the banana, 3e-5 m too far).
    """
    tris = mesh_tm.triangles
    out = np.empty(len(points))
    for i, p in enumerate(points):
        q = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(tris), axis=0))
        out[i] = np.linalg.norm(q - p, axis=1).min()
    return out


@pytest.fixture(scope="module")
def banana():
    mesh = load_mesh("011_banana")
    return mesh, surface_arrays(mesh)


def test_closest_point_triangle_matches_trimesh():
    rng = np.random.default_rng(0)
    tris = rng.normal(size=(500, 3, 3))
    pts = rng.normal(size=(500, 3)) * 1.5
    cp, bary = jax.jit(jax.vmap(closest_point_triangle))(jnp.asarray(pts), jnp.asarray(tris))
    ref = trimesh.triangles.closest_point(tris, pts)
    np.testing.assert_allclose(np.asarray(cp), ref, atol=1e-12)
    bary = np.asarray(bary)
    assert np.all(bary >= -1e-12)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("kj,kjd->kd", bary, tris), np.asarray(cp), atol=1e-12)


def test_closest_point_every_region():
    tri = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    cases = {
        (-1.0, -1.0, 0.5): (0.0, 0.0, 0.0),  # vertex a
        (2.0, -0.5, -0.3): (1.0, 0.0, 0.0),  # vertex b
        (-0.2, 3.0, 1.0): (0.0, 1.0, 0.0),  # vertex c
        (0.5, -1.0, 0.2): (0.5, 0.0, 0.0),  # edge ab
        (-1.0, 0.5, 0.0): (0.0, 0.5, 0.0),  # edge ac
        (1.0, 1.0, 0.7): (0.5, 0.5, 0.0),  # edge bc
        (0.2, 0.3, -0.4): (0.2, 0.3, 0.0),  # interior
    }
    cpt = jax.jit(closest_point_triangle)
    for p, want in cases.items():
        got, _ = cpt(jnp.array(p), tri)
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-14)


@pytest.mark.parametrize(
    "tri",
    [
        [[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0]],  # a point
        [[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]],  # repeated vertex
        [[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]],  # collinear
    ],
)
def test_degenerate_triangles_finite_values_and_gradients(tri):
    tri = jnp.asarray(tri)
    p = jnp.array([0.3, 0.4, 0.5])
    cp, bary = jax.jit(closest_point_triangle)(p, tri)
    assert np.all(np.isfinite(np.asarray(cp))) and np.all(np.isfinite(np.asarray(bary)))
    # The answer is still a point of the (degenerate) triangle at the right distance.
    seg = np.asarray(tri)
    ts = np.linspace(0, 1, 2001)[:, None]
    dense = np.concatenate([seg[0] + ts * (seg[1] - seg[0]), seg[0] + ts * (seg[2] - seg[0])])
    best = np.linalg.norm(dense - np.asarray(p), axis=1).min()
    assert np.linalg.norm(np.asarray(cp - p)) <= best + 1e-3
    g = jax.jit(jax.grad(lambda q: jnp.sum(closest_point_triangle(q, tri)[0] ** 2)))(p)
    gt = jax.jit(jax.grad(lambda t: jnp.sum(closest_point_triangle(p, t)[0] ** 2)))(tri)
    assert np.all(np.isfinite(np.asarray(g))) and np.all(np.isfinite(np.asarray(gt)))
    b = jax.jit(plane_barycentric)(p, tri)
    assert np.all(np.isfinite(np.asarray(b)))
    gb = jax.jit(jax.grad(lambda q: jnp.sum(plane_barycentric(q, tri) ** 2)))(p)
    assert np.all(np.isfinite(np.asarray(gb)))


def test_gradient_finite_on_region_boundaries():
    tri = jnp.array([[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0]])
    grad = jax.jit(jax.grad(lambda q: jnp.sum(closest_point_triangle(q, tri)[0])))
    for p in ([0.0, 0.0, 0.0], [1.0, 0.0, 0.3], [0.5, 0.5, 0.0], [0.5, 0.0, 1.0]):
        g = grad(jnp.asarray(p))
        assert np.all(np.isfinite(np.asarray(g)))


def test_project_matches_brute_force_on_banana(banana):
    mesh, surf = banana
    rng = np.random.default_rng(1)
    faces = rng.integers(0, len(mesh.faces), size=40)
    tri = mesh.triangles[faces]
    w = rng.dirichlet(np.ones(3), size=40)
    start = np.einsum("kj,kjd->kd", w, tri)
    # Steps of up to one median edge length, in any direction (off the surface too).
    step = rng.normal(size=start.shape)
    step *= (rng.uniform(0, 1, 40) * float(surf.edge) / np.linalg.norm(step, axis=1))[:, None]
    query = start + step
    proj = jax.jit(jax.vmap(project, in_axes=(0, 0, None)))(
        jnp.asarray(query), jnp.asarray(faces), surf
    )
    ref = brute_closest(mesh.trimesh, query)
    np.testing.assert_allclose(np.asarray(proj.distance), ref, atol=1e-12)
    # The returned point lies on the returned face, at the returned barycentrics.
    on = np.einsum("kj,kjd->kd", np.asarray(proj.bary), mesh.triangles[np.asarray(proj.face)])
    np.testing.assert_allclose(on, np.asarray(proj.point), atol=1e-12)
    # The all-faces search agrees.
    full = jax.jit(jax.vmap(closest_point_mesh, in_axes=(0, None)))(jnp.asarray(query[:5]), surf)
    np.testing.assert_allclose(np.asarray(full.distance), ref[:5], atol=1e-12)


def test_project_vmap_matches_loop(banana):
    mesh, surf = banana
    rng = np.random.default_rng(2)
    faces = rng.integers(0, len(mesh.faces), size=6)
    query = mesh.triangles[faces].mean(axis=1) + 1e-4 * rng.normal(size=(6, 3))
    batched = jax.jit(jax.vmap(project, in_axes=(0, 0, None)))(
        jnp.asarray(query), jnp.asarray(faces), surf
    )
    single = jax.jit(project)
    for k in range(6):
        one = single(jnp.asarray(query[k]), jnp.asarray(faces[k]), surf)
        np.testing.assert_allclose(np.asarray(one.point), np.asarray(batched.point[k]), atol=0)
        assert int(one.face) == int(batched.face[k])


def test_interpolated_normals_on_sphere_are_radial_and_continuous():
    tm = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    surf = surface_arrays(tm)
    rng = np.random.default_rng(3)
    faces = rng.integers(0, len(tm.faces), size=50)
    w = rng.dirichlet(np.ones(3), size=50)
    pts = np.einsum("kj,kjd->kd", w, tm.triangles[faces])
    nrm = jax.jit(jax.vmap(interpolated_normal, in_axes=(0, 0, None)))(
        jnp.asarray(pts), jnp.asarray(faces), surf
    )
    nrm = np.asarray(nrm)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    inward = -pts / np.linalg.norm(pts, axis=1, keepdims=True)
    assert np.min(np.sum(nrm * inward, axis=1)) > 0.999  # radial up to the facets' error
    # Continuity: the midpoint of a shared edge gets the same normal from both faces.
    edge = tm.face_adjacency_edges[0]
    f0, f1 = tm.face_adjacency[0]
    mid = jnp.asarray(tm.vertices[edge].mean(axis=0))
    normal = jax.jit(interpolated_normal)
    n0 = normal(mid, jnp.asarray(f0), surf)
    n1 = normal(mid, jnp.asarray(f1), surf)
    np.testing.assert_allclose(np.asarray(n0), np.asarray(n1), atol=1e-12)
    # The normal's gradient with respect to the point exists and is finite.
    jac = jax.jit(jax.jacfwd(interpolated_normal))(jnp.asarray(pts[0]), jnp.asarray(faces[0]), surf)
    assert np.all(np.isfinite(np.asarray(jac))) and np.abs(np.asarray(jac)).max() > 0


def test_surface_arrays_candidates_hold_vertex_ring():
    tm = trimesh.creation.box(extents=(0.1, 0.2, 0.3))
    surf = surface_arrays(tm, k=4)
    cand = np.asarray(surf.candidates)
    assert cand.shape[0] == len(tm.faces) and cand.shape[1] >= 4
    for f, row in enumerate(tm.faces):
        ring = {g for g in range(len(tm.faces)) if set(tm.faces[g]) & set(row)}
        assert ring <= set(cand[f].tolist())
        assert cand[f, 0] == f
    # Inward normals.
    np.testing.assert_allclose(np.asarray(surf.face_normals), -tm.face_normals, atol=1e-12)
    with pytest.raises(ValueError):
        surface_arrays(tm, k=0)
