"""jaxgws: exact, batched, differentiable Ferrari–Canny grasp quality in JAX.

The main entry points::

    q = jaxgws.ferrari_canny(contacts, normals, com, mu=0.3)       # (..., n, 3) -> (...)
    res = jaxgws.quality(contacts, normals, com, mu=0.3)           # .q, .direction, .force_closure
    mesh = jaxgws.load_mesh("011_banana")                          # bundled YCB object
    grasps = jaxgws.sample_grasps(mesh, 3, 1000, method="antipodal")
    jaxgws.score_dataset(["a.npz", "more/"], "out/", engine="ray")  # many files -> Parquet

Packages: ``solver`` (the exact Q), ``paper`` (the seed paper's CBF, conic solver and Qhull-m
baseline, for reproduction), ``synthesis`` (gradient-based grasp synthesis), ``geometry`` (meshes,
surfaces, samplers), ``hands`` (MuJoCo hands: kinematics, hand-level synthesis, the hold test),
``dataset`` (many files on Ray), ``io`` (grasp files), ``cli`` (the command line). Short names load on
first use: ``reference`` (CPU certified Q), ``cbf``, ``conic``, ``synthesis``, ``surrogate``,
``sharding`` (data parallelism over devices), ``xla_options`` (``cpu_options()`` for a caller's own
``jax.jit``), ``plot`` (matplotlib helpers). ``import jaxgws.torch`` gives the same Q on PyTorch
tensors, with torch's autograd (``pip install 'jaxgws[torch]'``; nothing else imports torch).
"""

import importlib

from jaxgws.dataset import score_dataset
from jaxgws.geometry.mesh import ObjectMesh, bundled_objects, load_mesh
from jaxgws.geometry.sampling import SampledGrasps, sample_grasps
from jaxgws.grasp import Grasp, make_grasp
from jaxgws.paper.resist import ResistResult, resist
from jaxgws.solver import QualityResult, SolverOptions, ferrari_canny, quality
from jaxgws.solver.support import support_value

# Submodules that load on first use (matplotlib, scipy's Qhull), by their short names.
_LAZY = {
    "cbf": "jaxgws.paper.cbf",
    "conic": "jaxgws.paper.conic",
    "plot": "jaxgws.plot",
    "reference": "jaxgws.reference",
    "sharding": "jaxgws.solver.sharding",
    "surrogate": "jaxgws.synthesis.surrogate",
    "synthesis": "jaxgws.synthesis",
    "xla_options": "jaxgws.solver.xla_options",
}


def __getattr__(name: str):
    if name in _LAZY:
        return importlib.import_module(_LAZY[name])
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
