"""Grasp synthesis: :func:`optimize` with its :class:`SynthesisOptions`, the starts on the mesh,
the chunked run with restarts and the final exact scores (the jitted step is
:mod:`jaxgws.synthesis.loop`)."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgws.geometry.surface import SurfaceArrays, project, surface_arrays
from jaxgws.grasp import check_option
from jaxgws.solver import SolverOptions, ferrari_canny
from jaxgws.solver.norms import HARD, LINF, ContactModel, Norm, as_contact_model, as_norm
from jaxgws.synthesis.loop import (
    LOOP_SOLVER,
    NORMAL_MODES,
    _Config,
    _normals_of,
    _Params,
    _restart,
    _run_chunk,
    _State,
)
from jaxgws.synthesis.surrogate import init_track, random_starts


class SynthesisOptions(NamedTuple):
    """Options of :func:`optimize` (every one may also be passed to it as a keyword).

    Attributes:
      batch, steps: grasps optimised in parallel and optimisation steps.
      mu, norm, torque_scale: friction coefficient, ``"linf"`` or ``"l1"``, torque scale (1/m).
      contact_model, torsion: ``"hard"`` or ``"soft"`` fingers, and the torsional coefficient
        gamma (m) of soft ones (as in :func:`jaxgws.quality`).
      lr: step length (m) of the default optimiser; default :func:`default_lr`.
      seed: seed of the random starts and of the initial directions.
      min_distance: smallest allowed distance (m) between two contacts (hinge penalty).
      region: reachable region, a box ``(lo, hi)`` or a sphere ``(centre, radius)`` (hinge
        penalty on the distance outside it; starts are drawn inside it where possible).
      penalty_weight: weight of the penalty gradients against the unit-norm objective gradient
        (> 1 makes a violated constraint win locally).
      normals: ``"smooth"`` (barycentric vertex normals, seen by the gradient) or ``"face"``
        (flat face normals; for polyhedra such as boxes).
      directions, inner_iters: tracked minimising directions per grasp and their Adam steps per
        outer step.
      reseed_every, reseed_starts: every ``reseed_every`` steps, ``reseed_starts`` fresh random
        directions per grasp are descended and the best of old and new are kept.
      exact_every: every ``exact_every`` steps the exact solver's minimiser replaces the worst
        tracked direction (0: never); descent alone misses the sharp minimum near the boundary
        of force closure.
      exact_phase: share of the steps, at the end, in which force-closure grasps climb the exact
        Q with its Danskin gradient (:func:`jaxgws.synthesis.loop.exact_objective`) instead of
        the surrogate; grasps outside force closure (Q = 0, no gradient) keep the surrogate
        (0: never; 1, the default: every step). The exact gradient costs about twice the
        surrogate's step and compiles the solver into the loop, and reaches higher Q in as many
        steps and at least as high in as much time (``benchmarks/results/synthesis_exact.md``).
      exact_solver: :class:`jaxgws.solver.SolverOptions` of those exact-Q steps (default the
        in-loop light settings, :data:`jaxgws.synthesis.loop.LOOP_SOLVER`; ``SolverOptions()``,
        the scoring defaults, costs about twice as much per step).
      restarts, restart_fraction: at ``restarts`` evenly spaced steps the worst
        ``restart_fraction`` of the batch restarts from jittered copies of the best grasps (0:
        ``batch`` independent runs).
      chunk: steps per jitted ``lax.scan`` call (the callback runs after each).
      exact: re-score the final grasps with the exact solver (else ``q`` is the surrogate
        clipped at 0).
    """

    batch: int = 256
    steps: int = 300
    mu: float = 0.3
    norm: str | Norm = LINF
    torque_scale: float = 1.0
    contact_model: str | ContactModel = HARD
    torsion: float = 0.0
    lr: float | None = None
    seed: int = 0
    min_distance: float = 0.0
    region: tuple[Any, Any] | None = None
    penalty_weight: float = 2.0
    normals: str = "smooth"
    directions: int = 8
    inner_iters: int = 4
    reseed_every: int = 5
    reseed_starts: int = 16
    exact_every: int = 4
    exact_phase: float = 1.0
    exact_solver: SolverOptions = LOOP_SOLVER
    restarts: int = 8
    restart_fraction: float = 0.25
    chunk: int = 20
    exact: bool = True


class SynthesisResult(NamedTuple):
    """Optimised grasps (``batch`` grasps of ``n`` contacts), with ``steps`` optimisation steps.

    Attributes:
      contacts: ``(batch, n, 3)`` contact points on the surface (m).
      normals: ``(batch, n, 3)`` unit inward normals at the contacts (as optimised).
      faces: ``(batch, n)`` face index of each contact.
      q: ``(batch,)`` Ferrari–Canny Q of the final grasps, re-scored with the exact solver.
      force_closure: ``(batch,)`` bool, whether the final grasp is force closure.
      q_history: ``(steps, batch)`` surrogate ``S`` at the start of each step (``= Q`` up to the
        tracking accuracy on force-closure grasps, ``< 0`` outside force closure; in the
        ``exact_phase`` the exact Q on force-closure grasps); a row that ``restarts`` replaced
        continues from its parent's value.
      surrogate: ``(batch,)`` surrogate at the start of the last step (``q_history[-1]``).
      feasible: ``(batch,)`` bool, whether the final grasp meets ``min_distance`` and ``region``
        (to 1e-9 m).
    """

    contacts: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    q: np.ndarray
    force_closure: np.ndarray
    q_history: np.ndarray
    surrogate: np.ndarray
    feasible: np.ndarray


class _Region(NamedTuple):
    """A reachable region: ``kind`` ``"none"``, ``"box"`` (``a`` lo, ``b`` hi) or ``"sphere"``
    (``a`` centre, ``b`` radius)."""

    kind: str
    a: np.ndarray
    b: np.ndarray

    def holds(self, points: np.ndarray, tol: float) -> np.ndarray:
        """Whether each of ``points`` ``(..., 3)`` lies in the region (to ``tol``)."""
        if self.kind == "box":
            return np.all((points >= self.a - tol) & (points <= self.b + tol), axis=-1)
        if self.kind == "sphere":
            return np.linalg.norm(points - self.a, axis=-1) <= self.b + tol
        return np.ones(points.shape[:-1], dtype=bool)


def _as_region(region: Any) -> _Region:
    if region is None:
        return _Region("none", np.zeros(3), np.zeros(()))
    if not isinstance(region, (tuple, list)) or len(region) != 2:
        raise ValueError(
            "region must be a box (lo, hi) of two 3-vectors or a sphere (centre, radius)"
        )
    a = np.asarray(region[0], dtype=np.float64)
    b = np.asarray(region[1], dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"region: first entry must be a finite 3-vector, got {region[0]!r}")
    if b.shape == (3,):
        if not np.all(np.isfinite(b)) or np.any(b < a):
            raise ValueError(f"region box needs finite lo <= hi, got lo={a}, hi={b}")
        return _Region("box", a, b)
    if b.shape == () and np.isfinite(b) and b > 0:
        return _Region("sphere", a, b)
    raise ValueError(f"region: second entry must be hi (3,) or a radius > 0, got {region[1]!r}")


def _check(n_contacts: int, o: SynthesisOptions) -> None:
    """``ValueError`` naming the first option out of range."""
    counts = ("batch", "steps", "directions", "inner_iters", "chunk", "reseed_every")
    lows = {"n_contacts": 2, **dict.fromkeys(counts, 1), "reseed_starts": 1}
    values = {"n_contacts": n_contacts, **o._asdict()}
    for name, low in {**lows, "exact_every": 0, "restarts": 0}.items():
        val = values[name]
        if int(val) != val or val < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {val!r}")
    if not o.torsion >= 0 or not np.isfinite(o.torsion):
        raise ValueError(f"torsion must be finite and >= 0, got {o.torsion!r}")
    if not o.mu > 0:
        raise ValueError(f"mu must be > 0, got {o.mu!r}")
    for name in ("torque_scale", "min_distance", "penalty_weight"):
        if not getattr(o, name) >= 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(o, name)!r}")
    if not isinstance(o.exact_solver, SolverOptions):
        raise TypeError(f"exact_solver must be a SolverOptions, got {o.exact_solver!r}")
    if not 0 <= o.exact_phase <= 1:
        raise ValueError(f"exact_phase must be in [0, 1], got {o.exact_phase!r}")
    if not 0 <= o.restart_fraction <= 0.5:
        raise ValueError(f"restart_fraction must be in [0, 0.5], got {o.restart_fraction!r}")


def _initial_contacts(mesh, n_contacts: int, o: SynthesisOptions, region: _Region):
    """Uniform random starts; with a region, contacts inside it where the surface allows."""
    from jaxgws.geometry.sampling import sample_grasps

    if region.kind == "none":
        s = sample_grasps(mesh, n_contacts, o.batch, method="uniform", seed=o.seed)
        return s.contacts, s.faces
    count = max(64 * o.batch * n_contacts, 4096)
    pool = sample_grasps(mesh, 1, count, method="uniform", seed=o.seed)
    pts, fs = pool.contacts[:, 0], pool.faces[:, 0]
    inside = region.holds(pts, 0.0)
    if inside.any():
        pts, fs = pts[inside], fs[inside]
    pick = np.random.default_rng(o.seed).integers(0, len(pts), size=o.batch * n_contacts)
    return pts[pick].reshape(o.batch, n_contacts, 3), fs[pick].reshape(o.batch, n_contacts)


def _starts(mesh, n_contacts: int, o: SynthesisOptions, region: _Region, init, surf, dtype):
    """The starting contacts ``(batch, n, 3)`` and faces ``(batch, n)``, snapped onto ``surf``."""
    if init is None:
        contacts, faces = _initial_contacts(mesh, n_contacts, o, region)
    else:
        contacts = np.asarray(init[0], dtype=np.float64)
        faces = np.asarray(init[1], dtype=np.int64)
        shape = (o.batch, n_contacts)
        if contacts.shape != (*shape, 3) or faces.shape != shape:
            raise ValueError(
                f"init must be contacts {(*shape, 3)} and faces {shape}, "
                f"got {contacts.shape} and {faces.shape}"
            )
    # Snap onto the surface arrays (exact closest point near their faces).
    snap = jax.jit(jax.vmap(jax.vmap(project, in_axes=(0, 0, None)), in_axes=(0, 0, None)))
    proj = snap(jnp.asarray(contacts, dtype), jnp.asarray(faces, jnp.int32), surf)
    return proj.point, proj.face


def default_lr(length: float, steps: int) -> float:
    """Default step (m): ``clip(18 / steps, 0.012, 0.3) * length`` (``0.06 * length`` at 300
    steps): the contacts can travel many characteristic lengths over the run, whatever its
    length."""
    return float(np.clip(18.0 / max(int(steps), 1), 0.012, 0.3)) * float(length)


@functools.lru_cache(maxsize=32)
def default_optimizer(steps: int) -> optax.GradientTransformation:
    """Adam with a unit learning rate cosine-decayed to 5% over ``steps``.

    :func:`optimize` multiplies its updates by the (traced) ``lr``, so changing the mesh or the
    step length does not recompile the loop.
    """
    return optax.adam(optax.cosine_decay_schedule(1.0, max(int(steps), 1), alpha=0.05))


def _loop_setup(o: SynthesisOptions, region: _Region, mesh, surf, lr: float, dtype):
    """The loop's traced parameters and static configuration."""
    model = as_contact_model(o.contact_model)

    def arr(x):
        return jnp.asarray(x, dtype)

    prm = _Params(
        com=arr(mesh.com),
        mu=arr(o.mu),
        torque_scale=arr(o.torque_scale),
        min_distance=arr(o.min_distance),
        region_a=arr(region.a),
        region_b=arr(region.b),
        max_step=surf.edge.astype(dtype),
        lr=arr(lr),
        torsion=arr(o.torsion),
        exact_from=jnp.asarray(o.steps - round(o.exact_phase * o.steps), jnp.int32),
    )
    exact_loss = o.exact_phase > 0
    cfg = _Config(
        norm=as_norm(o.norm),
        normals=o.normals,
        inner_iters=int(o.inner_iters),
        inner_lr=0.02,
        inner_smoothing=0.02,
        penalty_weight=float(o.penalty_weight),
        region_kind=region.kind,
        passes=3,
        reseed_every=int(o.reseed_every),
        reseed_starts=int(o.reseed_starts),
        reseed_iters=40,
        exact_every=int(o.exact_every),
        # Static only for the exact solver's calls; elsewhere the traced torsion carries the model.
        model=model if int(o.exact_every) > 0 or exact_loss else HARD,
        exact_solver=o.exact_solver if exact_loss else None,
    )
    return prm, cfg


def _restart_marks(steps: int, restarts: int, chunk: int) -> list[int]:
    """Steps where the batch restarts: ``restarts + 1`` about equal parts, at multiples of
    ``chunk`` so that every chunk but the last has the same length (one compiled loop)."""
    parts = [round(steps * (i + 1) / (restarts + 1) / chunk) * chunk for i in range(restarts)]
    return sorted({m for m in parts if 0 < m < steps})


def _run(state: _State, o: SynthesisOptions, optimizer, cfg, surf, prm, callback):
    """The whole run in chunks, restarting at the marks; the final state and ``(steps, batch)``
    surrogate values."""
    history, done = [], 0
    marks = _restart_marks(int(o.steps), int(o.restarts), int(o.chunk))
    while done < o.steps:
        if marks and done == marks[0]:
            marks.pop(0)
            state = _restart(state, history[-1][-1], o.restart_fraction, cfg, surf, prm)
        length = min(o.chunk, o.steps - done, (marks[0] if marks else o.steps) - done)
        state, values = _run_chunk(optimizer, cfg, length, state, surf, prm)
        history.append(np.asarray(values))
        done += length
        if callback is not None:
            callback(done, history[-1][-1])
    return state, np.concatenate(history, axis=0)


def _result(mesh, state: _State, history, o: SynthesisOptions, cfg, surf, region: _Region):
    """The :class:`SynthesisResult` of the final state: exact scores and feasibility."""
    normals = jax.jit(jax.vmap(lambda c, f: _normals_of(c, f, surf, cfg.normals)))(
        state.contacts, state.faces
    )
    contacts = np.asarray(state.contacts, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    surrogate = history[-1]
    if o.exact:
        physics = {k: getattr(o, k) for k in ("mu", "torque_scale", "contact_model", "torsion")}
        q = ferrari_canny(contacts, normals, np.asarray(mesh.com), norm=cfg.norm, **physics)
        q = np.asarray(q, dtype=np.float64)
    else:
        q = np.maximum(surrogate, 0.0).astype(np.float64)
    feasible = np.all(region.holds(contacts, 1e-9), axis=-1)
    n = contacts.shape[1]
    if o.min_distance > 0 and n > 1:
        i, j = np.triu_indices(n, 1)
        dist = np.linalg.norm(contacts[:, i] - contacts[:, j], axis=-1)
        feasible &= np.all(dist >= o.min_distance - 1e-9, axis=-1)
    faces = np.asarray(state.faces, dtype=np.int64)
    return SynthesisResult(contacts, normals, faces, q, q > 0, history, surrogate, feasible)


def optimize(
    mesh: Any,
    n_contacts: int,
    options: SynthesisOptions | None = None,
    *,
    optimizer: optax.GradientTransformation | None = None,
    init: tuple[Any, Any] | None = None,
    callback: Callable[[int, np.ndarray], None] | None = None,
    **overrides: Any,
) -> SynthesisResult:
    """Optimise ``batch`` grasps of ``n_contacts`` contacts on ``mesh`` to maximise Q.

    Args:
      mesh: a :class:`jaxgws.geometry.mesh.ObjectMesh` (or anything :func:`jaxgws.geometry.mesh.load_mesh` takes).
      n_contacts: contacts per grasp (>= 2).
      options: :class:`SynthesisOptions`; ``overrides`` replace its fields by name.
      optimizer: an optax transformation applied to the (per-grasp normalised) loss gradient with
        respect to the ``(batch, n, 3)`` contact positions, its updates used as they are (m);
        default :func:`default_optimizer` scaled by ``lr``.
      init: optional starting ``(contacts (batch, n, 3), faces (batch, n))`` on the surface.
      callback: ``callback(done, values)`` after each chunk (progress bars), with the
        ``(batch,)`` surrogate values of the last step.

    Returns:
      :class:`SynthesisResult` (NumPy arrays).
    """
    from jaxgws.geometry.mesh import ObjectMesh, load_mesh

    o = (SynthesisOptions() if options is None else options)._replace(**overrides)
    if not isinstance(mesh, ObjectMesh):
        mesh = load_mesh(mesh)
    as_norm(o.norm)
    check_option("normals", o.normals, NORMAL_MODES)
    as_contact_model(o.contact_model).check_torsion(o.torsion)
    _check(n_contacts, o)
    o = o._replace(**{k: int(getattr(o, k)) for k in ("batch", "steps", "chunk")})
    region, dtype = _as_region(o.region), jnp.result_type(float)
    surf = _surface_cache(mesh)
    contacts, faces = _starts(mesh, int(n_contacts), o, region, init, surf, dtype)
    if optimizer is None:
        optimizer = default_optimizer(o.steps)
        lr = default_lr(mesh.length, o.steps) if o.lr is None else float(o.lr)
    else:
        lr = 1.0
    prm, cfg = _loop_setup(o, region, mesh, surf, lr, dtype)
    key = jax.random.PRNGKey(o.seed)
    z0 = jax.vmap(lambda k: random_starts(k, int(o.directions), dtype))(
        jax.random.split(key, o.batch)
    )
    tracked = jax.vmap(init_track)(z0)
    step = jnp.zeros((), jnp.int32)
    state = _State(contacts, faces, optimizer.init(contacts), tracked, key, step)
    state, history = _run(state, o, optimizer, cfg, surf, prm, callback)
    return _result(mesh, state, history, o, cfg, surf, region)


_SURFACES: dict[int, tuple[Any, SurfaceArrays]] = {}


def _surface_cache(mesh: Any) -> SurfaceArrays:
    """Surface arrays of ``mesh`` in the current default dtype, built once per mesh object."""
    dtype = jnp.result_type(float)
    key = id(mesh)
    hit = _SURFACES.get(key)
    if hit is not None and hit[0] is mesh and hit[1].vertices.dtype == dtype:
        return hit[1]
    surf = surface_arrays(mesh)
    if len(_SURFACES) > 8:
        _SURFACES.clear()
    _SURFACES[key] = (mesh, surf)
    return surf
