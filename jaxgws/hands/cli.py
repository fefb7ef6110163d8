"""``jaxgws synth --hand ...``: hand-level grasp synthesis, hold test, files and a picture.

    jaxgws synth --hand allegro --mesh 004_sugar_box --batch 64 -o grasps.npz

writes ``grasps.npz`` (every grasp, best first: holds, then Q) with ``wrist_pos (B, 3)``,
``wrist_quat (B, 4)`` (w, x, y, z; hand frame -> object frame), ``joints (B, J)``, ``joint_names``,
``contacts``/``normals (B, n, 3)`` (inward), ``contact_names``, ``q``, ``force_closure``,
``penetration_m``, ``distance_m``, and, unless ``--no-hold``, ``holds (B,)``, ``shift_m (B, 6)``,
``turn_deg (B, 6)`` (weight along +x, -x, +y, -y, +z, -z), ``settle_shift_m (B,)``; and
``grasps.png``, the best grasps drawn on the object. The ``synth`` command (``jaxgws/cli/synth.py``) hands over here when
``--hand`` is given; its contact-level options that mean nothing for a hand are refused.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from jaxgws.hands.energy import ENERGIES

METHODS = (*ENERGIES, "sampled")  # the loop's energies by name, and the random baseline
DEFAULT_MU = 0.5  # the hand loop's friction, also the hold test's sliding friction
SHOWN = 3  # grasps drawn in the picture


def contacts_arg(text: str) -> int | tuple[str, ...]:
    """``--contacts``: a count (contact-level synthesis) or comma-separated geom names (hands)."""
    if text.strip().isdigit():
        return int(text)
    names = tuple(n.strip() for n in text.split(","))
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected a count or comma-separated names, got {text!r}")
    return names


def configure_hand(p: argparse.ArgumentParser) -> None:
    """The options ``synth`` gains for hands (added to its parser)."""
    from jaxgws.cli.common import add_cpu_devices

    g = p.add_argument_group("hand-level synthesis (with --hand)")
    g.add_argument(
        "--hand",
        default=None,
        metavar="HAND",
        help="allegro, parallel-jaw or an MJCF .xml (then name --contacts geoms)",
    )
    g.add_argument("--method", choices=METHODS, default="exact_q", help="default exact_q")
    add_cpu_devices(g)  # the hands split over them
    g.add_argument(
        "--starts",
        type=int,
        default=None,
        metavar="K",
        help="starting poses optimised per written grasp, the best kept (default "
        "HandSynthesisOptions.starts)",
    )
    g.add_argument("--no-hold", action="store_true", help="skip the MuJoCo hold test")
    g.add_argument(
        "--density", type=float, default=1000.0, help="object density for the hold test (kg/m^3)"
    )


def contact_mode_defaults(args: argparse.Namespace) -> None:
    """Fill the contact-level defaults of options whose default depends on ``--hand``."""
    from jaxgws.cli import CliError

    if args.contacts is None:
        args.contacts = 3
    elif not isinstance(args.contacts, int):
        raise CliError("--contacts: geom names need --hand (without it, give a count)")
    args.mu = 0.3 if args.mu is None else args.mu
    args.keep = 1 if args.keep is None else args.keep
    args.torque_scale = 1.0 if args.torque_scale is None else args.torque_scale


_CONTACT_ONLY = (
    ("box", None),
    ("sphere", None),
    ("min_distance", 0.0),
    ("contact_model", "hard"),
    ("torsion", None),
    ("normals", "smooth"),
)


def _check(args: argparse.Namespace) -> None:
    """Every hand-mode option checked before any work."""
    from jaxgws.cli.common import CliError, check_number, check_output

    for name, default in _CONTACT_ONLY:
        if getattr(args, name) != default:
            flag = "--" + name.replace("_", "-")
            raise CliError(f"{flag} is for contact-level synthesis; the hand file sets it")
    if isinstance(args.contacts, int):
        raise CliError("--contacts with --hand takes geom names, comma-separated")
    for name in ("batch", "steps"):
        if getattr(args, name) < 1:
            raise CliError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.keep is not None and args.keep < 1:
        raise CliError(f"--keep must be >= 1, got {args.keep}")
    if args.starts is not None and args.starts < 1:
        raise CliError(f"--starts must be >= 1, got {args.starts}")
    args.mu = DEFAULT_MU if args.mu is None else args.mu
    check_number("--mu", args.mu, above=0.0)
    check_number("--density", args.density, above=0.0)
    if args.torque_scale is not None:
        check_number("--torque-scale", args.torque_scale, above=0.0)
    if args.lr is not None:
        check_number("--lr", args.lr, above=0.0)
    if args.exact_phase is not None and not 0.0 <= args.exact_phase <= 1.0:
        raise CliError(f"--exact-phase must be in [0, 1], got {args.exact_phase}")
    if not args.output.endswith(".npz"):
        raise CliError(f"--output must end in .npz, got {args.output}")
    check_output(args.output)
    if not args.no_plot:
        check_output(args.output[: -len(".npz")] + ".png", "the figure")


def _inputs(args: argparse.Namespace):
    """(hand, mesh) from the command line, errors as one line."""
    from jaxgws.cli import CliError
    from jaxgws.geometry.mesh import load_mesh
    from jaxgws.hands import load

    contacts = None if args.contacts is None else list(args.contacts)
    try:
        hand = load(args.hand, contacts=contacts)
        mesh = load_mesh(args.mesh)
    except (ValueError, TypeError) as err:
        raise CliError(str(err)) from err
    return hand, mesh


def _synthesize(args: argparse.Namespace, hand, mesh):
    from jaxgws.hands import sample_poses, synthesize
    from jaxgws.hands.loop import HandSynthesisOptions

    fields = dict(steps=args.steps, mu=args.mu, torque_scale=args.torque_scale)
    if args.lr is not None:
        fields["lr"] = args.lr
    if args.exact_phase is not None:  # the exact-Q energy's share of steps with the exact Q
        fields["exact_phase"] = args.exact_phase
    if args.starts is not None:
        fields["starts"] = args.starts
    options = HandSynthesisOptions()._replace(**fields)
    if args.method == "sampled":
        return sample_poses(hand, mesh, args.batch, args.seed, options=options)
    energy = ENERGIES[args.method]
    return synthesize(hand, mesh, batch=args.batch, energy=energy, seed=args.seed, options=options)


def _arrays(args, hand, mesh, res, held, order) -> dict:
    poses = res.poses
    arrays = dict(
        wrist_pos=np.asarray(poses.wrist_pos)[order],
        wrist_quat=np.asarray(poses.wrist_quat)[order],
        joints=np.asarray(poses.joints)[order],
        joint_names=np.array(hand.joint_names),
        contacts=np.asarray(res.contacts)[order],
        normals=np.asarray(res.normals)[order],
        contact_names=np.array(hand.contact_names),
        q=np.asarray(res.q)[order],
        force_closure=np.asarray(res.q)[order] > 0,
        penetration_m=np.asarray(res.penetration_m)[order],
        distance_m=np.asarray(res.distance_m)[order],
        hand=np.array(hand.name),
        mesh=np.array(mesh.name),
        com=np.asarray(mesh.com),
        mu=np.float64(args.mu),
        method=np.array(args.method),
        torque_scale=np.float64(args.torque_scale or 1.0 / mesh.length),
        s_per_grasp=np.float64(res.wall_s / args.batch),
    )
    if held is not None:
        arrays.update(
            holds=held.holds[order],
            shift_m=held.shift_m[order],
            turn_deg=held.turn_deg[order],
            settle_shift_m=held.settle_shift_m[order],
        )
    return arrays


def _picture(path: str, hand, mesh, arrays: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    from jaxgws.hands.draw import plot_hand_grasps
    from jaxgws.hands.kinematics import HandPose
    from jaxgws.plot import save_figure

    k = min(SHOWN, len(arrays["q"]))
    poses = HandPose(*(arrays[f][:k] for f in ("wrist_pos", "wrist_quat", "joints")))
    held = arrays.get("holds")
    titles = [
        f"Q = {arrays['q'][i]:.3g}"
        + ("" if held is None else (", holds" if held[i] else ", drops"))
        for i in range(k)
    ]
    fig = plot_hand_grasps(hand, mesh, poses, contacts=arrays["contacts"][:k], titles=titles)
    method = str(arrays["method"])
    fig.suptitle(f"{hand.name} on {mesh.name}: best {k} of {len(arrays['q'])} ({method})")
    save_figure(fig, path)


def run(args: argparse.Namespace) -> int:
    """Run ``synth --hand``; returns the exit status."""
    from jaxgws.cli.common import setup_devices

    _check(args)
    setup_devices(args)  # before anything runs JAX
    import jax

    jax.config.update("jax_enable_x64", not args.float32)
    from jaxgws.hands.hold import HoldOptions, hold_test
    from jaxgws.io import atomic_write

    hand, mesh = _inputs(args)
    start = time.perf_counter()
    res = _synthesize(args, hand, mesh)
    held = None
    if not args.no_hold:
        opts = HoldOptions(friction=args.mu, density=args.density)
        held = hold_test(hand, mesh, res.poses, opts)
    elapsed = time.perf_counter() - start
    rank = np.asarray(res.q, dtype=np.float64) + (0 if held is None else 1e6 * held.holds)
    order = np.argsort(-rank, kind="stable")[: args.keep]
    arrays = _arrays(args, hand, mesh, res, held, order)
    atomic_write(args.output, lambda fh: np.savez(fh, **arrays))
    written = [args.output]
    if not args.no_plot:
        written.append(args.output[: -len(".npz")] + ".png")
        _picture(written[-1], hand, mesh, arrays)
    if not args.quiet:
        hold_text = "" if held is None else f", hold {held.holds.mean():.0%}"
        print(
            f"{hand.name} on {mesh.name} ({args.method}): {args.batch} grasps in {elapsed:.1f} s; "
            f"force closure {np.mean(np.asarray(res.q) > 0):.0%}{hold_text}, "
            f"best Q {np.max(res.q):.4g}, deepest penetration "
            f"{1e3 * np.max(res.penetration_m):.1f} mm",
            file=sys.stderr,
        )
        print("wrote " + ", ".join(written), file=sys.stderr)
    return 0
