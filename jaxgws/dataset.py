"""Scoring grasp datasets: many files, in this process or over a Ray cluster, resumable.

:func:`score_dataset` takes grasp files (paths, directories, glob patterns; the formats of
:mod:`jaxgws.grasp_files`) and writes a Parquet dataset: a folder of ``part-*.parquet`` files
with one row per grasp, columns ``file`` (the input path as given), ``row`` (the grasp's index in
its file), ``q`` and ``force_closure``.

Work is cut into blocks of ``block_size`` rows of one file. Each block is read, scored with
:func:`jaxgws.quality.quality` and written to its own part file under a name fixed by the file
and the block's first row, through a temporary file and a rename. So:

- an interrupted run keeps its finished blocks, and ``resume=True`` scores only the others
  (``_jaxgws.json`` in the folder records the inputs and options; a changed input file has its
  blocks scored again, a changed option is an error);
- a block scored twice (a worker killed after writing, then retried) writes the same part again:
  every input row is in the result exactly once;
- a file that cannot be read is reported by name, after the other files' blocks are written.

``engine="ray"`` runs the blocks as a Ray Data pipeline: the block list is a dataset whose
``map_batches`` stage is a pool of actors, one per device (a CPU core, or a GPU when the cluster
has them), each holding the compiled solver for the whole run. The actors read their blocks from
the files (which every node must see at the same paths) and write the parts. Ray restarts a killed
actor and retries its blocks. Without ``address`` Ray starts a local cluster on this machine (and
stops it at the end); ``address="auto"`` or ``"ray://host:10001"`` joins an existing one; an
already initialised Ray (``ray.init`` by the caller) is used as it is.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from jaxgws.grasp_files import (
    GRASP_SUFFIXES,
    GraspFile,
    GraspFileError,
    grasp_file_info,
    have_pyarrow,
    read_grasps,
)

ENGINES = ("local", "ray")
MANIFEST = "_jaxgws.json"
DONE = "_SUCCESS"
DEFAULT_BLOCK = 4096  # as `jaxgws score --chunk`: the same batches, the same compiled programs


class DatasetError(GraspFileError):
    """Input files that could not be scored (the others' results are written)."""


class Block(NamedTuple):
    """Rows ``start:stop`` of input file number ``file``; ``part`` names its result file."""

    file: int
    start: int
    stop: int
    part: str


class BlockDone(NamedTuple):
    """A finished block, as reported to ``progress``.

    Attributes:
      part: the block's part file name; rows, force_closure: its grasps, how many are FC.
      seconds: read + score + write time in the worker; pid: the worker process.
      error: empty, or why the block's file could not be read.
    """

    part: str
    rows: int
    force_closure: int
    seconds: float
    pid: int
    error: str


class DatasetSummary(NamedTuple):
    """What :func:`score_dataset` did.

    Attributes:
      output: the result folder; files: input files scored; rows: result rows in it.
      force_closure: rows that are force closure; computed, reused: blocks scored by this run and
        kept from an earlier one; seconds: wall time of the run (start-up included); engine.
    """

    output: str
    files: tuple[str, ...]
    rows: int
    force_closure: int
    computed: int
    reused: int
    seconds: float
    engine: str


@dataclass(frozen=True)
class ScoreOptions:
    """What every block is scored with (sent to each worker)."""

    norm: str = "linf"
    torque_scale: float = 1.0
    mu: float | None = None  # None: the file's mu, else 0.3
    com: tuple[float, float, float] | None = None  # None: the file's com
    float32: bool = False
    cache_dir: str = ""  # persistent XLA compilation cache for the workers ("" for none)

    def manifest(self) -> dict[str, Any]:
        return {
            "norm": self.norm,
            "torque_scale": self.torque_scale,
            "mu": self.mu,
            "com": list(self.com) if self.com is not None else None,
            "float32": self.float32,
        }


# --------------------------------------------------------------------------- inputs and plan


def expand_inputs(inputs: str | os.PathLike | Sequence[str | os.PathLike]) -> list[str]:
    """Grasp files named by paths, directories (their grasp files, sorted) and glob patterns.

    Order is kept and repeats are dropped; raises ``ValueError`` for a name that matches nothing.
    """
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    if not items:
        raise ValueError("inputs: no grasp files given")
    files: list[str] = []
    for item in map(os.fspath, items):
        if os.path.isdir(item):
            found = sorted(
                os.path.join(item, f)
                for f in os.listdir(item)
                if os.path.splitext(f)[1].lower() in GRASP_SUFFIXES
                and os.path.isfile(os.path.join(item, f))
            )
            if not found:
                raise ValueError(f"inputs: {item} holds no {'/'.join(GRASP_SUFFIXES)} files")
        elif os.path.exists(item):
            found = [item]
        elif glob.has_magic(item):
            found = sorted(glob.glob(item))
            if not found:
                raise ValueError(f"inputs: the pattern {item!r} matches no file")
        else:
            raise ValueError(f"inputs: {item}: no such file or directory")
        files += [f for f in found if f not in files]
    return files


def _file_key(path: str) -> str:
    """A part-name prefix unique to one input path: its stem and a hash of the absolute path."""
    stem = "".join(c if c.isalnum() or c in "-_" else "_" for c in os.path.basename(path))
    digest = hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:10]
    return f"{stem[:40]}-{digest}"


def plan_blocks(rows: Sequence[int], paths: Sequence[str], block_size: int) -> list[Block]:
    """The blocks of every file, in file order: ``block_size`` rows each, the last one shorter."""
    return [
        Block(i, s, min(s + block_size, k), f"part-{_file_key(p)}-{s:010d}.parquet")
        for i, (k, p) in enumerate(zip(rows, paths, strict=True))
        for s in range(0, k, block_size)
    ]


def _file_record(path: str) -> dict[str, Any]:
    st = os.stat(path)
    return {"path": path, "abspath": os.path.abspath(path), "bytes": st.st_size,
            "mtime_ns": st.st_mtime_ns}  # fmt: skip


# --------------------------------------------------------------------------- one block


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


class _Reader:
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


class _BlockScorer:
    """A Ray Data actor: holds the compiled solver; scores the blocks of each batch it is given."""

    def __init__(
        self,
        paths: list[str],
        names: list[str],
        folder: str,
        options: ScoreOptions,
        devices: int | None,
        size: int,
    ):
        setup_worker_jax(options, devices)
        self.size = size
        self.paths, self.names, self.folder, self.options = paths, names, folder, options
        self.reader = _Reader()

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        done = [
            score_block(
                Block(int(f), int(s), int(e), str(p)),
                self.paths[int(f)],
                self.names[int(f)],
                self.folder,
                self.options,
                self.reader,
                self.size,
            )
            for f, s, e, p in zip(
                batch["file"], batch["start"], batch["stop"], batch["part"], strict=True
            )
        ]
        return {k: np.asarray([getattr(d, k) for d in done]) for k in BlockDone._fields}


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


# --------------------------------------------------------------------------- the run


def _prepare_output(
    output: str, manifest: dict[str, Any], resume: bool, blocks: list[Block]
) -> set[str]:
    """Create the result folder, or check the one being resumed; the parts that can be kept."""
    path = os.path.join(output, MANIFEST)
    if os.path.exists(output) and not os.path.isdir(output):
        raise ValueError(f"output: {output} is a file; the result is a folder of Parquet files")
    if os.path.isdir(output) and os.listdir(output):
        if not os.path.exists(path):
            raise ValueError(f"output: {output} exists and is not a jaxgws result folder")
        if not resume:
            raise ValueError(
                f"output: {output} holds an earlier run: pass resume=True (--resume) to continue "
                "it, or delete it to start again"
            )
        with open(path) as fh:
            old = json.load(fh)
        diff = [k for k in manifest["options"] if old["options"].get(k) != manifest["options"][k]]
        diff += ["block_size"] if old["block_size"] != manifest["block_size"] else []
        if diff:
            raise ValueError(
                f"output: {output} was made with other options ({', '.join(diff)}); delete it or "
                "rerun with the same ones"
            )
        same = {(f["abspath"], f["bytes"], f["mtime_ns"]) for f in old["files"]}
        unchanged = {
            i
            for i, f in enumerate(manifest["files"])
            if (f["abspath"], f["bytes"], f["mtime_ns"]) in same
        }
        keep = {b.part for b in blocks if b.file in unchanged}
        for name in os.listdir(output):  # parts of changed or dropped files
            if name.startswith("part-") and name not in keep:
                os.remove(os.path.join(output, name))
        if os.path.exists(os.path.join(output, DONE)):
            os.remove(os.path.join(output, DONE))
        present = set(os.listdir(output))
        kept = keep & present
    else:
        os.makedirs(output, exist_ok=True)
        kept = set()
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(manifest, fh, indent=1)
    os.replace(tmp, path)
    return kept


def _default_cache_dir() -> str:
    import jax

    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    default = os.path.join(os.path.expanduser("~"), ".cache", "jaxgws", "xla")
    return os.environ.get("JAXGWS_CACHE_DIR", default)


def _run_local(todo, paths, output, options, report, size) -> None:
    reader = _Reader()
    for b in todo:
        report(score_block(b, paths[b.file], paths[b.file], output, options, reader, size))


def _ray_init(address: str | None, workers: int | None) -> bool:
    """Connect to (or start) Ray; whether this call started it (and so must stop it)."""
    import logging

    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = dict(
        include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING
    )
    if address is None and workers is not None:
        kwargs["num_cpus"] = workers
    # Workers must import this jaxgws (a checkout on PYTHONPATH too).
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    path = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    if address is None:
        kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
    ray.init(address=address, **kwargs)
    return True


def _run_ray(todo, paths, output, options, report, address, workers, block_size) -> None:
    import logging

    import ray

    started = _ray_init(address, workers)
    try:
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # its progress lines: ours instead
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # this module prints its own
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        per_actor = {"num_gpus": 1} if gpus else {"num_cpus": 1}
        size = workers or (gpus if gpus else max(1, int(resources.get("CPU", 1))))
        size = max(1, min(size, len(todo)))
        items = [{"file": b.file, "start": b.start, "stop": b.stop, "part": b.part} for b in todo]
        ds = ray.data.from_items(items, override_num_blocks=len(items))
        scored = ds.map_batches(
            _BlockScorer,
            fn_constructor_kwargs={
                "paths": [os.path.abspath(p) for p in paths],
                "names": list(paths),
                "folder": os.path.abspath(output),
                "options": options,
                "devices": None if gpus else 1,
                "size": block_size,
            },
            batch_size=1,
            concurrency=size,
            # Ray Data's actor pools restart a killed actor and retry its blocks by default.
            **per_actor,
        )
        for batch in scored.iter_batches(batch_size=None, batch_format="numpy"):
            for i in range(len(batch["part"])):
                row = (batch[k][i] for k in BlockDone._fields)
                report(BlockDone(*(v.item() if isinstance(v, np.generic) else v for v in row)))
    finally:
        if started:
            ray.shutdown()


def score_dataset(
    inputs: str | os.PathLike | Sequence[str | os.PathLike],
    output: str | os.PathLike,
    *,
    mu: float | None = None,
    com: Sequence[float] | None = None,
    norm: str = "linf",
    torque_scale: float = 1.0,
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
        ``.parquet``; see :mod:`jaxgws.grasp_files`).
      output: the result folder (created): ``part-*.parquet`` files with columns ``file``,
        ``row``, ``q``, ``force_closure``; read it with :func:`read_results`.
      mu, com: override the files' friction coefficient / centre of mass (a file without a com
        needs ``com``); ``mu`` defaults to the file's, else 0.3.
      norm, torque_scale: as for :func:`jaxgws.quality.quality`.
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
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {list(ENGINES)}, got {engine!r}")
    if norm not in ("linf", "l1"):
        raise ValueError(f"norm must be 'linf' or 'l1', got {norm!r}")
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
    output = os.fspath(output)
    paths = expand_inputs(inputs)

    # Plan from the files' headers; unreadable files are set aside and reported at the end.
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
    blocks = plan_blocks(rows, paths, int(block_size))
    options = ScoreOptions(norm, float(torque_scale), mu, com, bool(float32), _default_cache_dir())
    manifest = {
        "options": options.manifest(),
        "block_size": int(block_size),
        "files": [_file_record(p) for p in paths if p not in errors],
    }
    kept = _prepare_output(output, manifest, resume, blocks)
    todo = [b for b in blocks if b.part not in kept]
    total = sum(b.stop - b.start for b in blocks)
    shown = Progress(total, total - sum(b.stop - b.start for b in todo), progress is True)
    counts = {"computed": 0}
    file_of = {b.part: paths[b.file] for b in blocks}

    def report(done: BlockDone) -> None:
        if done.error:
            errors.setdefault(file_of[done.part], done.error)
            return
        counts["computed"] += 1
        shown.update(done.rows)
        if callable(progress):
            progress(done)

    try:
        if todo and engine == "local":
            _run_local(todo, paths, output, options, report, int(block_size))
        elif todo:
            _run_ray(todo, paths, output, options, report, address, workers, int(block_size))
    finally:
        shown.close()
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
    fc = int(np.count_nonzero(table.column("force_closure").to_numpy()))
    return DatasetSummary(
        output,
        tuple(paths),
        table.num_rows,
        fc,
        counts["computed"],
        len(blocks) - len(todo),
        time.perf_counter() - t0,
        engine,
    )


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


# --------------------------------------------------------------------------- the command line


def is_dataset_run(args) -> bool:
    """Whether ``jaxgws score`` arguments ask for a dataset run (not the single-file path)."""
    first = args.grasps[0]
    return (
        len(args.grasps) > 1
        or args.engine is not None
        or os.path.isdir(first)
        or (not os.path.exists(first) and glob.has_magic(first))
    )


def run_cli(args) -> int:
    """``jaxgws score`` with several inputs or ``--engine``: a Parquet result folder."""
    from jaxgws.cli import CliError, _say, _setup_devices, _setup_jax, contact_model_args

    if args.method != "exact":
        raise CliError(f"--method {args.method} scores one file at a time; give one input file")
    if contact_model_args(args)[0] != "hard":
        raise CliError(
            "dataset runs score hard fingers only; score soft fingers one file at a time"
        )
    engine = args.engine or "local"
    if engine == "local":
        _setup_devices(args)
    com = args.com
    torque_scale: Any = args.torque_scale
    if args.mesh is not None:
        from jaxgws.mesh import load_mesh

        try:
            mesh = load_mesh(args.mesh)
        except ValueError as err:
            raise CliError(str(err)) from err
        com = mesh.com
        torque_scale = 1.0 / mesh.length if torque_scale == "mesh" else torque_scale
    elif torque_scale == "mesh":
        raise CliError("--torque-scale mesh needs --mesh")
    try:
        torque_scale = float(torque_scale)
    except ValueError:
        raise CliError(f"--torque-scale must be a number or 'mesh', not {torque_scale!r}") from None
    _setup_jax(args)
    try:
        s = score_dataset(
            args.grasps,
            args.output,
            mu=args.mu,
            com=com,
            norm=args.norm,
            torque_scale=torque_scale,
            engine=engine,
            address=args.address,
            workers=args.workers,
            block_size=args.chunk,
            resume=args.resume,
            float32=args.float32,
            progress=not args.quiet,
        )
    except DatasetError:
        raise
    except ValueError as err:
        raise CliError(str(err)) from err
    except KeyboardInterrupt:
        print(
            f"jaxgws: interrupted; finished blocks are kept in {args.output}, rerun with --resume",
            file=sys.stderr,
        )
        return 130
    if args.timings_json:
        with open(args.timings_json, "w") as fh:
            json.dump(s._asdict(), fh, indent=1)
    rate = f", {s.rows / s.seconds:,.0f} rows/s" if s.computed and not s.reused else ""
    _say(
        args,
        f"scored {s.rows} grasps ({s.force_closure} force closure) from {len(s.files)} files "
        f"with --engine {engine} in {s.seconds:.1f} s{rate}; wrote {s.output}",
    )
    return 0
