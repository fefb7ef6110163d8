"""Plotting helpers: grasps on meshes, friction cones, wrench-space projections, Q statistics.

Every helper draws with Matplotlib's object API and returns a :class:`matplotlib.figure.Figure`;
nothing here imports ``pyplot`` or opens a window, so the module works without a display. Pass an
existing ``ax`` to draw into a figure of your own (3-D helpers need ``projection="3d"`` axes), or
leave it out and a new figure is made. In Jupyter, display a returned figure with
``IPython.display.display(fig)`` (after ``%matplotlib inline``) or save it with :func:`save_figure`.

Conventions follow the rest of the library: normals point **into** the object, a contact force ``f``
lies in the cone ``||f_t|| <= mu f_n`` around the inward normal, and the wrench of a force is
``(f, lam (p - com) x f)``. Drawn on a mesh, a normal is an arrow that ends at its contact and
points inward, and a friction cone has its apex at the contact and opens outward: it is the set of
points ``p - f`` from which the finger can push, so it stays visible outside the surface.

Artists made here carry a ``gid`` (``"jaxgws:mesh"``, ``"jaxgws:normal"``, ``"jaxgws:cone"``,
``"jaxgws:contacts"``, ``"jaxgws:hull"``, ``"jaxgws:ball"``, ``"jaxgws:curve"``, ...) so that tests
and users can find them with :func:`find_artists`.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from jaxgws.grasp import Grasp, check_option, make_grasp
from jaxgws.solver.norms import NORMS
from jaxgws.solver.support import support_forces, wrench

ArrayLike = Any

MAX_FACES = 3000
SUBSPACES = ("force", "torque")
_LIGHT = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])


# --------------------------------------------------------------------------------------------
# Input handling


def mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) float, faces (F, 3) int)`` of a mesh-like object.

    Accepts a ``jaxgws.mesh.ObjectMesh``, a ``trimesh.Trimesh`` (anything with ``.vertices`` and
    ``.faces``) or a ``(vertices, faces)`` tuple.

    Raises:
      ValueError: the arrays do not have shapes ``(V, 3)`` / ``(F, 3)`` or faces index out of range.
    """
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        vertices, faces = mesh.vertices, mesh.faces
    else:
        raise ValueError(
            "mesh must be an ObjectMesh, a trimesh.Trimesh or a (vertices, faces) tuple, "
            f"got {type(mesh).__name__}"
        )
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 3:
        raise ValueError(f"mesh vertices must have shape (V, 3) with V >= 3, got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or len(faces) < 1:
        raise ValueError(f"mesh faces must have shape (F, 3) with F >= 1, got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"mesh faces must be integer indices, got dtype {faces.dtype}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError("mesh faces index vertices out of range")
    return vertices, faces.astype(np.int64)


def _points(name: str, x: ArrayLike, n: int | None = None) -> np.ndarray:
    """``x`` as a float ``(n, 3)`` array (checked)."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 1:
        raise ValueError(f"{name} must have shape (n, 3), got {a.shape}")
    if n is not None and len(a) != n:
        raise ValueError(f"{name} must have {n} rows (one per contact), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def _vector3(name: str, x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


def _positive(name: str, x: ArrayLike) -> float:
    v = float(x)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}")
    return v


def _vector1(name: str, x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.size < 1:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {a.shape}")
    return a


def _axes3d(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes3D]:
    """A 3-D axes: ``ax`` itself (checked) or the only axes of a new figure."""
    if ax is None:
        fig = Figure(figsize=figsize)
        return fig, fig.add_subplot(projection="3d")
    if getattr(ax, "name", None) != "3d":
        raise ValueError("ax must be a 3-D axes (add_subplot(..., projection='3d'))")
    return ax.figure, ax


def _axes2d(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    if ax is None:
        fig = Figure(figsize=figsize, layout="constrained")
        return fig, fig.add_subplot()
    if getattr(ax, "name", None) == "3d":
        raise ValueError("ax must be a 2-D axes")
    return ax.figure, ax


def find_artists(fig: Figure, gid: str) -> list[Any]:
    """All artists of ``fig`` (in every axes) whose ``gid`` is ``gid``."""
    return [a for a in fig.findobj(lambda a: a.get_gid() == gid)]


# --------------------------------------------------------------------------------------------
# Geometry helpers (NumPy)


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


def _face_shades(triangles: np.ndarray, color: np.ndarray, alpha: float) -> np.ndarray:
    """``(F, 4)`` RGBA colours with simple Lambert shading of ``(F, 3, 3)`` triangles."""
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.where(length > 0, length, 1.0)
    light = 0.45 + 0.55 * np.abs(normal @ _LIGHT)
    rgba = np.empty((len(triangles), 4))
    rgba[:, :3] = np.clip(light[:, None] * color[None, :3], 0.0, 1.0)
    rgba[:, 3] = alpha
    return rgba


def _set_equal(ax: Axes3D, points: np.ndarray) -> None:
    """Cube limits around ``points (k, 3)`` and an equal box aspect."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * max(float((hi - lo).max()), 1e-9) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def _orthonormal(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors orthogonal to the unit ``axis (3,)`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(axis, helper)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(axis, t1)


def sphere_directions(count: int) -> np.ndarray:
    """``(count, 3)`` nearly uniform unit vectors (Fibonacci lattice)."""
    if count < 4:
        raise ValueError(f"need at least 4 directions, got {count}")
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# --------------------------------------------------------------------------------------------
# Grasps on meshes


def cone_triangles(
    point: ArrayLike, normal: ArrayLike, mu: float, length: float, resolution: int = 24
) -> np.ndarray:
    """``(resolution, 3, 3)`` triangles of a friction cone's side surface (apex first).

    The apex is ``point (3,)``; the cone opens **outward**, along minus the inward ``normal (3,)``
    (any non-zero length), with half-angle ``arctan(mu)`` and height ``length``: it holds the points
    ``p - f`` for the admissible forces ``f`` scaled to normal component ``length``.
    """
    p = _vector3("point", point)
    n = _vector3("normal", normal)
    size = np.linalg.norm(n)
    if not np.isfinite(size) or size <= 1e-12:
        raise ValueError("normal must be a finite non-zero vector")
    n = n / size
    mu, length = _positive("mu", mu), _positive("length", length)
    if int(resolution) < 3:
        raise ValueError(f"resolution must be >= 3, got {resolution}")
    t1, t2 = _orthonormal(n)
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
    colors = _face_shades(triangles, np.array([0.62, 0.68, 0.78]), alpha)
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
      mesh: a ``jaxgws.mesh.ObjectMesh``, a ``trimesh.Trimesh`` or a ``(vertices, faces)`` tuple.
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
    p = _points("contacts", contacts)
    n = _points("normals", normals, len(p))
    lengths = np.linalg.norm(n, axis=1)
    if np.any(lengths <= 1e-12):
        raise ValueError("normals contains a zero-length normal")
    n = n / lengths[:, None]
    if mu is not None:
        mu = _positive("mu", mu)
    extent = float(np.ptp(vertices, axis=0).max())
    length = 0.25 * extent if cone_length is None else _positive("cone_length", cone_length)

    fig, ax = _axes3d(ax, (6.0, 6.0))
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
    _set_equal(ax, np.concatenate([vertices, p - length * n], axis=0))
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


# --------------------------------------------------------------------------------------------
# Wrench space


def _single_grasp(
    contacts: ArrayLike, normals: ArrayLike, com: ArrayLike, mu: float, torque_scale: float
) -> Grasp:
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    if grasp.batch_shape:
        raise ValueError(
            f"plot one grasp at a time: contacts must have shape (n, 3), got {grasp.contacts.shape}"
        )
    return grasp


def projected_support_points(
    grasp: Grasp, directions: ArrayLike, *, norm: str = "linf", subspace: str = "force"
) -> np.ndarray:
    """Support points of the wrench space projected onto the force or torque subspace.

    The projection ``P W`` of the convex wrench set onto a 3-D coordinate subspace has support
    function ``h_P(d) = h((d, 0))`` (force) or ``h((0, d))`` (torque); its support point in
    direction ``d`` is the projection of the support point of ``W`` in the embedded direction.

    Args:
      grasp: one grasp (batch shape ``()``).
      directions: ``(k, 3)`` directions in the subspace.

    Returns:
      ``(k, 3)`` points on the boundary of the projection.
    """
    check_option("norm", norm, NORMS)
    check_option("subspace", subspace, SUBSPACES)
    d = jnp.asarray(np.asarray(directions, dtype=float), dtype=grasp.contacts.dtype)
    zeros = jnp.zeros_like(d)
    u = jnp.concatenate([d, zeros] if subspace == "force" else [zeros, d], axis=1)
    sl = slice(0, 3) if subspace == "force" else slice(3, 6)
    points = _support_wrenches(u, grasp, norm)
    return np.asarray(points[:, sl], dtype=float)


@functools.partial(jax.jit, static_argnames="norm")
def _support_wrenches(u: jax.Array, grasp: Grasp, norm: str) -> jax.Array:
    """``(k, 6)`` support points of ``W`` for ``(k, 6)`` directions."""

    def one(direction: jax.Array) -> jax.Array:
        forces, moments = support_forces(direction, grasp, norm)
        return wrench(forces, moments, grasp)

    return jax.vmap(one)(u)


def _draw_sphere(ax: Axes3D, radius: float, *, color: Any, alpha: float) -> None:
    theta, phi = np.meshgrid(np.linspace(0, np.pi, 16), np.linspace(0, 2 * np.pi, 24))
    ball = ax.plot_surface(
        radius * np.sin(theta) * np.cos(phi),
        radius * np.sin(theta) * np.sin(phi),
        radius * np.cos(theta),
        color=color,
        alpha=alpha,
        linewidth=0,
    )
    ball.set_gid("jaxgws:ball")


def plot_wrench_space(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: float,
    norm: str = "linf",
    torque_scale: float = 1.0,
    subspace: str = "force",
    q: float | None = None,
    ax: Axes | None = None,
    resolution: int = 400,
    color: Any = "tab:blue",
    title: str | None = None,
    extent: float | None = None,
) -> Figure:
    """The grasp wrench space projected onto the force or torque subspace, with the Q ball.

    Support points of the exact (nonlinear-cone) wrench set are computed in ``resolution``
    directions of the subspace and their convex hull (``scipy.spatial.ConvexHull``) is drawn as a
    translucent surface: an inner approximation of the projection, exact at its vertices. The ball
    of radius ``q`` (the Ferrari-Canny Q, a 6-D inscribed ball) lies inside every projection, so it
    is drawn centred at the origin; it touches the projected hull only where the minimising
    direction lies in that subspace.

    Args:
      contacts: ``(n, 3)`` contact points (m); normals: ``(n, 3)`` inward; com: ``(3,)``.
      mu: friction coefficient; norm: ``"linf"`` (Minkowski sum) or ``"l1"`` (hull of the union).
      torque_scale: lam of ``(f, lam (p - com) x f)``.
      subspace: ``"force"`` (first three coordinates) or ``"torque"`` (last three).
      q: radius of the inscribed ball to draw, if given.
      resolution: number of support directions (Fibonacci sphere), ``>= 4``.
      extent: half-width of the drawn cube around the origin; by default it fits the hull. Give
        several panels the same ``extent`` to compare their sizes.

    Returns:
      The figure, with a ``"jaxgws:hull"`` surface, a ``"jaxgws:origin"`` marker and a
      ``"jaxgws:ball"`` surface when ``q > 0``.
    """
    from scipy.spatial import ConvexHull, QhullError

    grasp = _single_grasp(contacts, normals, com, mu, torque_scale)
    check_option("norm", norm, NORMS)
    check_option("subspace", subspace, SUBSPACES)
    if int(resolution) < 4:
        raise ValueError(f"resolution must be >= 4, got {resolution}")
    if q is not None and (not np.isfinite(float(q)) or float(q) < 0):
        raise ValueError(f"q must be a finite number >= 0, got {q!r}")
    if extent is not None:
        extent = _positive("extent", extent)

    points = projected_support_points(
        grasp, sphere_directions(int(resolution)), norm=norm, subspace=subspace
    )
    points = np.concatenate([points, np.zeros((1, 3))], axis=0)
    fig, ax = _axes3d(ax, (6.0, 6.0))
    try:
        hull = ConvexHull(points)
        triangles = points[hull.simplices]
        surface = Poly3DCollection(
            triangles, facecolors=_face_shades(triangles, np.array([0.3, 0.5, 0.85]), 0.25)
        )
        surface.set_edgecolor((0.1, 0.2, 0.4, 0.08))
        surface.set_gid("jaxgws:hull")
        ax.add_collection3d(surface)
    except QhullError:  # flat projection (e.g. every lever arm parallel): draw the points only
        cloud = ax.scatter(*points.T, s=4, color=color)
        cloud.set_gid("jaxgws:hull")
    origin = ax.scatter([0.0], [0.0], [0.0], color="black", s=30, marker="+", depthshade=False)
    origin.set_gid("jaxgws:origin")
    if q is not None and float(q) > 0:
        _draw_sphere(ax, float(q), color="tab:red", alpha=0.6)
    _set_equal(ax, points if extent is None else np.array([[-extent] * 3, [extent] * 3]))
    names = ("f_x", "f_y", "f_z") if subspace == "force" else ("t_x", "t_y", "t_z")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_zlabel(names[2])
    if title is None:
        title = f"{subspace} projection ({norm})" + ("" if q is None else f", Q = {float(q):.3g}")
    ax.set_title(title)
    return fig


# --------------------------------------------------------------------------------------------
# Statistics


def plot_q_histogram(
    q: ArrayLike,
    *,
    ax: Axes | None = None,
    bins: int | Sequence[float] = 50,
    label: str | None = None,
    alpha: float = 0.6,
) -> Figure:
    """Histogram of Q values ``(k,)``; call again with the same ``ax`` and a ``label`` to overlay.

    Grasps that are not force closure have ``Q = 0`` and fall in the first bin; the title counts
    them.
    """
    q = _vector1("q", q)
    if not np.all(np.isfinite(q)):
        raise ValueError("q contains NaN or inf")
    fig, ax = _axes2d(ax, (6.0, 4.0))
    _, _, patches = ax.hist(q, bins=bins, alpha=alpha, label=label)
    for patch in patches:
        patch.set_gid("jaxgws:bar")
    ax.set_xlabel("Q")
    ax.set_ylabel("grasps")
    if label is not None:
        ax.legend()
    else:
        ax.set_title(f"{q.size} grasps, {int(np.sum(q <= 0))} not force closure (Q = 0)")
    return fig


def plot_q_curves(
    history: ArrayLike, *, ax: Axes | None = None, max_lines: int = 64, logy: bool = False
) -> Figure:
    """Optimisation curves: Q per step for every grasp of a batch, and their median.

    Args:
      history: ``(steps, batch)`` (or ``(steps,)`` for one grasp) Q after each step.
      max_lines: draw at most this many individual curves (the first ones); the median uses all.
      logy: logarithmic Q axis (non-positive values are not drawn).

    Returns:
      The figure, with one ``"jaxgws:curve"`` line per drawn grasp and a ``"jaxgws:median"`` line.
    """
    h = np.asarray(history, dtype=float)
    if h.ndim == 1:
        h = h[:, None]
    if h.ndim != 2 or h.shape[0] < 1 or h.shape[1] < 1:
        raise ValueError(f"history must have shape (steps, batch), got {np.shape(history)}")
    fig, ax = _axes2d(ax, (6.0, 4.0))
    steps = np.arange(h.shape[0])
    for j in range(min(h.shape[1], int(max_lines))):
        (line,) = ax.plot(steps, h[:, j], color="tab:blue", alpha=0.3, linewidth=0.8)
        line.set_gid("jaxgws:curve")
    (median,) = ax.plot(steps, np.median(h, axis=1), color="black", linewidth=2, label="median")
    median.set_gid("jaxgws:median")
    ax.set_xlabel("step")
    ax.set_ylabel("Q")
    if logy:
        ax.set_yscale("log")
    ax.legend()
    return fig


def plot_scatter(
    x: ArrayLike,
    y: ArrayLike,
    *,
    xlabel: str = "x",
    ylabel: str = "y",
    logx: bool = False,
    logy: bool = False,
    ax: Axes | None = None,
    title: str | None = None,
    diagonal: bool = False,
    rank_correlation: bool = True,
    label: str | None = None,
) -> Figure:
    """Scatter of paired values ``x (k,)`` against ``y (k,)`` (e.g. CBF Q against exact Q).

    On a log axis, pairs with a non-positive value cannot be drawn; they are left out and counted in
    the legend. With ``rank_correlation`` the Spearman correlation of all ``k`` pairs is shown; with
    ``diagonal`` the line ``y = x`` is drawn.

    Returns:
      The figure, with one ``"jaxgws:scatter"`` collection.
    """
    from scipy.stats import spearmanr

    x, y = _vector1("x", x), _vector1("y", y)
    if x.shape != y.shape:
        raise ValueError(f"x and y must have the same shape, got {x.shape} and {y.shape}")
    fig, ax = _axes2d(ax, (5.0, 5.0))
    keep = np.isfinite(x) & np.isfinite(y)
    if logx:
        keep &= x > 0
    if logy:
        keep &= y > 0
    parts = [] if label is None else [label]
    if rank_correlation and x.size >= 3:
        rho = spearmanr(x, y).statistic
        parts.append(f"Spearman rho = {rho:.2f}")
    if np.sum(~keep):
        parts.append(f"{int(np.sum(~keep))} not drawn")
    dots = ax.scatter(x[keep], y[keep], s=14, alpha=0.75, label=", ".join(parts) or None)
    dots.set_gid("jaxgws:scatter")
    if diagonal and np.any(keep):
        lo = min(x[keep].min(), y[keep].min())
        hi = max(x[keep].max(), y[keep].max())
        ax.plot([lo, hi], [lo, hi], color="gray", linestyle="--", linewidth=1, label="y = x")
    ax.set_xscale("log" if logx else "linear")
    ax.set_yscale("log" if logy else "linear")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if parts or diagonal:
        ax.legend(fontsize="small")
    return fig


def save_figure(fig: Figure, path: str | os.PathLike, *, dpi: int = 100) -> str:
    """Write ``fig`` to ``path`` (format from its suffix: ``.png``, ``.pdf``, ...); returns it.

    Parent folders are created. Works without a display (Agg canvas).
    """
    if not isinstance(fig, Figure):
        raise ValueError(f"fig must be a matplotlib Figure, got {type(fig).__name__}")
    path = os.fspath(path)
    folder = os.path.dirname(path)
    if folder:
        os.makedirs(folder, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    return path
