"""One compiled step of grasp synthesis, for the whole batch (a ``lax.scan`` of them per chunk).

Each step, for every grasp:

1. refines ``K`` tracked minimising directions of the signed surrogate ``s``
   (:func:`jaxgws.synthesis.surrogate.track`, under ``stop_gradient``); every few steps fresh
   random directions are descended and merged in, and the exact solver's minimiser
   (:func:`jaxgws.solver.solve_direction`) replaces the worst tracked one, since near the boundary
   of force closure descent alone reports small positive values for grasps whose Q is 0;
2. takes the envelope (Danskin) gradient of ``S = s(u*)`` with respect to the contacts, the
   normals following them (:func:`jaxgws.synthesis.surrogate.envelope_value`): ``S = Q`` on
   force-closure grasps and ``S < 0`` otherwise, so grasps outside force closure are pulled in.
   From step ``exact_from`` on (``exact_phase``), force-closure grasps take the exact Q and its
   Danskin gradient from the exact solver instead (:func:`exact_objective`), the surrogate
   staying for the others (Q = 0 there, with no gradient), and skipped while the whole batch is
   force closure;
3. normalises that gradient per grasp, adds the hinge penalties' gradients (``min_distance``,
   ``region``), lets the optax optimiser turn it into an update, clips it to one edge length in
   the tangent plane and walks back onto the surface (:func:`jaxgws.geometry.surface.project`).

Between chunks the worst part of the batch restarts from jittered copies of the best grasps
(:func:`_restart`); the driver (:mod:`jaxgws.synthesis.driver`) runs the chunks.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgws.geometry.surface import SurfaceArrays, face_normal, interpolated_normal, project
from jaxgws.grasp import Grasp
from jaxgws.solver import SolverOptions, quality, solve_direction
from jaxgws.solver.norms import HARD, ContactModel, Norm
from jaxgws.solver.numerics import safe_norm
from jaxgws.solver.xla_options import options_for
from jaxgws.synthesis.surrogate import (
    DescentSettings,
    TrackState,
    descend,
    envelope_value,
    from_direction,
    random_starts,
    surrogate_value,
    to_direction,
    torque_weight,
    track,
)

NORMAL_MODES = ("smooth", "face")


class _Config(NamedTuple):
    """Static options of the jitted loop (hashable)."""

    norm: Norm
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
    model: ContactModel = HARD  # of the exact solver's calls (the traced torsion does the rest)
    exact_solver: SolverOptions | None = None  # of the exact-Q branch (None: no such branch)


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
    exact_from: jax.Array | int = 0  # first step that climbs the exact Q (with ``exact_solver``)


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
        total = total + jnp.sum(jnp.maximum(prm.min_distance - safe_norm(diff), 0.0))
    if cfg.region_kind == "box":
        out = contacts - jnp.clip(contacts, prm.region_a, prm.region_b)
        total = total + jnp.sum(safe_norm(out))
    elif cfg.region_kind == "sphere":
        r = safe_norm(contacts - prm.region_a)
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
    """Per-grasp part of a step: track directions; the surrogate and its tangent gradient."""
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
    u = jax.lax.stop_gradient(to_direction(tstate.z[jnp.argmin(values)], torque_weight(g)))
    value, grad = jax.value_and_grad(_objective)(contacts, faces, u, surf, prm, cfg)
    return tstate, value, _tangent(grad, normals)


def _loss_grad(grad, contacts, normals, prm, cfg):
    """Tangent gradient of the loss ``-S / |grad S| + w * penalty`` of one grasp."""
    gsq = jnp.sum(grad * grad)
    ok = gsq > 0
    grad = jnp.where(ok, grad / jnp.sqrt(jnp.where(ok, gsq, 1.0)), 0.0)
    pen_grad = jax.grad(_penalty)(contacts, prm, cfg)
    return _tangent(-grad + cfg.penalty_weight * pen_grad, normals)


def exact_objective(contacts, faces, surf: SurfaceArrays, prm: _Params, cfg: _Config):
    """Exact Q ``(B,)`` of the batch ``(B, n, 3)``, its force-closure flags ``(B,)`` and its
    tangent (Danskin) gradient ``dQ/dcontacts`` ``(B, n, 3)``, the normals following the contacts.

    The solver's own minimiser and multipliers make the gradient exact at the kinks where ``u*``
    sits, where the surrogate's ``grad h(u)`` at a tracked direction splits a hinged contact's share.
    """

    def total(c):
        normals = jax.vmap(lambda ci, fi: _normals_of(ci, fi, surf, cfg.normals))(c, faces)
        res = quality(
            c,
            normals,
            prm.com,
            mu=prm.mu,
            norm=cfg.norm,
            torque_scale=prm.torque_scale,
            contact_model=cfg.model,
            torsion=prm.torsion,
            options=cfg.exact_solver,
            devices=jax.local_devices()[:1],  # one device: the loop's batch is not sharded
        )
        return jnp.sum(res.q), (res.q, res.force_closure, normals)

    (_, (q, closure, normals)), grad = jax.value_and_grad(total, has_aux=True)(contacts)
    return q, closure, _tangent(grad, jax.lax.stop_gradient(normals))


def _move(contacts, faces, update, normals, surf, prm, cfg):
    """Apply a (tangent-projected, clipped) update to one grasp and walk back onto the surface."""
    update = _tangent(update, normals)
    length = safe_norm(update)[..., None]
    scale = jnp.where(length > prm.max_step, prm.max_step / jnp.maximum(length, prm.max_step), 1.0)
    moved = contacts + scale * update
    proj = jax.vmap(lambda p, f: project(p, f, surf, passes=cfg.passes))(moved, faces)
    return proj.point, proj.face


def _reseed_one(tstate: TrackState, contacts, faces, key, surf, prm, cfg) -> TrackState:
    """Fresh multistart descent for one grasp, merged with the tracked directions (best kept)."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    g = _grasp(contacts, normals, prm)
    settings = DescentSettings(cfg.reseed_iters, 0.1, 1e-3, 0.3, 0.01)
    starts = random_starts(key, cfg.reseed_starts, contacts.dtype)
    fresh, fresh_values = descend(starts, g, norm=cfg.norm, settings=settings)
    scale = torque_weight(g)
    old_values = jax.vmap(lambda z: surrogate_value(to_direction(z, scale), g, cfg.norm))(tstate.z)
    z = jnp.concatenate([tstate.z, fresh], axis=0)
    values = jnp.concatenate([old_values, fresh_values])
    keep = jnp.argsort(values)[: tstate.z.shape[0]]
    # Directions that survive keep their Adam moments; new ones start with fresh moments.
    survived = keep < tstate.z.shape[0]
    return tstate.replace_rows(jnp.where(survived, keep, 0), z[keep], survived, 1e-3)


# Lighter exact-solver settings for the in-loop minimiser and, by default, the exact-Q steps
# (fields absent from SolverOptions skipped).
_LIGHT = {
    "random_directions": 64,
    "screw_axes": 64,
    "screw_starts": 2,
    "random_starts": 2,
    "descent_starts": 4,
    "narrow_starts": 0,
    "polish_candidates": 2,
    "escalation_starts": 0,  # the loop's steps revisit the grasp anyway
}
LOOP_SOLVER = SolverOptions()._replace(
    **{k: v for k, v in _LIGHT.items() if k in SolverOptions._fields}
)


def _inject_exact(tstate: TrackState, contacts, faces, surf, prm, cfg) -> TrackState:
    """Replace the worst tracked direction by the exact solver's minimiser (one grasp)."""
    normals = _normals_of(contacts, faces, surf, cfg.normals)
    g = jax.tree_util.tree_map(jax.lax.stop_gradient, _grasp(contacts, normals, prm))
    options = LOOP_SOLVER
    u = solve_direction(g, cfg.norm, cfg.model, options)
    scale = torque_weight(g)
    values = jax.vmap(lambda z: surrogate_value(to_direction(z, scale), g, cfg.norm))(tstate.z)
    worst = jnp.argmax(values)
    z = tstate.z.at[worst].set(from_direction(u, scale))
    rows = jnp.arange(z.shape[0])
    return tstate.replace_rows(rows, z, rows != worst, 1e-3)


def _make_step(optimizer: optax.GradientTransformation, surf, prm, cfg):
    def inject(state: _State) -> _State:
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

    def surrogate(state: _State) -> tuple[TrackState, jax.Array, jax.Array]:
        """Refreshed tracked directions, the surrogate ``(B,)`` and its gradient ``(B, n, 3)``."""
        state = jax.lax.cond(state.step % cfg.reseed_every == 0, reseed, lambda s: s, state)
        if cfg.exact_every > 0:
            state = jax.lax.cond(
                state.step % cfg.exact_every == cfg.exact_every - 1, inject, lambda s: s, state
            )
        return jax.vmap(_grasp_step, in_axes=(0, 0, 0, None, None, None))(
            state.contacts, state.faces, state.track, surf, prm, cfg
        )

    def solved(state: _State) -> tuple[TrackState, jax.Array, jax.Array]:
        """The exact Q and its gradient on force-closure grasps; outside force closure (Q = 0, no
        gradient) the surrogate, computed only while the batch holds such a grasp (the tracked
        directions wait meanwhile)."""
        q, closure, dq = exact_objective(state.contacts, state.faces, surf, prm, cfg)
        tstate, value, grad = jax.lax.cond(
            jnp.all(closure), lambda s: (s.track, q, dq), surrogate, state
        )
        return tstate, jnp.where(closure, q, value), jnp.where(closure[:, None, None], dq, grad)

    def step(state: _State, _: None) -> tuple[_State, jax.Array]:
        if cfg.exact_solver is None:
            tstate, value, grad = surrogate(state)
        else:  # force-closure grasps climb Q itself from step exact_from on
            tstate, value, grad = jax.lax.cond(
                state.step >= prm.exact_from, solved, surrogate, state
            )
        normals = jax.vmap(lambda c, f: _normals_of(c, f, surf, cfg.normals))(
            state.contacts, state.faces
        )
        loss_grad = jax.vmap(_loss_grad, in_axes=(0, 0, 0, None, None))(
            grad, state.contacts, normals, prm, cfg
        )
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
    # The solver's CPU compile options suit these small vmapped kernels as well.
    return jax.jit(_scan_chunk, static_argnums=(0, 1, 2), compiler_options=options_for(platform))


def _run_chunk(optimizer, cfg: _Config, length: int, state: _State, surf, prm: _Params):
    """``length`` optimiser steps of the whole batch in one compiled scan."""
    program = _chunk_program(jax.default_backend())
    return program(optimizer, cfg, length, state, surf, prm)
