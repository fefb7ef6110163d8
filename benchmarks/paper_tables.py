"""Reproduce the seed paper's Section 4 (Tables 2-4) and compare every method with the exact Q.

Protocol (the paper's Section 4.2): mu = 0.3, lam = 1, L-inf; 3-contact grasps on the YCB banana,
4 on the power drill, 5 on the bleach cleanser; random force-closure grasps with contacts drawn
from the object's surface; "the centroid of the point cloud was regarded as the center of mass".
Here: contacts uniform on the mesh surface (trimesh, area-weighted), inward normals = minus the face
normals, the centre of mass = the centroid of a dense uniform surface point cloud (20,000 points)
of the same mesh, and a grasp is kept when the exact Q (``jaxgws.ferrari_canny``) is > 0.

Rows: Proposed (CBF, ``jaxgws.cbf.q_distance``), Qhull-m for m in 5, 8, 9, 10, 13, 15, 17
(``jaxgws.paper.qhull.qhull_q``; a row whose estimated run time exceeds ``--budget`` seconds is
skipped and marked so), Exact. Columns: Q min/max, time per grasp (mean, SD; each grasp solved
alone after a warm-up call, so JAX compile time is excluded and reported separately), and against
the exact Q: Spearman rank correlation, median relative error, and whether the method's best grasp
is the exact best (with the exact rank of the method's best grasp). The paper's own Table 2-4
figures are printed beside.

Usage: ``python benchmarks/paper_tables.py --grasps 100`` (``--grasps 20`` for a small run).
"""

from __future__ import annotations

import argparse
import pathlib
import platform
import sys
import time

import jax
import numpy as np
import scipy.stats
import trimesh

jax.config.update("jax_enable_x64", True)

from jaxgws import ferrari_canny  # noqa: E402
from jaxgws.paper import cbf, qhull  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
YCB = ROOT / "jaxgws" / "data" / "ycb"
OUT = ROOT / "benchmarks" / "results" / "paper_tables.md"
MU = 0.3
QHULL_M = (5, 8, 9, 10, 13, 15, 17)
OBJECTS = (
    ("011_banana", "banana", 3, "Table 2"),
    ("035_power_drill", "power drill", 4, "Table 3"),
    ("021_bleach_cleanser", "bleach cleanser", 5, "Table 4"),
)

# The paper's Tables 2-4 (Q min, Q max, time mean (s), time SD (s)); MATLAB r2019b, i5-5200U.
PAPER = {
    "011_banana": {
        "Proposed (CBF)": (1.18e-7, 1.16e-3, 1.1091, 0.6660),
        "Qhull-5": (4.21e-2, 8.93e-2, 6.5833, 0.6923),
        "Qhull-8": (5.00e-7, 1.01e-2, 8.4916, 1.4610),
        "Qhull-9": (4.85e-7, 7.40e-5, 10.9036, 1.1889),
        "Qhull-10": (9.54e-5, 2.75e-3, 15.9925, 3.0494),
        "Qhull-13": (2.50e-2, 3.90e-2, 20.4811, 4.0401),
        "Qhull-15": (5.35e-7, 2.72e-5, 25.1361, 5.1627),
        "Qhull-17": (1.95e-2, 3.26e-2, 22.3091, 4.8169),
    },
    "035_power_drill": {
        "Proposed (CBF)": (1.41e-7, 1.26e-3, 1.2441, 0.8372),
        "Qhull-5": (2.19e-2, 1.40e-1, 10.8608, 3.0631),
        "Qhull-8": (5.01e-7, 2.30e-2, 16.8790, 2.3686),
        "Qhull-9": (5.33e-7, 2.82e-4, 17.8227, 3.3504),
        "Qhull-10": (7.38e-7, 1.58e-2, 28.6167, 4.5378),
        "Qhull-13": (1.31e-2, 7.58e-2, 19.6621, 5.2444),
        "Qhull-15": (1.31e-2, 7.58e-2, 43.3528, 13.3126),
        "Qhull-17": (1.04e-2, 5.62e-2, 24.7275, 5.7986),
    },
    "021_bleach_cleanser": {
        "Proposed (CBF)": (1.27e-7, 1.30e-3, 1.5835, 1.1145),
        "Qhull-5": (1.16e-1, 2.09e-1, 8.5327, 2.3327),
        "Qhull-8": (5.00e-7, 1.19e-2, 20.7646, 5.0158),
        "Qhull-9": (4.83e-7, 6.62e-4, 37.7040, 10.8483),
        "Qhull-10": (7.22e-7, 3.50e-3, 55.4412, 20.7376),
        "Qhull-13": (4.45e-2, 8.72e-2, 26.3182, 9.1274),
        "Qhull-15": (5.23e-7, 1.91e-4, 464.3587, 484.6158),
        "Qhull-17": (3.66e-2, 8.12e-2, 53.8731, 24.1987),
    },
}


NOTES = """## Notes

- CBF is the paper's formulation as written (`jaxgws.cbf`, module docstring). Its d1t and d2f are 0
  to rounding on every force-closure grasp (internal forces and torques cancel with every normal
  component at its floor eps), so Q = sqrt(2 min(d1f, d2t)) in effect.
- d1f and d2t are solved here to convergence (projected Newton, 32 starts; checked against an
  independent SciPy L-BFGS-B implementation in `tests/test_cbf.py`). The vectors u_i of Eqs.
  (20)/(28) are not unit vectors, and with 4-5 contacts the 3 x n matrix of Eq. (36)/(39) has a
  positive null vector for some theta_1, so the minimum is 0 to rounding: CBF Q values of 1e-17 ..
  1e-13 are rounding noise, and the Spearman values of the CBF rows rank that noise. The paper's
  smallest values (Q ~ 1.2e-7, i.e. d ~ 7e-15) are consistent with a solver (fmincon, default
  settings) stopping earlier; this is an interpretation, not something the paper states.
- Qhull-m inscribes an m-sided pyramid in each cone, so it underestimates Q (0 when the pyramid
  grasp is not force closure); the L-inf hull has (m + 1)^n points, which is why rows are skipped
  by the time budget (the estimate extrapolates the previous row's time by the point ratio to the
  power 1.5, or times one grasp). The paper's own Qhull-15 on 5 contacts took 464 s per grasp.
- The exact Q is `jaxgws.ferrari_canny` (L-inf, lam = 1); the certified reference
  (`jaxgws.reference.certified_q`) was not run here.
- Centre of mass: the paper's 'centroid of the point cloud' (here a uniform surface cloud of the
  mesh), not the centroid of the contact points.
"""


def sample_force_closure(mesh, n, count, rng, com):
    """``count`` grasps with ``n`` contacts uniform on the surface and exact Q > 0."""
    contacts, normals, qs, drawn = [], [], [], 0
    while len(qs) < count:
        k = 256
        pts, faces = trimesh.sample.sample_surface(mesh, k * n, seed=int(rng.integers(2**31)))
        c = np.asarray(pts).reshape(k, n, 3)
        nrm = -np.asarray(mesh.face_normals)[faces].reshape(k, n, 3)
        q = np.asarray(ferrari_canny(c, nrm, com, mu=MU))
        drawn += k
        keep = np.nonzero(q > 0)[0]
        contacts += list(c[keep])
        normals += list(nrm[keep])
        qs += list(q[keep])
    return np.array(contacts[:count]), np.array(normals[:count]), np.array(qs[:count]), drawn


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def time_each(fn, contacts, normals):
    """Values and wall times of ``fn`` on one grasp at a time (after one warm-up call)."""
    t0 = time.perf_counter()
    np.asarray(fn(contacts[0], normals[0]))
    warm = time.perf_counter() - t0
    vals, times = [], []
    for c, n in zip(contacts, normals, strict=True):
        t0 = time.perf_counter()
        vals.append(float(np.asarray(fn(c, n))))
        times.append(time.perf_counter() - t0)
    return np.array(vals), np.array(times), warm


def compare(q, exact):
    rho = scipy.stats.spearmanr(q, exact).statistic if np.ptp(q) > 0 else float("nan")
    rel = float(np.median(np.abs(q - exact) / exact))
    best = int(np.argmax(q))
    exact_rank = int(np.sum(exact > exact[best])) + 1
    return rho, rel, best == int(np.argmax(exact)), exact_rank


def fmt(x, digits=2):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.{digits}e}"


def run_object(obj, name, n, table, args, rng, lines):
    mesh = trimesh.load(YCB / f"{obj}.ply", force="mesh")
    cloud, _ = trimesh.sample.sample_surface(mesh, 20000, seed=int(rng.integers(2**31)))
    com = np.asarray(cloud).mean(axis=0)
    t_start = time.perf_counter()
    contacts, normals, exact_batch, drawn = sample_force_closure(mesh, n, args.grasps, rng, com)
    log(f"  sampled {args.grasps} of {drawn} in {time.perf_counter() - t_start:.1f} s")
    rows = []

    def exact_fn(c, nv):
        return ferrari_canny(c, nv, com, mu=MU)

    exact, t_exact, warm_exact = time_each(exact_fn, contacts, normals)
    log(f"  exact: {t_exact.sum():.1f} s + warm-up {warm_exact:.1f} s")

    def cbf_fn(c, nv):
        return cbf.q_distance(c, nv, com, mu=MU).q

    q_cbf, t_cbf, warm_cbf = time_each(cbf_fn, contacts, normals)
    np.asarray(cbf.q_distance(contacts, normals, com, mu=MU).q)  # compile for this batch size
    t0 = time.perf_counter()
    batched = cbf.q_distance(contacts, normals, com, mu=MU)
    np.asarray(batched.q)
    t_cbf_batch = time.perf_counter() - t0
    log(f"  cbf: {t_cbf.sum():.1f} s + warm-up {warm_cbf:.1f} s, batched {t_cbf_batch:.1f} s")
    rows.append(("Proposed (CBF)", q_cbf, t_cbf, None))
    per_grasp, points = None, None
    for m in QHULL_M:
        # Estimate from the previous row (hull time grows faster than the (m + 1)^n points; the
        # 1.5 power is a conservative guess) before paying for a single hull of this size.
        new_points = (m + 1) ** n
        if per_grasp is not None:
            est = per_grasp * (new_points / points) ** 1.5 * args.grasps
            if est > args.budget:
                note = f"skipped: estimated {est:.0f} s > budget {args.budget:.0f} s"
                rows.append((f"Qhull-{m}", None, None, note))
                continue
        t0 = time.perf_counter()
        qhull.qhull_q(contacts[0], normals[0], com, mu=MU, m=m)
        one = time.perf_counter() - t0
        if one * args.grasps > args.budget:
            note = f"skipped: estimated {one * args.grasps:.0f} s > budget {args.budget:.0f} s"
            rows.append((f"Qhull-{m}", None, None, note))
            per_grasp, points = one, new_points
            continue

        def qh(c, nv, m=m):
            return qhull.qhull_q(c, nv, com, mu=MU, m=m)

        vals, times, _ = time_each(qh, contacts, normals)
        per_grasp, points = float(np.mean(times)), new_points
        rows.append((f"Qhull-{m}", vals, times, None))
        log(f"  Qhull-{m}: {times.sum():.1f} s")
    rows.append(("Exact", exact, t_exact, None))

    lines.append(f"## {name} ({n} contacts): the paper's {table}\n")
    lines.append(
        f"{args.grasps} force-closure grasps out of {drawn} drawn; centre of mass "
        f"({com[0]:.4f}, {com[1]:.4f}, {com[2]:.4f}) m. Exact Q of the kept grasps: "
        f"{fmt(exact.min())} .. {fmt(exact.max())} (batched exact solve and per-grasp solve agree "
        f"to {fmt(float(np.max(np.abs(exact - exact_batch) / exact)))} relative).\n"
    )
    lines.append(
        "| method | Q min | Q max | time mean (s) | time SD (s) | Spearman vs exact "
        "| median rel. err. | best = exact best (exact rank) "
        "| paper Q min | paper Q max | paper time mean (s) | paper time SD (s) |"
    )
    lines.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for label, vals, times, note in rows:
        paper = PAPER[obj].get(label)
        ptxt = (
            f"{fmt(paper[0])} | {fmt(paper[1])} | {paper[2]:.4f} | {paper[3]:.4f}"
            if paper
            else "- | - | - | -"
        )
        if vals is None:
            lines.append(f"| {label} | {note} | | | | | | | {ptxt} |")
            continue
        rho, rel, match, rank = compare(vals, exact)
        lines.append(
            f"| {label} | {fmt(vals.min())} | {fmt(vals.max())} | {times.mean():.4f} "
            f"| {times.std(ddof=1):.4f} | {rho:+.2f} | {fmt(rel)} | "
            f"{'yes' if match else 'no'} ({rank}) | {ptxt} |"
        )
    d1 = np.asarray(batched.d1f + batched.d1t)
    d2 = np.asarray(batched.d2f + batched.d2t)
    worst_fc = float(q_cbf[np.argmin(exact)])
    lines.append("")
    lines.append(
        f"CBF details: batched over all {args.grasps} grasps {t_cbf_batch:.3f} s "
        f"({t_cbf_batch / args.grasps * 1e3:.2f} ms per grasp); first call (compile) "
        f"{warm_cbf:.1f} s; exact first call {warm_exact:.1f} s. "
        f"d1 = d1f + d1t in {fmt(d1.min())} .. {fmt(d1.max())}, d2 = d2f + d2t in "
        f"{fmt(d2.min())} .. {fmt(d2.max())}; d1t (max {fmt(float(np.max(batched.d1t)))}) and "
        f"d2f (max {fmt(float(np.max(batched.d2f)))}) are ~0 (internal forces/torques cancel). "
        f"The exact-worst grasp gets CBF Q = {fmt(worst_fc)}; the exact-best "
        f"{fmt(float(q_cbf[np.argmax(exact)]))}.\n"
    )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grasps", type=int, default=100, help="force-closure grasps per object")
    ap.add_argument("--budget", type=float, default=60.0, help="seconds allowed per Qhull row")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--objects", nargs="*", default=[o[0] for o in OBJECTS], help="YCB ids")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    lines = [
        "# The seed paper's Section 4, reproduced (generated by `benchmarks/paper_tables.py`)\n",
        f"`python benchmarks/paper_tables.py --grasps {args.grasps} --budget {args.budget:g} "
        f"--seed {args.seed}`; {platform.processor() or platform.machine()}, "
        f"jax {jax.__version__} ({jax.default_backend()}), float64; mu = {MU}, lam = 1, L-inf, "
        "cone height 1, CBF eps = 1e-3, 32 starts x 50 Newton steps; contacts uniform on the "
        "mesh surface, inward normals = minus face normals, centre of mass = centroid of a "
        "20,000-point uniform surface cloud (the paper: 'the centroid of the point cloud'), "
        "force closure = exact Q > 0. Times are per grasp, one "
        "grasp per call after a warm-up call, on a shared 2-core machine (other jobs were "
        "running: read the times as rough). The paper's columns are its Tables 2-4 "
        "(MATLAB r2019b, i5-5200U), transcribed.\n",
        "Reading guide: 'Spearman vs exact' is the rank correlation of the method's Q with the "
        "exact Ferrari-Canny Q over the same grasps; 'best = exact best' says whether the method's "
        "highest-Q grasp is the exact best, and in brackets the exact rank of the method's best "
        "grasp (1 = best).\n",
    ]
    for obj, name, n, table in OBJECTS:
        if obj not in args.objects:
            continue
        log(name)
        t0 = time.perf_counter()
        run_object(obj, name, n, table, args, rng, lines)
        print(f"{name}: {time.perf_counter() - t0:.1f} s", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    lines.append(NOTES)
    args.out.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
