"""jaxgws.hands: MJCF loading, MJX kinematics, the object's distance field, the synthesis loop."""

import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mujoco.mjx")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jaxgws  # noqa: E402
from jaxgws.geometry.surface import closest_point_mesh, surface_arrays  # noqa: E402
from jaxgws.hands import HandPose, HandSynthesisOptions, load, synthesize  # noqa: E402
from jaxgws.hands import loop as L  # noqa: E402
from jaxgws.hands.energy import (  # noqa: E402
    EXACT_Q,
    FRICTIONLESS,
    energy_of,
    frictionless_residual,
    frictionless_term,
)
from jaxgws.hands.field import build_field, exact_query, query  # noqa: E402
from jaxgws.hands.kinematics import forward, local_frames  # noqa: E402
from jaxgws.hands.loop import initial_poses, rescore  # noqa: E402
from jaxgws.hands.model import import_mujoco  # noqa: E402
from jaxgws.solver.norms import LINF  # noqa: E402
from jaxgws.synthesis.surrogate import envelope_value  # noqa: E402


@pytest.fixture(scope="module")
def allegro():
    return load("allegro")


@pytest.fixture(scope="module")
def mustard():
    return jaxgws.load_mesh("006_mustard_bottle")


def _mj_geoms(hand, q):
    mujoco, _ = import_mujoco()
    data = mujoco.MjData(hand.mj_model)
    data.qpos[:] = q
    mujoco.mj_kinematics(hand.mj_model, data)
    return data.geom_xpos.copy(), data.geom_xmat.reshape(-1, 3, 3).copy()


def test_allegro_model(allegro):
    assert len(allegro.joint_names) == 16 and allegro.mj_model.nu == 16
    assert allegro.contact_names == ("ff_tip", "mf_tip", "rf_tip", "th_tip")
    assert np.all(allegro.joint_low < allegro.joint_high)
    assert np.all(
        (allegro.default_open >= allegro.joint_low) & (allegro.default_open <= allegro.joint_high)
    )


def test_kinematics_match_mujoco(allegro):
    rng = np.random.default_rng(0)
    qs = rng.uniform(allegro.joint_low, allegro.joint_high, size=(4, 16))
    fk = jax.jit(jax.vmap(lambda q: local_frames(allegro, q)))(jnp.asarray(qs))
    for q, pos, rot in zip(qs, np.asarray(fk.pos), np.asarray(fk.rot), strict=True):
        ref_pos, ref_rot = _mj_geoms(allegro, q)
        np.testing.assert_allclose(pos, ref_pos, atol=1e-9)
        np.testing.assert_allclose(rot, ref_rot, atol=1e-9)


# A hinge with a reference angle and an off-origin anchor, a slide, a tilted body, a geom on the
# world body and a body without a joint; the bodies of "two_joints" carry two joints (MJX),
# those of "refs" one each (the chain).
_SMALL = """<mujoco><worldbody>
  <geom name="mount" type="box" size="0.01 0.01 0.01" pos="0.05 0 -0.02" quat="0.7 0.2 0.7 0"/>
  <body name="palm"><geom name="palm" size="0.02"/>
  <body name="fixed" pos="0.01 -0.02 0.01" euler="10 20 30"><geom name="knuckle" size="0.005"
    type="capsule" fromto="0 0 0 0.01 0.01 0"/></body>
  <body name="f" pos="0.01 0.02 0.03" quat="0.9 0.1 0.3 0.2">
    <joint name="a" axis="0 1 1" pos="0 0 0.01" range="-1 1" ref="0.2"/>
    <geom name="tip_a" type="capsule" size="0.01 0.02" pos="0 0.01 0.04" quat="1 0.5 0 0"/>
    <body name="g" pos="0 0 0.05"><joint name="b" type="slide" axis="1 0 1" range="0 0.03"/>
      {}<geom name="tip_b" size="0.01"/></body>
  </body></body></worldbody></mujoco>"""
_SECOND = {
    "two_joints": '<joint name="c" axis="1 0 0" pos="0.01 0 0" range="-1 1"/>',
    "refs": '<body name="h" pos="0 0.01 0"><joint name="c" axis="1 0 0" pos="0.01 0 0"'
    ' range="-1 1"/><geom name="tip_c" size="0.01"/></body>',
}


def test_chain_follows_the_model_not_its_path(tmp_path):
    # A file rewritten at the same path and loaded again gets its own kinematics.
    from jaxgws.hands.kinematics import geom_frames

    path, tips = tmp_path / "h.xml", []
    for z in (0.05, 0.10):
        xml = _SMALL.format("").replace('name="g" pos="0 0 0.05"', f'name="g" pos="0 0 {z}"')
        path.write_text(xml)
        hand = load(str(path), contacts=["tip_a", "tip_b"])
        pose = HandPose(
            jnp.zeros(3), jnp.asarray([1.0, 0.0, 0.0, 0.0]), jnp.asarray(hand.joint_low)
        )
        ref_pos, _ = _mj_geoms(hand, np.asarray(hand.joint_low))
        np.testing.assert_allclose(np.asarray(geom_frames(hand, pose).pos), ref_pos, atol=1e-9)
        tips.append(ref_pos)
    assert np.max(np.linalg.norm(tips[1] - tips[0], axis=1)) > 0.049  # the 5 cm move


@pytest.mark.parametrize("name", ["allegro", "parallel-jaw", "two_joints", "refs"])
def test_chain_kinematics_match_mujoco(name, tmp_path):
    # The loop's kinematics (the chain; MJX where a body has two joints) against MuJoCo's C
    # mj_kinematics, and the chain's gradient against MuJoCo's finite differences.
    from jaxgws.hands.kinematics import geom_frames, hand_chain, quat_to_mat

    if name in _SECOND:
        path = tmp_path / f"{name}.xml"
        path.write_text(_SMALL.format(_SECOND[name]))
        hand = load(str(path), contacts=["tip_a", "tip_b"])
    else:
        hand = load(name)
    assert (hand_chain(hand) is None) == (name == "two_joints")
    rng = np.random.default_rng(1)
    qs = rng.uniform(hand.joint_low, hand.joint_high, size=(3, len(hand.joint_low)))
    quat = rng.normal(size=(3, 4))
    pose = HandPose(jnp.asarray(rng.normal(size=(3, 3))), jnp.asarray(quat), jnp.asarray(qs))
    fk = jax.jit(jax.vmap(lambda p: geom_frames(hand, p)))(pose)
    for i in range(3):
        ref_pos, ref_rot = _mj_geoms(hand, qs[i])
        wrist = np.asarray(quat_to_mat(jnp.asarray(quat[i])))
        np.testing.assert_allclose(fk.pos[i], ref_pos @ wrist.T + pose.wrist_pos[i], atol=1e-9)
        np.testing.assert_allclose(fk.rot[i], np.einsum("ij,gjk->gik", wrist, ref_rot), atol=1e-9)
    if name == "two_joints":
        return
    # Gradient: central differences of MuJoCo's positions.
    w = rng.normal(size=fk.pos.shape[1:])
    at = HandPose(jnp.zeros(3), jnp.eye(4)[0], jnp.asarray(qs[0]))
    ours = jax.jit(jax.grad(lambda p: jnp.sum(w * geom_frames(hand, p).pos)))(at).joints
    eps = 1e-6
    fd = [
        np.sum(w * (_mj_geoms(hand, qs[0] + d)[0] - _mj_geoms(hand, qs[0] - d)[0])) / (2 * eps)
        for d in eps * np.eye(len(qs[0]))
    ]
    assert np.abs(fd).max() > 1e-3
    np.testing.assert_allclose(ours, fd, atol=1e-7)


def test_wrist_pose_applied(allegro):
    q = allegro.default_open
    quat = np.array([np.cos(0.4), 0.0, np.sin(0.4), 0.0])  # 0.8 rad about y
    shift = np.array([0.1, -0.2, 0.3])
    frames = forward(allegro, HandPose(shift[None], quat[None], q[None]))
    ref_pos, _ = _mj_geoms(allegro, q)
    c, s = np.cos(0.8), np.sin(0.8)
    rot = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    np.testing.assert_allclose(np.asarray(frames.pos[0]), ref_pos @ rot.T + shift, atol=1e-9)


def test_contact_gradient_matches_finite_differences(allegro):
    tip = allegro.contact_geoms[3]  # thumb: its chain has all four joint axes
    q0 = np.array([0.1, 0.5, 0.4, 0.3] * 3 + [0.9, 0.4, 0.5, 0.3])
    jac = np.asarray(
        jax.jit(jax.jacfwd(lambda q: local_frames(allegro, q).pos[tip]))(jnp.asarray(q0))
    )
    eps = 1e-6
    fd = np.zeros((3, 16))
    for j in range(16):
        dq = np.zeros(16)
        dq[j] = eps
        fd[:, j] = (_mj_geoms(allegro, q0 + dq)[0][tip] - _mj_geoms(allegro, q0 - dq)[0][tip]) / (
            2 * eps
        )
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    assert np.abs(jac[:, 12:]).max() > 1e-3 and np.abs(jac[:, :12]).max() == 0


def test_field_against_trimesh(mustard):
    import trimesh

    field = build_field(mustard, nodes=32)
    rng = np.random.default_rng(1)
    pts = mustard.vertices[rng.integers(0, len(mustard.vertices), 40)] + rng.normal(
        0, 0.01, (40, 3)
    )
    ref = -trimesh.proximity.signed_distance(mustard.trimesh, pts)  # trimesh: positive inside
    exact = exact_query(mustard, pts)
    # Brute force over every face (trimesh's own closest point misses faces by ~1e-5 m at times).
    surf = surface_arrays(mustard)
    brute = jax.jit(jax.vmap(lambda p: closest_point_mesh(p, surf)))(jnp.asarray(pts))
    np.testing.assert_allclose(exact.point, np.asarray(brute.point), atol=1e-9)
    np.testing.assert_allclose(exact.distance, np.sign(ref) * np.asarray(brute.distance), atol=1e-9)
    np.testing.assert_allclose(exact.distance, ref, atol=2e-5)
    closest = exact.point
    near = jax.jit(query)(field, jnp.asarray(pts))
    # Trilinear interpolation: errors well below one node spacing (5 to 9 mm here), smallest near
    # the surface; deep inside, near the medial axis where the distance has a kink, larger.
    h = float(field.spacing.max())
    err = np.abs(np.asarray(near.distance) - ref)
    assert err[np.abs(ref) < 0.005].max() < 0.2 * h and err.max() < 0.3 * h
    assert np.median(err) < 0.02 * h
    assert np.abs(np.asarray(near.point) - closest)[np.abs(ref) < 0.005].max() < 0.3 * h
    n = np.asarray(near.normal)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-9)
    grad = np.asarray(jax.vmap(jax.grad(lambda x: query(field, x).distance))(jnp.asarray(pts)))
    assert np.all(np.isfinite(grad))
    # The distance gradient points out of the object, against the inward normal.
    assert np.all(np.einsum("ij,ij->i", grad, n) < -0.5)


def test_query_distance_is_the_distance_of_query(mustard):
    from jaxgws.hands.field import query_distance

    field = build_field(mustard, nodes=12)
    rng = np.random.default_rng(4)
    lo, hi = mustard.trimesh.bounds
    pts = jnp.asarray(rng.uniform(lo - 0.1, hi + 0.1, (64, 3)))  # some beyond the grid
    both = jax.jit(
        lambda x: (
            query(field, x).distance,
            query_distance(field, x),
            jax.grad(lambda y: jnp.sum(query(field, y).distance))(x),
            jax.grad(lambda y: jnp.sum(query_distance(field, y)))(x),
        )
    )
    full, alone, g_full, g_alone = (np.asarray(a) for a in both(pts))
    assert np.ptp(full) > 0.05
    np.testing.assert_allclose(alone, full, rtol=0, atol=1e-15)
    np.testing.assert_allclose(g_alone, g_full, rtol=1e-12, atol=1e-15)


def test_corners_match_the_field(mustard):
    from jaxgws.hands.field import corners, query_distance

    field = build_field(mustard, nodes=12)
    rng = np.random.default_rng(5)
    lo, hi = mustard.trimesh.bounds
    pts = jnp.asarray(rng.uniform(lo - 0.1, hi + 0.1, (64, 3)))  # some beyond the grid
    full, one = corners(field), corners(field, channels=1)
    assert full.table.shape == (11, 11, 11, 7, 8) and one.table.shape == (11, 11, 11, 1, 8)

    def summary(f, y):
        near = query(f, y)
        return jnp.sum(near.distance) + jnp.sum(jnp.sin(7 * near.point)) + jnp.sum(near.normal)

    for a, b in zip(jax.jit(query)(field, pts), jax.jit(query)(full, pts), strict=True):
        assert np.ptp(np.asarray(a)) > 0.01
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-14)
    dist = jax.jit(query_distance)
    np.testing.assert_allclose(np.asarray(dist(one, pts)), np.asarray(dist(field, pts)), atol=1e-14)
    grads = [jax.jit(jax.grad(summary, argnums=1))(f, pts) for f in (field, full)]
    np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(grads[0]), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", ["allegro", "parallel-jaw"])
def test_loop_penetrations_are_the_body_spheres(name, mustard):
    # The loop queries a contact sphere once (its body-sphere twin dropped): its penetrations
    # are those of every body sphere queried alone, in another order.
    from jaxgws.hands.field import query_distance
    from jaxgws.hands.kinematics import body_spheres, geom_frames

    hand = load(name)
    opts = L.HandSynthesisOptions()
    field = L._field_cached(mustard, int(opts.nodes))
    st = L._static(hand, mustard, opts)
    grids = L._grids(field)
    poses = L.initial_poses(hand, mustard, 4, 0, 0.1)  # deep inside: the hands penetrate
    deepest = 0.0
    for k in range(4):
        pose = jax.tree_util.tree_map(lambda x, k=k: jnp.asarray(x[k]), poses)
        pen = np.asarray(L._contacts_of(hand, pose, grids, st)[3])
        spheres = body_spheres(hand, geom_frames(hand, pose))
        ref = np.maximum(hand.body_spheres.radius - np.asarray(query_distance(field, spheres)), 0)
        assert len(pen) == len(ref)
        np.testing.assert_allclose(np.sort(pen), np.sort(ref), atol=1e-12)
        deepest = max(deepest, ref.max())
    assert deepest > 1e-3


def test_loop_raises_q_and_keeps_penetration_small(allegro, mustard):
    # The frictionless energy keeps this test cheap (no exact solver compiled into the loop);
    # the exact-Q energy's gradient chain is checked below, the re-scored Q here is exact.
    opts = HandSynthesisOptions(steps=30, nodes=24, starts=1)
    start = rescore(
        allegro, mustard, initial_poses(allegro, mustard, 6, 3, opts.init_depth), opts, 0.0
    )
    res = synthesize(allegro, mustard, batch=6, seed=3, energy=FRICTIONLESS, options=opts)
    assert res.q.shape == (6,) and res.contacts.shape == (6, 4, 3)
    assert res.q.mean() > start.q.mean() + 0.01
    assert res.penetration_m.max() < 0.003
    assert np.all(np.isfinite(res.poses.joints))
    assert np.all(
        (res.poses.joints >= allegro.joint_low) & (res.poses.joints <= allegro.joint_high)
    )
    # Two starts per grasp: the same six hands (same program), the better of each pair kept
    # by the frictionless residual (the energy's own term).
    pairs = synthesize(
        allegro, mustard, batch=3, seed=3, energy="frictionless", options=opts._replace(starts=2)
    )
    arms = (res.contacts - mustard.com) / mustard.length
    wrench = np.concatenate([res.normals, np.cross(arms, res.normals)], axis=2).sum(axis=1)
    residual = np.linalg.norm(wrench, axis=1)
    # The ranking's residual is the loop's frictionless term on these poses (and a NumPy sum's).
    st = L._static(allegro, mustard, opts)
    term = jax.jit(jax.vmap(lambda c, n: frictionless_term(L._grasp(c, n, st))))
    loop_term = np.asarray(term(jnp.asarray(res.contacts), jnp.asarray(res.normals)))
    ranked = frictionless_residual(res.contacts, res.normals, mustard.com, 1.0 / mustard.length)
    assert np.ptp(residual) > 0.01  # distinct poses
    np.testing.assert_allclose(ranked, -loop_term, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ranked, residual, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(L.rank_key(res, mustard, FRICTIONLESS, opts), -ranked, atol=1e-15)
    residual = residual.reshape(3, 2)
    assert np.all(res.penetration_m <= opts.max_penetration_m)
    kept = 2 * np.arange(3) + np.argmin(residual, axis=1)
    np.testing.assert_allclose(pairs.q, res.q[kept], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(pairs.poses.joints, res.poses.joints[kept], rtol=1e-12)


def test_exact_q_energy_gradient_reaches_wrist_and_joints(allegro, mustard):
    opts = HandSynthesisOptions(nodes=24)
    field = build_field(mustard, nodes=24)
    st = L._static(allegro, mustard, opts)
    prm = L._params(initial_poses(allegro, mustard, 1, 5, 0.03), allegro)
    prm = jax.tree_util.tree_map(lambda x: x[0], prm)
    u = jnp.asarray([0.3, -0.2, 0.5, 0.1, 0.4, -0.3])
    u = u / jnp.linalg.norm(u)

    def energy(p):
        return L._energy_exact(p, u, 1.0, allegro, field, st, opts)[0]

    both = jax.jit(jax.value_and_grad(energy))  # one program for the gradient and the values
    grad = both(prm)[1]

    def f(p):
        return both(p)[0]

    eps = 1e-6
    for name in ("pos_cm", "quat", "theta"):
        g = np.asarray(getattr(grad, name))
        assert np.all(np.isfinite(g)) and np.abs(g).max() > 0
        for k in np.argsort(-np.abs(g))[:2]:
            x = np.asarray(getattr(prm, name))
            hi = prm._replace(**{name: jnp.asarray(x + eps * (np.arange(x.size) == k))})
            lo = prm._replace(**{name: jnp.asarray(x - eps * (np.arange(x.size) == k))})
            fd = (float(f(hi)) - float(f(lo))) / (2 * eps)
            np.testing.assert_allclose(g[k], fd, rtol=1e-3, atol=1e-6)


def test_exact_phase_starts_with_the_frictionless_energy(allegro, mustard):
    opts = HandSynthesisOptions(nodes=24, steps=200, exact_phase=0.3)
    assert EXACT_Q.first_exact(opts) == 140
    assert EXACT_Q.first_exact(opts._replace(exact_phase=1.0)) == 0
    assert FRICTIONLESS.first_exact(opts._replace(exact_phase=1.0)) == 200  # never exact
    field = build_field(mustard, nodes=24)
    st = L._static(allegro, mustard, opts)
    prm = jax.tree_util.tree_map(
        lambda x: x[0], L._params(initial_poses(allegro, mustard, 1, 2, 0.02), allegro)
    )
    u = jnp.zeros(6).at[0].set(1.0)

    def energies(prm):  # one program for both energies (MJX run eagerly is slow)
        exact = L._energy_exact(prm, u, 2.0, allegro, field, st, opts)
        plain = L._energy_frictionless(prm, 2.0, allegro, field, st, opts)
        contacts, normals, _, _ = L._contacts_of(allegro, L._pose(prm, st), field, st)
        envelope = envelope_value(u, L._grasp(contacts, normals, st), LINF)
        return exact[0], plain[0], exact[1][0], plain[1][0], envelope

    exact, plain, s_exact, s_plain, envelope = (float(x) for x in jax.jit(energies)(prm))
    # Same distance and penetration terms: the energies differ by w_q times the quality terms.
    np.testing.assert_allclose(exact - plain, -opts.w_q * (s_exact - s_plain), rtol=1e-9)
    np.testing.assert_allclose(s_exact, envelope + opts.balance * s_plain, rtol=1e-12)
    assert abs(envelope) > 1e-6 * abs(s_plain)  # Q at u takes over
    with pytest.raises(ValueError, match="exact_phase"):
        synthesize(allegro, mustard, batch=1, options=opts._replace(exact_phase=1.5))


def test_bad_input(allegro, mustard, tmp_path):
    with pytest.raises(ValueError, match="hand must be one of"):
        load("no-such-hand")
    with pytest.raises(ValueError, match="contacts: no geom named 'nope'"):
        load("allegro", contacts=["ff_tip", "nope"])
    with pytest.raises(ValueError, match="contacts: name the contact geoms"):
        load(allegro.xml_path)
    bad = tmp_path / "bad.xml"
    bad.write_text(
        "<mujoco><worldbody><body><joint type='ball'/><geom size='0.1'/></body></worldbody></mujoco>"
    )
    with pytest.raises(ValueError, match="only hinge and slide"):
        load(str(bad), contacts=["a", "b"])
    with pytest.raises(ValueError, match="energy must be one of"):
        synthesize(allegro, mustard, energy="pyramid")
    with pytest.raises(ValueError, match="energy must be one of"):
        synthesize(allegro, mustard, energy=EXACT_Q.uses_q)
    with pytest.raises(ValueError, match="batch must be a positive int"):
        synthesize(allegro, mustard, batch=0)
    with pytest.raises(ValueError, match="options.starts must be a positive int"):
        synthesize(allegro, mustard, options=HandSynthesisOptions(starts=0))
    with pytest.raises(ValueError, match="options.patch_width must be >= 0"):
        synthesize(allegro, mustard, options=HandSynthesisOptions(patch_width=-1.0))
    good = HandPose(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.zeros((2, 16)))
    with pytest.raises(ValueError, match="pose.joints must have shape"):
        forward(allegro, good._replace(joints=np.zeros((2, 15))))
    with pytest.raises(ValueError, match="one batch shape"):
        forward(allegro, good._replace(wrist_pos=np.zeros((3, 3))))
    with pytest.raises(ValueError, match="nonzero quaternions"):
        forward(allegro, good._replace(wrist_quat=np.zeros((2, 4))))


def test_patch_centres_average_a_pad_and_keep_a_single_sphere():
    width = 0.002
    points = np.array([[[[0.0, 0, 0], [0.02, 0, 0], [0.9, 0.9, 0.9]]]])  # (1, n=1, k=3, 3)
    normals = np.array([[[[0.0, 0, 1], [0.0, 1, 0], [1.0, 0, 0]]]])
    gaps = np.array([[[0.001, 0.001 + width * np.log(2.0), -1.0]]])  # the third row pads
    valid = np.array([[True, True, False]])
    point, normal = (np.asarray(x) for x in L.patch_centres(points, normals, gaps, valid, width))
    np.testing.assert_allclose(point, [[[0.02 / 3, 0, 0]]], rtol=1e-12, atol=1e-15)  # 2/3, 1/3
    np.testing.assert_allclose(normal, [[[0, 1 / np.sqrt(5), 2 / np.sqrt(5)]]], rtol=1e-12)
    # A vanishing width keeps the nearest sphere; one sphere per geom is its nearest point.
    point, normal = L.patch_centres(points, normals, gaps, valid, 0.0)
    np.testing.assert_allclose(np.asarray(point), points[:, :, 0], atol=1e-15)
    one = L.patch_centres(points[:, :, :1], normals[:, :, :1], gaps[:, :, :1], valid[:, :1], width)
    np.testing.assert_allclose(np.asarray(one[0]), points[:, :, 0], atol=1e-15)
    np.testing.assert_allclose(np.asarray(one[1]), normals[:, :, 0], atol=1e-15)


def test_rank_key_force_closure_first_then_balance_penetration_last(mustard):
    opts = HandSynthesisOptions()
    com, lam = np.asarray(mustard.com), 1.0 / mustard.length
    opposed = np.array([[1.0, 0, 0], [-1.0, 0, 0]])  # balanced: residual 0
    normals = np.stack([opposed, opposed, [[1.0, 0, 0], [0, 1.0, 0]], opposed])
    contacts = np.tile(com + np.array([[-0.03, 0, 0], [0.03, 0, 0]]), (4, 1, 1))
    res = L.HandSynthesisResult(
        poses=None,
        contacts=contacts,
        normals=normals,
        q=np.array([0.0, 0.1, 0.0, 0.3]),
        force_closure=None,
        penetration_m=np.array([0.0, 0.0, 0.0, 0.003]),  # the best Q penetrates 3 mm
        distance_m=None,
        wall_s=0.0,
    )
    exact = L.rank_key(res, mustard, EXACT_Q, opts)
    plain = L.rank_key(res, mustard, FRICTIONLESS, opts)
    # Names are the values' at the boundaries (CLI, benchmark files).
    assert energy_of("exact_q") is EXACT_Q and energy_of("frictionless") is FRICTIONLESS
    np.testing.assert_array_equal(L.rank_key(res, mustard, "exact_q", opts), exact)
    assert list(np.argsort(-exact)) == [1, 0, 2, 3]  # FC by Q, then balanced, unbalanced, pen
    np.testing.assert_allclose(plain[:3], [0.0, 0.0, -np.sqrt(2 + (lam * 0.03) ** 2)], rtol=1e-12)
    assert plain[3] < -1e5 and exact[3] < -1e5
    assert L.best_of_starts(exact, 2).tolist() == [1, 2]
    assert L.best_of_starts(exact, 4).tolist() == [1]


_SPLIT = """
import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)
import numpy as np
import jaxgws
from jaxgws.hands import loop as L
from jaxgws.hands.energy import FRICTIONLESS

hand, mesh = jaxgws.hands.load("allegro"), jaxgws.load_mesh("006_mustard_bottle")
opts = L.HandSynthesisOptions(steps=5, nodes=16)
field, st = L._field_cached(mesh, opts.nodes), L._static(hand, mesh, opts)
prm = L._params(L.initial_poses(hand, mesh, 4, 0, opts.init_depth), hand)
run = L._run_for(hand, opts._replace(starts=1), FRICTIONLESS)
split = L._spread(prm)
assert len(split.pos_cm.sharding.device_set) == 2
one, two = run(prm, field, st)[0], run(split, field, st)[0]
assert len(two.pos_cm.sharding.device_set) == 2
for x, y in zip(one, two, strict=True):
    np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-9, atol=1e-12)
print("OK")
"""


def test_loop_split_over_two_devices_matches_one():
    # synthesize splits the hands over the local devices: the same steps as on one device.
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    root = pathlib.Path(__file__).resolve().parents[1]
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(root), env.get("PYTHONPATH")]))
    run = subprocess.run(
        [sys.executable, "-c", _SPLIT], env=env, capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.startswith("OK")
