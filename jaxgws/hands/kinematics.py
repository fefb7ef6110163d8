"""Forward kinematics of a hand with MJX, the wrist pose applied to its output.

``mjx.kinematics`` gives every geom's frame in the hand root frame (the MJCF world frame) for
given joint values; the wrist pose then maps that frame into the object frame. Everything here is
pure JAX: ``jit``, ``vmap`` and ``grad`` through the joints and the wrist pose.
"""

from __future__ import annotations

from typing import NamedTuple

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


def quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix ``(..., 3, 3)`` of quaternions ``(..., 4)`` (w, x, y, z; normalised here)."""
    sq = jnp.sum(q * q, axis=-1, keepdims=True)
    q = q / jnp.sqrt(jnp.maximum(sq, 1e-30))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def local_frames(hand: Hand, joints: jax.Array) -> GeomFrames:
    """Geom frames in the hand root frame for ONE joint vector ``(J,)`` (MJX kinematics)."""
    _, mjx = import_mujoco()
    data = mjx.make_data(hand.mjx_model)
    data = data.replace(qpos=joints.astype(data.qpos.dtype))
    data = mjx.kinematics(hand.mjx_model, data)
    return GeomFrames(data.geom_xpos.astype(joints.dtype), data.geom_xmat.astype(joints.dtype))


def geom_frames(hand: Hand, pose: HandPose) -> GeomFrames:
    """Geom frames of ONE pose (unbatched :class:`HandPose`) in the object frame."""
    local = local_frames(hand, pose.joints)
    wrist = quat_to_mat(pose.wrist_quat)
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
