"""The second round of descents (``SolverOptions.escalation_starts``): what it costs and fixes.

Protocol: on each object, three batches of ``--batch`` grasps (mu 0.3, torque scale 1, L-inf,
float64, com = mean of the mesh vertices, as in ``exact_q.py``): uniform candidates
(``sample_grasps(..., method="uniform")``), force-closure uniform grasps, and force-closure
antipodal grasps (``method="antipodal"``, the antipodal pool's seed). Each batch is scored with
the second round (the default) and without it (``escalation_starts=0``), alternately, ``--rounds``
times: the median wall time of each and the median of the per-round ratios. Where the two differ,
the grasps more than 1e-3 / 1e-2 lower with the round (a local minimum it escapes) and more than
1e-9 higher. Also ``jax.jit(jax.value_and_grad(...))`` on the force-closure uniform batch.

Usage: ``python benchmarks/escalation_ab.py [--objects 035_power_drill] [--rounds 7]``; writes
``benchmarks/results/escalation_ab.md``.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", len(os.sched_getaffinity(0)))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from exact_q import CONTACTS, MU, POOL_SEED, machine  # noqa: E402  (this folder)

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.solver import SolverOptions, ferrari_canny  # noqa: E402
from jaxgws.solver.xla_options import options_for  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "results" / "escalation_ab.md"
VARIANTS = {"second round": SolverOptions(), "none": SolverOptions(escalation_starts=0)}


def batches(name: str, size: int) -> dict:
    """The three batches of ``name``: (contacts, normals) each, and the com."""
    n = CONTACTS[name]
    mesh = load_mesh(name, com="points")
    com = mesh.vertices.mean(axis=0)
    off = VARIANTS["none"]

    def force_closure(method: str, seed) -> tuple[np.ndarray, np.ndarray]:
        rng, cs, ns = np.random.default_rng(seed), [], []
        while sum(len(c) for c in cs) < size:
            g = sample_grasps(mesh, n, size, method=method, seed=rng, mu=MU)
            q = np.asarray(ferrari_canny(g.contacts, g.normals, com, mu=MU, options=off))
            cs.append(g.contacts[q > 0])
            ns.append(g.normals[q > 0])
        return np.concatenate(cs)[:size], np.concatenate(ns)[:size]

    uniform = sample_grasps(mesh, n, size, method="uniform", seed=np.random.default_rng([1, n]))
    return {
        "uniform candidates": (uniform.contacts, uniform.normals),
        "force-closure uniform": force_closure("uniform", [2, n]),
        "force-closure antipodal": force_closure("antipodal", [0, n, POOL_SEED]),
    }, com


def eager(options: SolverOptions):
    def call(c, n, com):
        return np.asarray(jax.block_until_ready(ferrari_canny(c, n, com, mu=MU, options=options)))

    return call


def value_and_grad(options: SolverOptions):
    fn = jax.jit(
        jax.value_and_grad(
            lambda c, n, com: ferrari_canny(c, n, com, mu=MU, options=options).sum(), (0, 1)
        ),
        compiler_options=options_for(jax.default_backend()),
    )

    def call(c, n, com):
        value, grads = jax.block_until_ready(fn(jnp.asarray(c), jnp.asarray(n), jnp.asarray(com)))
        assert all(np.all(np.isfinite(np.asarray(g))) for g in grads), "non-finite gradient"
        return np.asarray(value)

    return call


def alternate(calls: dict, args: tuple, rounds: int) -> dict:
    """First-call and median seconds of each call, run in turn ``rounds`` times, the median
    per-round ratio to the last one, and each call's result."""
    out = {k: {"first": 0.0, "times": []} for k in calls}
    for k, call in calls.items():
        t = time.perf_counter()
        out[k]["result"] = call(*args)
        out[k]["first"] = time.perf_counter() - t
    for _ in range(rounds):
        for k, call in calls.items():
            t = time.perf_counter()
            call(*args)
            out[k]["times"].append(time.perf_counter() - t)
    base = np.asarray(out[list(calls)[-1]]["times"])
    for v in out.values():
        v["median"] = float(np.median(v["times"]))
        v["ratio"] = float(np.median(np.asarray(v["times"]) / base))
    return out


def differences(q_on: np.ndarray, q_off: np.ndarray) -> str:
    rel = (q_off - q_on) / np.where(q_on > 0, q_on, 1.0)
    return (
        f"{int(np.sum(rel > 1e-3))} / {int(np.sum(rel > 1e-2))} lower "
        f"(largest {max(float(rel.max()), 0.0):.1e}), {int(np.sum(rel < -1e-9))} higher "
        f"(largest {max(float(-rel.min()), 0.0):.1e}), force-closure flags "
        f"{'equal' if np.array_equal(q_on > 0, q_off > 0) else 'DIFFER'}"
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", default=",".join(CONTACTS))
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--out", default=str(OUT))
    args = p.parse_args(argv)
    info = machine()
    rows = []
    for name in args.objects.split(","):
        sets, com = batches(name, args.batch)
        for label, (c, n) in sets.items():
            calls = {k: eager(o) for k, o in VARIANTS.items()}
            res = alternate(calls, (c, n, com), args.rounds)
            rows.append((name, label, "eager", res))
            print(name, label, {k: round(v["median"], 4) for k, v in res.items()}, flush=True)
        c, n = sets["force-closure uniform"]
        calls = {k: value_and_grad(o) for k, o in VARIANTS.items()}
        res = alternate(calls, (c, n, com), args.rounds)
        rows.append((name, "force-closure uniform", "jit(value_and_grad)", res))
        print(name, "jit vg", {k: round(v["median"], 4) for k, v in res.items()}, flush=True)
    lines = [
        "# The second round of descents: cost and fixes (`benchmarks/escalation_ab.py`)",
        "",
        f"Run {info['date']}: {info['nproc']} CPUs ({info['cpu']}), {info['devices']} JAX CPU "
        f"devices, JAX {info['jax']}; load average at start {info['load']}, at end "
        f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}. Batches of {args.batch}, "
        f"{args.rounds} alternating rounds.",
        "",
        "| object | batch | call | grasps/s, second round | grasps/s, none | time ratio "
        "(median per round) | first call s (round / none) | with the round: >1e-3 / >1e-2 "
        "lower, higher |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, label, call, res in rows:
        on, off = res["second round"], res["none"]
        lines.append(
            f"| {name} | {label} | {call} | {args.batch / on['median']:,.0f} | "
            f"{args.batch / off['median']:,.0f} | {on['ratio']:.3f} | "
            f"{on['first']:.1f} / {off['first']:.1f} | "
            f"{differences(on['result'], off['result']) if call == 'eager' else ''} |"
        )
    text = "\n".join(lines) + "\n"
    pathlib.Path(args.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
