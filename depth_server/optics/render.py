"""``render_defocus``: the thin-lens defocus forward model g(x, d, f, F, N) on batched tensors."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.gather import defocus, offset_groups
from depth_server.optics.psf import RadialPSF, get_psf

BACKENDS = ("auto", "torch", "triton")


class CoCClampedWarning(UserWarning):
    """Some CoC diameters were wider than ``max_window`` allows and were clamped to fit it.

    The text depends only on the PSF and the window, so Python's default warning filter shows it once
    per call site however often an optimiser renders; ``max_coc_px`` holds the widest CoC requested.
    """

    def __init__(self, message: str, max_coc_px: float) -> None:
        super().__init__(message)
        self.max_coc_px = max_coc_px


@dataclass(frozen=True)
class WindowPlan:
    """The gather window one call needs.

    Attributes:
        half_px: window half-width; the window is (2·half_px + 1)² pixels.
        support_px: PSF support radius of the largest (clamped) CoC, in pixels.
        max_coc_px: largest CoC diameter present before clamping, in pixels.
        coc_cap_px: largest CoC diameter ``max_window`` can represent, in pixels.
    """

    half_px: int
    support_px: float
    max_coc_px: float
    coc_cap_px: float

    @property
    def clamped(self) -> bool:
        return self.max_coc_px > self.coc_cap_px

    @property
    def window_px(self) -> int:
        return 2 * self.half_px + 1


def plan_window(max_coc_px: float, psf: RadialPSF, max_window: int) -> WindowPlan:
    """The smallest odd window that holds the PSF of the largest CoC, capped at ``max_window``."""
    cap_half = (max_window - 1) // 2
    cap_coc = psf.coc_at_support_px(cap_half + 1.0)
    support = psf.support_px(min(max_coc_px, cap_coc))
    half = min(max(math.ceil(support) - 1, 0), cap_half)
    return WindowPlan(half_px=half, support_px=support, max_coc_px=max_coc_px, coc_cap_px=cap_coc)


def _check_inputs(aif: torch.Tensor, depth_m: torch.Tensor, lens: object, max_window: object, backend: object) -> None:
    for name, value in (("aif", aif), ("depth_m", depth_m)):
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if value.dim() != 4:
            raise InputError(f"{name} must have shape [B, C, H, W] (4 dims), got {tuple(value.shape)}")
        if not value.dtype.is_floating_point:
            raise TypeError(f"{name} must be a floating-point tensor, got {value.dtype}")
    b, _, h, w = aif.shape
    if tuple(depth_m.shape) != (b, 1, h, w):
        raise InputError(
            f"depth_m must have shape [B, 1, H, W] = {(b, 1, h, w)} to match aif, got {tuple(depth_m.shape)}"
        )
    if aif.dtype != depth_m.dtype or aif.device != depth_m.device:
        raise InputError(
            "aif and depth_m must share dtype and device, "
            f"got {aif.dtype}/{aif.device} and {depth_m.dtype}/{depth_m.device}"
        )
    if aif.numel() == 0:
        raise InputError(f"aif must not be empty, got shape {tuple(aif.shape)}")
    if not bool(torch.isfinite(aif).all()):
        raise InputError("aif must hold only finite values")
    bad = ~(torch.isfinite(depth_m) & (depth_m > 0))
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise InputError(
            f"depth_m must be finite and > 0 m everywhere; {int(bad.sum())} of {bad.numel()} pixels are not, "
            f"first at {list(first)} = {float(depth_m[first])}"
        )
    if not isinstance(lens, ThinLens):
        raise TypeError(f"lens must be a ThinLens, got {type(lens).__name__}")
    if isinstance(max_window, bool) or not isinstance(max_window, int) or max_window < 1 or max_window % 2 == 0:
        raise InputError(f"max_window must be an odd integer ≥ 1, got {max_window!r}")
    if backend not in BACKENDS:
        raise InputError(f"backend must be one of {BACKENDS}, got {backend!r}")


def render_defocus(
    aif: torch.Tensor,
    depth_m: torch.Tensor,
    lens: ThinLens,
    *,
    psf: str | RadialPSF = "disc",
    max_window: int = 63,
    backend: str = "auto",
) -> torch.Tensor:
    """Blur an all-in-focus image as the lens would at the given depth (scatter model, occlusion neglected).

    x_b(i, j) = Σ_(u,v) x(u, v) · h(i − u, j − v; c(d(u, v))), h normalised to unit sum per source pixel.

    Args:
        aif: [B, C, H, W] linear all-in-focus image.
        depth_m: [B, 1, H, W] depth in metres, finite and > 0, same dtype and device as ``aif``.
        lens: thin lens (focal length, focus distance, f-number, pixel pitch at this resolution).
        psf: ``"disc"`` (the paper's model), ``"gaussian"`` (ablation), or a :class:`RadialPSF`.
        max_window: largest gather window in pixels (odd). The window used is only as large as the
            largest CoC present needs; CoCs beyond the cap are clamped with a :class:`CoCClampedWarning`.
        backend: ``"torch"`` (the PyTorch gather), ``"triton"`` (the fused kernels: CUDA tensors, or CPU
            tensors under TRITON_INTERPRET=1), or ``"auto"``: Triton for CUDA tensors where it is
            installed, PyTorch otherwise.

    Returns:
        [B, C, H, W] blurred image in the inputs' dtype, differentiable with respect to ``aif`` and
        ``depth_m``. Half-precision inputs (float16, bfloat16) are accumulated in float32 on both backends;
        inputs need not be contiguous. Borders are zero-flux: light spread beyond the frame is lost and none
        enters from outside it.
    """
    _check_inputs(aif, depth_m, lens, max_window, backend)
    return render_trusted(aif, depth_m, lens, psf=psf, max_window=max_window, backend=backend)


def largest_coc_px(depth_m: torch.Tensor, lens: ThinLens) -> torch.Tensor:
    """The largest CoC diameter (pixels, a 0-dim tensor on depth_m's device) of any depth in ``depth_m``: CoC
    grows monotonically away from focus on either side, so it is at the nearest or the farthest depth."""
    with torch.no_grad():
        return coc_diameter_px(depth_m.min(), lens).maximum(coc_diameter_px(depth_m.max(), lens))


def render_trusted(
    aif: torch.Tensor,
    depth_m: torch.Tensor,
    lens: ThinLens,
    *,
    psf: str | RadialPSF = "disc",
    max_window: int = 63,
    backend: str = "auto",
    max_coc_px: float | None = None,
    warn: bool = True,
) -> torch.Tensor:
    """:func:`render_defocus` without its input checks, for a caller that guarantees them once for many calls
    (the solver, every iteration): the checks scan both tensors and read the result on the host.

    ``max_coc_px``: depth_m's largest CoC diameter in pixels (it sizes the window), when the caller has read it
    on the host already (with other values, in one read); None reads it here. ``warn=False``: no
    :class:`CoCClampedWarning` (a caller that reports clamping in its own words, once).
    """
    kernel = get_psf(psf)
    max_coc = float(largest_coc_px(depth_m, lens)) if max_coc_px is None else max_coc_px
    if not math.isfinite(max_coc):  # read anyway for the window: the one check a trusted caller still gets
        raise InputError("depth_m holds non-finite values")
    plan = plan_window(max_coc, kernel, max_window)
    if plan.clamped and warn:
        warnings.warn(
            CoCClampedWarning(
                f"CoC diameters exceed max_window={max_window}: the {kernel.name} PSF is clamped to "
                f"{plan.coc_cap_px:.3g} px there. Raise max_window (odd) or narrow the depth range.",
                max_coc_px=plan.max_coc_px,
            ),
            stacklevel=3,
        )
    if backend == "triton" or (backend == "auto" and aif.is_cuda):
        from depth_server.optics import triton_defocus

        reason = triton_defocus.unavailable_reason(aif.device, kernel)
        if reason is None:
            return triton_defocus.defocus_triton(aif, depth_m, lens, plan.coc_cap_px, kernel, plan.half_px)
        if backend == "triton":
            raise InputError(f"backend='triton' cannot run here: {reason}")
    groups = offset_groups(plan.half_px, plan.support_px)
    if aif.dtype in (torch.float16, torch.bfloat16):  # accumulate in float32, as the Triton kernels do
        return defocus(aif.float(), depth_m.float(), lens, plan.coc_cap_px, kernel, groups).to(aif.dtype)
    return defocus(aif, depth_m, lens, plan.coc_cap_px, kernel, groups)
