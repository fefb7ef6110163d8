"""CPU reference for the Ferrari–Canny Q (NumPy + SciPy only, one grasp at a time).

:func:`certified_q` / :func:`certified_solve`: the exact Q of the nonlinear-cone wrench space,
bracketed by an inner polytope refined from support points (Zheng 2013). Every vertex of the
polytope is a support point of the wrench set ``W``, so the polytope lies inside ``W`` and the
distance from the origin to its nearest facet is a lower bound on Q; the exact support function
``h(u)`` at that facet's normal is an upper bound. Adding the support point of ``u`` cuts the facet
off, and the bracket closes. (The seed paper's Qhull-m baseline is :mod:`jaxgws.paper.qhull`.)

The support function here is written with NumPy, independently of :mod:`jaxgws.solver.support`, so that it
can serve as a check on it. Conventions (DESIGN.md): inward unit normals ``n_i``, scaled lever arms
``r_i = lam (p_i - com)``, wrench ``(f, r_i x f + lam tau n_i)`` (``tau``: torsional moment of a soft
finger), unit normal force per contact (L-inf: Minkowski sum) or in total (L1: hull of the union).
For a direction ``u = (u_f, u_t)`` contact ``i`` sees ``v_i = u_f + u_t x r_i`` and

    a_i(u) = n_i . v_i + || (mu v_t,i, gamma lam (u_t . n_i)) ||,

``h_inf(u) = sum_i max(0, a_i)``, ``h_1(u) = max_i max(0, a_i)``, ``Q = min_{|u|=1} h(u)``.

These run Python loops over grasps and a 6-D Qhull per refinement step: they are test oracles,
never the product path.

Accuracy of the certified bracket. ``upper`` is ``h(u)`` evaluated in float64 (exact to ~1e-16
relative). ``lower`` does not take Qhull's facet offsets on trust: for each facet it is the smallest
``u_f . v`` over the facet's vertices ``v`` (support points, in wrench coordinates, float64), minus a
margin of ``1e-14 x`` the wrench-space radius for the roundoff of the support points and of that dot
product (see :meth:`_InnerHull.facets`); it is rigorous up to that roundoff as long as Qhull's facets
form a closed surface around the origin (Qhull's output, merged or not). The support points lie in
``W`` to roundoff, also where ``|v_t| << |v|`` (see :func:`_contact_support`). A relative gap of
1e-8 is reached on the YCB sets, 1e-10 only on the larger Q (>~ 3e-3), not on banana's Q ~ 1e-4.
When Qhull's roundoff stops progress the solver returns the bracket it has with
``converged=False`` instead of raising. Q below ``1e-12 x`` the wrench-space radius is
indistinguishable from roundoff and is reported as 0.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from jaxgws.grasp import make_grasp
from jaxgws.solver.norms import LINF, Norm, as_norm

ArrayLike = Any

__all__ = ["CertifiedQ", "CertifiedSolution", "certified_q", "certified_solve"]


class CertifiedQ(NamedTuple):
    """Certified bracket ``lower <= Q <= upper``.

    Attributes:
      lower: ``B`` lower bounds (distance from the origin to the inner polytope's boundary).
      upper: ``B`` upper bounds (exact support function ``h(u)`` at a unit direction ``u``).
    """

    lower: np.ndarray
    upper: np.ndarray


class CertifiedSolution(NamedTuple):
    """Result of :func:`certified_solve` for one grasp.

    Attributes:
      lower: scalar lower bound on Q.
      upper: scalar upper bound on Q, ``h(direction)`` evaluated exactly.
      direction: ``(6,)`` unit direction attaining ``upper`` (an approximate minimiser of ``h``);
        zeros when the grasp was rejected as flat (no full-dimensional wrench space).
      iterations: number of refinement steps taken.
      converged: whether ``upper - lower <= tol * upper`` was reached (or Q = 0 was proved).
    """

    lower: float
    upper: float
    direction: np.ndarray
    iterations: int
    converged: bool


# ----------------------------------------------------------------------------------------------
# Support function and support points of the exact (nonlinear cone) wrench set, NumPy.


class _Contacts(NamedTuple):
    """One grasp, preprocessed: ``gen`` ``(n, 6, 3)`` maps a contact force to its wrench."""

    normals: np.ndarray  # (n, 3)
    gen: np.ndarray  # (n, 6, 3): [I; skew(r_i)]
    twist: np.ndarray  # (n, 6): (0, lam n_i), wrench of a unit torsional moment
    mu: float
    torsion: float  # gamma
    norm: Norm


def _skew(r: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` matrices with ``skew(r) @ f = r x f``."""
    z = np.zeros_like(r[..., 0])
    x, y, w = r[..., 0], r[..., 1], r[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def _prepare(contacts, normals, com, mu, lam, gamma, norm) -> _Contacts:
    arms = lam * (contacts - com)
    n = contacts.shape[0]
    gen = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), _skew(arms)], axis=1)
    twist = np.concatenate([np.zeros((n, 3)), lam * normals], axis=1)
    return _Contacts(normals, gen, twist, float(mu), float(gamma), norm)


def _contact_support(u: np.ndarray, c: _Contacts) -> tuple[np.ndarray, np.ndarray]:
    """Values ``a_i(u)`` ``(k, n)`` and maximising wrenches ``(k, n, 6)`` for directions ``(k, 6)``.

    The maximiser is the base-circle (ellipse, for soft fingers) point of the truncated cone that
    points along the tangential part; where that part is zero, the disk centre ``n_i``.
    """
    v = np.einsum("nji,kj->kni", c.gen, u)  # force direction seen by each contact
    vn = np.einsum("kni,ni->kn", v, c.normals)
    vt = v - vn[..., None] * c.normals
    # Project twice: near a minimiser ``|v_t| << |v|`` and one pass leaves a normal component of
    # roundoff size, ~1e-16 |v|, which the normalisation below blows up to ~1e-7: the "support
    # point" then has a normal force 1 + 1e-7 and lies OUTSIDE the cone (and W), and the inner
    # polytope built from it is no longer inner. After the second pass ``d . n_i`` is ~1e-16.
    vt = vt - np.einsum("kni,ni->kn", vt, c.normals)[..., None] * c.normals
    spin = u @ c.twist.T  # lam (u_t . n_i)
    tang = np.concatenate([c.mu * vt, (c.torsion * spin)[..., None]], axis=-1)
    size = np.sqrt(np.sum(tang * tang, axis=-1))
    safe = np.where(size > 0, size, 1.0)
    d = np.where(size[..., None] > 0, tang / safe[..., None], 0.0)
    force = c.normals + c.mu * d[..., :3]
    w = np.einsum("nji,kni->knj", c.gen, force) + (c.torsion * d[..., 3])[..., None] * c.twist
    return vn + size, w


def _support(u: np.ndarray, c: _Contacts) -> tuple[np.ndarray, np.ndarray]:
    """Support values ``h(u)`` ``(k,)`` and support points ``(k, 6)`` for directions ``(k, 6)``."""
    return c.norm.reference_support(*_contact_support(u, c))


def _initial_directions(rng: np.random.Generator, k: int, torque_weight: float) -> np.ndarray:
    """Axis directions plus random ones, half of them with the torque part weighted up."""
    eye = np.eye(6)
    g = rng.standard_normal((k, 6))
    g[k // 2 :, 3:] *= torque_weight
    u = np.concatenate([eye, -eye, g])
    return u / np.linalg.norm(u, axis=1, keepdims=True)


# ----------------------------------------------------------------------------------------------
# Certified Q.


def _flat_direction(points: np.ndarray, scale: np.ndarray) -> np.ndarray | None:
    """Unit normal (in wrench coordinates) of a hyperplane holding all points, or None if 6-D."""
    y = points * scale
    s, vt = np.linalg.svd(y - y.mean(axis=0), full_matrices=False)[1:]
    if s[-1] > 1e-9 * s[0]:
        return None
    u = vt[-1] * scale  # normal in y maps back to the normal D a in w
    return u / np.linalg.norm(u)


def _check_loop(tol: float, max_iter: int) -> None:
    if not (isinstance(tol, (int, float, np.floating)) and 0 < float(tol) < 1):
        raise ValueError(f"tol must be a number in (0, 1), got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")


def certified_solve(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: float,
    norm: str | Norm = LINF,
    torque_scale: float = 1.0,
    torsion: float = 0.0,
    tol: float = 1e-8,
    max_iter: int = 400,
    seed: int = 0,
) -> CertifiedSolution:
    """Certified bracket on Q and a near-minimising direction for ONE grasp.

    Args:
      contacts, normals: ``(n, 3)``; normals point into the object (normalised here).
      com: ``(3,)`` centre of mass.
      mu, torque_scale, torsion: scalars (friction, lam in 1/m, soft-finger gamma in m).
      norm: ``"linf"`` or ``"l1"``.
      tol: stop when ``upper - lower <= tol * upper``.
      max_iter: refinement steps (each a batch of support points and a Qhull update).
      seed: seed of the random initial directions.

    Returns:
      :class:`CertifiedSolution`. A grasp proved not force closure (a facet normal ``u`` with
      ``h(u) = 0``, or a flat wrench space) gives ``lower = upper = 0``; one that runs out of steps
      or stalls on Qhull's roundoff keeps its bracket with ``converged=False``.
    """
    norm = as_norm(norm)
    _check_loop(tol, max_iter)
    g = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)
    if g.batch_shape != ():
        raise ValueError(f"certified_solve takes one grasp (n, 3), got batch {g.batch_shape}")
    arr = [np.asarray(x, dtype=np.float64) for x in g]
    c = _prepare(*arr, norm)
    return _solve(c, float(arr[4]), tol, max_iter, seed)


def _torque_weight(c: _Contacts, lam: float) -> float:
    """Ratio of force to torque extent: rescales torque coordinates to make the hull well shaped."""
    arm = np.max(np.linalg.norm(c.gen[:, 3:, :].reshape(-1, 9), axis=1)) / np.sqrt(2.0)
    size = max(arm, c.torsion * lam)
    return 1.0 / size if size > 1e-12 else 1.0


# Refinement settings (measured on the YCB sets; more points per step makes each Qhull update
# dearer than the steps it saves).
_N_START = 24  # random initial directions, besides the 12 axis directions
_PER_STEP = 8  # nearest facets whose support points are added per step
_STALL = 6  # steps without progress before giving up on a tighter bracket
_ZERO = 1e-12  # Q below this times the wrench-space radius is roundoff: reported as 0
# Safety margin of the lower bound, times the wrench-space radius (~45 ulps): covers the roundoff
# of a support point (a few flops per contact, ~1e-16 x radius) and of the facet distance (a 6-term
# dot product). 1e-12 would be too coarse: banana's Q ~ 1e-4 with radius ~ 3 needs absolute
# precision ~1e-12 for the relative gap 1e-8.
_MARGIN = 1e-14


class _InnerHull:
    """Qhull of support points, rebuilt from scratch at every step (never incremental).

    ``ConvexHull(..., incremental=True).add_points`` can make Qhull abort the whole process (exit
    status 7, no Python exception) on these nearly degenerate 6-D point sets, so every step builds a
    fresh hull, whose failures are catchable ``QhullError``. The point set stays small: only the
    vertices of the current hull are kept, plus the new points.

    Points are stored as given (wrench coordinates, ``raw``) and shrunk toward the origin by random
    factors in ``[1 - eps, 1]`` (``pts``, still wrench coordinates); Qhull sees ``pts`` scaled
    (torque axes weighted to the force scale). Shrinking keeps every point inside ``W`` (``0`` is in
    ``W``, ``W`` is convex), so the hull stays an inner polytope, and it breaks the exact coplanarity
    of support points on ``W``'s flat faces (disks, generator segments), on which 6-D Qhull fails.
    The lower bound loses at most a relative ``eps``.
    """

    def __init__(self, points: np.ndarray, scale: np.ndarray, eps: float, rng) -> None:
        self.scale, self.eps, self.rng = scale, eps, rng
        self.raw = points
        self.pts = self._shrunk(points, eps)
        self.hull: ConvexHull | None = None
        self._build()

    def _shrunk(self, p: np.ndarray, eps: float) -> np.ndarray:
        return p * (1.0 - eps * self.rng.random((p.shape[0], 1)))

    def _build(self) -> None:
        for attempt in range(4):  # on failure: a fresh random shrink, larger each time
            try:
                self.hull = ConvexHull(self.pts * self.scale)
                return
            except QhullError:
                self.pts = self._shrunk(self.raw, self.eps * 10.0 ** (attempt + 1))
        self.hull = None

    def rebuild(self) -> None:
        """Hull of a fresh random shrink of the same points (changes Qhull's merges)."""
        self.pts = self._shrunk(self.raw, self.eps)
        self._build()

    def add(self, p: np.ndarray) -> None:
        keep = np.sort(self.hull.vertices)  # the other points are inside: they cut nothing off
        self.raw = np.concatenate([self.raw[keep], p])
        self.pts = np.concatenate([self.pts[keep], self._shrunk(p, self.eps)])
        self._build()

    def facets(self, margin: float) -> tuple[np.ndarray, np.ndarray]:
        """Unit outward normals ``u_f`` ``(f, 6)`` and certified distances ``(f,)``, wrench coordinates.

        Qhull's plane ``a . (D w) + b = 0`` is ``(D a) . w + b = 0`` in wrench coordinates: the unit
        normal is ``D a / |D a|``. Its offset, though, is not used: it holds only to Qhull's
        roundoff (and a merged facet's plane need not pass through its vertices). Instead the
        distance of facet ``f`` is ``min_j u_f . v_j - margin`` over its (shrunk, unscaled) vertices
        ``v_j``, in float64. This is a lower bound whatever the normal: a ray from the origin through
        the facet meets it at a point ``y`` (a convex combination of the ``v_j``) with
        ``|y| >= u_f . y >= min_j u_f . v_j``, and, when every such bound is positive, the cones
        ``conv(0, facet)`` cover a ball around the origin (Qhull's facets form a closed surface
        around it) and lie in the polytope (all vertices and 0 are in it). ``margin`` absorbs the
        roundoff of the support points and of these dot products.
        """
        eq = self.hull.equations
        nw = eq[:, :6] * self.scale
        nw /= np.linalg.norm(nw, axis=1)[:, None]
        vert = self.pts[self.hull.simplices]  # (f, 6, 6): Qhull's output is triangulated ('Qt')
        dist = np.min(np.einsum("fjk,fk->fj", vert, nw), axis=1) - margin
        return nw, dist

    def novel(self, p: np.ndarray, tiny: float) -> np.ndarray:
        """``(k,)`` mask of points farther than ``tiny`` (scaled) from the stored ones and each other.

        Near-duplicates add nothing and make Qhull fail (duplicate ridges).
        """
        y, old = p * self.scale, self.raw * self.scale
        far = np.min(np.linalg.norm(y[:, None] - old[None], axis=-1), axis=1) > tiny
        pair = np.linalg.norm(y[:, None] - y[None], axis=-1) <= tiny
        return far & ~np.any(np.triu(pair, 1), axis=0)


def _solve(c: _Contacts, lam: float, tol: float, max_iter: int, seed: int) -> CertifiedSolution:
    rng = np.random.default_rng(seed)
    weight = _torque_weight(c, lam)
    scale = np.array([1.0, 1.0, 1.0, weight, weight, weight])
    dirs = _initial_directions(rng, _N_START, 1.0 / weight)
    hval, pts = _support(dirs, c)
    best = int(np.argmin(hval))
    upper, u_best = float(hval[best]), dirs[best]
    zero = CertifiedSolution(0.0, 0.0, u_best, 0, True)
    radius = float(np.max(np.linalg.norm(pts, axis=1)))
    if upper <= _ZERO * radius:
        return zero
    flat = _flat_direction(pts, scale)
    if flat is not None:
        # W lies in a hyperplane through the origin: no interior, Q = 0.
        return zero._replace(direction=flat)

    inner = _InnerHull(pts, scale, float(np.clip(tol / 10.0, 1e-11, 1e-9)), rng)
    lower, stall, restarts = 0.0, 0, 3
    for it in range(1, max_iter + 1):
        if inner.hull is None:  # Qhull failed for good: keep what is proved
            return CertifiedSolution(lower, upper, u_best, it, False)
        normal, dist = inner.facets(_MARGIN * radius)
        order = np.argsort(dist)[:_PER_STEP]
        u, dist = normal[order], dist[order]
        hval, new = _support(u, c)
        progress = False
        if dist[0] <= 0.0 and hval[0] <= 0.0:
            # The facet normal separates: every contact pushes against u, so Q = 0 exactly.
            return zero._replace(direction=u[0], iterations=it)
        if dist[0] > lower:
            lower, progress = float(dist[0]), True
        j = int(np.argmin(hval))
        if hval[j] < upper:
            upper, u_best, progress = float(hval[j]), u[j], True
        if upper <= _ZERO * radius:
            return zero._replace(direction=u_best, iterations=it)
        # Both bounds are rigorous (up to roundoff), so this only guards against lower > upper by
        # a few ulps.
        lower = min(lower, upper)
        if lower > 0.0 and upper - lower <= tol * upper:
            return CertifiedSolution(lower, upper, u_best, it, True)
        stall = 0 if progress else stall + 1
        # Only points clearly beyond their facet cut anything off; the rest are roundoff.
        keep = (hval - dist > _ZERO * radius) & inner.novel(new, _ZERO * radius * weight)
        if stall >= _STALL or not np.any(keep):
            if restarts == 0:
                break
            # Stuck on a facet Qhull merged within its roundoff (its support point is a vertex
            # already): a fresh random shrink changes the merges.
            restarts, stall = restarts - 1, 0
            inner.rebuild()
            continue
        inner.add(new[keep])
    return CertifiedSolution(lower, upper, u_best, it, False)


def certified_q(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
    torsion: ArrayLike = 0.0,
    tol: float = 1e-8,
    max_iter: int = 400,
) -> CertifiedQ:
    """Certified bracket ``lower <= Q <= upper`` for a grasp ``(n, 3)`` or a batch ``(..., n, 3)``.

    Args:
      contacts, normals: ``(..., n, 3)``; normals point into the object.
      com: ``(3,)`` or ``(..., 3)``.
      mu, torque_scale, torsion: scalars or batch-shaped.
      norm: ``"linf"`` (Minkowski sum) or ``"l1"`` (hull of the union).
      tol: relative gap ``(upper - lower) / upper`` to reach.
      max_iter: refinement steps per grasp; a grasp that runs out keeps its wider bracket.

    Returns:
      :class:`CertifiedQ` of arrays with the batch shape; ``(0, 0)`` for grasps proved not force
      closure. See :func:`certified_solve` for one grasp with its direction and convergence flag.
    """
    norm = as_norm(norm)
    _check_loop(tol, max_iter)
    g = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale, torsion=torsion)
    batch = g.batch_shape
    flat = [np.asarray(x, dtype=np.float64) for x in g.flatten()]
    lo = np.empty(flat[0].shape[0])
    hi = np.empty_like(lo)
    for b in range(lo.size):
        args = [x[b] for x in flat]
        sol = _solve(_prepare(*args, norm), float(args[4]), tol, max_iter, 0)
        lo[b], hi[b] = sol.lower, sol.upper
    return CertifiedQ(lo.reshape(batch), hi.reshape(batch))
