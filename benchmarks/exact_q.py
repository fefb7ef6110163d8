"""Accuracy and speed of the exact Ferrari–Canny solver on random YCB grasps.

Protocol: contacts drawn uniformly on the mesh surface (``sampling.sample_grasps``, face normals,
inward), mu = 0.3, torque_scale = 1, L-inf, centre of mass = mean of the mesh vertices (as the
certified sets in ``tests/data``); 3 contacts on the banana, 4 on the power drill, 5 on the bleach
cleanser. Candidates are drawn in batches of ``--batch`` grasps and scored with
``quality.ferrari_canny``; the first batch is the throughput batch.

Per object:

- accuracy against ``reference.certified_solve`` (tol 1e-8; the same solve as ``certified_q``):
  the first ``--accuracy-grasps`` candidates with exact Q > 0, each confirmed force closure by the
  certified upper bound > 0, relative error ``(q - upper) / upper`` (q below the certified lower
  bound would be a solver bug: the min is printed too); and the first ``--nonfc-grasps``
  candidates with exact Q = 0 from the same draw, certified too: a certified Q > 0 among them is a
  force-closure grasp the solver missed. Non-FC grasps (certified Q = 0) are counted with exact
  q == 0.0 exactly.
- ``--cpu-devices`` (default: one per core): the process's CPU devices; ``ferrari_canny`` splits
  each batch over all of them and runs them concurrently. Throughput is timed on all devices and,
  in the same run, on one (``devices=`` the first).
- throughput of ``ferrari_canny`` on the ``--batch`` candidates (FC or not; the solver skips the
  descent for grasps a seed certifies as Q = 0) and on ``--batch`` FC grasps only (the pool's FC
  grasps repeated), after compilation:
  median of ``--repeats`` timings; compile time = first call minus that median.
- the same two batches through ``jax.jit(ferrari_canny)`` and
  ``jax.jit(jax.value_and_grad(sum of ferrari_canny))`` (the CPU compile options passed on CPU), as
  a gradient-based synthesis loop runs the solver, and the largest relative difference of the jit
  results to the eager ones (``--no-jit`` skips them).
- ``--device``: the JAX platform (``cpu``, ``gpu``, ...; default JAX's); the references run on CPU.
- per-grasp time ratios (exact solver on the FC-only batch): certified (median over the accuracy grasps) and Qhull-8 L-inf
  (``jaxgws.paper.qhull.qhull_q``, median over ``--qhull-grasps`` of the accuracy grasps) against the exact
  solver's batched per-grasp time.
- ``--float32``: the same accuracy grasps and throughput batch in float32.
- antipodal pool (``--antipodal-pool``, default 1000; 0 skips it; ``--only-pool`` runs only it):
  antipodal candidates (``sample_grasps(..., method="antipodal")``, the pool's own seed) in
  batches of ``--batch`` until the solver finds that many force-closure grasps; each is certified
  at ``COARSE_TOL`` on a process pool over ``--pool-cores`` and, where that bracket leaves open on
  which side of 1e-3 or 1e-2 the excess ``(q - Q)/Q`` lies, again at ``FINE_TOL``. The solver's q
  is ``h`` at a direction, so q >= Q: the excess lies between ``(q - upper)/upper`` and
  ``(q - lower)/lower``. The first ``--antipodal-nonfc`` candidates the solver scores 0 are
  certified too (a certified Q > 0 is a missed force-closure grasp).

Grasps off by more than 1e-3 (or wrongly 0 / wrongly > 0; in the antipodal pool, those not proved
within 1e-3) are saved to ``/tmp/exactq_failures.npz`` (keys ``OBJECT_*``, ``OBJECT_antipodal_*``).

Usage: ``python benchmarks/exact_q.py`` (defaults, ~25 min on 2 cores, half of it the antipodal
pool), ``--quick`` (smoke run), ``--only-pool`` (the antipodal pool alone, written to
``benchmarks/results/antipodal_pool.md`` unless ``--out`` says otherwise).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import multiprocessing
import os
import pathlib
import platform
import subprocess
import sys
import time
from typing import NamedTuple

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxgws  # noqa: E402
from jaxgws import ferrari_canny, reference  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.paper import qhull  # noqa: E402
from jaxgws.solver.xla_options import options_for  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "exact_q.md"
FAILURES = pathlib.Path("/tmp/exactq_failures.npz")
MU = 0.3
TORQUE_SCALE = 1.0
TOL = 1e-8
CONTACTS = {"011_banana": 3, "035_power_drill": 4, "021_bleach_cleanser": 5}
MAX_BATCHES = 40  # candidate batches drawn at most per object while looking for FC grasps
POOL_OUT = ROOT / "benchmarks" / "results" / "antipodal_pool.md"
POOL_SEED = 18  # the antipodal pool's stream, apart from the uniform draw's
# lower >= (1 - 3e-4) Q proves q within 1e-3 of Q wherever q <= (1 + 7e-4) Q: only grasps near or
# beyond a threshold need the fine bracket.
COARSE_TOL = 3e-4
FINE_TOL = 1e-7
THRESHOLDS = (1e-3, 1e-2)

TARGETS = (
    "median relative error <= 1e-6; 99.5% within 1e-3; none beyond 1e-2; non-FC exactly 0; "
    ">= 5,000 grasps/s for 4 contacts in float64; >= 1000x faster per grasp than certified_q"
)


def parse(argv):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", default=",".join(CONTACTS), help="comma-separated YCB ids")
    p.add_argument("--accuracy-grasps", type=int, default=100)
    p.add_argument("--nonfc-grasps", type=int, default=300, help="non-FC candidates certified")
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--qhull-grasps", type=int, default=5)
    p.add_argument("--skip-qhull-n5", action="store_true", help="no Qhull-8 for 5 contacts")
    p.add_argument("--float32", action="store_true", help="also report float32")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--cpu-devices", type=int, default=len(os.sched_getaffinity(0)), help="default: cores"
    )
    p.add_argument(
        "--device", default="", help="JAX platform to run on (cpu, gpu, ...; default: JAX's)"
    )
    p.add_argument("--no-jit", action="store_true", help="skip the jit / value_and_grad rows")
    p.add_argument(
        "--antipodal-pool", type=int, default=1000, help="FC antipodal grasps per object (0: none)"
    )
    p.add_argument(
        "--antipodal-nonfc", type=int, default=300, help="solver-0 antipodal grasps certified"
    )
    p.add_argument("--only-pool", action="store_true", help="run the antipodal pool alone")
    p.add_argument(
        "--pool-cores",
        type=int,
        default=len(os.sched_getaffinity(0)),
        help="processes certifying the pool (default: cores)",
    )
    p.add_argument("--quick", action="store_true", help="small sizes for a smoke run")
    p.add_argument("--out", default="", help="Markdown result file (default: see Usage)")
    p.add_argument("--note", default="", help="free text added to the result file")
    a = p.parse_args(argv)
    if a.quick:
        a.accuracy_grasps = min(a.accuracy_grasps, 8)
        a.nonfc_grasps = min(a.nonfc_grasps, 20)
        a.batch = min(a.batch, 256)
        a.repeats = min(a.repeats, 2)
        a.qhull_grasps = min(a.qhull_grasps, 1)
        a.skip_qhull_n5 = True
        a.antipodal_pool = min(a.antipodal_pool, 16)
        a.antipodal_nonfc = min(a.antipodal_nonfc, 8)
    if a.only_pool and a.antipodal_pool < 1:
        p.error("--only-pool needs --antipodal-pool >= 1")
    if a.pool_cores < 1:
        p.error(f"--pool-cores must be >= 1, got {a.pool_cores}")
    a.out = a.out or str(POOL_OUT if a.only_pool else OUT)
    a.objects = [o.strip() for o in a.objects.split(",") if o.strip()]
    for o in a.objects:
        if o not in CONTACTS:
            p.error(f"unknown object {o!r}; choose from {', '.join(CONTACTS)}")
    return a


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        nproc = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
    except OSError:
        nproc = str(os.cpu_count())
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "nproc": nproc,
        "cpu": cpu,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "python": platform.python_version(),
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "package": str(pathlib.Path(jaxgws.__file__).parent),
        "devices": len(jax.local_devices()),
    }


def exact(contacts, normals, com, dtype, devices=None):
    """Exact Q as a NumPy array, computed in ``dtype`` (blocks until done)."""
    q = ferrari_canny(
        jnp.asarray(contacts, dtype),
        jnp.asarray(normals, dtype),
        jnp.asarray(com, dtype),
        mu=jnp.asarray(MU, dtype),
        torque_scale=jnp.asarray(TORQUE_SCALE, dtype),
        devices=devices,
    )
    return np.asarray(jax.block_until_ready(q)).astype(np.float64)


def throughput(contacts, normals, com, dtype, repeats, devices=None, call=None):
    """(first-call seconds, median seconds, q) of one batched call (``call``: another function
    of ``(contacts, normals, com, dtype)`` returning Q as a NumPy array)."""
    call = (lambda *a: exact(*a, devices)) if call is None else call
    t0 = time.perf_counter()
    q = call(contacts, normals, com, dtype)
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call(contacts, normals, com, dtype)
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times)), q


def _q_sum(contacts, normals, com):
    return ferrari_canny(contacts, normals, com, mu=MU, torque_scale=TORQUE_SCALE).sum()


def traced_calls() -> dict:
    """The two ways a user jits the solver: ``jit(ferrari_canny)`` and
    ``jit(value_and_grad(sum of ferrari_canny))`` (with the solver's compile options on CPU)."""
    options = options_for(jax.default_backend())
    q = jax.jit(
        lambda c, n, com: ferrari_canny(c, n, com, mu=MU, torque_scale=TORQUE_SCALE),
        compiler_options=options,
    )
    value_and_grad = jax.jit(jax.value_and_grad(_q_sum, argnums=(0, 1)), compiler_options=options)

    def run_q(contacts, normals, com, dtype):
        args = (jnp.asarray(x, dtype) for x in (contacts, normals, com))
        return np.asarray(jax.block_until_ready(q(*args))).astype(np.float64)

    def run_value_and_grad(contacts, normals, com, dtype):
        args = (jnp.asarray(x, dtype) for x in (contacts, normals, com))
        value, grads = jax.block_until_ready(value_and_grad(*args))
        assert all(np.all(np.isfinite(np.asarray(g))) for g in grads), "non-finite gradient"
        return np.asarray(value)

    return {"jit": run_q, "jit_vg": run_value_and_grad}


def _certify_one(contacts, normals, com):
    """Worker: (lower, upper, converged, seconds) of ``certified_solve`` for one grasp."""
    t0 = time.perf_counter()
    s = reference.certified_solve(contacts, normals, com, mu=MU, torque_scale=TORQUE_SCALE, tol=TOL)
    return s.lower, s.upper, s.converged, time.perf_counter() - t0


def _certify_at(contacts, normals, com, tol):
    """Worker: (lower, upper, seconds, CPU seconds) of ``certified_solve`` at relative gap ``tol``
    (CPU seconds: the process's, which other jobs on the machine do not inflate)."""
    t0, c0 = time.perf_counter(), time.process_time()
    s = reference.certified_solve(contacts, normals, com, mu=MU, torque_scale=TORQUE_SCALE, tol=tol)
    return s.lower, s.upper, time.perf_counter() - t0, time.process_time() - c0


def _qhull_one(contacts, normals, com):
    """Worker: (Qhull-8 L-inf Q, seconds) for one grasp."""
    t0 = time.perf_counter()
    q = qhull.qhull_q(contacts, normals, com, mu=MU, m=8, norm="linf", torque_scale=TORQUE_SCALE)
    return float(q), time.perf_counter() - t0


class Worker:
    """The CPU references in a separate (spawned) process.

    Qhull can end the whole process (exit status 7, no Python exception) inside an incremental
    ``ConvexHull.add_points``: such a grasp is reported as crashed (None) and the worker restarted.
    Times are measured inside the worker, so they exclude the inter-process overhead.
    """

    def __init__(self):
        self.ctx = multiprocessing.get_context("spawn")
        self.pool = None

    def call(self, fn, *args):
        if self.pool is None:
            self.pool = concurrent.futures.ProcessPoolExecutor(1, mp_context=self.ctx)
        try:
            return self.pool.submit(fn, *args).result()
        except concurrent.futures.process.BrokenProcessPool:
            self.pool.shutdown(wait=False)
            self.pool = None
            return None

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


class Pool:
    """The CPU references of many grasps on ``cores`` spawned processes.

    When Qhull ends a worker process (see :class:`Worker`) the pool is restarted on the unfinished
    tasks; after ``retries`` such crashes the rest run one at a time in ``worker``, where a task
    that crashes it gives None.
    """

    def __init__(self, cores: int, worker: Worker, retries: int = 3):
        self.cores, self.worker, self.retries = cores, worker, retries
        self.ctx = multiprocessing.get_context("spawn")
        self.pool = None

    def _round(self, fn, tasks, todo, results) -> None:
        if self.pool is None:
            self.pool = concurrent.futures.ProcessPoolExecutor(self.cores, mp_context=self.ctx)
        futures = {self.pool.submit(fn, *tasks[i]): i for i in todo}
        concurrent.futures.wait(futures)
        for f, i in futures.items():
            if f.exception() is None:
                results[i] = f.result()
            elif not isinstance(f.exception(), concurrent.futures.process.BrokenProcessPool):
                raise f.exception()
        if any(results[i] is None for i in todo):
            self.pool.shutdown(wait=False)
            self.pool = None

    def map(self, fn, tasks: list) -> list:
        results = [None] * len(tasks)
        todo = list(range(len(tasks)))
        for _ in range(self.retries):
            if todo:
                self._round(fn, tasks, todo, results)
                todo = [i for i in todo if results[i] is None]
        for i in todo:
            results[i] = self.worker.call(fn, *tasks[i])
        return results

    def close(self):
        if self.pool is not None:
            self.pool.shutdown()


def rel_stats(q, lower, upper):
    rel = (q - upper) / upper
    below = q < lower * (1 - 1e-12)
    return {
        "n": len(q),
        "median": float(np.median(np.abs(rel))) if len(q) else np.nan,
        "p99": float(np.percentile(np.abs(rel), 99)) if len(q) else np.nan,
        "max": float(np.max(rel)) if len(q) else np.nan,
        "min": float(np.min(rel)) if len(q) else np.nan,
        "below_lower": int(np.sum(below)),
        "gt1e3": int(np.sum(np.abs(rel) > 1e-3)),
        "gt1e2": int(np.sum(np.abs(rel) > 1e-2)),
        "within1e3": float(np.mean(np.abs(rel) <= 1e-3)) if len(q) else np.nan,
        "rel": rel,
    }


def run_object(name, args, failures, worker):
    n = CONTACTS[name]
    mesh = load_mesh(name, com="points")
    com = mesh.vertices.mean(axis=0)
    rng = np.random.default_rng([args.seed, n])
    print(f"\n== {name} ({n} contacts), com = {np.round(com, 5)} ==", flush=True)

    # Throughput batch (first candidate batch), float64.
    g = sample_grasps(mesh, n, args.batch, method="uniform", seed=rng)
    sample = (g.contacts, g.normals, com)
    first, med, q = throughput(*sample, jnp.float64, args.repeats)
    res = {"name": name, "n": n, "batch": args.batch, "first": first, "median": med}
    res["rate"] = args.batch / med
    print(
        f"float64 batch {args.batch}: first call {first:.2f} s, median {med:.3f} s, "
        f"{res['rate']:.0f} grasps/s on {len(jax.local_devices())} devices",
        flush=True,
    )
    one = jax.local_devices()[:1]
    if len(jax.local_devices()) > 1:
        res["rate_1"] = args.batch / throughput(*sample, jnp.float64, args.repeats, one)[1]
        print(f"  on one device: {res['rate_1']:.0f} grasps/s", flush=True)
    calls = {} if args.no_jit else traced_calls()
    for key, call in calls.items():
        f_j, m_j, q_j = throughput(*sample, jnp.float64, args.repeats, call=call)
        res[f"rate_{key}"], res[f"first_{key}"], res[f"median_{key}"] = args.batch / m_j, f_j, m_j
        if key == "jit":
            res["jit_rel"] = float(np.max(np.abs(q_j - q) / np.where(q > 0, q, 1.0)))
        print(
            f"  {key}: {res[f'rate_{key}']:.0f} grasps/s, first call {f_j:.1f} s"
            + (f", max rel. difference to eager {res['jit_rel']:.1e}" if key == "jit" else ""),
            flush=True,
        )
    if args.float32:
        f32 = throughput(g.contacts, g.normals, com, jnp.float32, args.repeats)
        res["f32_first"], res["f32_median"] = f32[0], f32[1]
        res["f32_rate"] = args.batch / f32[1]
        print(
            f"float32 batch {args.batch}: first call {f32[0]:.2f} s, median {f32[1]:.3f} s, "
            f"{res['f32_rate']:.0f} grasps/s",
            flush=True,
        )

    # Candidate pool: more batches until enough exact-FC grasps.
    cs, ns, qs = [g.contacts], [g.normals], [q]
    drawn = 1
    while sum(int(np.sum(x > 0)) for x in qs) < args.accuracy_grasps and drawn < MAX_BATCHES:
        g = sample_grasps(mesh, n, args.batch, method="uniform", seed=rng)
        cs.append(g.contacts)
        ns.append(g.normals)
        qs.append(exact(g.contacts, g.normals, com, jnp.float64))
        drawn += 1
    contacts, normals, q = np.concatenate(cs), np.concatenate(ns), np.concatenate(qs)
    fc_idx = np.flatnonzero(q > 0)[: args.accuracy_grasps]
    end = fc_idx[-1] + 1 if len(fc_idx) else len(q)
    zero_idx = np.flatnonzero(q[:end] == 0)[: args.nonfc_grasps]
    res["drawn"] = len(q)
    res["fc_fraction"] = float(np.mean(q > 0))
    print(
        f"{len(q)} candidates, {res['fc_fraction']:.2%} exact FC; certifying {len(fc_idx)} "
        f"exact-FC + {len(zero_idx)} exact-zero grasps",
        flush=True,
    )

    # Throughput on force-closure grasps only (the pool's FC grasps repeated to a full batch): every
    # grasp then needs the descent, which the staged solver skips for seed-certified non-FC ones.
    fc_all = np.flatnonzero(q > 0)
    if len(fc_all):
        rows = np.resize(fc_all, args.batch)
        fc = (contacts[rows], normals[rows], com)
        f_fc, m_fc, _ = throughput(*fc, jnp.float64, args.repeats)
        res["rate_fc"], res["median_fc"] = args.batch / m_fc, m_fc
        print(f"float64 batch {args.batch}, FC only: {res['rate_fc']:.0f} grasps/s", flush=True)
        q_fc = exact(*fc, jnp.float64)
        if len(jax.local_devices()) > 1:
            _, m_1, q_1 = throughput(*fc, jnp.float64, args.repeats, one)
            res["rate_fc_1"] = args.batch / m_1
            res["devices_rel_fc"] = float(np.max(np.abs(q_1 - q_fc) / q_fc))
            print(
                f"  on one device: {res['rate_fc_1']:.0f} grasps/s, max rel. difference to all "
                f"devices {res['devices_rel_fc']:.1e}",
                flush=True,
            )
        for key, call in calls.items():
            m_j = throughput(*fc, jnp.float64, args.repeats, call=call)[1]
            res[f"rate_fc_{key}"] = args.batch / m_j
            line = f"  {key}: {res[f'rate_fc_{key}']:.0f} grasps/s"
            if key == "jit":
                q_j = call(*fc, jnp.float64)
                res["jit_rel_fc"] = float(np.max(np.abs(q_j - q_fc) / q_fc))
                line += f", max rel. difference to eager {res['jit_rel_fc']:.1e}"
            print(line, flush=True)
    else:
        res["rate_fc"], res["median_fc"] = np.nan, np.nan

    # Certified reference, one grasp at a time, timed.
    def certify(idx):
        out = []
        for k, i in enumerate(idx):
            r = worker.call(_certify_one, contacts[i], normals[i], com)
            out.append((np.nan, np.nan, False, np.nan, False) if r is None else (*r, True))
            if r is None:
                print(f"  certified_solve crashed the process on candidate {i}", flush=True)
            if (k + 1) % 25 == 0:
                print(f"  certified {k + 1}/{len(idx)}", flush=True)
        lo, hi, conv, t, ok = (np.array([r[j] for r in out]) for j in range(5))
        return lo, hi, t, conv.astype(bool), ok.astype(bool)

    lo_fc, hi_fc, t_fc, conv_fc, ok_fc = certify(fc_idx)
    lo_z, hi_z, t_z, _, ok_z = certify(zero_idx)
    crashed = np.concatenate([fc_idx[~ok_fc], zero_idx[~ok_z]]).astype(np.int64)
    res["crashed"] = len(crashed)
    fc_idx, lo_fc, hi_fc, t_fc, conv_fc = (x[ok_fc] for x in (fc_idx, lo_fc, hi_fc, t_fc, conv_fc))
    zero_idx, lo_z, hi_z, t_z = (x[ok_z] for x in (zero_idx, lo_z, hi_z, t_z))
    confirmed = hi_fc > 0
    res["false_fc"] = int(np.sum(~confirmed))  # exact Q > 0, certified 0
    res["missed_fc"] = int(np.sum(hi_z > 0))  # exact Q = 0, certified > 0
    res["unconverged"] = int(np.sum(~conv_fc[confirmed]))
    sel = fc_idx[confirmed]
    st = rel_stats(q[sel], lo_fc[confirmed], hi_fc[confirmed])
    res["acc"] = st
    res["gap_max"] = (
        float(np.max((hi_fc - lo_fc)[confirmed] / hi_fc[confirmed])) if len(sel) else np.nan
    )
    res["q_range"] = (
        (float(np.min(hi_fc[confirmed])), float(np.max(hi_fc[confirmed])))
        if len(sel)
        else (np.nan, np.nan)
    )
    # Non-FC grasps of the draw (certified Q = 0): FC-false-positives included, as they are non-FC.
    nonfc_q = np.concatenate([q[zero_idx][hi_z == 0], q[fc_idx][~confirmed]])
    res["nonfc_total"] = len(nonfc_q)
    res["nonfc_zero"] = int(np.sum(nonfc_q == 0.0))
    res["cert_time"] = float(np.median(t_fc[confirmed])) if len(sel) else np.nan
    res["cert_time_nonfc"] = float(np.median(t_z)) if len(t_z) else np.nan
    # Ratios use the FC-only batch: certified_q's time is the median over FC grasps too.
    per_grasp = res["median_fc"] / args.batch
    res["per_grasp"] = per_grasp
    res["cert_ratio"] = res["cert_time"] / per_grasp
    print(
        f"accuracy on {st['n']} certified FC grasps: median |rel| {st['median']:.2e}, p99 "
        f"{st['p99']:.2e}, max {st['max']:.2e}, min {st['min']:.2e}, >1e-3: {st['gt1e3']}, "
        f">1e-2: {st['gt1e2']}, below lower bound: {st['below_lower']}",
        flush=True,
    )
    print(
        f"non-FC: {res['nonfc_zero']}/{res['nonfc_total']} exactly 0; exact>0 but certified 0: "
        f"{res['false_fc']}; exact 0 but certified FC: {res['missed_fc']}",
        flush=True,
    )

    bad = np.abs(st["rel"]) > 1e-3
    idx_bad = np.concatenate([sel[bad], fc_idx[~confirmed], zero_idx[hi_z > 0], crashed])
    nan = np.full(len(crashed), np.nan)
    if len(idx_bad):
        failures.append(
            {
                "object": name,
                "contacts": contacts[idx_bad],
                "normals": normals[idx_bad],
                "com": com,
                "q": q[idx_bad],
                "lower": np.concatenate(
                    [lo_fc[confirmed][bad], lo_fc[~confirmed], lo_z[hi_z > 0], nan]
                ),
                "upper": np.concatenate(
                    [hi_fc[confirmed][bad], hi_fc[~confirmed], hi_z[hi_z > 0], nan]
                ),
            }
        )

    if args.float32:
        q32 = exact(contacts[sel], normals[sel], com, jnp.float32)
        res["f32_acc"] = rel_stats(q32, lo_fc[confirmed], hi_fc[confirmed])
        nz = np.concatenate([zero_idx[hi_z == 0], fc_idx[~confirmed]])
        q32z = exact(contacts[nz], normals[nz], com, jnp.float32) if len(nz) else np.zeros(0)
        res["f32_nonfc_zero"] = int(np.sum(q32z == 0.0))
        a = res["f32_acc"]
        print(
            f"float32 accuracy: median |rel| {a['median']:.2e}, p99 {a['p99']:.2e}, max "
            f"{a['max']:.2e}, min {a['min']:.2e}, >1e-3: {a['gt1e3']}, >1e-2: {a['gt1e2']}; "
            f"non-FC exactly 0: {res['f32_nonfc_zero']}/{len(nz)}",
            flush=True,
        )

    # Qhull-8 L-inf baseline on a few of the accuracy grasps.
    res["qhull_time"] = np.nan
    res["qhull_k"] = 0
    if args.qhull_grasps > 0 and not (n >= 5 and args.skip_qhull_n5) and len(sel):
        k = min(args.qhull_grasps, len(sel))
        got = [
            (i, worker.call(_qhull_one, contacts[sel[i]], normals[sel[i]], com)) for i in range(k)
        ]
        got = [(i, r) for i, r in got if r is not None]
        ref = hi_fc[confirmed][[i for i, _ in got]]
        qh = np.array([r[0] for _, r in got])
        res["qhull_time"] = float(np.median([r[1] for _, r in got])) if got else np.nan
        res["qhull_k"] = len(got)
        res["qhull_rel"] = float(np.median((qh - ref) / ref)) if got else np.nan
        print(
            f"Qhull-8 on {k} grasps: median {res['qhull_time']:.2f} s per grasp, median "
            f"(Qhull-8 - Q)/Q {res['qhull_rel']:.3f}",
            flush=True,
        )
    res["qhull_ratio"] = res["qhull_time"] / per_grasp
    return res


def draw_antipodal(name, args):
    """Antipodal candidates and their solver Q, batch by batch, until ``--antipodal-pool`` are FC."""
    n = CONTACTS[name]
    mesh = load_mesh(name, com="points")
    com = mesh.vertices.mean(axis=0)
    rng = np.random.default_rng([args.seed, n, POOL_SEED])
    cs, ns, qs = [], [], []
    while sum(int(np.sum(x > 0)) for x in qs) < args.antipodal_pool and len(qs) < MAX_BATCHES:
        g = sample_grasps(mesh, n, args.batch, method="antipodal", seed=rng, mu=MU)
        cs.append(g.contacts)
        ns.append(g.normals)
        qs.append(exact(g.contacts, g.normals, com, jnp.float64))
    return np.concatenate(cs), np.concatenate(ns), com, np.concatenate(qs)


def certify_pool(pool, contacts, normals, com, idx, tol) -> np.ndarray:
    """``(len(idx), 4)`` lower, upper, seconds, CPU seconds of ``certified_solve``; NaN where it
    crashed."""
    got = pool.map(_certify_at, [(contacts[i], normals[i], com, tol) for i in idx])
    return np.array([(np.nan,) * 4 if r is None else r for r in got]).reshape(len(idx), 4)


def excess_bounds(q, lower, upper):
    """``(at_least, at_most)`` of the relative excess ``(q - Q)/Q`` given ``0 < upper``,
    ``lower <= Q <= upper`` and ``q >= Q`` (q is ``h`` at a direction); at most inf if lower is 0."""
    safe = np.where(lower > 0, lower, 1.0)
    return (q - upper) / upper, np.where(lower > 0, (q - lower) / safe, np.inf)


def open_at(at_least, at_most, t):
    """Grasps whose bracket leaves open on which side of the excess ``t`` they lie."""
    return (at_least <= t) & (at_most > t)


class TwoStage(NamedTuple):
    """Certified brackets of solver-FC grasps, coarse first, refined where that left a threshold open.

    Attributes:
      coarse: ``(k, 4)`` lower, upper, seconds, CPU seconds at ``COARSE_TOL`` (NaN: crashed).
      certified: ``(k,)`` coarse upper > 0; ``lower``, ``upper`` ``(c,)``: the tightest brackets
        of those; ``refined`` ``(c,)``: refined at ``FINE_TOL``, whose ``fine`` ``(r, 4)`` it holds.
    """

    coarse: np.ndarray
    certified: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    refined: np.ndarray
    fine: np.ndarray


def certify_two_stage(pool, contacts, normals, com, q, idx) -> TwoStage:
    coarse = certify_pool(pool, contacts, normals, com, idx, COARSE_TOL)
    cert = coarse[:, 1] > 0  # False for NaN (crashed) too
    lo, hi = coarse[cert, 0], coarse[cert, 1]
    at_least, at_most = excess_bounds(q[idx[cert]], lo, hi)
    refine = np.any([open_at(at_least, at_most, t) for t in THRESHOLDS], axis=0)
    fine = certify_pool(pool, contacts, normals, com, idx[cert][refine], FINE_TOL)
    # Both brackets are rigorous: keep the tighter side of each.
    lo[refine], hi[refine] = np.fmax(lo[refine], fine[:, 0]), np.fmin(hi[refine], fine[:, 1])
    return TwoStage(coarse, cert, lo, hi, refine, fine)


def pool_counts(q, s: TwoStage) -> dict:
    """Counts of the pool's excess ``(q - Q)/Q`` (``q`` ``(c,)`` of the certified grasps)."""
    at_least, at_most = excess_bounds(q, s.lower, s.upper)
    first = excess_bounds(q, s.coarse[s.certified, 0], s.coarse[s.certified, 1])[1]
    res = {
        "pool": len(s.coarse),
        "certified": int(np.sum(s.certified)),
        "false_fc": int(np.sum(s.coarse[:, 1] == 0)),  # solver Q > 0, certified 0
        "proved_within": int(np.sum(at_most <= THRESHOLDS[0])),
        "proved_coarse": int(np.sum(first <= THRESHOLDS[0])),
        "refined": int(np.sum(s.refined)),
        "max_excess": float(np.max(at_least)) if len(q) else np.nan,
        "q_range": (float(np.min(s.upper)), float(np.max(s.upper))) if len(q) else (np.nan,) * 2,
        "t_coarse": float(np.median(s.coarse[s.certified, 2])) if len(q) else np.nan,
        "t_fine": float(np.median(s.fine[:, 2])) if len(s.fine) else np.nan,
    }
    for t in THRESHOLDS:
        res[f"beyond_{t:g}"] = int(np.sum(at_least > t))
        res[f"open_{t:g}"] = int(np.sum(open_at(at_least, at_most, t)))
    return res


def run_pool(name, args, pool, failures):
    """The antipodal pool of one object: solver Q, two-stage certificates, certified solver zeros."""
    t0 = time.perf_counter()
    contacts, normals, com, q = draw_antipodal(name, args)
    fc = np.flatnonzero(q > 0)[: args.antipodal_pool]
    zero = np.flatnonzero(q[: fc[-1] + 1 if len(fc) else len(q)] == 0)[: args.antipodal_nonfc]
    res = {"name": name, "n": CONTACTS[name], "drawn": len(q), "fc_fraction": float(np.mean(q > 0))}
    res["draw_time"] = time.perf_counter() - t0
    print(
        f"\n== antipodal pool, {name}: {len(q)} candidates, {res['fc_fraction']:.1%} FC by the "
        f"solver; certifying {len(fc)} FC + {len(zero)} zero on {args.pool_cores} processes ==",
        flush=True,
    )
    s = certify_two_stage(pool, contacts, normals, com, q, fc)
    z = certify_pool(pool, contacts, normals, com, zero, COARSE_TOL)
    res.update(pool_counts(q[fc[s.certified]], s))
    res["cert_wall"] = time.perf_counter() - t0 - res["draw_time"]
    res["nonfc"], res["missed_fc"] = len(zero), int(np.sum(z[:, 1] > 0))
    res["nonfc_zero"] = int(np.sum(z[:, 1] == 0))
    res["crashed"] = int(np.sum(np.isnan(s.coarse[:, 1])) + np.sum(np.isnan(z[:, 1])))
    res["t_nonfc"] = float(np.median(z[:, 2])) if len(zero) else np.nan
    res["cpu"] = float(np.nansum(s.coarse[:, 3]) + np.nansum(s.fine[:, 3]) + np.nansum(z[:, 3]))
    _print_pool(res)
    at_least, at_most = excess_bounds(q[fc[s.certified]], s.lower, s.upper)
    bad = at_most > THRESHOLDS[0]  # beyond 1e-3, or left open
    false_fc, missed = s.coarse[:, 1] == 0, z[:, 1] > 0
    wrong = np.concatenate([fc[s.certified][bad], fc[false_fc], zero[missed]])
    if len(wrong):
        failures.append(
            {
                "object": f"{name}_antipodal",
                "contacts": contacts[wrong],
                "normals": normals[wrong],
                "com": com,
                "q": q[wrong],
                "lower": np.concatenate([s.lower[bad], s.coarse[false_fc, 0], z[missed, 0]]),
                "upper": np.concatenate([s.upper[bad], s.coarse[false_fc, 1], z[missed, 1]]),
            }
        )
    return res


def _print_pool(res: dict) -> None:
    print(
        f"  {res['certified']} certified FC ({res['crashed']} crashed, {res['false_fc']} certified "
        f"0); proved within 1e-3: {res['proved_within']} ({res['proved_coarse']} by the coarse "
        f"bracket, {res['refined']} refined at {FINE_TOL:g}); beyond 1e-3 / 1e-2: "
        f"{res['beyond_0.001']} / {res['beyond_0.01']}, left open {res['open_0.001']} / "
        f"{res['open_0.01']}; largest excess >= {fmt(res['max_excess'])}",
        flush=True,
    )
    print(
        f"  solver 0: {res['nonfc_zero']}/{res['nonfc']} certified 0, {res['missed_fc']} "
        f"certified FC; certified per grasp (median): {res['t_coarse']:.3f} s coarse, "
        f"{fmt(res['t_fine'], '.3f')} s fine, {fmt(res['t_nonfc'] * 1e3, '.1f')} ms solver-0; "
        f"{res['draw_time']:.0f} s sampling and scoring, {res['cert_wall']:.0f} s certifying "
        f"({res['cpu']:.0f} CPU s)",
        flush=True,
    )


def pool_table(pools, args) -> str:
    cols = [f"{r['name']} (n={r['n']})" for r in pools]
    rows = []

    def row(label, fn):
        rows.append(f"| {label} | " + " | ".join(fn(r) for r in pools) + " |")

    row(
        "antipodal candidates drawn (solver FC fraction)",
        lambda r: f"{r['drawn']} ({r['fc_fraction']:.1%})",
    )
    row(
        "solver-FC grasps certified (certified Q range)",
        lambda r: (
            f"{r['certified']}/{r['pool']} ({fmt(r['q_range'][0])} .. {fmt(r['q_range'][1])})"
        ),
    )
    row(
        f"proved within 1e-3 of Q (by the tol {COARSE_TOL:g} bracket)",
        lambda r: f"{r['proved_within']} ({r['proved_coarse']})",
    )
    row(f"refined at tol {FINE_TOL:g}", lambda r: str(r["refined"]))
    row(
        "more than 1e-3 / 1e-2 above Q (proved)",
        lambda r: f"{r['beyond_0.001']} / {r['beyond_0.01']}",
    )
    row("left open at 1e-3 / 1e-2", lambda r: f"{r['open_0.001']} / {r['open_0.01']}")
    row("largest excess (q - Q)/Q, at least", lambda r: fmt(r["max_excess"]))
    row("solver FC, certified Q = 0 (false FC)", lambda r: str(r["false_fc"]))
    row(
        "solver Q = 0: certified 0 / certified FC (missed FC) / certified",
        lambda r: f"{r['nonfc_zero']} / {r['missed_fc']} / {r['nonfc']}",
    )
    row("reference crashed (Qhull ended the process)", lambda r: str(r["crashed"]))
    row(
        f"certified per FC grasp, median, tol {COARSE_TOL:g} / {FINE_TOL:g} (s)",
        lambda r: f"{r['t_coarse']:.3f} / {fmt(r['t_fine'], '.3f')}",
    )
    row("certified per solver-0 grasp, median (ms)", lambda r: fmt(r["t_nonfc"] * 1e3, ".1f"))
    row(
        f"section wall time: sampling and scoring / certifying on {args.pool_cores} processes (s)",
        lambda r: f"{r['draw_time']:.0f} / {r['cert_wall']:.0f}",
    )
    row(
        f"certifying CPU time, all grasps (s) [/ {args.pool_cores}: its wall time on idle cores]",
        lambda r: f"{r['cpu']:.0f} [{r['cpu'] / args.pool_cores:.0f}]",
    )
    head = "| metric | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols)
    lines = [
        "## Antipodal pool",
        "",
        f'Protocol: `sample_grasps(..., method="antipodal")` (seed [{args.seed}, n, {POOL_SEED}]), '
        f"batches of {args.batch}, mu = {MU}, torque_scale = {TORQUE_SCALE}, L-inf, com = mean of "
        f"mesh vertices, float64, until {args.antipodal_pool} grasps are force closure by the solver; "
        f"each certified by `certified_solve` at tol {COARSE_TOL:g}, and again at {FINE_TOL:g} where "
        "that bracket leaves open on which side of 1e-3 or 1e-2 the excess `(q - Q)/Q` lies (q >= Q: "
        "it is `h` at a direction, so `(q - upper)/upper <= excess <= (q - lower)/lower`). The first "
        f"{args.antipodal_nonfc} candidates with solver Q = 0 are certified too.",
        "",
        head,
        *rows,
        "",
    ]
    return "\n".join(lines)


def fmt(x, spec=".2e"):
    return "n/a" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, spec)


def table(results, args, info) -> str:
    cols = [f"{r['name']} (n={r['n']})" for r in results]
    rows = []

    def row(label, vals):
        rows.append(f"| {label} | " + " | ".join(vals) + " |")

    row(
        "candidates drawn (FC fraction)",
        [f"{r['drawn']} ({r['fc_fraction']:.1%})" for r in results],
    )
    row(
        "certified FC grasps (certified Q range)",
        [f"{r['acc']['n']} ({fmt(r['q_range'][0])} .. {fmt(r['q_range'][1])})" for r in results],
    )
    row(
        "max certified gap (upper-lower)/upper; unconverged",
        [f"{fmt(r['gap_max'])}; {r['unconverged']}" for r in results],
    )
    for prefix, key in (("", "acc"), ("float32 ", "f32_acc")):
        if key not in results[0]:
            continue
        row(f"{prefix}median abs rel. error", [fmt(r[key]["median"]) for r in results])
        row(f"{prefix}99th pct abs rel. error", [fmt(r[key]["p99"]) for r in results])
        row(f"{prefix}max rel. error (q - upper)/upper", [fmt(r[key]["max"]) for r in results])
        row(f"{prefix}min rel. error (< 0: below upper)", [fmt(r[key]["min"]) for r in results])
        row(f"{prefix}q below certified lower bound", [str(r[key]["below_lower"]) for r in results])
        row(f"{prefix}within 1e-3", [f"{r[key]['within1e3']:.1%}" for r in results])
        row(
            f"{prefix}count > 1e-3 / > 1e-2",
            [f"{r[key]['gt1e3']} / {r[key]['gt1e2']}" for r in results],
        )
    row(
        "non-FC grasps with q exactly 0 / total",
        [f"{r['nonfc_zero']}/{r['nonfc_total']}" for r in results],
    )
    if "f32_nonfc_zero" in results[0]:
        row(
            "float32 non-FC q exactly 0 / total",
            [f"{r['f32_nonfc_zero']}/{r['nonfc_total']}" for r in results],
        )
    row("exact Q > 0 but certified 0 (false FC)", [str(r["false_fc"]) for r in results])
    row("exact Q = 0 but certified FC (missed FC)", [str(r["missed_fc"]) for r in results])
    kind = info["backend"].upper()
    devices = f"{info['devices']} {kind} device{'s' if info['devices'] > 1 else ''}"
    row(
        f"float64 throughput, batch {args.batch} sampled candidates, {devices} (grasps/s)",
        [f"{r['rate']:.0f}" for r in results],
    )
    row(
        f"float64 throughput, batch {args.batch} FC grasps only, {devices} (grasps/s)",
        [fmt(r["rate_fc"], ".0f") for r in results],
    )
    if "rate_1" in results[0]:
        row(
            "float64 throughput on one device, sampled / FC only (grasps/s)",
            [f"{r['rate_1']:.0f} / {fmt(r.get('rate_fc_1', np.nan), '.0f')}" for r in results],
        )
    for key, label in (("jit", "jax.jit(ferrari_canny)"), ("jit_vg", "jit(value_and_grad)")):
        if f"rate_{key}" in results[0]:
            row(
                f"float64 throughput of {label}, sampled / FC only (grasps/s)",
                [
                    f"{r[f'rate_{key}']:.0f} / {fmt(r.get(f'rate_fc_{key}', np.nan), '.0f')}"
                    for r in results
                ],
            )
            row(
                f"{label}: compile time ≈ first - median (s)",
                [f"{r[f'first_{key}'] - r[f'median_{key}']:.1f}" for r in results],
            )
    if "devices_rel_fc" in results[0]:
        row(
            "one device vs all devices Q, max rel. difference, FC only",
            [fmt(r["devices_rel_fc"]) for r in results],
        )
    if "jit_rel" in results[0]:
        row(
            "jit vs eager Q, max rel. difference, sampled / FC only",
            [f"{fmt(r['jit_rel'])} / {fmt(r.get('jit_rel_fc', np.nan))}" for r in results],
        )
    row(
        "float64 batch time median / first call (s)",
        [f"{r['median']:.2f} / {r['first']:.1f}" for r in results],
    )
    row(
        "float64 compile time ≈ first - median (s)",
        [f"{r['first'] - r['median']:.1f}" for r in results],
    )
    if "f32_rate" in results[0]:
        row(
            f"float32 throughput, batch {args.batch} (grasps/s)",
            [f"{r['f32_rate']:.0f}" for r in results],
        )
        row(
            "float32 compile time ≈ first - median (s)",
            [f"{r['f32_first'] - r['f32_median']:.1f}" for r in results],
        )
    row("exact per FC grasp, batched (ms)", [f"{r['per_grasp'] * 1e3:.3f}" for r in results])
    row("certified_q per grasp, median FC (s)", [f"{r['cert_time']:.3f}" for r in results])
    row(
        "certified_q per grasp, median non-FC (ms)",
        [f"{r['cert_time_nonfc'] * 1e3:.1f}" for r in results],
    )
    row(
        f"speed-up vs certified_q (per grasp; exact on {devices}, certified_q on one core)",
        [f"{r['cert_ratio']:.0f}x" for r in results],
    )
    row(
        "Qhull-8 L-inf per grasp, median (s) [grasps]",
        [f"{fmt(r['qhull_time'], '.2f')} [{r['qhull_k']}]" for r in results],
    )
    row("Qhull-8 median (Q8 - Q)/Q", [fmt(r.get("qhull_rel", np.nan), ".3f") for r in results])
    row(
        "speed-up vs Qhull-8 (per grasp)",
        ["n/a" if np.isnan(r["qhull_ratio"]) else f"{r['qhull_ratio']:.0f}x" for r in results],
    )

    head = "| metric | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols)
    lines = [
        f"Protocol: uniform surface contacts, face normals, mu = {MU}, torque_scale = {TORQUE_SCALE}, "
        f"L-inf, com = mean of mesh vertices, seed {args.seed}; certified reference "
        f"`certified_solve`/`certified_q` tol {TOL:g}; relative error `(q - upper)/upper`. "
        "Accuracy grasps: first exact-Q > 0 candidates, confirmed by certified upper > 0; non-FC: "
        f"first {args.nonfc_grasps} exact-Q = 0 candidates of the same draw with certified Q = 0 "
        "(plus any false FC).",
        "",
        f"Targets (issue): {TARGETS}.",
        "",
        head,
        *rows,
        "",
    ]
    return "\n".join(lines)


def header(args, info) -> str:
    return "\n".join(
        [
            "# Exact Q: accuracy and speed (`benchmarks/exact_q.py`)",
            "",
            f"Run: `python benchmarks/exact_q.py {' '.join(sys.argv[1:])}`".rstrip()
            + f" on {info['date']}.",
            f"Machine: {info['nproc']} CPUs (`nproc`), {info['cpu']}; JAX {info['jax']} "
            f"({info['backend']}), Python {info['python']}; load average at start {info['load']}, "
            f"at end {info['load_end']} (shared, loaded machine: timings are pessimistic). "
            f"jaxgws imported from `{info['package']}`.",
            *([f"Note: {args.note}"] if args.note else []),
            "",
        ]
    )


def save(results, pools, args, info, failures, final):
    """Write the table (after every object, so a cut-off run keeps what it has) and failures."""
    info["load_end"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    parts = [header(args, info)]
    parts += [table(results, args, info)] if results else []
    parts += [pool_table(pools, args)] if pools else []
    text = "\n".join(parts)
    if final:
        print("\n" + text)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}", flush=True)
    if failures:
        # Keys per object (contact counts differ): OBJECT_contacts, OBJECT_normals, ...
        arrays = {"mu": MU, "torque_scale": TORQUE_SCALE}
        for f in failures:
            for key in ("contacts", "normals", "com", "q", "lower", "upper"):
                arrays[f"{f['object']}_{key}"] = f[key]
        np.savez(FAILURES, **arrays)
        print(f"saved {sum(len(f['q']) for f in failures)} failing grasps to {FAILURES}")


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    # Before anything runs JAX: the platform and device count are fixed once a backend starts.
    if args.device:
        jax.config.update("jax_platforms", args.device)
    jax.config.update("jax_num_cpu_devices", args.cpu_devices)
    info = machine()
    print(
        f"{info['date']}: nproc {info['nproc']}, {info['cpu']}, jax {info['jax']} "
        f"({info['backend']}), load {info['load']}",
        flush=True,
    )
    print(f"targets: {TARGETS}", flush=True)
    failures: list = []
    worker = Worker()
    pool = Pool(args.pool_cores, worker)
    results, pools = [], []
    try:
        for o in args.objects:
            if not args.only_pool:
                results.append(run_object(o, args, failures, worker))
            if args.antipodal_pool > 0:
                pools.append(run_pool(o, args, pool, failures))
            save(results, pools, args, info, failures, final=False)
    finally:
        pool.close()
        worker.close()
    save(results, pools, args, info, failures, final=True)


if __name__ == "__main__":
    main()
