"""The grasps the second round of descents changes, certified.

Protocol: each object's first batch of ``--batch`` antipodal candidates of the antipodal pool
(``exact_q.py``: ``sample_grasps(..., method="antipodal")``, seed ``[0, n, 18]``, mu 0.3, torque
scale 1, L-inf, float64, com = mean of the mesh vertices), scored with the second round (the
default) and without it (``escalation_starts=0``). Every grasp whose Q differs by more than
``--changed`` (relative) is certified with ``reference.certified_solve`` (tol ``--tol``): the
excess ``(q - lower) / lower`` of both results over the certified lower bound.

Usage: ``python benchmarks/escalation_fixes.py``; writes ``benchmarks/results/escalation_fixes.md``.
"""

from __future__ import annotations

import argparse
import os
import pathlib

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", len(os.sched_getaffinity(0)))

import numpy as np  # noqa: E402
from exact_q import CONTACTS, MU, POOL_SEED, machine  # noqa: E402  (this folder)

from jaxgws import reference  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.solver import SolverOptions, ferrari_canny  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "results" / "escalation_fixes.md"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", default=",".join(CONTACTS))
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--changed", type=float, default=1e-6)
    p.add_argument("--tol", type=float, default=1e-7)
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    info = machine()
    lines = [
        "# The grasps the second round changes, certified (`benchmarks/escalation_fixes.py`)",
        "",
        f"Run {info['date']}: {info['nproc']} CPUs ({info['cpu']}), JAX {info['jax']}. "
        f"First {args.batch} antipodal candidates of each pool; grasps whose Q moved by more "
        f"than {args.changed:g} relative, certified at tol {args.tol:g}. Excess: "
        "`(q - lower) / lower`.",
        "",
        "| object | force closure | changed: lower / higher | candidate | certified lower | "
        "excess without the round | excess with it |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in args.objects.split(","):
        n = CONTACTS[name]
        mesh = load_mesh(name, com="points")
        com = mesh.vertices.mean(axis=0)
        rng = np.random.default_rng([0, n, POOL_SEED])
        g = sample_grasps(mesh, n, args.batch, method="antipodal", seed=rng, mu=MU)
        q = {
            k: np.asarray(ferrari_canny(g.contacts, g.normals, com, mu=MU, options=o))
            for k, o in (("on", SolverOptions()), ("off", SolverOptions(escalation_starts=0)))
        }
        rel = (q["off"] - q["on"]) / np.where(q["on"] > 0, q["on"], 1.0)
        changed = np.flatnonzero(np.abs(rel) > args.changed)
        head = (
            f"| {name} | {int(np.sum(q['on'] > 0))} | {int(np.sum(rel > args.changed))} / "
            f"{int(np.sum(rel < -args.changed))} |"
        )
        if changed.size == 0:
            lines.append(head + " | | | |")
        for j, i in enumerate(changed):
            s = reference.certified_solve(
                g.contacts[i], g.normals[i], com, mu=MU, torque_scale=1.0, tol=args.tol
            )
            lo = s.lower
            excess = {k: (q[k][i] - lo) / lo for k in q}
            lines.append(
                (head if j == 0 else "| | | |")
                + f" {i} | {lo:.6e} | {excess['off']:.2e} | {excess['on']:.2e} |"
            )
            print(name, i, lo, excess, flush=True)
    text = "\n".join(lines) + "\n"
    pathlib.Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
