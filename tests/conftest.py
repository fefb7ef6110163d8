"""Tests run in float64: accuracy targets are stated for x64."""

import pathlib
import tempfile

import jax
import numpy as np
import pytest

jax.config.update("jax_enable_x64", True)

DATA = pathlib.Path(__file__).parent / "data"


def load_certified(name: str) -> dict:
    """One certified set from tests/data (see tests/data/README.md)."""
    with np.load(DATA / f"{name}.npz") as d:
        return {k: d[k] for k in d.files}


@pytest.fixture(scope="session")
def certified_sets() -> dict[str, dict]:
    return {p.stem: load_certified(p.stem) for p in sorted(DATA.glob("*.npz"))}


# Compiled solver programs are shared between test files and xdist workers of one run.
jax.config.update(
    "jax_compilation_cache_dir", str(pathlib.Path(tempfile.gettempdir()) / "jaxgws-jit")
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
