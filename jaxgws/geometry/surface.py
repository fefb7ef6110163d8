"""Surface geometry for moving contacts on a triangle mesh under ``jit``.

Contacts live on the mesh: a contact is a point ``p`` together with the face that holds it. After an
optimiser step in the tangent plane, :func:`project` brings the point back onto the surface with an
exact closest-point-on-triangle query over a fixed set of *candidate* triangles near the current
face (precomputed once in NumPy by :func:`surface_arrays`), so the whole synthesis loop stays inside
one ``lax.scan``.

Normals vary continuously along the surface: :func:`interpolated_normal` blends the (inward) vertex
normals with the barycentric coordinates of ``p`` in its face, so a gradient with respect to the
contact position also sees how the normal turns.

Every function here handles one point; batch with ``vmap``. Degenerate (zero-area) triangles and
zero-length normals are guarded with the double-``where`` trick: values and gradients stay finite.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree


class SurfaceArrays(NamedTuple):
    """A triangle mesh as arrays, with the candidate neighbourhoods used by :func:`project`.

    Attributes:
      vertices: ``(V, 3)`` vertex positions (m).
      faces: ``(F, 3)`` vertex indices of each triangle.
      vertex_normals: ``(V, 3)`` unit vertex normals pointing **into** the object.
      face_normals: ``(F, 3)`` unit face normals pointing **into** the object.
      candidates: ``(F, K)`` for each face, the faces a projection starting there may land on
        (the face itself first, then its vertex neighbours and nearest faces by centroid).
      edge: ``()`` median edge length (m), the scale of one projection pass.
    """

    vertices: jax.Array
    faces: jax.Array
    vertex_normals: jax.Array
    face_normals: jax.Array
    candidates: jax.Array
    edge: jax.Array


class Projection(NamedTuple):
    """Closest point on the surface.

    Attributes:
      point: ``(3,)`` the closest point found.
      face: ``()`` int, the face that holds it.
      bary: ``(3,)`` its barycentric coordinates in that face.
      distance: ``()`` distance (m) from the query point.
    """

    point: jax.Array
    face: jax.Array
    bary: jax.Array
    distance: jax.Array


def _safe_div(num: jax.Array, den: jax.Array, fallback: float = 0.0) -> jax.Array:
    """``num / den`` where ``den != 0``, else ``fallback``; finite gradients either way."""
    ok = den != 0
    return jnp.where(ok, num / jnp.where(ok, den, 1.0), fallback)


def _segment(p: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """Parameter ``t`` in [0, 1] of the point of segment ``ab`` closest to ``p`` (0 if a == b)."""
    ab = b - a
    return jnp.clip(_safe_div((p - a) @ ab, ab @ ab), 0.0, 1.0)


def closest_point_triangle(p: jax.Array, tri: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Exact closest point of triangle ``tri`` (``(3, 3)``, rows a, b, c) to ``p`` (``(3,)``).

    Branch-free: when the projection of ``p`` onto the triangle's plane falls inside the triangle
    it is the answer; otherwise the closest point lies on the boundary, the nearest of the three
    edges' closest points. Both candidates are computed and the nearer valid one is selected with
    ``where``. Degenerate triangles (repeated or collinear vertices) have no interior candidate
    and reduce exactly to the nearest point of their edges.

    Returns:
      ``(point (3,), bary (3,))`` with ``point = bary @ tri``, ``bary >= 0``, ``sum(bary) = 1``.
    """
    a, b, c = tri[0], tri[1], tri[2]
    zero = jnp.zeros((), tri.dtype)
    t_ab, t_bc, t_ca = _segment(p, a, b), _segment(p, b, c), _segment(p, c, a)
    barys = jnp.stack(
        [
            jnp.stack([1.0 - t_ab, t_ab, zero]),
            jnp.stack([zero, 1.0 - t_bc, t_bc]),
            jnp.stack([t_ca, zero, 1.0 - t_ca]),
        ]
    )
    inner = plane_barycentric(p, tri)
    n = jnp.cross(b - a, c - a)
    scale = jnp.maximum((b - a) @ (b - a), (c - a) @ (c - a))
    flat = n @ n <= 1e-24 * scale * scale
    inside = jnp.all(inner >= 0.0) & ~flat
    points = barys @ tri
    d2 = jnp.sum((points - p) ** 2, axis=-1)
    k = jnp.argmin(d2)
    bary = jnp.where(inside, inner, barys[k])
    return bary @ tri, bary


def plane_barycentric(p: jax.Array, tri: jax.Array) -> jax.Array:
    """``(3,)`` barycentric coordinates of the projection of ``p`` onto the plane of ``tri``.

    Linear (hence smooth) in ``p``; equal to the closest-point barycentrics when ``p`` lies on the
    triangle. Degenerate triangles give ``(1/3, 1/3, 1/3)``.
    """
    a, b, c = tri[0], tri[1], tri[2]
    e0, e1, d = b - a, c - a, p - a
    g00, g01, g11 = e0 @ e0, e0 @ e1, e1 @ e1
    r0, r1 = d @ e0, d @ e1
    det = g00 * g11 - g01 * g01
    ok = det > 1e-30 * jnp.maximum(g00 * g11, 1e-300)
    v = jnp.where(ok, (g11 * r0 - g01 * r1) / jnp.where(ok, det, 1.0), 1.0 / 3.0)
    w = jnp.where(ok, (g00 * r1 - g01 * r0) / jnp.where(ok, det, 1.0), 1.0 / 3.0)
    return jnp.stack([1.0 - v - w, v, w])


def _unit(x: jax.Array, fallback: jax.Array) -> jax.Array:
    sq = jnp.sum(x * x)
    ok = sq > 1e-30
    return jnp.where(ok, x / jnp.sqrt(jnp.where(ok, sq, 1.0)), fallback)


def interpolated_normal(p: jax.Array, face: jax.Array, surf: SurfaceArrays) -> jax.Array:
    """``(3,)`` unit inward normal at ``p`` on ``face``: barycentric blend of the vertex normals.

    Continuous across edges (neighbouring faces share the vertex normals) and differentiable in
    ``p``. Where the blend vanishes (opposed vertex normals) the face normal is returned.
    """
    idx = surf.faces[face]
    tri = surf.vertices[idx]
    bary = plane_barycentric(p, tri)
    return _unit(bary @ surf.vertex_normals[idx], surf.face_normals[face])


def face_normal(p: jax.Array, face: jax.Array, surf: SurfaceArrays) -> jax.Array:
    """``(3,)`` unit inward normal of ``face`` (constant on the face; ``p`` is ignored)."""
    del p
    return surf.face_normals[face]


def project(p: jax.Array, face: jax.Array, surf: SurfaceArrays, *, passes: int = 3) -> Projection:
    """Closest point to ``p`` found by walking over candidate neighbourhoods, starting at ``face``.

    Each pass takes the exact closest point over ``surf.candidates[f]`` of the current face ``f``
    (which holds ``f`` itself, so the distance never grows) and moves to the face it lands on. One
    pass is exact when ``p`` is within about one ring of triangles of ``face``; a few passes follow
    steps of several edge lengths. The synthesis loop clips its steps to ``surf.edge`` and uses
    several passes, so in practice the result is the closest point on the whole mesh.
    """

    def one(state: Projection, _: None) -> tuple[Projection, None]:
        cand = surf.candidates[state.face]
        tris = surf.vertices[surf.faces[cand]]
        points, barys = jax.vmap(closest_point_triangle, in_axes=(None, 0))(p, tris)
        d2 = jnp.sum((points - p) ** 2, axis=-1)
        k = jnp.argmin(d2)
        return Projection(points[k], cand[k], barys[k], jnp.sqrt(d2[k])), None

    dtype = surf.vertices.dtype
    start = Projection(
        jnp.zeros(3, dtype),
        jnp.asarray(face, surf.faces.dtype),
        jnp.zeros(3, dtype),
        jnp.zeros((), dtype),
    )
    state, _ = jax.lax.scan(one, start, None, length=max(int(passes), 1))
    return state


def closest_point_mesh(p: jax.Array, surf: SurfaceArrays) -> Projection:
    """Closest point to ``p`` over every triangle of the mesh (``O(F)``; for tests and set-up)."""
    tris = surf.vertices[surf.faces]
    points, barys = jax.vmap(closest_point_triangle, in_axes=(None, 0))(p, tris)
    d2 = jnp.sum((points - p) ** 2, axis=-1)
    k = jnp.argmin(d2)
    return Projection(points[k], k.astype(surf.faces.dtype), barys[k], jnp.sqrt(d2[k]))


def surface_arrays(mesh: Any, *, k: int = 32, dtype: Any = None) -> SurfaceArrays:
    """Build :class:`SurfaceArrays` (NumPy, outside jit) from a mesh.

    Args:
      mesh: an object with ``vertices``, ``faces``, ``vertex_normals`` and ``face_normals``
        (outward, as trimesh and :class:`jaxgws.geometry.mesh.ObjectMesh` give them).
      k: candidates per face: the face itself, every face sharing a vertex with it, then the
        nearest faces by centroid, ``k`` in all (the vertex ring is kept even if longer than ``k``
        would allow, so ``K >= k``).
      dtype: float dtype of the arrays (default: JAX's default float).
    """
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError("mesh must have vertices (V, 3) and faces (F, 3)")
    if len(faces) == 0:
        raise ValueError("mesh has no faces")
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    n_faces = len(faces)
    vn = -np.asarray(mesh.vertex_normals, dtype=np.float64)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-300)
    fn = -np.asarray(mesh.face_normals, dtype=np.float64)
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)

    tris = vertices[faces]
    centroids = tris.mean(axis=1)
    # Vertex ring of each face: faces sharing at least one vertex.
    vert_faces: list[list[int]] = [[] for _ in range(len(vertices))]
    for f, row in enumerate(faces):
        for v in row:
            vert_faces[v].append(f)
    rings = [sorted({g for v in row for g in vert_faces[v]} - {f}) for f, row in enumerate(faces)]
    width = max(k, 1 + max(len(r) for r in rings))
    k_near = min(width, n_faces)
    _, near = cKDTree(centroids).query(centroids, k=k_near)
    near = np.asarray(near).reshape(n_faces, k_near)
    cand = np.empty((n_faces, width), dtype=np.int64)
    for f in range(n_faces):
        row = [f, *rings[f]]
        seen = set(row)
        for g in near[f]:
            if len(row) >= width:
                break
            if int(g) not in seen:
                row.append(int(g))
                seen.add(int(g))
        cand[f] = row + [f] * (width - len(row))
    edges = np.linalg.norm(tris - np.roll(tris, 1, axis=1), axis=2)
    dtype = jnp.result_type(float) if dtype is None else dtype
    return SurfaceArrays(
        vertices=jnp.asarray(vertices, dtype=dtype),
        faces=jnp.asarray(faces, dtype=jnp.int32),
        vertex_normals=jnp.asarray(vn, dtype=dtype),
        face_normals=jnp.asarray(fn, dtype=dtype),
        candidates=jnp.asarray(cand, dtype=jnp.int32),
        edge=jnp.asarray(float(np.median(edges)), dtype=dtype),
    )
