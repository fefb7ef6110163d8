"""The resumable folder of ``jaxgws score``: one checksummed ``.npz`` per finished chunk.

``OUTPUT.partial/`` holds ``manifest.json`` (the run's inputs and options) and
``chunk_NNNNNN.npz`` files; a chunk is trusted only when its checksum, which covers the run's
manifest and the chunk's position, matches, so chunks of another run or position are recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from typing import Any

import numpy as np

from jaxgws.cli.common import CliError
from jaxgws.io import atomic_write

Chunk = tuple[np.ndarray, np.ndarray]  # q (b,) float64, force_closure (b,) bool


def chunk_path(folder: str, i: int) -> str:
    return os.path.join(folder, f"chunk_{i:06d}.npz")


def run_key(manifest: dict[str, Any]) -> str:
    """A digest of the run's inputs and options: chunks of another run do not verify."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()


def _digest(key: str, i: int, q: np.ndarray, fc: np.ndarray) -> str:
    h = hashlib.sha256(f"{key}:{i}:".encode())
    h.update(np.ascontiguousarray(q, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(fc, dtype=np.uint8).tobytes())
    return h.hexdigest()


def write_chunk(folder: str, key: str, i: int, q: np.ndarray, fc: np.ndarray) -> None:
    digest = np.array(_digest(key, i, q, fc))
    atomic_write(
        chunk_path(folder, i), lambda fh: np.savez(fh, q=q, force_closure=fc, sha256=digest)
    )


def read_chunk(folder: str, size: int, key: str, i: int) -> Chunk | None:
    """A finished chunk, or None when it is missing, unreadable or fails its checksum."""
    try:
        with np.load(chunk_path(folder, i), allow_pickle=False) as d:
            q, fc, digest = d["q"], d["force_closure"], str(d["sha256"])
    except Exception:
        return None  # unreadable: recompute it
    if q.shape != (size,) or fc.shape != (size,) or q.dtype != np.float64 or fc.dtype != bool:
        return None
    return (q, fc) if digest == _digest(key, i, q, fc) else None


def drop_unstarted(folder: str) -> None:
    """Remove a partial folder that holds no chunk, so that it cannot block a corrected rerun."""
    try:
        names = os.listdir(folder)
    except OSError:
        return
    if not any(n.startswith("chunk_") for n in names):
        shutil.rmtree(folder, ignore_errors=True)


def _check_resumable(folder: str, manifest: dict[str, Any]) -> None:
    """Raise unless the folder's manifest records the same inputs and options."""
    path = os.path.join(folder, "manifest.json")
    try:
        with open(path) as fh:
            old = json.load(fh)
    except (OSError, ValueError) as err:
        raise CliError(f"{path}: cannot read the manifest of the run to resume ({err})") from err
    diff = [k for k in manifest if old.get(k) != manifest[k]]
    if diff:
        what = ", ".join(f"{k}: {old.get(k)!r} then, {manifest[k]!r} now" for k in diff)
        raise CliError(
            f"{folder} was made with other inputs or options ({what}); delete it or rerun "
            "with the same ones"
        )


def prepare_partial(folder: str, manifest: dict[str, Any], resume: bool) -> None:
    """Create the partial-output folder, or check that the one being resumed matches."""
    if not os.path.isdir(folder):
        os.makedirs(folder)
        text = json.dumps(manifest, indent=1).encode()
        atomic_write(os.path.join(folder, "manifest.json"), lambda fh: fh.write(text))
    elif not resume:
        raise CliError(
            f"{folder} holds the chunks of an earlier, unfinished run: pass --resume to "
            "continue it, or delete the folder to start again"
        )
    else:
        _check_resumable(folder, manifest)
