"""Candidate grasps on a mesh surface: batched, seeded NumPy samplers (run outside ``jit``).

Two samplers:

- ``"uniform"``: every contact is an independent area-uniform surface point (the seed paper's
  protocol). Cheap, but on most objects only a small fraction of such grasps is force closure.
- ``"antipodal"``: normal-aware. The first contact is area-uniform; the second is where a ray cast
  from it into the object, along the inward normal tilted at random inside the friction cone, leaves
  the object again, and the pair is kept only when that line also lies in the second contact's
  friction cone (a few redraws, then the last hit is kept). Contacts 3..n are spread evenly in angle
  (random phase) around the axis of the pair: rays cast from outside toward points on the pair's
  chord. Far more of these grasps are force closure.

Normals are returned pointing **into** the object, as everywhere in jaxgws.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxgws.geometry.mesh import ObjectMesh
from jaxgws.geometry.rays import cast_rays
from jaxgws.grasp import check_option

METHODS = ("uniform", "antipodal")
NORMAL_KINDS = ("face", "vertex")

# Redraws of the first contact and the cone direction before a pair is kept as it is.
_ANTIPODAL_TRIES = 6


class SampledGrasps(NamedTuple):
    """Candidate grasps with ``count`` grasps of ``n`` contacts.

    Attributes:
      contacts: ``(count, n, 3)`` contact points on the surface (m).
      normals: ``(count, n, 3)`` unit normals pointing into the object.
      faces: ``(count, n)`` int64 index of the face each contact lies on.
    """

    contacts: np.ndarray
    normals: np.ndarray
    faces: np.ndarray


def sample_surface(
    mesh: ObjectMesh, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-uniform surface points ``(count, 3)`` and their faces ``(count,)``."""
    cdf = np.cumsum(mesh.face_areas)
    faces = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    faces = np.minimum(faces, len(cdf) - 1).astype(np.int64)
    # Square-root warp of two uniforms: uniform barycentric coordinates on a triangle.
    r1 = np.sqrt(rng.random(count))
    r2 = rng.random(count)
    tri = mesh.triangles[faces]
    points = (
        (1.0 - r1)[:, None] * tri[:, 0]
        + (r1 * (1.0 - r2))[:, None] * tri[:, 1]
        + (r1 * r2)[:, None] * tri[:, 2]
    )
    return points, faces


def barycentric_normals(mesh: ObjectMesh, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Outward unit normals ``(..., 3)`` interpolated from the vertex normals at ``points``.

    Args:
      faces: ``(...)`` face index of each point.
      points: ``(..., 3)`` points on (or near: they are projected onto the face plane) those faces.
    """
    faces = np.asarray(faces, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    tri = mesh.triangles[faces]
    e1 = tri[..., 1, :] - tri[..., 0, :]
    e2 = tri[..., 2, :] - tri[..., 0, :]
    d = points - tri[..., 0, :]
    # Least-squares barycentric coordinates (the Gram system of the two edges).
    g11 = np.sum(e1 * e1, -1)
    g12 = np.sum(e1 * e2, -1)
    g22 = np.sum(e2 * e2, -1)
    b1 = np.sum(d * e1, -1)
    b2 = np.sum(d * e2, -1)
    det = g11 * g22 - g12 * g12
    safe = np.where(np.abs(det) > 0, det, 1.0)
    v = np.where(np.abs(det) > 0, (g22 * b1 - g12 * b2) / safe, 1.0 / 3.0)
    w = np.where(np.abs(det) > 0, (g11 * b2 - g12 * b1) / safe, 1.0 / 3.0)
    weights = np.clip(np.stack([1.0 - v - w, v, w], axis=-1), 0.0, 1.0)
    normals = np.sum(weights[..., None] * mesh.vertex_normals[mesh.faces[faces]], axis=-2)
    size = np.linalg.norm(normals, axis=-1, keepdims=True)
    # Opposite vertex normals can cancel on very sharp edges: use the face normal there.
    ok = size > 1e-9
    return np.where(ok, normals / np.where(ok, size, 1.0), mesh.face_normals[faces])


def _outward_normals(mesh: ObjectMesh, faces: np.ndarray, points: np.ndarray, kind: str):
    if kind == "face":
        return mesh.face_normals[faces]
    return barycentric_normals(mesh, faces, points)


def perpendiculars(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(k, 3)`` completing unit ``axis`` ``(k, 3)`` to an orthonormal frame."""
    pick = np.where(np.abs(axis[:, :1]) < 0.6, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(axis, pick)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(axis, e1)


def _cone_directions(axis: np.ndarray, half_angle: float, rng: np.random.Generator) -> np.ndarray:
    """Unit directions ``(k, 3)``, uniform in solid angle, within ``half_angle`` of ``axis``."""
    k = len(axis)
    cos_t = 1.0 - rng.random(k) * (1.0 - np.cos(half_angle))
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - cos_t**2))
    phi = rng.random(k) * 2.0 * np.pi
    e1, e2 = perpendiculars(axis)
    tilt = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    return cos_t[:, None] * axis + sin_t[:, None] * tilt


def _antipodal_pairs(mesh, count, normals, mu, rng, engine):
    """First two contacts of each grasp: points, outward normals, faces, ``(count, 2, ...)``."""
    half_angle = float(np.arctan(mu))
    eps = 1e-6 * mesh.length
    p = np.zeros((count, 2, 3))
    nrm = np.zeros((count, 2, 3))
    f = np.zeros((count, 2), dtype=np.int64)
    todo = np.arange(count)
    for attempt in range(_ANTIPODAL_TRIES):
        k = len(todo)
        p0, f0 = sample_surface(mesh, k, rng)
        n0 = _outward_normals(mesh, f0, p0, normals)
        d = _cone_directions(-n0, half_angle, rng)
        p1, f1, hit = cast_rays(mesh, p0, d, min_distance=eps, engine=engine)
        n1 = _outward_normals(mesh, np.maximum(f1, 0), p1, normals)
        # The chord must lie in the second friction cone too (its inward normal is -n1).
        good = hit & (np.sum(d * n1, axis=1) >= np.cos(half_angle))
        last = attempt == _ANTIPODAL_TRIES - 1
        keep = good | (hit & last)
        idx = todo[keep]
        p[idx, 0], p[idx, 1] = p0[keep], p1[keep]
        nrm[idx, 0], nrm[idx, 1] = n0[keep], n1[keep]
        f[idx, 0], f[idx, 1] = f0[keep], f1[keep]
        todo = todo[~keep]
        if len(todo) == 0:
            break
    if len(todo):  # rays that never hit anything (open or degenerate meshes): uniform points
        pts, fs = sample_surface(mesh, 2 * len(todo), rng)
        p[todo] = pts.reshape(-1, 2, 3)
        f[todo] = fs.reshape(-1, 2)
        nrm[todo] = _outward_normals(mesh, f[todo], p[todo], normals)
    return p, nrm, f


def _spread_contacts(mesh, pairs, extra, normals, rng, engine):
    """``extra`` contacts per grasp around the pair's axis: ``(count, extra, ...)`` arrays."""
    count = len(pairs)
    axis = pairs[:, 1] - pairs[:, 0]
    size = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.where(size > 0, axis / np.where(size > 0, size, 1.0), [[0.0, 0.0, 1.0]])
    e1, e2 = perpendiculars(axis)
    phase = rng.random((count, 1)) * 2.0 * np.pi
    theta = phase + 2.0 * np.pi * np.arange(extra)[None, :] / extra
    out = (np.cos(theta)[..., None] * e1[:, None] + np.sin(theta)[..., None] * e2[:, None]).reshape(
        -1, 3
    )
    # Aim at interior points of the chord (it lies inside the object) from well outside.
    t = rng.uniform(0.3, 0.7, size=(count, extra, 1))
    target = (pairs[:, None, 0] + t * (pairs[:, None, 1] - pairs[:, None, 0])).reshape(-1, 3)
    reach = 2.0 * float(np.linalg.norm(np.ptp(mesh.vertices, axis=0))) + 1e-9
    pts, fs, hit = cast_rays(mesh, target + reach * out, -out, engine=engine)
    if not np.all(hit):
        miss = ~hit
        pts[miss], fs[miss] = sample_surface(mesh, int(miss.sum()), rng)
    nrm = _outward_normals(mesh, fs, pts, normals)
    return pts.reshape(count, extra, 3), nrm.reshape(count, extra, 3), fs.reshape(count, extra)


def sample_grasps(
    mesh: ObjectMesh,
    n_contacts: int,
    count: int,
    *,
    method: str = "uniform",
    normals: str = "face",
    seed: int | np.random.Generator = 0,
    mu: float = 0.3,
    engine: str = "auto",
) -> SampledGrasps:
    """Sample ``count`` candidate grasps of ``n_contacts`` contacts on ``mesh``.

    Args:
      method: ``"uniform"`` or ``"antipodal"`` (see the module docstring).
      normals: ``"face"`` (the flat face normal) or ``"vertex"`` (vertex normals interpolated at the
        point, :func:`barycentric_normals`).
      seed: seed of ``np.random.default_rng`` (or a Generator); equal seeds give equal grasps.
      mu: friction coefficient the antipodal sampler aims for (cone half-angle ``arctan(mu)``).
      engine: ray casting engine of the antipodal sampler, see :func:`cast_rays`.

    Returns:
      :class:`SampledGrasps` with inward unit normals.
    """
    check_option("method", method, METHODS)
    check_option("normals", normals, NORMAL_KINDS)
    if int(n_contacts) != n_contacts or n_contacts < 1:
        raise ValueError(f"n_contacts must be a positive integer, got {n_contacts!r}")
    if int(count) != count or count < 0:
        raise ValueError(f"count must be a non-negative integer, got {count!r}")
    if not mu > 0:
        raise ValueError(f"mu must be > 0, got {mu!r}")
    n_contacts, count = int(n_contacts), int(count)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)

    if method == "uniform" or n_contacts == 1:
        pts, fs = sample_surface(mesh, count * n_contacts, rng)
        nrm = _outward_normals(mesh, fs, pts, normals)
        contacts = pts.reshape(count, n_contacts, 3)
        outward = nrm.reshape(count, n_contacts, 3)
        faces = fs.reshape(count, n_contacts)
    else:
        contacts, outward, faces = _antipodal_pairs(mesh, count, normals, mu, rng, engine)
        if n_contacts > 2:
            more = _spread_contacts(mesh, contacts, n_contacts - 2, normals, rng, engine)
            contacts = np.concatenate([contacts, more[0]], axis=1)
            outward = np.concatenate([outward, more[1]], axis=1)
            faces = np.concatenate([faces, more[2]], axis=1)
    return SampledGrasps(contacts=contacts, normals=-outward, faces=faces.astype(np.int64))
