"""Hold test, convex decomposition and its cache (jaxgws.hands.hold / decompose)."""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("coacd")

from scipy.spatial import ConvexHull  # noqa: E402

from jaxgws.hands import decompose as dec  # noqa: E402
from jaxgws.hands import hold  # noqa: E402
from jaxgws.mesh import load_mesh  # noqa: E402

JAW_XML = os.path.join(os.path.dirname(hold.__file__), "assets", "parallel_jaw.xml")
QUICK = dec.DecomposeOptions(resolution=300, mcts_iterations=10, mcts_nodes=4, max_hull_vertices=32)


class _Jaw(NamedTuple):
    xml_path: str = JAW_XML
    joint_names: tuple = ("left_slide", "right_slide")
    joint_low: np.ndarray = np.zeros(2)
    joint_high: np.ndarray = np.full(2, 0.055)
    default_open: np.ndarray = np.full(2, 0.055)


class _Pose(NamedTuple):
    wrist_pos: np.ndarray
    wrist_quat: np.ndarray
    joints: np.ndarray


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("coacd"))


@pytest.fixture(scope="module")
def ring():
    import trimesh

    return load_mesh(trimesh.creation.annulus(r_min=0.03, r_max=0.05, height=0.03, sections=16))


def _jaw_on_box(mesh, half_open=None, away=0.0) -> _Pose:
    """Jaw closing along the box's x across its middle, approaching from +y; pads at the com."""
    lo, hi = mesh.trimesh.bounds
    centre = np.array([(lo[0] + hi[0]) / 2, mesh.com[1], mesh.com[2]])
    turn = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # hand z (approach) = object -y
    pos = centre - turn @ np.array([0, 0, 0.065]) + np.array([0, away, 0])
    quat = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])
    joints = np.full(2, (hi[0] - lo[0]) / 2 if half_open is None else half_open)
    return _Pose(pos, quat, joints)


def _stack(*poses: _Pose) -> _Pose:
    return _Pose(*(np.stack(field) for field in zip(*poses, strict=True)))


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


def test_jaw_across_the_box_holds_off_centre_turns_open_jaw_away_drops(box, cache):
    good = _jaw_on_box(box)
    # 7 cm above the com, the weight along y twists the box about the pads' normal: torsional
    # friction (0.005 m x the squeeze) cannot resist that torque.
    off = good._replace(wrist_pos=good.wrist_pos + np.array([0, 0, 0.07]))
    open_far = _jaw_on_box(box, half_open=0.055, away=0.3)
    opts = hold.HoldOptions(cache_dir=cache)
    res = hold.hold_test(_Jaw(), box, _stack(good, off, open_far), opts)
    assert res.shift_m.shape == res.turn_deg.shape == (3, 6)
    assert res.holds.tolist() == [True, False, False]
    assert res.shift_m[0].max() < 0.005 and res.turn_deg[0].max() < 5
    assert res.turn_deg[1, 2:4].min() > 15  # +-y: the turn is what fails it
    assert res.shift_m[2].min() > 0.02  # nothing holds it: it drifts off in every direction


def test_hold_scene_mass_from_density(box, cache):
    scene = hold.build_scene(_Jaw(), box, hold.HoldOptions(density=500.0, cache_dir=cache))
    assert scene.mass == pytest.approx(500.0 * box.trimesh.volume, rel=1e-9)
    np.testing.assert_allclose(scene.com, box.com, atol=1e-9)
    assert scene.model.body_mass[scene.object_body] == pytest.approx(scene.mass, rel=1e-9)
    assert (scene.joint_ctrl >= 0).all()


def test_hold_input_errors(box, cache):
    pose = _jaw_on_box(box)
    with pytest.raises(ValueError, match="joints"):
        hold.hold_test(_Jaw(), box, pose._replace(joints=np.zeros(3)))
    with pytest.raises(ValueError, match="wrist_quat"):
        hold.hold_test(_Jaw(), box, pose._replace(wrist_quat=np.zeros(4)))
    with pytest.raises(ValueError, match="NaN"):
        hold.hold_test(_Jaw(), box, pose._replace(wrist_pos=np.full(3, np.nan)))
    with pytest.raises(ValueError, match="friction"):
        hold.hold_test(_Jaw(), box, pose, hold.HoldOptions(friction=-1.0, cache_dir=cache))
