"""Gradient-based grasp synthesis: the optimisation loop and the signed surrogate it climbs."""

from jaxgws.synthesis.driver import (
    SynthesisOptions,
    SynthesisResult,
    default_lr,
    default_optimizer,
    optimize,
)

__all__ = ["SynthesisOptions", "SynthesisResult", "default_lr", "default_optimizer", "optimize"]
