"""Wall time of `jaxgws score` on many grasps, split into load / compile / compute / write.

    python benchmarks/score_cli.py                      # 100,000 4-contact grasps, power drill
    python benchmarks/score_cli.py --count 20000 --chunks 1024 4096 16384

Samples the grasps once (not timed), then runs `python -m jaxgws score` as a user would, once per
chunk size, and reads the phase timings the command writes with --timings-json. The peak resident
memory of each run comes from os.wait4 (the child's own getrusage), next to that of a process
that only imports jax and jaxgws: the difference is what the scoring holds, bounded by the chunk
size rather than by the number of grasps.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _child(args: list[str], log: pathlib.Path) -> tuple[float, float, int]:
    """Run a child process; (wall seconds, peak RSS MiB, exit status)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    # A cold start: no persistent compilation cache (the CLI's default one would serve the second
    # chunk size the programs the first one compiled).
    env["JAXGWS_CACHE_DIR"] = ""
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    t = time.perf_counter()
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, *args], stdout=out, stderr=subprocess.STDOUT, env=env
        )
        _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - t, usage.ru_maxrss / 1024.0, proc.returncode


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--object", default="035_power_drill")
    p.add_argument("--contacts", type=int, default=4)
    p.add_argument("--count", type=int, default=100_000)
    p.add_argument("--sampler", choices=("uniform", "antipodal"), default="uniform")
    p.add_argument("--chunks", type=int, nargs="+", default=[4096])
    p.add_argument("--method", default="exact")
    p.add_argument("--json", help="also write the rows here")
    args = p.parse_args()

    sys.path.insert(0, str(ROOT))
    import numpy as np

    from jaxgws.geometry.mesh import load_mesh
    from jaxgws.geometry.sampling import sample_grasps

    work = pathlib.Path(tempfile.mkdtemp(prefix="jaxgws_bench_"))
    mesh = load_mesh(args.object)
    t = time.perf_counter()
    g = sample_grasps(mesh, args.contacts, args.count, method=args.sampler, seed=0)
    t_sample = time.perf_counter() - t
    grasps = work / "grasps.npz"
    np.savez(grasps, contacts=g.contacts, normals=g.normals, com=mesh.com, mu=0.3)
    size_mb = grasps.stat().st_size / 2**20
    print(
        f"{args.count} {args.sampler} grasps of {args.contacts} contacts on {mesh.name} "
        f"(sampled in {t_sample:.1f} s, {size_mb:.1f} MiB file); {os.cpu_count()} CPUs"
    )

    _, base_rss, _ = _child(["-c", "import jax, jaxgws.cli"], work / "base.log")
    rows = []
    for chunk in args.chunks:
        out = work / f"out_{chunk}.npz"
        timings = work / f"t_{chunk}.json"
        cmd = ["-m", "jaxgws", "score", str(grasps), "--method", args.method, "--chunk",
               str(chunk), "-o", str(out), "--quiet", "--timings-json", str(timings)]  # fmt: skip
        wall, rss, code = _child(cmd, work / f"score_{chunk}.log")
        if code != 0:
            print((work / f"score_{chunk}.log").read_text()[-3000:], file=sys.stderr)
            print(f"(files kept in {work})", file=sys.stderr)
            return code
        t = json.loads(timings.read_text())
        with np.load(out) as d:
            fc = float(np.mean(d["force_closure"]))
        rows.append(dict(chunk=chunk, wall=wall, rss=rss, fc=fc, **t))

    head = f"{'chunk':>7} {'load':>7} {'compile':>8} {'compute':>8} {'write':>7} {'wall':>7}"
    head += f" {'grasps/s':>9} {'peak RSS':>9} {'FC':>6}"
    print(head)
    for r in rows:
        print(
            f"{r['chunk']:>7} {r['load']:>7.2f} {r['compile']:>8.2f} {r['compute']:>8.2f} "
            f"{r['write']:>7.2f} {r['wall']:>7.2f} {args.count / r['compute']:>9,.0f} "
            f"{r['rss']:>6.0f} MiB {r['fc']:>6.1%}"
        )
    print(f"(seconds; wall includes Python and JAX start-up; import-only RSS {base_rss:.0f} MiB)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"base_rss_mib": base_rss, "sample_s": t_sample, "rows": rows}, fh, indent=1)
    shutil.rmtree(work)  # kept only when a run fails, for its log
    return 0


if __name__ == "__main__":
    sys.exit(main())
