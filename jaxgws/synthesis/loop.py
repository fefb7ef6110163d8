"""Gradient-based grasp synthesis: an optax loop that moves contacts on a mesh to raise Q.

Each of ``batch`` grasps starts from area-uniform random contacts
(:func:`jaxgws.sampling.sample_grasps`), and every step of one ``lax.scan`` under ``jit``:

1. refines ``K`` tracked minimising directions of the signed surrogate ``s`` for the current
   contacts (a few Adam steps each, :func:`jaxgws.surrogate.track`, under ``stop_gradient``);
   every few steps fresh random directions are descended and merged in, and the exact solver's
   minimiser (:func:`jaxgws.quality.solve_direction`) replaces the worst tracked one: near the
   boundary of force closure the minimum over directions is so sharp that descent alone reports
   small positive values for grasps whose Q is 0, and the loop would stall there;
2. takes the envelope (Danskin) gradient of ``S = s(u*)`` at the best tracked direction with
   respect to the contacts (:func:`jaxgws.surrogate.envelope_value`), the normals following them
   (barycentric vertex normals, :func:`jaxgws.surface.interpolated_normal`); ``S = Q`` on force-closure grasps and ``S < 0``
   (minus the distance of the origin to the hull of the cone bases) otherwise, so grasps that start
   outside force closure are pulled into it (:mod:`jaxgws.surrogate`);
3. normalises that gradient per grasp (Q varies over orders of magnitude between and along runs),
   adds the gradients of the optional hinge penalties (``min_distance``, ``region``), projects onto
   each contact's tangent plane, lets the optax optimiser turn it into an update, projects and
   clips the update (one median edge length per step) and walks back onto the surface with an
   exact closest-point query over neighbouring triangles (:func:`jaxgws.surface.project`).

Between chunks, at ``restarts`` evenly spaced steps, the worst quarter of the batch restarts from
jittered copies of the best grasps (:func:`_restart`). At the end every grasp is re-scored with the
exact solver ``jaxgws.quality.ferrari_canny``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgws.grasp import CONTACT_MODELS, NORMS, Grasp, check_option
from jaxgws.solver import SolverOptions, ferrari_canny, solve_direction
from jaxgws.solver.xla_options import options_for
from jaxgws.surface import SurfaceArrays, face_normal, interpolated_normal, project, surface_arrays
from jaxgws.synthesis.surrogate import (
    TrackState,
    descend,
    envelope_value,
    from_direction,
    init_track,
    random_starts,
    surrogate_value,
    to_direction,
    torque_weight,
    track,
)

NORMAL_MODES = ("smooth", "face")


class SynthesisResult(NamedTuple):
    """Optimised grasps (``batch`` grasps of ``n`` contacts), with ``steps`` optimisation steps.

    Attributes:
      contacts: ``(batch, n, 3)`` contact points on the surface (m).
      normals: ``(batch, n, 3)`` unit inward normals at the contacts (as optimised: interpolated
        vertex normals, or face normals with ``normals="face"``).
      faces: ``(batch, n)`` face index of each contact.
      q: ``(batch,)`` Ferrari–Canny Q of the final grasps, re-scored with the exact solver.
      force_closure: ``(batch,)`` bool, whether the final grasp is force closure.
      q_history: ``(steps, batch)`` surrogate ``S`` at the start of each step (``= Q`` up to the
        tracking accuracy on force-closure grasps, ``< 0`` outside force closure); a row that
        ``restarts`` replaced continues from its parent's value.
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


class _Config(NamedTuple):
    """Static options of the jitted loop (hashable)."""

    norm: str
    normals: str
    inner_iters: int
    inner_lr: float
    inner_smoothing: float
    penalty_weight: float
    region_kind: str  # "none", "box", "sphere"
    passes: int
    reseed_every: int
    reseed_starts: int
    reseed_iters: int
    exact_every: int
    soft: bool = False  # soft fingers (torsional friction), for the exact injection


class _Params(NamedTuple):
    """Traced scalars and arrays of the loop."""

    com: jax.Array
    mu: jax.Array
    torque_scale: jax.Array
    min_distance: jax.Array
    region_a: jax.Array
    region_b: jax.Array
    max_step: jax.Array
    lr: jax.Array
    torsion: jax.Array | float = 0.0  # of soft fingers (m); 0 for hard ones


class _State(NamedTuple):
    contacts: jax.Array  # (B, n, 3)
    faces: jax.Array  # (B, n)
    opt_state: Any
    track: TrackState  # leaves (B, K, 6) and (B,)
    key: jax.Array
    step: jax.Array


def _normals_of(contacts: jax.Array, faces: jax.Array, surf: SurfaceArrays, mode: str) -> jax.Array:
    fn = interpolated_normal if mode == "smooth" else face_normal
    return jax.vmap(fn, in_axes=(0, 0, None))(contacts, faces, surf)


def _grasp(contacts: jax.Array, normals: jax.Array, prm: _Params) -> Grasp:
    dtype = contacts.dtype
    return Grasp(
        contacts,
        normals,
        prm.com.astype(dtype),
        prm.mu.astype(dtype),
        prm.torque_scale.astype(dtype),
        jnp.asarray(prm.torsion, dtype),
    )


def _penalty(contacts: jax.Array, prm: _Params, cfg: _Config) -> jax.Array:
    """Hinge penalties (m) of one grasp ``(n, 3)``: pair distances and region violations."""
    n = contacts.shape[0]
    total = jnp.zeros((), contacts.dtype)
    if n > 1:
        i, j = np.triu_indices(n, 1)
        diff = contacts[i] - contacts[j]
        sq = jnp.sum(diff * diff, axis=-1)
        ok = sq > 0
        dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
        total = total + jnp.sum(jnp.maximum(prm.min_distance - dist, 0.0))
    if cfg.region_kind == "box":
        out = contacts - jnp.clip(contacts, prm.region_a, prm.region_b)
        sq = jnp.sum(out * out, axis=-1)
        ok = sq > 0
        total = total + jnp.sum(jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0))
    elif cfg.region_kind == "sphere":
        d = contacts - prm.region_a
        sq = jnp.sum(d * d, axis=-1)
        ok = sq > 0
        r = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
        total = total + jnp.sum(jnp.maximum(r - prm.region_b, 0.0))
    return total


def _objective(
    contacts: jax.Array, faces: jax.Array, u: jax.Array, surf: SurfaceArrays, prm: _Params, cfg
) -> jax.Array:
    """Surrogate ``s(u)`` of one grasp at a fixed direction ``u``, normals following contacts."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    return envelope_value(u, _grasp(contacts, normals, prm), cfg.norm)


def _tangent(x: jax.Array, normals: jax.Array) -> jax.Array:
    return x - jnp.sum(x * normals, axis=-1, keepdims=True) * normals


def _grasp_step(contacts, faces, tstate: TrackState, surf, prm, cfg):
    """Per-grasp part of a step: track directions, surrogate value and search direction."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    g = _grasp(contacts, normals, prm)
    tstate, values = track(
        tstate,
        g,
        norm=cfg.norm,
        iters=cfg.inner_iters,
        lr=cfg.inner_lr,
        smoothing=cfg.inner_smoothing,
    )
    tau = torque_weight(g)
    u = jax.lax.stop_gradient(to_direction(tstate.z[jnp.argmin(values)], tau))
    value, grad = jax.value_and_grad(_objective)(contacts, faces, u, surf, prm, cfg)
    grad = _tangent(grad, normals)
    gsq = jnp.sum(grad * grad)
    ok = gsq > 0
    grad = jnp.where(ok, grad / jnp.sqrt(jnp.where(ok, gsq, 1.0)), 0.0)
    pen_grad = jax.grad(_penalty)(contacts, prm, cfg)
    # Gradient of the loss  -S / |grad S| + w * penalty  (tangent part).
    loss_grad = _tangent(-grad + cfg.penalty_weight * pen_grad, normals)
    return tstate, value, loss_grad, normals


def _move(contacts, faces, update, normals, surf, prm, cfg):
    """Apply a (tangent-projected, clipped) update to one grasp and walk back onto the surface."""
    update = _tangent(update, normals)
    sq = jnp.sum(update * update, axis=-1, keepdims=True)
    ok = sq > 0
    length = jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    scale = jnp.where(length > prm.max_step, prm.max_step / jnp.where(ok, length, 1.0), 1.0)
    moved = contacts + scale * update
    proj = jax.vmap(lambda p, f: project(p, f, surf, passes=cfg.passes))(moved, faces)
    return proj.point, proj.face


def _reseed_one(tstate: TrackState, contacts, faces, key, surf, prm, cfg) -> TrackState:
    """Fresh multistart descent for one grasp, merged with the tracked directions (best kept)."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    g = _grasp(contacts, normals, prm)
    fresh, fresh_values = descend(
        random_starts(key, cfg.reseed_starts, contacts.dtype),
        g,
        norm=cfg.norm,
        iters=cfg.reseed_iters,
        lr=0.1,
        lr_final=1e-3,
        smoothing=0.3,
        smoothing_final=0.01,
    )
    tau = torque_weight(g)
    old_values = jax.vmap(lambda z: surrogate_value(to_direction(z, tau), g, cfg.norm))(tstate.z)
    z = jnp.concatenate([tstate.z, fresh], axis=0)
    values = jnp.concatenate([old_values, fresh_values])
    keep = jnp.argsort(values)[: tstate.z.shape[0]]
    # Directions that survive keep their Adam moments; new ones start with fresh moments.
    survived = keep < tstate.z.shape[0]
    idx = jnp.where(survived, keep, 0)
    m = jnp.where(survived[:, None], tstate.m[idx], 0.0)
    v = jnp.where(survived[:, None], tstate.v[idx], 0.0)
    eta = jnp.where(survived, tstate.eta[idx], 1e-3)
    return TrackState(z[keep], m, v, eta, tstate.count)


# Lighter exact-solver settings for the in-loop minimiser (fields absent from SolverOptions skipped).
_LIGHT = {
    "random_directions": 64,
    "screw_axes": 64,
    "screw_starts": 2,
    "random_starts": 2,
    "descent_starts": 4,
    "polish_candidates": 2,
}
_LIGHT_SOLVER = SolverOptions()._replace(
    **{k: v for k, v in _LIGHT.items() if k in SolverOptions._fields}
)


def _inject_exact(tstate: TrackState, contacts, faces, surf, prm, cfg) -> TrackState:
    """Replace the worst tracked direction by the exact solver's minimiser (one grasp)."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    g = jax.tree_util.tree_map(jax.lax.stop_gradient, _grasp(contacts, normals, prm))
    options = _LIGHT_SOLVER
    u = solve_direction(g, cfg.norm, cfg.soft, options)
    tau = torque_weight(g)
    values = jax.vmap(lambda z: surrogate_value(to_direction(z, tau), g, cfg.norm))(tstate.z)
    worst = jnp.argmax(values)
    z = tstate.z.at[worst].set(from_direction(u, tau))
    m = tstate.m.at[worst].set(0.0)
    v = tstate.v.at[worst].set(0.0)
    eta = tstate.eta.at[worst].set(1e-3)
    return TrackState(z, m, v, eta, tstate.count)


def _make_step(optimizer: optax.GradientTransformation, surf, prm, cfg):
    def exact(state: _State) -> _State:
        tstate = jax.vmap(_inject_exact, in_axes=(0, 0, 0, None, None, None))(
            state.track, state.contacts, state.faces, surf, prm, cfg
        )
        return state._replace(track=tstate)

    def reseed(state: _State) -> _State:
        keys = jax.random.split(jax.random.fold_in(state.key, state.step), state.contacts.shape[0])
        tstate = jax.vmap(_reseed_one, in_axes=(0, 0, 0, 0, None, None, None))(
            state.track, state.contacts, state.faces, keys, surf, prm, cfg
        )
        return state._replace(track=tstate)

    def step(state: _State, _: None) -> tuple[_State, jax.Array]:
        state = jax.lax.cond(state.step % cfg.reseed_every == 0, reseed, lambda s: s, state)
        if cfg.exact_every > 0:
            state = jax.lax.cond(
                state.step % cfg.exact_every == cfg.exact_every - 1, exact, lambda s: s, state
            )
        tstate, value, loss_grad, normals = jax.vmap(
            _grasp_step, in_axes=(0, 0, 0, None, None, None)
        )(state.contacts, state.faces, state.track, surf, prm, cfg)
        updates, opt_state = optimizer.update(loss_grad, state.opt_state, state.contacts)
        updates = jax.tree_util.tree_map(lambda x: prm.lr * x, updates)
        contacts, faces = jax.vmap(_move, in_axes=(0, 0, 0, 0, None, None, None))(
            state.contacts, state.faces, updates, normals, surf, prm, cfg
        )
        return _State(contacts, faces, opt_state, tstate, state.key, state.step + 1), value

    return step


@functools.partial(jax.jit, static_argnums=(3,))
def _jitter(contacts, faces, key, cfg: _Config, surf, prm: _Params):
    """Contacts ``(k, n, 3)`` moved by one step length in random tangent directions, on the mesh."""
    normals = jax.vmap(lambda c, f: _normals_of(c, f, surf, cfg.normals))(contacts, faces)
    kick = prm.max_step * jax.random.normal(key, contacts.shape, contacts.dtype)
    return jax.vmap(_move, in_axes=(0, 0, 0, 0, None, None, None))(
        contacts, faces, kick, normals, surf, prm, cfg
    )


def _restart(state: _State, values: np.ndarray, fraction: float, cfg, surf, prm) -> _State:
    """Replace the worst ``fraction`` of the batch by jittered copies of the best grasps.

    Gradient ascent of Q ends in the local maximum of its start's basin, and most uniform starts lie
    in poor basins. A clone takes its parent's contacts (moved by one step), tracked directions and
    optimiser moments, and goes on climbing from there: the batch's budget moves from hopeless
    starts to the promising ones (the resampling step of a particle method).
    """
    batch = values.shape[0]
    count = min(int(fraction * batch), batch // 2)
    if count == 0:
        return state
    order = np.argsort(values, kind="stable")
    worst, best = order[:count], order[::-1][:count]
    source = np.arange(batch)
    source[worst] = best

    def take(x):
        return x[source] if np.ndim(x) >= 1 and np.shape(x)[0] == batch else x

    # A stream of its own: the key the loop folds per step stays as it is for the other grasps.
    sub = jax.random.fold_in(jax.random.fold_in(state.key, 0x5EED), state.step)
    rows = jnp.asarray(worst)
    moved, faces = _jitter(state.contacts[best], state.faces[best], sub, cfg, surf, prm)
    return state._replace(
        contacts=state.contacts.at[rows].set(moved),
        faces=state.faces.at[rows].set(faces),
        opt_state=jax.tree_util.tree_map(take, state.opt_state),
        track=jax.tree_util.tree_map(take, state.track),
    )


def _scan_chunk(optimizer, cfg: _Config, length: int, state: _State, surf, prm: _Params):
    step = _make_step(optimizer, surf, prm, cfg)
    return jax.lax.scan(step, state, None, length=length)


@functools.cache
def _chunk_program(platform: str):
    # The solver's CPU compile options suit these small vmapped kernels as well: 1.5x faster
    # steps on CPU (256 banana grasps, 60 steps: 4.5 s against 7.0 s).
    return jax.jit(_scan_chunk, static_argnums=(0, 1, 2), compiler_options=options_for(platform))


def _run_chunk(optimizer, cfg: _Config, length: int, state: _State, surf, prm: _Params):
    """``length`` optimiser steps of the whole batch in one compiled scan."""
    program = _chunk_program(jax.default_backend())
    return program(optimizer, cfg, length, state, surf, prm)


def _as_region(region: Any, dtype: Any) -> tuple[str, np.ndarray, np.ndarray]:
    if region is None:
        return "none", np.zeros(3), np.zeros(())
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
        return "box", a, b
    if b.shape == () and np.isfinite(b) and b > 0:
        return "sphere", a, b
    raise ValueError(f"region: second entry must be hi (3,) or a radius > 0, got {region[1]!r}")


def _in_region(points: np.ndarray, kind: str, a: np.ndarray, b: np.ndarray, tol: float):
    if kind == "box":
        return np.all((points >= a - tol) & (points <= b + tol), axis=-1)
    if kind == "sphere":
        return np.linalg.norm(points - a, axis=-1) <= b + tol
    return np.ones(points.shape[:-1], dtype=bool)


def _initial_contacts(mesh, n_contacts, batch, seed, kind, a, b):
    """Uniform random starts; with a region, contacts inside it where the surface allows."""
    from jaxgws.sampling import sample_grasps

    if kind == "none":
        s = sample_grasps(mesh, n_contacts, batch, method="uniform", seed=seed)
        return s.contacts, s.faces
    pool = sample_grasps(mesh, 1, max(64 * batch * n_contacts, 4096), method="uniform", seed=seed)
    pts, fs = pool.contacts[:, 0], pool.faces[:, 0]
    inside = _in_region(pts, kind, a, b, 0.0)
    if inside.any():
        pts, fs = pts[inside], fs[inside]
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(pts), size=batch * n_contacts)
    return pts[pick].reshape(batch, n_contacts, 3), fs[pick].reshape(batch, n_contacts)


def default_lr(length: float, steps: int) -> float:
    """Default step (m): ``clip(18 / steps, 0.012, 0.3) * length`` (``0.06 * length`` at 300 steps).

    The contacts can travel many characteristic lengths over the run, whatever its length. Measured
    at batch 256 x 300 steps (mu = 0.3): against the earlier ``0.01 * length``, the median final Q
    rose on the banana (0.0074 -> 0.0076), drill (0.0220 -> 0.0324) and cleanser (0.0469 -> 0.0548),
    and more grasps ended force closure (97 %, 99.6 %, 100 %).
    """
    return float(np.clip(18.0 / max(int(steps), 1), 0.012, 0.3)) * float(length)


@functools.lru_cache(maxsize=32)
def default_optimizer(steps: int) -> optax.GradientTransformation:
    """Adam with a unit learning rate cosine-decayed to 5% over ``steps``.

    :func:`optimize` multiplies its updates by the (traced) ``lr``, so changing the mesh or the
    step length does not recompile the loop.
    """
    return optax.adam(optax.cosine_decay_schedule(1.0, max(int(steps), 1), alpha=0.05))


def optimize(
    mesh: Any,
    n_contacts: int,
    *,
    batch: int = 256,
    steps: int = 300,
    mu: float = 0.3,
    norm: str = "linf",
    optimizer: optax.GradientTransformation | None = None,
    lr: float | None = None,
    seed: int = 0,
    torque_scale: float = 1.0,
    contact_model: str = "hard",
    torsion: float = 0.0,
    min_distance: float = 0.0,
    region: tuple[Any, Any] | None = None,
    penalty_weight: float = 2.0,
    normals: str = "smooth",
    directions: int = 8,
    inner_iters: int = 4,
    reseed_every: int = 5,
    reseed_starts: int = 16,
    exact_every: int = 4,
    init: tuple[Any, Any] | None = None,
    restarts: int = 8,
    restart_fraction: float = 0.25,
    chunk: int = 20,
    callback: Callable[[int, np.ndarray], None] | None = None,
    exact: bool = True,
) -> SynthesisResult:
    """Optimise ``batch`` grasps of ``n_contacts`` contacts on ``mesh`` to maximise Q.

    Args:
      mesh: a :class:`jaxgws.mesh.ObjectMesh` (or anything :func:`jaxgws.mesh.load_mesh` takes).
      n_contacts: contacts per grasp (>= 2).
      batch, steps: grasps optimised in parallel and optimisation steps.
      mu, norm, torque_scale: friction coefficient, ``"linf"`` or ``"l1"``, torque scale (1/m).
      contact_model, torsion: ``"hard"`` or ``"soft"`` fingers, and the torsional coefficient
        gamma (m) of soft ones (as in :func:`jaxgws.quality.quality`).
      optimizer: an optax transformation applied to the (per-grasp normalised) loss gradient with
        respect to the ``(batch, n, 3)`` contact positions, its updates used as they are (m);
        default :func:`default_optimizer` scaled by ``lr``.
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
        directions per grasp are descended (40 steps) and the best of old and new are kept, so the
        optimiser cannot exploit a minimiser that the tracked directions lost.
      exact_every: every ``exact_every`` steps the exact solver's minimiser
        (``jaxgws.quality.solve_direction``, light options) replaces the worst tracked direction;
        0 turns this off. Near the boundary of force closure the minimum is so sharp that descent
        alone reports small positive values for grasps that are not force closure.
      init: optional starting ``(contacts (batch, n, 3), faces (batch, n))`` on the surface.
      restarts, restart_fraction: at ``restarts`` evenly spaced steps, the worst
        ``restart_fraction`` of the batch (by the current surrogate) is replaced by copies of the
        best grasps, moved by one step length, which go on climbing (0 turns this off; the
        batch then holds ``batch`` independent runs). Raises the median final Q at the price of
        diversity: clones end near their parents' local maxima.
      chunk: steps per jitted ``lax.scan`` call; ``callback(done, values)`` runs after each chunk
        (progress bars) with the ``(batch,)`` surrogate values of the last step.
      exact: re-score the final grasps with ``jaxgws.quality.ferrari_canny`` (else ``q`` is the
        surrogate clipped at 0).

    Returns:
      :class:`SynthesisResult` (NumPy arrays).
    """
    from jaxgws.mesh import ObjectMesh, load_mesh

    if not isinstance(mesh, ObjectMesh):
        mesh = load_mesh(mesh)
    norm = check_option("norm", norm, NORMS)
    normals = check_option("normals", normals, NORMAL_MODES)
    soft = check_option("contact_model", contact_model, CONTACT_MODELS) == "soft"
    if not torsion >= 0 or not np.isfinite(torsion):
        raise ValueError(f"torsion must be finite and >= 0, got {torsion!r}")
    if not soft and torsion != 0:
        raise ValueError("torsion is used by contact_model='soft' only; set contact_model='soft'")
    for name, val, low in (
        ("n_contacts", n_contacts, 2),
        ("batch", batch, 1),
        ("steps", steps, 1),
        ("directions", directions, 1),
        ("inner_iters", inner_iters, 1),
        ("chunk", chunk, 1),
        ("reseed_every", reseed_every, 1),
        ("reseed_starts", reseed_starts, 1),
        ("exact_every", exact_every, 0),
        ("restarts", restarts, 0),
    ):
        if int(val) != val or val < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {val!r}")
    if not mu > 0:
        raise ValueError(f"mu must be > 0, got {mu!r}")
    if not torque_scale >= 0:
        raise ValueError(f"torque_scale must be >= 0, got {torque_scale!r}")
    if not min_distance >= 0:
        raise ValueError(f"min_distance must be >= 0, got {min_distance!r}")
    if not penalty_weight >= 0:
        raise ValueError(f"penalty_weight must be >= 0, got {penalty_weight!r}")
    if not 0 <= restart_fraction <= 0.5:
        raise ValueError(f"restart_fraction must be in [0, 0.5], got {restart_fraction!r}")
    n_contacts, batch, steps, chunk = int(n_contacts), int(batch), int(steps), int(chunk)
    dtype = jnp.result_type(float)
    kind, ra, rb = _as_region(region, dtype)

    surf = _surface_cache(mesh)
    if init is None:
        contacts0, faces0 = _initial_contacts(mesh, n_contacts, batch, seed, kind, ra, rb)
    else:
        contacts0 = np.asarray(init[0], dtype=np.float64)
        faces0 = np.asarray(init[1], dtype=np.int64)
        if contacts0.shape != (batch, n_contacts, 3) or faces0.shape != (batch, n_contacts):
            raise ValueError(
                f"init must be contacts {(batch, n_contacts, 3)} and faces {(batch, n_contacts)}, "
                f"got {contacts0.shape} and {faces0.shape}"
            )
    # Snap the starts onto the surface arrays (exact closest point near their faces).
    contacts = jnp.asarray(contacts0, dtype)
    faces = jnp.asarray(faces0, jnp.int32)
    proj = jax.jit(jax.vmap(jax.vmap(project, in_axes=(0, 0, None)), in_axes=(0, 0, None)))(
        contacts, faces, surf
    )
    contacts, faces = proj.point, proj.face

    if optimizer is None:
        optimizer = default_optimizer(steps)
        scale = default_lr(mesh.length, steps) if lr is None else float(lr)
    else:
        scale = 1.0
    prm = _Params(
        com=jnp.asarray(mesh.com, dtype),
        mu=jnp.asarray(mu, dtype),
        torque_scale=jnp.asarray(torque_scale, dtype),
        min_distance=jnp.asarray(min_distance, dtype),
        region_a=jnp.asarray(ra, dtype),
        region_b=jnp.asarray(rb, dtype),
        max_step=surf.edge.astype(dtype),
        lr=jnp.asarray(scale, dtype),
        torsion=jnp.asarray(torsion, dtype),
    )
    cfg = _Config(
        norm=norm,
        normals=normals,
        inner_iters=int(inner_iters),
        inner_lr=0.02,
        inner_smoothing=0.02,
        penalty_weight=float(penalty_weight),
        region_kind=kind,
        passes=3,
        reseed_every=int(reseed_every),
        reseed_starts=int(reseed_starts),
        reseed_iters=40,
        exact_every=int(exact_every),
        # Static only for the exact injection; elsewhere the traced torsion carries the model.
        soft=soft and int(exact_every) > 0,
    )

    key = jax.random.PRNGKey(seed)
    z0 = jax.vmap(lambda k: random_starts(k, int(directions), dtype))(jax.random.split(key, batch))
    tstate = jax.vmap(init_track)(z0)
    state = _State(contacts, faces, optimizer.init(contacts), tstate, key, jnp.zeros((), jnp.int32))

    history = []
    done = 0
    # Restart points split the run into restarts + 1 about equal parts, at multiples of chunk so that
    # every chunk but the last has the same length (one compiled loop).
    parts = [round(steps * (i + 1) / (restarts + 1) / chunk) * chunk for i in range(int(restarts))]
    marks = sorted({m for m in parts if 0 < m < steps})
    while done < steps:
        if marks and done == marks[0]:
            marks.pop(0)
            state = _restart(state, history[-1][-1], restart_fraction, cfg, surf, prm)
        length = min(chunk, steps - done, (marks[0] if marks else steps) - done)
        state, values = _run_chunk(optimizer, cfg, length, state, surf, prm)
        history.append(np.asarray(values))
        done += length
        if callback is not None:
            callback(done, history[-1][-1])

    contacts, faces = state.contacts, state.faces
    final_normals = jax.jit(jax.vmap(lambda c, f: _normals_of(c, f, surf, cfg.normals)))(
        contacts, faces
    )
    history = np.concatenate(history, axis=0)
    surrogate = history[-1]
    c_np = np.asarray(contacts, dtype=np.float64)
    n_np = np.asarray(final_normals, dtype=np.float64)
    if exact:
        q = np.asarray(
            ferrari_canny(
                c_np,
                n_np,
                np.asarray(mesh.com),
                mu=mu,
                norm=norm,
                torque_scale=torque_scale,
                contact_model=contact_model,
                torsion=torsion,
            )
        )
    else:
        q = np.maximum(surrogate, 0.0)
    feasible = np.ones(batch, dtype=bool)
    if min_distance > 0 and n_contacts > 1:
        i, j = np.triu_indices(n_contacts, 1)
        dist = np.linalg.norm(c_np[:, i] - c_np[:, j], axis=-1)
        feasible &= np.all(dist >= min_distance - 1e-9, axis=-1)
    if kind != "none":
        feasible &= np.all(_in_region(c_np, kind, ra, rb, 1e-9), axis=-1)
    return SynthesisResult(
        contacts=c_np,
        normals=n_np,
        faces=np.asarray(faces, dtype=np.int64),
        q=np.asarray(q, dtype=np.float64),
        force_closure=np.asarray(q) > 0,
        q_history=history,
        surrogate=surrogate,
        feasible=feasible,
    )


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
