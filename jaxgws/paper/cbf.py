"""The seed paper's continuous boundary formulation (CBF) of Q, as the paper writes it.

Sections 3.3-3.5 of the seed paper: with contact frames ``R_i = [t1_i, t2_i, n_i]`` (inward normal
``n_i`` as the cone axis), ``S_i = lam Skew(p_i - c)`` and cone height ``h = 1``,

    Q = sqrt(2 min(d1f + d1t, d2f + d2t))                                           Eq. (31)

    d1f = min 1/2 || f_11 R_1 u(theta_1) + sum_{i>1} f_1i R_i u_i(theta_1) ||^2        Eq. (36)
    d1t = min 1/2 || sum_i S_i R_i t_1i ||^2,    t_1i in FC                            Eq. (37)
    d2f = min 1/2 || sum_i R_i f_2i ||^2,        f_2i in FC                            Eq. (38)
    d2t = min 1/2 || t_21 S_1 R_1 u(theta_1) + sum_{i>1} t_2i S_i R_i u_i(theta_1) ||^2  Eq. (39)

with ``u(theta) = (mu cos theta, mu sin theta, 1)``, ``u_i = (mu c_i, mu s_i, 1)`` where ``c_i, s_i``
are the paper's affine functions of ``cos theta_1``, Eq. (20) for d1f (entries ``r_jk`` of
``R_i' R_1``) and Eq. (28) for d2t (entries ``s_jk`` of ``(S_i R_i)^-1 S_1 R_1``); the scalar
decision variables lie in ``[eps, 1]`` and the cone members in ``FC = {||x_t|| <= mu x_n,
eps <= x_n <= 1}`` (the paper's Remark: ``eps = 1e-3`` instead of 0 to exclude trivial solutions).

Solvers. d1f and d2t (nonconvex, trigonometric): a projected, damped Newton method over
``(theta_1, f)`` with the box constraints (bound-held variables frozen, a step accepted only if it
decreases the value, so it is a projected-gradient method with Newton scaling), from ``starts``
random starts in parallel (fixed PRNG key); the smallest value is kept. d1t and
d2f (convex SOCPs): :mod:`jaxgws.conic`. Everything is one kernel per grasp, vmapped and jitted.

Deterministic treatments where the paper's formulas are undefined:

- ``(S_i R_i)^-1`` does not exist: ``S_i`` is a 3x3 skew matrix, singular for every grasp. The
  Moore-Penrose pseudo-inverse is used, ``(S_i R_i)^+ = R_i' S_i^+`` with
  ``Skew(r)^+ = -Skew(r) / ||r||^2`` (``0`` when ``r = 0``).
- Eqs. (20) and (28) divide by ``r_32`` (``s_32``); a value with ``|r_32| < r32_guard`` is
  replaced by ``r32_guard`` with the sign of ``r_32`` (``+`` for 0). Values and gradients stay
  finite, but where ``r_32 = 0`` exactly (parallel or antipodal normals, ``R_i' R_1`` with a zero
  ``(3, 2)`` entry) the coefficients are ``~1/r32_guard`` and d1f/d2t become very large.
- Eqs. (20)/(28) use two of the three equations ``[c_i, s_i, -mu] = M [cos, sin, -mu]`` and do
  not enforce ``c_i^2 + s_i^2 = 1``; they are used as written, so ``u_i`` is not a cone
  generator in general, and the result depends on the choice of tangent frames (the
  deterministic frame of :func:`jaxgws.grasp.tangent_frame`).

Known defects (the reason this is a reproduction path, never the default; see DESIGN.md section 2):

- Eq. (11) takes the force and the torque of one contact from two independent cone members, so
  ``F_i x T_i`` is a relaxation of the real 3-dimensional wrench set ``G_i FC``: the value is not
  the Ferrari-Canny Q of the grasp.
- ``S_i`` is always singular, so the coupling of Eq. (28) is built on a matrix that does not exist
  (see the pseudo-inverse above), and Eq. (20)/(28) divide by ``r_32``.
- With the ``eps`` lower bounds the minima are dominated by ``eps`` and by cancellation, not by
  the grasp: force-closure grasps admit internal forces and torques, so d2f and d1t are 0 to
  rounding, and the ``u_i`` of Eqs. (20)/(28) are not unit vectors, so with 4-5 contacts (often
  with 3) d1f or d2t is 0 to rounding as well. Solved to convergence, Q is 1e-17 .. 1e-4 on the
  YCB banana and at most ~5e-14 (rounding noise) on the power drill and bleach cleanser; the paper
  reports 1e-7 .. 1e-3, consistent with its solver stopping earlier. Grasps that are *not* force
  closure score higher: their forces cannot cancel, so d2f ~ eps^2. On the certified banana set of
  ``tests/data`` (15 force-closure, 15 not), 13 of the 15 non-force-closure grasps get a larger
  CBF Q (up to 2.5e-3) than every force-closure grasp (at most 3.3e-5).
- It ranks grasps no better than chance against the exact Q (figures in the README and
  ``benchmarks/results/paper_tables.md``).

Gradients with respect to the contacts, normals and centre of mass use the envelope theorem: the
four problems are solved under ``stop_gradient`` and their objectives re-evaluated, differentiably,
at the fixed solutions (the feasible sets do not depend on the grasp in the local coordinates).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxgws.grasp import ArrayLike, Grasp, contact_frames, make_grasp, skew
from jaxgws.paper import conic


class CBFResult(NamedTuple):
    """CBF values for a batch with batch shape ``B``.

    Attributes:
      q: ``B`` the paper's Q, ``sqrt(2 min(d1f + d1t, d2f + d2t))``.
      d1f: ``B`` Eq. (36).
      d1t: ``B`` Eq. (37).
      d2f: ``B`` Eq. (38).
      d2t: ``B`` Eq. (39).
    """

    q: jax.Array
    d1f: jax.Array
    d1t: jax.Array
    d2f: jax.Array
    d2t: jax.Array


# ----------------------------------------------------------------------------------------------
# Geometry.


def _skew_pinv(r: jax.Array, lam: jax.Array) -> jax.Array:
    """Pseudo-inverse of ``lam skew(r)``: ``-skew(r) / (lam ||r||^2)``; 0 where ``lam r = 0``."""
    sq = lam * lam * jnp.sum(r * r, axis=-1)
    ok = sq > 0
    inv = jnp.where(ok, 1.0 / jnp.where(ok, sq, 1.0), 0.0)
    return -(lam * inv)[..., None, None] * skew(r)


def _coupling(M: jax.Array, mu: jax.Array, guard: float) -> jax.Array:
    """Coefficients ``(a, b, c, d)`` of Eq. (20)/(28): ``c_i = a cos + b``, ``s_i = c cos + d``.

    ``M``: ``(3, 3)`` matrix whose entries are ``r_jk`` (``s_jk``); ``r_32`` is guarded.
    """
    r32 = M[2, 1]
    safe = jnp.where(jnp.abs(r32) >= guard, r32, jnp.where(r32 >= 0, guard, -guard))
    a = M[0, 0] - M[0, 1] * M[2, 0] / safe
    b = (M[0, 1] * (M[2, 2] - 1.0) / safe - M[0, 2]) * mu
    c = M[1, 0] - M[1, 1] * M[2, 0] / safe
    d = (M[1, 1] * (M[2, 2] - 1.0) / safe - M[1, 2]) * mu
    return jnp.stack([a, b, c, d])


class _Geometry(NamedTuple):
    """Per-grasp matrices (``n`` contacts)."""

    R: jax.Array  # (n, 3, 3) R_i
    SR: jax.Array  # (n, 3, 3) S_i R_i
    coef_f: jax.Array  # (n, 4) Eq. (20) coefficients (row 0 unused)
    coef_t: jax.Array  # (n, 4) Eq. (28) coefficients (row 0 unused)
    mu: jax.Array  # ()


def _geometry(grasp: Grasp, guard: float) -> _Geometry:
    R = contact_frames(grasp.normals)
    r = grasp.contacts - grasp.com
    lam = grasp.torque_scale
    SR = lam * skew(r) @ R
    Mf = jnp.einsum("iba,bc->iac", R, R[0])  # R_i' R_1
    SRpinv = jnp.swapaxes(R, -1, -2) @ _skew_pinv(r, lam)  # (S_i R_i)^+ = R_i' S_i^+
    Mt = SRpinv @ SR[0]
    coupling = jax.vmap(lambda m: _coupling(m, grasp.mu, guard))
    return _Geometry(R, SR, coupling(Mf), coupling(Mt), grasp.mu)


def _directions(theta: jax.Array, coef: jax.Array, mu: jax.Array) -> jax.Array:
    """``(n, 3)`` vectors ``u_i(theta_1)`` (local frames): row 0 ``u(theta)``, rows ``i > 1`` Eq. (20)."""
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    ci = coef[:, 0] * cos + coef[:, 1]
    si = coef[:, 2] * cos + coef[:, 3]
    ci = ci.at[0].set(cos)
    si = si.at[0].set(sin)
    return jnp.stack([mu * ci, mu * si, jnp.ones_like(ci)], axis=-1)


def _trig_vectors(theta: jax.Array, B: jax.Array, coef: jax.Array, mu: jax.Array) -> jax.Array:
    """``(3, n)`` matrix ``V`` with columns ``B_i u_i(theta)``: the objective is ``1/2 ||V f||^2``."""
    return jnp.einsum("iab,ib->ai", B, _directions(theta, coef, mu))


def _trig_objective(theta, f, B, coef, mu):
    v = _trig_vectors(theta, B, coef, mu) @ f
    return 0.5 * jnp.dot(v, v)


def _cone_objective(x, B):
    v = jnp.einsum("iab,ib->a", B, x)
    return 0.5 * jnp.dot(v, v)


# ----------------------------------------------------------------------------------------------
# d1f, d2t: multistart projected Newton.


def _newton_one(theta, f, B, coef, mu, eps, steps):
    """Projected, damped Newton from one start; returns ``(theta, f, value)``.

    The objective is ``1/2 ||r(x)||^2`` with ``r = V(theta) f`` in R^3 and ``x = (theta, f)``. Each
    iteration takes the step ``-(H_F + lam diag(J_F'J_F))^-1 g_F`` on the free variables ``F``
    (``theta`` and every ``f_i`` not held at a bound by its gradient ``g``), with the exact
    Hessian ``H`` and a Marquardt scaling, projects it onto ``[eps, 1]`` and accepts it if the
    value decreases (then ``lam /= 3``), else rejects it and raises ``lam`` (x 4). A large ``lam``
    gives a short scaled projected-gradient step, so the value never increases; near a minimum the
    steps become Newton steps on the free variables (quadratic convergence, also where the
    residual is not zero, which plain Gauss-Newton or gradient steps handle slowly).
    """
    dtype = f.dtype
    n = f.shape[0]

    def resid(x):
        return _trig_vectors(x[0], B, coef, mu) @ x[1:]

    def value(x):
        r = resid(x)
        return 0.5 * jnp.dot(r, r)

    lower = jnp.concatenate([jnp.full((1,), -jnp.inf, dtype), jnp.full((n,), eps, dtype)])
    upper = jnp.concatenate([jnp.full((1,), jnp.inf, dtype), jnp.ones((n,), dtype)])
    tiny = jnp.finfo(dtype).tiny

    def body(_, carry):
        x, val, lam = carry
        r = resid(x)
        J = jax.jacfwd(resid)(x)
        g = J.T @ r
        held = ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))
        free = ~held
        gn = J.T @ J
        H = jax.hessian(value)(x)
        dscale = jnp.maximum(jnp.diag(gn), 1e-12 * jnp.max(jnp.diag(gn)) + tiny)
        mask = free[:, None] & free[None, :]
        A = jnp.where(mask, H + lam * jnp.diag(dscale), 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
        step = -jnp.linalg.solve(A, jnp.where(free, g, 0.0))
        x_new = jnp.clip(x + jnp.where(free, step, 0.0), lower, upper)
        val_new = value(x_new)
        ok = jnp.isfinite(val_new) & (val_new < val)
        x = jnp.where(ok, x_new, x)
        val = jnp.where(ok, val_new, val)
        lam = jnp.clip(jnp.where(ok, lam / 3.0, lam * 4.0), 1e-12, 1e12)
        return x, val, lam

    x0 = jnp.concatenate([theta[None], f])
    x, val, _ = jax.lax.fori_loop(0, steps, body, (x0, value(x0), jnp.asarray(1e-3, dtype)))
    return x[0], x[1:], val


def _multistart(B, coef, mu, eps, thetas, fs, steps):
    """Best ``(theta, f)`` over the starts (``thetas``: ``(s,)``, ``fs``: ``(s, n)``)."""
    run = jax.vmap(lambda t, f: _newton_one(t, f, B, coef, mu, eps, steps))
    theta, f, val = run(thetas, fs)
    best = jnp.argmin(jnp.where(jnp.isfinite(val), val, jnp.inf))
    return theta[best], f[best]


# ----------------------------------------------------------------------------------------------
# d1t, d2f: conic least squares.


def _cone_solve(B, mu, eps, options):
    n = B.shape[0]
    M = jnp.transpose(B, (1, 0, 2)).reshape(3, 3 * n)  # [B_1 ... B_n]
    prob, cones = conic.least_squares(M, mu, eps, 1.0)
    sol = conic.solve(prob, cones, **dict(options))
    return sol.z.reshape(n, 3)  # exactly in the cones


# ----------------------------------------------------------------------------------------------
# Kernel and public function.


def _cbf_one(grasp, thetas, us, eps, guard, steps, options):
    geo = _geometry(grasp, guard)
    const = jax.lax.stop_gradient(geo)
    eps_c = jax.lax.stop_gradient(eps)
    lo = jnp.log(eps_c)
    fs = jnp.exp(lo + us * (0.0 - lo))  # log-uniform starts in [eps, 1]
    # The paper's parallelism: d1f and d2t as one vmapped solve, d1t and d2f as another.
    pair_b = jnp.stack([const.R, const.SR])
    pair_coef = jnp.stack([const.coef_f, const.coef_t])
    theta, f = jax.vmap(lambda b, c: _multistart(b, c, const.mu, eps_c, thetas, fs, steps))(
        pair_b, pair_coef
    )
    x = jax.vmap(lambda b: _cone_solve(b, const.mu, eps_c, options))(jnp.stack([const.SR, const.R]))
    # Envelope theorem: re-evaluate the objectives at the fixed solutions with live geometry.
    d1f = _trig_objective(theta[0], f[0], geo.R, geo.coef_f, geo.mu)
    d2t = _trig_objective(theta[1], f[1], geo.SR, geo.coef_t, geo.mu)
    d1t = _cone_objective(x[0], geo.SR)
    d2f = _cone_objective(x[1], geo.R)
    dmin = jnp.minimum(d1f + d1t, d2f + d2t)
    ok = dmin > 0
    q = jnp.where(ok, jnp.sqrt(2.0 * jnp.where(ok, dmin, 1.0)), 0.0)
    return CBFResult(q, d1f, d1t, d2f, d2t)


@functools.partial(jax.jit, static_argnames=("guard", "steps", "options"))
def _cbf_batch(grasp, thetas, us, eps, guard, steps, options):
    return jax.vmap(lambda g: _cbf_one(g, thetas, us, eps, guard, steps, options))(grasp)


def q_distance(
    contacts: ArrayLike,
    normals: ArrayLike,
    com: ArrayLike,
    *,
    mu: ArrayLike,
    eps: float = 1e-3,
    torque_scale: ArrayLike = 1.0,
    starts: int = 32,
    steps: int = 50,
    seed: int = 0,
    r32_guard: float = 1e-9,
    **solver_options,
) -> CBFResult:
    """The seed paper's CBF Q, Eqs. (31), (36)-(39), with ``eps`` lower bounds and ``h = 1``.

    Not the Ferrari-Canny Q (see the module docstring for the defects); use it to reproduce the
    paper's tables.

    Args:
      contacts: ``(..., n, 3)`` contact points.
      normals: ``(..., n, 3)`` inward normals.
      com: ``(3,)`` or ``(..., 3)`` centre of mass.
      mu: friction coefficient (scalar or batch-shaped).
      eps: lower bound of the decision variables (the paper's Remark), ``0 < eps < 1``.
      torque_scale: ``lam`` in ``S_i = lam Skew(p_i - c)`` (the paper: 1).
      starts: random starts of the d1f/d2t solves (the same for every grasp).
      steps: projected Newton iterations per start.
      seed: PRNG seed of the starts.
      r32_guard: smallest ``|r_32|`` used as a divisor in Eqs. (20)/(28).
      **solver_options: static options of :func:`jaxgws.conic.solve` for d1t/d2f.

    Returns:
      :class:`CBFResult` with batch shape ``B`` (the broadcast batch shape of the inputs).

    Raises:
      ValueError, TypeError: invalid input (see :func:`jaxgws.grasp.make_grasp`) or options.
    """
    grasp = make_grasp(contacts, normals, com, mu=mu, torque_scale=torque_scale)
    if not isinstance(eps, (int, float)) or not 0.0 < float(eps) < 1.0:
        raise ValueError(f"eps must be a number in (0, 1), got {eps!r}")
    for name, val in (("starts", starts), ("steps", steps)):
        if not isinstance(val, int) or isinstance(val, bool) or val < 1:
            raise ValueError(f"{name} must be a positive int, got {val!r}")
    if not isinstance(r32_guard, (int, float)) or not float(r32_guard) > 0.0:
        raise ValueError(f"r32_guard must be > 0, got {r32_guard!r}")
    dtype = grasp.contacts.dtype
    k_theta, k_f = jax.random.split(jax.random.PRNGKey(seed))
    thetas = jax.random.uniform(k_theta, (starts,), dtype, 0.0, 2.0 * jnp.pi)
    us = jax.random.uniform(k_f, (starts, grasp.n_contacts), dtype)
    flat = grasp.flatten()
    out = _cbf_batch(
        flat,
        thetas,
        us,
        jnp.asarray(eps, dtype),
        float(r32_guard),
        int(steps),
        tuple(sorted(solver_options.items())),
    )
    batch = grasp.batch_shape
    return CBFResult(*(v.reshape(batch) for v in out))
