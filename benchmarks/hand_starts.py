"""Best of k starts: how the hold rate of hand grasps grows with starting poses per grasp.

For each hand and object, ``--count`` hands are optimised once with ``starts=1`` (the loop's
other defaults) by each energy, re-scored and hold-tested one by one. The best-of-k rate is then
read off the same candidates: consecutive runs of k are one returned grasp, kept by
:func:`jaxgws.hands.loop.rank_key` (the energy's own quality term) or, for comparison, by Q alone
or the frictionless residual alone. So every k is measured on the same starts, and the k = 1 row
is what one start per grasp gives. Writes ``benchmarks/results/hand_starts.{json,md}`` (the
helpers of ``hand_synthesis.py``, beside this file).
Run: ``python benchmarks/hand_starts.py [--count 96]``.
"""

from __future__ import annotations

import argparse
import json
import os

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from hand_synthesis import (  # noqa: E402  (this folder: the script's first path entry)
    HANDS,
    OBJECTS,
    RESULTS,
    machine,
    markdown_table,
    write_results,
)

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.hands import HandSynthesisOptions, load, synthesize  # noqa: E402
from jaxgws.hands.energy import ENERGIES, Energy, frictionless_residual  # noqa: E402
from jaxgws.hands.hold import HoldOptions, hold_test  # noqa: E402
from jaxgws.hands.loop import rank_key  # noqa: E402


def best_of(holds: np.ndarray, key: np.ndarray, k: int) -> float:
    """Hold rate of the best (by ``key``) of each run of ``k`` consecutive candidates."""
    groups = len(holds) // k
    pick = np.argmax(key[: groups * k].reshape(groups, k), axis=1)
    return float(holds[: groups * k].reshape(groups, k)[np.arange(groups), pick].mean())


def measure(hand, mesh, energy: Energy, count: int, seed: int) -> dict:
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


COLUMNS = (
    "hand", "object", "energy", "force closure (1 start)", "hold of FC",
    "best of 1 / 2 / 3 / 4 (own key)", "best of 4 by Q / by residual",
)  # fmt: skip


def _cells(r: dict) -> list:
    fc = r["hold_of_force_closure"]
    return [
        f"{r['force_closure']:.0%}",
        "-" if fc is None else f"{fc:.0%}",
        " / ".join(f"{v:.0%}" for v in r["best_of"]["own"].values()),
        f"{r['best_of']['q']['4']:.0%} / {r['best_of']['residual']['4']:.0%}",
    ]


def table(results: dict) -> str:
    """The Markdown table of ``{hand: {object: {energy: r}}}``."""
    return markdown_table(COLUMNS, results, _cells)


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
            for name, energy in ENERGIES.items():  # the names key the JSON
                r = measure(hand, mesh, energy, args.count, args.seed)
                results.setdefault(hand_name, {}).setdefault(obj, {})[name] = r
                print(hand_name, obj, name, json.dumps(r), flush=True)
    meta = (
        f"{args.count} candidates per row (groups of k consecutive ones), seed {args.seed}; "
        f"{machine()}"
    )
    write_results(args.out, results, "Best of k starts per hand grasp", meta, table(results))
    print(f"wrote {args.out} and its .md")


if __name__ == "__main__":
    main()
