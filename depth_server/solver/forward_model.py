"""The data term of a solve (:class:`ForwardModel`) and the frame margin it leaves out (:func:`auto_border`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import SolveOptions
from depth_server.optics import coc_diameter_px, largest_coc_px, plan_window, render_trusted
from depth_server.optics.cross_residual import kernel_energy
from depth_server.optics.diffraction import Diffraction, scored_images
from depth_server.optics.psf import RadialPSF, get_psf
from depth_server.solver.depth_maps import AffineDepth, MetricDepth
from depth_server.solver.frames import BlurredFrame


def border_mask(shape: tuple[int, int], border: int, device: torch.device) -> torch.Tensor:
    h, w = shape
    if 2 * border >= min(h, w):
        raise InputError(f"border_px={border} leaves no pixel of a {h}×{w} frame for the loss; lower it")
    mask = torch.zeros((1, 1, h, w), device=device)
    mask[..., border : h - border, border : w - border] = 1.0
    return mask


def auto_border(
    mapping: AffineDepth | MetricDepth,
    frames: Sequence[BlurredFrame],
    psf: RadialPSF,
    options: SolveOptions,
    shape: tuple[int, int],
) -> int:
    lo, hi = mapping.depth_range()
    worst = 0
    for frame in frames:
        ends = torch.tensor([max(lo, 1e-6), hi], dtype=torch.float64)
        worst = max(worst, plan_window(float(coc_diameter_px(ends, frame.lens).max()), psf, options.max_window).half_px)
    return min(worst, min(shape) // 8)


class ForwardModel:
    """The data term of one solve, per blurred frame: with the AIF's own lens (``aif_blur="model"``) the
    cross-convolution residual g(x_aif, d, N_b) − g(x_b, d, N_aif) (both scatter renders; zero at the true depth of
    a patch of constant depth whatever the PSF), divided per pixel by sqrt(‖h_b‖² + ‖h_aif‖²) at its depth, the
    residual's noise over the images'; with a pinhole AIF (the paper's model) g(x_aif, d, N_b) − x_b. With
    ``diffraction`` each side is first convolved with the other frame's (:func:`scored_images`). Compared
    inside the border mask, weighted, normalised by the weights, the masked pixels and the channels.

    :meth:`windows` reads the host (the window each render needs); :meth:`residuals` and :meth:`loss` do not, so
    that ``loss(residuals(depth, max_cocs))`` is one graph for ``torch.compile``.
    """

    def __init__(
        self,
        aif: torch.Tensor,
        frames: Sequence[BlurredFrame],
        mask: torch.Tensor,
        options: SolveOptions,
        aif_lens: ThinLens | None = None,
        psf: RadialPSF | None = None,
        diffraction: Diffraction | None = None,
        scored: tuple[list[torch.Tensor], list[torch.Tensor]] | None = None,
    ) -> None:
        self.aif, self.frames, self.mask, self.options, self.aif_lens = aif, frames, mask, options, aif_lens
        self.diffraction = diffraction
        stops = [f.lens.f_number for f in frames]
        # what the frames are scored with: ``scored`` where the caller has them already (the cost volume's)
        aifs, self.images = scored or scored_images(aif, [f.image for f in frames], stops, diffraction)
        self.aifs = aifs * len(frames) if len(aifs) == 1 else aifs
        self.psf = psf if psf is not None else get_psf(options.psf)
        self.normaliser = sum(frame.weight for frame in frames) * float(mask.sum()) * aif.shape[1]
        self.lenses = [f.lens for f in frames] + ([aif_lens] if aif_lens is not None else [])
        self.largest_coc_px = 0.0
        """The widest CoC any render saw, px: where it exceeds the window, :meth:`clamp_note` says so."""

    def clamp_note(self) -> list[str]:
        """One note if any render clamped the PSF to ``max_window``, else none."""
        plan = plan_window(self.largest_coc_px, self.psf, self.options.max_window)
        if not plan.clamped:
            return []
        return [
            f"CoCs reached {self.largest_coc_px:.0f} px but max_window {self.options.max_window} holds "
            f"{plan.coc_cap_px:.0f} px: the PSF was clamped there and those depths are less certain; raise max_window "
            "(odd) or narrow the depth range"
        ]

    def windows(self, depth_m: torch.Tensor, carried: torch.Tensor | None = None) -> tuple[list[float], list[float]]:
        """The largest CoC in pixels (the render window) of each blurred frame's lens and then the AIF's, at the
        depths [1, 1, H, W], and ``carried``'s values (a 1-D tensor of earlier scalars): one read on the host."""
        read = [torch.stack([largest_coc_px(depth_m, lens) for lens in self.lenses]).double()]
        if carried is not None:
            read.append(carried.to(depth_m.device, torch.float64))
        values = torch.cat(read).tolist()
        n = len(self.lenses)
        return values[:n], values[n:]

    def residuals(self, depth_m: torch.Tensor, max_cocs: Sequence[float]) -> list[torch.Tensor]:
        """Every frame's residual [1, C, H, W] at the depths [1, 1, H, W], with the windows of :meth:`windows`;
        InputError (from :func:`render_trusted`) for a depth gone non-finite."""
        o = self.options
        if not all(math.isfinite(c) for c in max_cocs):  # the renders would say so too, after the kernel energy
            raise InputError("depth_m holds non-finite values")
        frame_cocs = max_cocs[: len(self.frames)]
        self.largest_coc_px = max(self.largest_coc_px, *max_cocs)
        diffraction = self.diffraction
        if self.aif_lens is not None:
            aif_coc, top = max_cocs[-1], max(max_cocs)
            aif_energy = kernel_energy(self.psf, coc_diameter_px(depth_m, self.aif_lens), top, diffraction,
                                       self.aif_lens.f_number)  # fmt: skip
        out = []
        for f, aif, image, max_coc in zip(self.frames, self.aifs, self.images, frame_cocs, strict=True):
            rendered = render_trusted(aif, depth_m, f.lens, psf=self.psf, max_window=o.max_window,
                                      max_coc_px=max_coc, warn=False)  # fmt: skip
            if self.aif_lens is None:
                out.append(rendered - image)
                continue
            seen = render_trusted(image, depth_m, self.aif_lens, psf=self.psf, max_window=o.max_window,
                                  max_coc_px=aif_coc, warn=False)  # fmt: skip
            noise = kernel_energy(self.psf, coc_diameter_px(depth_m, f.lens), top, diffraction, f.lens.f_number)
            noise = noise + aif_energy
            out.append((rendered - seen) / noise.sqrt())
        return out

    def evaluate(self, depth_m: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """Every frame's residual at ``depth_m`` [1, 1, H, W] and their data term (one read on the host)."""
        max_cocs, _ = self.windows(depth_m)
        residuals = self.residuals(depth_m, max_cocs)
        return residuals, self.loss(residuals)

    def loss(self, residuals: Sequence[torch.Tensor]) -> torch.Tensor:
        """Σ_k w_k ‖mask · residual_k‖² / normaliser, a 0-dim tensor."""
        total = sum(f.weight * ((r**2) * self.mask).sum() for f, r in zip(self.frames, residuals, strict=True))
        return total / self.normaliser
