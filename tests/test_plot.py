"""Plotting helpers render to PNG without a display and hold the artists they promise."""

import pathlib

import matplotlib

matplotlib.use("Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import trimesh  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from jaxgws import plot  # noqa: E402

YCB = pathlib.Path(plot.__file__).parents[1] / "data" / "ycb"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def banana() -> trimesh.Trimesh:
    return trimesh.load(YCB / "011_banana.ply", process=False)


@pytest.fixture(scope="module")
def grasp(certified_sets):
    d = certified_sets["011_banana_n3_linf_ts1"]
    return d["contacts"][0], d["normals"][0], d["com"], float(d["q_lower"][0])


def assert_png(fig: Figure, path: pathlib.Path) -> None:
    out = plot.save_figure(fig, path)
    data = pathlib.Path(out).read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 5_000


def test_plot_grasp_with_cones(tmp_path, banana, grasp):
    contacts, normals, _, _ = grasp
    fig = plot.plot_grasp(banana, contacts, normals, mu=0.3, title="banana")
    assert len(plot.find_artists(fig, "jaxgws:normal")) == len(contacts)
    assert len(plot.find_artists(fig, "jaxgws:cone")) == len(contacts)
    (mesh,) = plot.find_artists(fig, "jaxgws:mesh")
    assert fig.axes[0].get_title() == "banana"
    assert_png(fig, tmp_path / "grasp.png")
    assert 500 < len(mesh.get_paths()) <= plot.MAX_FACES


def test_plot_grasp_tuple_mesh_no_cones(tmp_path, banana, grasp):
    contacts, normals, _, _ = grasp
    fig = plot.plot_grasp((banana.vertices, banana.faces), contacts, normals)
    assert len(plot.find_artists(fig, "jaxgws:normal")) == len(contacts)
    assert plot.find_artists(fig, "jaxgws:cone") == []
    assert_png(fig, tmp_path / "sub" / "grasp.png")


def test_plot_grasp_object_mesh(tmp_path, grasp):
    mesh_module = pytest.importorskip("jaxgws.geometry.mesh")
    mesh = mesh_module.load_mesh("011_banana")
    contacts, normals, _, _ = grasp
    fig = plot.plot_grasp(mesh, contacts, normals, mu=0.5)
    assert fig.axes[0].get_title() == mesh.name
    assert_png(fig, tmp_path / "grasp.png")


def test_plot_grasp_into_existing_axes(banana, grasp):
    contacts, normals, _, _ = grasp
    fig = Figure()
    ax = fig.add_subplot(projection="3d")
    assert plot.plot_grasp(banana, contacts, normals, ax=ax) is fig
    with pytest.raises(ValueError, match="3-D"):
        plot.plot_grasp(banana, contacts, normals, ax=Figure().add_subplot())


def test_plot_grasps_panels(tmp_path, banana, certified_sets):
    d = certified_sets["011_banana_n3_linf_ts1"]
    fig = plot.plot_grasps(banana, d["contacts"][:4], d["normals"][:4], mu=0.3, ncols=2)
    assert len(fig.axes) == 4
    assert len(plot.find_artists(fig, "jaxgws:normal")) == 12
    assert_png(fig, tmp_path / "grasps.png")
    with pytest.raises(ValueError, match="titles"):
        plot.plot_grasps(banana, d["contacts"][:2], d["normals"][:2], titles=["a"])


@pytest.mark.parametrize(
    "contacts, normals, match",
    [
        (np.zeros((3, 2)), np.ones((3, 3)), "contacts"),
        (np.zeros((3, 3)), np.ones((2, 3)), "normals"),
        (np.zeros((2, 3, 3)), np.ones((2, 3, 3)), "contacts"),
        (np.zeros((3, 3)), np.zeros((3, 3)), "zero-length"),
    ],
)
def test_plot_grasp_bad_shapes(banana, contacts, normals, match):
    with pytest.raises(ValueError, match=match):
        plot.plot_grasp(banana, contacts, normals)


def test_plot_grasp_bad_mesh_and_mu(banana, grasp):
    contacts, normals, _, _ = grasp
    with pytest.raises(ValueError, match="mesh"):
        plot.plot_grasp("banana", contacts, normals)
    with pytest.raises(ValueError, match="faces"):
        plot.plot_grasp((banana.vertices, banana.faces[:, :2]), contacts, normals)
    with pytest.raises(ValueError, match="mu"):
        plot.plot_grasp(banana, contacts, normals, mu=-1.0)


def test_decimate_keeps_small_meshes_and_shrinks_large_ones(banana):
    v, f = np.asarray(banana.vertices), np.asarray(banana.faces)
    v2, f2 = plot.decimate(v, f, max_faces=1000)
    assert 200 < len(f2) <= 1000
    assert f2.max() < len(v2)
    np.testing.assert_allclose(v2.min(axis=0), v.min(axis=0), atol=0.02)
    assert plot.decimate(v, f, max_faces=len(f))[1] is f


def test_friction_cone(tmp_path):
    fig = Figure()
    ax = fig.add_subplot(projection="3d")
    cone = plot.plot_friction_cone(ax, [0, 0, 0], [0, 0, 2.0], 0.5, 1.0, resolution=12)
    assert cone.get_gid() == "jaxgws:cone"
    assert_png(fig, tmp_path / "cone.png")
    assert len(cone.get_paths()) == 12
    with pytest.raises(ValueError, match="normal"):
        plot.plot_friction_cone(ax, [0, 0, 0], [0, 0, 0], 0.5, 1.0)
    with pytest.raises(ValueError, match="point"):
        plot.plot_friction_cone(ax, [0, 0], [0, 0, 1], 0.5, 1.0)
    with pytest.raises(ValueError, match="length"):
        plot.plot_friction_cone(ax, [0, 0, 0], [0, 0, 1], 0.5, 0.0)
    with pytest.raises(ValueError, match="3-D"):
        plot.plot_friction_cone(Figure().add_subplot(), [0, 0, 0], [0, 0, 1], 0.5, 1.0)


def test_cone_triangles_geometry():
    p, n, mu, length = np.array([0.1, 0.2, 0.3]), np.array([0.0, 3.0, 0.0]), 0.4, 0.05
    tri = plot.cone_triangles(p, n, mu, length, resolution=16)
    assert tri.shape == (16, 3, 3)
    np.testing.assert_allclose(tri[:, 0], np.broadcast_to(p, (16, 3)))
    offset = tri[:, 1:].reshape(-1, 3) - p
    unit = n / np.linalg.norm(n)
    # The cone opens outward (against the inward normal) with half-angle arctan(mu).
    np.testing.assert_allclose(offset @ unit, -length, atol=1e-12)
    radial = np.linalg.norm(offset - np.outer(offset @ unit, unit), axis=1)
    np.testing.assert_allclose(radial, mu * length, atol=1e-12)


@pytest.mark.parametrize("subspace", ["force", "torque"])
@pytest.mark.parametrize("norm", ["linf", "l1"])
def test_plot_wrench_space(tmp_path, grasp, subspace, norm):
    contacts, normals, com, q = grasp
    fig = plot.plot_wrench_space(
        contacts, normals, com, mu=0.3, norm=norm, subspace=subspace, q=q, resolution=60
    )
    assert len(plot.find_artists(fig, "jaxgws:hull")) == 1
    assert len(plot.find_artists(fig, "jaxgws:ball")) == 1
    assert len(plot.find_artists(fig, "jaxgws:origin")) == 1
    assert_png(fig, tmp_path / f"ws_{subspace}_{norm}.png")


def test_plot_wrench_space_without_q_fixed_extent(grasp):
    contacts, normals, com, _ = grasp
    fig = plot.plot_wrench_space(contacts, normals, com, mu=0.3, resolution=20, extent=5.0)
    assert plot.find_artists(fig, "jaxgws:ball") == []
    assert fig.axes[0].get_xlim() == pytest.approx((-5.0, 5.0), rel=0.06)
    with pytest.raises(ValueError, match="extent"):
        plot.plot_wrench_space(contacts, normals, com, mu=0.3, resolution=20, extent=0.0)


def test_projected_support_points_match_support_function(grasp):
    from jaxgws.grasp import make_grasp
    from jaxgws.solver.support import support_value

    contacts, normals, com, _ = grasp
    g = make_grasp(contacts, normals, com, mu=0.3, torque_scale=2.0)
    d = plot.sphere_directions(50)
    for subspace in ("force", "torque"):
        pts = plot.projected_support_points(g, d, subspace=subspace)
        embed = np.zeros((len(d), 6))
        embed[:, :3] = d if subspace == "force" else 0
        embed[:, 3:] = d if subspace == "torque" else 0
        h = np.asarray(jax.vmap(lambda u: support_value(u, g))(embed))
        # The support point in direction d attains the support value h((d, 0)) or h((0, d)).
        np.testing.assert_allclose(np.sum(pts * d, axis=1), h, rtol=1e-6, atol=1e-9)


def test_plot_wrench_space_bad_input(grasp):
    contacts, normals, com, _ = grasp
    with pytest.raises(ValueError, match="subspace"):
        plot.plot_wrench_space(contacts, normals, com, mu=0.3, subspace="both")
    with pytest.raises(ValueError, match="norm"):
        plot.plot_wrench_space(contacts, normals, com, mu=0.3, norm="l2")
    with pytest.raises(ValueError, match="one grasp"):
        plot.plot_wrench_space(contacts[None], normals[None], com, mu=0.3)
    with pytest.raises(ValueError, match="normals"):
        plot.plot_wrench_space(contacts, normals[:2], com, mu=0.3)
    with pytest.raises(ValueError, match="q"):
        plot.plot_wrench_space(contacts, normals, com, mu=0.3, q=-1.0)
    with pytest.raises(ValueError, match="resolution"):
        plot.plot_wrench_space(contacts, normals, com, mu=0.3, resolution=2)


def test_sphere_directions_are_unit():
    d = plot.sphere_directions(100)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    assert abs(d.mean(axis=0)).max() < 0.05


def test_q_histogram(tmp_path):
    q = np.concatenate([np.zeros(5), np.random.default_rng(0).gamma(2.0, 1e-3, 200)])
    fig = plot.plot_q_histogram(q, bins=20)
    assert len(plot.find_artists(fig, "jaxgws:bar")) == 20
    assert "5 not force closure" in fig.axes[0].get_title()
    plot.plot_q_histogram(q[:50], ax=fig.axes[0], bins=20, label="second")
    assert len(plot.find_artists(fig, "jaxgws:bar")) == 40
    assert_png(fig, tmp_path / "hist.png")
    with pytest.raises(ValueError, match="1-D"):
        plot.plot_q_histogram(q.reshape(5, -1))
    with pytest.raises(ValueError, match="NaN"):
        plot.plot_q_histogram(np.array([0.1, np.nan]))


def test_q_curves(tmp_path):
    history = np.cumsum(np.random.default_rng(1).random((30, 6)), axis=0)
    fig = plot.plot_q_curves(history)
    assert len(plot.find_artists(fig, "jaxgws:curve")) == 6
    (median,) = plot.find_artists(fig, "jaxgws:median")
    np.testing.assert_allclose(median.get_ydata(), np.median(history, axis=1))
    assert_png(fig, tmp_path / "curves.png")
    assert len(plot.find_artists(plot.plot_q_curves(history, max_lines=2), "jaxgws:curve")) == 2
    assert len(plot.find_artists(plot.plot_q_curves(history[:, 0]), "jaxgws:curve")) == 1
    with pytest.raises(ValueError, match="steps, batch"):
        plot.plot_q_curves(np.zeros((2, 3, 4)))


def test_scatter(tmp_path):
    rng = np.random.default_rng(2)
    x = rng.gamma(2.0, 1e-3, 40)
    y = np.concatenate([[0.0, -1.0], rng.gamma(2.0, 1e-4, 38)])
    fig = plot.plot_scatter(
        x, y, xlabel="exact Q", ylabel="CBF Q", logx=True, logy=True, diagonal=True
    )
    (dots,) = plot.find_artists(fig, "jaxgws:scatter")
    assert len(dots.get_offsets()) == 38
    ax = fig.axes[0]
    assert ax.get_xscale() == "log" and ax.get_yscale() == "log"
    assert ax.get_xlabel() == "exact Q" and ax.get_ylabel() == "CBF Q"
    legend = " ".join(t.get_text() for t in ax.get_legend().get_texts())
    assert "Spearman" in legend and "2 not drawn" in legend
    assert_png(fig, tmp_path / "scatter.png")
    with pytest.raises(ValueError, match="same shape"):
        plot.plot_scatter(x, y[:10])


def test_save_figure_rejects_non_figures(tmp_path):
    with pytest.raises(ValueError, match="Figure"):
        plot.save_figure("not a figure", tmp_path / "x.png")


def test_import_does_not_load_pyplot():
    import os
    import subprocess
    import sys

    code = "import sys, jaxgws.plot; print('matplotlib.pyplot' in sys.modules)"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.strip() == "False"
