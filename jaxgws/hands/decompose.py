"""Convex decomposition of object meshes with CoACD, cached on disk.

The physics hold test (:mod:`jaxgws.hands.hold`) gives MuJoCo the object as a set of convex pieces:
MuJoCo collides a mesh geom through its convex hull, so a concave object (a mug, a drill) needs
several hulls to be touched where its surface really is. CoACD takes seconds to a minute per YCB
mesh, so each result is stored under a key made of the mesh's vertex and face bytes, the options and
the CoACD version; a second call with the same mesh reads the file back.

The cache folder is, in order: the ``cache_dir`` argument, the ``JAXGWS_CACHE_DIR`` environment
variable (its ``coacd`` subfolder), ``$XDG_CACHE_HOME/jaxgws/coacd``, ``~/.cache/jaxgws/coacd``.
Files are written through a temporary file and renamed, so concurrent runs never read half a file.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from typing import NamedTuple

import numpy as np

from jaxgws.geometry.mesh import ObjectMesh, load_mesh

CACHE_ENV = "JAXGWS_CACHE_DIR"
_FORMAT = 1  # bump when the stored layout changes


class DecomposeOptions(NamedTuple):
    """CoACD settings, chosen for speed over fidelity (collision shapes, not rendering).

    Attributes:
      threshold: CoACD concavity threshold (0.01 .. 1; larger: fewer, coarser pieces).
      max_hulls: most pieces kept (CoACD merges down to it; -1: no limit).
      resolution: CoACD's sampling resolution of the surface.
      mcts_iterations: CoACD's tree-search iterations per cut.
      mcts_nodes: CoACD's tree-search children per node.
      max_hull_vertices: vertices per piece after CoACD's hull decimation.
      seed: CoACD's random seed.
    """

    threshold: float = 0.08
    max_hulls: int = 16
    resolution: int = 1000
    mcts_iterations: int = 60
    mcts_nodes: int = 10
    max_hull_vertices: int = 512
    seed: int = 0


class ConvexPieces(NamedTuple):
    """A convex decomposition, in the mesh frame (metres).

    Attributes:
      vertices: ``K`` arrays ``(V_k, 3)`` float64, one per convex piece.
      faces: ``K`` arrays ``(F_k, 3)`` int64 triangles of each piece (outward winding).
      key: hex digest naming the cache file (mesh bytes + options + CoACD version).
    """

    vertices: tuple[np.ndarray, ...]
    faces: tuple[np.ndarray, ...]
    key: str


def cache_folder(cache_dir: str | os.PathLike | None = None) -> str:
    """The folder cached decompositions live in (see the module docstring for the order)."""
    if cache_dir is not None:
        return os.fspath(cache_dir)
    if os.environ.get(CACHE_ENV):
        return os.path.join(os.environ[CACHE_ENV], "coacd")
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxgws", "coacd")


def _check_options(options: DecomposeOptions) -> None:
    if not isinstance(options, DecomposeOptions):
        raise TypeError(f"options must be a DecomposeOptions, got {type(options).__name__}")
    if not 0.01 <= options.threshold <= 1.0:
        raise ValueError(f"options.threshold must be in [0.01, 1], got {options.threshold}")
    if options.max_hulls == 0 or options.max_hulls < -1:
        raise ValueError(f"options.max_hulls must be -1 or >= 1, got {options.max_hulls}")
    for name in ("resolution", "mcts_iterations", "mcts_nodes"):
        if getattr(options, name) < 1:
            raise ValueError(f"options.{name} must be >= 1, got {getattr(options, name)}")
    if options.max_hull_vertices < 4:
        raise ValueError(f"options.max_hull_vertices must be >= 4, got {options.max_hull_vertices}")


def _key(mesh: ObjectMesh, options: DecomposeOptions) -> str:
    import coacd

    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    version = getattr(coacd, "__version__", "")
    digest.update(repr((_FORMAT, tuple(options), version)).encode())
    return digest.hexdigest()[:32]


def _run_coacd(mesh: ObjectMesh, options: DecomposeOptions) -> list[tuple[np.ndarray, np.ndarray]]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
        threshold=options.threshold,
        max_convex_hull=options.max_hulls,
        preprocess_mode="off",  # the meshes jaxgws loads are already closed manifolds
        resolution=options.resolution,
        mcts_nodes=options.mcts_nodes,
        mcts_iterations=options.mcts_iterations,
        decimate=True,
        max_ch_vertex=options.max_hull_vertices,
        seed=options.seed,
    )
    return [(np.asarray(v, np.float64), np.asarray(f, np.int64)) for v, f in parts]


def _save(path: str, parts: list[tuple[np.ndarray, np.ndarray]]) -> None:
    arrays = {f"v{k}": v for k, (v, _) in enumerate(parts)}
    arrays.update({f"f{k}": f for k, (_, f) in enumerate(parts)})
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".coacd-", suffix=".npz", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, count=np.int64(len(parts)), **arrays)
        os.replace(tmp, path)  # atomic on POSIX: readers see the old file or the whole new one
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _load(path: str) -> list[tuple[np.ndarray, np.ndarray]] | None:
    try:
        with np.load(path) as data:
            count = int(data["count"])
            return [(data[f"v{k}"], data[f"f{k}"]) for k in range(count)]
    except (OSError, KeyError, ValueError):  # missing or unreadable: decompose again
        return None


def decompose(
    mesh: ObjectMesh | str | os.PathLike,
    options: DecomposeOptions | None = None,
    *,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
) -> ConvexPieces:
    """Convex pieces of ``mesh`` from CoACD, read from the disk cache when present.

    Args:
      mesh: an :class:`~jaxgws.geometry.mesh.ObjectMesh`, or anything :func:`jaxgws.load_mesh` accepts.
      options: CoACD settings (part of the cache key); default ``DecomposeOptions()``.
      cache_dir: cache folder; default from ``JAXGWS_CACHE_DIR`` or the user cache folder.
      use_cache: read and write the cache (False: always run CoACD, write nothing).

    Raises:
      TypeError, ValueError: bad ``mesh`` or ``options``.
    """
    if not isinstance(mesh, ObjectMesh):
        mesh = load_mesh(mesh)
    options = DecomposeOptions() if options is None else options
    _check_options(options)
    key = _key(mesh, options)
    path = os.path.join(cache_folder(cache_dir), f"{key}.npz")
    parts = _load(path) if use_cache else None
    if parts is None:
        parts = _run_coacd(mesh, options)
        if not parts:
            raise ValueError(f"{mesh.name}: CoACD returned no convex pieces")
        if use_cache:
            _save(path, parts)
    for v, _ in parts:
        v.setflags(write=False)
    return ConvexPieces(
        vertices=tuple(v for v, _ in parts), faces=tuple(f for _, f in parts), key=key
    )
