"""One block's work, the same in this process and in a Ray actor: read (or sample), score, write."""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np

from jaxgws.dataset.plan import Block, BlockDone, ScoreOptions
from jaxgws.dataset.sources import source_for
from jaxgws.io import GraspFileError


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


def score_block(
    block: Block,
    path: str,
    name: str,
    folder: str,
    options: ScoreOptions,
    source: Callable,
    size: int,
) -> BlockDone:
    """Read (or sample), score and write one block; an unreadable input is returned as ``error``.

    ``source(path, block)`` gives the block's :class:`~jaxgws.dataset.sources.BlockInputs`;
    ``name`` (the input as the user gave it) goes in the ``file`` column; the solver sees ``size``
    rows (the block size) whatever the block's length.
    """
    import pyarrow as pa

    from jaxgws.solver import quality

    t = time.perf_counter()
    try:
        x = source(path, block)
    except GraspFileError as err:
        return BlockDone(block.part, 0, 0, time.perf_counter() - t, os.getpid(), str(err))
    # Short blocks (a file's last) repeat rows up to the full size: one compiled program serves all.
    rows = block.stop - block.start
    pad = np.arange(max(rows, size)) % rows
    r = quality(
        x.contacts[pad],
        x.normals[pad],
        x.com[pad],
        mu=x.mu[pad],
        norm=options.norm,
        torque_scale=options.torque_scale,
        contact_model=options.contact_model,
        torsion=options.torsion,
    )
    q = np.asarray(r.q, dtype=np.float64)[:rows]
    fc = np.asarray(r.force_closure, dtype=bool)[:rows]
    table = pa.table(
        {
            "file": pa.array([name] * len(q), pa.string()).dictionary_encode(),
            "row": np.arange(block.start, block.stop, dtype=np.int64),
            "q": q,
            "force_closure": fc,
            **x.columns,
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
    source = source_for(options)
    for b in todo:
        report(score_block(b, paths[b.file], paths[b.file], output, options, source, size))
