"""Dataset scoring on Ray against one `jaxgws score` process, and antipodal sampling against scoring.

    python benchmarks/score_dataset.py            # 10 files x 100,000 grasps (one per bundled object)
    python benchmarks/score_dataset.py --quick    # 10 files x 2,048 grasps, blocks of 1,024

Needs the ray extra (``pip install -e '.[ray]'``). Steps, all in one run so the figures compare:

1. Sampling: ``sample_grasps(mesh, 4, N, method="antipodal")`` on the power drill, timed, then the
   exact scoring of those same grasps in this process (compilation excluded): grasps/s of each.
2. The dataset: one file of antipodal 4-contact grasps per bundled object.
3. Baseline: one ``python -m jaxgws score`` process on all of the grasps in one file (the
   single-process figure: its compute rate from --timings-json, and its wall time).
4. ``score_dataset(..., engine="ray")`` with 1 and 2 workers on a local cluster it starts: wall
   time (cluster and actor start-up included) and the steady rate (rows after the first block
   over the time from the first block to the last).
5. Sampling and scoring in one run: ``score_dataset(meshes, sample=Sampling(count, 4))`` on Ray
   with the most workers of step 4, against step 2's sampling plus step 4's scoring.

A warm-up run fills a persistent XLA cache first, so no figure includes a cold compilation.
Writes benchmarks/results/score_dataset[_quick].json.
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
sys.path.insert(0, str(ROOT))


def _env(cache: str) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    env["JAXGWS_CACHE_DIR"] = cache
    return env


def _single(path, out, chunk, cache, work) -> dict:
    """One `python -m jaxgws score` process: wall seconds and its own phase timings."""
    timings = work / "t.json"
    cmd = [sys.executable, "-m", "jaxgws", "score", str(path), "-o", str(out), "--quiet"]
    cmd += ["--chunk", str(chunk), "--timings-json", str(timings)]
    t = time.perf_counter()
    subprocess.run(cmd, check=True, env=_env(cache))
    wall = time.perf_counter() - t
    return {"wall": wall, **json.loads(timings.read_text())}


def _ray(files, out, chunk, workers, **kwargs) -> dict:
    from jaxgws.dataset import score_dataset

    times: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    s = score_dataset(
        [str(f) for f in files],
        out,
        engine="ray",
        workers=workers,
        block_size=chunk,
        progress=lambda d: times.append((time.perf_counter(), d.rows)),
        **kwargs,
    )
    wall = time.perf_counter() - t0
    steady_rows = sum(r for _, r in times[1:])
    steady_s = times[-1][0] - times[0][0] if len(times) > 1 else float("nan")
    return {
        "workers": workers,
        "wall": wall,
        "rows": s.rows,
        "first_block_s": times[0][0] - t0,
        "steady_rows_per_s": steady_rows / steady_s if steady_s > 0 else float("nan"),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10 files x 2,048 grasps")
    p.add_argument("--count", type=int, default=None, help="grasps per file")
    p.add_argument("--chunk", type=int, default=None, help="block / chunk size")
    p.add_argument("--sample-count", type=int, default=None, help="grasps of the sampling test")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = p.parse_args()
    count = args.count or (2048 if args.quick else 100_000)
    chunk = args.chunk or (1024 if args.quick else 4096)
    n_sample = args.sample_count or (4096 if args.quick else 20_000)

    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxgws.geometry.mesh import bundled_objects, load_mesh
    from jaxgws.geometry.sampling import sample_grasps
    from jaxgws.io import write_grasps
    from jaxgws.solver import compile_for, quality

    work = pathlib.Path(tempfile.mkdtemp(prefix="jaxgws_dataset_"))
    cache = str(work / "xla")
    jax.config.update("jax_compilation_cache_dir", cache)
    result: dict = {"quick": args.quick, "cpus": os.cpu_count(), "count_per_file": count}
    result["chunk"] = chunk
    try:
        # 1. Antipodal sampling against exact scoring of the same grasps.
        drill = load_mesh("035_power_drill")
        sample_grasps(drill, 4, 64, method="antipodal", seed=1)  # builds the ray caster's tree
        t = time.perf_counter()
        g = sample_grasps(drill, 4, n_sample, method="antipodal", seed=0)
        t_sample = time.perf_counter() - t
        compile_for(g.contacts, g.normals, drill.com, mu=0.3, size=chunk)
        t = time.perf_counter()
        for s in range(0, n_sample, chunk):
            np.asarray(quality(g.contacts[s : s + chunk], g.normals[s : s + chunk],
                               drill.com, mu=0.3).q)  # fmt: skip
        t_score = time.perf_counter() - t
        result["sampling"] = {
            "grasps": n_sample,
            "antipodal_grasps_per_s": n_sample / t_sample,
            "exact_scoring_grasps_per_s": n_sample / t_score,
            "ratio": t_score / t_sample,
        }
        print(json.dumps(result["sampling"], indent=1), flush=True)

        # 2. The dataset: one file per bundled object.
        files = []
        contacts, normals, coms = [], [], []
        t = time.perf_counter()
        for i, name in enumerate(bundled_objects()):
            mesh = load_mesh(name)
            g = sample_grasps(mesh, 4, count, method="antipodal", seed=i)
            path = work / f"{name}.npz"
            write_grasps(str(path), g.contacts, g.normals, mesh.com, 0.3)
            files.append(path)
            contacts.append(g.contacts)
            normals.append(g.normals)
            coms.append(np.broadcast_to(mesh.com, (count, 3)))
        result["sample_dataset_s"] = time.perf_counter() - t
        rows = count * len(files)
        everything = work / "all.npz"
        np.savez(everything, contacts=np.concatenate(contacts), normals=np.concatenate(normals),
                 com=np.concatenate(coms), mu=0.3)  # fmt: skip

        # Warm-up: fill the persistent cache for both kinds of process (2 and 1 CPU devices).
        warm = work / "warm.npz"
        np.savez(warm, contacts=contacts[0][:chunk], normals=normals[0][:chunk],
                 com=coms[0][:chunk], mu=0.3)  # fmt: skip
        _single(warm, work / "warm_out.npz", chunk, cache, work)
        from jaxgws.dataset import score_dataset

        score_dataset([str(files[0])], work / "warm_ray", engine="ray", workers=1,
                      block_size=chunk)  # fmt: skip

        # 3. One `jaxgws score` process over all the grasps.
        single = _single(everything, work / "single.npz", chunk, cache, work)
        single["rows_per_s_wall"] = rows / single["wall"]
        single["rows_per_s_compute"] = rows / single["compute"]
        result["single_process"] = single
        print("single", json.dumps(single), flush=True)

        # 4. Ray with 1 and 2 workers.
        result["ray"] = []
        for w in args.workers:
            r = _ray(files, work / f"ray{w}", chunk, w)
            r["rows_per_s_wall"] = rows / r["wall"]
            r["wall_vs_single_wall"] = r["rows_per_s_wall"] / single["rows_per_s_wall"]
            r["steady_vs_single_compute"] = r["steady_rows_per_s"] / single["rows_per_s_compute"]
            result["ray"].append(r)
            print("ray", json.dumps(r), flush=True)

        # 5. Sample and score in one run, against sampling first and then scoring.
        from jaxgws.dataset import Sampling

        w = max(args.workers)
        r = _ray(bundled_objects(), work / "sampled", chunk, w, sample=Sampling(count, 4))
        apart = result["sample_dataset_s"] + next(
            x["wall"] for x in result["ray"] if x["workers"] == w
        )
        r["rows_per_s_wall"] = rows / r["wall"]
        r["separate_wall"] = apart
        r["one_run_vs_separate"] = apart / r["wall"]
        result["sample_and_score"] = r
        print("sample+score", json.dumps(r), flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    name = "score_dataset_quick.json" if args.quick else "score_dataset.json"
    out = ROOT / "benchmarks" / "results" / name
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
