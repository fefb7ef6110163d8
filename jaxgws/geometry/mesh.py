"""Object meshes: loading (bundled YCB ids, files, Trimesh objects), normals, centre of mass.

Everything here is NumPy work done once, outside ``jit``: an :class:`ObjectMesh` holds plain float64
arrays that samplers and scorers convert to JAX arrays when they need them.
"""

from __future__ import annotations

import importlib.resources
import os
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # imported on first use: trimesh (and scipy) would slow every start-up
    import trimesh

ArrayLike = Any

_BUNDLED = "data/ycb"


@dataclass(frozen=True, eq=False)
class ObjectMesh:
    """A triangle mesh with the quantities grasp code needs; arrays are read-only.

    Attributes:
      name: bundled id, file stem, or ``"mesh"`` for an in-memory Trimesh.
      vertices: ``(V, 3)`` float64 vertex positions (m).
      faces: ``(F, 3)`` int64 vertex indices.
      face_normals: ``(F, 3)`` outward unit face normals.
      vertex_normals: ``(V, 3)`` outward unit vertex normals (area-weighted mean of the faces').
      face_areas: ``(F,)`` face areas (m^2).
      com: ``(3,)`` centre of mass (m).
      length: characteristic length (m): radius of gyration of the surface about ``com``. Use
        ``torque_scale = 1 / length`` to put forces and torques on the same scale.
      trimesh: the underlying ``trimesh.Trimesh`` (for ray casting, plotting, export).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    vertex_normals: np.ndarray
    face_areas: np.ndarray
    com: np.ndarray
    length: float
    trimesh: trimesh.Trimesh

    @property
    def triangles(self) -> np.ndarray:
        """``(F, 3, 3)`` vertex positions of each face."""
        return self.vertices[self.faces]


def bundled_objects() -> tuple[str, ...]:
    """Ids of the bundled YCB meshes, sorted (``"004_sugar_box"``, ..., ``"037_scissors"``)."""
    folder = importlib.resources.files("jaxgws").joinpath(_BUNDLED)
    names = (p.name for p in folder.iterdir())
    return tuple(sorted(n[: -len(".ply")] for n in names if n.endswith(".ply")))


def _read_file(path: str | os.PathLike) -> trimesh.Trimesh:
    import trimesh

    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"mesh file not found: {path}")
    if not os.path.isfile(path):
        raise ValueError(f"mesh path is not a file: {path}")
    try:
        loaded = trimesh.load(path, force="mesh")
    except Exception as err:  # trimesh raises many types for unreadable input
        raise ValueError(f"cannot read mesh file {path}: {err}") from err
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(
            f"mesh file {path} holds no triangle mesh (got {type(loaded).__name__}); "
            "points, lines and images cannot be grasped"
        )
    return loaded


def _resolve(source: str | os.PathLike | trimesh.Trimesh) -> tuple[str, trimesh.Trimesh, str]:
    """(name, mesh, where) for a bundled id, a path or a Trimesh; ``where`` is used in errors."""
    import trimesh

    if isinstance(source, trimesh.Trimesh):
        return "mesh", source, "the given Trimesh"
    if isinstance(source, str) and source in bundled_objects():
        ref = importlib.resources.files("jaxgws").joinpath(_BUNDLED, source + ".ply")
        with importlib.resources.as_file(ref) as path:
            return source, _read_file(path), str(path)
    if not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"source must be a bundled id, a path or a trimesh.Trimesh, got {source!r}")
    path = os.fspath(source)
    looks_like_id = os.sep not in path and "/" not in path and not os.path.splitext(path)[1]
    if looks_like_id and not os.path.exists(path):
        raise ValueError(
            f"unknown bundled object {path!r}; bundled objects are: {', '.join(bundled_objects())} "
            "(or give a path to a mesh file)"
        )
    stem = os.path.splitext(os.path.basename(path))[0]
    return stem, _read_file(path), path


def _unit(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Rows of ``x`` scaled to unit length; zero rows take the matching row of ``fallback``."""
    size = np.linalg.norm(x, axis=-1, keepdims=True)
    ok = size > 1e-300
    return np.where(ok, x / np.where(ok, size, 1.0), fallback)


def _surface_centroid(triangles: np.ndarray, areas: np.ndarray) -> np.ndarray:
    return (areas[:, None] * triangles.mean(axis=1)).sum(axis=0) / areas.sum()


def _surface_gyration_radius(triangles: np.ndarray, areas: np.ndarray, com: np.ndarray) -> float:
    # Exact integral of |x - com|^2 over each triangle: A/6 (sum |v|^2 + sum of pairwise v_i.v_j).
    v = triangles - com
    squares = np.einsum("fik,fik->f", v, v)
    pairs = np.einsum("fk,fk->f", v[:, 0], v[:, 1])
    pairs += np.einsum("fk,fk->f", v[:, 1], v[:, 2])
    pairs += np.einsum("fk,fk->f", v[:, 2], v[:, 0])
    second = (areas / 6.0) * (squares + pairs)
    return float(np.sqrt(second.sum() / areas.sum()))


def _frozen(x: np.ndarray) -> np.ndarray:
    x = np.ascontiguousarray(x)
    x.setflags(write=False)
    return x


def load_mesh(
    source: str | os.PathLike | trimesh.Trimesh, *, com: str | ArrayLike = "volume"
) -> ObjectMesh:
    """Load a mesh and compute its normals, centre of mass and characteristic length.

    Args:
      source: a bundled id (see :func:`bundled_objects`), a path to any file trimesh reads
        (PLY, STL, OBJ, ...), or a ``trimesh.Trimesh``.
      com: ``"volume"`` (centroid of the enclosed volume, uniform density; needs a watertight
        mesh, otherwise falls back to ``"points"`` with a warning), ``"points"`` (area-weighted
        centroid of the surface) or an explicit ``(3,)`` point (m).

    Raises:
      ValueError: missing, unreadable or empty file, no triangles, unknown bundled id, bad ``com``.
    """
    import trimesh

    name, tm, where = _resolve(source)
    vertices, faces = _checked_arrays(tm, where)
    triangles = vertices[faces]
    cross = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    if not areas.sum() > 0:
        raise ValueError(f"{where}: the mesh has zero surface area")
    watertight = bool(tm.is_watertight)
    flipped = watertight and np.einsum("fk,fk->", triangles[:, 0], cross) < 0
    if flipped:  # closed but wound inward (negative signed volume): flip so normals point outward
        faces = faces[:, ::-1].copy()
        triangles, cross = vertices[faces], -cross
        tm = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    vertex_normals, face_normals = _normals(vertices, faces, cross)
    centre = _centre_of_mass(com, triangles, cross, areas, watertight, where)
    return ObjectMesh(
        name=name,
        vertices=_frozen(vertices),
        faces=_frozen(faces),
        face_normals=_frozen(face_normals),
        vertex_normals=_frozen(vertex_normals),
        face_areas=_frozen(areas),
        com=_frozen(centre),
        length=_surface_gyration_radius(triangles, areas, centre),
        trimesh=tm,
    )


def _checked_arrays(tm: trimesh.Trimesh, where: str) -> tuple[np.ndarray, np.ndarray]:
    """``vertices (V, 3)`` float64 and triangle ``faces (F, 3)`` int64, checked."""
    vertices = np.asarray(tm.vertices, dtype=np.float64)
    faces = np.asarray(tm.faces, dtype=np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"{where}: faces must be triangles, got shape {faces.shape}")
    if len(faces) == 0 or len(vertices) == 0:
        raise ValueError(f"{where}: the mesh is empty (no triangle faces)")
    if not np.all(np.isfinite(vertices)):
        raise ValueError(f"{where}: vertices contain NaN or inf")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{where}: face indices out of range")
    return vertices, faces


def _normals(vertices, faces, cross) -> tuple[np.ndarray, np.ndarray]:
    """Outward unit vertex normals ``(V, 3)`` (area-weighted) and face normals ``(F, 3)``."""
    # The face cross products already carry twice the area.
    vsum = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vsum, faces[:, k], cross)
    up = np.array([0.0, 0.0, 1.0])
    vertex_normals = _unit(vsum, up)
    # Degenerate faces get the mean of their vertices' normals.
    return vertex_normals, _unit(cross, _unit(vertex_normals[faces].sum(axis=1), up))


def _centre_of_mass(com, triangles, cross, areas, watertight: bool, where: str) -> np.ndarray:
    """The ``(3,)`` centre of mass that ``com`` of :func:`load_mesh` asks for."""
    if not isinstance(com, str):
        centre = np.asarray(com, dtype=np.float64)
        if centre.shape != (3,) or not np.all(np.isfinite(centre)):
            raise ValueError(f"com must be a finite (3,) point, got {np.asarray(com)!r}")
        return centre
    if com not in ("volume", "points"):
        raise ValueError(f"com must be 'volume', 'points' or a (3,) point, got {com!r}")
    if com == "volume" and not watertight:
        warnings.warn(
            f"{where} is not watertight: using the surface centroid as the centre of mass",
            stacklevel=3,
        )
        com = "points"
    if com == "points":
        return _surface_centroid(triangles, areas)
    # Signed tetrahedra from the origin (divergence theorem); exact for closed meshes.
    vol6 = np.einsum("fk,fk->f", triangles[:, 0], cross)
    return (vol6[:, None] * triangles.sum(axis=1)).sum(axis=0) / (4.0 * vol6.sum())
