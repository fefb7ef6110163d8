"""The seed paper's Qhull-m baseline (Section 4.1): every friction cone replaced by an inscribed
m-sided pyramid, the convex hull of the primitive wrenches, its facet nearest the origin.

It underestimates Q (the pyramid is inscribed in the cone), and the L-inf hull grows as
``(m + 1)^n`` points. NumPy + SciPy, one grasp at a time, on the CPU.
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from jaxgws.grasp import ArrayLike, make_grasp
from jaxgws.solver.norms import LINF, Norm, as_norm

__all__ = ["QhullDegenerateWarning", "qhull_q"]


class QhullDegenerateWarning(RuntimeWarning):
    """Qhull could not build a full-dimensional hull (flat or degenerate input); Q set to 0."""


def qhull_q(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    m: int = 8,
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
) -> np.ndarray:
    """The seed paper's Qhull-m Q for a grasp ``(n, 3)`` or a batch ``(..., n, 3)``.

    Each cone is replaced by the inscribed m-sided pyramid with unit normal force: primitive forces
    ``n_i + mu (cos(2 pi k / m) t1 + sin(2 pi k / m) t2)``. L-inf: hull of the Minkowski sum of the
    sets ``{0} U {w_ik}`` (``(m + 1)^n`` points); L1: hull of the union of all ``w_ik`` and 0.

    The L-inf hull is the paper's cost: 729 points for n = 3, m = 8 (about 1 s), 59049 for n = 5
    (about a minute, with ~1e6 facets).

    Returns:
      ``B`` array: the smallest facet offset when the origin is strictly inside, else 0. A grasp whose
      hull Qhull cannot build (flat or degenerate input) gets 0 and a :class:`QhullDegenerateWarning`.
    """
    norm = as_norm(norm)
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 3:
        raise ValueError(f"m must be an integer >= 3, got {m!r}")
    g = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    batch = g.batch_shape
    flat = [np.asarray(x, dtype=np.float64) for x in g.flatten()]
    out = np.empty(flat[0].shape[0])
    for b in range(out.size):
        out[b] = _qhull_one(
            flat[0][b], flat[1][b], flat[2][b], flat[3][b], flat[4][b], int(m), norm
        )
    return out.reshape(batch)


def _frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents ``(k, 3)`` ``t1, t2`` orthogonal to unit normals ``(k, 3)``."""
    pick = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = np.cross(n, pick)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, np.cross(n, t1)


def _primitive_wrenches(contacts, normals, com, mu, lam, m) -> np.ndarray:
    """``(n, m, 6)`` wrenches of the pyramid edges, unit normal force."""
    t1, t2 = _frame(normals)
    ang = 2.0 * np.pi * np.arange(m) / m
    f = (
        normals[:, None, :]
        + mu * np.cos(ang)[None, :, None] * t1[:, None, :]
        + mu * np.sin(ang)[None, :, None] * t2[:, None, :]
    )
    arms = lam * (contacts - com)
    return np.concatenate([f, np.cross(arms[:, None, :], f)], axis=-1)


def _qhull_one(contacts, normals, com, mu, lam, m, norm) -> float:
    prim = _primitive_wrenches(contacts, normals, com, mu, lam, m)
    pts = norm.pyramid_points(prim)
    try:
        hull = ConvexHull(pts)
    except QhullError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else "QhullError"
        warnings.warn(
            f"Qhull could not build the wrench hull ({first}); Q = 0",
            QhullDegenerateWarning,
            stacklevel=3,
        )
        return 0.0
    offsets = -hull.equations[:, 6]
    q = float(np.min(offsets))
    return q if q > 0 else 0.0
