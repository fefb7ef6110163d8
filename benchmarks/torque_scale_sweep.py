"""Accuracy of the exact solver over torque scales 1e-4 .. 1e4 on antipodal power-drill grasps.

Protocol: ``sample_grasps(load_mesh("035_power_drill"), 4, 512, method="antipodal", seed=7)``,
centre of mass ``load_mesh(...).com``, mu 0.3, L-inf, float64; the first ``--grasps`` candidates
that are force closure at torque scale 1. For each scale lam:

- invariance: the grasp scaled by s = 1/lam (contacts and com times s) scored with torque scale
  lam against the unscaled grasp scored with torque scale 1 (they have the same Q);
- certified: ``reference.certified_q`` (tol 1e-9) on ``--certify`` grasps at the extreme scales,
  relative error ``(q - upper) / upper``.

Usage: ``python benchmarks/torque_scale_sweep.py [--grasps 16] [--certify 2]`` (a few minutes).
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgws import ferrari_canny  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.reference import certified_q  # noqa: E402

OUT = pathlib.Path(__file__).resolve().parent / "results" / "torque_scale_sweep.md"
SCALES = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 1e1, 1e2, 1e3, 1e4)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grasps", type=int, default=16)
    p.add_argument("--certify", type=int, default=2)
    args = p.parse_args()
    mesh = load_mesh("035_power_drill")
    com = np.asarray(mesh.com)
    g = sample_grasps(mesh, 4, 512, method="antipodal", seed=7)
    q1 = np.asarray(ferrari_canny(g.contacts, g.normals, com, mu=0.3))
    keep = np.flatnonzero(q1 > 0)[: args.grasps]
    c, n = g.contacts[keep], g.normals[keep]
    lines = [
        "| torque scale | invariance: max rel. diff. | certified: max rel. error |",
        "|---|---|---|",
    ]
    for lam in SCALES:
        s = 1.0 / lam
        q = np.asarray(ferrari_canny(c * s, n, com * s, mu=0.3, torque_scale=lam))
        inv = np.max(np.abs(q - q1[keep]) / q1[keep])
        cert = ""
        if lam in (SCALES[0], SCALES[-1]):
            k = args.certify
            qd = np.asarray(ferrari_canny(c[:k], n[:k], com, mu=0.3, torque_scale=lam))
            r = certified_q(c[:k], n[:k], com, mu=0.3, torque_scale=lam, tol=1e-9)
            cert = f"{np.max((qd - r.upper) / r.upper):.1e} ({k} grasps, Q {qd.min():.1e}..)"
        lines.append(f"| {lam:g} | {inv:.1e} | {cert} |")
        print(lines[-1], flush=True)
    text = "# Torque-scale sweep (antipodal drill, L-inf)\n\n" + __doc__.split("\n\n")[1] + "\n\n"
    text += f"{len(keep)} grasps; {time.strftime('%Y-%m-%d')}, loaded 2-core machine.\n\n"
    OUT.write_text(text + "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
