"""Thin-lens camera description shared by the agent, the simulator and the server."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from defocus_common.errors import InputError
from defocus_common.validate import positive_finite


@dataclass(frozen=True)
class ThinLens:
    """A thin lens focused at a finite distance, imaged at a given pixel pitch.

    Attributes:
        focal_length_m: focal length f in metres.
        focus_distance_m: focus distance F in metres (object side); must exceed the focal length.
        f_number: aperture f-number N (dimensionless).
        pixel_pitch_m: pixel pitch s at the working resolution in metres (sensor pitch × downsampling).
    """

    focal_length_m: float
    focus_distance_m: float
    f_number: float
    pixel_pitch_m: float

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = positive_finite(f"ThinLens.{field.name}", getattr(self, field.name))
            object.__setattr__(self, field.name, value)
        if self.focus_distance_m <= self.focal_length_m:
            raise InputError(
                f"ThinLens.focus_distance_m must be > focal_length_m ({self.focal_length_m} m), "
                f"got {self.focus_distance_m} m"
            )

    def with_f_number(self, f_number: float) -> ThinLens:
        """The same lens and focus stopped to another aperture."""
        return dataclasses.replace(self, f_number=f_number)

    @property
    def coc_scale_px(self) -> float:
        """f² / (N (F − f) s): the CoC in pixels is this times |d − F| / d."""
        f = self.focal_length_m
        return f * f / (self.f_number * (self.focus_distance_m - f) * self.pixel_pitch_m)


PAPER_SENSOR_PITCH_M = 6.41e-6
"""Canon EOS 5D Mark II pixel pitch (5616×3744 sensor)."""

PAPER_LENS = ThinLens(focal_length_m=0.050, focus_distance_m=0.80, f_number=8.0, pixel_pitch_m=32e-6)
"""The paper's rig at its working resolution (≈ 1/5 of the sensor, s ≈ 32 µm), focused at 0.8 m, f/8."""

CHANNEL_WAVELENGTHS_M = (0.60e-6, 0.53e-6, 0.46e-6)
"""The wavelength each colour channel's diffraction is taken at (R, G, B: the middle of a Bayer filter's band)."""


def airy_diameter_px(f_number: float, pixel_pitch_m: float, wavelength_m: float = CHANNEL_WAVELENGTHS_M[1]) -> float:
    """The diameter of the Airy pattern of a circular aperture to its first zero, 2.44·λ·N, in pixels of
    ``pixel_pitch_m`` (f/22.6 at 12.82 µm, green: 2.3 px)."""
    return 2.44 * wavelength_m * f_number / pixel_pitch_m
