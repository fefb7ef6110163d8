"""Where the solver program's compile time goes: LLVM IR lines per solver stage and source line.

XLA's CPU compile is mostly LLVM code generation, so its cost follows the amount of distinct
code. This script compiles the program ``compile_for`` builds (4,096 power-drill grasps,
4 contacts, float64, 2 CPU devices by default) with XLA's dump on, then attributes every LLVM IR
function (a kernel) to the Python stack frame of the HLO instruction it was emitted for, and
prints the lines per stage (seeds, descent float32 / float64 steps, candidates, polish) and the
largest source lines. Kernels without a frame (tiled dot kernels, loop plumbing) are listed
under ``?``. Usage: ``python benchmarks/compile_profile.py [--size 4096] [--top 40]``.
Figures: ``benchmarks/results/compile_time_one_engine.md``.
"""

from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import subprocess
import sys
import tempfile
import time

SOLVER_FILES = ("numerics.py", "polish.py", "descent.py", "norms.py", "support.py", "per_grasp.py")
STAGES = (
    ("_seed_chunk", "seeds"),
    ("_descend_open", "descent"),
    ("candidates", "candidates"),
    ("_polish_open", "polish"),
)


def compile_program(size: int, devices: int) -> None:
    """Compile the program of ``compile_for`` (run in a child with the dump flags set)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_num_cpu_devices", devices)
    from jaxgws.geometry.mesh import load_mesh
    from jaxgws.geometry.sampling import sample_grasps
    from jaxgws.solver import compile_for

    mesh = load_mesh("035_power_drill", com="points")
    g = sample_grasps(mesh, 4, 8, method="uniform", seed=0)
    t0 = time.process_time()
    compile_for(g.contacts, g.normals, mesh.vertices.mean(axis=0), mu=0.3, size=size)
    print(f"compile_for: {time.process_time() - t0:.2f} CPU s (with the dump)")


def read_frames(hlo: list[str]):
    """The HLO dump's stack-frame tables: frame id -> (location, parent id + 1, 0 for none)."""
    tables: dict[str, dict[int, str]] = collections.defaultdict(dict)
    section = None
    for line in hlo:
        s = line.strip()
        if s in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            section = s
        elif section and re.match(r"^\d+ ", s):
            key, rest = s.split(" ", 1)
            tables[section][int(key)] = rest
        elif s:
            section = None
    files = {k: v.strip('"').split("/")[-1] for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
    locs, frames = {}, {}
    for k, v in tables["FileLocations"].items():
        f = dict(re.findall(r"(\w+)=(\d+)", v))
        locs[k] = (files[int(f["file_name_id"])], funcs[int(f["function_name_id"])], int(f["line"]))
    for k, v in tables["StackFrames"].items():
        f = dict(re.findall(r"(\w+)=(\d+)", v))
        frames[k] = (int(f["file_location_id"]), int(f["parent_frame_id"]))
    return locs, frames


def attribute(dump: str, top: int) -> None:
    """Print the IR lines of the dumped program per stage and per source line."""
    (hlo_path,) = glob.glob(f"{dump}/module_*.jit_program.cpu_after_optimizations.txt")
    prefix = hlo_path.replace(".cpu_after_optimizations.txt", "")
    hlo = open(hlo_path).read().split("\n")
    locs, frames = read_frames(hlo)
    instructions = {}
    for line in hlo:
        m = re.match(r"^\s*(?:ROOT )?%([\w.\-]+) = ", line)
        if m:
            op = re.search(r'op_name="([^"]*)"', line)
            frame = re.search(r"stack_frame_id=(\d+)", line)
            instructions[m.group(1)] = (
                op.group(1) if op else "",
                int(frame.group(1)) if frame else 0,
            )

    def chain(frame: int) -> list[tuple[str, str, int]]:
        out, seen = [], set()
        while frame > 0 and frame in frames and frame not in seen:
            seen.add(frame)
            location, parent = frames[frame]
            out.append(locs[location])
            frame = parent - 1
        return out

    sizes: collections.Counter = collections.Counter()
    for path in glob.glob(f"{prefix}*.ir-no-opt.ll"):
        name, count = None, 0
        for line in open(path):
            if line.startswith("define"):
                name, count = re.search(r"@([^(]+)\(", line).group(1), 0
            elif line.startswith("}") and name:
                sizes[name] += count
                name = None
            elif name:
                count += 1
    stages: collections.Counter = collections.Counter()
    lines: collections.Counter = collections.Counter()
    for name, count in sizes.items():
        base = re.sub(r"(_kernel|_wrapped.*|_parallel.*)$", "", name)
        if base not in instructions:
            stages["?"] += count
            lines[("?", name)] += count
            continue
        op, frame = instructions[base]
        frames_of = chain(frame)
        functions = [f for _, f, _ in frames_of]
        stage = next((s for tag, s in STAGES if any(tag in f for f in functions)), "other")
        if stage == "descent":  # lax.cond's branch 1 is the float32 loop, branch 0 float64
            stage += "/f32" if "branch_1_fun" in op else "/f64" if "branch_0_fun" in op else ""
        inner = [f"{f}:{n}" for file, f, n in frames_of if file in SOLVER_FILES]
        stages[stage] += count
        lines[(stage, " < ".join(inner[:3]))] += count
    total = sum(sizes.values())
    print(f"LLVM IR lines (before optimisation): {total}, functions: {len(sizes)}")
    for stage, count in stages.most_common():
        print(f"{count:8d} {100 * count / total:5.1f} %  {stage}")
    print()
    for (stage, where), count in lines.most_common(top):
        print(f"{count:8d}  {stage:12s} {where}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", type=int, default=4096)
    p.add_argument("--devices", type=int, default=2)
    p.add_argument("--top", type=int, default=40)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        compile_program(a.size, a.devices)
        return
    with tempfile.TemporaryDirectory() as dump:
        env = dict(os.environ, XLA_FLAGS=f"--xla_dump_to={dump} --xla_dump_hlo_as_text")
        child = [sys.executable, __file__, "--child", f"--size={a.size}", f"--devices={a.devices}"]
        subprocess.run(child, env=env, check=True)
        attribute(dump, a.top)


if __name__ == "__main__":
    main()
