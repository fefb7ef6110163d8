"""The object's signed distance, nearest surface point and inward normal, as a jitted field.

Built once per mesh (NumPy/SciPy and one jitted pass, outside the loop): on a regular grid around
the object every node stores its exact signed distance (m, negative inside), the nearest surface
point and the mesh's inward normal there (barycentric blend of the vertex normals). Under ``jit``
:func:`query` interpolates the three trilinearly, so values and gradients are finite everywhere;
outside the grid the point is clamped onto it and the remaining distance added. :func:`exact_query`
answers the same question exactly (closest point over the nearest faces) for set-up and re-scoring.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from jaxgws.geometry.surface import closest_point_triangle


class Field(NamedTuple):
    """A grid field of one mesh.

    Attributes:
      origin: ``(3,)`` position (m) of grid node ``(0, 0, 0)``.
      spacing: ``(3,)`` node spacing (m) along each axis.
      table: ``(X, Y, Z, 7)`` per node: signed distance (m), nearest point ``(3,)``, inward unit
        normal at it ``(3,)``.
    """

    origin: jax.Array
    spacing: jax.Array
    table: jax.Array


class Nearest(NamedTuple):
    """Signed distance ``(...)`` (m, < 0 inside), nearest surface point ``(..., 3)`` and unit
    inward normal ``(..., 3)`` of a batch of query points ``(..., 3)``."""

    distance: jax.Array
    point: jax.Array
    normal: jax.Array


def _unit_rows(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-300)


@jax.jit
def _closest_among(points: jax.Array, tris: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Closest of ``k`` candidate triangles ``(N, k, 3, 3)`` to each point ``(N, 3)``."""
    pts, bary = jax.vmap(jax.vmap(closest_point_triangle, in_axes=(None, 0)))(points, tris)
    d2 = jnp.sum((pts - points[:, None, :]) ** 2, axis=-1)
    best = jnp.argmin(d2, axis=1)
    rows = jnp.arange(points.shape[0])
    return pts[rows, best], bary[rows, best], best


def exact_query(mesh: Any, points: np.ndarray, candidates: int = 8, chunk: int = 16384) -> Nearest:
    """Exact nearest point over the ``candidates`` faces with the nearest centroids (NumPy out).

    ``mesh`` has ``vertices``, ``faces`` and outward ``vertex_normals`` (``jaxgws.load_mesh``).
    The sign is that of ``(x - p) . n(p)``, ``n`` the blended outward vertex normal at ``p``.
    """
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.faces, np.int64)
    vnormals = _unit_rows(np.asarray(mesh.vertex_normals, np.float64))
    tris = vertices[faces]
    tree = cKDTree(tris.mean(axis=1))
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    k = min(candidates, len(faces))
    out_d, out_p, out_n = [], [], []
    for start in range(0, len(pts), chunk):
        block = pts[start : start + chunk]
        _, near = tree.query(block, k=k, workers=-1)
        near = np.asarray(near).reshape(len(block), k)
        p, bary, best = (np.asarray(a) for a in _closest_among(block, tris[near]))
        face = faces[near[np.arange(len(block)), best]]
        normal = _unit_rows(np.einsum("nk,nkd->nd", bary, vnormals[face]))
        gap = block - p
        dist = np.linalg.norm(gap, axis=1)
        sign = np.where(np.einsum("nd,nd->n", gap, normal) < 0, -1.0, 1.0)
        out_d.append(sign * dist)
        out_p.append(p)
        out_n.append(-normal)
    shape = np.shape(points)[:-1]
    return Nearest(
        np.concatenate(out_d).reshape(shape),
        np.concatenate(out_p).reshape(shape + (3,)),
        np.concatenate(out_n).reshape(shape + (3,)),
    )


def build_field(mesh: Any, *, nodes: int = 56, margin: float = 0.05) -> Field:
    """Grid field of ``mesh``: ``nodes`` per axis over its bounding box grown by ``margin`` (m).

    The node count is the same for every mesh, so one compiled loop serves them all.
    """
    if not isinstance(nodes, int | np.integer) or nodes < 2 or not margin > 0:
        raise ValueError(f"nodes must be an int >= 2 and margin > 0, got {nodes!r}, {margin!r}")
    vertices = np.asarray(mesh.vertices, np.float64)
    lo = vertices.min(axis=0) - margin
    hi = vertices.max(axis=0) + margin
    spacing = (hi - lo) / (nodes - 1)
    counts = (nodes, nodes, nodes)
    axes = [lo[i] + spacing[i] * np.arange(nodes) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    near = exact_query(mesh, grid.reshape(-1, 3))
    table = np.concatenate([near.distance.reshape(-1, 1), near.point, near.normal], axis=1).reshape(
        tuple(counts) + (7,)
    )
    dtype = jnp.zeros(()).dtype
    return Field(jnp.asarray(lo, dtype), jnp.asarray(spacing, dtype), jnp.asarray(table, dtype))


class Corners(NamedTuple):
    """A field's grid stored per cell: the eight corner values of every cell side by side.

    The loop's queries then gather one contiguous row per point instead of eight scattered
    nodes (several times faster under XLA on CPU); same values as the :class:`Field` it came from.

    Attributes:
      origin, spacing: as the :class:`Field`'s.
      table: ``(X - 1, Y - 1, Z - 1, C, 8)``: corner ``4 i + 2 j + k`` of cell ``(x, y, z)`` is
        node ``(x + i, y + j, z + k)`` of the field's table, ``C`` of its channels.
    """

    origin: jax.Array
    spacing: jax.Array
    table: jax.Array


def corners(field: Field, channels: int | None = None) -> Corners:
    """The :class:`Corners` of ``field``, its first ``channels`` channels (None: all seven).

    It holds eight times the field's values of those channels (about 85 MB for all seven at the
    default 56 nodes in float64).
    """
    if channels is not None and not 1 <= channels <= field.table.shape[-1]:
        raise ValueError(f"channels must be in 1..{field.table.shape[-1]}, got {channels}")
    table = field.table if channels is None else field.table[..., :channels]
    x, y, z = table.shape[:3]
    stacked = [
        table[i : x - 1 + i, j : y - 1 + j, k : z - 1 + k]
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    ]
    return Corners(field.origin, field.spacing, jnp.stack(stacked, axis=-1))


def query(field: Field | Corners, x: jax.Array) -> Nearest:
    """Trilinear :class:`Nearest` of points ``x`` ``(..., 3)`` (jit, vmap and grad safe)."""
    if field.table.shape[-2 if isinstance(field, Corners) else -1] < 7:
        raise ValueError(
            "field: query needs all seven channels (a distance-only grid serves query_distance)"
        )
    value, extra = _interpolate(field, x)
    normal = value[..., 4:7]
    nsq = jnp.sum(normal * normal, axis=-1, keepdims=True)
    nok = nsq > 1e-20
    normal = jnp.where(nok, normal / jnp.sqrt(jnp.where(nok, nsq, 1.0)), 0.0)
    return Nearest(value[..., 0] + extra, value[..., 1:4], normal)


def query_distance(field: Field | Corners, x: jax.Array) -> jax.Array:
    """The distance of :func:`query` alone (gathers one channel where the field is a
    :class:`Field` or a one-channel :class:`Corners`)."""
    if isinstance(field, Field):
        field = field._replace(table=field.table[..., :1])
    value, extra = _interpolate(field, x)
    return value[..., 0] + extra


def _interpolate(field: Field | Corners, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    if isinstance(field, Corners):
        return _trilinear_corners(field, x)
    return _trilinear(field.table, field, x)


def _cell(nodes: jax.Array, origin: jax.Array, spacing: jax.Array, x: jax.Array):
    """Cell index ``(..., 3)``, position in it ``(..., 3)`` in [0, 1] and the distance from ``x``
    back to the grid (0 inside it) of points ``x`` on a grid of ``nodes (3,)`` nodes."""
    rel = (x - origin) / spacing
    clamped = jnp.clip(rel, 0.0, (nodes - 1).astype(rel.dtype))
    # Points beyond the grid: the clamped node's distance plus the way back to the grid.
    beyond = (rel - clamped) * spacing
    sq = jnp.sum(beyond * beyond, axis=-1)
    ok = sq > 0
    extra = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    base = jnp.clip(jnp.floor(clamped).astype(jnp.int32), 0, nodes - 2)
    return base, clamped - base, extra


def _trilinear(table: jax.Array, field: Field, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Trilinear values of ``table`` (the field's grid, any channels) at ``x`` and the distance
    from ``x`` back to the grid (0 inside it)."""
    base, frac, extra = _cell(jnp.asarray(table.shape[:3]), field.origin, field.spacing, x)
    value = jnp.zeros(x.shape[:-1] + table.shape[3:], x.dtype)
    for corner in range(8):
        bits = jnp.asarray([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        idx = base + bits
        w = jnp.prod(jnp.where(bits == 1, frac, 1.0 - frac), axis=-1)
        value = value + w[..., None] * table[idx[..., 0], idx[..., 1], idx[..., 2]]
    return value, extra


def _trilinear_corners(field: Corners, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`_trilinear` of a :class:`Corners`: one gather of a cell's eight corners."""
    nodes = jnp.asarray(field.table.shape[:3]) + 1
    base, frac, extra = _cell(nodes, field.origin, field.spacing, x)
    c = field.table[base[..., 0], base[..., 1], base[..., 2]]  # (..., C, 8)
    fx, fy, fz = frac[..., 0], frac[..., 1], frac[..., 2]
    if c.shape[-2] == 1:  # one channel: nested lerps (faster than the weights' product here)
        c = c[..., 0, :]
        c = c[..., 0::2] * (1 - fz[..., None]) + c[..., 1::2] * fz[..., None]  # corners (i, j)
        c = c[..., 0::2] * (1 - fy[..., None]) + c[..., 1::2] * fy[..., None]  # corners i
        return (c[..., 0] * (1 - fx) + c[..., 1] * fx)[..., None], extra
    # Several channels: the eight corner weights, then one contraction per point.
    wx, wy, wz = (jnp.stack([1 - f, f], axis=-1) for f in (fx, fy, fz))
    w = (wx[..., :, None, None] * wy[..., None, :, None] * wz[..., None, None, :]).reshape(
        frac.shape[:-1] + (8,)
    )
    return jnp.einsum("...k,...ck->...c", w, c), extra
