"""Hand-level grasp synthesis: optax over wrist poses and joints, exact Q in the energy.

Each of ``batch * starts`` hands starts open, from a random direction around the object, its
grasp centre (the mean of its contact geoms) just inside the object's extreme point along that
direction and its approach axis pointing in. One jitted ``lax.scan`` then minimises, per hand,

    E = -w_q S + w_d sum_i |d_i| + w_p sum_s max(0, r_s - phi(c_s))

- ``S``: exact Q of the contacts (the object's nearest surface points to the contact geoms, the
  mesh's inward normals there) in its signed form (:func:`jaxgws.synthesis.surrogate.envelope_value` at the
  exact solver's minimising direction, recomputed every ``exact_every`` steps): ``= Q`` inside
  force closure, ``<= 0`` outside, with the envelope gradient; the energy
  :data:`~jaxgws.hands.energy.FRICTIONLESS` uses DexGraspNet's ``-|| sum_i (n_i, lam r_i x n_i) ||``
  (unit normal forces) in its place. With ``exact_phase < 1`` the exact-Q energy uses that
  frictionless term in the steps before its exact phase (the last ``exact_phase`` share of the
  steps), and ``balance`` times it beside Q in the exact phase;
- ``d_i``: signed gap between contact geom ``i`` and the surface (:mod:`jaxgws.hands.field`);
- the last term: penetration of the spheres covering every collision geom of the hand.

Joints are ``low + (high - low) * sigmoid(theta)`` (always within their ranges), the wrist
rotation a free quaternion normalised in the kinematics. Gradients flow from ``S`` through the
contacts and the kinematics to the wrist pose and the joints. At the end every hand is re-scored
exactly: nearest points by exact point-triangle queries, Q by :func:`jaxgws.ferrari_canny`,
and the best of each ``starts`` consecutive hands by :func:`rank_key` is returned.
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgws.grasp import Grasp
from jaxgws.hands.energy import (
    EXACT_Q,
    Energy,
    energy_of,
    frictionless_residual,
    frictionless_term,
)
from jaxgws.hands.field import (
    Corners,
    Field,
    build_field,
    corners,
    exact_query,
    query,
    query_distance,
)
from jaxgws.hands.kinematics import (
    HandPose,
    body_spheres,
    check_pose,
    contact_spheres,
    forward,
    geom_frames,
    sphere_centres,
)
from jaxgws.hands.model import Hand, Spheres
from jaxgws.solver import SolverOptions, ferrari_canny, solve_direction
from jaxgws.solver.norms import LINF, SOFT
from jaxgws.solver.xla_options import options_for
from jaxgws.synthesis.surrogate import envelope_value


class HandSynthesisOptions(NamedTuple):
    """Options of :func:`synthesize` (hashable).

    Attributes:
      steps: optimisation steps.
      lr: Adam learning rate (wrist position in cm, quaternion, joint logits).
      exact_every: steps between exact-solver directions (1: every step).
      exact_phase: share of the final steps whose quality term is the exact Q (``exact_q``
        energy); the steps before it use the frictionless term, which brings the contacts into
        a balanced configuration cheaply, and skip the exact solver (1: exact Q throughout).
      balance: weight of the frictionless term kept beside the exact Q in the exact phase (the
        hold test's squeeze presses every contact alike: unbalanced normals push the object).
      mu: friction coefficient of Q.
      torque_scale: lam (1/m); None: ``1 / mesh.length``.
      w_q, w_distance, w_penetration: energy weights (distances in m) at the first step.
      ramp: the distance and penetration weights grow linearly to ``(1 + ramp)`` times theirs by
        the last step (contacts first find a good grasp, then settle onto the surface).
      init_depth: how deep (m) the grasp centre starts inside the object's extreme point.
      nodes: grid nodes per axis of the object's distance field.
      starts: starting poses optimised per returned grasp; the one whose re-scored pose is
        best by the energy's own quality term is kept (:func:`rank_key`: Q, then the
        frictionless residual, for ``exact_q``; the residual for ``frictionless``; poses
        penetrating more than ``max_penetration_m`` last). The loop's cost per returned grasp
        grows about ``starts``-fold.
      max_penetration_m: deepest penetration (m) of a candidate ranked by its quality.
      patch_width: a contact geom covered by several spheres (a pad) contacts at the centre of
        its patch: its spheres' nearest points and normals averaged with weights
        ``exp(-(gap - smallest gap) / patch_width)`` (m), in the loop and the re-scoring.
    """

    steps: int = 300
    lr: float = 0.05
    exact_every: int = 20
    exact_phase: float = 0.3
    balance: float = 1.0
    mu: float = 0.5
    torque_scale: float | None = None
    w_q: float = 10.0
    w_distance: float = 100.0
    w_penetration: float = 300.0
    ramp: float = 9.0
    init_depth: float = 0.02
    nodes: int = 56
    starts: int = 4
    max_penetration_m: float = 0.002
    patch_width: float = 0.002


class HandSynthesisResult(NamedTuple):
    """Grasps of ``B`` hands with ``n`` contacts.

    Attributes:
      poses: :class:`HandPose` with batch ``(B,)``.
      contacts: ``(B, n, 3)`` object surface points nearest the contact geoms (m).
      normals: ``(B, n, 3)`` inward unit normals there.
      q: ``(B,)`` exact Ferrari-Canny Q (L-inf, re-scored).
      force_closure: ``(B,)`` bool, ``q > 0``.
      penetration_m: ``(B,)`` deepest penetration of the hand's covering spheres (m).
      distance_m: ``(B,)`` largest gap between a contact geom and the surface (m; < 0: pressed in).
      wall_s: wall time of the whole call (s).
    """

    poses: HandPose
    contacts: np.ndarray
    normals: np.ndarray
    q: np.ndarray
    force_closure: np.ndarray
    penetration_m: np.ndarray
    distance_m: np.ndarray
    wall_s: float


class _Static(NamedTuple):
    """Arrays of one hand and object, closed over by the jitted step."""

    low: jax.Array
    high: jax.Array
    contact_index: jax.Array  # (n, k) rows of contact spheres per contact geom (repeats pad)
    contact_valid: jax.Array  # (n, k) False on the padding repeats
    patch_width: jax.Array  # (), m
    contact_radius: jax.Array  # (Sc,)
    shared: jax.Array  # (Sk,) contact spheres that are also body spheres (queried once)
    rest: Spheres  # the body spheres not among them
    com: jax.Array
    mu: jax.Array
    lam: jax.Array
    torsion: jax.Array


class _Params(NamedTuple):
    pos_cm: jax.Array  # (B, 3)
    quat: jax.Array  # (B, 4)
    theta: jax.Array  # (B, J)


def _pose(prm: _Params, st: _Static) -> HandPose:
    joints = st.low + (st.high - st.low) * jax.nn.sigmoid(prm.theta)
    return HandPose(0.01 * prm.pos_cm, prm.quat, joints)


def _contact_rows(hand: Hand) -> list[np.ndarray]:
    owner = np.asarray(hand.contact_spheres.geom)
    return [np.flatnonzero(owner == i) for i in range(len(hand.contact_geoms))]


def _contact_index(hand: Hand) -> np.ndarray:
    rows = _contact_rows(hand)
    width = max(len(r) for r in rows)
    return np.stack([np.concatenate([r, np.full(width - len(r), r[-1])]) for r in rows])


def _contact_valid(hand: Hand) -> np.ndarray:
    rows = _contact_rows(hand)
    width = max(len(r) for r in rows)
    return np.arange(width)[None, :] < np.array([len(r) for r in rows])[:, None]


def patch_centres(points, normals, gaps, valid, width):
    """Point and unit normal of each contact geom from its covering spheres' nearest points.

    ``points``, ``normals`` ``(..., n, k, 3)``, ``gaps`` ``(..., n, k)``, ``valid`` ``(n, k)``:
    weights ``exp(-(gap - smallest gap) / width)`` over the valid spheres, so a pad lying on a
    face contacts at the middle of the patch it touches, not at whichever sphere is nearest.
    """
    gaps = jnp.where(valid, gaps, jnp.inf)
    excess = gaps - jnp.min(gaps, axis=-1, keepdims=True)
    w = jnp.where(valid, jnp.exp(-jnp.where(valid, excess, 0.0) / jnp.maximum(width, 1e-12)), 0.0)
    w = w / jnp.sum(w, axis=-1, keepdims=True)
    point = jnp.sum(w[..., None] * points, axis=-2)
    normal = jnp.sum(w[..., None] * normals, axis=-2)
    nsq = jnp.sum(normal * normal, axis=-1, keepdims=True)
    return point, normal / jnp.sqrt(jnp.where(nsq > 0, nsq, 1.0))


class _Grids(NamedTuple):
    """The object's field as the loop queries it: all channels, and the distance alone."""

    full: Corners
    distance: Corners


def _grids(field: Field) -> _Grids:
    return _Grids(corners(field), corners(field, channels=1))


def _shared_spheres(hand: Hand) -> tuple[np.ndarray, np.ndarray]:
    """Contact spheres that are body spheres too, and the body spheres that are not among them.

    A contact geom's covering spheres are usually also in ``hand.body_spheres`` (same geom,
    centre and radius): their distances come from the contact query, not a second one.
    """
    cs, bs = hand.contact_spheres, hand.body_spheres
    geom = np.asarray(hand.contact_geoms)[cs.geom]
    shared, dropped = [], []
    for s in range(len(bs.radius)):
        same = np.flatnonzero(
            (geom == bs.geom[s])
            & np.all(np.abs(cs.centre - bs.centre[s]) < 1e-12, axis=1)
            & (np.abs(cs.radius - bs.radius[s]) < 1e-12)
        )
        if len(same):
            shared.append(same[0])
            dropped.append(s)
    return np.asarray(shared, np.int64), np.setdiff1d(np.arange(len(bs.radius)), dropped)


def _contacts_of(hand: Hand, pose: HandPose, field: Field | _Grids, st: _Static):
    """Contacts ``(n, 3)``, inward normals ``(n, 3)``, gaps ``(n,)`` and penetrations ``(Sb,)``
    (the penetrations in the order shared contact spheres, then the rest)."""
    full, distance = (field, field) if isinstance(field, Field) else field
    frames = geom_frames(hand, pose)
    near = query(full, contact_spheres(hand, frames))
    gaps = (near.distance - st.contact_radius)[st.contact_index]
    point, normal = patch_centres(
        near.point[st.contact_index],
        near.normal[st.contact_index],
        gaps,
        st.contact_valid,
        st.patch_width,
    )
    rest = query_distance(distance, sphere_centres(frames, st.rest))  # needs no normals
    pen = jnp.concatenate(
        [
            jnp.maximum(st.contact_radius[st.shared] - near.distance[st.shared], 0.0),
            jnp.maximum(st.rest.radius - rest, 0.0),
        ]
    )
    return point, normal, jnp.min(gaps, axis=1), pen


def _grasp(contacts: jax.Array, normals: jax.Array, st: _Static) -> Grasp:
    return Grasp(contacts, normals, st.com, st.mu, st.lam, st.torsion)


def _penalised(score, gaps, pen, grow, opts: HandSynthesisOptions):
    """``-w_q score`` plus the growing distance and penetration terms; aux (score, deepest pen)."""
    total = (
        -opts.w_q * score
        + grow * opts.w_distance * jnp.sum(jnp.abs(gaps))
        + grow * opts.w_penetration * jnp.sum(pen)
    )
    return total, (score, jnp.max(pen))


def _energy_frictionless(prm: _Params, grow, hand: Hand, field: Field | _Grids, st: _Static, opts):
    """One hand's energy with the frictionless quality term (no exact solver traced)."""
    contacts, normals, gaps, pen = _contacts_of(hand, _pose(prm, st), field, st)
    return _penalised(frictionless_term(_grasp(contacts, normals, st)), gaps, pen, grow, opts)


def _energy_exact(prm: _Params, u, grow, hand: Hand, field: Field | _Grids, st: _Static, opts):
    """One hand's energy with the exact Q's envelope at direction ``u`` plus ``balance`` F."""
    contacts, normals, gaps, pen = _contacts_of(hand, _pose(prm, st), field, st)
    g = _grasp(contacts, normals, st)
    score = envelope_value(u, g, LINF) + opts.balance * frictionless_term(g)
    return _penalised(score, gaps, pen, grow, opts)


# In-loop exact solver: fewer seeds and descents than the scoring defaults.
_LOOP_SOLVER = SolverOptions(
    random_directions=64,
    screw_axes=64,
    screw_starts=2,
    random_starts=2,
    descent_starts=4,
    polish_candidates=2,
    escalation_starts=0,
)


def _directions(prm: _Params, hand: Hand, field: Field | _Grids, st: _Static) -> jax.Array:
    def one(p):
        contacts, normals, _, _ = _contacts_of(hand, _pose(p, st), field, st)
        g = jax.lax.stop_gradient(_grasp(contacts, normals, st))
        return solve_direction(g, LINF, hand.contact_model, _LOOP_SOLVER)

    return jax.vmap(one)(prm)


def _make_run(hand: Hand, optimizer, cfg):
    opts, energy = cfg
    first_exact = energy.first_exact(opts)
    any_exact = first_exact < opts.steps  # else neither the solver nor the envelope is traced

    def batch_energy(prm, u, grow, field, st, exact: bool):
        if exact:
            e, aux = jax.vmap(lambda p, v: _energy_exact(p, v, grow, hand, field, st, opts))(prm, u)
        else:
            e, aux = jax.vmap(lambda p: _energy_frictionless(p, grow, hand, field, st, opts))(prm)
        return jnp.sum(e), (e, aux)

    def step(carry, index):
        prm, opt_state, u, field, st = carry
        exact = index >= first_exact
        if any_exact:
            u = jax.lax.cond(
                exact & ((index - first_exact) % opts.exact_every == 0),
                lambda: _directions(prm, hand, field, st),
                lambda: u,
            )
        grow = 1.0 + opts.ramp * index / max(opts.steps - 1, 1)
        value_grad = jax.value_and_grad(batch_energy, has_aux=True)
        if 0 < first_exact < opts.steps:  # both phases: frictionless steps skip the envelope
            (_, (e, aux)), grad = jax.lax.cond(
                exact,
                lambda: value_grad(prm, u, grow, field, st, True),
                lambda: value_grad(prm, u, grow, field, st, False),
            )
        else:
            (_, (e, aux)), grad = value_grad(prm, u, grow, field, st, any_exact)
        updates, opt_state = optimizer.update(grad, opt_state, prm)
        prm = optax.apply_updates(prm, updates)
        return (prm, opt_state, u, field, st), e  # each hand's energy per step

    def run(prm, field, st):
        opt_state = optimizer.init(prm)
        u = jnp.zeros(prm.pos_cm.shape[:1] + (6,), prm.pos_cm.dtype).at[:, 0].set(1.0)
        grids = _grids(field)  # once per call: every step's queries gather from it
        carry, trace = jax.lax.scan(step, (prm, opt_state, u, grids, st), jnp.arange(opts.steps))
        return carry[0], trace

    # The solver's CPU compile options: its tiny batched products off XLA's thread pool make the
    # loop about 0.7x the CPU time (benchmarks/results/hand_loop_profile.md).
    return jax.jit(run, compiler_options=options_for(jax.default_backend()))


_RUNS: dict[tuple, Any] = {}


def _run_for(hand: Hand, opts: HandSynthesisOptions, energy: Energy):
    """The jitted loop of one hand, options and energy (kept: a new object reuses its program)."""
    key = (hand.xml_path, hand.contact_names, hand.contact_model, hand.torsion, opts, energy)
    if key not in _RUNS:
        lr = optax.cosine_decay_schedule(opts.lr, max(opts.steps, 1), alpha=0.2)
        _RUNS[key] = _make_run(hand, optax.adam(lr), (opts, energy))
    return _RUNS[key]


def _spread(prm: _Params) -> _Params:
    """``prm`` split along the hands over the local devices where there are several and they
    divide the batch, else as it is.

    Every hand's steps are its own, so the loop then runs data parallel with no collective (on
    2 CPU devices: 0.6x the wall time of one, ``benchmarks/results/hand_loop_profile.md``).
    """
    devices = jax.local_devices()
    if len(devices) < 2 or prm.pos_cm.shape[0] % len(devices):
        return prm
    from jaxgws.solver.sharding import batch_sharding

    return jax.device_put(prm, batch_sharding(devices))


def _rotation_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) of the shortest rotation taking unit ``a`` onto unit ``b`` (rows)."""
    w = 1.0 + np.einsum("ij,ij->i", a, b)
    xyz = np.cross(a, b)
    flip = w < 1e-8
    # Opposite vectors: half a turn about any axis normal to a.
    perp = np.cross(a, np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    q = np.concatenate([w[:, None], xyz], axis=1)
    q[flip] = np.concatenate([np.zeros((flip.sum(), 1)), perp[flip]], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=1,
    )


def _qrot(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate rows ``v`` (B, 3) by quaternions ``q`` (B, 4)."""
    qv = np.concatenate([np.zeros((len(v), 1)), v], axis=1)
    conj = q * np.array([1.0, -1, -1, -1])
    return _qmul(_qmul(q, qv), conj)[:, 1:]


def hand_axes(hand: Hand) -> tuple[np.ndarray, np.ndarray]:
    """Grasp centre ``(3,)`` (mean contact geom, open hand) and approach axis, hand root frame.

    The approach axis points from the root origin to the grasp centre, except for the bundled
    Allegro hand, whose palm faces +x.
    """
    # The hand's cached jitted kinematics (a fresh jit here would recompile on every call).
    frames = forward(hand, HandPose(np.zeros(3), np.array([1.0, 0, 0, 0]), hand.default_open))
    centre = np.asarray(frames.pos)[list(hand.contact_geoms)].mean(axis=0)
    if hand.name == "allegro":
        return centre, np.array([1.0, 0.0, 0.0])
    norm = np.linalg.norm(centre)
    axis = centre / norm if norm > 1e-9 else np.array([0.0, 0.0, 1.0])
    return centre, axis


def initial_poses(hand: Hand, mesh: Any, count: int, seed: int, depth: float) -> HandPose:
    """Open hands around ``mesh``: random approach directions, random roll about them (NumPy)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(count, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    vertices = np.asarray(mesh.vertices)
    extreme = vertices[np.argmax(d @ (vertices - mesh.com).T, axis=1)]
    centre, axis = hand_axes(hand)
    turn = _rotation_to(np.tile(axis, (count, 1)), -d)
    angle = rng.uniform(0, 2 * np.pi, count)
    roll = np.concatenate([np.cos(angle / 2)[:, None], -d * np.sin(angle / 2)[:, None]], axis=1)
    quat = _qmul(roll, turn)
    target = extreme - depth * d
    pos = target - _qrot(quat, np.tile(centre, (count, 1)))
    joints = np.tile(hand.default_open, (count, 1))
    return HandPose(pos, quat, joints)


def _static(hand: Hand, mesh: Any, opts: HandSynthesisOptions) -> _Static:
    dtype = jnp.zeros(()).dtype
    lam = opts.torque_scale if opts.torque_scale is not None else 1.0 / mesh.length
    shared, rest = _shared_spheres(hand)
    bs = hand.body_spheres
    return _Static(
        jnp.asarray(hand.joint_low, dtype),
        jnp.asarray(hand.joint_high, dtype),
        jnp.asarray(_contact_index(hand)),
        jnp.asarray(_contact_valid(hand)),
        jnp.asarray(opts.patch_width, dtype),
        jnp.asarray(hand.contact_spheres.radius, dtype),
        jnp.asarray(shared),
        Spheres(
            jnp.asarray(bs.geom[rest]),
            jnp.asarray(bs.centre[rest], dtype),
            jnp.asarray(bs.radius[rest], dtype),
        ),
        jnp.asarray(mesh.com, dtype),
        jnp.asarray(opts.mu, dtype),
        jnp.asarray(lam, dtype),
        jnp.asarray(hand.torsion, dtype),
    )


def _params(pose: HandPose, hand: Hand) -> _Params:
    span = hand.joint_high - hand.joint_low
    frac = np.clip((np.asarray(pose.joints) - hand.joint_low) / span, 0.02, 0.98)
    dtype = jnp.zeros(()).dtype
    return _Params(
        jnp.asarray(100.0 * np.asarray(pose.wrist_pos), dtype),
        jnp.asarray(pose.wrist_quat, dtype),
        jnp.asarray(np.log(frac / (1 - frac)), dtype),
    )


@functools.lru_cache(maxsize=8)
def _field_cached(mesh: Any, nodes: int) -> Field:
    return build_field(mesh, nodes=nodes)


def rescore(hand: Hand, mesh: Any, poses: HandPose, opts: HandSynthesisOptions, wall0: float):
    """Exact contacts, Q, penetration and gaps of ``poses`` (B,): a :class:`HandSynthesisResult`."""
    poses = check_pose(hand, poses)
    frames = forward(hand, poses)
    cs = np.asarray(jax.vmap(lambda f: contact_spheres(hand, f))(frames))
    bs = np.asarray(jax.vmap(lambda f: body_spheres(hand, f))(frames))
    near = exact_query(mesh, cs)
    gaps = near.distance - hand.contact_spheres.radius
    index = _contact_index(hand)
    valid = _contact_valid(hand)
    contacts, normals = (
        np.asarray(x)
        for x in patch_centres(
            near.point[:, index], near.normal[:, index], gaps[:, index], valid, opts.patch_width
        )
    )
    body = exact_query(mesh, bs)
    pen = np.maximum(hand.body_spheres.radius - body.distance, 0.0).max(axis=1)
    lam = opts.torque_scale if opts.torque_scale is not None else 1.0 / mesh.length
    soft = hand.contact_model is SOFT
    q = np.asarray(
        ferrari_canny(
            contacts,
            normals,
            mesh.com,
            mu=opts.mu,
            torque_scale=lam,
            contact_model=hand.contact_model,
            torsion=hand.torsion if soft else 0.0,
        )
    )
    poses = HandPose(*(np.asarray(x) for x in poses))
    return HandSynthesisResult(
        poses,
        contacts,
        normals,
        q,
        q > 0,
        pen,
        np.where(valid, gaps[:, index], np.inf).min(axis=2).max(axis=1),
        time.perf_counter() - wall0,
    )


def take(res: HandSynthesisResult, index: np.ndarray) -> HandSynthesisResult:
    """The grasps ``index`` of ``res`` (its wall time kept)."""
    poses = HandPose(*(np.asarray(x)[index] for x in res.poses))
    fields = {
        k: np.asarray(getattr(res, k))[index] for k in res._fields if k not in ("poses", "wall_s")
    }
    return res._replace(poses=poses, **fields)


def rank_key(res: HandSynthesisResult, mesh: Any, energy: Energy | str, opts: HandSynthesisOptions):
    """Higher is better: the energy's own quality term, poses past the penetration limit last.

    ``energy`` (an :class:`~jaxgws.hands.energy.Energy` or its name) ranks by
    :meth:`~jaxgws.hands.energy.Energy.rank_quality`.

    Raises:
      ValueError: unknown ``energy``.
    """
    energy = energy_of(energy)
    lam = opts.torque_scale if opts.torque_scale is not None else 1.0 / mesh.length
    residual = frictionless_residual(res.contacts, res.normals, mesh.com, lam)
    quality = energy.rank_quality(res.q, residual)
    pen = np.asarray(res.penetration_m)
    return np.where(pen <= opts.max_penetration_m, quality, -1e6 - pen)


def best_of_starts(key: np.ndarray, starts: int) -> np.ndarray:
    """Index of the best of each run of ``starts`` consecutive candidates by ``key``."""
    groups = np.asarray(key).reshape(-1, starts)
    return np.arange(len(groups)) * starts + np.argmax(groups, axis=1)


def synthesize(
    hand: Hand,
    mesh: Any,
    *,
    batch: int = 256,
    energy: Energy | str = EXACT_Q,
    seed: int = 0,
    options: HandSynthesisOptions | None = None,
) -> HandSynthesisResult:
    """Optimise ``batch`` grasps of ``hand`` on ``mesh`` (a :class:`jaxgws.ObjectMesh`).

    ``batch * options.starts`` hands are optimised in one batch and the best of each
    ``options.starts`` is returned (see :class:`HandSynthesisOptions`). ``energy``: an
    :class:`~jaxgws.hands.energy.Energy` or its name (``"exact_q"``, ``"frictionless"``).

    Raises:
      ValueError: unknown ``energy``, ``batch < 1``, bad options.
    """
    energy = energy_of(energy)
    if not isinstance(batch, int | np.integer) or batch < 1:
        raise ValueError(f"batch must be a positive int, got {batch!r}")
    opts = HandSynthesisOptions() if options is None else options
    if opts.steps < 0 or opts.exact_every < 1:
        raise ValueError("options: steps must be >= 0 and exact_every >= 1")
    if not 0.0 <= opts.exact_phase <= 1.0:
        raise ValueError(f"options.exact_phase must be in [0, 1], got {opts.exact_phase}")
    if not isinstance(opts.starts, int | np.integer) or opts.starts < 1:
        raise ValueError(f"options.starts must be a positive int, got {opts.starts!r}")
    for name in ("max_penetration_m", "patch_width"):
        if not getattr(opts, name) >= 0.0:
            raise ValueError(f"options.{name} must be >= 0, got {getattr(opts, name)}")
    wall0 = time.perf_counter()
    field = _field_cached(mesh, int(opts.nodes))
    st = _static(hand, mesh, opts)
    count = batch * int(opts.starts)
    prm = _params(initial_poses(hand, mesh, count, seed, opts.init_depth), hand)
    # The planner's fields do not change the program: one compilation for any of them.
    run = _run_for(hand, opts._replace(starts=1, max_penetration_m=0.0, patch_width=0.0), energy)
    prm, _ = run(_spread(prm), field, st)
    res = rescore(hand, mesh, _pose(prm, st), opts, wall0)
    if opts.starts > 1:
        res = take(res, best_of_starts(rank_key(res, mesh, energy, opts), int(opts.starts)))
    return res._replace(wall_s=time.perf_counter() - wall0)
