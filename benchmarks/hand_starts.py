"""Best of k starts: how the hold rate of hand grasps grows with starting poses per grasp.

For each hand and object, ``--count`` hands are optimised once with ``starts=1`` (the loop's
other defaults) by each energy, re-scored and hold-tested one by one. The best-of-k rate is then
read off the same candidates: consecutive runs of k are one returned grasp, kept by
:func:`jaxgws.hands.loop.rank_key` (the energy's own quality term) or, for comparison, by Q alone
or the frictionless residual alone. So every k is measured on the same starts, and the k = 1 row
is what one start per grasp gives. Writes ``benchmarks/results/hand_starts.{json,md}``.
Run: ``python benchmarks/hand_starts.py [--count 96]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.hands import HandSynthesisOptions, load, synthesize  # noqa: E402
from jaxgws.hands.hold import HoldOptions, hold_test  # noqa: E402
from jaxgws.hands.loop import frictionless_residual, rank_key  # noqa: E402
from jaxgws.io import atomic_write  # noqa: E402

HANDS = ("allegro", "parallel-jaw")
OBJECTS = ("004_sugar_box", "006_mustard_bottle", "005_tomato_soup_can")
RESULTS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def best_of(holds: np.ndarray, key: np.ndarray, k: int) -> float:
    """Hold rate of the best (by ``key``) of each run of ``k`` consecutive candidates."""
    groups = len(holds) // k
    pick = np.argmax(key[: groups * k].reshape(groups, k), axis=1)
    return float(holds[: groups * k].reshape(groups, k)[np.arange(groups), pick].mean())


def measure(hand, mesh, energy: str, count: int, seed: int) -> dict:
    opts = HandSynthesisOptions(starts=1)
    res = synthesize(hand, mesh, batch=count, energy=energy, seed=seed, options=opts)
    holds = np.asarray(hold_test(hand, mesh, res.poses, HoldOptions()).holds)
    lam = 1.0 / mesh.length
    keys = {
        "own": rank_key(res, mesh, energy, opts),
        "q": np.asarray(res.q),
        "residual": -frictionless_residual(res.contacts, res.normals, mesh.com, lam),
    }
    q = np.asarray(res.q)
    return {
        "count": count,
        "force_closure": float(np.mean(q > 0)),
        "hold_of_force_closure": float(holds[q > 0].mean()) if np.any(q > 0) else None,
        "best_of": {
            name: {str(k): best_of(holds, key, k) for k in (1, 2, 3, 4)}
            for name, key in keys.items()
        },
    }


def table(results: dict) -> str:
    head = (
        "| hand | object | energy | force closure (1 start) | hold of FC | best of 1 / 2 / 3 / 4 "
        "(own key) | best of 4 by Q / by residual |\n|---|---|---|---|---|---|---|\n"
    )
    rows = []
    for hand, objects in results.items():
        for obj, energies in objects.items():
            for energy, r in energies.items():
                own = " / ".join(f"{v:.0%}" for v in r["best_of"]["own"].values())
                fc = r["hold_of_force_closure"]
                rows.append(
                    f"| {hand} | {obj} | {energy} | {r['force_closure']:.0%} | "
                    f"{'-' if fc is None else f'{fc:.0%}'} | {own} | "
                    f"{r['best_of']['q']['4']:.0%} / {r['best_of']['residual']['4']:.0%} |"
                )
    return head + "\n".join(rows) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--count", type=int, default=96, help="candidates per hand, object, energy")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hands", nargs="+", default=list(HANDS))
    p.add_argument("--objects", nargs="+", default=list(OBJECTS))
    p.add_argument("--out", default=os.path.join(RESULTS, "hand_starts.json"))
    args = p.parse_args()
    results: dict = {}
    for hand_name in args.hands:
        hand = load(hand_name)
        for obj in args.objects:
            mesh = load_mesh(obj)
            for energy in ("exact_q", "frictionless"):
                r = measure(hand, mesh, energy, args.count, args.seed)
                results.setdefault(hand_name, {}).setdefault(obj, {})[energy] = r
                print(hand_name, obj, energy, json.dumps(r), flush=True)
    atomic_write(args.out, lambda fh: fh.write(json.dumps(results, indent=1).encode()))
    meta = (
        f"{args.count} candidates per row (groups of k consecutive ones), seed {args.seed}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores."
    )
    text = f"# Best of k starts per hand grasp\n\n{meta}\n\n{table(results)}"
    atomic_write(args.out[: -len(".json")] + ".md", lambda fh: fh.write(text.encode()))
    print(f"wrote {args.out} and its .md")


if __name__ == "__main__":
    main()
