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

import weakref
from typing import NamedTuple

import numpy as np

from jaxgws.geometry.mesh import ObjectMesh

METHODS = ("uniform", "antipodal")
NORMAL_KINDS = ("face", "vertex")
RAY_ENGINES = ("auto", "trimesh", "numpy")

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


def _check(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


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


def _perpendiculars(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    e1, e2 = _perpendiculars(axis)
    tilt = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    return cos_t[:, None] * axis + sin_t[:, None] * tilt


_LEAF = 4  # faces per leaf box of the NumPy ray caster's tree
_FANOUT = 4  # child boxes per inner box
_RAY_CHUNK = 4096  # rays traversed together: bounds the (ray, box) pair arrays
_trees: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class _BoxTree(NamedTuple):
    """Axis-aligned box tree over a mesh's faces, for the NumPy ray caster.

    Faces are ordered along a Morton (Z-order) curve of their centroids and cut into leaves of
    ``_LEAF`` faces; every ``_FANOUT`` consecutive boxes of a level get one parent box. Children
    are stored with their parent (level ``l`` row ``j`` holds the children of box ``j`` of level
    ``l - 1``; level 0 holds the root's), so a traversal gathers contiguous blocks. Missing
    children and faces are NaN: every comparison with them is false, so nothing hits them.

    Attributes:
      lo, hi: per level, root first, ``(N_l, 3, _FANOUT)`` corners of the child boxes (axis
        before child: a slab test reads contiguous rows); box ``(j, :, c)`` of level ``l`` is row
        ``j * _FANOUT + c`` of level ``l + 1``, or leaf ``j * _FANOUT + c`` after the last level.
      tri: ``(leaves, 9, _LEAF)`` each face as vertex ``a`` and edges ``b - a``, ``c - a``.
      face: ``(leaves, _LEAF)`` face index of each leaf slot (-1 where there is none).
    """

    lo: tuple[np.ndarray, ...]
    hi: tuple[np.ndarray, ...]
    tri: np.ndarray
    face: np.ndarray


def _blocks(x: np.ndarray, size: int) -> np.ndarray:
    """``(N, ...)`` rows as ``(ceil(N / size), size, ...)`` blocks, the last one padded with NaN."""
    fill = np.full(((-len(x)) % size, *x.shape[1:]), np.nan)
    return np.concatenate([x, fill]).reshape(-1, size, *x.shape[1:])


def _box_tree(mesh: ObjectMesh) -> _BoxTree:
    """The mesh's :class:`_BoxTree`, built once per mesh and cached."""
    if mesh in _trees:
        return _trees[mesh]
    tri = mesh.triangles
    cen = tri.mean(axis=1)
    lo, hi = cen.min(axis=0), cen.max(axis=0)
    cells = ((cen - lo) / np.maximum(hi - lo, 1e-300) * 1023).astype(np.int64)
    code = np.zeros(len(cen), dtype=np.int64)
    for bit in range(10):  # interleave the bits of the three cell coordinates
        for k in range(3):
            code |= ((cells[:, k] >> bit) & 1) << (3 * bit + k)
    order = np.argsort(code, kind="stable")
    t = tri[order]
    slots = _blocks(np.concatenate([t[:, 0], t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]], 1), _LEAF)
    slots = np.ascontiguousarray(slots.transpose(0, 2, 1))
    face = np.concatenate([order, np.full((-len(order)) % _LEAF, -1)]).reshape(-1, _LEAF)
    # Boxes grow by a hair so that rounding never loses a hit on a face lying in a box's side.
    pad = 1e-9 * float(np.max(np.ptp(mesh.vertices, axis=0))) + 1e-300
    corners = _blocks(t, _LEAF).reshape(len(face), -1, 3)  # NaN-padded: use nanmin/nanmax
    lo, hi = np.nanmin(corners, axis=1) - pad, np.nanmax(corners, axis=1) + pad
    los, his = [], []
    while True:
        lo, hi = _blocks(lo, _FANOUT), _blocks(hi, _FANOUT)
        los.append(np.ascontiguousarray(lo.transpose(0, 2, 1)))
        his.append(np.ascontiguousarray(hi.transpose(0, 2, 1)))
        if len(lo) == 1:
            break
        lo, hi = np.nanmin(lo, axis=1), np.nanmax(hi, axis=1)  # a block has >= 1 real box
    tree = _BoxTree(tuple(reversed(los)), tuple(reversed(his)), slots, face)
    _trees[mesh] = tree
    return tree


def _slab(lo, hi, o, inv, min_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each ray ``o + t d`` (``inv = 1 / d``) enters its boxes, and whether it meets them.

    Args:
      lo, hi: ``(P, 3, C)`` corners of ``C`` boxes per ray; o, inv: ``(P, 3, 1)``.

    Returns:
      ``(near, hit)``, ``(P, C)`` each: the entry ``t`` (at least ``min_distance``) and whether
      the ray is inside the box for some ``t >= min_distance`` (false for NaN boxes).
    """
    t1 = (lo - o) * inv
    t2 = (hi - o) * inv
    enter, leave = np.minimum(t1, t2), np.maximum(t1, t2)
    near = np.maximum(np.maximum(enter[:, 0], enter[:, 1]), np.maximum(enter[:, 2], min_distance))
    return near, np.minimum(np.minimum(leave[:, 0], leave[:, 1]), leave[:, 2]) >= near


def _leaf_hits(tree: _BoxTree, o, d, leaf, min_distance: float):
    """Moller-Trumbore on the faces of each (ray, leaf) pair: nearest ``t`` and slot, ``(P,)``.

    Args:
      o, d: ``(P, 3)`` the pair's ray; leaf: ``(P,)``. Pairs without a hit get ``t = inf``.
    """
    t = tree.tri[leaf]  # (P, 9, _LEAF)
    a, e1, e2 = t[:, 0:3], t[:, 3:6], t[:, 6:9]
    dx, dy, dz = d[:, 0, None], d[:, 1, None], d[:, 2, None]
    tv = o[:, :, None] - a
    # p = d x e2 and q = tv x e1, each used twice.
    px, py, pz = (
        dy * e2[:, 2] - dz * e2[:, 1],
        dz * e2[:, 0] - dx * e2[:, 2],
        dx * e2[:, 1] - dy * e2[:, 0],
    )
    qx = tv[:, 1] * e1[:, 2] - tv[:, 2] * e1[:, 1]
    qy = tv[:, 2] * e1[:, 0] - tv[:, 0] * e1[:, 2]
    qz = tv[:, 0] * e1[:, 1] - tv[:, 1] * e1[:, 0]
    det = px * e1[:, 0] + py * e1[:, 1] + pz * e1[:, 2]
    ok = np.abs(det) > 1e-300  # false for NaN (missing) faces
    inv_det = 1.0 / np.where(ok, det, 1.0)
    u = (px * tv[:, 0] + py * tv[:, 1] + pz * tv[:, 2]) * inv_det
    v = (qx * dx + qy * dy + qz * dz) * inv_det
    tt = (qx * e2[:, 0] + qy * e2[:, 1] + qz * e2[:, 2]) * inv_det
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > min_distance)
    tt = np.where(hit, tt, np.inf)
    k = np.argmin(tt, axis=1)
    return np.take_along_axis(tt, k[:, None], 1)[:, 0], leaf * _LEAF + k


def _leaves_crossed(tree: _BoxTree, o, d, min_distance: float):
    """Every (ray, leaf) pair whose box the ray enters, ``(ray, leaf, entry t)``, ``(P,)`` each."""
    inv = 1.0 / np.where(np.abs(d) > 1e-300, d, 1e-300)
    ray = np.arange(len(o))
    box = np.zeros(len(o), dtype=np.int64)
    for lo, hi in zip(tree.lo, tree.hi, strict=True):
        near, hit = _slab(lo[box], hi[box], o[ray][..., None], inv[ray][..., None], min_distance)
        pair, child = np.nonzero(hit)
        ray, box, near = ray[pair], box[pair] * _FANOUT + child, near[pair, child]
    return ray, box, near


def _hits_numpy(mesh: ObjectMesh, origins: np.ndarray, directions: np.ndarray, min_distance: float):
    """Nearest hit (distance, face) per ray; pure NumPy, no optional dependency.

    All rays of a chunk descend the box tree together, one level at a time, keeping the
    (ray, box) pairs whose slab test passes. Each ray's leaves are then tested nearest box first,
    in rounds of 1, 2, 4, ... leaves per ray, and a ray stops once its nearest hit comes before
    its next leaf's box: the exact Moller-Trumbore test runs on the faces of the first few leaves
    a ray enters, not on all that it passes through.
    """
    tree = _box_tree(mesh)
    dist = np.full(len(origins), np.inf)
    slot = np.full(len(origins), -1, dtype=np.int64)
    for s in range(0, len(origins), _RAY_CHUNK):
        o, d = origins[s : s + _RAY_CHUNK], directions[s : s + _RAY_CHUNK]
        ray, leaf, near = _leaves_crossed(tree, o, d, min_distance)
        order = np.lexsort((near, ray))  # each ray's leaves, nearest entry first
        ray, leaf, near = ray[order], leaf[order], near[order]
        rank = np.arange(len(ray)) - np.searchsorted(ray, ray)
        best = dist[s : s + len(o)]  # views: filled in place
        found = slot[s : s + len(o)]
        start, width = 0, 1
        while True:
            now = np.nonzero((rank >= start) & (rank < start + width) & (near < best[ray]))[0]
            if len(now) == 0:
                break
            r = ray[now]
            t, sl = _leaf_hits(tree, o[r], d[r], leaf[now], min_distance)
            # Pairs are sorted by ray: the nearest hit of each ray's run of pairs this round.
            head = np.r_[True, r[1:] != r[:-1]]
            run = np.cumsum(head) - 1
            tmin = np.minimum.reduceat(t, np.flatnonzero(head))
            win = np.flatnonzero(t == tmin[run])
            win = win[np.unique(run[win], return_index=True)[1]]
            rows = r[win]
            closer = t[win] < best[rows]
            best[rows[closer]] = t[win][closer]
            found[rows[closer]] = sl[win][closer]
            start, width = start + width, 2 * width
    face = np.where(slot >= 0, tree.face.ravel()[np.maximum(slot, 0)], -1)
    return dist, face


def _hits_trimesh(mesh: ObjectMesh, origins: np.ndarray, directions: np.ndarray, min_distance):
    tri_idx, ray_idx, loc = mesh.trimesh.ray.intersects_id(
        origins, directions, multiple_hits=True, return_locations=True
    )
    dist = np.full(len(origins), np.inf)
    face = np.full(len(origins), -1, dtype=np.int64)
    if len(ray_idx) == 0:
        return dist, face
    t = np.sum((loc - origins[ray_idx]) * directions[ray_idx], axis=1)
    keep = t > min_distance
    t, ray_idx, tri_idx = t[keep], ray_idx[keep], tri_idx[keep]
    order = np.lexsort((t, ray_idx))  # by ray, nearest first
    first = np.unique(ray_idx[order], return_index=True)[1]
    sel = order[first]
    dist[ray_idx[sel]] = t[sel]
    face[ray_idx[sel]] = tri_idx[sel]
    return dist, face


def cast_rays(
    mesh: ObjectMesh,
    origins: np.ndarray,
    directions: np.ndarray,
    *,
    min_distance: float = 0.0,
    engine: str = "auto",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """First surface hit of each ray farther than ``min_distance`` along it.

    Args:
      origins, directions: ``(k, 3)``; directions must be unit.
      engine: ``"trimesh"`` (its ray intersector: embree when installed, else rtree), ``"numpy"``
        (a box tree traversed by all rays at once, no optional dependency) or ``"auto"``:
        trimesh when embree is installed, else numpy, which is much faster than trimesh's rtree
        path on YCB meshes (rtree queries with the ray's bounding box return hundreds of faces
        per ray).

    Returns:
      ``(points (k, 3), faces (k,), hit (k,) bool)``; rays that hit nothing have ``faces = -1``
      and ``points = origins``.
    """
    _check("engine", engine, RAY_ENGINES)
    origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if len(origins) == 0:
        return origins.copy(), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)
    if engine == "auto":
        import trimesh.ray

        engine = "trimesh" if trimesh.ray.has_embree else "numpy"
    find = _hits_trimesh if engine == "trimesh" else _hits_numpy
    dist, face = find(mesh, origins, directions, min_distance)
    hit = face >= 0
    points = origins + np.where(hit, dist, 0.0)[:, None] * directions
    return points, face, hit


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
    e1, e2 = _perpendiculars(axis)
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
    _check("method", method, METHODS)
    _check("normals", normals, NORMAL_KINDS)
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
