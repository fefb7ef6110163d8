"""Ray casting on a mesh: the first surface hit of each ray, for the antipodal sampler.

Two engines: trimesh's intersector (fast with embree), and a NumPy box tree that all rays of a
chunk descend together, which needs no optional dependency.
"""

from __future__ import annotations

import weakref
from typing import NamedTuple

import numpy as np

from jaxgws.geometry.mesh import ObjectMesh
from jaxgws.grasp import check_option

RAY_ENGINES = ("auto", "trimesh", "numpy")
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
    check_option("engine", engine, RAY_ENGINES)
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
