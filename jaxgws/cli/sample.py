"""``jaxgws sample``: candidate grasps on a mesh, written in the format ``score`` reads."""

from __future__ import annotations

import argparse

import numpy as np

from jaxgws.cli.common import (
    DEFAULT_MU,
    Command,
    add_contacts,
    check_counts,
    check_number,
    check_output,
    load_mesh_arg,
    progress,
    say,
)
from jaxgws.io import check_suffix, write_grasps

HELP = "sample candidate grasps on a mesh, in the format `score` reads"
_BLOCK = 10_000  # grasps sampled per call: bounds the sampler's memory, shows progress


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", required=True, help="bundled object id or mesh file")
    add_contacts(p)
    p.add_argument("--count", type=int, default=1000, help="number of grasps (default 1000)")
    p.add_argument("--method", choices=("uniform", "antipodal"), default="uniform")
    p.add_argument("--normals", choices=("face", "vertex"), default="face")
    p.add_argument(
        "--mu",
        type=float,
        default=DEFAULT_MU,
        help="stored with the grasps; the antipodal sampler aims for it",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-o", "--output", required=True, help="grasp file: .npz (or .csv)")
    p.add_argument("--quiet", action="store_true")


def _sample(args: argparse.Namespace, mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``contacts, normals (count, n, 3), faces (count, n)`` in blocks of one random stream."""
    from jaxgws.geometry.sampling import sample_grasps

    rng = np.random.default_rng(args.seed)  # one Generator: the grasps depend only on the seed
    parts = []
    with progress(args, args.count, "grasp") as bar:
        for s in range(0, args.count, _BLOCK):
            m = min(_BLOCK, args.count - s)
            parts.append(
                sample_grasps(
                    mesh,
                    args.contacts,
                    m,
                    method=args.method,
                    normals=args.normals,
                    seed=rng,
                    mu=args.mu,
                )
            )
            bar.update(m)
    return tuple(
        np.concatenate([getattr(p, f) for p in parts]) for f in ("contacts", "normals", "faces")
    )


def run(args: argparse.Namespace) -> int:
    check_suffix(args.output, (".npz", ".csv"), "a grasp output")
    check_counts(args)
    check_number("--mu", args.mu, above=0.0)
    check_output(args.output)
    mesh = load_mesh_arg(args.mesh)
    contacts, normals, faces = _sample(args, mesh)
    extra = {"faces": faces, "mesh": mesh.name} if args.output.lower().endswith(".npz") else {}
    write_grasps(args.output, contacts, normals, mesh.com, args.mu, **extra)
    say(args, f"sampled {args.count} grasps on {mesh.name} ({args.method}); wrote {args.output}")
    return 0


COMMAND = Command("sample", HELP, configure, run)
