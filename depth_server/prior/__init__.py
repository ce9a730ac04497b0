"""Depth priors the solver optimises through: Marigold-LCM, or none (defocus alone)."""

from depth_server.prior.base import DepthPrior
from depth_server.prior.smooth import SmoothDepthPrior

__all__ = ["DepthPrior", "SmoothDepthPrior"]
