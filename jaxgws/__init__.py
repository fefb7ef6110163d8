"""jaxgws: exact, batched, differentiable Ferrari-Canny grasp quality in JAX."""

from jaxgws.grasp import Grasp, make_grasp
from jaxgws.support import support_value

__all__ = ["Grasp", "make_grasp", "support_value"]
__version__ = "0.1.0"
