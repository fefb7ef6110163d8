"""jaxgws: exact, batched, differentiable Ferrari–Canny grasp quality in JAX.

The main entry points::

    q = jaxgws.ferrari_canny(contacts, normals, com, mu=0.3)       # (..., n, 3) -> (...)
    res = jaxgws.quality(contacts, normals, com, mu=0.3)           # .q, .direction, .force_closure
    mesh = jaxgws.load_mesh("011_banana")                          # bundled YCB object
    grasps = jaxgws.sample_grasps(mesh, 3, 1000, method="antipodal")
    jaxgws.score_dataset(["a.npz", "more/"], "out/", engine="ray")  # many files -> Parquet

Submodules: ``reference`` (CPU certified Q and the Qhull-m baseline), ``cbf`` (the seed paper's
continuous boundary formulation, for reproduction), ``conic`` (batched SOCP solver), ``synthesis``
(gradient-based grasp synthesis), ``sharding`` (data parallelism over devices), ``plot``
(matplotlib helpers); these load on first use. ``xla_options.cpu_options()`` gives the CPU compile
options the solver's programs use, for a caller's own ``jax.jit`` around it. ``import jaxgws.torch``
gives the same Q on PyTorch tensors, with torch's autograd (``pip install 'jaxgws[torch]'``;
nothing else imports torch).
"""

import importlib

from jaxgws.dataset import score_dataset
from jaxgws.geometry.mesh import ObjectMesh, bundled_objects, load_mesh
from jaxgws.geometry.sampling import SampledGrasps, sample_grasps
from jaxgws.grasp import Grasp, make_grasp
from jaxgws.quality import QualityResult, SolverOptions, ferrari_canny, quality
from jaxgws.resist import ResistResult, resist
from jaxgws.support import support_value

_LAZY = ("cbf", "conic", "plot", "reference", "sharding", "synthesis", "surrogate")


def __getattr__(name: str):
    # Heavy or optional submodules (matplotlib, scipy's Qhull) load on first use.
    if name in _LAZY:
        return importlib.import_module(f"jaxgws.{name}")
    raise AttributeError(f"module 'jaxgws' has no attribute {name!r}")


__all__ = [
    "Grasp",
    "ObjectMesh",
    "QualityResult",
    "ResistResult",
    "SampledGrasps",
    "SolverOptions",
    "bundled_objects",
    "ferrari_canny",
    "load_mesh",
    "make_grasp",
    "quality",
    "resist",
    "sample_grasps",
    "score_dataset",
    "support_value",
    *_LAZY,
]
__version__ = "0.1.0"
