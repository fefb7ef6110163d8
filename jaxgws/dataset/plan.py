"""A dataset run's plan: its options and records, the blocks of the input files, the result folder.

A block is ``block_size`` rows of one file, named by the file and its first row, so that a resumed
run finds the parts it can keep; the folder's manifest (``_jaxgws.json``) records the inputs and
options of the run that wrote it.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np

from jaxgws.io import (
    GRASP_SUFFIXES,
    GraspFileError,
)

ENGINES = ("local", "ray")
MANIFEST = "_jaxgws.json"
DONE = "_SUCCESS"
DEFAULT_BLOCK = 4096  # as `jaxgws score --chunk`: the same batches, the same compiled programs


class DatasetError(GraspFileError):
    """Input files that could not be scored (the others' results are written)."""


class Block(NamedTuple):
    """Rows ``start:stop`` of input file number ``file``; ``part`` names its result file."""

    file: int
    start: int
    stop: int
    part: str


class BlockDone(NamedTuple):
    """A finished block, as reported to ``progress``.

    Attributes:
      part: the block's part file name; rows, force_closure: its grasps, how many are FC.
      seconds: read + score + write time in the worker; pid: the worker process.
      error: empty, or why the block's file could not be read.
    """

    part: str
    rows: int
    force_closure: int
    seconds: float
    pid: int
    error: str


class DatasetSummary(NamedTuple):
    """What :func:`score_dataset` did.

    Attributes:
      output: the result folder; files: input files scored; rows: result rows in it.
      force_closure: rows that are force closure; computed, reused: blocks scored by this run and
        kept from an earlier one; seconds: wall time of the run (start-up included); engine.
    """

    output: str
    files: tuple[str, ...]
    rows: int
    force_closure: int
    computed: int
    reused: int
    seconds: float
    engine: str


SAMPLERS = ("antipodal", "uniform")


@dataclass(frozen=True)
class Sampling:
    """Grasps sampled on each input mesh in the run itself, instead of read from grasp files.

    Attributes:
      count: grasps per mesh; contacts: contacts per grasp; method: ``"antipodal"`` or
        ``"uniform"`` (:func:`jaxgws.geometry.sampling.sample_grasps`); seed: the run's seed.
    """

    count: int
    contacts: int = 4
    method: str = "antipodal"
    seed: int = 0

    def check(self) -> Sampling:
        """``ValueError`` naming the field out of range; else ``self`` with plain ints."""
        for name, low in (("count", 1), ("contacts", 2), ("seed", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < low:
                raise ValueError(f"sample.{name} must be an integer >= {low}, got {value!r}")
        if self.method not in SAMPLERS:
            raise ValueError(f"sample.method must be one of {list(SAMPLERS)}, got {self.method!r}")
        return Sampling(int(self.count), int(self.contacts), self.method, int(self.seed))

    def block_rng(self, name: str, start: int) -> np.random.Generator:
        """The random stream of the block of mesh ``name`` that starts at row ``start``."""
        return np.random.default_rng([self.seed, zlib.crc32(name.encode()), start])


@dataclass(frozen=True)
class ScoreOptions:
    """What every block is scored with (sent to each worker)."""

    norm: str = "linf"
    torque_scale: float = 1.0
    mu: float | None = None  # None: the file's mu, else 0.3
    com: tuple[float, float, float] | None = None  # None: the file's (or mesh's) com
    float32: bool = False
    cache_dir: str = ""  # persistent XLA compilation cache for the workers ("" for none)
    contact_model: str = "hard"
    torsion: float = 0.0
    sampling: Sampling | None = None  # None: the inputs are grasp files

    def manifest(self) -> dict[str, Any]:
        return {
            "norm": self.norm,
            "torque_scale": self.torque_scale,
            "mu": self.mu,
            "com": list(self.com) if self.com is not None else None,
            "float32": self.float32,
            "contact_model": self.contact_model,
            "torsion": self.torsion,
            "sample": None if self.sampling is None else asdict(self.sampling),
        }


# --------------------------------------------------------------------------- inputs and plan


MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


def expand_inputs(
    inputs: str | os.PathLike | Sequence[str | os.PathLike],
    suffixes: tuple[str, ...] = GRASP_SUFFIXES,
    names: Sequence[str] = (),
) -> list[str]:
    """Input files named by paths, directories (their files with ``suffixes``, sorted) and glob
    patterns; an item in ``names`` (the bundled meshes, say) is kept as it is.

    Order is kept and repeats are dropped; raises ``ValueError`` for a name that matches nothing.
    """
    items = [inputs] if isinstance(inputs, (str, os.PathLike)) else list(inputs)
    if not items:
        raise ValueError("inputs: no input files given")
    files: list[str] = []
    for item in map(os.fspath, items):
        if item in names and not os.path.exists(item):
            found = [item]
        elif os.path.isdir(item):
            found = sorted(
                os.path.join(item, f)
                for f in os.listdir(item)
                if os.path.splitext(f)[1].lower() in suffixes
                and os.path.isfile(os.path.join(item, f))
            )
            if not found:
                raise ValueError(f"inputs: {item} holds no {'/'.join(suffixes)} files")
        elif os.path.exists(item):
            found = [item]
        elif glob.has_magic(item):
            found = sorted(glob.glob(item))
            if not found:
                raise ValueError(f"inputs: the pattern {item!r} matches no file")
        else:
            also = " (nor a bundled object id)" if names else ""
            raise ValueError(f"inputs: {item}: no such file or directory{also}")
        files += [f for f in found if f not in files]
    return files


def _file_key(path: str) -> str:
    """A part-name prefix unique to one input path: its stem and a hash of the absolute path."""
    stem = "".join(c if c.isalnum() or c in "-_" else "_" for c in os.path.basename(path))
    digest = hashlib.sha1(os.path.abspath(path).encode()).hexdigest()[:10]
    return f"{stem[:40]}-{digest}"


def plan_blocks(rows: Sequence[int], paths: Sequence[str], block_size: int) -> list[Block]:
    """The blocks of every file, in file order: ``block_size`` rows each, the last one shorter."""
    return [
        Block(i, s, min(s + block_size, k), f"part-{_file_key(p)}-{s:010d}.parquet")
        for i, (k, p) in enumerate(zip(rows, paths, strict=True))
        for s in range(0, k, block_size)
    ]


def file_record(path: str) -> dict[str, Any]:
    """What identifies an input between runs: its path, size and time (a bundled mesh: its id)."""
    if not os.path.exists(path):
        return {"path": path, "abspath": path, "bytes": 0, "mtime_ns": 0}
    st = os.stat(path)
    return {"path": path, "abspath": os.path.abspath(path), "bytes": st.st_size,
            "mtime_ns": st.st_mtime_ns}  # fmt: skip


def worker_path(path: str) -> str:
    """The path a worker opens (absolute: Ray workers run elsewhere); a bundled id as it is."""
    return os.path.abspath(path) if os.path.exists(path) else path


def _resumable_parts(output: str, manifest: dict[str, Any], resume: bool, blocks) -> set[str]:
    """Check the earlier run in ``output``; drop its parts of changed files; the parts kept."""
    path = os.path.join(output, MANIFEST)
    if not os.path.exists(path):
        raise ValueError(f"output: {output} exists and is not a jaxgws result folder")
    if not resume:
        raise ValueError(
            f"output: {output} holds an earlier run: pass resume=True (--resume) to continue "
            "it, or delete it to start again"
        )
    with open(path) as fh:
        old = json.load(fh)
    diff = [k for k in manifest["options"] if old["options"].get(k) != manifest["options"][k]]
    diff += ["block_size"] if old["block_size"] != manifest["block_size"] else []
    if diff:
        raise ValueError(
            f"output: {output} was made with other options ({', '.join(diff)}); delete it or "
            "rerun with the same ones"
        )
    same = {(f["abspath"], f["bytes"], f["mtime_ns"]) for f in old["files"]}
    unchanged = {
        i
        for i, f in enumerate(manifest["files"])
        if (f["abspath"], f["bytes"], f["mtime_ns"]) in same
    }
    keep = {b.part for b in blocks if b.file in unchanged}
    for name in os.listdir(output):  # parts of changed or dropped files
        if name.startswith("part-") and name not in keep:
            os.remove(os.path.join(output, name))
    if os.path.exists(os.path.join(output, DONE)):
        os.remove(os.path.join(output, DONE))
    return keep & set(os.listdir(output))


def prepare_output(
    output: str, manifest: dict[str, Any], resume: bool, blocks: list[Block]
) -> set[str]:
    """Create the result folder, or check the one being resumed; the parts that can be kept."""
    if os.path.exists(output) and not os.path.isdir(output):
        raise ValueError(f"output: {output} is a file; the result is a folder of Parquet files")
    if os.path.isdir(output) and os.listdir(output):
        kept = _resumable_parts(output, manifest, resume, blocks)
    else:
        os.makedirs(output, exist_ok=True)
        kept = set()
    path = os.path.join(output, MANIFEST)
    with open(path + ".tmp", "w") as fh:
        json.dump(manifest, fh, indent=1)
    os.replace(path + ".tmp", path)
    return kept
