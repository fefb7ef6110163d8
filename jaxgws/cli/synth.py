"""``jaxgws synth``: optimise grasps on a mesh and save the best ones.

    jaxgws synth --mesh 011_banana --contacts 3 --batch 256 --steps 300 -o best.npz

writes ``best.npz`` (the ``--keep`` best grasps: ``contacts``, ``normals`` ``(k, n, 3)`` inward,
``faces``, ``q``, ``force_closure``, ``com``, ``mu``, ``torque_scale``, ``norm``, ``mesh``; readable
by ``jaxgws score``), ``best.png`` (the best grasp on the mesh) and ``best_q.png`` (the
optimisation curves). JAX is imported inside :func:`run` only, so ``jaxgws --help`` stays fast.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxgws.cli.common import (
    CliError,
    Command,
    check_number,
    check_output,
    contact_model_args,
    load_mesh_arg,
    progress,
    say,
)

HELP = "optimise grasps on a mesh surface by gradient ascent on Q"


def configure(p: argparse.ArgumentParser) -> None:
    """Arguments of ``synth``."""
    from jaxgws.hands.cli import configure_hand, contacts_arg  # hook: --hand (hand-level)

    p.add_argument("--mesh", required=True, help="bundled object id or mesh file")
    p.add_argument(
        "--contacts",
        type=contacts_arg,
        help="contacts per grasp (default 3), or geom names with --hand",
    )
    p.add_argument("--batch", type=int, default=256, help="grasps optimised in parallel")
    p.add_argument("--steps", type=int, default=300, help="optimisation steps")
    p.add_argument("--mu", type=float, help="friction coefficient (default 0.3; with --hand 0.5)")
    p.add_argument("--norm", choices=("linf", "l1"), default="linf")
    p.add_argument("--torque-scale", type=float, help="lambda (1/m), default 1 (--hand: 1/size)")
    p.add_argument(
        "--contact-model", choices=("hard", "soft"), default="hard",
        help="hard fingers, or soft ones with torsional friction (--torsion)",
    )  # fmt: skip
    p.add_argument(
        "--torsion", type=float, default=None, metavar="GAMMA",
        help="torsional friction coefficient gamma (m) of soft fingers",
    )  # fmt: skip
    p.add_argument(
        "--lr", type=float, default=None, help="Adam step (m); default 0.06 * length at 300 steps"
    )
    p.add_argument("--min-distance", type=float, default=0.0, help="least contact spacing (m)")
    region = p.add_mutually_exclusive_group()
    region.add_argument(
        "--box", nargs=6, type=float, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
        help="reachable box (m): lower then upper corner",
    )  # fmt: skip
    region.add_argument(
        "--sphere", nargs=4, type=float, metavar=("X", "Y", "Z", "R"),
        help="reachable sphere (m): centre and radius",
    )  # fmt: skip
    p.add_argument("--normals", choices=("smooth", "face"), default="smooth")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--exact-every", type=int, default=4,
        help="inject the exact solver's minimiser every N steps (0: never; default 4)",
    )  # fmt: skip
    p.add_argument(
        "--exact-phase", type=float, default=None, metavar="F",
        help="share of the steps, at the end, in which force-closure grasps climb the exact Q "
        "itself (0: never, 1: every step; default SynthesisOptions.exact_phase)",
    )  # fmt: skip
    p.add_argument(
        "--reseed-starts", type=int, default=16,
        help="fresh random directions per grasp every 5 steps (default 16)",
    )  # fmt: skip
    p.add_argument(
        "--restarts", type=int, default=8,
        help="times the worst quarter of the batch restarts from the best grasps (0: never; "
        "default 8)",
    )  # fmt: skip
    p.add_argument("--keep", type=int, help="best grasps written (default 1; with --hand all)")
    p.add_argument("-o", "--output", default="best.npz", help="output .npz (default best.npz)")
    p.add_argument("--no-plot", action="store_true", help="do not write the PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.add_argument("--float32", action="store_true", help="compute in float32 (default float64)")
    configure_hand(p)


def _figure_paths(output: str) -> list[str]:
    stem = output[: -len(".npz")]
    return [f"{stem}.png", f"{stem}_q.png"]


def _check_counts(args: argparse.Namespace) -> None:
    if args.contacts < 2:
        raise CliError(f"--contacts must be >= 2, got {args.contacts}")
    for name in ("batch", "steps", "keep", "reseed_starts"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("exact_every", "restarts"):
        if getattr(args, name) < 0:
            raise CliError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")


def _check_region(args: argparse.Namespace) -> None:
    for name, values in (("--box", args.box), ("--sphere", args.sphere)):
        for v in values or ():
            check_number(name, v)
    if args.box is not None and not all(
        a < b for a, b in zip(args.box[:3], args.box[3:], strict=True)
    ):
        raise CliError("--box: each lower corner coordinate must be below the upper one")
    if args.sphere is not None:
        check_number("--sphere radius", args.sphere[3], above=0.0)


def _check_args(args: argparse.Namespace) -> tuple[str, float]:
    """Every option checked before any work; returns ``(contact_model, torsion)``."""
    from jaxgws.hands.cli import contact_mode_defaults

    contact_mode_defaults(args)
    _check_counts(args)
    check_number("--mu", args.mu, above=0.0)
    check_number("--torque-scale", args.torque_scale, minimum=0.0)
    check_number("--min-distance", args.min_distance, minimum=0.0)
    if args.exact_phase is not None:
        check_number("--exact-phase", args.exact_phase, minimum=0.0)
        if args.exact_phase > 1:
            raise CliError(f"--exact-phase must be <= 1, got {args.exact_phase}")
    if args.lr is not None:
        check_number("--lr", args.lr, above=0.0)
    _check_region(args)
    model = contact_model_args(args)
    if not args.output.endswith(".npz"):
        raise CliError(f"--output must end in .npz, got {args.output}")
    check_output(args.output)
    for path in () if args.no_plot else _figure_paths(args.output):
        check_output(path, "a figure")
    return model


def _region(args: argparse.Namespace):
    """The reachable region as :func:`jaxgws.synthesis.optimize` takes it, or None."""
    if args.box is not None:
        return (np.array(args.box[:3]), np.array(args.box[3:]))
    if args.sphere is not None:
        return (np.array(args.sphere[:3]), float(args.sphere[3]))
    return None


def _optimize(args: argparse.Namespace, mesh, model: tuple[str, float]):
    """Run the optimiser with a progress bar; its result."""
    from jaxgws.synthesis import optimize

    bar = progress(args, args.steps, "step", tty_only=False, desc=f"synth {mesh.name}")

    def callback(done: int, values: np.ndarray) -> None:
        bar.set_postfix(fc=f"{np.mean(values > 0):.0%}", best=f"{np.max(values):.3g}")
        bar.update(done - bar.n)

    try:
        return optimize(
            mesh,
            args.contacts,
            batch=args.batch,
            steps=args.steps,
            mu=args.mu,
            norm=args.norm,
            lr=args.lr,
            seed=args.seed,
            torque_scale=args.torque_scale,
            contact_model=model[0],
            torsion=model[1],
            min_distance=args.min_distance,
            region=_region(args),
            normals=args.normals,
            exact_every=args.exact_every,
            **({} if args.exact_phase is None else {"exact_phase": args.exact_phase}),
            reseed_starts=args.reseed_starts,
            restarts=args.restarts,
            chunk=20,
            callback=callback,
        )
    except ValueError as err:
        raise CliError(str(err)) from err
    finally:
        bar.close()


def _write_best(args: argparse.Namespace, mesh, res, order: np.ndarray, model) -> None:
    """The ``--keep`` best grasps, with what ``jaxgws score`` needs to read them back."""
    from jaxgws.io import atomic_write

    arrays = dict(
        contacts=res.contacts[order],
        normals=res.normals[order],
        faces=res.faces[order],
        q=res.q[order],
        force_closure=res.force_closure[order],
        feasible=res.feasible[order],
        com=np.asarray(mesh.com),
        mu=np.float64(args.mu),
        torque_scale=np.float64(args.torque_scale),
        norm=np.array(args.norm),
        contact_model=np.array(model[0]),
        torsion=np.float64(model[1]),
        mesh=np.array(mesh.name),
    )
    atomic_write(args.output, lambda fh: np.savez(fh, **arrays))


def _write_figures(args: argparse.Namespace, mesh, res, best: int) -> list[str]:
    from jaxgws import plot

    title = f"{mesh.name}: best of {len(res.q)}, Q = {float(res.q[best]):.3g}"
    grasp = plot.plot_grasp(mesh, res.contacts[best], res.normals[best], mu=args.mu, title=title)
    paths = _figure_paths(args.output)
    plot.save_figure(grasp, paths[0])
    plot.save_figure(plot.plot_q_curves(res.q_history), paths[1])
    return paths


def run(args: argparse.Namespace) -> int:
    """Run ``synth``; returns the exit status."""
    if args.hand is not None:  # hook: hand-level synthesis lives in jaxgws.hands.cli
        from jaxgws.hands.cli import run as run_hand

        return run_hand(args)
    model = _check_args(args)
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    mesh = load_mesh_arg(args.mesh)
    start = time.perf_counter()
    res = _optimize(args, mesh, model)
    elapsed = time.perf_counter() - start
    # Infeasible grasps (outside the region, too close together) rank below every feasible one.
    order = np.argsort(-np.where(res.feasible, res.q, -1.0), kind="stable")[: args.keep]
    _write_best(args, mesh, res, order, model)
    written = [args.output]
    if not args.no_plot:
        written += _write_figures(args, mesh, res, int(order[0]))
    say(
        args,
        f"{mesh.name}: {args.batch} grasps x {args.steps} steps in {elapsed:.1f} s; "
        f"force closure {res.force_closure.mean():.0%}, median Q {np.median(res.q):.4g}, "
        f"best Q {res.q[order[0]]:.4g}",
        "wrote " + ", ".join(written),
    )
    return 0


COMMAND = Command("synth", HELP, configure, run)
