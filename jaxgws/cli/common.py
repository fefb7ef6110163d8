"""What the commands share: the user-error type, option checks, JAX and device set-up, output.

Module-level imports stay light (NumPy and the file module only): every command module imports
this one, and ``jaxgws --help`` builds all their parsers.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from jaxgws.io import GraspFileError, check_writable

DEFAULT_MU = 0.3


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


@dataclass(frozen=True)
class Command:
    """One subcommand: its parser's arguments (``configure``) and ``run(args) -> exit status``."""

    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# --------------------------------------------------------------------------- checks


def check_number(
    name: str, value: float, *, minimum: float | None = None, above: float | None = None
) -> None:
    """Raise a :class:`CliError` unless ``value`` is finite and ``>= minimum`` / ``> above``."""
    if not np.isfinite(value):
        raise CliError(f"{name} must be a finite number, got {value}")
    if minimum is not None and value < minimum:
        raise CliError(f"{name} must be >= {minimum:g}, got {value}")
    if above is not None and value <= above:
        raise CliError(f"{name} must be > {above:g}, got {value}")


def check_output(path: str, what: str = "the output") -> None:
    """The output path's checks (:func:`jaxgws.io.check_writable`) as a user error."""
    try:
        check_writable(path, what)
    except GraspFileError as err:
        raise CliError(str(err)) from err


def check_counts(args: argparse.Namespace) -> None:
    """``--contacts`` and ``--count`` of the sampling commands."""
    if args.contacts < 2 or args.count < 1:
        raise CliError("--contacts must be >= 2 and --count >= 1")


def add_contacts(p: argparse.ArgumentParser) -> None:
    p.add_argument("--contacts", type=int, default=3, help="contacts per grasp (default 3)")


def add_contact_model(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--contact-model",
        choices=("hard", "soft"),
        default="hard",
        help="hard fingers (point contacts with friction) or soft ones (with torsional friction)",
    )
    p.add_argument(
        "--torsion",
        type=float,
        default=None,
        metavar="GAMMA",
        help="torsional friction coefficient gamma (m) of soft fingers, |tau_n| <= gamma f_n",
    )


def contact_model_args(args: argparse.Namespace) -> tuple[str, float]:
    """``(contact_model, torsion)`` of ``--contact-model``/``--torsion``, checked."""
    model, torsion = args.contact_model, args.torsion
    if model == "hard":
        if torsion is not None:
            raise CliError("--torsion is for soft fingers: add --contact-model soft")
        return model, 0.0
    if torsion is None:
        raise CliError("--contact-model soft needs --torsion GAMMA (m)")
    check_number("--torsion", torsion, minimum=0.0)
    return model, float(torsion)


# --------------------------------------------------------------------------- the object


def load_mesh_arg(source: str):
    """:func:`jaxgws.geometry.mesh.load_mesh` with its errors as user errors (trimesh loads here)."""
    from jaxgws.geometry.mesh import load_mesh

    try:
        return load_mesh(source)
    except ValueError as err:
        raise CliError(str(err)) from err


class ObjectArgs(NamedTuple):
    """``--com``/``--mesh`` and ``--torque-scale`` resolved.

    Attributes:
      com: ``(3,)`` from ``--com`` or the mesh, or None (the file's own).
      torque_scale: lam (1/m); ``--torque-scale mesh`` gives 1 / the mesh's length.
      mesh: the loaded ``--mesh``, or None.
    """

    com: np.ndarray | None
    torque_scale: float
    mesh: Any


def check_object_args(args: argparse.Namespace) -> float | None:
    """Check ``--mu``, ``--com`` and ``--torque-scale``; the scale, None for ``mesh``."""
    if args.mu is not None:
        check_number("--mu", args.mu, above=0.0)
    for value in args.com or ():
        check_number("--com", value)
    if args.torque_scale == "mesh":
        if args.mesh is None:
            raise CliError("--torque-scale mesh needs --mesh")
        return None
    try:
        scale = float(args.torque_scale)
    except ValueError:
        raise CliError(
            f"--torque-scale must be a number or 'mesh', not {args.torque_scale!r}"
        ) from None
    check_number("--torque-scale", scale, minimum=0.0)
    return scale


def object_args(args: argparse.Namespace) -> ObjectArgs:
    """The centre of mass and torque scale the options give (loads ``--mesh``)."""
    scale = check_object_args(args)
    if args.mesh is None:
        com = None if args.com is None else np.asarray(args.com, dtype=np.float64)
        return ObjectArgs(com, scale, None)
    mesh = load_mesh_arg(args.mesh)
    scale = 1.0 / mesh.length if scale is None else scale
    return ObjectArgs(np.asarray(mesh.com, dtype=np.float64), scale, mesh)


# --------------------------------------------------------------------------- JAX and devices


def add_cpu_devices(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=None,
        help="CPU devices to split the batch over (default: one per core when JAX runs on the "
        "CPU; 1 turns it off)",
    )


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def setup_devices(args: argparse.Namespace) -> None:
    """Set the CPU device count; first thing in a command, before anything runs JAX."""
    import jax

    # One XLA CPU device runs the solver's small batched kernels on about one core; one device per
    # core runs the blocks of a batch concurrently (quality splits its batch over local devices).
    # Only a fresh process can choose: the count is fixed once JAX has run anything.
    count = getattr(args, "cpu_devices", None)
    forced = "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
    if count is None and (forced or not getattr(args, "_fresh_process", False)):
        return
    count = cpu_count() if count is None else count
    if count < 1:
        raise CliError(f"--cpu-devices must be >= 1, got {count}")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        print("jaxgws: warning: JAX is already running; --cpu-devices ignored", file=sys.stderr)


def setup_jax(args: argparse.Namespace) -> None:
    """Precision (float64 unless ``--float32``) and the persistent compilation cache."""
    import jax

    # Q's accuracy targets are stated for float64; --float32 trades them for speed on accelerators.
    jax.config.update("jax_enable_x64", not getattr(args, "float32", False))
    # Compiling the exact solver takes seconds; a persistent cache makes later runs start at once.
    # JAXGWS_CACHE_DIR="" turns it off; JAX's own JAX_COMPILATION_CACHE_DIR wins when set.
    default = os.path.join(os.path.expanduser("~"), ".cache", "jaxgws", "xla")
    cache = os.environ.get("JAXGWS_CACHE_DIR", default)
    if cache and not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", cache)


def devices_text() -> str:
    import jax

    devices = jax.local_devices()
    kind = devices[0].platform.upper() if devices[0].platform != "cpu" else "CPU"
    return f"on {len(devices)} {kind} device{'s' if len(devices) > 1 else ''}"


# --------------------------------------------------------------------------- output


def say(args: argparse.Namespace, *lines: str) -> None:
    """Print ``lines`` to stderr unless ``--quiet``."""
    if not getattr(args, "quiet", False):
        for line in lines:
            print(line, file=sys.stderr)


def rate(count: int, seconds: float) -> str:
    per_second = count / seconds
    return f"{per_second:,.0f}" if per_second >= 100 else f"{per_second:.3g}"


def progress(
    args: argparse.Namespace,
    total: int,
    unit: str,
    *,
    initial: int = 0,
    tty_only: bool = True,
    **kw,
):
    """A tqdm bar on stderr unless ``--quiet`` (and, with ``tty_only``, off a terminal)."""
    from tqdm.auto import tqdm

    hidden = getattr(args, "quiet", False) or (tty_only and not sys.stderr.isatty())
    return tqdm(
        total=total,
        initial=initial,
        unit=unit,
        file=sys.stderr,
        disable=hidden,
        dynamic_ncols=True,
        **kw,
    )
