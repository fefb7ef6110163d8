"""Data-parallel batches: padding, one-device equivalence, and two CPU devices in a subprocess."""

import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgws.grasp import make_grasp
from jaxgws.solver.sharding import pad_rows, padded_size, shard_batch, sharded
from jaxgws.solver.support import support_value

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _support_fn(contacts, normals, mu):
    """Per-grasp support value in a fixed direction plus a per-grasp sum: two outputs."""
    g = make_grasp(contacts, normals, jnp.zeros(3), mu=mu)
    u = jnp.arange(1.0, 7.0) / jnp.sqrt(91.0)
    h = jax.vmap(lambda one: support_value(u, one))(g)
    return {"h": h, "s": jnp.sum(contacts, axis=(1, 2))}


def _batch(k, n=3, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(k, n, 3)), rng.normal(size=(k, n, 3)), rng.uniform(0.2, 0.8, k)


def test_padding_helpers():
    assert [padded_size(s, 4) for s in (1, 4, 5, 8, 0)] == [4, 4, 8, 8, 4]
    x = np.arange(6).reshape(3, 2)
    np.testing.assert_array_equal(pad_rows(x, 5), [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
    assert pad_rows(x, 3) is x
    with pytest.raises(ValueError):
        pad_rows(x, 2)


def test_matches_plain_jit_and_trims_padding():
    c, n, mu = _batch(7)
    expected = jax.jit(_support_fn)(c, n, mu)
    fn = sharded(_support_fn)
    got = fn(c, n, mu, size=16)
    assert got["h"].shape == (7,) and isinstance(got["h"], np.ndarray)
    np.testing.assert_array_equal(got["h"], np.asarray(expected["h"]))
    np.testing.assert_array_equal(
        shard_batch(_support_fn, c, n, mu)["s"], np.asarray(expected["s"])
    )
    # A shorter chunk padded to the same size reuses the executable.
    fn(c[:3], n[:3], mu[:3], size=16)
    assert len(fn._compiled) == 1


def test_rejects_mismatched_or_empty_batches():
    c, n, mu = _batch(4)
    with pytest.raises(ValueError, match="leading batch axis"):
        shard_batch(_support_fn, c, n[:3], mu)
    with pytest.raises(ValueError, match="empty"):
        shard_batch(_support_fn, c[:0], n[:0], mu[:0])


_TWO_DEVICES = textwrap.dedent(
    """
    import re
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    assert len(jax.devices()) == 2, jax.devices()
    from jaxgws.geometry.mesh import load_mesh
    from jaxgws.solver import SolverOptions, compile_for, quality
    from jaxgws.solver.norms import HARD, LINF
    from jaxgws.solver.program import _engine
    from jaxgws.geometry.sampling import sample_grasps
    from jaxgws.solver.sharding import _shard_map, sharded
    from jaxgws.solver.xla_options import cpu_options
    from test_sharding import _batch, _support_fn

    # Closed-form kernel: bit for bit the same on two devices as on one.
    c, n, mu = _batch(9)
    two = sharded(_support_fn)
    one = sharded(_support_fn, devices=jax.devices()[:1])
    assert two.n_devices == 2 and one.n_devices == 1
    a, b = two(c, n, mu), one(c, n, mu)
    assert all(np.array_equal(a[k], b[k]) for k in a)

    # A function that may call LAPACK runs its slices one after another on a CPU mesh: jaxlib's
    # batched CPU LAPACK kernels deadlock two concurrent device programs on a 2-core pool.
    assert sharded(_support_fn).serial and not sharded(_support_fn, serial=False).serial

    # quality splits its own batch over both devices and runs them concurrently (the solver makes
    # no LAPACK call). Each device runs the program one device runs on a batch of its half's size,
    # under shard_map, in chunks of the same size: the same results as one device on the halves
    # or on the whole batch.
    m = load_mesh("035_power_drill", com="points")
    g = sample_grasps(m, 4, 32, seed=0)
    c, n = g.contacts[:16], g.normals[:16]
    com = np.asarray(m.vertices).mean(0)
    engine = _engine(LINF, HARD, SolverOptions(), tuple(jax.devices()))
    assert engine.sharding.mesh.devices.size == 2
    # compile_for compiles ahead of time what later calls of that size run: 24 grasps run 16 rows
    # per device, and so do 16 (padded: 8 rows and 8 padding per device). Nothing is left.
    compile_for(c[:1], n[:1], com, mu=0.3, size=24)
    compiled = set(engine.executables)
    assert len(compiled) == 1, compiled
    both = quality(c, n, com, mu=0.3)
    quality(g.contacts[:24], g.normals[:24], com, mu=0.3)
    assert set(engine.executables) == compiled
    first = jax.devices()[:1]
    whole = quality(c, n, com, mu=0.3, devices=first)  # the halves run its program, padded
    halves = [quality(c[s], n[s], com, mu=0.3, devices=first) for s in (slice(0, 8), slice(8, 16))]
    for one in (halves, [whole]):
        np.testing.assert_allclose(both.q, np.concatenate([h.q for h in one]), rtol=1e-12, atol=0)
        assert np.array_equal(both.force_closure, np.concatenate([h.force_closure for h in one]))
        u = np.concatenate([h.direction for h in one])  # unique for force-closure grasps only
        np.testing.assert_allclose(both.direction[both.q > 0], u[both.q > 0], atol=1e-6)
    assert 2 <= np.count_nonzero(both.q > 0) <= 14, both.q  # both stages ran, on mixed blocks

    def exact(c, n):
        r = quality(c, n, com, mu=0.3)
        return r.q, r.direction

    two = sharded(exact)
    collective = r"all-gather|all-reduce|collective-permute|all-to-all"
    # Under a caller's shard_map the solver keeps to each device's rows: no collective, and
    # each device's rows give one device's Q.
    spec = jax.ShapeDtypeStruct(c.shape, c.dtype, sharding=two.sharding)
    mapped = jax.jit(_shard_map(exact, two.mesh), compiler_options=cpu_options())
    mapped = mapped.lower(spec, spec).compile()  # compiled once, inspected and run
    hlo = mapped.as_text()
    assert not re.search(collective, hlo)
    assert "lapack" not in hlo.lower()  # what makes the concurrent CPU runs above safe
    placed = [jax.device_put(x, two.sharding) for x in (c, n)]  # 16 rows: no padding
    np.testing.assert_allclose(np.asarray(mapped(*placed)[0]), both.q, rtol=1e-12, atol=0)

    # Traced: under the caller's jit the same program runs under shard_map over the devices, so
    # batch-sharded inputs stay data parallel with no collective, and each device's rows give one
    # device's Q.
    traced = jax.jit(lambda c, n: quality(c, n, com, mu=0.3).q, compiler_options=cpu_options())
    program = traced.lower(*placed).compile()  # compiled once, inspected and run
    assert not re.search(collective, program.as_text())
    q = program(*placed)
    assert q.sharding.spec == two.sharding.spec, q.sharding
    np.testing.assert_allclose(np.asarray(q), both.q, rtol=1e-12, atol=0)
    print("OK")
    """
)


def test_two_cpu_devices_give_identical_results():
    env = dict(os.environ)
    env["XLA_FLAGS"] = env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env["JAX_PLATFORMS"] = "cpu"
    # The persistent compile cache of the test session (tests/conftest.py): a rerun compiles nothing.
    if jax.config.jax_compilation_cache_dir:
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "1"
    paths = [str(ROOT), str(ROOT / "tests"), env.get("PYTHONPATH")]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, paths))
    run = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.startswith("OK")


def test_importing_jaxgws_leaves_the_device_count_free():
    # Users (and `jaxgws score`) set jax_num_cpu_devices after importing the package; that only
    # works while no module has created an array at import time.
    code = (
        "import jax, pkgutil, importlib, jaxgws\n"
        "for m in pkgutil.iter_modules(jaxgws.__path__):  # not __main__: it runs the CLI\n"
        "    if m.name != '__main__':\n"
        "        importlib.import_module('jaxgws.' + m.name)\n"
        "jax.config.update('jax_num_cpu_devices', 2)\n"
        "assert len(jax.devices()) == 2\n"
    )
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-2000:]
