"""Data parallelism over the local devices for flat batches of independent grasps.

Grasps are independent, so a batch is split along its leading axis over a 1-D device mesh (axis
``"batch"``) and each device scores its slice: no communication, and every grasp's result is the
one a single device computes for that slice. The batch is padded to a multiple of the device count
by repeating its last row (a valid grasp, so padding never produces NaN or warnings) and trimmed
afterwards.

    scorer = sharded(lambda c, n: ferrari_canny(c, n, com, mu=0.3))
    q = scorer(contacts, normals)            # (B,) NumPy, from (B, n, 3) inputs
    q = shard_batch(fn, contacts, normals)   # one-off form

How the slices run:

* Accelerators: one ``shard_map`` program over the mesh, so the per-device program is exactly the
  single-device one on its slice, whatever ``fn`` does (a plain ``jit`` over ``NamedSharding``
  inputs leaves the split to the SPMD partitioner, which gathers the batch before a batched sort
  or top-k, for instance).
* CPU with several devices: by default the slices run one after another, with one executable, on
  the mesh's first device. Forced host devices (``jax_num_cpu_devices``) share one intra-op
  thread pool, and jaxlib's batched LAPACK kernels (the SVD behind ``jnp.linalg.lstsq``, LU
  behind ``solve``) split their batch onto that same pool and block until it is done: when every
  pool thread is such a blocked kernel of a concurrently running device program (2 devices on 2
  cores), nothing is left to run the work and the process deadlocks (jax 0.10.2). Functions that
  make no LAPACK call, such as the exact solver, pass ``serial=False`` and run concurrently: each
  device program then gets a core of its own.

Multi-host: every process runs on its own local devices; split the batch between processes with
:func:`process_slice` (see the README's "Several machines" section).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec, SingleDeviceSharding

AXIS = "batch"


def batch_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default: all local devices)."""
    devs = list(jax.local_devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices is empty")
    return Mesh(np.array(devs), (AXIS,))


def batch_sharding(devices: Sequence[jax.Device] | None = None) -> NamedSharding:
    """Arrays split along their first (batch) axis over :func:`batch_mesh` of ``devices``."""
    return NamedSharding(batch_mesh(devices), PartitionSpec(AXIS))


def padded_size(size: int, n_devices: int) -> int:
    """Smallest multiple of ``n_devices`` that is ``>= size`` (and ``>= n_devices``)."""
    return max(1, -(-size // n_devices)) * n_devices


def pad_rows(x: np.ndarray, size: int) -> np.ndarray:
    """``x`` with its leading axis grown to ``size`` by repeating its last row."""
    extra = size - x.shape[0]
    if extra < 0:
        raise ValueError(f"cannot pad {x.shape[0]} rows down to {size}")
    if extra == 0:
        return x
    return np.concatenate([x, np.repeat(x[-1:], extra, axis=0)], axis=0)


def _shard_map(fn: Callable[..., Any], mesh: Mesh) -> Callable[..., Any]:
    """``fn`` per device on its slice of every argument and output (no collectives)."""
    spec = PartitionSpec(AXIS)
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    from jax.experimental.shard_map import shard_map  # jax < 0.7

    return shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec, check_rep=False)


def process_slice(size: int) -> slice:
    """This process's contiguous share of a flat batch of ``size`` (multi-host runs).

    Process ``i`` of ``jax.process_count()`` gets rows ``[i*size//P, (i+1)*size//P)``.
    """
    p, i = jax.process_count(), jax.process_index()
    return slice(i * size // p, (i + 1) * size // p)


class ShardedBatchFn:
    """``fn`` run data-parallel over a device mesh; built by :func:`sharded`.

    ``fn(*arrays)`` must map arrays with a common leading batch axis ``B`` to a pytree of arrays
    with leading axis ``B``, each output row depending only on the same input rows (a vmapped
    per-grasp kernel). Calls take host arrays and return NumPy arrays. Compiled executables are
    cached per padded input shape, so chunks of one size compile once. Each device's slice is
    scored by the program a single device runs on an array of the slice's shape, so results are
    bit for bit those of ``sharded(fn, devices=[d])`` applied slice by slice.

    ``serial``: run the slices one after another on the first device. By default true on a CPU
    mesh of several devices, where concurrent programs that call LAPACK can deadlock (see the
    module docstring); pass ``serial=False`` for functions known to make no LAPACK call.
    ``compiler_options``: XLA options for the program, as for ``jax.jit``.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        mesh: Mesh,
        *,
        serial: bool | None = None,
        compiler_options: dict[str, Any] | None = None,
    ):
        self.fn = fn
        self.mesh = mesh
        self.sharding = NamedSharding(mesh, PartitionSpec(AXIS))
        devices = list(mesh.devices.flat)
        if serial is None:
            serial = len(devices) > 1 and any(d.platform == "cpu" for d in devices)
        self.serial = bool(serial) and len(devices) > 1
        self._device = devices[0]
        # Serial slices run under a one-device shard_map too, so that a function that spreads its
        # own batch over the devices (the exact solver) sees a device's rows and keeps to them.
        body = _shard_map(fn, batch_mesh(devices[:1]) if self.serial else mesh)
        self._jit = jax.jit(body, compiler_options=compiler_options)
        self._compiled: dict[tuple, Any] = {}

    @property
    def n_devices(self) -> int:
        return int(self.mesh.devices.size)

    def _prepare(self, arrays: Sequence[Any], size: int | None) -> tuple[list[np.ndarray], int]:
        if not arrays:
            raise ValueError("give at least one batched array")
        host = [np.asarray(a) for a in arrays]
        lead = {a.shape[0] if a.ndim else None for a in host}
        if len(lead) != 1 or None in lead:
            raise ValueError(
                f"arrays must share a leading batch axis, got shapes {[a.shape for a in host]}"
            )
        (n,) = lead
        if n == 0:
            raise ValueError("the batch is empty")
        target = padded_size(n if size is None else max(n, size), self.n_devices)
        return [pad_rows(a, target) for a in host], n

    def compile(self, *arrays: Any, size: int | None = None) -> Any:
        """Compile (ahead of time) for arrays like these padded to ``size`` rows; returns it.

        The executable takes the whole padded batch sharded over the mesh, or (``serial``) one
        device's slice of it, placed on the mesh's first device.
        """
        padded, _ = self._prepare(arrays, size)
        key = tuple((a.shape, a.dtype.str) for a in padded)
        if key not in self._compiled:
            if self.serial:
                rows = padded[0].shape[0] // self.n_devices
                place = SingleDeviceSharding(self._device)
                shapes = [(rows,) + a.shape[1:] for a in padded]
            else:
                place = self.sharding
                shapes = [a.shape for a in padded]
            specs = [
                jax.ShapeDtypeStruct(shape, a.dtype, sharding=place)
                for shape, a in zip(shapes, padded, strict=True)
            ]
            self._compiled[key] = self._jit.lower(*specs).compile()
        return self._compiled[key]

    def __call__(self, *arrays: Any, size: int | None = None) -> Any:
        """Outputs of ``fn`` for the ``B`` rows given, as NumPy arrays with leading axis ``B``.

        ``size``: pad the batch to at least this many rows (rounded up to a multiple of the
        device count) so that a short last chunk reuses the executable of the full ones.
        """
        padded, n = self._prepare(arrays, size)
        if not self.serial:
            out = self._run(padded)
            return jax.tree_util.tree_map(lambda y: np.asarray(y)[:n], out)
        exe = self.compile(*padded)
        rows = padded[0].shape[0] // self.n_devices
        parts = []
        for start in range(0, n, rows):  # slices made only of padding are skipped
            chunk = [jax.device_put(a[start : start + rows], self._device) for a in padded]
            # Converting to NumPy waits for this slice before the next one is dispatched.
            parts.append(jax.tree_util.tree_map(np.asarray, exe(*chunk)))
        return jax.tree_util.tree_map(lambda *ys: np.concatenate(ys)[:n], *parts)

    def _run(self, padded: list[np.ndarray]) -> Any:
        # NumPy inputs go straight to the executable, which places them by its input shardings:
        # a jax.device_put per array cost about 60 us more each (8 arrays per solver call).
        return self.compile(*padded)(*padded)

    def dispatch(self, *arrays: Any) -> Any:
        """Outputs of ``fn`` as (padded) JAX arrays, without waiting for them: a caller can
        prepare its next batch while this one runs. Concurrent mode only (``serial=False``)."""
        if self.serial:
            raise ValueError("dispatch needs serial=False: serial slices wait for each other")
        return self._run(self._prepare(arrays, None)[0])


def sharded(
    fn: Callable[..., Any],
    *,
    devices: Sequence[jax.Device] | None = None,
    serial: bool | None = None,
    compiler_options: dict[str, Any] | None = None,
) -> ShardedBatchFn:
    """Wrap a batched ``fn`` to run data-parallel over ``devices`` (default: all local ones).

    ``serial``, ``compiler_options``: see :class:`ShardedBatchFn` (default: serial on a CPU mesh
    of several devices; XLA's default options).
    """
    return ShardedBatchFn(fn, batch_mesh(devices), serial=serial, compiler_options=compiler_options)


def shard_batch(
    fn: Callable[..., Any], *arrays: Any, devices: Sequence[jax.Device] | None = None
) -> Any:
    """One-off ``sharded(fn, devices=devices)(*arrays)``; prefer :func:`sharded` in loops."""
    return sharded(fn, devices=devices)(*arrays)
