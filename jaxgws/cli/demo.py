"""``jaxgws demo``: sample, score and plot grasps on a bundled object, with timings."""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxgws.cli.common import (
    DEFAULT_MU,
    CliError,
    Command,
    add_contacts,
    add_cpu_devices,
    check_counts,
    check_number,
    check_output,
    devices_text,
    load_mesh_arg,
    rate,
    setup_devices,
    setup_jax,
)

HELP = "sample, score and plot grasps on a bundled object"


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--object", default="011_banana", help="bundled object id or mesh file")
    add_contacts(p)
    p.add_argument("--count", type=int, default=512)
    p.add_argument("--mu", type=float, default=DEFAULT_MU)
    p.add_argument(
        "--method", choices=("uniform", "antipodal"), default="antipodal", help="sampler"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--top", type=int, default=5, help="rows of the table (default 5)")
    p.add_argument("-o", "--output", default="demo.png", help="PNG of the best grasp")
    p.add_argument("--float32", action="store_true", help=argparse.SUPPRESS)
    add_cpu_devices(p)


def _check(args: argparse.Namespace) -> None:
    check_counts(args)
    if args.top < 1:
        raise CliError(f"--top must be >= 1, got {args.top}")
    check_number("--mu", args.mu, above=0.0)
    check_output(args.output)


def _print_table(args, mesh, q: np.ndarray, fc: np.ndarray) -> np.ndarray:
    """The summary and the ``--top`` best grasps; returns the order, best first."""
    order = np.argsort(-q, kind="stable")
    print(
        f"{mesh.name}: {args.count} {args.method} grasps of {args.contacts} contacts, "
        f"mu = {args.mu}, L-inf, torque scale 1/m"
    )
    print(f"force closure: {int(fc.sum())} of {args.count} ({100 * fc.mean():.1f}%)")
    print(f"{'rank':>4} {'grasp':>6} {'Q':>12}  force closure")
    for r, i in enumerate(order[: args.top], start=1):
        print(f"{r:>4} {i:>6} {q[i]:>12.4e}  {'yes' if fc[i] else 'no'}")
    return order


def run(args: argparse.Namespace) -> int:
    setup_devices(args)
    from jaxgws.cli.score import make_scorer
    from jaxgws.geometry.sampling import sample_grasps

    _check(args)
    setup_jax(args)
    mesh = load_mesh_arg(args.object)
    t = time.perf_counter()
    g = sample_grasps(
        mesh, args.contacts, args.count, method=args.method, seed=args.seed, mu=args.mu
    )
    t_sample = time.perf_counter() - t
    scorer = make_scorer("exact", "linf", 1.0)
    com = np.broadcast_to(mesh.com, (args.count, 3))
    mu = np.full(args.count, args.mu)
    t = time.perf_counter()
    scorer.compile(g.contacts, g.normals, com, mu)
    t_compile = time.perf_counter() - t
    t = time.perf_counter()
    q, fc = scorer(g.contacts, g.normals, com, mu)
    t_score = time.perf_counter() - t
    best = int(_print_table(args, mesh, q, fc)[0])
    print(
        f"sampling {t_sample:.2f} s; compile {t_compile:.2f} s; scoring {t_score:.2f} s = "
        f"{rate(args.count, t_score)} grasps/s after compilation, {devices_text()}"
    )
    from jaxgws.plot import plot_grasp, save_figure

    title = f"{mesh.name}: Q = {q[best]:.3e}"
    fig = plot_grasp(mesh, g.contacts[best], g.normals[best], mu=args.mu, title=title)
    save_figure(fig, args.output)
    print(f"wrote {args.output} (grasp {best})")
    return 0


COMMAND = Command("demo", HELP, configure, run)
