"""The ``jaxgws`` command line: ``score``, ``sample``, ``demo``, ``synth``.

Each command is a module with ``configure(parser)`` and ``run(args) -> exit status``, listed in
:data:`COMMANDS`; their shared checks and set-up are in :mod:`jaxgws.cli.common`. The modules
import JAX, trimesh and matplotlib inside ``run`` only, so that ``jaxgws --help`` and a ``score``
of a file that holds its centre of mass load neither mesh nor plot libraries.

User errors (bad files, bad options, an output path that cannot be written) print one line
``jaxgws: error: ...`` and exit with status 2, without a traceback, before any work is done.
Grasp and result files are read and written by :mod:`jaxgws.io` (formats there). Command-line
values win over values stored in the file (``--com`` / ``--mesh`` over ``com``, ``--mu`` over
``mu``); ``mu`` defaults to 0.3.
"""

from __future__ import annotations

import argparse
import sys

from jaxgws.cli import demo, sample, score, synth
from jaxgws.cli.common import CliError, Command
from jaxgws.io import GraspFileError

COMMANDS: tuple[Command, ...] = (score.COMMAND, sample.COMMAND, demo.COMMAND, synth.COMMAND)
FORMATS = """grasp files (k grasps of n contacts, normals pointing INTO the object):
  .npz  arrays contacts, normals (k, n, 3); optional com (3,) or (k, 3), mu () or (k,)
  .npy  float array (k, n, 6): point then normal of each contact; or a structured
        array of k records with fields contacts, normals of shape (n, 3)
  .csv  header p0x,p0y,p0z,n0x,n0y,n0z,p1x,... (any order, optional mu), one grasp per row
command-line --com/--mesh and --mu win over the file's com and mu (default mu 0.3)"""


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command; each sets ``_run`` to its ``run``."""
    parser = argparse.ArgumentParser(
        prog="jaxgws",
        description="Exact, batched Ferrari-Canny grasp quality. Try `jaxgws demo`.",
        epilog=FORMATS,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _interrupted(args: argparse.Namespace) -> int:
    where = getattr(args, "output", None)
    hint = (
        f"; finished chunks are kept in {where}.partial, rerun with --resume"
        if args.command == "score"
        else ""
    )
    print(f"jaxgws: interrupted{hint}", file=sys.stderr)
    return 130


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``jaxgws`` and ``python -m jaxgws``; returns the exit status."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error argparse already printed
        return int(exc.code or 0)
    if getattr(args, "_run", None) is None:
        parser.print_help()
        return 2
    # Run as a program (not called from Python): JAX has not started, so its devices can be set.
    args._fresh_process = argv is None
    try:
        return int(args._run(args))
    except (CliError, GraspFileError) as err:
        print(f"jaxgws: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted(args)


__all__ = ["COMMANDS", "CliError", "build_parser", "main"]
