"""The public entry points of the exact solver: validation at the boundary, then the program."""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import CONTACT_MODELS, NORMS, ArrayLike, Grasp, check_option, make_grasp
from jaxgws.solver.options import QualityResult, SolverOptions
from jaxgws.solver.program import _device_list, _engine, _solve_flat

METHODS = ("exact", "cbf", "qhull")


def compile_for(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    size: int,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> None:
    """Compile, without running it, the program :func:`quality` runs on ``size`` grasps like these.

    Arguments as for :func:`quality` (hard fingers), for at least one grasp; its first grasp sets
    the shapes. For callers that time compilation apart from scoring (the CLI, benchmarks).
    """
    options = SolverOptions() if options is None else options
    engine = _engine(norm, False, options, _device_list(devices))
    grasp = _hard_grasp(contacts, normals, com, mu, torque_scale).flatten()
    engine.compile(jax.tree_util.tree_map(lambda x: np.asarray(x)[:1], grasp), size)


def _hard_grasp(contacts, normals, com, mu, torque_scale) -> Grasp:
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=0.0)
    return grasp._replace(torsion=jnp.zeros_like(grasp.torsion))


def quality(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    contact_model: str = "hard",
    torsion: ArrayLike = 0.0,
    method: str = "exact",
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> QualityResult:
    """Ferrari–Canny quality with its minimising direction, for any batch shape ``B``.

    Args:
      contacts: ``B + (n, 3)`` contact points (m), ``n >= 2``.
      normals: ``B + (n, 3)`` inward surface normals (normalised here).
      com: ``(3,)`` or ``B + (3,)`` centre of mass.
      mu: friction coefficient, scalar or ``B``.
      norm: ``"linf"`` (each normal force <= 1: Minkowski sum) or ``"l1"`` (sum of normal forces
        <= 1: hull of the union).
      torque_scale: lam in ``w = (f, lam (p - com) x f)`` (1/m), scalar or ``B``.
      contact_model: ``"hard"`` (point contact with friction) or ``"soft"`` (adds torsional friction).
      torsion: torsional coefficient gamma (m) of soft fingers, ``|tau_n| <= gamma f_n``.
      method: ``"exact"`` (this library's solver), ``"cbf"`` (the seed paper's continuous boundary
        formulation, a relaxation kept for reproduction) or ``"qhull"`` (the paper's Qhull-8 baseline,
        CPU, L-inf/L1 with an 8-sided pyramid).
      options: solver options for ``method="exact"``.
      devices: devices the batch is split over (default: all local devices), eagerly and under
        ``jit``/``grad`` alike (each runs the program on its share under ``shard_map``); inside
        a caller's ``shard_map`` the solve keeps to the device's rows. Under a caller's ``jit``
        on inputs committed to one device, pass that device.

    Returns:
      :class:`QualityResult` with fields of batch shape ``B``.
    """
    check_option("norm", norm, NORMS)
    check_option("contact_model", contact_model, CONTACT_MODELS)
    check_option("method", method, METHODS)
    soft = contact_model == "soft"
    if not soft and not isinstance(torsion, jax.core.Tracer) and np.any(np.asarray(torsion) != 0):
        raise ValueError("torsion is used by contact_model='soft' only; set contact_model='soft'")
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)
    batch = grasp.batch_shape
    if math.prod(batch) == 0:
        return _empty_result(batch, grasp.contacts.dtype)
    if method != "exact":
        q = _baseline(grasp, norm, soft, method)
        zeros = jnp.zeros(batch + (6,), q.dtype)
        return QualityResult(q, zeros, q > 0)
    options = SolverOptions() if options is None else options
    if not soft:
        grasp = grasp._replace(torsion=jnp.zeros_like(grasp.torsion))
    q, u, closure = _solve_flat(grasp.flatten(), norm, soft, options, _device_list(devices))
    return QualityResult(q.reshape(batch), u.reshape(batch + (6,)), closure.reshape(batch))


def _empty_result(batch: tuple[int, ...], dtype: jnp.dtype) -> QualityResult:
    """The result of an empty batch (no grasp to solve, nothing to compile)."""
    return QualityResult(
        jnp.zeros(batch, dtype), jnp.zeros(batch + (6,), dtype), jnp.zeros(batch, bool)
    )


def ferrari_canny(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str = "linf",
    torque_scale: ArrayLike = 1.0,
    contact_model: str = "hard",
    torsion: ArrayLike = 0.0,
    method: str = "exact",
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> jax.Array:
    """Ferrari–Canny Q with the batch shape ``B`` of the input; see :func:`quality`.

    Differentiable (``jax.grad``/``jacrev``, under ``jit`` and ``vmap``) with respect to
    ``contacts``, ``normals``, ``com`` and ``mu`` for ``method="exact"``.
    """
    return quality(
        contacts,
        normals,
        com,
        mu=mu,
        norm=norm,
        torque_scale=torque_scale,
        contact_model=contact_model,
        torsion=torsion,
        method=method,
        options=options,
        devices=devices,
    ).q


def _baseline(grasp: Grasp, norm: str, soft: bool, method: str) -> jax.Array:
    """The seed paper's reproduction paths (not differentiable here, never the default)."""
    if soft:
        raise ValueError(f"method={method!r} supports contact_model='hard' only")
    if method == "cbf":
        from jaxgws.paper.cbf import q_distance

        if norm != "linf":
            raise ValueError(
                "method='cbf' is defined for norm='linf' only (the seed paper's metric)"
            )
        return jnp.asarray(
            q_distance(
                grasp.contacts,
                grasp.normals,
                grasp.com,
                mu=grasp.mu,
                torque_scale=grasp.torque_scale,
            ).q
        )
    from jaxgws.reference import qhull_q

    return jnp.asarray(
        qhull_q(
            grasp.contacts,
            grasp.normals,
            grasp.com,
            mu=grasp.mu,
            m=8,
            norm=norm,
            torque_scale=grasp.torque_scale,
        )
    )
