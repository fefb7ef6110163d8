"""Wrench-space norms and contact models as values, each carrying what every stage needs of it.

A norm decides how the contact wrench sets combine: :class:`LInf` (each normal force <= 1, the
Minkowski sum, ``h = sum_i max(0, a_i)``) or :class:`L1` (normal forces sum to <= 1, the hull of
the union, ``h = max_i max(0, a_i)``). Its methods are the norm-specific pieces of the support
function, the smoothed descent, the polish's optimality system, the surrogate and the NumPy
reference; adding a norm means adding a class here. A contact model (:class:`HardFinger`,
:class:`SoftFinger`) decides the rows of each contact's tangential map (the torsion itself is
per-grasp data, ``Grasp.torsion``). All are frozen dataclasses: hashable, static under ``jit``.
Strings are mapped to them once, at the public boundary (:func:`as_norm`, :func:`as_contact_model`).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.solver.numerics import logsumexp0, softplus, softplus_sigmoid


class ContactStates(NamedTuple):
    """The kink each contact sits on near a minimiser (each field ``(n,)`` bool).

    Attributes:
      disk: tangential part zero, contact active (``v_t = 0``, ``a_i > 0``).
      hinge: on the cone's hinge (``a_i = 0``; for L1: tied with the maximum, smooth).
      inactive: pushes nothing (``a_i < 0``; for L1: below the maximum).
      apex: ``v = 0`` (both ``v_t = 0`` and ``a_i = 0``; L-inf only).
    """

    disk: jax.Array
    hinge: jax.Array
    inactive: jax.Array
    apex: jax.Array


class JacobianTerms(NamedTuple):
    """Per-contact pieces of the polish's Jacobian (``(n,)`` or ``(n, 6)`` each).

    Attributes:
      coef: weight of each contact's curvature in the stationarity rows.
      wcol: column of the contact's first multiplier in the stationarity rows ``(n, 6)``.
      spread: whether the tangential multipliers enter the stationarity rows.
      row0_u, row0_q, row0_d: the contact's first local row: its ``u`` part ``(n, 6)``, its
        ``Q`` part, and the diagonal entry of its first multiplier.
      rows_b: whether the contact's other local rows are ``B_i u = 0``.
    """

    coef: jax.Array
    wcol: jax.Array
    spread: jax.Array
    row0_u: jax.Array
    row0_q: jax.Array
    row0_d: jax.Array
    rows_b: jax.Array


@dataclasses.dataclass(frozen=True)
class LInf:
    """Each normal force <= 1: the Minkowski sum of the contact wrench sets."""

    name: ClassVar[str] = "linf"

    def combine(self, values: jax.Array) -> jax.Array:
        """Support of the grasp from the contact values ``(n,)``: ``sum_i max(0, a_i)``."""
        return jnp.sum(jnp.maximum(values, 0.0))

    def active(self, a: jax.Array) -> jax.Array:
        """``(n,)`` contacts that push at a support point: every one with ``a_i > 0``."""
        return a > 0

    def smoothed(self, a: jax.Array, width: jax.Array) -> jax.Array:
        """Smooth upper bound of the support from smoothed contact values ``(..., n)``."""
        return width * jnp.sum(softplus(a / width), axis=-1)

    def smoothed_terms(self, a: jax.Array, width: jax.Array, g: jax.Array):
        """Value, gradient ``(6,)``, contact weights ``(n,)`` and the outer-product rows and
        weights of the Hessian, from values ``a`` ``(n,)`` with gradients ``g`` ``(n, 6)``."""
        terms, weight = softplus_sigmoid(a / width)
        grad = jnp.sum(weight[:, None] * g, axis=0)
        return width * jnp.sum(terms), grad, weight, [g], [weight * (1.0 - weight) / width]

    def surrogate_smooth(self, a: jax.Array, width: jax.Array, soft_max: jax.Array) -> jax.Array:
        """The smoothed ``h`` part of the surrogate: softplus hinges of width ``width``."""
        return jnp.sum(width * jax.nn.softplus(a / width))

    def states(self, a: jax.Array, t: jax.Array, value: jax.Array, tol: jax.Array):
        """:class:`ContactStates` from the values ``a``, tangential sizes ``t`` and tolerances."""
        flat = t < tol
        return ContactStates(
            disk=flat & (a > tol),
            hinge=~flat & (jnp.abs(a) <= tol),
            inactive=~flat & (a < -tol),
            apex=flat & (jnp.abs(a) <= tol),
        )

    def optimality(self, s: ContactStates, c, smooth, spread, p, a, cu, bu, q):
        """Each contact's subgradient share ``(n, 6)`` and its local equations ``(n, m + 1)``."""
        weight, tangent = p[:, 0], p[:, 1:]
        g = jnp.select(
            [s.disk[:, None], s.apex[:, None], s.hinge[:, None], s.inactive[:, None]],
            [c + spread, weight[:, None] * c + spread, weight[:, None] * smooth, 0.0 * smooth],
            smooth,
        )
        disk_eq = jnp.concatenate([weight[:, None], bu], axis=1)
        apex_eq = jnp.concatenate([a[:, None], bu], axis=1)
        hinge_eq = jnp.concatenate([a[:, None], tangent], axis=1)
        local = jnp.select(
            [s.disk[:, None], s.apex[:, None], s.hinge[:, None]], [disk_eq, apex_eq, hinge_eq], p
        )
        return g, local

    def jacobian_terms(self, s: ContactStates, c, smooth, weight) -> JacobianTerms:
        """The per-contact pieces of the optimality system's Jacobian."""
        active = ~(s.disk | s.hinge | s.inactive | s.apex)
        return JacobianTerms(
            coef=jnp.where(active, 1.0, jnp.where(s.hinge, weight, 0.0)),
            wcol=jnp.where(s.apex[:, None], c, jnp.where(s.hinge[:, None], smooth, 0.0)),
            spread=s.disk | s.apex,
            row0_u=jnp.where((s.apex | s.hinge)[:, None], smooth, 0.0),
            row0_q=jnp.zeros_like(weight),
            row0_d=jnp.where(s.apex | s.hinge, 0.0, 1.0),
            rows_b=s.disk | s.apex,
        )

    def feasible(self, s: ContactStates, weight, tangential, slack: float) -> jax.Array:
        """``(n,)`` whether the multipliers are feasible: hinge weights in [0, 1], tangential
        forces inside their cones."""
        low, high = -slack, 1.0 + slack
        ok = jnp.where(s.hinge | s.apex, (weight >= low) & (weight <= high), True)
        ok &= jnp.where(s.disk, tangential <= high, True)
        return ok & jnp.where(s.apex, tangential <= weight + slack, True)

    def forces(self, s: ContactStates, weight, tangent, unit):
        """Normal ``(n,)`` and tangential ``(n, m)`` contact forces of the optimal subgradient."""
        normal = jnp.select(
            [s.disk, s.apex, s.hinge, s.inactive],
            [jnp.ones_like(weight), weight, weight, 0.0 * weight],
            1.0,
        )
        tau = jnp.select(
            [s.disk[:, None], s.apex[:, None], s.hinge[:, None], s.inactive[:, None]],
            [tangent, tangent, weight[:, None] * unit, 0.0 * unit],
            unit,
        )
        return normal, tau

    def reference_support(self, a: np.ndarray, w: np.ndarray):
        """NumPy support values ``(k,)`` and points ``(k, 6)`` from contact values ``(k, n)``
        and wrenches ``(k, n, 6)``: every active contact pushes."""
        on = a > 0
        return np.sum(np.where(on, a, 0.0), axis=1), np.einsum("kn,knj->kj", on.astype(float), w)

    def pyramid_points(self, prim: np.ndarray) -> np.ndarray:
        """Hull points of the Qhull-m baseline from the pyramid edges ``(n, m, 6)``: the
        Minkowski sum of the sets ``{0} U {w_ik}``, all ``(m + 1)^n`` combinations."""
        n = prim.shape[0]
        sets = np.concatenate([np.zeros((n, 1, 6)), prim], axis=1)
        pts = sets[0]
        for i in range(1, n):
            pts = (pts[:, None, :] + sets[i][None, :, :]).reshape(-1, 6)
        return pts


@dataclasses.dataclass(frozen=True)
class L1:
    """Normal forces sum to <= 1: the convex hull of the union of the contact wrench sets."""

    name: ClassVar[str] = "l1"

    def combine(self, values: jax.Array) -> jax.Array:
        """Support of the grasp from the contact values ``(n,)``: ``max_i max(0, a_i)``."""
        return jnp.max(jnp.maximum(values, 0.0))

    def active(self, a: jax.Array) -> jax.Array:
        """``(n,)`` contacts that push at a support point: the best one, if ``a_i > 0``."""
        return (jnp.arange(a.shape[0]) == jnp.argmax(a)) & (a > 0)

    def smoothed(self, a: jax.Array, width: jax.Array) -> jax.Array:
        """Smooth upper bound of the support from smoothed contact values ``(..., n)``."""
        return width * logsumexp0(a / width)[0]

    def smoothed_terms(self, a: jax.Array, width: jax.Array, g: jax.Array):
        """As :meth:`LInf.smoothed_terms`, for ``width log(1 + sum_i exp(a_i / width))``."""
        value, weight = logsumexp0(a / width)
        grad = jnp.sum(weight[:, None] * g, axis=0)
        rows = [g, grad[None]]
        extra = [weight / width, jnp.full((1,), -1.0, a.dtype) / width]
        return width * value, grad, weight, rows, extra

    def surrogate_smooth(self, a: jax.Array, width: jax.Array, soft_max: jax.Array) -> jax.Array:
        """The smoothed ``h`` part of the surrogate: a softplus of the smoothed maximum."""
        return width * jax.nn.softplus(soft_max / width)

    def states(self, a: jax.Array, t: jax.Array, value: jax.Array, tol: jax.Array):
        """:class:`ContactStates`: contacts tied with the maximum are smooth or on their disk."""
        tied = a >= value - tol
        disk = tied & (t < tol)
        return ContactStates(
            disk=disk, hinge=tied & ~disk, inactive=~tied, apex=jnp.zeros_like(tied)
        )

    def optimality(self, s: ContactStates, c, smooth, spread, p, a, cu, bu, q):
        """As :meth:`LInf.optimality`: tied contacts share the maximum ``Q``."""
        weight, tangent = p[:, 0], p[:, 1:]
        g = jnp.select(
            [s.disk[:, None], s.hinge[:, None]],
            [weight[:, None] * c + spread, weight[:, None] * smooth],
            0.0 * smooth,
        )
        tied_eq = jnp.concatenate([(a - q)[:, None], tangent], axis=1)
        disk_eq = jnp.concatenate([(cu - q)[:, None], bu], axis=1)
        local = jnp.select([s.disk[:, None], s.hinge[:, None]], [disk_eq, tied_eq], p)
        return g, local

    def jacobian_terms(self, s: ContactStates, c, smooth, weight) -> JacobianTerms:
        """As :meth:`LInf.jacobian_terms`."""
        tied = s.disk | s.hinge
        return JacobianTerms(
            coef=jnp.where(s.hinge, weight, 0.0),
            wcol=jnp.where(s.disk[:, None], c, jnp.where(s.hinge[:, None], smooth, 0.0)),
            spread=s.disk,
            row0_u=jnp.where(s.disk[:, None], c, jnp.where(s.hinge[:, None], smooth, 0.0)),
            row0_q=jnp.where(tied, -1.0, 0.0),
            row0_d=jnp.where(tied, 0.0, 1.0),
            rows_b=s.disk,
        )

    def feasible(self, s: ContactStates, weight, tangential, slack: float) -> jax.Array:
        """As :meth:`LInf.feasible`: weights of tied contacts >= 0 (they sum to 1)."""
        ok = jnp.where(s.hinge | s.disk, weight >= -slack, True)
        return ok & jnp.where(s.disk, tangential <= weight + slack, True)

    def forces(self, s: ContactStates, weight, tangent, unit):
        """As :meth:`LInf.forces`."""
        normal = jnp.where(s.disk | s.hinge, weight, 0.0)
        tau = jnp.select(
            [s.disk[:, None], s.hinge[:, None]], [tangent, weight[:, None] * unit], 0.0 * unit
        )
        return normal, tau

    def reference_support(self, a: np.ndarray, w: np.ndarray):
        """As :meth:`LInf.reference_support`: only the best contact pushes."""
        best = np.argmax(a, axis=1)
        k = np.arange(a.shape[0])
        top = a[k, best]
        return np.maximum(top, 0.0), np.where((top > 0)[:, None], w[k, best], 0.0)

    def pyramid_points(self, prim: np.ndarray) -> np.ndarray:
        """Hull points of the Qhull-m baseline: the union of all ``w_ik`` and the origin."""
        return np.concatenate([np.zeros((1, 6)), prim.reshape(-1, 6)])


def _wrench_rows(grasp, arms: jax.Array, forces: jax.Array) -> jax.Array:
    """``(n, 6)`` wrenches ``(f_i, r_i x f_i)`` of one force ``(n, 3)`` per contact."""
    return jnp.concatenate([forces, jnp.cross(arms, forces)], axis=-1)


@dataclasses.dataclass(frozen=True)
class HardFinger:
    """Point contact with Coulomb friction: tangential rows ``mu t_1``, ``mu t_2``."""

    name: ClassVar[str] = "hard"

    def tangential_rows(self, grasp, arms: jax.Array, t1: jax.Array, t2: jax.Array) -> list:
        """The rows ``(n, 6)`` of each contact's map ``B_i`` (``a_i = c_i . u + ||B_i u||``)."""
        return [grasp.mu * _wrench_rows(grasp, arms, t) for t in (t1, t2)]

    def check_torsion(self, torsion: object) -> None:
        """Hard fingers have no torsion: a concrete nonzero one is a ``ValueError``."""
        if not isinstance(torsion, jax.core.Tracer) and np.any(np.asarray(torsion) != 0):
            raise ValueError(
                "torsion is used by contact_model='soft' only; set contact_model='soft'"
            )


@dataclasses.dataclass(frozen=True)
class SoftFinger:
    """Point contact with Coulomb and torsional friction (``|tau_n| <= gamma f_n``, gamma the
    grasp's ``torsion``): a third tangential row, the torsional moment."""

    name: ClassVar[str] = "soft"

    def tangential_rows(self, grasp, arms: jax.Array, t1: jax.Array, t2: jax.Array) -> list:
        """:meth:`HardFinger.tangential_rows` and the wrench of the moment ``gamma n_i``."""
        zeros = jnp.zeros_like(grasp.normals)
        twist = jnp.concatenate([zeros, grasp.normals], axis=-1)
        torsion = grasp.torsion * grasp.torque_scale * twist
        return [*HardFinger().tangential_rows(grasp, arms, t1, t2), torsion]

    def check_torsion(self, torsion: object) -> None:
        """Any torsion is allowed (``make_grasp`` checks its value)."""


Norm = LInf | L1
ContactModel = HardFinger | SoftFinger
LINF = LInf()
HARD, SOFT = HardFinger(), SoftFinger()
NORMS: dict[str, Norm] = {x.name: x for x in (LINF, L1())}
CONTACT_MODELS: dict[str, ContactModel] = {x.name: x for x in (HARD, SOFT)}


def _lookup(value: object, table: dict, kinds: tuple, argument: str):
    if isinstance(value, kinds):
        return value
    if isinstance(value, str) and value in table:
        return table[value]
    raise ValueError(f"{argument} must be one of {list(table)}, got {value!r}")


def as_norm(value: str | Norm, argument: str = "norm") -> Norm:
    """The norm named by ``value`` (``"linf"``, ``"l1"``, or a norm object); a ``ValueError``
    naming ``argument`` otherwise."""
    return _lookup(value, NORMS, (LInf, L1), argument)


def as_contact_model(value: str | ContactModel, argument: str = "contact_model") -> ContactModel:
    """The contact model named by ``value`` (``"hard"``, ``"soft"``, or a model object)."""
    return _lookup(value, CONTACT_MODELS, (HardFinger, SoftFinger), argument)
