"""Mesh loading: bundled ids, files, Trimesh objects, normals, centre of mass, errors."""

import warnings

import numpy as np
import pytest
import trimesh

from jaxgws.geometry.mesh import ObjectMesh, bundled_objects, load_mesh


@pytest.fixture(scope="module")
def banana() -> ObjectMesh:
    return load_mesh("011_banana")


def test_bundled_objects_lists_the_ten_meshes():
    names = bundled_objects()
    assert len(names) == 10
    assert names[0] == "004_sugar_box" and names[-1] == "037_scissors"
    assert "011_banana" in names and "035_power_drill" in names


def test_banana_arrays(banana):
    assert banana.name == "011_banana"
    assert banana.vertices.shape == (8194, 3) and banana.vertices.dtype == np.float64
    assert banana.faces.shape == (16384, 3) and banana.faces.dtype == np.int64
    assert banana.face_normals.shape == (16384, 3)
    assert banana.vertex_normals.shape == (8194, 3)
    np.testing.assert_allclose(np.linalg.norm(banana.face_normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(banana.vertex_normals, axis=1), 1.0, atol=1e-12)
    # Centre of mass of the data README's table (5 digits there).
    np.testing.assert_allclose(banana.com, [-0.00994, 0.00407, 0.01713], atol=1e-5)
    assert 0.03 < banana.length < 0.1
    with pytest.raises(ValueError):
        banana.vertices[0, 0] = 1.0  # read-only


def test_normals_point_outward(banana):
    # Divergence theorem: (1/3) sum_f area_f n_f . x_f is the enclosed volume, > 0 when outward.
    centroids = banana.triangles.mean(axis=1)
    volume = np.sum(banana.face_areas * np.sum(banana.face_normals * centroids, axis=1)) / 3
    np.testing.assert_allclose(volume, 1.7153e-4, rtol=1e-4)


def test_same_mesh_from_path_and_trimesh(banana, tmp_path):
    path = tmp_path / "banana.stl"
    banana.trimesh.export(path)
    from_file = load_mesh(path)
    assert from_file.name == "banana"
    np.testing.assert_allclose(from_file.com, banana.com, atol=1e-7)
    from_tm = load_mesh(banana.trimesh)
    np.testing.assert_array_equal(from_tm.com, banana.com)


def test_com_options(banana):
    points = load_mesh("011_banana", com="points")
    assert not np.allclose(points.com, banana.com, atol=1e-6)
    areas = banana.face_areas
    surface_centroid = banana.triangles.mean(axis=1).T @ areas / areas.sum()
    np.testing.assert_allclose(points.com, surface_centroid, atol=1e-12)
    fixed = load_mesh("011_banana", com=[0.0, 0.0, 0.01])
    np.testing.assert_array_equal(fixed.com, [0.0, 0.0, 0.01])
    with pytest.raises(ValueError, match="com must be"):
        load_mesh("011_banana", com="middle")
    with pytest.raises(ValueError, match="com must be"):
        load_mesh("011_banana", com=[0.0, 0.0])


def test_sphere_normals_and_length():
    sphere = load_mesh(trimesh.creation.icosphere(subdivisions=3, radius=0.5))
    radial = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
    assert np.min(np.sum(sphere.vertex_normals * radial, axis=1)) > 0.999
    np.testing.assert_allclose(sphere.com, 0.0, atol=1e-12)
    np.testing.assert_allclose(sphere.length, 0.5, rtol=1e-2)  # gyration radius of a sphere shell


def test_inward_wound_closed_mesh_is_flipped():
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    inverted = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    m = load_mesh(inverted)
    centroids = m.triangles.mean(axis=1)
    assert np.all(np.sum(m.face_normals * (centroids - m.com), axis=1) > 0)


def test_open_mesh_falls_back_to_surface_centroid():
    box = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2], process=False)
    with pytest.warns(UserWarning, match="not watertight"):
        m = load_mesh(open_box)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        expected = load_mesh(open_box, com="points").com
    np.testing.assert_allclose(m.com, expected)


def test_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="unknown bundled object 'banana'.*011_banana"):
        load_mesh("banana")
    missing = tmp_path / "missing.ply"
    with pytest.raises(ValueError, match="not found.*missing.ply"):
        load_mesh(missing)
    empty = tmp_path / "empty.ply"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty.ply"):
        load_mesh(empty)
    points_only = tmp_path / "points.obj"
    points_only.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ValueError, match="points.obj.*empty"):
        load_mesh(points_only)
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(b"\x00\x01 not a mesh")
    with pytest.raises(ValueError, match="garbage.stl"):
        load_mesh(garbage)
