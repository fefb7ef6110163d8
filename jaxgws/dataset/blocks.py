"""One block's work, the same in this process and in a Ray actor: read, score, write a part."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from jaxgws.dataset.plan import Block, BlockDone, ScoreOptions
from jaxgws.io import (
    GraspFile,
    GraspFileError,
    read_grasps,
)


def _atomic_parquet(folder: str, name: str, table) -> None:
    """Write ``table`` as ``folder/name`` via a hidden temporary file (Parquet readers skip it)."""
    import pyarrow.parquet as pq

    tmp = os.path.join(folder, f".{name}.{os.getpid()}.tmp")
    try:
        pq.write_table(table, tmp)
        os.replace(tmp, os.path.join(folder, name))
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


class Reader:
    """Reads grasp files for a worker, keeping the last one: a worker's blocks come in file order."""

    def __init__(self) -> None:
        self._path: str | None = None
        self._file: GraspFile | None = None

    def __call__(self, path: str) -> GraspFile:
        if path != self._path:
            self._path, self._file = None, None  # a failed read leaves nothing stale
            self._file = read_grasps(path)
            self._path = path
        assert self._file is not None
        return self._file


def _inputs_of(g: GraspFile, block: Block, options: ScoreOptions):
    """The block's ``contacts, normals (b, n, 3), com (b, 3), mu (b,)`` host arrays."""
    s = slice(block.start, block.stop)
    b = block.stop - block.start
    if options.com is not None:
        com = np.asarray(options.com, dtype=np.float64)
    elif g.com is not None:
        com = g.com if g.com.ndim == 1 else g.com[s]
    else:
        raise GraspFileError(f"{g.path}: no centre of mass in the file: give com (or a mesh)")
    if options.mu is not None:
        mu = np.asarray(options.mu, dtype=np.float64)
    elif g.mu is not None:
        mu = g.mu if g.mu.ndim == 0 else g.mu[s]
    else:
        mu = np.asarray(0.3)
    return (
        g.contacts[s],
        g.normals[s],
        np.broadcast_to(com, (b, 3)),
        np.broadcast_to(mu, (b,)).astype(np.float64),
    )


def score_block(
    block: Block,
    path: str,
    name: str,
    folder: str,
    options: ScoreOptions,
    reader: Callable,
    size: int,
) -> BlockDone:
    """Read, score and write one block; a file that cannot be read is returned as ``error``.

    ``path`` is read; ``name`` (the path as the user gave it) goes in the ``file`` column; the
    solver sees ``size`` rows (the block size) whatever the block's length.
    """
    import pyarrow as pa

    from jaxgws.solver import quality

    t = time.perf_counter()
    try:
        g = reader(path)
        if len(g.contacts) < block.stop:
            raise GraspFileError(f"{path}: holds {len(g.contacts)} grasps, fewer than planned")
        contacts, normals, com, mu = _inputs_of(g, block, options)
    except GraspFileError as err:
        return BlockDone(block.part, 0, 0, time.perf_counter() - t, os.getpid(), str(err))
    # Short blocks (a file's last) repeat rows up to the full size: one compiled program serves all.
    rows = block.stop - block.start
    pad = np.arange(max(rows, size)) % rows
    contacts, normals, com, mu = (x[pad] for x in (contacts, normals, com, mu))
    r = quality(contacts, normals, com, mu=mu, norm=options.norm, torque_scale=options.torque_scale)
    q = np.asarray(r.q, dtype=np.float64)[:rows]
    fc = np.asarray(r.force_closure, dtype=bool)[:rows]
    table = pa.table(
        {
            "file": pa.array([name] * len(q), pa.string()).dictionary_encode(),
            "row": np.arange(block.start, block.stop, dtype=np.int64),
            "q": q,
            "force_closure": fc,
        }
    )
    _atomic_parquet(folder, block.part, table)
    return BlockDone(block.part, len(q), int(fc.sum()), time.perf_counter() - t, os.getpid(), "")


def setup_worker_jax(options: ScoreOptions, cpu_devices: int | None = None) -> None:
    """Precision, compilation cache and CPU device count of a fresh worker process."""
    import jax

    jax.config.update("jax_enable_x64", not options.float32)
    if options.cache_dir and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", options.cache_dir)
    if cpu_devices is not None:
        try:
            jax.config.update("jax_num_cpu_devices", cpu_devices)
        except RuntimeError:  # JAX already running in this process: keep its devices
            pass


def run_local(todo, paths, output, options, report, size) -> None:
    reader = Reader()
    for b in todo:
        report(score_block(b, paths[b.file], paths[b.file], output, options, reader, size))
