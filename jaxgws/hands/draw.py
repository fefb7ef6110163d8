"""Pictures of a hand on its object (Matplotlib, no display, no OpenGL).

The hand's collision geoms are placed with MuJoCo C forward kinematics (``mj_kinematics`` on the
hand's own model) and moved by the wrist pose into the object frame; primitives are triangulated
here, mesh geoms drawn from the model's mesh arrays. Contact geoms are drawn orange, the rest grey.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from jaxgws import plot
from jaxgws.hands.kinematics import quat_to_mat_np
from jaxgws.plot.common import face_shades, set_equal

_HAND_RGB = np.array([0.55, 0.55, 0.6])
_CONTACT_RGB = np.array([0.95, 0.55, 0.2])


class PlacedGeom(NamedTuple):
    """One hand geom in the object frame: ``triangles (T, 3, 3)`` (m) and ``contact`` flag."""

    triangles: np.ndarray
    contact: bool


def _sphere_grid(rings: int = 7, segments: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Unit-sphere grid points ``(rings + 1, segments, 3)`` from the -z pole to the +z pole."""
    theta = np.linspace(0.0, np.pi, rings + 1)[:, None]
    phi = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)[None, :]
    grid = np.stack(
        [np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta) + 0 * phi], -1
    )
    return grid, theta


def _grid_triangles(grid: np.ndarray) -> np.ndarray:
    """Triangles ``(T, 3, 3)`` of a closed-around ``(rows, cols, 3)`` grid of points."""
    a, b = grid[:-1], grid[1:]
    a2, b2 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    first = np.stack([a, b, b2], axis=2).reshape(-1, 3, 3)
    second = np.stack([a, b2, a2], axis=2).reshape(-1, 3, 3)
    return np.concatenate([first, second])


def _box_triangles(half: np.ndarray) -> np.ndarray:
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * half
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [(q[0], q[1], q[2]) for q in quads] + [(q[0], q[2], q[3]) for q in quads]
    return corners[np.array(tris)]


def primitive_triangles(kind: str, size: np.ndarray) -> np.ndarray:
    """Triangles ``(T, 3, 3)`` of a MuJoCo primitive in its own frame (``size`` as MuJoCo's)."""
    grid, theta = _sphere_grid()
    if kind == "sphere":
        return _grid_triangles(size[0] * grid)
    if kind == "ellipsoid":
        return _grid_triangles(grid * size[:3])
    if kind == "capsule":  # hemispheres pushed apart by the half-length along z
        shift = np.where(theta > np.pi / 2, size[1], -size[1])[..., None] * np.array([0, 0, 1.0])
        return _grid_triangles(size[0] * grid + shift)
    if kind == "cylinder":
        phi = np.linspace(0.0, 2 * np.pi, grid.shape[1], endpoint=False)
        ring = size[0] * np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)
        side = np.stack([ring - [0, 0, size[1]], ring + [0, 0, size[1]]])
        caps = [
            np.stack([np.zeros_like(ring) + [0, 0, z], ring + [0, 0, z]])
            for z in (-size[1], size[1])
        ]
        return np.concatenate([_grid_triangles(g) for g in (side, *caps)])
    if kind == "box":
        return _box_triangles(size[:3])
    raise ValueError(f"cannot draw geom type {kind!r}")


def _geom_triangles(mujoco: Any, model: Any, g: int) -> np.ndarray | None:
    kind = mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower()
    if kind == "mesh":
        m = model.geom_dataid[g]
        vert = model.mesh_vert[
            model.mesh_vertadr[m] : model.mesh_vertadr[m] + model.mesh_vertnum[m]
        ]
        face = model.mesh_face[
            model.mesh_faceadr[m] : model.mesh_faceadr[m] + model.mesh_facenum[m]
        ]
        return np.asarray(vert, float)[face]
    if kind in ("plane", "hfield", "sdf"):
        return None
    return primitive_triangles(kind, np.asarray(model.geom_size[g], float))


def placed_geoms(hand: Any, pose: Any) -> list[PlacedGeom]:
    """The collision geoms of ``hand`` at one ``pose`` (a HandPose with no batch axes)."""
    import mujoco

    model = hand.mj_model
    data = mujoco.MjData(model)
    joints = np.asarray(pose.joints, float)
    if joints.shape != (model.nq,):
        raise ValueError(f"pose.joints must have shape ({model.nq},), got {joints.shape}")
    data.qpos[:] = joints
    mujoco.mj_kinematics(model, data)
    turn = quat_to_mat_np(np.asarray(pose.wrist_quat, float))
    shift = np.asarray(pose.wrist_pos, float)
    contacts = set(int(g) for g in hand.contact_geoms)
    placed = []
    for g in range(model.ngeom):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]) and g not in contacts:
            continue  # visual-only geom
        local = _geom_triangles(mujoco, model, g)
        if local is None:
            continue
        world = local @ data.geom_xmat[g].reshape(3, 3).T + data.geom_xpos[g]
        placed.append(PlacedGeom(world @ turn.T + shift, g in contacts))
    return placed


def plot_hand_grasp(
    hand: Any,
    mesh: Any,
    pose: Any,
    *,
    contacts: np.ndarray | None = None,
    ax: Any = None,
    title: str | None = None,
    mesh_alpha: float = 0.5,
) -> Figure:
    """Draw the object and the hand at ``pose``; ``contacts (n, 3)`` as black dots when given."""
    if ax is None:
        fig = Figure(figsize=(6.0, 6.0))
        ax = fig.add_subplot(projection="3d")
    fig = ax.figure
    vertices, faces = plot.decimate(*plot.mesh_arrays(mesh))
    triangles = [vertices[faces]]
    colors = [face_shades(triangles[0], np.array([0.62, 0.68, 0.78]), mesh_alpha)]
    for geom in placed_geoms(hand, pose):
        triangles.append(geom.triangles)
        rgb = _CONTACT_RGB if geom.contact else _HAND_RGB
        colors.append(face_shades(geom.triangles, rgb, 1.0))
    # One collection, so that Matplotlib depth-sorts the hand's faces and the object's together.
    scene = Poly3DCollection(np.concatenate(triangles), facecolors=np.concatenate(colors))
    scene.set_edgecolor("none")
    scene.set_gid("jaxgws:hand")
    ax.add_collection3d(scene)
    if contacts is not None:
        dots = ax.scatter(*np.asarray(contacts, float).T, color="black", s=20, depthshade=False)
        dots.set_gid("jaxgws:contacts")
    set_equal(ax, np.concatenate(triangles).reshape(-1, 3))
    ax.set_axis_off()
    if title:
        ax.set_title(title, fontsize="small")
    return fig


def plot_hand_grasps(
    hand: Any,
    mesh: Any,
    poses: Any,
    *,
    contacts: np.ndarray | None = None,
    titles: Sequence[str] | None = None,
    ncols: int = 3,
) -> Figure:
    """Several grasps side by side; ``poses`` has one batch axis ``(k, ...)``."""
    k = len(np.asarray(poses.wrist_pos))
    ncols = max(1, min(ncols, k))
    nrows = -(-k // ncols)
    fig = Figure(figsize=(4.0 * ncols, 4.0 * nrows))
    for i in range(k):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        one = type(poses)(*(np.asarray(field)[i] for field in poses))
        plot_hand_grasp(
            hand,
            mesh,
            one,
            contacts=None if contacts is None else contacts[i],
            ax=ax,
            title=None if titles is None else titles[i],
        )
    return fig
