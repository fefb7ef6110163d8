"""Gradient-based grasp synthesis: the optimisation loop and the signed surrogate it climbs."""

from jaxgws.synthesis.loop import SynthesisResult, default_lr, default_optimizer, optimize

__all__ = ["SynthesisResult", "default_lr", "default_optimizer", "optimize"]
