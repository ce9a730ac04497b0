"""Thin-lens optics: circle of confusion, PSFs and the differentiable defocus forward model."""

from defocus_common.lens import PAPER_LENS, ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.psf import DiscPSF, GaussianPSF, RadialPSF, get_psf
from depth_server.optics.render import (
    CoCClampedWarning,
    WindowPlan,
    largest_coc_px,
    plan_window,
    render_defocus,
    render_trusted,
)

__all__ = [
    "PAPER_LENS",
    "CoCClampedWarning",
    "DiscPSF",
    "GaussianPSF",
    "RadialPSF",
    "ThinLens",
    "WindowPlan",
    "coc_diameter_px",
    "get_psf",
    "largest_coc_px",
    "plan_window",
    "render_defocus",
    "render_trusted",
]
