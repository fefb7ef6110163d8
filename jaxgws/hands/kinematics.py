"""Forward kinematics of a hand, the wrist pose applied to its output.

``mjx.kinematics`` gives every geom's frame in the hand root frame (the MJCF world frame) for
given joint values (:func:`local_frames`); the wrist pose then maps that frame into the object
frame. :func:`geom_frames` does the same with the hand's chain (:class:`Chain`, read once per
model): MuJoCo's own recursion written out with rotation matrices, the bodies of one tree level at
a time, cheaper than MJX's general kinematics under ``vmap`` and ``grad`` for the Allegro hand; hands
whose bodies carry more than one joint use MJX. Everything here is pure JAX: ``jit``, ``vmap`` and
``grad`` through the joints and the wrist pose.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxgws.hands.model import Hand, Spheres, import_mujoco


class HandPose(NamedTuple):
    """Hand poses with batch shape ``B``.

    Attributes:
      wrist_pos: ``B + (3,)`` position (m) of the hand root frame in the object frame.
      wrist_quat: ``B + (4,)`` unit quaternion ``(w, x, y, z)``, hand root frame -> object frame.
      joints: ``B + (J,)`` joint values in the hand's joint order (rad or m).
    """

    wrist_pos: jax.Array
    wrist_quat: jax.Array
    joints: jax.Array


class GeomFrames(NamedTuple):
    """Geom frames of one hand pose in the object frame: ``pos (G, 3)``, ``rot (G, 3, 3)``."""

    pos: jax.Array
    rot: jax.Array


def _unit_quat_matrix(q, xp):
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)`` with the array module
    ``xp`` (``jnp`` or ``np``)."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return xp.stack([xp.stack(r, axis=-1) for r in rows], axis=-2)


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix ``(..., 3, 3)`` of quaternions ``(..., 4)`` (w, x, y, z; normalised here)."""
    sq = jnp.sum(q * q, axis=-1, keepdims=True)
    return _unit_quat_matrix(q / jnp.sqrt(jnp.maximum(sq, 1e-30)), jnp)


def local_frames(hand: Hand, joints: jax.Array) -> GeomFrames:
    """Geom frames in the hand root frame for ONE joint vector ``(J,)`` (MJX kinematics)."""
    _, mjx = import_mujoco()
    data = mjx.make_data(hand.mjx_model)
    data = data.replace(qpos=joints.astype(data.qpos.dtype))
    data = mjx.kinematics(hand.mjx_model, data)
    return GeomFrames(data.geom_xpos.astype(joints.dtype), data.geom_xmat.astype(joints.dtype))


class Chain(NamedTuple):
    """A hand's kinematic tree as constants (NumPy), for :func:`chain_frames`.

    Attributes:
      levels: body ids per tree depth (depth 1 first; body 0 is the root frame).
      parent: ``(nb,)`` parent body.
      pos, rot: ``(nb, 3)``, ``(nb, 3, 3)`` body frame in its parent's at the joints' reference
        values ``qpos0``.
      joint: ``(nb,)`` the body's joint (qpos index), 0 for bodies without one.
      hinge, slide: ``(nb,)`` 1.0 where the body's joint is a hinge / a slide, else 0.
      qpos0: ``(nb,)`` the joint's reference value (MuJoCo turns by ``q - qpos0``).
      anchor, axis: ``(nb, 3)`` the joint's position and unit axis in the body frame.
      cross, cross2: ``(nb, 3, 3)`` the axis' cross-product matrix and its square (Rodrigues).
      geom_body: ``(G,)``; geom_pos, geom_rot: ``(G, 3)``, ``(G, 3, 3)`` geom frame in its body's.
    """

    levels: tuple[tuple[int, ...], ...]
    parent: np.ndarray
    pos: np.ndarray
    rot: np.ndarray
    joint: np.ndarray
    hinge: np.ndarray
    slide: np.ndarray
    qpos0: np.ndarray
    anchor: np.ndarray
    axis: np.ndarray
    cross: np.ndarray
    cross2: np.ndarray
    geom_body: np.ndarray
    geom_pos: np.ndarray
    geom_rot: np.ndarray


def quat_to_mat_np(q: np.ndarray) -> np.ndarray:
    """:func:`quat_to_mat` in NumPy (float64 whatever JAX's default), for constants."""
    return _unit_quat_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True), np)


def chain_of(model) -> Chain | None:
    """The :class:`Chain` of an ``mujoco.MjModel``; None where a body has several joints, a
    ball or free joint, or is a mocap body, or the hand has no joint (:func:`chain_frames`
    covers none of them)."""
    mujoco, _ = import_mujoco()
    nb = model.nbody
    if model.njnt == 0 or np.any(model.body_jntnum > 1) or np.any(model.body_mocapid[1:] >= 0):
        return None
    kinds = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    if any(int(t) not in kinds for t in model.jnt_type):
        return None
    depth = np.zeros(nb, np.int64)
    for b in range(1, nb):
        depth[b] = depth[model.body_parentid[b]] + 1
    has = model.body_jntnum == 1
    jnt = np.where(has, model.body_jntadr, 0)
    kind = np.asarray(model.jnt_type)[jnt]
    axis = np.where(has[:, None], np.asarray(model.jnt_axis, np.float64)[jnt], 0.0)
    axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
    cross = np.zeros((nb, 3, 3))
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    cross[:, 1, 0], cross[:, 2, 0], cross[:, 2, 1] = axis[:, 2], -axis[:, 1], axis[:, 0]
    adr = np.asarray(model.jnt_qposadr)[jnt]
    return Chain(
        levels=tuple(tuple(np.flatnonzero(depth == d).tolist()) for d in range(1, depth.max() + 1)),
        parent=np.asarray(model.body_parentid).copy(),
        pos=np.asarray(model.body_pos, np.float64).copy(),
        rot=quat_to_mat_np(np.asarray(model.body_quat, np.float64)),
        joint=adr,
        hinge=np.where(has & (kind == kinds[0]), 1.0, 0.0),
        slide=np.where(has & (kind == kinds[1]), 1.0, 0.0),
        qpos0=np.where(has, np.asarray(model.qpos0, np.float64)[adr], 0.0),
        anchor=np.where(has[:, None], np.asarray(model.jnt_pos, np.float64)[jnt], 0.0),
        axis=axis,
        cross=cross,
        cross2=cross @ cross,
        geom_body=np.asarray(model.geom_bodyid).copy(),
        geom_pos=np.asarray(model.geom_pos, np.float64).copy(),
        geom_rot=quat_to_mat_np(np.asarray(model.geom_quat, np.float64)),
    )


def chain_frames(chain: Chain, root_pos: jax.Array, root_rot: jax.Array, joints: jax.Array):
    """Geom frames of ONE joint vector ``(J,)`` with the root body at ``root_pos (3,)``,
    ``root_rot (3, 3)``: MuJoCo's kinematics (body offset, then the joint's turn about its
    anchor or its slide along its axis, by ``q - qpos0``) with rotation matrices."""
    dtype = joints.dtype
    pos, rot = [None] * len(chain.parent), [None] * len(chain.parent)
    pos[0], rot[0] = root_pos, root_rot
    for level in chain.levels:
        ids = np.asarray(level)
        par_pos = jnp.stack([pos[p] for p in chain.parent[ids]])
        par_rot = jnp.stack([rot[p] for p in chain.parent[ids]])

        def c(x, i=ids):  # this level's constants
            return jnp.asarray(x[i], dtype)

        r = jnp.einsum("kij,kjl->kil", par_rot, c(chain.rot))
        p = par_pos + jnp.einsum("kij,kj->ki", par_rot, c(chain.pos))
        q = joints[chain.joint[ids]] - c(chain.qpos0)
        angle = c(chain.hinge) * q
        turn = (
            jnp.eye(3, dtype=dtype)
            + jnp.sin(angle)[:, None, None] * c(chain.cross)
            + (1 - jnp.cos(angle))[:, None, None] * c(chain.cross2)
        )
        anchor = c(chain.anchor)
        # A turn about the anchor moves the body origin by anchor - turn @ anchor.
        shift = anchor - jnp.einsum("kij,kj->ki", turn, anchor)
        shift = shift + (c(chain.slide) * q)[:, None] * c(chain.axis)
        p = p + jnp.einsum("kij,kj->ki", r, shift)
        r = jnp.einsum("kij,kjl->kil", r, turn)
        for n, b in enumerate(level):
            pos[b], rot[b] = p[n], r[n]
    bpos, brot = jnp.stack(pos)[chain.geom_body], jnp.stack(rot)[chain.geom_body]
    gpos = bpos + jnp.einsum("gij,gj->gi", brot, jnp.asarray(chain.geom_pos, dtype))
    return GeomFrames(gpos, jnp.einsum("gij,gjk->gik", brot, jnp.asarray(chain.geom_rot, dtype)))


# By model identity, the model kept with its chain (so that its id is not reused): a file
# rewritten at the same path, or a hand given another model, gets a chain of its own.
_CHAINS: dict[int, tuple[Any, Chain | None]] = {}


def hand_chain(hand: Hand) -> Chain | None:
    """The :class:`Chain` of ``hand``'s model (read once per model), None where MJX is needed."""
    key = id(hand.mj_model)
    if key not in _CHAINS or _CHAINS[key][0] is not hand.mj_model:
        _CHAINS[key] = (hand.mj_model, chain_of(hand.mj_model))
    return _CHAINS[key][1]


def geom_frames(hand: Hand, pose: HandPose) -> GeomFrames:
    """Geom frames of ONE pose (unbatched :class:`HandPose`) in the object frame."""
    wrist = quat_to_mat(pose.wrist_quat)
    chain = hand_chain(hand)
    if chain is not None:
        return chain_frames(chain, pose.wrist_pos, wrist, pose.joints)
    local = local_frames(hand, pose.joints)
    pos = local.pos @ wrist.T + pose.wrist_pos
    return GeomFrames(pos, jnp.einsum("ij,gjk->gik", wrist, local.rot))


def sphere_centres(frames: GeomFrames, spheres: Spheres, geoms: jax.Array | None = None):
    """Centres ``(S, 3)`` of ``spheres`` in the frame of ``frames``.

    ``spheres.geom`` indexes ``frames`` directly, or ``geoms[spheres.geom]`` when ``geoms`` is given.
    """
    idx = jnp.asarray(spheres.geom) if geoms is None else jnp.asarray(geoms)[spheres.geom]
    centre = jnp.asarray(spheres.centre, frames.pos.dtype)
    return frames.pos[idx] + jnp.einsum("sij,sj->si", frames.rot[idx], centre)


def contact_spheres(hand: Hand, frames: GeomFrames) -> jax.Array:
    """Centres ``(S, 3)`` of the contact geoms' covering spheres (``hand.contact_spheres``)."""
    return sphere_centres(frames, hand.contact_spheres, jnp.asarray(hand.contact_geoms))


def body_spheres(hand: Hand, frames: GeomFrames) -> jax.Array:
    """Centres ``(S, 3)`` of every collision geom's covering spheres (``hand.body_spheres``)."""
    return sphere_centres(frames, hand.body_spheres)


def batched_frames(hand: Hand, pose: HandPose) -> GeomFrames:
    """:func:`geom_frames` over a batch of poses ``(B, ...)``."""
    return jax.vmap(lambda p: geom_frames(hand, p))(pose)


def check_pose(hand: Hand, pose: HandPose) -> HandPose:
    """``pose`` as float arrays with one batch shape ``B``; ValueError naming a bad field."""
    if not isinstance(pose, HandPose):
        raise TypeError(f"pose must be a HandPose, got {type(pose).__name__}")
    fields = {}
    for name, width in (("wrist_pos", 3), ("wrist_quat", 4), ("joints", len(hand.joint_names))):
        x = np.asarray(getattr(pose, name), dtype=np.float64)
        if x.ndim < 1 or x.shape[-1] != width:
            raise ValueError(f"pose.{name} must have shape (..., {width}), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"pose.{name} contains NaN or inf")
        fields[name] = x
    batch = {x.shape[:-1] for x in fields.values()}
    if len(batch) != 1:
        raise ValueError(f"pose fields must share one batch shape, got {sorted(batch)}")
    if np.any(np.linalg.norm(fields["wrist_quat"], axis=-1) < 1e-9):
        raise ValueError("pose.wrist_quat must be nonzero quaternions")
    return HandPose(**fields)


def forward(hand: Hand, pose: HandPose) -> GeomFrames:
    """Geom frames ``(B, G, 3)``, ``(B, G, 3, 3)`` in the object frame of poses with any batch ``B``."""
    pose = check_pose(hand, pose)
    batch = pose.joints.shape[:-1]
    flat = HandPose(*(jnp.asarray(x.reshape(-1, x.shape[-1])) for x in pose))
    frames = _forward_jit(hand)(flat)
    return GeomFrames(
        frames.pos.reshape(batch + frames.pos.shape[1:]),
        frames.rot.reshape(batch + frames.rot.shape[1:]),
    )


_FORWARD: dict[str, object] = {}


def _forward_jit(hand: Hand):
    if hand.xml_path not in _FORWARD:
        _FORWARD[hand.xml_path] = jax.jit(lambda p: batched_frames(hand, p))
    return _FORWARD[hand.xml_path]
