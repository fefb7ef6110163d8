"""Build the certified sets of the grasps users score (antipodal, soft, L1, small/large torque scale).

Each set: antipodal candidates sampled on a bundled YCB mesh (``jaxgws.sample_grasps``, this
script's seeds), centre of mass = the mesh's volume centroid (``load_mesh(...).com``), mu = 0.3,
certified one at a time with ``jaxgws.reference.certified_solve`` (independent of the solver) until
``FC`` force-closure and ``NONFC`` non-force-closure grasps are found, at the gap ``TOL`` (``TOLS``
per set). Force-closure grasps whose certified bracket did not close to ``GAP`` (``GAPS``) are
skipped. The format is described in README.md.

Usage: ``python tests/data/make_sets.py [NAME ...]`` (default: every set; a few minutes each on
one core).
"""

from __future__ import annotations

import pathlib
import sys
import time

import jax

# Without x64 the reference would see the grasps rounded to float32.
jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.geometry.sampling import sample_grasps  # noqa: E402
from jaxgws.reference import certified_solve  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
MU = 0.3
FC, NONFC = 12, 6
GAP = 1e-7  # largest relative certified gap kept
TOL = 3e-8  # the certified solves stop at this gap
# Soft fingers: each cone's base is a curved ellipse that the inner polytope closes slowly (3
# contacts: gaps 1e-7 .. 9e-7 after ~1.3 s per grasp, the 3e-8 build stopped after 75 minutes).
SOFT_GAP, SOFT_TOL = 1e-6, 3e-7
GAPS = {
    # Q ~ 3e-7 with torque scale 1e-3 lies near the reference's roundoff margin (1e-14 x the
    # wrench-space radius): its brackets close to 1e-7 .. 1e-6 only.
    "011_banana_n3_linf_ts0.001_antipodal": 1e-6,
    "011_banana_n3_linf_ts1_soft": SOFT_GAP,
    "021_bleach_cleanser_n4_l1_ts1_soft": SOFT_GAP,
}
TOLS = {"011_banana_n3_linf_ts1_soft": SOFT_TOL, "021_bleach_cleanser_n4_l1_ts1_soft": SOFT_TOL}
CANDIDATES = 256
# 99% of soft banana antipodal grasps are force closure: 256 candidates held no other.
COUNTS = {"011_banana_n3_linf_ts1_soft": 2048}

# name: (object, contacts, norm, torque_scale, contact_model, torsion, sampler seed)
SETS = {
    "035_power_drill_n4_linf_ts1_antipodal": ("035_power_drill", 4, "linf", 1.0, "hard", 0.0, 181),
    "006_mustard_bottle_n2_linf_ts1_soft": (
        "006_mustard_bottle",
        2,
        "linf",
        1.0,
        "soft",
        0.01,
        182,
    ),
    "011_banana_n3_linf_ts1_soft": ("011_banana", 3, "linf", 1.0, "soft", 0.01, 183),
    "035_power_drill_n4_l1_ts1_antipodal": ("035_power_drill", 4, "l1", 1.0, "hard", 0.0, 184),
    "011_banana_n3_linf_ts0.001_antipodal": ("011_banana", 3, "linf", 1e-3, "hard", 0.0, 185),
    "035_power_drill_n4_linf_ts10_antipodal": (
        "035_power_drill",
        4,
        "linf",
        10.0,
        "hard",
        0.0,
        186,
    ),
    "021_bleach_cleanser_n4_l1_ts1_soft": (
        "021_bleach_cleanser",
        4,
        "l1",
        1.0,
        "soft",
        0.01,
        187,
    ),
}


def build(name: str) -> dict:
    obj, n, norm, lam, model, torsion, seed = SETS[name]
    mesh = load_mesh(obj)
    com = np.asarray(mesh.com, dtype=np.float64)
    count = COUNTS.get(name, CANDIDATES)
    g = sample_grasps(mesh, n, count, method="antipodal", seed=seed, mu=MU)
    fc, nonfc, skipped = [], [], 0
    for i in range(count):
        if len(fc) >= FC and len(nonfc) >= NONFC:
            break
        s = certified_solve(
            g.contacts[i],
            g.normals[i],
            com,
            mu=MU,
            norm=norm,
            torque_scale=lam,
            torsion=torsion,
            # Once the FC grasps are in, a coarse bracket tells FC (lower > 0) from not (upper = 0).
            tol=TOLS.get(name, TOL) if len(fc) < FC else 0.5,
        )
        if s.upper == 0.0 and len(nonfc) < NONFC:
            nonfc.append(i)
        elif s.upper > 0 and s.upper - s.lower <= GAPS.get(name, GAP) * s.upper and len(fc) < FC:
            fc.append((i, s.lower, s.upper))
        elif s.upper > 0 and len(fc) < FC:
            skipped += 1
    if skipped:
        print(
            f"{name}: skipped {skipped} force-closure grasps with gaps above the set's", flush=True
        )
    idx = [i for i, _, _ in fc]
    return {
        "contacts": g.contacts[idx],
        "normals": g.normals[idx],
        "q_lower": np.array([lo for _, lo, _ in fc]),
        "q_upper": np.array([up for _, _, up in fc]),
        "nonfc_contacts": g.contacts[nonfc],
        "nonfc_normals": g.normals[nonfc],
        "com": com,
        "mu": np.float64(MU),
        "torque_scale": np.float64(lam),
        "norm": np.str_(norm),
        "contact_model": np.str_(model),
        "torsion": np.float64(torsion),
    }


def main(names: list[str]) -> None:
    for name in names or list(SETS):
        t0 = time.perf_counter()
        data = build(name)
        np.savez_compressed(HERE / f"{name}.npz", **data)
        gap = np.max((data["q_upper"] - data["q_lower"]) / data["q_upper"])
        print(
            f"{name}: {len(data['q_upper'])} FC (largest gap {gap:.1e}), "
            f"{len(data['nonfc_contacts'])} non-FC, {time.perf_counter() - t0:.0f} s",
            flush=True,
        )


if __name__ == "__main__":
    main(sys.argv[1:])
