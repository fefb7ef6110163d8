"""The public entry points of the exact solver: validation at the boundary, then the program."""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import ArrayLike, make_grasp
from jaxgws.solver.norms import HARD, LINF, ContactModel, Norm, as_contact_model, as_norm
from jaxgws.solver.options import QualityResult, SolverOptions
from jaxgws.solver.program import _device_list, _engine, _solve_flat


def compile_for(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    size: int,
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> None:
    """Compile, without running it, the program :func:`quality` runs on ``size`` grasps like these.

    Arguments as for :func:`quality` (hard fingers), for at least one grasp; its first grasp sets
    the shapes. For callers that time compilation apart from scoring (the CLI, benchmarks).
    """
    options = SolverOptions() if options is None else options
    engine = _engine(as_norm(norm), HARD, options, _device_list(devices))
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=0.0)
    grasp = grasp._replace(torsion=jnp.zeros_like(grasp.torsion)).flatten()
    engine.compile(jax.tree_util.tree_map(lambda x: np.asarray(x)[:1], grasp), size)


def quality(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
    contact_model: str | ContactModel = HARD,
    torsion: ArrayLike = 0.0,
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
        <= 1: hull of the union), or a :mod:`jaxgws.solver.norms` object.
      torque_scale: lam in ``w = (f, lam (p - com) x f)`` (1/m), scalar or ``B``.
      contact_model: ``"hard"`` (point contact with friction) or ``"soft"`` (adds torsional friction).
      torsion: torsional coefficient gamma (m) of soft fingers, ``|tau_n| <= gamma f_n``.
      options: solver options.
      devices: devices the batch is split over (default: all local devices), eagerly and under
        ``jit``/``grad`` alike (each runs the program on its share under ``shard_map``); inside
        a caller's ``shard_map`` the solve keeps to the device's rows. Under a caller's ``jit``
        on inputs committed to one device, pass that device.

    Returns:
      :class:`QualityResult` with fields of batch shape ``B``.
    """
    norm, model = as_norm(norm), as_contact_model(contact_model)
    model.check_torsion(torsion)
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)
    batch = grasp.batch_shape
    if math.prod(batch) == 0:
        return _empty_result(batch, grasp.contacts.dtype)
    options = SolverOptions() if options is None else options
    if model == HARD:
        grasp = grasp._replace(torsion=jnp.zeros_like(grasp.torsion))
    q, u, closure = _solve_flat(grasp.flatten(), norm, model, options, _device_list(devices))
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
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
    contact_model: str | ContactModel = HARD,
    torsion: ArrayLike = 0.0,
    options: SolverOptions | None = None,
    devices: Sequence[jax.Device] | None = None,
) -> jax.Array:
    """Ferrari–Canny Q with the batch shape ``B`` of the input; see :func:`quality`.

    Differentiable (``jax.grad``/``jacrev``, under ``jit`` and ``vmap``) with respect to
    ``contacts``, ``normals``, ``com`` and ``mu``.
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
        options=options,
        devices=devices,
    ).q
