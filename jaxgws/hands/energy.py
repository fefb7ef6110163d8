"""The hand loop's quality terms as values, and the frictionless term they share.

:func:`jaxgws.hands.synthesize` takes an :class:`Energy`:

- :data:`EXACT_Q`: the exact Q (its envelope at the exact solver's direction) plus ``balance``
  times the frictionless term in its exact phase, the frictionless term alone before it; its
  re-scored starts rank by Q, then by the frictionless residual;
- :data:`FRICTIONLESS`: DexGraspNet's frictionless term throughout, ranked by its residual.

Their names (``"exact_q"``, ``"frictionless"``: the CLI's ``--method``, the benchmarks' keys) map
to them in :data:`ENERGIES`; :func:`energy_of` turns either form into the value.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.grasp import Grasp

if TYPE_CHECKING:
    from jaxgws.hands.loop import HandSynthesisOptions


@dataclasses.dataclass(frozen=True)
class Energy:
    """One quality term of the hand loop (hashable: part of its compiled program's key).

    Attributes:
      name: its name on the command line and in benchmark files.
      uses_q: whether the exact Q enters the energy (in the exact phase, the last
        ``exact_phase`` share of the steps) and the ranking of the starts.
    """

    name: str
    uses_q: bool

    def first_exact(self, opts: HandSynthesisOptions) -> int:
        """Index of the first step whose quality term is the exact Q (``opts.steps``: none)."""
        if not self.uses_q:
            return opts.steps
        return int(round(opts.steps * (1.0 - opts.exact_phase)))

    def rank_quality(self, q: np.ndarray, residual: np.ndarray) -> np.ndarray:
        """Quality of re-scored grasps by this energy's own term (higher is better).

        With Q: force-closure grasps by Q, the others (Q 0 on all) by minus the frictionless
        residual, the balance term of that energy. Without: minus the residual.
        """
        q, residual = np.asarray(q), np.asarray(residual)
        return np.where(q > 0, q, -residual) if self.uses_q else -residual


EXACT_Q = Energy("exact_q", uses_q=True)
FRICTIONLESS = Energy("frictionless", uses_q=False)
ENERGIES = {e.name: e for e in (EXACT_Q, FRICTIONLESS)}


def energy_of(energy: Energy | str, arg: str = "energy") -> Energy:
    """The :class:`Energy` ``energy`` is or names (the public functions take either).

    Raises:
      ValueError: ``energy`` is neither an :class:`Energy` nor a name in :data:`ENERGIES`.
    """
    if isinstance(energy, Energy):
        return energy
    if isinstance(energy, str) and energy in ENERGIES:
        return ENERGIES[energy]
    raise ValueError(f"{arg} must be one of {tuple(ENERGIES)} or an Energy, got {energy!r}")


def frictionless_norm(contacts, normals, com, torque_scale) -> jax.Array:
    """``|| sum_i (n_i, lam r_i x n_i) ||`` of one grasp's ``(n, 3)`` contacts and unit normals.

    Its gradient stays finite at a balanced grasp (norm 0), where the loop may land.
    """
    arms = torque_scale * (contacts - com)
    w = jnp.concatenate([normals, jnp.cross(arms, normals)], axis=-1).sum(axis=0)
    sq = jnp.sum(w * w)
    return jnp.where(sq > 0, jnp.sqrt(jnp.where(sq > 0, sq, 1.0)), 0.0)


def frictionless_term(g: Grasp) -> jax.Array:
    """DexGraspNet's force-closure energy negated (higher is better), the loop's ``F``."""
    return -frictionless_norm(g.contacts, g.normals, g.com, g.torque_scale)


_batch_norm = jax.jit(jax.vmap(frictionless_norm, in_axes=(0, 0, None, None)))


def frictionless_residual(contacts, normals, com, torque_scale: float) -> np.ndarray:
    """:func:`frictionless_norm` per grasp of ``(B, n, 3)`` contacts and normals (NumPy)."""
    return np.asarray(
        _batch_norm(
            jnp.asarray(contacts), jnp.asarray(normals), jnp.asarray(com), jnp.asarray(torque_scale)
        )
    )
