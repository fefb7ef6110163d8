"""The Ray engine: the blocks as a Ray Data pipeline whose ``map_batches`` stage is an actor pool.

One actor per device (a CPU core, or a GPU when the cluster has them), each holding the compiled
solver for the whole run; Ray restarts a killed actor and retries its blocks.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from jaxgws.dataset.blocks import score_block, setup_worker_jax
from jaxgws.dataset.plan import Block, BlockDone, ScoreOptions, worker_path
from jaxgws.dataset.sources import source_for


class _BlockScorer:
    """A Ray Data actor: holds the compiled solver; scores the blocks of each batch it is given."""

    def __init__(
        self,
        paths: list[str],
        names: list[str],
        folder: str,
        options: ScoreOptions,
        devices: int | None,
        size: int,
    ):
        setup_worker_jax(options, devices)
        self.size = size
        self.paths, self.names, self.folder, self.options = paths, names, folder, options
        self.source = source_for(options)

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        done = [
            score_block(
                Block(int(f), int(s), int(e), str(p)),
                self.paths[int(f)],
                self.names[int(f)],
                self.folder,
                self.options,
                self.source,
                self.size,
            )
            for f, s, e, p in zip(
                batch["file"], batch["start"], batch["stop"], batch["part"], strict=True
            )
        ]
        return {k: np.asarray([getattr(d, k) for d in done]) for k in BlockDone._fields}


def _ray_init(address: str | None, workers: int | None) -> bool:
    """Connect to (or start) Ray; whether this call started it (and so must stop it)."""
    import logging

    import ray

    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = dict(
        include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING
    )
    if address is None and workers is not None:
        kwargs["num_cpus"] = workers
    # Workers must import this jaxgws (a checkout on PYTHONPATH too).
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    path = os.pathsep.join(filter(None, [here, os.environ.get("PYTHONPATH")]))
    if address is None:
        kwargs["runtime_env"] = {"env_vars": {"PYTHONPATH": path}}
    ray.init(address=address, **kwargs)
    return True


def run_ray(todo, paths, output, options, report, address, workers, block_size) -> None:
    import logging

    import ray

    started = _ray_init(address, workers)
    try:
        logging.getLogger("ray.data").setLevel(logging.ERROR)  # its progress lines: ours instead
        ctx = ray.data.DataContext.get_current()
        ctx.enable_progress_bars = False  # this module prints its own
        resources = ray.cluster_resources()
        gpus = int(resources.get("GPU", 0))
        per_actor = {"num_gpus": 1} if gpus else {"num_cpus": 1}
        size = workers or (gpus if gpus else max(1, int(resources.get("CPU", 1))))
        size = max(1, min(size, len(todo)))
        items = [{"file": b.file, "start": b.start, "stop": b.stop, "part": b.part} for b in todo]
        ds = ray.data.from_items(items, override_num_blocks=len(items))
        scored = ds.map_batches(
            _BlockScorer,
            fn_constructor_kwargs={
                "paths": [worker_path(p) for p in paths],
                "names": list(paths),
                "folder": os.path.abspath(output),
                "options": options,
                "devices": None if gpus else 1,
                "size": block_size,
            },
            batch_size=1,
            concurrency=size,
            # Ray Data's actor pools restart a killed actor and retry its blocks by default.
            **per_actor,
        )
        for batch in scored.iter_batches(batch_size=None, batch_format="numpy"):
            for i in range(len(batch["part"])):
                row = (batch[k][i] for k in BlockDone._fields)
                report(BlockDone(*(v.item() if isinstance(v, np.generic) else v for v in row)))
    finally:
        if started:
            ray.shutdown()
