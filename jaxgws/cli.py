"""The ``jaxgws`` command line: ``demo``, ``score``, ``sample`` (and plug-in commands).

Each subcommand is one ``configure(parser)`` function plus one ``run(args) -> int`` function,
registered with :func:`command`. Modules named in ``EXTENSIONS`` are imported when they exist and
register their own commands the same way, e.g. ``jaxgws/cli_synth.py``::

    from jaxgws.cli import command

    def _configure(p): p.add_argument("--mesh", required=True)

    @command("synth", "optimise grasps on a mesh", _configure)
    def synth(args) -> int: ...

Keep module-level imports of such modules light (import JAX inside ``run``): the parser, and so
``jaxgws --help``, is built from all of them.

User errors (bad files, bad options, an output path that cannot be written) print one line
``jaxgws: error: ...`` and exit with status 2, without a traceback, before any work is done.

Grasp and result files are read and written by :mod:`jaxgws.grasp_files` (formats there).
Command-line values win over values stored in the file (``--com`` / ``--mesh`` over ``com``,
``--mu`` over ``mu``); ``mu`` defaults to 0.3.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib
import importlib.util
import json
import os
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from jaxgws.grasp_files import (
    RESULT_SUFFIXES,
    GraspFileError,
    atomic_write,
    check_suffix,
    check_writable,
    have_pyarrow,
    read_grasps,
    write_grasps,
    write_results,
)

EXTENSIONS = ("jaxgws.cli_synth",)
DEFAULT_MU = 0.3
FORMATS = """grasp files (k grasps of n contacts, normals pointing INTO the object):
  .npz  arrays contacts, normals (k, n, 3); optional com (3,) or (k, 3), mu () or (k,)
  .npy  float array (k, n, 6): point then normal of each contact; or a structured
        array of k records with fields contacts, normals of shape (n, 3)
  .csv  header p0x,p0y,p0z,n0x,n0y,n0z,p1x,... (any order, optional mu), one grasp per row
command-line --com/--mesh and --mu win over the file's com and mu (default mu 0.3)"""


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


@dataclass(frozen=True)
class Command:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {}


def command(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None]):
    """Decorator registering ``run(args) -> int`` as subcommand ``name``."""

    def register(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = Command(name, help, configure, run)
        return run

    return register


def _load_extensions() -> None:
    for module in EXTENSIONS:
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:
            found = False
        if not found:
            continue
        try:
            importlib.import_module(module)
        except Exception as err:  # a broken plug-in must not take the other commands down
            print(f"jaxgws: warning: could not load {module}: {err}", file=sys.stderr)


def _say(args: argparse.Namespace, *lines: str) -> None:
    if not getattr(args, "quiet", False):
        for line in lines:
            print(line, file=sys.stderr)


def _rate(count: int, seconds: float) -> str:
    rate = count / seconds
    return f"{rate:,.0f}" if rate >= 100 else f"{rate:.3g}"


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _add_cpu_devices(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="CPU devices to split the batch over (default: one per core when JAX runs on the "
        "CPU; 1 turns it off)",
    )


def _devices_text() -> str:
    import jax

    devices = jax.local_devices()
    kind = devices[0].platform.upper() if devices[0].platform != "cpu" else "CPU"
    return f"on {len(devices)} {kind} device{'s' if len(devices) > 1 else ''}"


def _setup_jax(args: argparse.Namespace) -> None:
    import jax

    # Q's accuracy targets are stated for float64; --float32 trades them for speed on accelerators.
    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    # Compiling the exact solver takes seconds; a persistent cache makes later runs start at once.
    # JAXGWS_CACHE_DIR="" turns it off; JAX's own JAX_COMPILATION_CACHE_DIR wins when set.
    default = os.path.join(os.path.expanduser("~"), ".cache", "jaxgws", "xla")
    cache = os.environ.get("JAXGWS_CACHE_DIR", default)
    if cache and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)


def _setup_devices(args: argparse.Namespace) -> None:
    """Set the CPU device count; first thing in a command, before anything runs JAX."""
    import jax

    # One XLA CPU device runs the solver's small batched kernels on about one core; one device per
    # core runs the blocks of a batch concurrently (quality splits its batch over local devices).
    # Only a fresh process can choose: the count is fixed once JAX has run anything.
    count = getattr(args, "cpu_devices", None)
    forced = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if count is None and (forced or not getattr(args, "_fresh_process", False)):
        return
    count = _cpu_count() if count is None else count
    if count < 1:
        raise CliError(f"--cpu-devices must be >= 1, got {count}")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        print("jaxgws: warning: JAX is already running; --cpu-devices ignored", file=sys.stderr)


def _add_contact_model(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--contact-model",
        choices=("hard", "soft"),
        default="hard",
        help="hard fingers (point contacts with friction) or soft ones (with torsional friction)",
    )
    p.add_argument(
        "--torsion",
        type=float,
        default=None,
        metavar="GAMMA",
        help="torsional friction coefficient gamma (m) of soft fingers, |tau_n| <= gamma f_n",
    )


def contact_model_args(args: argparse.Namespace) -> tuple[str, float]:
    """``(contact_model, torsion)`` of ``--contact-model``/``--torsion``, checked."""
    model, torsion = args.contact_model, args.torsion
    if model == "hard":
        if torsion is not None:
            raise CliError("--torsion is for soft fingers: add --contact-model soft")
        return model, 0.0
    if torsion is None:
        raise CliError("--contact-model soft needs --torsion GAMMA (m)")
    check_number("--torsion", torsion, minimum=0.0)
    return model, float(torsion)


def check_number(
    name: str, value: float, *, minimum: float | None = None, above: float | None = None
) -> None:
    """Raise a :class:`CliError` unless ``value`` is finite and ``>= minimum`` / ``> above``."""
    if not np.isfinite(value):
        raise CliError(f"{name} must be a finite number, got {value}")
    if minimum is not None and value < minimum:
        raise CliError(f"{name} must be >= {minimum:g}, got {value}")
    if above is not None and value <= above:
        raise CliError(f"{name} must be > {above:g}, got {value}")


def check_output(path: str, what: str = "the output") -> None:
    """The output path's checks (:func:`jaxgws.grasp_files.check_writable`) as a user error."""
    try:
        check_writable(path, what)
    except GraspFileError as err:
        raise CliError(str(err)) from err


# --------------------------------------------------------------------------- scoring


class _StagedExact:
    """The exact scorer: ``quality`` on host arrays, over all local devices (see make_scorer)."""

    def __init__(self, norm: str, torque_scale: float, contact_model: str = "hard", torsion=0.0):
        self.norm, self.torque_scale = norm, torque_scale
        self.contact_model, self.torsion = contact_model, torsion

    def compile(self, contacts, normals, com, mu, size: int | None = None) -> None:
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

    def __call__(self, contacts, normals, com, mu, size: int | None = None):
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


def make_scorer(
    method: str, norm: str, torque_scale: float, contact_model: str = "hard", torsion: float = 0.0
) -> Callable[..., tuple]:
    """``score(contacts, normals, com, mu) -> (q, force_closure)`` on flat batches (host arrays).

    ``"exact"`` runs :func:`jaxgws.quality.quality` (compiled once per chunk size) in its staged
    form, which skips the descent for grasps a seed already certifies as not force closure, with
    every block split over the local devices. ``"cbf"`` and ``"qhull"`` call the reproduction paths
    as they are (their force-closure flag is ``q > 0``; hard fingers only).
    """
    if method == "exact":
        return _StagedExact(norm, torque_scale, contact_model, torsion)
    if method == "cbf":
        from jaxgws.paper import cbf

        def score_cbf(c, n, com, mu, size=None):
            q = np.asarray(cbf.q_distance(c, n, com, mu=mu, torque_scale=torque_scale).q)
            return q, q > 0

        return score_cbf
    from jaxgws.paper import qhull

    def score_qhull(c, n, com, mu, size=None):
        q = np.asarray(qhull.qhull_q(c, n, com, mu=mu, m=8, norm=norm, torque_scale=torque_scale))
        return q, q > 0

    return score_qhull


def _import_scorer(
    method: str, norm: str, torque_scale: float, contact_model: str = "hard", torsion: float = 0.0
):
    module = {"exact": "jaxgws.solver", "cbf": "jaxgws.paper.cbf", "qhull": "jaxgws.paper.qhull"}[
        method
    ]
    try:
        return make_scorer(method, norm, torque_scale, contact_model, torsion)
    except ImportError as err:
        raise CliError(
            f"--method {method} needs {module}, which cannot be imported: {err}"
        ) from err


def _chunk_name(i: int) -> str:
    return f"chunk_{i:06d}.npz"


def _run_key(manifest: dict[str, Any]) -> str:
    """A digest of the run's inputs and options: chunks of another run do not verify."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def _chunk_digest(key: str, i: int, q: np.ndarray, fc: np.ndarray) -> str:
    h = hashlib.sha256(f"{key}:{i}:".encode())
    h.update(np.ascontiguousarray(q, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(fc, dtype=np.uint8).tobytes())
    return h.hexdigest()


def _write_chunk(path: str, key: str, i: int, q: np.ndarray, fc: np.ndarray) -> None:
    digest = np.array(_chunk_digest(key, i, q, fc))
    atomic_write(path, lambda fh: np.savez(fh, q=q, force_closure=fc, sha256=digest))


def _read_chunk(path: str, size: int, key: str, i: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A finished chunk, or None when it is missing, unreadable or fails its checksum."""
    try:
        with np.load(path, allow_pickle=False) as d:
            q, fc, digest = d["q"], d["force_closure"], str(d["sha256"])
    except Exception:
        return None  # unreadable: recompute it
    if q.shape != (size,) or fc.shape != (size,) or q.dtype != np.float64 or fc.dtype != bool:
        return None
    return (q, fc) if digest == _chunk_digest(key, i, q, fc) else None


def _drop_unstarted(folder: str) -> None:
    """Remove a partial folder that holds no chunk, so that it cannot block a corrected rerun."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    if not any(n.startswith("chunk_") for n in names):
        shutil.rmtree(folder, ignore_errors=True)


def _prepare_partial(folder: str, manifest: dict[str, Any], resume: bool) -> None:
    """Create the partial-output folder, or check that the one being resumed matches."""
    path = os.path.join(folder, "manifest.json")
    if os.path.isdir(folder):
        if not resume:
            raise CliError(
                f"{folder} holds the chunks of an earlier, unfinished run: pass --resume to "
                "continue it, or delete the folder to start again"
            )
        try:
            with open(path) as fh:
                old = json.load(fh)
        except (OSError, ValueError) as err:
            raise CliError(
                f"{path}: cannot read the manifest of the run to resume ({err})"
            ) from err
        diff = [k for k in manifest if old.get(k) != manifest[k]]
        if diff:
            what = ", ".join(f"{k}: {old.get(k)!r} then, {manifest[k]!r} now" for k in diff)
            raise CliError(
                f"{folder} was made with other inputs or options ({what}); delete it or rerun "
                "with the same ones"
            )
        return
    os.makedirs(folder)
    atomic_write(path, lambda fh: fh.write(json.dumps(manifest, indent=1).encode()))


def _progress(args: argparse.Namespace, total: int, initial: int, unit: str):
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        initial=initial,
        unit=unit,
        file=sys.stderr,
        disable=args.quiet or not sys.stderr.isatty(),
        dynamic_ncols=True,
    )


def _configure_score(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "grasps",
        nargs="+",
        help="grasp file: .npz, .npy, .csv or .parquet (see `jaxgws --help`); several files, "
        "folders or glob patterns score a dataset into a Parquet folder (jaxgws/dataset.py)",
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
    p.add_argument("--method", choices=("exact", "cbf", "qhull"), default="exact")
    _add_contact_model(p)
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
    _add_cpu_devices(p)
    p.add_argument("--stop-after-chunks", type=int, default=None, help=argparse.SUPPRESS)
    _add_dataset_options(p)


def _add_dataset_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--engine",
        choices=("local", "ray"),
        default=None,
        help="dataset runs: this process (local, the default) or Ray (pip install 'jaxgws[ray]')",
    )
    p.add_argument("--address", help="Ray cluster to join (default: start one on this machine)")
    p.add_argument("--workers", type=int, help="Ray actors (default: one per GPU, else per core)")


@command("score", "score grasps from a file (Ferrari-Canny Q and force closure)", _configure_score)
def run_score(args: argparse.Namespace) -> int:
    from jaxgws import dataset

    if dataset.is_dataset_run(args):
        return dataset.run_cli(args)
    args.grasps = args.grasps[0]
    _setup_devices(args)
    t0 = time.perf_counter()
    out_ext = check_suffix(args.output, RESULT_SUFFIXES, "the output")
    if out_ext == ".parquet" and not have_pyarrow():
        raise CliError(f"{args.output}: writing .parquet needs pyarrow; write .npz or .csv instead")
    if args.chunk < 1:
        raise CliError(f"--chunk must be >= 1, got {args.chunk}")
    if args.mu is not None:
        check_number("--mu", args.mu, above=0.0)
    if args.com is not None:
        for value in args.com:
            check_number("--com", value)
    contact_model, torsion = contact_model_args(args)
    if contact_model != "hard" and args.method != "exact":
        raise CliError(f"--method {args.method} scores hard fingers only: use --method exact")
    if args.stop_after_chunks is not None and args.stop_after_chunks < 0:
        raise CliError("--stop-after-chunks must be >= 0")
    if args.torque_scale == "mesh":
        if args.mesh is None:
            raise CliError("--torque-scale mesh needs --mesh")
    else:
        try:
            torque_scale = float(args.torque_scale)
        except ValueError:
            raise CliError(
                f"--torque-scale must be a number or 'mesh', not {args.torque_scale!r}"
            ) from None
        check_number("--torque-scale", torque_scale, minimum=0.0)
    check_output(args.output)
    folder = args.output + ".partial"
    if os.path.lexists(folder) and not os.path.isdir(folder):
        raise CliError(f"{folder}: exists and is not a folder; remove it")
    if args.timings_json:
        check_output(args.timings_json, "--timings-json")
    g = read_grasps(args.grasps)
    k = g.contacts.shape[0]

    mesh = None
    if args.mesh is not None:
        from jaxgws.mesh import load_mesh

        try:
            mesh = load_mesh(args.mesh)
        except ValueError as err:
            raise CliError(str(err)) from err
    if args.com is not None:
        com = np.asarray(args.com, dtype=np.float64)
    elif mesh is not None:
        com = np.asarray(mesh.com)
    elif g.com is not None:
        com = g.com
    else:
        raise CliError(f"{args.grasps}: no centre of mass in the file: give --mesh or --com")
    if args.torque_scale == "mesh":
        torque_scale = 1.0 / mesh.length
    mu = np.asarray(args.mu if args.mu is not None else (g.mu if g.mu is not None else DEFAULT_MU))
    com_b = np.broadcast_to(com, (k, 3))
    mu_b = np.broadcast_to(mu, (k,)).astype(np.float64)

    _setup_jax(args)
    scorer = _import_scorer(args.method, args.norm, torque_scale, contact_model, torsion)
    stat = os.stat(args.grasps)
    manifest = {
        "input": os.path.abspath(args.grasps),
        "input_bytes": stat.st_size,
        "input_mtime_ns": stat.st_mtime_ns,
        "grasps": k,
        "chunk": args.chunk,
        "method": args.method,
        "norm": args.norm,
        "torque_scale": torque_scale,
        "contact_model": contact_model,
        "torsion": torsion,
        "com": np.asarray(com).ravel().tolist() if np.ndim(com) == 1 else "per grasp",
        "mu": float(mu) if mu.ndim == 0 else "per grasp",
        "float32": bool(args.float32),
    }
    fresh = not os.path.isdir(folder)
    _prepare_partial(folder, manifest, args.resume)
    try:
        return _score_chunks(args, g, com_b, mu_b, scorer, manifest, folder, t0)
    except BaseException:
        if fresh:
            _drop_unstarted(folder)
        raise


def _score_chunks(args, g, com_b, mu_b, scorer, manifest, folder, t0) -> int:
    """Score the chunks not yet in ``folder``, then write the output and drop the folder."""
    k = g.contacts.shape[0]
    key = _run_key(manifest)
    starts = list(range(0, k, args.chunk))
    done = {
        i: r
        for i, s in enumerate(starts)
        if (r := _read_chunk(os.path.join(folder, _chunk_name(i)), min(args.chunk, k - s), key, i))
    }
    t_load = time.perf_counter() - t0

    t_compile = t_compute = t_write = 0.0
    todo = [i for i in range(len(starts)) if i not in done]
    size = min(args.chunk, k)  # every chunk is padded to this: one compilation
    if todo and hasattr(scorer, "compile"):
        t = time.perf_counter()
        s = starts[todo[0]]
        first = (g.contacts[s : s + 1], g.normals[s : s + 1], com_b[:1], mu_b[:1])
        scorer.compile(*first, size=size)
        t_compile = time.perf_counter() - t
    ran = 0
    bar = _progress(args, k, sum(len(r[0]) for r in done.values()), "grasp")
    with bar:
        for i in todo:
            if args.stop_after_chunks is not None and ran >= args.stop_after_chunks:
                bar.close()
                _say(args, f"stopped after {ran} chunks; rerun with --resume to finish")
                return 3
            s = slice(starts[i], starts[i] + args.chunk)
            t = time.perf_counter()
            q, fc = scorer(g.contacts[s], g.normals[s], com_b[s], mu_b[s], size=size)
            t_compute += time.perf_counter() - t
            t = time.perf_counter()
            q, fc = np.asarray(q, dtype=np.float64), np.asarray(fc, dtype=bool)
            _write_chunk(os.path.join(folder, _chunk_name(i)), key, i, q, fc)
            t_write += time.perf_counter() - t
            done[i] = (q, fc)
            ran += 1
            bar.update(len(q))

    t = time.perf_counter()
    q = np.concatenate([done[i][0] for i in range(len(starts))])
    fc = np.concatenate([done[i][1] for i in range(len(starts))])
    kept = ("method", "norm", "torque_scale", "contact_model", "torsion")
    meta = {name: v for name, v in manifest.items() if name in kept}
    meta["mu"] = mu_b[0] if manifest["mu"] != "per grasp" else mu_b
    try:
        write_results(args.output, q, fc, meta)
    except OSError as err:
        raise CliError(
            f"{args.output}: cannot write ({err.strerror}); the chunks are kept in {folder}, "
            "rerun with --resume"
        ) from err
    shutil.rmtree(folder)
    t_write += time.perf_counter() - t

    timings = {"load": t_load, "compile": t_compile, "compute": t_compute, "write": t_write}
    timings.update(grasps=k, chunks=len(starts), computed_chunks=ran)
    if args.timings_json:
        text = json.dumps(timings, indent=1).encode()
        try:
            atomic_write(args.timings_json, lambda fh: fh.write(text))
        except OSError as err:  # the results are written: say so
            raise CliError(
                f"wrote {args.output}, but not {args.timings_json} ({err.strerror})"
            ) from err
    rate = f", {_rate(k, t_compute)} grasps/s" if t_compute > 0 and ran == len(starts) else ""
    _say(
        args,
        f"scored {k} grasps ({int(fc.sum())} force closure) with --method {args.method} "
        f"{_devices_text()}{rate}; wrote {args.output}",
    )
    return 0


# --------------------------------------------------------------------------- sample


def _configure_sample(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", required=True, help="bundled object id or mesh file")
    p.add_argument("--contacts", type=int, default=3, help="contacts per grasp (default 3)")
    p.add_argument("--count", type=int, default=1000, help="number of grasps (default 1000)")
    p.add_argument("--method", choices=("uniform", "antipodal"), default="uniform")
    p.add_argument("--normals", choices=("face", "vertex"), default="face")
    p.add_argument(
        "--mu",
        type=float,
        default=DEFAULT_MU,
        help="stored with the grasps; the antipodal sampler aims for it",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", required=True, help="grasp file: .npz (or .csv)")
    p.add_argument("--quiet", action="store_true")


@command(
    "sample", "sample candidate grasps on a mesh, in the format `score` reads", _configure_sample
)
def run_sample(args: argparse.Namespace) -> int:
    from jaxgws.mesh import load_mesh
    from jaxgws.sampling import sample_grasps

    check_suffix(args.output, (".npz", ".csv"), "a grasp output")
    if args.contacts < 2 or args.count < 1:
        raise CliError("--contacts must be >= 2 and --count >= 1")
    check_number("--mu", args.mu, above=0.0)
    check_output(args.output)
    try:
        mesh = load_mesh(args.mesh)
    except ValueError as err:
        raise CliError(str(err)) from err
    rng = np.random.default_rng(args.seed)
    step = 10_000  # one Generator through all blocks: the grasps depend only on the seed
    parts = []
    with _progress(args, args.count, 0, "grasp") as bar:
        for s in range(0, args.count, step):
            m = min(step, args.count - s)
            parts.append(
                sample_grasps(
                    mesh,
                    args.contacts,
                    m,
                    method=args.method,
                    normals=args.normals,
                    seed=rng,
                    mu=args.mu,
                )
            )
            bar.update(m)
    contacts = np.concatenate([p.contacts for p in parts])
    normals = np.concatenate([p.normals for p in parts])
    faces = np.concatenate([p.faces for p in parts])
    if args.output.lower().endswith(".npz"):
        write_grasps(args.output, contacts, normals, mesh.com, args.mu, faces=faces, mesh=mesh.name)
    else:
        write_grasps(args.output, contacts, normals, mesh.com, args.mu)
    _say(args, f"sampled {args.count} grasps on {mesh.name} ({args.method}); wrote {args.output}")
    return 0


# --------------------------------------------------------------------------- demo


def _configure_demo(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", default="011_banana", help="bundled object id or mesh file")
    p.add_argument("--contacts", type=int, default=3)
    p.add_argument("--count", type=int, default=512)
    p.add_argument("--mu", type=float, default=DEFAULT_MU)
    p.add_argument(
        "--method", choices=("uniform", "antipodal"), default="antipodal", help="sampler"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--top", type=int, default=5, help="rows of the table (default 5)")
    p.add_argument("-o", "--output", default="demo.png", help="PNG of the best grasp")
    p.add_argument("--float32", action="store_true", help=argparse.SUPPRESS)
    _add_cpu_devices(p)


@command("demo", "sample, score and plot grasps on a bundled object", _configure_demo)
def run_demo(args: argparse.Namespace) -> int:
    _setup_devices(args)
    from jaxgws.mesh import load_mesh
    from jaxgws.sampling import sample_grasps

    if args.contacts < 2 or args.count < 1:
        raise CliError("--contacts must be >= 2 and --count >= 1")
    if args.top < 1:
        raise CliError(f"--top must be >= 1, got {args.top}")
    check_number("--mu", args.mu, above=0.0)
    check_output(args.output)
    _setup_jax(args)
    try:
        mesh = load_mesh(args.object)
    except ValueError as err:
        raise CliError(str(err)) from err
    t = time.perf_counter()
    g = sample_grasps(
        mesh, args.contacts, args.count, method=args.method, seed=args.seed, mu=args.mu
    )
    t_sample = time.perf_counter() - t
    scorer = _import_scorer("exact", "linf", 1.0)
    com = np.broadcast_to(mesh.com, (args.count, 3))
    mu = np.full(args.count, args.mu)
    t = time.perf_counter()
    scorer.compile(g.contacts, g.normals, com, mu)
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    q, fc = scorer(g.contacts, g.normals, com, mu)
    t_score = time.perf_counter() - t

    order = np.argsort(-q, kind="stable")
    print(
        f"{mesh.name}: {args.count} {args.method} grasps of {args.contacts} contacts, "
        f"mu = {args.mu}, L-inf, torque scale 1/m"
    )
    print(f"force closure: {int(fc.sum())} of {args.count} ({100 * fc.mean():.1f}%)")
    print(f"{'rank':>4} {'grasp':>6} {'Q':>12}  force closure")
    for r, i in enumerate(order[: args.top], start=1):
        print(f"{r:>4} {i:>6} {q[i]:>12.4e}  {'yes' if fc[i] else 'no'}")
    print(
        f"sampling {t_sample:.2f} s; compile {t_compile:.2f} s; scoring {t_score:.2f} s = "
        f"{_rate(args.count, t_score)} grasps/s after compilation, {_devices_text()}"
    )
    best = int(order[0])
    _plot_png(
        mesh,
        g.contacts[best],
        g.normals[best],
        args.mu,
        f"{mesh.name}: Q = {q[best]:.3e}",
        args.output,
    )
    print(f"wrote {args.output} (grasp {best})")
    return 0


def _plot_png(mesh, contacts, normals, mu, title, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxgws.plot import plot_grasp

    fig = plot_grasp(mesh, contacts, normals, mu=mu, title=title)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    _load_extensions()
    parser = argparse.ArgumentParser(
        prog="jaxgws",
        description="Exact, batched Ferrari-Canny grasp quality. Try `jaxgws demo`.",
        epilog=FORMATS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jaxgws`` and ``python -m jaxgws``; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error argparse already printed
        return int(exc.code or 0)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    # Run as a program (not called from Python): JAX has not started, so its devices can be set.
    args._fresh_process = argv is None
    try:
        return int(args._run(args))
    except (CliError, GraspFileError) as err:
        print(f"jaxgws: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        where = getattr(args, "output", None)
        hint = (
            f"; finished chunks are kept in {where}.partial, rerun with --resume"
            if args.command == "score"
            else ""
        )
        print(f"jaxgws: interrupted{hint}", file=sys.stderr)
        return 130


if __name__ == "__main__":  # `python -m jaxgws.cli`: use the importable module's registry
    from jaxgws.cli import main as _main

    sys.exit(_main())
