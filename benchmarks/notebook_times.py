"""Wall time of every cell of the notebooks at their default size (nbclient), as JSON.

    python benchmarks/notebook_times.py [NAME ...] [-o benchmarks/results/notebooks.json]

The kernel imports jaxgws from this checkout; JAXGWS_NB_SMALL is unset (the default size).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import nbformat
from nbclient import NotebookClient

ROOT = pathlib.Path(__file__).resolve().parents[1]


class _TimedClient(NotebookClient):
    """Records ``(cell index, seconds)`` of each executed cell."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.times: list[tuple[int, float]] = []

    async def async_execute_cell(self, cell, cell_index, *args, **kwargs):
        start = time.perf_counter()
        out = await super().async_execute_cell(cell, cell_index, *args, **kwargs)
        self.times.append((cell_index, round(time.perf_counter() - start, 1)))
        return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="notebook stems (default: all)")
    p.add_argument("-o", "--output", default=None, help="JSON file to write")
    args = p.parse_args()
    os.environ.pop("JAXGWS_NB_SMALL", None)
    os.environ["MPLBACKEND"] = "Agg"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])
    )
    paths = sorted((ROOT / "notebooks").glob("*.ipynb"))
    if args.names:
        paths = [q for q in paths if q.stem in args.names]
    results = {}
    for path in paths:
        nb = nbformat.read(path, as_version=4)
        client = _TimedClient(
            nb,
            timeout=3600,
            kernel_name="python3",
            resources={"metadata": {"path": str(path.parent)}},
        )
        start = time.perf_counter()
        client.execute()
        total = round(time.perf_counter() - start, 1)
        slowest = max(client.times, key=lambda t: t[1])
        results[path.stem] = {"total_s": total, "cells_s": client.times}
        print(f"{path.stem}: {total} s (slowest cell {slowest[0]}: {slowest[1]} s)", flush=True)
    if args.output:
        pathlib.Path(args.output).write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
