"""Plotting helpers: grasps on meshes, friction cones, wrench-space projections, Q statistics.

Every helper draws with Matplotlib's object API and returns a :class:`matplotlib.figure.Figure`;
nothing here imports ``pyplot`` or opens a window, so the module works without a display. Pass an
existing ``ax`` to draw into a figure of your own (3-D helpers need ``projection="3d"`` axes), or
leave it out and a new figure is made. In Jupyter, display a returned figure with
``IPython.display.display(fig)`` (after ``%matplotlib inline``) or save it with :func:`save_figure`.

Conventions follow the rest of the library: normals point **into** the object, a contact force ``f``
lies in the cone ``||f_t|| <= mu f_n`` around the inward normal, and the wrench of a force is
``(f, lam (p - com) x f)``. Drawn on a mesh, a normal is an arrow that ends at its contact and
points inward, and a friction cone has its apex at the contact and opens outward: it is the set of
points ``p - f`` from which the finger can push, so it stays visible outside the surface.

Artists made here carry a ``gid`` (``"jaxgws:mesh"``, ``"jaxgws:normal"``, ``"jaxgws:cone"``,
``"jaxgws:contacts"``, ``"jaxgws:hull"``, ``"jaxgws:ball"``, ``"jaxgws:curve"``, ...) so that tests
and users can find them with :func:`find_artists`.
"""

from jaxgws.plot.charts import plot_q_curves, plot_q_histogram, plot_scatter
from jaxgws.plot.common import find_artists, mesh_arrays, save_figure, sphere_directions
from jaxgws.plot.grasps import (
    MAX_FACES,
    cone_triangles,
    decimate,
    plot_friction_cone,
    plot_grasp,
    plot_grasps,
)
from jaxgws.plot.wrench import SUBSPACES, plot_wrench_space, projected_support_points

__all__ = [
    "MAX_FACES",
    "SUBSPACES",
    "cone_triangles",
    "decimate",
    "find_artists",
    "mesh_arrays",
    "plot_friction_cone",
    "plot_grasp",
    "plot_grasps",
    "plot_q_curves",
    "plot_q_histogram",
    "plot_scatter",
    "plot_wrench_space",
    "projected_support_points",
    "save_figure",
    "sphere_directions",
]
