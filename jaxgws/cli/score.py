"""``jaxgws score``: Ferrari-Canny Q and force closure of the grasps in a file, resumably.

One file is scored in chunks of ``--chunk`` grasps, each kept in ``OUTPUT.partial/`` as it
finishes (:mod:`jaxgws.cli.chunks`), so ``--resume`` continues an interrupted run. Several files,
folders or patterns (or ``--engine``, or ``--sample`` on meshes) make a dataset run:
:func:`jaxgws.dataset.score_dataset` into a Parquet folder. ``--method`` picks the exact solver or one of the seed paper's baselines,
each called through its own function.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from jaxgws.cli.chunks import (
    Chunk,
    drop_unstarted,
    prepare_partial,
    read_chunk,
    run_key,
    write_chunk,
)
from jaxgws.cli.common import (
    DEFAULT_MU,
    CliError,
    Command,
    add_contact_model,
    add_contacts,
    add_cpu_devices,
    check_object_args,
    check_output,
    contact_model_args,
    devices_text,
    object_args,
    progress,
    rate,
    say,
    setup_devices,
    setup_jax,
)
from jaxgws.dataset.plan import SAMPLERS, Sampling
from jaxgws.io import (
    RESULT_SUFFIXES,
    atomic_write,
    check_suffix,
    have_pyarrow,
    read_grasps,
    write_results,
)

HELP = "score grasps from a file (Ferrari-Canny Q and force closure)"
# Manifest entries that the result file keeps beside q and force_closure.
_RESULT_META = ("method", "norm", "torque_scale", "contact_model", "torsion")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "grasps",
        nargs="+",
        help="grasp file: .npz, .npy, .csv or .parquet (see `jaxgws --help`); several files, "
        "folders or glob patterns score a dataset into a Parquet folder (jaxgws/dataset/)",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--mesh", help="bundled object id or mesh file; gives the centre of mass")
    where.add_argument("--com", nargs=3, type=float, metavar=("X", "Y", "Z"), help="centre of mass")
    p.add_argument(
        "--mu",
        type=float,
        default=None,
        help=f"friction coefficient (default: the file's, else {DEFAULT_MU})",
    )
    p.add_argument("--norm", choices=("linf", "l1"), default="linf")
    p.add_argument("--method", choices=tuple(METHODS), default="exact")
    add_contact_model(p)
    p.add_argument(
        "--torque-scale",
        default="1",
        help="torque scale lam (1/m) of the wrench (f, lam r x f), or 'mesh' for 1/length of "
        "--mesh (default 1, as in the seed paper)",
    )
    p.add_argument("--chunk", type=int, default=4096, help="grasps per chunk (default 4096)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.add_argument("-o", "--output", required=True, help="result file: .npz, .csv or .parquet")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    p.add_argument("--timings-json", help="write the load/compile/compute/write seconds here")
    add_cpu_devices(p)
    p.add_argument("--stop-after-chunks", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default=None,
        help="dataset runs: this process (local, the default) or Ray (pip install 'jaxgws[ray]')",
    )
    p.add_argument("--address", help="Ray cluster to join (default: start one on this machine)")
    p.add_argument(
        "--sample",
        type=int,
        metavar="COUNT",
        help="dataset runs: the inputs are meshes (bundled ids or mesh files); sample COUNT grasps "
        "on each and score them in the same run (see --contacts, --sampler, --seed)",
    )
    add_contacts(p)
    p.add_argument("--sampler", choices=SAMPLERS, default="antipodal", help="with --sample")
    p.add_argument("--seed", type=int, default=0, help="with --sample: the run's seed")
    p.add_argument("--workers", type=int, help="Ray actors (default: one per GPU, else per core)")


# --------------------------------------------------------------------------- scorers


class ExactScorer:
    """The exact solver on host arrays, every batch split over the local devices."""

    def __init__(self, norm: str, torque_scale: float, contact_model: str, torsion: float):
        self.norm, self.torque_scale = norm, torque_scale
        self.contact_model, self.torsion = contact_model, torsion

    def compile(self, contacts, normals, com, mu, size: int | None = None) -> None:
        """Compile for batches of ``size`` rows before the first chunk (so it is timed apart)."""
        from jaxgws.solver import compile_for

        if self.contact_model != "hard":
            return  # compile_for knows hard fingers only: soft ones compile in the first chunk
        size = len(contacts) if size is None else size
        compile_for(
            contacts[:1],
            normals[:1],
            com[:1],
            mu=mu[:1],
            size=size,
            norm=self.norm,
            torque_scale=self.torque_scale,
        )

    def __call__(self, contacts, normals, com, mu, size: int | None = None) -> Chunk:
        from jaxgws.solver import quality

        r = quality(
            contacts,
            normals,
            com,
            mu=mu,
            norm=self.norm,
            torque_scale=self.torque_scale,
            contact_model=self.contact_model,
            torsion=self.torsion,
        )
        return np.asarray(r.q), np.asarray(r.force_closure)


def _cbf_scorer(norm: str, torque_scale: float, *_hard) -> Callable[..., Chunk]:
    """The seed paper's CBF Q (hard fingers: other contact models are refused at the boundary)."""
    from jaxgws.paper.cbf import q_distance

    def score(contacts, normals, com, mu, size=None) -> Chunk:
        q = np.asarray(q_distance(contacts, normals, com, mu=mu, torque_scale=torque_scale).q)
        return q, q > 0  # the paper's Q has no force-closure flag of its own

    return score


def _qhull_scorer(norm: str, torque_scale: float, *_hard) -> Callable[..., Chunk]:
    """Qhull-m with m = 8 pyramid sides, the paper's baseline (hard fingers)."""
    from jaxgws.paper.qhull import qhull_q

    def score(contacts, normals, com, mu, size=None) -> Chunk:
        q = np.asarray(
            qhull_q(contacts, normals, com, mu=mu, m=8, norm=norm, torque_scale=torque_scale)
        )
        return q, q > 0

    return score


# --method -> (the module it needs, its scorer factory); the baselines score hard fingers only.
METHODS: dict[str, tuple[str, Callable[..., Callable[..., Chunk]]]] = {
    "exact": ("jaxgws.solver", ExactScorer),
    "cbf": ("jaxgws.paper.cbf", _cbf_scorer),
    "qhull": ("jaxgws.paper.qhull", _qhull_scorer),
}


def make_scorer(
    method: str, norm: str, torque_scale: float, contact_model: str = "hard", torsion: float = 0.0
) -> Callable[..., Chunk]:
    """``score(contacts, normals, com, mu, size=None) -> (q, force_closure)`` on host batches."""
    module, factory = METHODS[method]
    try:
        return factory(norm, torque_scale, contact_model, torsion)
    except ImportError as err:
        raise CliError(
            f"--method {method} needs {module}, which cannot be imported: {err}"
        ) from err


# --------------------------------------------------------------------------- one file


class FileRun(NamedTuple):
    """One file's scoring job.

    Attributes:
      contacts, normals: ``(k, n, 3)``; com: ``(k, 3)``; mu: ``(k,)`` float64.
      manifest: the run's inputs and options (what a resumed run must match); key: its digest.
      folder: the chunk folder, ``OUTPUT.partial``.
    """

    contacts: np.ndarray
    normals: np.ndarray
    com: np.ndarray
    mu: np.ndarray
    manifest: dict[str, Any]
    key: str
    folder: str


def _check_file_run(args: argparse.Namespace) -> tuple[str, float]:
    """Every option of a one-file run checked before any work; ``(contact_model, torsion)``."""
    out_ext = check_suffix(args.output, RESULT_SUFFIXES, "the output")
    if out_ext == ".parquet" and not have_pyarrow():
        raise CliError(f"{args.output}: writing .parquet needs pyarrow; write .npz or .csv instead")
    if args.chunk < 1:
        raise CliError(f"--chunk must be >= 1, got {args.chunk}")
    check_object_args(args)
    model = contact_model_args(args)
    if model[0] != "hard" and args.method != "exact":
        raise CliError(f"--method {args.method} scores hard fingers only: use --method exact")
    if args.stop_after_chunks is not None and args.stop_after_chunks < 0:
        raise CliError("--stop-after-chunks must be >= 0")
    check_output(args.output)
    folder = args.output + ".partial"
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise CliError(f"{folder}: exists and is not a folder; remove it")
    if args.timings_json:
        check_output(args.timings_json, "--timings-json")
    return model


def _manifest(args, path: str, k: int, torque_scale: float, model, com, mu) -> dict[str, Any]:
    stat = os.stat(path)
    return {
        "input": os.path.abspath(path),
        "input_bytes": stat.st_size,
        "input_mtime_ns": stat.st_mtime_ns,
        "grasps": k,
        "chunk": args.chunk,
        "method": args.method,
        "norm": args.norm,
        "torque_scale": torque_scale,
        "contact_model": model[0],
        "torsion": model[1],
        "com": com.ravel().tolist() if com.ndim == 1 else "per grasp",
        "mu": float(mu) if mu.ndim == 0 else "per grasp",
        "float32": bool(args.float32),
    }


def _load_file_run(args: argparse.Namespace, path: str, model: tuple[str, float]) -> FileRun:
    """Read the file and resolve its centre of mass, mu and torque scale (options win)."""
    g = read_grasps(path)
    obj = object_args(args)
    com = obj.com if obj.com is not None else g.com
    if com is None:
        raise CliError(f"{path}: no centre of mass in the file: give --mesh or --com")
    mu = np.asarray(args.mu if args.mu is not None else (g.mu if g.mu is not None else DEFAULT_MU))
    k = g.contacts.shape[0]
    manifest = _manifest(args, path, k, obj.torque_scale, model, np.asarray(com), mu)
    com_b = np.broadcast_to(com, (k, 3))
    mu_b = np.broadcast_to(mu, (k,)).astype(np.float64)
    key = run_key(manifest)
    return FileRun(g.contacts, g.normals, com_b, mu_b, manifest, key, args.output + ".partial")


def run(args: argparse.Namespace) -> int:
    """``jaxgws score``; 0 when done, 3 when stopped by ``--stop-after-chunks``."""
    if is_dataset_run(args):
        return run_dataset(args)
    setup_devices(args)
    t0 = time.perf_counter()
    model = _check_file_run(args)
    job = _load_file_run(args, args.grasps[0], model)
    setup_jax(args)
    scorer = make_scorer(args.method, args.norm, job.manifest["torque_scale"], *model)
    fresh = not os.path.isdir(job.folder)
    prepare_partial(job.folder, job.manifest, args.resume)
    try:
        return _score_file(args, job, scorer, t0)
    except BaseException:
        if fresh:
            drop_unstarted(job.folder)
        raise


def _score_file(args: argparse.Namespace, job: FileRun, scorer, t0: float) -> int:
    """Score the chunks not yet in the folder, then write the output and drop the folder."""
    k = len(job.contacts)
    sizes = [min(args.chunk, k - s) for s in range(0, k, args.chunk)]
    done = {i: r for i, b in enumerate(sizes) if (r := read_chunk(job.folder, b, job.key, i))}
    timings = {"load": time.perf_counter() - t0, "compile": 0.0, "compute": 0.0, "write": 0.0}
    todo = [i for i in range(len(sizes)) if i not in done]
    if todo and hasattr(scorer, "compile"):
        t = time.perf_counter()
        first = slice(todo[0] * args.chunk, todo[0] * args.chunk + 1)
        scorer.compile(
            job.contacts[first],
            job.normals[first],
            job.com[:1],
            job.mu[:1],
            size=min(args.chunk, k),
        )
        timings["compile"] = time.perf_counter() - t
    ran = _score_chunks(args, job, scorer, todo, done, timings)
    if ran < len(todo):
        return 3
    fc = _write_output(args, job, done, timings)
    timings.update(grasps=k, chunks=len(sizes), computed_chunks=ran)
    _write_timings(args, timings)
    fresh = len(todo) == len(sizes)  # a rate only when this run computed every chunk
    speed = f", {rate(k, timings['compute'])} grasps/s" if fresh and timings["compute"] > 0 else ""
    say(
        args,
        f"scored {k} grasps ({int(fc.sum())} force closure) with --method {args.method} "
        f"{devices_text()}{speed}; wrote {args.output}",
    )
    return 0


def _score_chunks(args, job: FileRun, scorer, todo: list[int], done: dict, timings) -> int:
    """Score the chunks ``todo`` into ``done`` and the folder; how many ran (fewer: stopped)."""
    k, size = len(job.contacts), min(args.chunk, len(job.contacts))
    with progress(args, k, "grasp", initial=sum(len(r[0]) for r in done.values())) as bar:
        for ran, i in enumerate(todo):
            if args.stop_after_chunks is not None and ran >= args.stop_after_chunks:
                bar.close()
                say(args, f"stopped after {ran} chunks; rerun with --resume to finish")
                return ran
            s = slice(i * args.chunk, (i + 1) * args.chunk)
            t = time.perf_counter()
            # Every chunk is padded to `size` rows: one compilation serves them all.
            q, fc = scorer(job.contacts[s], job.normals[s], job.com[s], job.mu[s], size=size)
            timings["compute"] += time.perf_counter() - t
            t = time.perf_counter()
            done[i] = (np.asarray(q, dtype=np.float64), np.asarray(fc, dtype=bool))
            write_chunk(job.folder, job.key, i, *done[i])
            timings["write"] += time.perf_counter() - t
            bar.update(len(q))
    return len(todo)


def _write_output(args, job: FileRun, done: dict[int, Chunk], timings) -> np.ndarray:
    """Write the result file from every chunk, then drop the folder; the force-closure flags."""
    t = time.perf_counter()
    q = np.concatenate([done[i][0] for i in range(len(done))])
    fc = np.concatenate([done[i][1] for i in range(len(done))])
    meta = {name: v for name, v in job.manifest.items() if name in _RESULT_META}
    meta["mu"] = job.mu[0] if job.manifest["mu"] != "per grasp" else job.mu
    try:
        write_results(args.output, q, fc, meta)
    except OSError as err:
        raise CliError(
            f"{args.output}: cannot write ({err.strerror}); the chunks are kept in {job.folder}, "
            "rerun with --resume"
        ) from err
    shutil.rmtree(job.folder)
    timings["write"] += time.perf_counter() - t
    return fc


def _write_timings(args: argparse.Namespace, timings: dict[str, Any]) -> None:
    if not args.timings_json:
        return
    text = json.dumps(timings, indent=1).encode()
    try:
        atomic_write(args.timings_json, lambda fh: fh.write(text))
    except OSError as err:  # the results are written: say so
        raise CliError(
            f"wrote {args.output}, but not {args.timings_json} ({err.strerror})"
        ) from err


# --------------------------------------------------------------------------- datasets


def is_dataset_run(args: argparse.Namespace) -> bool:
    """Whether the arguments ask for a dataset run (not the one-file path)."""
    first = args.grasps[0]
    return (
        len(args.grasps) > 1
        or args.engine is not None
        or args.sample is not None
        or os.path.isdir(first)
        or (not os.path.exists(first) and glob.has_magic(first))
    )


def _check_dataset_run(args: argparse.Namespace) -> Sampling | None:
    """The options a dataset run refuses, checked before any work; the sampling of ``--sample``."""
    if args.method != "exact":
        raise CliError(f"--method {args.method} scores one file at a time; give one input file")
    check_object_args(args)
    if args.sample is None:
        return None
    if args.mesh is not None or args.torque_scale == "mesh":
        raise CliError("with --sample the inputs are the meshes: drop --mesh / --torque-scale mesh")
    try:
        return Sampling(args.sample, args.contacts, args.sampler, args.seed).check()
    except ValueError as err:  # name the option, not the field
        raise CliError(
            str(err).replace("sample.count", "--sample").replace("sample.", "--")
        ) from err


def run_dataset(args: argparse.Namespace) -> int:
    """Several inputs or ``--engine``: :func:`jaxgws.dataset.score_dataset` into a folder."""
    from jaxgws.dataset import DatasetError, score_dataset

    sample = _check_dataset_run(args)
    model, torsion = contact_model_args(args)
    engine = args.engine or "local"
    if engine == "local":
        setup_devices(args)
    obj = object_args(args)
    setup_jax(args)
    try:
        s = score_dataset(
            args.grasps,
            args.output,
            mu=args.mu,
            com=obj.com,
            norm=args.norm,
            torque_scale=obj.torque_scale,
            contact_model=model,
            torsion=torsion,
            sample=sample,
            engine=engine,
            address=args.address,
            workers=args.workers,
            block_size=args.chunk,
            resume=args.resume,
            float32=args.float32,
            progress=not args.quiet,
        )
    except DatasetError:
        raise  # one line naming the files, exit status 2 (a GraspFileError)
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
    speed = f", {s.rows / s.seconds:,.0f} rows/s" if s.computed and not s.reused else ""
    say(
        args,
        f"scored {s.rows} grasps ({s.force_closure} force closure) from {len(s.files)} "
        f"files with --engine {engine} in {s.seconds:.1f} s{speed}; wrote {s.output}",
    )
    return 0


COMMAND = Command("score", HELP, configure, run)
