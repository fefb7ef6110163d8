"""Scoring grasp datasets: many files (or meshes sampled in the run), here or on Ray, resumable.

:func:`score_dataset` takes grasp files (paths, directories, glob patterns; the formats of
:mod:`jaxgws.io`) and writes a Parquet dataset: a folder of ``part-*.parquet`` files
with one row per grasp, columns ``file`` (the input path as given), ``row`` (the grasp's index in
its file), ``q`` and ``force_closure``. With ``sample`` (a :class:`Sampling`) the inputs are
meshes instead, each block's grasps are sampled where it is scored
(:mod:`jaxgws.dataset.sources`), and the rows carry the grasps as well.

Work is cut into blocks of ``block_size`` rows of one file. Each block is read, scored with
:func:`jaxgws.quality` and written to its own part file under a name fixed by the file
and the block's first row, through a temporary file and a rename. So:

- an interrupted run keeps its finished blocks, and ``resume=True`` scores only the others
  (``_jaxgws.json`` in the folder records the inputs and options; a changed input file has its
  blocks scored again, a changed option is an error);
- a block scored twice (a worker killed after writing, then retried) writes the same part again:
  every input row is in the result exactly once;
- a file that cannot be read is reported by name, after the other files' blocks are written.

``engine="ray"`` runs the blocks on a pool of Ray actors (:mod:`jaxgws.dataset.ray_engine`), which
read their blocks from the files (every node must see them at the same paths) and write the parts.
Without ``address`` Ray starts a local cluster on this machine (and stops it at the end);
``address="auto"`` or ``"ray://host:10001"`` joins an existing one; an already initialised Ray
(``ray.init`` by the caller) is used as it is.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

from jaxgws.dataset.blocks import run_local
from jaxgws.dataset.plan import (
    DEFAULT_BLOCK,
    DONE,
    ENGINES,
    MANIFEST,
    MESH_SUFFIXES,
    Block,
    BlockDone,
    DatasetError,
    DatasetSummary,
    Sampling,
    ScoreOptions,
    expand_inputs,
    file_record,
    plan_blocks,
    prepare_output,
)
from jaxgws.dataset.ray_engine import run_ray
from jaxgws.geometry.mesh import bundled_objects
from jaxgws.io import GraspFileError, grasp_file_info, have_pyarrow
from jaxgws.solver.norms import ContactModel, Norm, as_contact_model, as_norm

# --------------------------------------------------------------------------- progress


class Progress:
    """Rows done, rows/s and the time left, on stderr: a bar on a terminal, else a line a while."""

    def __init__(self, total: int, initial: int, enabled: bool, every: float = 10.0):
        self.total, self.done, self.start_done = total, initial, initial
        self.enabled, self.every = enabled, every
        self.t0 = self.last = time.perf_counter()
        self.bar = None
        if enabled and sys.stderr.isatty():
            from tqdm.auto import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="row", file=sys.stderr,
                            dynamic_ncols=True)  # fmt: skip

    def line(self) -> str:
        dt = time.perf_counter() - self.t0
        rate = (self.done - self.start_done) / dt if dt > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        return (
            f"{self.done:,}/{self.total:,} rows ({100 * self.done / max(self.total, 1):.0f}%), "
            f"{rate:,.0f} rows/s, {left:,.0f} s left"
        )

    def update(self, rows: int) -> None:
        self.done += rows
        if self.bar is not None:
            self.bar.update(rows)
        elif self.enabled and time.perf_counter() - self.last >= self.every:
            self.last = time.perf_counter()
            print(f"jaxgws: {self.line()}", file=sys.stderr)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _default_cache_dir() -> str:
    import jax

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    default = os.path.join(os.path.expanduser("~"), ".cache", "jaxgws", "xla")
    return os.environ.get("JAXGWS_CACHE_DIR", default)


def score_dataset(
    inputs: str | os.PathLike | Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    mu: float | None = None,
    com: Sequence[float] | None = None,
    norm: str | Norm = "linf",
    torque_scale: float = 1.0,
    contact_model: str | ContactModel = "hard",
    torsion: float = 0.0,
    sample: Sampling | None = None,
    engine: str = "local",
    address: str | None = None,
    workers: int | None = None,
    block_size: int = DEFAULT_BLOCK,
    resume: bool = False,
    float32: bool = False,
    progress: bool | Callable[[BlockDone], None] = False,
) -> DatasetSummary:
    """Score every grasp of many files (exact Ferrari-Canny Q) into a Parquet result folder.

    Args:
      inputs: grasp files, directories of them, or glob patterns (``.npz``, ``.npy``, ``.csv``,
        ``.parquet``; see :mod:`jaxgws.io`). With ``sample``: meshes (bundled ids, mesh files,
        directories of them, patterns).
      output: the result folder (created): ``part-*.parquet`` files with columns ``file``,
        ``row``, ``q``, ``force_closure`` (and, with ``sample``, the grasps as the grasp-file
        columns ``p0x .. n{n-1}z``); read it with :func:`read_results`.
      mu, com: override the files' friction coefficient / centre of mass (a file without a com
        needs ``com``; a sampled mesh's com is its own); ``mu`` defaults to the file's, else 0.3.
      norm, torque_scale, contact_model, torsion: as for :func:`jaxgws.quality`.
      sample: sample :class:`Sampling` ``.count`` grasps on each input mesh and score them in
        the same run (blocks are sampled where they are scored, reproducibly: see
        :mod:`jaxgws.dataset.sources`).
      engine: ``"local"`` (this process, its JAX devices) or ``"ray"`` (see the module docs).
      address: Ray cluster to join (``"auto"``, ``"ray://head:10001"``); None starts a local one.
      workers: Ray actors (default: one per GPU of the cluster, else one per CPU core).
      block_size: rows per block (the unit of scheduling, retry and resume).
      resume: continue the run that left ``output`` unfinished (finished blocks are kept).
      float32: compute in float32 (default float64).
      progress: print rows done, rows/s and the time left to stderr; or a function called with
        each :class:`BlockDone`.

    Returns:
      :class:`DatasetSummary`. Raises :class:`DatasetError` naming the files that could not be
      read, after the other files' blocks are written (``resume=True`` later scores only what is
      missing).
    """
    t0 = time.perf_counter()
    com = _check_options(engine, block_size, address, workers, mu, torque_scale, com)
    model, torsion = _contact_model(contact_model, torsion)
    sample = None if sample is None else _as_sampling(sample)
    output = os.fspath(output)
    if sample is None:
        paths = expand_inputs(inputs)
        rows, errors = _plan_files(paths, com)
    else:
        paths = expand_inputs(inputs, MESH_SUFFIXES, bundled_objects())
        rows, errors = _plan_meshes(paths, sample.count)
    blocks = plan_blocks(rows, paths, int(block_size))
    options = ScoreOptions(
        norm=as_norm(norm).name,
        torque_scale=float(torque_scale),
        mu=mu,
        com=com,
        float32=bool(float32),
        cache_dir=_default_cache_dir(),
        contact_model=model,
        torsion=torsion,
        sampling=sample,
    )
    manifest = {
        "options": options.manifest(),
        "block_size": int(block_size),
        "files": [file_record(p) for p in paths if p not in errors],
    }
    kept = prepare_output(output, manifest, resume, blocks)
    todo = [b for b in blocks if b.part not in kept]
    total = sum(b.stop - b.start for b in blocks)
    shown = Progress(total, total - sum(b.stop - b.start for b in todo), progress is True)
    tally = _Tally(paths, blocks, errors, progress, shown)
    try:
        if todo and engine == "local":
            run_local(todo, paths, output, options, tally.report, int(block_size))
        elif todo:
            run_ray(todo, paths, output, options, tally.report, address, workers, int(block_size))
    finally:
        tally.shown.close()
    rows_fc = _check_complete(output, paths, errors, total)
    reused = len(blocks) - len(todo)
    elapsed = time.perf_counter() - t0
    return DatasetSummary(output, tuple(paths), *rows_fc, tally.computed, reused, elapsed, engine)


def _check_options(engine, block_size, address, workers, mu, torque_scale, com):
    """Raise ``ValueError`` for a bad option or a missing dependency; ``com`` as a tuple."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {list(ENGINES)}, got {engine!r}")
    if int(block_size) != block_size or block_size < 1:
        raise ValueError(f"block_size must be a positive integer, got {block_size!r}")
    if workers is not None and (int(workers) != workers or workers < 1):
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    if engine != "ray" and (address is not None or workers is not None):
        raise ValueError("address and workers are for engine='ray'")
    if mu is not None and not (np.isfinite(mu) and mu > 0):
        raise ValueError(f"mu must be finite and > 0, got {mu!r}")
    if not (np.isfinite(torque_scale) and torque_scale >= 0):
        raise ValueError(f"torque_scale must be finite and >= 0, got {torque_scale!r}")
    if com is not None:
        com = tuple(float(c) for c in np.asarray(com, dtype=np.float64).reshape(-1))
        if len(com) != 3 or not np.all(np.isfinite(com)):
            raise ValueError(f"com must be 3 finite numbers, got {com!r}")
    if not have_pyarrow():
        raise ValueError(
            "score_dataset writes Parquet and needs pyarrow: pip install 'jaxgws[ray]'"
        )
    if engine == "ray":
        try:
            import ray.data  # noqa: F401
        except ImportError as err:
            raise ValueError(
                f"engine='ray' needs Ray Data: pip install 'jaxgws[ray]' ({err})"
            ) from err
    return com


def _contact_model(contact_model, torsion) -> tuple[str, float]:
    """``(name, torsion)`` checked: a soft finger's torsion, none for a hard one."""
    model = as_contact_model(contact_model)
    if not (np.isfinite(torsion) and torsion >= 0):
        raise ValueError(f"torsion must be finite and >= 0, got {torsion!r}")
    if model.name == "hard" and torsion != 0:
        raise ValueError("torsion is for soft fingers: pass contact_model='soft'")
    return model.name, float(torsion)


def _as_sampling(sample) -> Sampling:
    if not isinstance(sample, Sampling):
        raise TypeError(f"sample must be a jaxgws.dataset.Sampling, got {type(sample).__name__}")
    return sample.check()


def _plan_meshes(paths: list[str], count: int) -> tuple[list[int], dict[str, str]]:
    """``count`` rows per mesh that loads; a mesh that does not gets 0 rows and an error."""
    from jaxgws.geometry.mesh import load_mesh

    errors: dict[str, str] = {}
    for p in paths:
        try:
            load_mesh(p)
        except ValueError as err:
            errors[p] = f"{p}: {err}" if p not in str(err) else str(err)
    return [0 if p in errors else count for p in paths], errors


def _plan_files(paths: list[str], com) -> tuple[list[int], dict[str, str]]:
    """Rows per file from the files' headers; unreadable files get 0 rows and an error."""
    errors: dict[str, str] = {}
    rows = []
    for p in paths:
        try:
            info = grasp_file_info(p)
            if com is None and not info.has_com:
                raise GraspFileError(f"{p}: no centre of mass in the file: give com (or a mesh)")
            rows.append(info.rows)
        except GraspFileError as err:
            errors[p] = str(err)
            rows.append(0)
    return rows, errors


class _Tally:
    """Collects the finished blocks: counts them, shows progress, records unreadable files."""

    def __init__(self, paths, blocks: list[Block], errors: dict[str, str], progress, shown):
        self.file_of = {b.part: paths[b.file] for b in blocks}
        self.errors, self.progress, self.shown, self.computed = errors, progress, shown, 0

    def report(self, done: BlockDone) -> None:
        if done.error:
            self.errors.setdefault(self.file_of[done.part], done.error)
            return
        self.computed += 1
        self.shown.update(done.rows)
        if callable(self.progress):
            self.progress(done)


def _check_complete(output: str, paths, errors: dict[str, str], total: int) -> tuple[int, int]:
    """Raise for unreadable files or missing rows, else mark the folder done; (rows, FC rows)."""
    if errors:
        bad = sorted(errors)
        raise DatasetError(
            f"{len(bad)} of {len(paths)} input files could not be scored (the others' results "
            f"are in {output}): " + "; ".join(errors[p] for p in bad)
        )
    table = read_results(output, columns=["force_closure"])
    missing = total - table.num_rows
    if missing:
        raise RuntimeError(f"{output}: {missing} rows are missing after the run; rerun with resume")
    open(os.path.join(output, DONE), "w").close()
    return table.num_rows, int(np.count_nonzero(table.column("force_closure").to_numpy()))


def read_results(output: str | os.PathLike, columns: Sequence[str] | None = None):
    """The result folder as one ``pyarrow.Table``, sorted by input file order then row."""
    import pyarrow.dataset as pads

    output = os.fspath(output)
    with open(os.path.join(output, MANIFEST)) as fh:
        order = {f["path"]: i for i, f in enumerate(json.load(fh)["files"])}
    need = None if columns is None else sorted(set(columns) | {"file", "row"})
    table = pads.dataset(output, format="parquet").to_table(columns=need)
    if table.num_rows == 0:
        return table if columns is None else table.select(list(columns))
    files = table.column("file").to_pylist()
    key = np.asarray([order.get(f, len(order)) for f in files], dtype=np.int64)
    idx = np.lexsort((table.column("row").to_numpy(), key))
    table = table.take(idx)
    return table if columns is None else table.select(list(columns))


__all__ = [
    "DEFAULT_BLOCK",
    "DONE",
    "MANIFEST",
    "Block",
    "BlockDone",
    "DatasetError",
    "DatasetSummary",
    "Sampling",
    "ScoreOptions",
    "expand_inputs",
    "plan_blocks",
    "read_results",
    "score_dataset",
]
