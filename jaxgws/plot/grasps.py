"""Grasps on meshes: the (decimated, shaded) surface, contacts, inward normals, friction cones."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from jaxgws.geometry.sampling import perpendiculars
from jaxgws.plot.common import (
    ArrayLike,
    as_points,
    as_positive,
    as_vector3,
    axes3d,
    face_shades,
    mesh_arrays,
    set_equal,
)

MAX_FACES = 3000


def _cluster(vertices: np.ndarray, faces: np.ndarray, cells: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertex-clustering decimation on a grid of ``cells`` cells along the longest extent."""
    lo = vertices.min(axis=0)
    size = max(float(np.ptp(vertices, axis=0).max()), 1e-12) / cells
    keys = np.floor((vertices - lo) / size).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    count = np.bincount(inverse)
    merged = np.stack(
        [np.bincount(inverse, weights=vertices[:, k]) / count for k in range(3)], axis=1
    )
    f = inverse[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    return merged, f[np.sort(first)]


def decimate(
    vertices: np.ndarray, faces: np.ndarray, max_faces: int = MAX_FACES
) -> tuple[np.ndarray, np.ndarray]:
    """A coarser copy of a mesh with at most ``max_faces`` faces, for drawing only.

    Vertex clustering on a uniform grid, the finest grid (by bisection) that meets the budget.
    Face orientation is kept. Returns ``(vertices (V', 3), faces (F', 3))``.
    """
    if len(faces) <= max_faces:
        return vertices, faces
    lo, hi = 1, 512
    best = _cluster(vertices, faces, lo)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        v, f = _cluster(vertices, faces, mid)
        if len(f) <= max_faces:
            lo, best = mid, (v, f)
        else:
            hi = mid
    return best


def cone_triangles(
    point: ArrayLike, normal: ArrayLike, mu: float, length: float, resolution: int = 24
) -> np.ndarray:
    """``(resolution, 3, 3)`` triangles of a friction cone's side surface (apex first).

    The apex is ``point (3,)``; the cone opens **outward**, along minus the inward ``normal (3,)``
    (any non-zero length), with half-angle ``arctan(mu)`` and height ``length``: it holds the points
    ``p - f`` for the admissible forces ``f`` scaled to normal component ``length``.
    """
    p = as_vector3("point", point)
    n = as_vector3("normal", normal)
    size = np.linalg.norm(n)
    if not np.isfinite(size) or size <= 1e-12:
        raise ValueError("normal must be a finite non-zero vector")
    n = n / size
    mu, length = as_positive("mu", mu), as_positive("length", length)
    if int(resolution) < 3:
        raise ValueError(f"resolution must be >= 3, got {resolution}")
    t1, t2 = (e[0] for e in perpendiculars(n[None]))
    angle = np.linspace(0.0, 2.0 * np.pi, int(resolution) + 1)
    circle = np.cos(angle)[:, None] * t1 + np.sin(angle)[:, None] * t2
    rim = p - length * n + (mu * length) * circle
    return np.stack([np.broadcast_to(p, rim[:-1].shape), rim[:-1], rim[1:]], axis=1)


def plot_friction_cone(
    ax: Axes3D,
    point: ArrayLike,
    normal: ArrayLike,
    mu: float,
    length: float,
    *,
    color: Any = "tab:orange",
    alpha: float = 0.3,
    resolution: int = 24,
) -> Poly3DCollection:
    """Draw one friction cone as a translucent surface and return its artist.

    Args:
      ax: a 3-D axes.
      point: ``(3,)`` contact point, the cone's apex.
      normal: ``(3,)`` inward normal (any non-zero length). The cone opens **outward** along
        ``-normal`` with half-angle ``arctan(mu)`` (see :func:`cone_triangles`).
      mu: friction coefficient ``> 0``.
      length: height of the cone along the normal ``> 0`` (m).
      resolution: number of triangles around the axis.
    """
    if getattr(ax, "name", None) != "3d":
        raise ValueError("ax must be a 3-D axes")
    triangles = cone_triangles(point, normal, mu, length, resolution)
    cone = Poly3DCollection(triangles, facecolor=color, edgecolor="none", alpha=alpha)
    cone.set_gid("jaxgws:cone")
    ax.add_collection3d(cone)
    return cone


def _draw_mesh(ax: Axes3D, vertices: np.ndarray, faces: np.ndarray, *, alpha: float) -> None:
    v, f = decimate(vertices, faces)
    triangles = v[f]
    colors = face_shades(triangles, np.array([0.62, 0.68, 0.78]), alpha)
    surface = Poly3DCollection(triangles, facecolors=colors, edgecolor="none")
    surface.set_gid("jaxgws:mesh")
    ax.add_collection3d(surface)


def plot_grasp(
    mesh: Any,
    contacts: ArrayLike,
    normals: ArrayLike,
    *,
    mu: float | None = None,
    ax: Axes | None = None,
    title: str | None = None,
    cone_length: float | None = None,
    mesh_alpha: float = 0.35,
) -> Figure:
    """Draw a grasp on its object: mesh, contact points, inward normals and friction cones.

    Args:
      mesh: a ``jaxgws.geometry.mesh.ObjectMesh``, a ``trimesh.Trimesh`` or a ``(vertices, faces)`` tuple.
        It is decimated to at most ``MAX_FACES`` faces for drawing.
      contacts: ``(n, 3)`` contact points (m).
      normals: ``(n, 3)`` inward normals; each is drawn as an arrow ending at its contact.
      mu: friction coefficient; when given, each contact's friction cone is drawn (translucent).
      ax: a 3-D axes to draw into; by default a new figure.
      title: axes title; by default the mesh's ``name`` if it has one.
      cone_length: length of arrows and cones (m); by default 0.25 of the mesh's longest extent.

    Returns:
      The figure. It holds one ``"jaxgws:normal"`` arrow per contact, one ``"jaxgws:cone"`` per
      contact when ``mu`` is given, a ``"jaxgws:contacts"`` scatter and a ``"jaxgws:mesh"`` surface.
    """
    vertices, faces = mesh_arrays(mesh)
    p = as_points("contacts", contacts)
    n = as_points("normals", normals, len(p))
    lengths = np.linalg.norm(n, axis=1)
    if np.any(lengths <= 1e-12):
        raise ValueError("normals contains a zero-length normal")
    n = n / lengths[:, None]
    if mu is not None:
        mu = as_positive("mu", mu)
    extent = float(np.ptp(vertices, axis=0).max())
    length = 0.25 * extent if cone_length is None else as_positive("cone_length", cone_length)

    fig, ax = axes3d(ax, (6.0, 6.0))
    _draw_mesh(ax, vertices, faces, alpha=mesh_alpha)
    for i in range(len(p)):
        tail = p[i] - length * n[i]
        arrow = ax.quiver(
            *tail, *(length * n[i]), color="tab:red", linewidth=1.5, arrow_length_ratio=0.2
        )
        arrow.set_gid("jaxgws:normal")
        if mu is not None:
            plot_friction_cone(ax, p[i], n[i], mu, length)
    dots = ax.scatter(*p.T, color="black", s=25, depthshade=False)
    dots.set_gid("jaxgws:contacts")
    set_equal(ax, np.concatenate([vertices, p - length * n], axis=0))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    if title is None:
        title = getattr(mesh, "name", None)
    if title:
        ax.set_title(title)
    return fig


def plot_grasps(
    mesh: Any,
    contacts: ArrayLike,
    normals: ArrayLike,
    *,
    mu: float | None = None,
    titles: Sequence[str] | None = None,
    ncols: int = 3,
    cone_length: float | None = None,
) -> Figure:
    """Several grasps of one object side by side, one 3-D panel each.

    Args:
      contacts, normals: ``(k, n, 3)``.
      titles: ``k`` panel titles (e.g. their Q values).
    """
    c = np.asarray(contacts, dtype=float)
    nr = np.asarray(normals, dtype=float)
    if c.ndim != 3 or c.shape[-1] != 3 or nr.shape != c.shape:
        raise ValueError(
            f"contacts and normals must both have shape (k, n, 3), got {c.shape} and {nr.shape}"
        )
    k = len(c)
    if titles is not None and len(titles) != k:
        raise ValueError(f"titles must hold {k} strings, got {len(titles)}")
    ncols = max(1, min(int(ncols), k))
    nrows = -(-k // ncols)
    fig = Figure(figsize=(4.0 * ncols, 4.0 * nrows))
    for i in range(k):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        title = titles[i] if titles is not None else f"grasp {i}"
        plot_grasp(mesh, c[i], nr[i], mu=mu, ax=ax, title=title, cone_length=cone_length)
    return fig
