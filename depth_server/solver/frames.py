"""What the solver's stages read: a blurred frame, and the inputs every weight-free stage scores against.

:class:`BlurredFrame` is one defocused observation. :class:`DefocusInputs` holds the AIF, the blurred frames, the
AIF's lens and the depth range: the cost volume (:mod:`.cost_volume`) and the polish (:mod:`.polish`) read the same
one. :class:`Stopped` is how a stage says that ``should_stop`` ended it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import torch

from defocus_common.lens import ThinLens
from depth_server.optics.diffraction import Diffraction, scored_images


@dataclass(frozen=True)
class BlurredFrame:
    """One defocused observation: image [1, C, H, W] (energy-normalised to the AIF), its lens, its loss weight.
    ``focus_step``: "near" or "far" for a frame taken after the focus was driven that way (its lens's focus
    distance is then where it was fitted to, :mod:`.focus_step`), None for the bracket's frames."""

    image: torch.Tensor
    lens: ThinLens
    weight: float = 1.0
    name: str = ""
    focus_step: str | None = None
    focus_hint_m: float | None = None
    """A focus-stepped frame's focus distance as its body recorded it (EXIF; coarse), m: it bounds the fit of the
    step (:func:`~.focus_step.fit_focus_step`); None where the body recorded none."""


@dataclass(frozen=True)
class DefocusInputs:
    """The AIF [1, C, H, W] (linear, energy-normalised like the frames) and the blurred ``frames`` (one focus
    distance); ``aif_lens`` the AIF's lens, or None to treat the AIF as a pinhole image (the paper's model).
    ``side``: which side of the focus plane the scene lies on (blur alone cannot tell), or "both" where a focus-stepped
    frame tells them apart; ``near_m``, ``far_m``:
    depth bounds (None: from the focus distance to infinity on the far side). ``psf``: its name. ``diffraction``: the
    apertures' diffraction, part of every frame's PSF (None: frames without it, as the ideal simulated body's)."""

    aif: torch.Tensor
    frames: tuple[BlurredFrame, ...]
    aif_lens: ThinLens | None
    side: str = "far"
    near_m: float | None = None
    far_m: float | None = None
    psf: str = "disc"
    diffraction: Diffraction | None = None

    @functools.cached_property
    def scored_images(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """What the blurred frames are scored with (:func:`~depth_server.optics.diffraction.scored_images`), computed
        once: the volume, the polish and the forward model read the same (with diffraction, four FFT convolutions
        of the whole frame)."""
        return scored_images(self.aif, self.images, [lens.f_number for lens in self.lenses], self.diffraction)

    @functools.cached_property
    def bracket(self) -> DefocusInputs:
        """These inputs with the focus-stepped frame left out: the bracket, whose frames share one focus distance."""
        return replace(self, frames=tuple(f for f in self.frames if f.focus_step is None))

    @property
    def stepped_frames(self) -> tuple[BlurredFrame, ...]:
        """The frames taken after a focus step (the bracket's complement)."""
        return tuple(f for f in self.frames if f.focus_step is not None)

    @property
    def stepped_share(self) -> float:
        """The focus-stepped frames' share of the frames' joint cost (their weight over all of theirs; 0 without)."""
        return sum(f.weight for f in self.stepped_frames) / sum(self.weights)

    @property
    def focus_distance_m(self) -> float:
        """The bracket's focus distance (a focus-stepped frame has its own)."""
        return next(f.lens.focus_distance_m for f in self.frames if f.focus_step is None)

    @property
    def images(self) -> list[torch.Tensor]:
        return [frame.image for frame in self.frames]

    @property
    def lenses(self) -> list[ThinLens]:
        return [frame.lens for frame in self.frames]

    @property
    def weights(self) -> list[float]:
        return [frame.weight for frame in self.frames]

    @property
    def kernel_lenses(self) -> list[ThinLens]:
        """Every lens whose kernel the residual uses: the frames', then the AIF's where it is not a pinhole."""
        return [*self.lenses, *([self.aif_lens] if self.aif_lens else [])]


class Stopped(Exception):
    """``should_stop`` answered True between two hypotheses: the cost volume (or the polish) was left unfinished."""
