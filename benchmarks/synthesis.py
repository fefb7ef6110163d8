"""Gradient-based grasp synthesis against optimisation-free sampling at equal compute.

For each object (banana 3 contacts, power drill 4, bleach cleanser 5; mu = 0.3, lam = 1, L-inf):

- **synthesis**: ``jaxgws.synthesis.optimize`` from ``batch`` uniform random starts for ``steps``
  steps; share of grasps that end force closure, median and best exact Q (re-scored with
  ``jaxgws.ferrari_canny``), wall time (compilation included, and reported apart).
- **sampling**: ``batch * steps`` antipodal candidates (``jaxgws.geometry.sampling.sample_grasps``), every
  one scored with the exact ``ferrari_canny``; the best exact Q among them. (Scoring them all
  exactly costs less than the optimisation; earlier runs screened with the surrogate and re-scored
  only its top ``batch``, which missed the best samples where the screen overestimates Q.)

- **exact gradient**: what the exact Q with its gradient costs per step on the synthesis batch
  (``jit(value_and_grad)`` of the summed ``ferrari_canny`` of ``batch`` uniform random grasps),
  next to the time per optimisation step.

Targets: >= 90% of optimised grasps end force closure, and the median optimised Q exceeds the best
sampled Q. Run: ``python benchmarks/synthesis.py [--batch 256 --steps 300 --objects ...]``.
Writes ``benchmarks/results/synthesis.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxgws import ferrari_canny  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.solver import SolverOptions  # noqa: E402
from jaxgws.solver.xla_options import options_for  # noqa: E402
from jaxgws.synthesis import optimize  # noqa: E402
from jaxgws.synthesis.loop import LOOP_SOLVER  # noqa: E402

OBJECTS = {"011_banana": 3, "035_power_drill": 4, "021_bleach_cleanser": 5}
MU = 0.3

# Where the exact Q enters the loop (``--exact``): key, label, SynthesisOptions overrides.
VARIANTS = {
    "every4": ("surrogate, exact direction every 4 steps", {"exact_every": 4, "exact_phase": 0.0}),
    "every1": ("surrogate, exact direction every step", {"exact_every": 1, "exact_phase": 0.0}),
    "every2": ("surrogate, exact direction every 2 steps", {"exact_every": 2, "exact_phase": 0.0}),
    "every8": ("surrogate, exact direction every 8 steps", {"exact_every": 8, "exact_phase": 0.0}),
    "last20": ("exact Q in force closure, last 20% of steps", {"exact_phase": 0.2}),
    "last50": ("exact Q in force closure, last 50% of steps", {"exact_phase": 0.5}),
    "all": ("exact Q in force closure, every step", {"exact_phase": 1.0}),
    "all_full": (
        "exact Q in force closure, every step, scoring solver options",
        {"exact_phase": 1.0, "exact_solver": SolverOptions()},
    ),
    "all_noinject": (
        "exact Q in force closure, every step, no exact direction injected",
        {"exact_every": 0, "exact_phase": 1.0},
    ),
}


def run_synthesis(
    mesh, n: int, batch: int, steps: int, seed: int, restarts: int, verbose=True, keep=None, **kw
) -> dict:
    """One ``optimize`` run with ``kw`` overrides, summarised (``keep``: a list the result is
    appended to)."""
    marks = []
    start, cpu = time.perf_counter(), time.process_time()

    def callback(done, values):
        marks.append((done, time.perf_counter() - start, time.process_time() - cpu))
        if verbose:
            print(f"  step {done}: {marks[-1][1]:.0f} s", flush=True)

    res = optimize(
        mesh,
        n,
        batch=batch,
        steps=steps,
        mu=MU,
        seed=seed,
        restarts=restarts,
        callback=callback,
        **kw,
    )
    wall = time.perf_counter() - start
    if keep is not None:
        keep.append(res)
    first = marks[0]
    # Per step: the median over the chunks after the first (which compiles; a later one may
    # compile the restarts' jitter), in wall and in process CPU seconds (all threads; less
    # sensitive than wall time to other processes on a shared machine).
    rates = np.diff(np.asarray(marks), axis=0)
    step_s, step_cpu = (
        np.median(rates[:, k] / rates[:, 0]) if len(rates) else np.nan for k in (1, 2)
    )
    return {
        "steps": steps,
        "step_ms_after_compile": 1e3 * step_s,
        "step_cpu_ms_after_compile": 1e3 * step_cpu,
        "force_closure": float(res.force_closure.mean()),
        "median_q": float(np.median(res.q)),
        "median_q_force_closure": float(np.median(res.q[res.force_closure]))
        if res.force_closure.any()
        else 0.0,
        "best_q": float(res.q.max()),
        "wall_s": wall,
        "first_chunk_s_incl_compile": first[1],
        # The first chunk's steps at the later steps' rate; the rest of it is compilation.
        "compile_s": first[1] - first[0] * step_s,
        "compile_cpu_s": first[2] - first[0] * step_cpu,
        "surrogate_final_median": float(np.median(res.surrogate)),
    }


def run_sampling(mesh, n: int, count: int, seed: int, chunk: int = 4096) -> dict:
    start = time.perf_counter()
    s = sample_grasps(mesh, n, count, method="antipodal", seed=seed, mu=MU)
    t_sample = time.perf_counter() - start
    q = np.empty(count)
    for lo in range(0, count, chunk):  # every candidate scored exactly, in chunks of one size
        hi = min(lo + chunk, count)
        q[lo:hi] = np.asarray(ferrari_canny(s.contacts[lo:hi], s.normals[lo:hi], mesh.com, mu=MU))
    wall = time.perf_counter() - start
    return {
        "candidates": count,
        "force_closure": float(np.mean(q > 0)),
        "best_q": float(q.max()),
        "median_q": float(np.median(q)),
        "median_q_force_closure": float(np.median(q[q > 0])) if np.any(q > 0) else 0.0,
        "sample_s": t_sample,
        "score_s": wall - t_sample,
        "wall_s": wall,
    }


def run_exact_gradient(
    mesh, n: int, batch: int, seed: int, repeats: int = 5, grasps=None, options=None
) -> dict:
    """What the exact Q with its gradient costs per synthesis step: ``jit(value_and_grad)`` of
    the summed exact Q of ``batch`` uniform random grasps (as the synthesis starts), or of
    ``grasps`` (an object with ``contacts`` and ``normals``), with solver ``options`` (default
    the scoring ones) and the solver's compile options on CPU; wall and process CPU time."""
    s = sample_grasps(mesh, n, batch, method="uniform", seed=seed) if grasps is None else grasps
    com = jnp.asarray(mesh.com)

    def total(c, nn):
        return ferrari_canny(c, nn, com, mu=MU, options=options).sum()

    step = jax.jit(
        jax.value_and_grad(total, argnums=(0, 1)),
        compiler_options=options_for(jax.default_backend()),
    )
    c, nn = jnp.asarray(s.contacts), jnp.asarray(s.normals)
    start = time.perf_counter()
    jax.block_until_ready(step(c, nn))
    first = time.perf_counter() - start
    times, cpu = [], []
    for _ in range(repeats):
        start, cpu0 = time.perf_counter(), time.process_time()
        _, grads = jax.block_until_ready(step(c, nn))
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - cpu0)
    median = float(np.median(times))
    q = np.asarray(ferrari_canny(c, nn, com, mu=MU))
    return {
        "batch": int(c.shape[0]),
        "options": "scoring" if options is None else "in-loop (LOOP_SOLVER)",
        "force_closure": float(np.mean(q > 0)),
        "step_ms": 1e3 * median,
        "step_cpu_ms": 1e3 * float(np.median(cpu)),
        "grasps_per_s": batch / median,
        "compile_s": first - median,
        "gradients_finite": bool(all(np.all(np.isfinite(np.asarray(g))) for g in grads)),
    }


def equal_time_steps(budget_s: float, step_ms: float, chunk: int = 20) -> int:
    """Steps (a multiple of ``chunk``, at least one chunk) that take ``budget_s`` at ``step_ms``."""
    return max(chunk, int(round(1e3 * budget_s / step_ms / chunk)) * chunk)


def compare_variants(mesh, n: int, args, keys: list[str], budget_key: str) -> dict:
    """Every variant at ``args.steps`` steps, then at the steps that cost as much CPU time as the
    ``budget_key`` variant's run (compilation excluded), and the exact value_and_grad on the
    budget variant's final (force-closure) grasps."""
    run = dict(batch=args.batch, seed=args.seed, restarts=args.restarts, verbose=False)
    same, kept = {}, []
    for key in keys:
        keep = kept if key == budget_key else None
        same[key] = run_synthesis(mesh, n, steps=args.steps, keep=keep, **run, **VARIANTS[key][1])
        print(f"  {key} @ {args.steps}: {json.dumps(same[key])}", flush=True)
    budget_s = same[budget_key]["step_cpu_ms_after_compile"] * args.steps / 1e3
    timed = {}
    for key in keys:
        steps = equal_time_steps(budget_s, same[key]["step_cpu_ms_after_compile"])
        if steps == args.steps:
            timed[key] = same[key]
            continue
        timed[key] = run_synthesis(mesh, n, steps=steps, **run, **VARIANTS[key][1])
        print(f"  {key} @ {steps}: {json.dumps(timed[key])}", flush=True)
    final = {
        name: run_exact_gradient(mesh, n, args.batch, args.seed, grasps=kept[0], options=o)
        for name, o in (("scoring", None), ("in_loop", LOOP_SOLVER))
    }
    return {
        "equal_steps": same,
        "equal_time": timed,
        "budget_variant": budget_key,
        "budget_cpu_s": budget_s,
        "exact_gradient_final_grasps": final,
    }


def _table(rows: dict, ref: str) -> list[str]:
    out = [
        "| variant | steps | CPU ms/step | wall ms/step | compile s | FC | median Q | best Q "
        "| median / first row's |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    base = rows[ref]["median_q"]
    for key, r in rows.items():
        out.append(
            f"| {VARIANTS[key][0]} | {r['steps']} | {r['step_cpu_ms_after_compile']:.0f} "
            f"| {r['step_ms_after_compile']:.0f} | {r['compile_s']:.0f} "
            f"| {100 * r['force_closure']:.1f} % | {r['median_q']:.4f} | {r['best_q']:.4f} "
            f"| {r['median_q'] / base:.2f} |"
        )
    return out


def write_exact_markdown(results: dict, path: str) -> None:
    """``synthesis_exact.md``: per object the per-step cost of the exact Q with its gradient and
    the variants at equal steps and at equal time."""
    lines = [
        "# Where the exact Q pays in contact-level synthesis (`benchmarks/synthesis.py --exact`)",
        "",
        f"batch {results['batch']}, {results['steps']} steps, restarts {results['restarts']}, "
        f"mu {results['mu']}, seed {results['seed']}, devices {results['devices']}. "
        "Per step: after the first (compiling) chunk, in process CPU time (all threads) and in "
        "wall time; compile: the first chunk's wall time beyond its steps. Timings on a shared "
        "2-core machine under load from other jobs: wall times are noisy, CPU times less so.",
    ]
    for name in OBJECTS:
        if name not in results:
            continue
        row = results[name]
        g, f = row["exact_gradient"], row["exact_gradient_final_grasps"]
        ref = row["budget_variant"]
        ref_cpu = row["equal_steps"][ref]["step_cpu_ms_after_compile"]
        lines += [
            "",
            f"## {name} ({row['contacts']} contacts)",
            "",
            f"Exact Q + gradient per step (`jit(value_and_grad)` of `ferrari_canny`, "
            f"{g['batch']} grasps; CPU ms): {g['step_cpu_ms']:.0f} on uniform random starts "
            f"({100 * g['force_closure']:.0f} % FC); on the final grasps of "
            f"'{VARIANTS[ref][0]}' ({100 * f['scoring']['force_closure']:.0f} % FC) "
            f"{f['scoring']['step_cpu_ms']:.0f} with the scoring options and "
            f"{f['in_loop']['step_cpu_ms']:.0f} with the in-loop ones, against "
            f"{ref_cpu:.0f} for a whole step of '{VARIANTS[ref][0]}'.",
            "",
            f"Equal steps ({results['steps']}):",
            "",
            *_table(row["equal_steps"], ref),
            "",
            f"Equal CPU time ({row['budget_cpu_s']:.0f} CPU s after compilation, the cost of "
            f"'{VARIANTS[ref][0]}' at {results['steps']} steps):",
            "",
            *_table(row["equal_time"], ref),
        ]
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")


def main_exact(args) -> None:
    """``--exact``: the variants of :data:`VARIANTS` on every object; JSON and Markdown."""
    keys = args.variants or list(VARIANTS)
    results = {k: getattr(args, k) for k in ("batch", "steps", "restarts", "seed")}
    results.update(mu=MU, devices=str(jax.devices()), variants={k: VARIANTS[k] for k in keys})
    os.makedirs(args.out, exist_ok=True)
    for name in args.objects:
        n, mesh = OBJECTS[name], load_mesh(name)
        print(name, flush=True)
        row = {"contacts": n, **compare_variants(mesh, n, args, keys, keys[0])}
        row["exact_gradient"] = run_exact_gradient(mesh, n, args.batch, args.seed + 2)
        results[name] = row
        with open(os.path.join(args.out, "synthesis_exact.json"), "w") as fh:
            json.dump(results, fh, indent=1)
        write_exact_markdown(results, os.path.join(args.out, "synthesis_exact.md"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--objects", nargs="*", default=list(OBJECTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--restarts", type=int, default=8, help="optimize(restarts=...), default 8")
    ap.add_argument("--no-sampling", action="store_true")
    ap.add_argument("--no-synthesis", action="store_true")
    ap.add_argument(
        "--no-exact-gradient", action="store_true", help="skip timing exact Q + gradient per step"
    )
    ap.add_argument(
        "--exact", action="store_true",
        help="compare where the exact Q enters the loop (VARIANTS; the first one sets the budget)",
    )  # fmt: skip
    ap.add_argument("--variants", nargs="*", choices=list(VARIANTS), help="with --exact")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args()
    if args.exact:
        return main_exact(args)
    results = {"batch": args.batch, "steps": args.steps, "restarts": args.restarts, "mu": MU}
    results["devices"] = str(jax.devices())
    for name in args.objects:
        n = OBJECTS[name]
        mesh = load_mesh(name)
        row = {"contacts": n}
        if not args.no_synthesis:
            row["synthesis"] = run_synthesis(
                mesh, n, args.batch, args.steps, args.seed, args.restarts
            )
        if not args.no_exact_gradient:
            row["exact_gradient"] = run_exact_gradient(mesh, n, args.batch, args.seed + 2)
        if not args.no_sampling:
            row["sampling"] = run_sampling(mesh, n, args.batch * args.steps, args.seed + 1)
            if "synthesis" in row:
                row["median_optimised_beats_best_sampled"] = (
                    row["synthesis"]["median_q"] > row["sampling"]["best_q"]
                )
        results[name] = row
        print(name, json.dumps(row, indent=1), flush=True)
        os.makedirs(args.out, exist_ok=True)
        name_out = "synthesis.json" if not args.no_synthesis else "synthesis_sampling.json"
        if args.restarts != 8 and not args.no_synthesis:
            name_out = f"synthesis_restarts{args.restarts}.json"
        with open(os.path.join(args.out, name_out), "w") as fh:
            json.dump(results, fh, indent=1)


if __name__ == "__main__":
    main()
