"""Hand-level grasp synthesis: exact-Q loop against the frictionless energy and random poses.

For each hand (Allegro, parallel jaw) and YCB object, in one run on one machine:

- ``exact_q``: :func:`jaxgws.hands.synthesize` with the exact Ferrari-Canny Q in the energy;
- ``frictionless``: the same loop with DexGraspNet's frictionless force-closure energy
  (``|| G c ||``, unit normal forces) in place of Q;
- ``sampled``: :func:`jaxgws.hands.sample_poses`, random feasible poses ranked by Q.

Each method returns ``batch`` grasps, each the best of ``starts`` candidates (the loop's option;
``sampled`` ranks as many random poses by Q). Per method: wall time per returned grasp (the
loop's own ``wall_s``, all candidates included)
and CPU seconds per grasp (``time.process_time`` of the call: independent of other jobs); with
``--warm`` a first call of the same shape compiles, into XLA's disk cache, and the second is
timed. Then the share of force-closure grasps, median and best exact Q (L-inf, mu 0.5, lam = 1 / object size: the loop's defaults), the
largest penetration of the hand's collision spheres (mm), and the share that holds in the MuJoCo
hold test (:mod:`jaxgws.hands.hold`, default protocol). Writes
``benchmarks/results/hand_synthesis.json`` as ``{hand: {object: {method: {...}}}}`` and a Markdown
table beside it (:func:`write_results`, :func:`markdown_table`: ``hand_starts.py`` writes its
files with them too). Run: ``python benchmarks/hand_synthesis.py [--batch 64 --warm]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable, Sequence

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.hands import HandSynthesisOptions, load, sample_poses, synthesize  # noqa: E402
from jaxgws.hands.decompose import decompose  # noqa: E402
from jaxgws.hands.energy import ENERGIES  # noqa: E402
from jaxgws.hands.hold import HoldOptions, hold_test  # noqa: E402
from jaxgws.io import atomic_write  # noqa: E402

HANDS = ("allegro", "parallel-jaw")
OBJECTS = ("004_sugar_box", "006_mustard_bottle", "005_tomato_soup_can")
METHODS = (*ENERGIES, "sampled")  # the loop's energies by name (the JSON keys), the baseline
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def _call(hand, mesh, method: str, batch: int, seed: int, options):
    if method == "sampled":  # its own 60 steps, as many candidates per grasp as the loop
        return sample_poses(
            hand, mesh, batch, seed, HandSynthesisOptions(steps=60, starts=options.starts)
        )
    return synthesize(hand, mesh, batch=batch, energy=ENERGIES[method], seed=seed, options=options)


def run_method(hand, mesh, method: str, args: argparse.Namespace) -> dict:
    options = HandSynthesisOptions()
    if args.steps is not None:
        options = options._replace(steps=args.steps)
    if args.starts is not None:
        options = options._replace(starts=args.starts)
    first, first_cpu = time.perf_counter(), time.process_time()
    res = _call(hand, mesh, method, args.batch, args.seed, options)
    first, first_cpu = time.perf_counter() - first, time.process_time() - first_cpu
    cpu = first_cpu
    if args.warm:  # same shapes, another seed: compiled programs are reused
        cpu = time.process_time()
        res = _call(hand, mesh, method, args.batch, args.seed + 1, options)
        cpu = time.process_time() - cpu
    start = time.perf_counter()
    held = hold_test(hand, mesh, res.poses, HoldOptions())
    hold_s = time.perf_counter() - start
    q = np.asarray(res.q)
    pen_mm = 1e3 * np.asarray(res.penetration_m)
    return {
        "hold": float(held.holds.mean()),
        "force_closure": float(np.mean(q > 0)),
        "median_q": float(np.median(q)),
        "best_q": float(q.max()),
        "max_penetration_mm": float(pen_mm.max()),
        "s_per_grasp": float(res.wall_s / args.batch),
        "batch": args.batch,
        "starts": options.starts,  # candidates optimised per returned grasp (s_per_grasp: all)
        "timed_after_compile": bool(args.warm),
        "first_call_s": first,
        "first_call_cpu_s": first_cpu,
        "cpu_s_per_grasp": cpu / args.batch,  # CPU seconds of this process (all its threads)
        "median_penetration_mm": float(np.median(pen_mm)),
        "hold_of_penetration_le_2mm": float(held.holds[pen_mm <= 2.0].mean())
        if np.any(pen_mm <= 2.0)
        else 0.0,
        "hold_test_s_per_grasp": hold_s / args.batch,
    }


def markdown_table(columns: Sequence[str], results: dict, cells: Callable[[dict], list]) -> str:
    """A row per entry of ``{hand: {object: {name: r}}}``: hand, object, name, then ``cells(r)``."""
    rows = [
        (hand, obj, name, *cells(r))
        for hand, objects in results.items()
        for obj, entries in objects.items()
        for name, r in entries.items()
    ]
    head = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    return head + "\n".join("| " + " | ".join(row) + " |" for row in rows) + "\n"


def machine() -> str:
    """The processor and core count, for the Markdown files' first line."""
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores."


def write_results(out: str, results: dict, title: str, meta: str, table_text: str) -> None:
    """``results`` to ``out`` (JSON) and the Markdown file beside it (title, meta, table)."""
    atomic_write(out, lambda fh: fh.write(json.dumps(results, indent=1).encode()))
    text = f"# {title}\n\n{meta}\n\n{table_text}"
    atomic_write(out[: -len(".json")] + ".md", lambda fh: fh.write(text.encode()))


COLUMNS = (
    "hand", "object", "method", "hold", "force closure", "median Q", "best Q", "max pen. (mm)",
    "s/grasp", "CPU s/grasp",
)  # fmt: skip


def _cells(r: dict) -> list:
    return [
        f"{r['hold']:.0%}",
        f"{r['force_closure']:.0%}",
        f"{r['median_q']:.3g}",
        f"{r['best_q']:.3g}",
        f"{r['max_penetration_mm']:.1f}",
        f"{r['s_per_grasp']:.3f}",
        f"{r.get('cpu_s_per_grasp', float('nan')):.3f}",
    ]


def table(results: dict) -> str:
    """The Markdown table of ``{hand: {object: {method: r}}}``."""
    return markdown_table(COLUMNS, results, _cells)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=None, help="loop steps (default: the loop's)")
    p.add_argument("--starts", type=int, default=None, help="starts per grasp (default: loop's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warm", action="store_true", help="time a second, compiled call")
    p.add_argument("--hands", nargs="+", default=list(HANDS))
    p.add_argument("--objects", nargs="+", default=list(OBJECTS))
    p.add_argument("--note", default="", help="a line for the Markdown file (machine, load)")
    p.add_argument("--out", default=os.path.join(RESULTS, "hand_synthesis.json"))
    p.add_argument(
        "--cpu-devices", type=int, default=len(os.sched_getaffinity(0)), help="default: cores"
    )
    args = p.parse_args()
    jax.config.update("jax_num_cpu_devices", args.cpu_devices)  # the loop splits its hands
    if args.warm:  # the loop jits a fresh closure per call: XLA's disk cache makes the 2nd cheap
        import tempfile

        jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="jaxgws-bench-"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    results: dict = {}
    for hand_name in args.hands:
        hand = load(hand_name)
        for obj in args.objects:
            mesh = load_mesh(obj)
            decompose(mesh)  # the hold test's convex pieces, cached before any timing
            for method in METHODS:
                r = run_method(hand, mesh, method, args)
                results.setdefault(hand_name, {}).setdefault(obj, {})[method] = r
                print(hand_name, obj, method, json.dumps(r), flush=True)
                write(results, args)  # after every method: an interrupted run keeps its rows
    print(f"wrote {args.out} and its .md")


def write(results: dict, args: argparse.Namespace) -> None:
    meta = (
        f"batch {args.batch}, steps {args.steps or 'default'}, "
        f"starts {args.starts or HandSynthesisOptions().starts} per grasp, seed {args.seed}, "
        f"{'timed after compile' if args.warm else 'compile included'}; {machine()} {args.note}"
    )
    write_results(args.out, results, "Hand-level synthesis", meta, table(results))


if __name__ == "__main__":
    main()
