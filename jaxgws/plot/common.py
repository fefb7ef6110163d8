"""What the plot modules share: argument checks, axes, artist lookup, saving, small 3-D helpers."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D

ArrayLike = Any
_LIGHT = np.array([0.4, -0.5, 0.77]) / np.linalg.norm([0.4, -0.5, 0.77])


def mesh_arrays(mesh: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices (V, 3) float, faces (F, 3) int)`` of a mesh-like object.

    Accepts a ``jaxgws.geometry.mesh.ObjectMesh``, a ``trimesh.Trimesh`` (anything with ``.vertices`` and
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


def as_points(name: str, x: ArrayLike, n: int | None = None) -> np.ndarray:
    """``x`` as a float ``(n, 3)`` array (checked)."""
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) < 1:
        raise ValueError(f"{name} must have shape (n, 3), got {a.shape}")
    if n is not None and len(a) != n:
        raise ValueError(f"{name} must have {n} rows (one per contact), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf")
    return a


def as_vector3(name: str, x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {a.shape}")
    return a


def as_positive(name: str, x: ArrayLike) -> float:
    v = float(x)
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}")
    return v


def as_vector1(name: str, x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or a.size < 1:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {a.shape}")
    return a


def axes3d(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes3D]:
    """A 3-D axes: ``ax`` itself (checked) or the only axes of a new figure."""
    if ax is None:
        fig = Figure(figsize=figsize)
        return fig, fig.add_subplot(projection="3d")
    if getattr(ax, "name", None) != "3d":
        raise ValueError("ax must be a 3-D axes (add_subplot(..., projection='3d'))")
    return ax.figure, ax


def axes2d(ax: Axes | None, figsize: tuple[float, float]) -> tuple[Figure, Axes]:
    if ax is None:
        fig = Figure(figsize=figsize, layout="constrained")
        return fig, fig.add_subplot()
    if getattr(ax, "name", None) == "3d":
        raise ValueError("ax must be a 2-D axes")
    return ax.figure, ax


def find_artists(fig: Figure, gid: str) -> list[Any]:
    """All artists of ``fig`` (in every axes) whose ``gid`` is ``gid``."""
    return [a for a in fig.findobj(lambda a: a.get_gid() == gid)]


def face_shades(triangles: np.ndarray, color: np.ndarray, alpha: float) -> np.ndarray:
    """``(F, 4)`` RGBA colours with simple Lambert shading of ``(F, 3, 3)`` triangles."""
    normal = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = normal / np.where(length > 0, length, 1.0)
    light = 0.45 + 0.55 * np.abs(normal @ _LIGHT)
    rgba = np.empty((len(triangles), 4))
    rgba[:, :3] = np.clip(light[:, None] * color[None, :3], 0.0, 1.0)
    rgba[:, 3] = alpha
    return rgba


def set_equal(ax: Axes3D, points: np.ndarray) -> None:
    """Cube limits around ``points (k, 3)`` and an equal box aspect."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * max(float((hi - lo).max()), 1e-9) * 1.05
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))


def sphere_directions(count: int) -> np.ndarray:
    """``(count, 3)`` nearly uniform unit vectors (Fibonacci lattice)."""
    if count < 4:
        raise ValueError(f"need at least 4 directions, got {count}")
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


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
