"""Where a block's grasps come from: rows of a grasp file, or grasps sampled on a mesh in the run.

A source is read by a worker one block at a time, and keeps the last file or mesh it opened (a
worker's blocks come in input order). Sampled blocks draw from a random stream fixed by the run's
seed, the mesh's name and the block's first row, so a retried or resumed block samples the same
grasps again, and adding a mesh to a run does not change the others' grasps.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxgws.dataset.plan import Block, ScoreOptions
from jaxgws.io import GraspFile, GraspFileError, read_grasps

DEFAULT_MU = 0.3


class BlockInputs(NamedTuple):
    """The host arrays one block is scored with.

    Attributes:
      contacts, normals: ``(b, n, 3)`` (normals into the object); com: ``(b, 3)``; mu: ``(b,)``.
      columns: extra result columns (name -> ``(b,)``), the sampled grasps themselves.
    """

    contacts: np.ndarray
    normals: np.ndarray
    com: np.ndarray
    mu: np.ndarray
    columns: dict[str, np.ndarray]


def _broadcast(contacts, normals, com, mu, columns=None) -> BlockInputs:
    b = contacts.shape[0]
    return BlockInputs(
        contacts,
        normals,
        np.broadcast_to(np.asarray(com, dtype=np.float64), (b, 3)),
        np.broadcast_to(np.asarray(mu, dtype=np.float64), (b,)),
        columns or {},
    )


def grasp_columns(contacts: np.ndarray, normals: np.ndarray) -> dict[str, np.ndarray]:
    """The grasp-file columns ``p{i}x .. n{i}z`` of ``(b, n, 3)`` points and normals."""
    columns = {}
    for i in range(contacts.shape[1]):
        for kind, x in (("p", contacts), ("n", normals)):
            for a, axis in enumerate("xyz"):
                columns[f"{kind}{i}{axis}"] = np.ascontiguousarray(x[:, i, a])
    return columns


class FileSource:
    """Blocks read from grasp files; com and mu from the options, else the file (mu else 0.3)."""

    def __init__(self, options: ScoreOptions) -> None:
        self.options = options
        self._path: str | None = None
        self._file: GraspFile | None = None

    def _read(self, path: str) -> GraspFile:
        if path != self._path:
            self._path, self._file = None, None  # a failed read leaves nothing stale
            self._file = read_grasps(path)
            self._path = path
        assert self._file is not None
        return self._file

    def __call__(self, path: str, block: Block) -> BlockInputs:
        g = self._read(path)
        if len(g.contacts) < block.stop:
            raise GraspFileError(f"{path}: holds {len(g.contacts)} grasps, fewer than planned")
        s = slice(block.start, block.stop)
        o = self.options
        if o.com is not None:
            com = np.asarray(o.com)
        elif g.com is not None:
            com = g.com if g.com.ndim == 1 else g.com[s]
        else:
            raise GraspFileError(f"{path}: no centre of mass in the file: give com (or a mesh)")
        if o.mu is not None:
            mu = np.asarray(o.mu)
        elif g.mu is not None:
            mu = g.mu if g.mu.ndim == 0 else g.mu[s]
        else:
            mu = np.asarray(DEFAULT_MU)
        return _broadcast(g.contacts[s], g.normals[s], com, mu)


class MeshSource:
    """Blocks of grasps sampled on meshes (bundled ids or mesh files), com from the mesh."""

    def __init__(self, options: ScoreOptions) -> None:
        assert options.sampling is not None
        self.options, self.sampling = options, options.sampling
        self._name: str | None = None
        self._mesh: Any = None

    def _load(self, name: str):
        from jaxgws.geometry.mesh import load_mesh

        if name != self._name:
            self._name, self._mesh = None, None
            try:
                self._mesh = load_mesh(name)
            except ValueError as err:
                raise GraspFileError(str(err)) from err
            self._name = name
        return self._mesh

    def __call__(self, path: str, block: Block) -> BlockInputs:
        from jaxgws.geometry.sampling import sample_grasps

        mesh = self._load(path)
        o, s = self.options, self.sampling
        mu = DEFAULT_MU if o.mu is None else o.mu
        g = sample_grasps(
            mesh,
            s.contacts,
            block.stop - block.start,
            method=s.method,
            seed=s.block_rng(path, block.start),
            mu=mu,
        )
        com = mesh.com if o.com is None else o.com
        return _broadcast(g.contacts, g.normals, com, mu, grasp_columns(g.contacts, g.normals))


def source_for(options: ScoreOptions) -> FileSource | MeshSource:
    """A worker's source of block inputs for the run's options."""
    return FileSource(options) if options.sampling is None else MeshSource(options)
