"""A signed grasp-quality surrogate: informative outside force closure, equal to Q inside.

Ferrari–Canny ``Q = min_{|u|=1} h(u)`` is 0 on every grasp that is not force closure, and so is its
gradient: a random start that is not force closure gives an optimiser nothing to follow. With the
contact values ``a_i(u)`` of :mod:`jaxgws.solver.support` and ``m(u) = max_i a_i(u)`` define

    s(u) = h(u) + min(0, m(u)),        S = min_{|u|=1} s(u).

**Claim.** ``S = Q`` on force-closure grasps, and ``S = -dist(0, K) < 0`` otherwise, where
``K = conv(D_1 u ... u D_n)`` is the hull of the contacts' *base disks* in wrench space,
``D_i = {(f, lam r_i x f) : f = n_i + mu t, t . n_i = 0, |t| <= 1}``. The same holds for both
norms (L-inf ``h = sum_i max(0, a_i)``, L1 ``h = max(0, m)``; for L1, ``s = m`` exactly). Soft fingers
(torsion ``gamma > 0``) change only ``D_i``, which then holds the torsional moments
``lam tau n_i``, ``(t, tau / gamma)`` in the unit ball: the proof reads the same.

*Proof.* ``a_i(u)`` is the support function of ``D_i`` (the largest ``u . w`` over the truncated
cone is attained on its base circle), so ``m(u) = max_i a_i(u)`` is the support function
``h_K(u)`` of ``K``. For both norms ``h(u) > 0`` iff ``m(u) > 0`` (a sum or max of
``max(0, a_i)`` is positive iff some ``a_i`` is), and where ``m(u) <= 0`` every ``a_i(u) <= 0`` so
``h(u) = 0`` and ``s(u) = m(u)``.

- Force closure means the origin is interior to the wrench set ``W``, i.e. ``h(u) > 0`` for every
  unit ``u``; then ``m(u) > 0`` everywhere, ``min(0, m) = 0`` and ``s = h``: ``S = Q``.
- Otherwise some unit ``u0`` has ``h(u0) = 0``, hence ``m(u0) <= 0`` and ``s(u0) = m(u0) <= 0``;
  on the set where ``m >= 0`` we have ``s = h >= 0``, so ``S = min(0, min_{|u|=1} m(u))``. The
  origin is not interior to ``K`` (a separating ``u0`` exists), and for a compact convex ``K`` not
  containing the origin in its interior ``min_{|u|=1} h_K(u) = -dist(0, K)`` (minimax:
  ``min_{|u|<=1} max_{w in K} u.w = max_{w in K} min_{|u|<=1} u.w = -min_{w in K} |w|``, and the
  minimiser ``u = -w*/|w*|`` is a unit vector when ``w* != 0``). So ``S = -dist(0, K) <= 0``.

Both branches are continuous and meet at 0 on the boundary of force closure (``Q -> 0`` and
``dist(0, K) -> 0``), so ``S`` is a continuous signed measure of how far a grasp is from losing (or
reaching) force closure, and it is negative on clearly non-force-closure grasps. Outside force
closure ``-S`` is the distance to the convex set ``K``, so its minimisation over the unit *ball*
is a convex problem and local descent finds it.

**Gradients** (Danskin / envelope theorem): for a minimiser ``u*``, ``dS/dp = ds(u*; p)/dp`` with
``u*`` held fixed. :func:`signed_quality` finds ``u*`` under ``stop_gradient`` with a batched
multistart descent, then evaluates ``s`` at it, so ``jax.grad`` differentiates only one support
evaluation (:func:`envelope_value`: outside force closure the gradient uses the weights of the
nearest hull point, exact even where several contacts tie). The descent is approximate: ``S`` it reports is an *upper bound* on the true minimum
(``s`` of an actual unit direction), tight to a few 1e-3 relative on YCB grasps with the defaults.
Use the exact solver (:mod:`jaxgws.quality`) for final scores.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from jaxgws.grasp import ArrayLike, Grasp, make_grasp
from jaxgws.solver.norms import LINF, Norm, as_norm
from jaxgws.solver.numerics import torque_preconditioner, unit
from jaxgws.solver.support import contact_values, lever_arms


class SignedQuality(NamedTuple):
    """Signed surrogate of a batch of grasps with batch shape ``B``.

    Attributes:
      value: ``B`` surrogate ``S = s(u*)`` (upper bound on ``min_u s``); ``= Q`` (up to the
        accuracy of the descent) on force-closure grasps, ``< 0`` outside force closure.
      direction: ``B + (6,)`` unit minimising direction ``u*``.
      directions: ``B + (K, 6)`` every start after descent (reuse them as warm starts).
      force_closure: ``B`` bool, ``value > 0``.
    """

    value: jax.Array
    direction: jax.Array
    directions: jax.Array
    force_closure: jax.Array


def surrogate_value(u: jax.Array, grasp: Grasp, norm: Norm = LINF) -> jax.Array:
    """``s(u) = h(u) + min(0, max_i a_i(u))`` for one grasp and one direction ``u`` ``(6,)``."""
    a = contact_values(u, grasp)
    return norm.combine(a) + jnp.minimum(0.0, jnp.max(a))


def _project_simplex(x: jax.Array) -> jax.Array:
    """Euclidean projection of ``x`` ``(n,)`` onto the probability simplex (sort-based)."""
    n = x.shape[0]
    srt = jnp.sort(x)[::-1]
    css = jnp.cumsum(srt) - 1.0
    k = jnp.arange(1, n + 1, dtype=x.dtype)
    cond = srt - css / k > 0
    rho = jnp.max(jnp.where(cond, jnp.arange(n), 0))
    theta = css[rho] / (rho + 1.0)
    return jnp.maximum(x - theta, 0.0)


def support_points(u: jax.Array, grasp: Grasp) -> jax.Array:
    """``(n, 6)`` wrench of each contact's base-disk point that attains ``a_i(u)``.

    ``f_i = n_i + mu t_i`` and torsional moment ``gamma s_i`` with ``(t_i, s_i)`` the unit vector
    along ``(mu v_t, gamma lam (u_t . n_i))`` (the centre ``n_i`` where it vanishes), wrench
    ``(f_i, lam (r_i x f_i + gamma s_i n_i))``; hard fingers have ``gamma = 0``.
    """
    arms = grasp.torque_scale * (grasp.contacts - grasp.com)
    v = u[:3] + jnp.cross(u[3:], arms)
    vn = jnp.sum(v * grasp.normals, axis=-1)
    vt = v - vn[:, None] * grasp.normals
    twist = grasp.torsion * grasp.torque_scale * (grasp.normals @ u[3:])
    tangential = jnp.concatenate([grasp.mu * vt, twist[:, None]], axis=-1)
    sq = jnp.sum(tangential * tangential, axis=-1, keepdims=True)
    ok = sq > 0
    t = jnp.where(ok, tangential / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    f = grasp.normals + grasp.mu * t[:, :3]
    moment = grasp.torsion * grasp.torque_scale * t[:, 3:]
    return jnp.concatenate([f, jnp.cross(arms, f) + moment * grasp.normals], axis=-1)


def hull_weights(points: jax.Array, iters: int = 200) -> jax.Array:
    """Weights ``(n,)`` on the simplex of the point of ``conv(points)`` nearest the origin.

    ``points``: ``(n, 6)``; accelerated projected gradient (FISTA) on ``|points.T @ w|^2``.
    """
    gram = points @ points.T
    lip = jnp.maximum(jnp.trace(gram), 1e-300)
    n = points.shape[0]
    w0 = jnp.full((n,), 1.0 / n, points.dtype)

    def body(carry, _):
        w, y, t = carry
        w_new = _project_simplex(y - (gram @ y) / lip)
        t_new = 0.5 * (1.0 + jnp.sqrt(1.0 + 4.0 * t * t))
        y = w_new + ((t - 1.0) / t_new) * (w_new - w)
        return (w_new, y, t_new), None

    (w, _, _), _ = jax.lax.scan(body, (w0, w0, jnp.ones((), points.dtype)), None, length=iters)
    return w


def envelope_value(u: jax.Array, grasp: Grasp, norm: Norm = LINF) -> jax.Array:
    """``s(u)`` at a (fixed) minimiser ``u``, with the envelope-theorem gradient w.r.t. the grasp.

    The value is :func:`surrogate_value`. Where ``max_i a_i(u) <= 1e-12`` (outside force closure,
    ``S = -dist(0, K)``) the gradient is ``sum_i w_i grad a_i(u)`` with ``w`` the weights of the
    nearest point of the hull of the support points (:func:`hull_weights`): the exact gradient of
    ``-dist(0, K)`` at its minimiser even when several contacts tie, where the plain gradient of
    ``max_i a_i`` would pick one of them. Inside force closure it is the gradient of ``h(u)``.
    """
    a = contact_values(u, grasp)
    value = norm.combine(a) + jnp.minimum(0.0, jnp.max(a))
    pts = jax.lax.stop_gradient(support_points(u, grasp))
    w = jax.lax.stop_gradient(hull_weights(pts))
    # On the boundary of force closure (h(u) = 0 up to rounding) the hull weights are the right
    # first-order information too: use them there as well.
    outside = jax.lax.stop_gradient(jnp.max(a) <= 1e-12)
    smooth = jnp.where(outside, jnp.sum(w * a), norm.combine(a))
    return jax.lax.stop_gradient(value) + smooth - jax.lax.stop_gradient(smooth)


def _smooth_values(u: jax.Array, grasp: Grasp, width: jax.Array) -> jax.Array:
    """Contact values with the tangential norm smoothed: ``v_n + sqrt(mu^2 |v_t|^2 + width^2)``."""
    arms = grasp.torque_scale * (grasp.contacts - grasp.com)
    v = u[:3] + jnp.cross(u[3:], arms)
    vn = jnp.sum(v * grasp.normals, axis=-1)
    vt = v - vn[:, None] * grasp.normals
    twist = grasp.torsion * grasp.torque_scale * (grasp.normals @ u[3:])
    sq = grasp.mu**2 * jnp.sum(vt * vt, axis=-1) + twist**2
    return vn + jnp.sqrt(sq + width**2) - width


def _smooth_surrogate(u: jax.Array, grasp: Grasp, norm: Norm, width: jax.Array) -> jax.Array:
    """Smoothed ``s``: softplus hinges and a log-sum-exp max, all of width ``width``."""
    a = _smooth_values(u, grasp, width)
    soft_max = width * jax.nn.logsumexp(a / width)
    return norm.surrogate_smooth(a, width, soft_max) + jnp.minimum(0.0, soft_max)


def torque_weight(grasp: Grasp) -> jax.Array:
    """``(6,)`` preconditioner ``s`` of one grasp: directions are ``u = normalise(s * z)``."""
    return torque_preconditioner(lever_arms(grasp))


def to_direction(z: jax.Array, scale: jax.Array) -> jax.Array:
    """Unit direction ``u = normalise(s * z)`` from preconditioned coordinates ``z``."""
    return unit(scale * z)


def from_direction(u: jax.Array, scale: jax.Array) -> jax.Array:
    """Inverse of :func:`to_direction` (up to scale): ``z = normalise(u / s)``."""
    return unit(u / scale)


def _adam() -> optax.GradientTransformation:
    """Adam's scaling of the tangential gradients (the step length is applied by the caller)."""
    return optax.scale_by_adam(b1=0.9, b2=0.999, eps=1e-12)


class DescentSettings(NamedTuple):
    """Static settings of :func:`descend`.

    Attributes:
      iters: Adam steps per start.
      lr, lr_final: step length, decaying geometrically from ``lr`` to ``lr_final``.
      smoothing, smoothing_final: width of the smoothing relative to ``|s|``, decaying the same way.
    """

    iters: int = 300
    lr: float = 0.1
    lr_final: float = 1e-4
    smoothing: float = 0.3
    smoothing_final: float = 1e-4


def _tangent_gradient(smooth, zk: jax.Array, width: jax.Array) -> jax.Array:
    """Gradient of ``smooth`` at the unit ``zk`` ``(6,)``, projected on the sphere's tangent."""
    g = jax.grad(smooth)(zk, width)
    return g - (g @ zk) * zk


class _Path(NamedTuple):
    """State of :func:`descend`'s starts (``K`` of them).

    Attributes:
      z: ``(K, 6)`` current unit points; ``value``: ``(K,)`` their exact ``s``.
      adam: Adam's moments ``(K, 6)`` and step count.
      best_z, best_value: ``(K, 6)``, ``(K,)`` the best point of each path so far.
    """

    z: jax.Array
    value: jax.Array
    adam: optax.ScaleByAdamState
    best_z: jax.Array
    best_value: jax.Array


def descend(
    z: jax.Array, grasp: Grasp, *, norm: Norm = LINF, settings: DescentSettings | None = None
) -> tuple[jax.Array, jax.Array]:
    """Multistart smoothed descent of ``s`` over unit directions for ONE grasp (no gradient out).

    Each start ``z_k`` ``(K, 6)`` (preconditioned coordinates, see :func:`to_direction`) takes Adam
    steps on the unit sphere along the tangential gradient of the smoothed surrogate, whose width
    follows the current value (continuation toward the kinks). Returns the best point of each
    path ``(K, 6)`` and its exact ``s`` ``(K,)``.
    """
    grasp = jax.tree_util.tree_map(jax.lax.stop_gradient, grasp)
    scale, o = torque_weight(grasp), DescentSettings() if settings is None else settings
    last = max(o.iters - 1, 1)
    decay, sdecay = (
        (o.lr_final / o.lr) ** (1.0 / last),
        (o.smoothing_final / o.smoothing) ** (1 / last),
    )

    def exact(zk: jax.Array) -> jax.Array:
        return surrogate_value(to_direction(zk, scale), grasp, norm)

    def smooth(zk: jax.Array, width: jax.Array) -> jax.Array:
        return _smooth_surrogate(to_direction(zk, scale), grasp, norm, width)

    def step(path: _Path, t: jax.Array) -> tuple[_Path, None]:
        width = o.smoothing * sdecay**t * jnp.abs(path.value) + 1e-12
        g = jax.vmap(lambda zk, w: _tangent_gradient(smooth, zk, w))(path.z, width)
        update, adam = _adam().update(g, path.adam)
        z = unit(path.z - o.lr * decay**t * update)
        value = jax.vmap(exact)(z)
        better = value < path.best_value
        best_z = jnp.where(better[:, None], z, path.best_z)
        return _Path(z, value, adam, best_z, jnp.where(better, value, path.best_value)), None

    z = unit(jax.lax.stop_gradient(z))
    f0 = jax.vmap(exact)(z)
    path = _Path(z, f0, _adam().init(z), z, f0)
    path, _ = jax.lax.scan(step, path, jnp.arange(o.iters, dtype=z.dtype))
    return path.best_z, path.best_value


class TrackState(NamedTuple):
    """Directions tracked across the steps of an outer optimisation, for ONE grasp.

    Attributes:
      z: ``(K, 6)`` unit preconditioned directions (see :func:`to_direction`).
      adam: Adam's moments ``mu``, ``nu`` ``(K, 6)`` of each direction and its step ``count``.
      eta: ``(K,)`` step length of each direction (grows by 1.2 on success, halves on failure).
    """

    z: jax.Array
    adam: optax.ScaleByAdamState
    eta: jax.Array

    def replace_rows(self, rows: jax.Array, z: jax.Array, keep: jax.Array, eta: float):
        """The state with rows ``rows`` ``(K,)`` of itself, directions ``z`` ``(K, 6)``, and
        fresh moments and step length ``eta`` where ``keep`` ``(K,)`` is false."""
        moments = (jnp.where(keep[:, None], x[rows], 0.0) for x in (self.adam.mu, self.adam.nu))
        adam = self.adam._replace(mu=next(moments), nu=next(moments))
        return TrackState(z, adam, jnp.where(keep, self.eta[rows], eta))


def init_track(z: jax.Array, eta: float = 0.02) -> TrackState:
    """Tracking state with fresh Adam moments at the ``(K, 6)`` directions ``z``."""
    z = unit(z)
    return TrackState(z, _adam().init(z), jnp.full(z.shape[:1], eta, z.dtype))


def track(
    state: TrackState,
    grasp: Grasp,
    *,
    norm: Norm = LINF,
    iters: int = 4,
    lr: float = 0.02,
    smoothing: float = 0.02,
) -> tuple[TrackState, jax.Array]:
    """A few Adam steps of every tracked direction on the smoothed ``s`` of the (moved) grasp.

    The cheap inner loop of grasp synthesis: contacts move a little per outer step, so the
    minimisers move a little too, and each direction keeps descending from where it was (with its
    Adam moments). A step is kept only if the exact ``s`` decreases; its length ``eta`` then grows
    (up to ``lr``), else it halves, so the values never increase for a fixed grasp and the steps
    shrink to the sharpness of the minimum. No gradient flows out.

    Returns:
      ``(state, values (K,))`` with the exact ``s`` of each direction after the steps.
    """
    grasp = jax.tree_util.tree_map(jax.lax.stop_gradient, grasp)
    scale = torque_weight(grasp)

    def exact(zk: jax.Array) -> jax.Array:
        return surrogate_value(to_direction(zk, scale), grasp, norm)

    def smooth(zk: jax.Array, width: jax.Array) -> jax.Array:
        return _smooth_surrogate(to_direction(zk, scale), grasp, norm, width)

    def body(s: TrackState, _: None) -> tuple[TrackState, None]:
        value = jax.vmap(exact)(s.z)
        width = smoothing * jnp.abs(value) + 1e-12
        g = jax.vmap(lambda zk, w: _tangent_gradient(smooth, zk, w))(s.z, width)
        update, adam = _adam().update(g, s.adam)
        trial = unit(s.z - s.eta[:, None] * update)
        better = jax.vmap(exact)(trial) < value
        z = jnp.where(better[:, None], trial, s.z)
        eta = jnp.where(better, jnp.minimum(1.2 * s.eta, lr), jnp.maximum(0.5 * s.eta, 1e-6))
        return TrackState(z, adam, eta), None

    state = jax.tree_util.tree_map(jax.lax.stop_gradient, state)
    state, _ = jax.lax.scan(body, state, None, length=iters)
    return state, jax.vmap(exact)(state.z)


def random_starts(key: jax.Array, count: int, dtype: jnp.dtype = jnp.float32) -> jax.Array:
    """``(count, 6)`` uniformly random unit vectors (preconditioned coordinates)."""
    return unit(jax.random.normal(key, (count, 6), dtype=dtype))


def signed_quality(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    norm: str | Norm = LINF,
    torque_scale: ArrayLike = 1.0,
    starts: int = 32,
    iters: int = 300,
    seed: int = 0,
) -> SignedQuality:
    """Signed surrogate ``S`` of a batch of grasps, differentiable w.r.t. contacts and normals.

    Args:
      contacts, normals: ``(..., n, 3)``; normals point into the object.
      com: ``(3,)`` or ``(..., 3)``.
      mu, torque_scale: scalars or batch-shaped.
      norm: ``"linf"`` or ``"l1"``.
      starts, iters: random starts per grasp and descent steps (see :func:`descend`).
      seed: seed of the random starts.

    Returns:
      :class:`SignedQuality`. ``jax.grad`` of ``value`` is the Danskin gradient ``ds(u*)/dp``.
    """
    norm = as_norm(norm)
    if int(starts) < 1 or int(iters) < 0:
        raise ValueError(f"starts must be >= 1 and iters >= 0, got {starts}, {iters}")
    g = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    batch = g.batch_shape
    flat = g.flatten()
    count = flat.contacts.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(seed), max(count, 1))[:count]
    dtype = flat.contacts.dtype
    z0 = jax.vmap(lambda k: random_starts(k, int(starts), dtype))(keys)
    res = _signed_kernel(flat, z0, norm, int(iters))
    return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), res)


def _signed_one(grasp: Grasp, z0: jax.Array, norm: Norm, iters: int):
    z, values = descend(z0, grasp, norm=norm, settings=DescentSettings(iters=iters))
    scale = jax.lax.stop_gradient(torque_weight(grasp))
    dirs = to_direction(z, scale)
    best = jax.lax.stop_gradient(dirs[jnp.argmin(values)])
    value = envelope_value(best, grasp, norm)
    return SignedQuality(value, best, dirs, value > 0)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _signed_kernel(grasp: Grasp, z0: jax.Array, norm: Norm, iters: int):
    return jax.vmap(_signed_one, in_axes=(0, 0, None, None))(grasp, z0, norm, iters)
