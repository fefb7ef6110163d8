"""Hold test, convex decomposition and its cache (jaxgws.hands.hold / decompose)."""

from __future__ import annotations

import os

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("coacd")

from scipy.spatial import ConvexHull  # noqa: E402

from jaxgws.cli import main  # noqa: E402
from jaxgws.geometry.mesh import load_mesh  # noqa: E402
from jaxgws.hands import HandPose, hold, load  # noqa: E402
from jaxgws.hands import decompose as dec  # noqa: E402

QUICK = dec.DecomposeOptions(resolution=300, mcts_iterations=10, mcts_nodes=4, max_hull_vertices=32)


@pytest.fixture(scope="module")
def jaw():
    return load("parallel-jaw")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("coacd"))


@pytest.fixture(scope="module")
def ring():
    import trimesh

    return load_mesh(trimesh.creation.annulus(r_min=0.03, r_max=0.05, height=0.03, sections=16))


def _jaw_on_box(mesh, half_open=None, away=0.0) -> HandPose:
    """Jaw closing along the box's x across its middle, approaching from +y; pads at the com."""
    lo, hi = mesh.trimesh.bounds
    centre = np.array([(lo[0] + hi[0]) / 2, mesh.com[1], mesh.com[2]])
    turn = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # hand z (approach) = object -y
    pos = centre - turn @ np.array([0, 0, 0.065]) + np.array([0, away, 0])
    quat = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    joints = np.full(2, (hi[0] - lo[0]) / 2 if half_open is None else half_open)
    return HandPose(pos, quat, joints)


def _stack(*poses: HandPose) -> HandPose:
    return HandPose(*(np.stack(field) for field in zip(*poses, strict=True)))


def test_pieces_are_convex_and_cover_the_ring(ring, cache):
    pieces = dec.decompose(ring, QUICK, cache_dir=cache)
    assert len(pieces.vertices) >= 3  # a ring is not one convex hull
    total = 0.0
    hulls = []
    for v, f in zip(pieces.vertices, pieces.faces, strict=True):
        hull = ConvexHull(v)
        tri = v[f]
        volume = abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6
        assert volume == pytest.approx(hull.volume, rel=1e-6)  # the piece is its own hull
        total += volume
        hulls.append(hull.equations)
    assert 0.9 < total / ring.trimesh.volume < 1.25
    rng = np.random.default_rng(0)
    lo, hi = ring.trimesh.bounds
    points = rng.uniform(lo, hi, size=(4000, 3))
    inside = ring.trimesh.contains(points)
    covered = np.zeros(len(points), bool)
    for eq in hulls:
        covered |= np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-6, axis=1)
    assert covered[inside].mean() > 0.95  # the solid is covered
    assert covered[~inside].mean() < 0.1  # and the hole stays mostly empty


def test_cache_is_reused_and_keyed_by_mesh_and_options(ring, cache, monkeypatch):
    first = dec.decompose(ring, QUICK, cache_dir=cache)
    path = os.path.join(cache, first.key + ".npz")
    assert os.path.isfile(path)
    assert not [n for n in os.listdir(cache) if n.startswith(".coacd-")]  # no temporary left

    def refuse(*args):
        raise AssertionError("CoACD ran although the cache holds the result")

    monkeypatch.setattr(dec, "_run_coacd", refuse)
    again = dec.decompose(ring, QUICK, cache_dir=cache)
    assert again.key == first.key
    for a, b in zip(first.vertices, again.vertices, strict=True):
        np.testing.assert_array_equal(a, b)
    other = QUICK._replace(seed=1)
    assert dec._key(ring, other) != first.key
    moved = load_mesh(ring.trimesh.copy().apply_translation([0.001, 0, 0]))
    assert dec._key(moved, QUICK) != first.key
    monkeypatch.setenv(dec.CACHE_ENV, cache)
    assert dec.cache_folder() == os.path.join(cache, "coacd")


def test_unreadable_cache_file_is_recomputed(ring, tmp_path):
    key = dec._key(ring, QUICK)
    (tmp_path / f"{key}.npz").write_bytes(b"not an npz")
    pieces = dec.decompose(ring, QUICK, cache_dir=tmp_path)
    assert len(pieces.vertices) >= 3
    assert dec._load(str(tmp_path / f"{key}.npz")) is not None


def test_bad_decompose_options():
    with pytest.raises(ValueError, match="threshold"):
        dec.decompose("004_sugar_box", QUICK._replace(threshold=0.0), use_cache=False)
    with pytest.raises(TypeError, match="options"):
        dec.decompose("004_sugar_box", {"threshold": 0.1}, use_cache=False)


@pytest.fixture(scope="module")
def box():
    return load_mesh("004_sugar_box")


def test_default_pieces_follow_the_box_within_2mm(box, cache):
    # The hull decimation must keep the box's corners: fingers there touch the pieces, not air.
    import trimesh

    pieces = dec.decompose(box, cache_dir=cache)
    points, _ = trimesh.sample.sample_surface(box.trimesh, 600, seed=0)
    inside = np.full(len(points), -np.inf)
    for v, f in zip(pieces.vertices, pieces.faces, strict=True):
        depth = trimesh.proximity.signed_distance(trimesh.Trimesh(v, f), points)
        inside = np.maximum(inside, depth)
    assert -inside.min() < 0.002  # no surface point more than 2 mm outside every piece


def test_inward_direction_is_the_surface_normal_apart_and_overlapping():
    import mujoco

    xml = (
        "<mujoco><worldbody><geom type='box' size='0.05 0.05 0.05'/>"
        "<body pos='0.055 0.04 0'><freejoint/><geom type='sphere' size='0.012'/></body>"
        "</worldbody></mujoco>"
    )
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    com = np.zeros(3)  # off the sphere's face normal: the old fallback pushed towards it
    for x in (0.07, 0.058, 0.052):  # 8 mm apart, 1 and 7 mm into the box
        data.qpos[0] = x
        mujoco.mj_forward(model, data)
        segment = np.zeros(6)
        dist = mujoco.mj_geomDistance(model, data, 1, 0, 0.05, segment)
        assert np.sign(dist) == np.sign(x - 0.062)
        np.testing.assert_allclose(hold.inward(dist, segment, com), [-1.0, 0, 0], atol=1e-6)


def test_ramp_schedule_reaches_the_squeeze_halfway_and_keeps_every_step():
    for steps in (0, 3, 10, 125, 501):
        pieces = hold.ramp_schedule(steps)
        shares = [share for share, _ in pieces]
        assert sum(n for _, n in pieces) == steps
        assert shares[-1] == 1.0 and np.all(np.diff(shares) >= 0)
    pieces = hold.ramp_schedule(125)
    ramp_steps = sum(n for share, n in pieces[:-1])
    assert 0.4 * 125 <= ramp_steps <= 0.5 * 125 and pieces[0][0] < 0.1


def test_jaw_across_the_box_holds_off_centre_turns_open_jaw_away_drops(jaw, box, cache):
    good = _jaw_on_box(box)
    # 7 cm above the com, the weight along y twists the box about the pads' normal: torsional
    # friction over the pad faces (60 N each) cannot resist 25 N x 0.07 m.
    off = good._replace(wrist_pos=good.wrist_pos + np.array([0, 0, 0.07]))
    open_far = _jaw_on_box(box, half_open=0.055, away=0.3)
    opts = hold.HoldOptions(density=4000.0, cache_dir=cache)  # 2.55 kg
    res = hold.hold_test(jaw, box, _stack(good, off, open_far), opts)
    assert res.shift_m.shape == res.turn_deg.shape == (3, 6)
    assert res.holds.tolist() == [True, False, False]
    assert res.shift_m[0].max() < 0.01 and res.turn_deg[0].max() < 5
    assert res.turn_deg[1, 2:4].min() > 15  # +-y: the turn is what fails it
    assert res.shift_m[2].min() > 0.02  # nothing holds it: it drifts off in every direction


def test_hold_scene_mass_from_density(jaw, box, cache):
    scene = hold.build_scene(jaw, box, hold.HoldOptions(density=500.0, cache_dir=cache))
    assert scene.mass == pytest.approx(500.0 * box.trimesh.volume, rel=1e-9)
    np.testing.assert_allclose(scene.com, box.com, atol=1e-9)
    assert scene.model.body_mass[scene.object_body] == pytest.approx(scene.mass, rel=1e-9)
    assert (scene.joint_ctrl >= 0).all()


def test_hold_input_errors(jaw, box, cache):
    pose = _jaw_on_box(box)
    with pytest.raises(ValueError, match="joints"):
        hold.hold_test(jaw, box, pose._replace(joints=np.zeros(3)))
    with pytest.raises(ValueError, match="wrist_quat"):
        hold.hold_test(jaw, box, pose._replace(wrist_quat=np.zeros(4)))
    with pytest.raises(ValueError, match="NaN"):
        hold.hold_test(jaw, box, pose._replace(wrist_pos=np.full(3, np.nan)))
    with pytest.raises(ValueError, match="friction"):
        hold.hold_test(jaw, box, pose, hold.HoldOptions(friction=-1.0, cache_dir=cache))


def test_scene_mounts_the_hand_frame_at_the_wrist_pose(box, cache):
    import mujoco
    from scipy.spatial.transform import Rotation

    hand = load("allegro")
    rng = np.random.default_rng(1)
    quat = rng.normal(size=4)
    quat /= np.linalg.norm(quat)
    joints = hand.joint_low + rng.uniform(size=len(hand.joint_low)) * (
        hand.joint_high - hand.joint_low
    )
    pos = np.array([0.1, -0.05, 0.2])
    scene = hold.build_scene(hand, box, hold.HoldOptions(cache_dir=cache))
    data = mujoco.MjData(scene.model)
    data.mocap_pos[0], data.mocap_quat[0] = pos, quat
    data.qpos[scene.joint_qpos] = joints
    mujoco.mj_kinematics(scene.model, data)
    own = mujoco.MjData(hand.mj_model)  # the hand alone, in its file's frame
    own.qpos[:] = joints
    mujoco.mj_kinematics(hand.mj_model, own)
    turn = Rotation.from_quat(np.roll(quat, -1))  # scipy wants x, y, z, w
    for g in hand.contact_geoms:
        ours = scene.model.geom(hold.HAND_PREFIX + hand.mj_model.geom(g).name).id
        np.testing.assert_allclose(
            data.geom_xpos[ours], turn.apply(own.geom_xpos[g]) + pos, atol=1e-12
        )
    assert (scene.joint_ctrl >= 0).all()


def test_cli_hand_writes_grasps_best_first_and_a_picture(jaw, box, tmp_path, monkeypatch):
    from jaxgws.hands import HandSynthesisResult
    from jaxgws.hands import cli as hand_cli

    monkeypatch.setenv(dec.CACHE_ENV, str(tmp_path / "cache"))
    poses = _stack(_jaw_on_box(box, half_open=0.055, away=0.3), _jaw_on_box(box))
    fake = HandSynthesisResult(
        poses=poses,
        contacts=np.zeros((2, 2, 3)),
        normals=np.tile([1.0, 0, 0], (2, 2, 1)),
        q=np.array([0.2, 0.1]),  # the dropped grasp has the higher Q: holds must rank first
        force_closure=np.array([True, True]),
        penetration_m=np.zeros(2),
        distance_m=np.zeros(2),
        wall_s=1.0,
    )
    monkeypatch.setattr(hand_cli, "_synthesize", lambda args, hand, mesh: fake)
    out = tmp_path / "g.npz"
    argv = ["synth", "--hand", "parallel-jaw", "--mesh", "004_sugar_box", "--batch", "2"]
    assert main([*argv, "--quiet", "-o", str(out)]) == 0
    with np.load(out) as f:
        assert f["holds"].tolist() == [True, False]
        np.testing.assert_allclose(f["wrist_pos"][0], poses.wrist_pos[1])
        assert f["q"].tolist() == [0.1, 0.2]
        assert f["shift_m"].shape == (2, 6) and f["joints"].shape == (2, 2)
        assert f["settle_shift_m"].shape == (2,)
        assert f["contact_names"].tolist() == ["left_pad", "right_pad"]
    assert (tmp_path / "g.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--contacts", "3"], "takes geom names"),
        (["--contacts", "left_pad,thumb"], "'thumb'"),
        (["--hand", "nosuch"], "'nosuch'"),
        (["--box", "0", "0", "0", "1", "1", "1"], "--box is for contact-level"),
        (["--density", "-1"], "--density must be > 0"),
        (["--keep", "0"], "--keep must be >= 1"),
        (["--exact-phase", "1.5"], "--exact-phase must be in [0, 1]"),
        (["--starts", "0"], "--starts must be >= 1"),
    ],
)
def test_cli_hand_errors_are_one_line(extra, message, tmp_path, capsys):
    argv = [
        "synth",
        "--hand",
        "parallel-jaw",
        "--mesh",
        "004_sugar_box",
        "-o",
        str(tmp_path / "g.npz"),
    ]
    if extra[0] == "--hand":
        argv[1:3] = extra
    else:
        argv += extra
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    assert not (tmp_path / "g.npz").exists()


def test_cli_hand_passes_exact_phase_and_starts_to_the_loop(monkeypatch):
    import argparse

    from jaxgws import hands
    from jaxgws.hands import cli as hand_cli

    seen = {}
    monkeypatch.setattr(
        hands, "synthesize", lambda *a, options, energy, **k: seen.update(o=options, e=energy)
    )
    args = argparse.Namespace(
        steps=40, mu=0.5, torque_scale=None, lr=None, exact_phase=0.6, method="exact_q",
        batch=2, seed=0, starts=2,
    )  # fmt: skip
    hand_cli._synthesize(args, None, None)
    assert seen["o"].exact_phase == 0.6 and seen["o"].steps == 40 and seen["o"].starts == 2
    assert seen["e"] is hands.EXACT_Q  # --method's name, looked up once
    seen.clear()
    hand_cli._synthesize(_without(args, "exact_phase", "starts"), None, None)
    assert seen["o"].exact_phase == hands.HandSynthesisOptions().exact_phase
    assert seen["o"].starts == hands.HandSynthesisOptions().starts


def _without(args, *names):
    import argparse

    return argparse.Namespace(**{**vars(args), **dict.fromkeys(names)})


def test_cli_contact_names_need_a_hand(tmp_path, capsys):
    assert (
        main(
            ["synth", "--mesh", "004_sugar_box", "--contacts", "a,b", "-o", str(tmp_path / "g.npz")]
        )
        == 2
    )
    assert "need --hand" in capsys.readouterr().err
