"""Hand models: an MJCF file, its hinge/slide joints and the geoms that make contact.

A hand is any MJCF whose joints are hinges or slides with ranges and whose collision geoms are
primitives; its root body carries no joint (the wrist pose is applied outside, see
:mod:`jaxgws.hands.kinematics`). Every collision geom is covered by spheres (:class:`Spheres`),
in its own frame: one for a sphere, a row along the axis of a capsule or cylinder, a grid over
the two largest sides of a box with the smallest half-size as radius. These spheres measure
penetration into the object and, for the contact geoms, the distance to it.
"""

from __future__ import annotations

import contextlib
import importlib.resources
import io
import os
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from jaxgws.solver.norms import HARD, SOFT, ContactModel


class _Bundled(NamedTuple):
    file: str
    contacts: tuple[str, ...]
    contact_model: ContactModel
    torsion: float
    open_pose: tuple[float, ...] | None


_BUNDLED = {
    "allegro": _Bundled(
        "allegro.xml",
        ("ff_tip", "mf_tip", "rf_tip", "th_tip"),
        HARD,
        0.0,
        (0.0, 0.15, 0.15, 0.15) * 3 + (1.1, 0.3, 0.2, 0.2),
    ),
    "parallel-jaw": _Bundled("parallel_jaw.xml", ("left_pad", "right_pad"), SOFT, 0.005, None),
}


class Spheres(NamedTuple):
    """Spheres covering geoms: ``geom (S,)`` int geom id, ``centre (S, 3)`` in the geom frame
    (m), ``radius (S,)`` (m)."""

    geom: np.ndarray
    centre: np.ndarray
    radius: np.ndarray


class Hand(NamedTuple):
    """A loaded hand (``J`` joints, ``n`` contact geoms).

    Attributes:
      name: bundled name or the file stem.
      xml_path: the MJCF file.
      mj_model: ``mujoco.MjModel``.
      mjx_model: ``mujoco.mjx.Model`` for kinematics under jit.
      joint_names: ``J`` names in qpos order.
      joint_low, joint_high: ``(J,)`` ranges (rad or m).
      contact_geoms: ``n`` geom ids; contact_names: their names.
      contact_model: ``HARD`` or ``SOFT`` (:mod:`jaxgws.solver.norms`); torsion: soft-finger
        coefficient (m).
      default_open: ``(J,)`` open-hand joint values.
      body_spheres: :class:`Spheres` of every collision geom (penetration).
      contact_spheres: :class:`Spheres` of the contact geoms (``geom`` indexes 0..n-1).
    """

    name: str
    xml_path: str
    mj_model: Any
    mjx_model: Any
    joint_names: tuple[str, ...]
    joint_low: np.ndarray
    joint_high: np.ndarray
    contact_geoms: tuple[int, ...]
    contact_names: tuple[str, ...]
    contact_model: ContactModel
    torsion: float
    default_open: np.ndarray
    body_spheres: Spheres
    contact_spheres: Spheres


def import_mujoco() -> tuple[Any, Any]:
    """``(mujoco, mujoco.mjx)``, with the optional-backend lines they print kept off stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        import mujoco
        from mujoco import mjx
    return mujoco, mjx


def _geom_spheres(kind: str, size: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Sphere centres ``(k, 3)`` (geom frame) and radii ``(k,)`` covering one primitive geom."""
    if kind == "sphere":
        return np.zeros((1, 3)), size[:1].copy()
    if kind in ("capsule", "cylinder"):
        r, h = size[0], size[1]
        k = max(2, int(np.ceil(2 * h / max(min(r, step), 1e-6))) + 1)
        z = np.linspace(-h, h, k)
        return np.stack([np.zeros(k), np.zeros(k), z], axis=1), np.full(k, r)
    if kind in ("box", "ellipsoid"):
        thin = int(np.argmin(size[:3]))
        r = size[thin]
        others = [i for i in range(3) if i != thin]
        ticks = []
        for i in others:
            half = max(size[i] - r, 0.0)
            k = max(1, int(np.ceil(2 * half / max(min(r, step), 1e-6))) + 1)
            ticks.append(np.linspace(-half, half, k))
        a, b = np.meshgrid(*ticks, indexing="ij")
        centre = np.zeros((a.size, 3))
        centre[:, others[0]], centre[:, others[1]] = a.ravel(), b.ravel()
        return centre, np.full(a.size, r)
    raise ValueError(f"geom type {kind!r} is not supported: use sphere, capsule, cylinder or box")


def _spheres(mujoco: Any, model: Any, geoms: Sequence[int], step: float = 0.01) -> Spheres:
    ids, centres, radii = [], [], []
    for i, g in enumerate(geoms):
        kind = mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower()
        c, r = _geom_spheres(kind, np.asarray(model.geom_size[g], np.float64), step)
        ids.append(np.full(len(r), i if geoms is not None else g))
        centres.append(c)
        radii.append(r)
    return Spheres(np.concatenate(ids), np.concatenate(centres), np.concatenate(radii))


def _resolve(path_or_name: str | os.PathLike) -> tuple[str, str, _Bundled | None]:
    key = str(path_or_name)
    if key in _BUNDLED:
        spec = _BUNDLED[key]
        path = importlib.resources.files("jaxgws.hands").joinpath("assets", spec.file)
        return key, str(path), spec
    if not key.endswith(".xml") or not os.path.isfile(key):
        raise ValueError(
            f"hand must be one of {sorted(_BUNDLED)} or an existing MJCF .xml file, got {key!r}"
        )
    return os.path.splitext(os.path.basename(key))[0], key, None


def _joints(mujoco: Any, model: Any) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    allowed = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    names = []
    for j in range(model.njnt):
        name = model.joint(j).name
        if int(model.jnt_type[j]) not in allowed:
            raise ValueError(f"hand joint {name!r}: only hinge and slide joints are supported")
        if not model.jnt_limited[j]:
            raise ValueError(f"hand joint {name!r} has no range")
        names.append(name)
    if model.nq != model.njnt:
        raise ValueError("hand qpos must have one value per joint")
    rng = np.asarray(model.jnt_range, np.float64)
    return tuple(names), rng[:, 0].copy(), rng[:, 1].copy()


def load(
    path_or_name: str | os.PathLike,
    contacts: Sequence[str] | None = None,
    soft: bool | None = None,
    torsion: float | None = None,
) -> Hand:
    """Load a bundled hand (``"allegro"``, ``"parallel-jaw"``) or any MJCF file.

    Args:
      path_or_name: a bundled name or a path to an MJCF ``.xml``.
      contacts: names of the contact geoms (bundled hands have defaults; required for a file).
      soft: soft-finger contacts (torsional friction); default: the bundled hand's, else hard.
      torsion: soft-finger coefficient (m); default: the bundled hand's, else 0.005 when soft.

    Raises:
      ValueError: unknown hand, unreadable MJCF, unknown contact geom, unsupported joint or geom.
    """
    mujoco, mjx = import_mujoco()
    name, path, spec = _resolve(path_or_name)
    try:
        model = mujoco.MjModel.from_xml_path(path)
    except Exception as err:  # MuJoCo raises a plain ValueError/Exception with its parser message
        raise ValueError(f"hand {path!r}: MuJoCo could not load it: {err}") from err
    joint_names, low, high = _joints(mujoco, model)
    if contacts is None:
        if spec is None:
            raise ValueError("contacts: name the contact geoms of a hand loaded from a file")
        contacts = spec.contacts
    if isinstance(contacts, str) or len(contacts) < 2:
        raise ValueError(f"contacts must be a sequence of at least 2 geom names, got {contacts!r}")
    geom_names = [model.geom(g).name for g in range(model.ngeom)]
    ids = []
    for c in contacts:
        if c not in geom_names:
            raise ValueError(f"contacts: no geom named {c!r} in {path}")
        ids.append(geom_names.index(c))
    soft = (spec.contact_model is SOFT) if (soft is None and spec is not None) else bool(soft)
    contact_model = SOFT if soft else HARD
    if torsion is None:
        torsion = spec.torsion if spec is not None and soft else (0.005 if soft else 0.0)
    if soft and not torsion > 0:
        raise ValueError(f"torsion must be > 0 for soft contacts, got {torsion}")
    if spec is not None and spec.open_pose is not None:
        open_pose = np.asarray(spec.open_pose, np.float64)
    elif spec is not None:
        open_pose = high.copy()
    else:
        open_pose = np.asarray(model.qpos0, np.float64)
    # Kept off the limits: the loop's sigmoid joints would start with a vanishing gradient there.
    open_pose = np.clip(open_pose, low + 0.1 * (high - low), high - 0.1 * (high - low))
    colliding = [
        g
        for g in range(model.ngeom)
        if (model.geom_contype[g] or model.geom_conaffinity[g])
        and model.geom_bodyid[g] != 0
        and model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE
    ]
    body = _spheres(mujoco, model, colliding)
    body = body._replace(geom=np.asarray(colliding)[body.geom])
    return Hand(
        name=name,
        xml_path=path,
        mj_model=model,
        mjx_model=mjx.put_model(model),
        joint_names=joint_names,
        joint_low=low,
        joint_high=high,
        contact_geoms=tuple(ids),
        contact_names=tuple(contacts),
        contact_model=contact_model,
        torsion=float(torsion),
        default_open=open_pose,
        body_spheres=body,
        contact_spheres=_spheres(mujoco, model, ids),
    )
