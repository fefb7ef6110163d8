"""Throughput of ``jaxgws.torch`` against the JAX API on the same batch of grasps.

Protocol: the power drill's certified force-closure grasps (``tests/data``, 4 contacts, mu = 0.3,
L-inf) repeated to ``--batch`` grasps, float64, CPU. Two rows, each a ratio of throughputs
(torch / JAX, target >= 0.9):

- Q only: ``jaxgws.torch.ferrari_canny`` on tensors under ``torch.no_grad()`` against
  ``jaxgws.ferrari_canny`` on NumPy arrays (the staged solver both).
- Q and its gradient with respect to contacts, normals and com: ``ferrari_canny`` then
  ``q.sum().backward()`` against ``jax.value_and_grad`` of the same sum, eager (what a JAX user
  writes first) and under ``jax.jit`` with the solver's CPU options
  (``jaxgws.xla_options.cpu_options()``), the fastest JAX form.

Each call is compiled first (its first call, timed apart), then the calls alternate in one process,
``--repeats`` rounds, and the median of each is reported.

Usage: ``python benchmarks/torch_interop.py`` (~5 min on a loaded 2-core machine, most of it
compiling), ``--batch 64 --repeats 3`` for a smoke run.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib
import platform
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import torch  # noqa: E402

import jaxgws  # noqa: E402
import jaxgws.torch as gt  # noqa: E402
from jaxgws.solver.xla_options import cpu_options  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "torch_interop.md"
MU = 0.3


def machine() -> dict:
    cpu = platform.processor() or "?"
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpus": os.cpu_count(),
        "cpu": cpu,
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "jax": f"{jax.__version__} ({jax.default_backend()})",
        "torch": torch.__version__,
        "python": platform.python_version(),
    }


def grasps(batch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with np.load(ROOT / "tests" / "data" / "035_power_drill_n4_linf_ts1.npz") as d:
        index = np.arange(batch) % len(d["contacts"])
        return d["contacts"][index], d["normals"][index], np.tile(d["com"], (batch, 1))


def calls(c: np.ndarray, n: np.ndarray, com: np.ndarray) -> dict:
    """The timed calls, each returning something to wait on."""

    def jax_q():
        return jax.block_until_ready(jaxgws.ferrari_canny(c, n, com, mu=MU))

    def torch_q():
        with torch.no_grad():
            return gt.ferrari_canny(
                torch.from_numpy(c), torch.from_numpy(n), torch.from_numpy(com), mu=MU
            )

    def total(c, n, com):
        return jaxgws.ferrari_canny(c, n, com, mu=MU).sum()

    grad = jax.value_and_grad(total, argnums=(0, 1, 2))
    grad_jit = jax.jit(grad, compiler_options=cpu_options())
    arrays = tuple(jax.numpy.asarray(x) for x in (c, n, com))

    def torch_grad():
        tensors = [torch.tensor(x, requires_grad=True) for x in (c, n, com)]
        gt.ferrari_canny(*tensors, mu=MU).sum().backward()
        return [t.grad for t in tensors]

    return {
        "jax_q": jax_q,
        "torch_q": torch_q,
        "jax_grad_eager": lambda: jax.block_until_ready(grad(*arrays)),
        "jax_grad_jit": lambda: jax.block_until_ready(grad_jit(*arrays)),
        "torch_grad": torch_grad,
    }


def run(batch: int, repeats: int) -> tuple[dict, dict]:
    fns = calls(*grasps(batch))
    first = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        fn()
        first[name] = time.perf_counter() - t0
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return first, {name: float(np.median(t)) for name, t in times.items()}


def report(batch: int, repeats: int, first: dict, median: dict, start: dict, end: dict) -> str:
    rate = {k: batch / v for k, v in median.items()}
    rows = [
        ("Q only", "torch_q", "jax_q", "`jaxgws.ferrari_canny`"),
        ("Q + gradient", "torch_grad", "jax_grad_jit", "`jax.jit(jax.value_and_grad(...))`"),
        ("Q + gradient", "torch_grad", "jax_grad_eager", "`jax.value_and_grad(...)`, eager"),
    ]
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    lines = [
        "# PyTorch interface: throughput against the JAX API (`benchmarks/torch_interop.py`)",
        "",
        f"Run: `python benchmarks/torch_interop.py --batch {batch} --repeats {repeats}` on {stamp}.",
        f"Machine: {start['cpus']} CPUs, {start['cpu']}; JAX {start['jax']}, torch {start['torch']}, "
        f"Python {start['python']}; load average at start {start['load']}, at end {end['load']} "
        "(shared, loaded machine: absolute timings are pessimistic, the calls alternate so the "
        "ratios are fairer).",
        "",
        f"Batch: {batch} power-drill force-closure grasps (4 contacts, mu = {MU}, L-inf), float64, "
        f"CPU; median of {repeats} alternating rounds after a first (compiling) call. "
        "Target: torch / JAX >= 0.9.",
        "",
        "| call | torch (grasps/s) | JAX call | JAX (grasps/s) | torch / JAX |",
        "|---|---|---|---|---|",
    ]
    for label, t, j, jax_name in rows:
        lines.append(
            f"| {label} | {rate[t]:,.0f} | {jax_name} | {rate[j]:,.0f} | {rate[t] / rate[j]:.2f} |"
        )
    lines += [
        "",
        "First calls (compile + run, s): " + ", ".join(f"{k} {v:.1f}" for k, v in first.items()),
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", type=pathlib.Path, default=OUT)
    args = p.parse_args(argv)
    start = machine()
    first, median = run(args.batch, args.repeats)
    text = report(args.batch, args.repeats, first, median, start, machine())
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
