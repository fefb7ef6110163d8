"""Wrench-space pictures: support points of a grasp's wrench set projected to forces or torques."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from jaxgws.grasp import Grasp, check_option, make_grasp
from jaxgws.plot.common import (
    ArrayLike,
    as_positive,
    axes3d,
    face_shades,
    set_equal,
    sphere_directions,
)
from jaxgws.solver.norms import NORMS
from jaxgws.solver.support import support_forces, wrench

SUBSPACES = ("force", "torque")


def _single_grasp(
    contacts: ArrayLike, normals: ArrayLike, com: ArrayLike, mu: float, torque_scale: float
) -> Grasp:
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    if grasp.batch_shape:
        raise ValueError(
            f"plot one grasp at a time: contacts must have shape (n, 3), got {grasp.contacts.shape}"
        )
    return grasp


def projected_support_points(
    grasp: Grasp, directions: ArrayLike, *, norm: str = "linf", subspace: str = "force"
) -> np.ndarray:
    """Support points of the wrench space projected onto the force or torque subspace.

    The projection ``P W`` of the convex wrench set onto a 3-D coordinate subspace has support
    function ``h_P(d) = h((d, 0))`` (force) or ``h((0, d))`` (torque); its support point in
    direction ``d`` is the projection of the support point of ``W`` in the embedded direction.

    Args:
      grasp: one grasp (batch shape ``()``).
      directions: ``(k, 3)`` directions in the subspace.

    Returns:
      ``(k, 3)`` points on the boundary of the projection.
    """
    check_option("norm", norm, NORMS)
    check_option("subspace", subspace, SUBSPACES)
    d = jnp.asarray(np.asarray(directions, dtype=float), dtype=grasp.contacts.dtype)
    zeros = jnp.zeros_like(d)
    u = jnp.concatenate([d, zeros] if subspace == "force" else [zeros, d], axis=1)
    sl = slice(0, 3) if subspace == "force" else slice(3, 6)
    points = _support_wrenches(u, grasp, norm)
    return np.asarray(points[:, sl], dtype=float)


@functools.partial(jax.jit, static_argnames="norm")
def _support_wrenches(u: jax.Array, grasp: Grasp, norm: str) -> jax.Array:
    """``(k, 6)`` support points of ``W`` for ``(k, 6)`` directions."""

    def one(direction: jax.Array) -> jax.Array:
        forces, moments = support_forces(direction, grasp, norm)
        return wrench(forces, moments, grasp)

    return jax.vmap(one)(u)


def _draw_sphere(ax: Axes3D, radius: float, *, color: Any, alpha: float) -> None:
    theta, phi = np.meshgrid(np.linspace(0, np.pi, 16), np.linspace(0, 2 * np.pi, 24))
    ball = ax.plot_surface(
        radius * np.sin(theta) * np.cos(phi),
        radius * np.sin(theta) * np.sin(phi),
        radius * np.cos(theta),
        color=color,
        alpha=alpha,
        linewidth=0,
    )
    ball.set_gid("jaxgws:ball")


def _draw_hull(ax: Axes3D, points: np.ndarray, color: Any) -> None:
    """The convex hull of ``points (k, 3)`` as a shaded surface (the points when it is flat)."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(points)
        triangles = points[hull.simplices]
        shades = face_shades(triangles, np.array([0.3, 0.5, 0.85]), 0.25)
        surface = Poly3DCollection(triangles, facecolors=shades)
        surface.set_edgecolor((0.1, 0.2, 0.4, 0.08))
        surface.set_gid("jaxgws:hull")
        ax.add_collection3d(surface)
    except QhullError:  # flat projection (e.g. every lever arm parallel): draw the points only
        cloud = ax.scatter(*points.T, s=4, color=color)
        cloud.set_gid("jaxgws:hull")


def plot_wrench_space(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: float,
    norm: str = "linf",
    torque_scale: float = 1.0,
    subspace: str = "force",
    q: float | None = None,
    ax: Axes | None = None,
    resolution: int = 400,
    color: Any = "tab:blue",
    title: str | None = None,
    extent: float | None = None,
) -> Figure:
    """The grasp wrench space projected onto the force or torque subspace, with the Q ball.

    Support points of the exact (nonlinear-cone) wrench set are computed in ``resolution``
    directions of the subspace and their convex hull (``scipy.spatial.ConvexHull``) is drawn as a
    translucent surface: an inner approximation of the projection, exact at its vertices. The ball
    of radius ``q`` (the Ferrari-Canny Q, a 6-D inscribed ball) lies inside every projection, so it
    is drawn centred at the origin; it touches the projected hull only where the minimising
    direction lies in that subspace.

    Args:
      contacts: ``(n, 3)`` contact points (m); normals: ``(n, 3)`` inward; com: ``(3,)``.
      mu: friction coefficient; norm: ``"linf"`` (Minkowski sum) or ``"l1"`` (hull of the union).
      torque_scale: lam of ``(f, lam (p - com) x f)``.
      subspace: ``"force"`` (first three coordinates) or ``"torque"`` (last three).
      q: radius of the inscribed ball to draw, if given.
      resolution: number of support directions (Fibonacci sphere), ``>= 4``.
      extent: half-width of the drawn cube around the origin; by default it fits the hull. Give
        several panels the same ``extent`` to compare their sizes.

    Returns:
      The figure, with a ``"jaxgws:hull"`` surface, a ``"jaxgws:origin"`` marker and a
      ``"jaxgws:ball"`` surface when ``q > 0``.
    """
    grasp = _single_grasp(contacts, normals, com, mu, torque_scale)
    check_option("norm", norm, NORMS)
    check_option("subspace", subspace, SUBSPACES)
    if int(resolution) < 4:
        raise ValueError(f"resolution must be >= 4, got {resolution}")
    if q is not None and (not np.isfinite(float(q)) or float(q) < 0):
        raise ValueError(f"q must be a finite number >= 0, got {q!r}")
    if extent is not None:
        extent = as_positive("extent", extent)

    points = projected_support_points(
        grasp, sphere_directions(int(resolution)), norm=norm, subspace=subspace
    )
    points = np.concatenate([points, np.zeros((1, 3))], axis=0)
    fig, ax = axes3d(ax, (6.0, 6.0))
    _draw_hull(ax, points, color)
    origin = ax.scatter([0.0], [0.0], [0.0], color="black", s=30, marker="+", depthshade=False)
    origin.set_gid("jaxgws:origin")
    if q is not None and float(q) > 0:
        _draw_sphere(ax, float(q), color="tab:red", alpha=0.6)
    set_equal(ax, points if extent is None else np.array([[-extent] * 3, [extent] * 3]))
    names = ("f_x", "f_y", "f_z") if subspace == "force" else ("t_x", "t_y", "t_z")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.set_zlabel(names[2])
    if title is None:
        title = f"{subspace} projection ({norm})" + ("" if q is None else f", Q = {float(q):.3g}")
    ax.set_title(title)
    return fig
