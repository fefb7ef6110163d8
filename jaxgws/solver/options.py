"""Options and result of the exact solver."""

from __future__ import annotations

from typing import NamedTuple

import jax

from jaxgws.solver.descent import DescentOptions


class SolverOptions(NamedTuple):
    """Static options of the exact solver (hashable: changing them recompiles).

    Attributes:
      random_directions: random seeds scored per grasp.
      screw_axes: axes per contact for the contact-screw seeds.
      screw_starts: seeds kept per contact from its best screws (more for few contacts, so
        that the seeds fill the descent starts: :func:`screws_per_contact`).
      random_starts: seeds kept from the best random directions.
      descent_starts: descents run from the best seeds (all pair screws are seeds too).
      narrow_starts: of these, the last ``narrow_starts`` descend again from the best seeds, at a
        first smoothing width of ``narrow_width`` (relative to the value) instead of
        ``descent.width_start``: a wide first step can carry a descent out of a narrow basin
        next to a good seed, a narrow one can stall at a kink far from the minimiser.
      narrow_width: see ``narrow_starts``.
      start_spacing: with ``start_spacing > 0``, the wide starts after the best ``start_best``
        skip every seed within ``start_spacing`` (preconditioned unit coordinates) of a seed
        taken before it, so that the starts cover more basins at the same count (filled up from
        the skipped seeds, best first, where too few remain). Off by default: it merges fewer
        starts, so the descent costs more.
      start_best: see ``start_spacing``.
      escalation_starts: a second round of descents, from the best seeds no wide start took (at
        most this many, up to ``descent_starts``), for the grasps whose first-round descents
        end in distinct basins of close value: kept descents more than ``escalation_distance``
        apart (preconditioned unit coordinates) with values within ``escalation_margin``
        (relative) of the best. There the minimiser's basin is often reached only from a seed
        ranked low by its value; other grasps skip the round. 0: no second round.
      escalation_distance: see ``escalation_starts``.
      escalation_margin: see ``escalation_starts``.
      descent: options of the smoothed Newton descent.
      merge_at: descent steps after which the solver merges starts: a start that lies within
        ``merge_distance`` (in preconditioned unit coordinates) of a better-seeded start of its
        grasp is dropped, since from there on the two follow the same path.
      merge_distance: see ``merge_at``.
      polish_candidates: best descent results that are polished.
      polish_thresholds: state-detection tolerances tried for each polished candidate.
      polish_iterations: damped Newton steps of each polish.
      force_closure_tol: Q at or below this (in units of unit normal force) is reported as 0; so is
        Q within the dtype's rounding of the support function's terms (:func:`rounding_level`).
    """

    random_directions: int = 256
    screw_axes: int = 256
    screw_starts: int = 2
    random_starts: int = 2
    descent_starts: int = 14
    narrow_starts: int = 2
    narrow_width: float = 0.05
    start_spacing: float = 0.0
    start_best: int = 1
    escalation_starts: int = 14
    escalation_distance: float = 0.01
    escalation_margin: float = 0.02
    descent: DescentOptions = DescentOptions()
    merge_at: tuple[int, ...] = (10, 15, 20, 25)
    merge_distance: float = 1e-4
    polish_candidates: int = 3
    polish_thresholds: tuple[float, ...] = (0.3, 0.1, 0.03, 0.003)
    polish_iterations: int = 6
    force_closure_tol: float = 1e-12


class QualityResult(NamedTuple):
    """Ferrari–Canny quality of a batch of grasps with batch shape ``B``.

    Attributes:
      q: ``B`` quality Q (0 when not force closure).
      direction: ``B + (6,)`` unit direction ``u*`` with ``h(u*) = Q``: the normal of the wrench-space
        facet nearest to the origin (all zeros for methods that do not provide one).
      force_closure: ``B`` whether the grasp is force closure (``Q > 0``).
    """

    q: jax.Array
    direction: jax.Array
    force_closure: jax.Array
