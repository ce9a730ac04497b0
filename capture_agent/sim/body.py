"""What a real camera body does to a bracket that the ideal simulated one does not, each effect on its own.

- **Real stops.** Bodies mark stops rounded: "f/22" is 2^4.5 = 22.63, "1/30 s" is 1/32. The body exposes (and
  defocuses) at the real stop, 2^(k/6) f-numbers and 2^(−k/3) seconds, while EXIF's FNumber and ExposureTime carry
  the marked values and the APEX ApertureValue / ShutterSpeedValue the real ones, as bodies write them.
- **Jitter.** The shutter and the diaphragm repeat only to a few %: each shot's exposure time and aperture area are
  drawn around the real values (a seeded Gaussian, relative σ).
- **Vignetting.** The relative illumination falls toward the corners: the natural cos⁴ falloff, the same in every
  frame, times a mechanical vignetting that only wide apertures have (corners about 0.85 from f/11 on, 0.8 at f/8,
  0.6 at f/4, relative to the centre).
- **Diffraction.** Each frame's optical image is blurred by its aperture's Airy pattern at the real stop, per
  colour channel (:mod:`.diffraction`); the ideal body's frames have none, and its scenes say so.
- **Aperture shape** (off in both presets). A diaphragm of straight blades leaves a regular polygon, not a disc:
  ``aperture_blades`` renders the defocus through one of that many sides, of the disc's area (the server's model
  stays a disc; the README says what that costs).
- **Focus drive** (``focus_jitter``, ``focus_hysteresis_d``). A tethered focus move (:meth:`SimulatedCamera.drive_focus
  <capture_agent.sim.camera.SimulatedCamera.drive_focus>`) repeats only to some 10 %, and a move against the last
  one's direction first takes up the drive's backlash. Its frame breathes whatever the body: the thin lens's image
  distance, and with it the image's scale, changes with the focus.
- **Motion.** Mirror and shutter vibration, a tripod settling: each frame is moved by a seeded random similarity
  (a shift and a roll about the image centre) before it reaches the sensor, resampled exactly for a band-limited
  image (:mod:`defocus_common.resample`).

:meth:`BodyModel.ideal` has none of these (frames that agree in everything but the aperture); :meth:`BodyModel.dslr`
has all of them at a DSLR's typical size. What the body applied to each shot is a :class:`ShotTruth`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from defocus_common import validate
from defocus_common.resample import Similarity, sample

BODY_TRUTH_FILE = "simulated_body.json"
"""Beside a simulated scene (``capture-agent simulate``, a body that is not ideal): the body and what it did to each
shot (:meth:`ShotTruth.to_json`), in the order of the shots; not part of the scene (it is never uploaded)."""
NATURAL_CORNER = 0.85
"""Relative illumination of a corner from the natural cos⁴ falloff alone (a 50 mm lens on a full-frame body)."""
MECHANICAL_PER_STOP = 0.042
"""The mechanical vignetting's corner loss is this times ((N_0/N)² − 1) for f-numbers N below N_0 = f/11.31."""
MECHANICAL_FROM_F = 2**3.5
"""Wider than this real f-number (f/11.31) the diaphragm's edge starts to cut the corners' light cone."""
MECHANICAL_LIMIT = 0.9
"""The mechanical corner loss never exceeds this (a corner keeps a tenth of its light at the widest stops)."""


def real_f_number(marked: float) -> float:
    """The real f-number of a marked one: the nearest sixth stop, 2^(k/6) (f/22 → 22.63, f/5.6 → 5.657)."""
    marked = validate.positive_finite("f_number", marked)
    return 2.0 ** (round(6.0 * math.log2(marked)) / 6.0)


def real_exposure_s(marked: float) -> float:
    """The real exposure time of a marked one: the nearest third stop, 2^(−k/3) s (1/30 → 1/32, 1/6 → 1/6.35)."""
    marked = validate.positive_finite("exposure_s", marked)
    return 2.0 ** (-round(-3.0 * math.log2(marked)) / 3.0)


@dataclass(frozen=True)
class ShotTruth:
    """What the body did to one shot: the f-number its optics had (its aperture's real diameter), the exposure
    time and f-number its exposure had, the relative illumination of its corners, and how it was moved (shift in
    working pixels, x right and y down; roll in degrees, counter-clockwise as seen in the image)."""

    marked_f_number: float
    marked_exposure_s: float
    f_number: float
    exposure_s: float
    corner_illumination: float
    shift_px: tuple[float, float]
    rotation_deg: float
    magnification: float = 1.0
    """The image's scale against the bracket's: a frame focused elsewhere breathes (the thin lens's image distance)."""
    focus_distance_m: float | None = None
    """Where a frame taken after a focus step was focused (None: the bracket's focus)."""

    @property
    def motion(self) -> Similarity:
        """Where a point of the optical image lands on this shot's sensor."""
        return Similarity(self.shift_px, self.rotation_deg, self.magnification)

    @property
    def energy_error(self) -> float:
        """The light this shot got over what its marked t/N² promises: 1 on an ideal body."""
        return (self.exposure_s / self.f_number**2) / (self.marked_exposure_s / self.marked_f_number**2)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "shift_px": list(self.shift_px), "energy_error": self.energy_error}


@dataclass(frozen=True)
class BodyModel:
    """The body's impairments. Each can be turned on alone (the sweep in a benchmark does so).

    Attributes:
        real_stops: expose and defocus at the real stop while EXIF's FNumber and ExposureTime carry the marked one.
        exposure_jitter: relative σ of each shot's exposure time (the shutter's repeatability).
        aperture_jitter: relative σ of each shot's aperture area (the diaphragm's repeatability).
        vignetting: the natural and, at wide apertures, the mechanical falloff toward the corners.
        motion_px: σ of each frame's shift along each axis, in working pixels.
        motion_deg: σ of each frame's roll, degrees.
        diffraction: each frame's optics diffract at its real stop.
        aperture_blades: 0 for a round aperture, else the number of straight diaphragm blades (5–32).
        focus_jitter: relative σ of each focus move's size (the drive's repeatability).
        focus_hysteresis_d: what a move against the previous one's direction loses (the drive's backlash), diopters.
    """

    real_stops: bool = False
    exposure_jitter: float = 0.0
    aperture_jitter: float = 0.0
    vignetting: bool = False
    motion_px: float = 0.0
    motion_deg: float = 0.0
    diffraction: bool = False
    aperture_blades: int = 0
    focus_jitter: float = 0.0
    focus_hysteresis_d: float = 0.0

    def __post_init__(self) -> None:
        validate.boolean(self.real_stops, "body.real_stops")
        validate.boolean(self.diffraction, "body.diffraction")
        validate.boolean(self.vignetting, "body.vignetting")
        validate.number(self.exposure_jitter, "body.exposure_jitter", minimum=0.0, maximum=0.2)
        validate.number(self.aperture_jitter, "body.aperture_jitter", minimum=0.0, maximum=0.2)
        validate.number(self.motion_px, "body.motion_px", minimum=0.0, maximum=20.0, unit="px")
        validate.number(self.motion_deg, "body.motion_deg", minimum=0.0, maximum=2.0, unit="°")
        validate.number(self.focus_jitter, "body.focus_jitter", minimum=0.0, maximum=0.5)
        validate.number(self.focus_hysteresis_d, "body.focus_hysteresis_d", minimum=0.0, maximum=0.5, unit="D")
        if self.aperture_blades != 0:
            validate.number(self.aperture_blades, "body.aperture_blades (0: round)", minimum=5, maximum=32,
                            integer=True)  # fmt: skip

    @classmethod
    def ideal(cls) -> BodyModel:
        """Frames that agree in everything but the aperture: the body today's exact tests need."""
        return cls()

    @classmethod
    def dslr(cls) -> BodyModel:
        """A DSLR's typical impairments: real stops, ±1.5 % exposure and ±3 % aperture area, vignetting, motion
        of σ 0.5 px and 0.03° a frame, diffraction, and a focus drive repeating to ±10 % with 0.01 D of backlash."""
        return cls(real_stops=True, exposure_jitter=0.015, aperture_jitter=0.03, vignetting=True, motion_px=0.5,
                   motion_deg=0.03, diffraction=True, focus_jitter=0.1, focus_hysteresis_d=0.01)  # fmt: skip

    @property
    def is_ideal(self) -> bool:
        return self == BodyModel()

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def shot(self, f_number: float, exposure_s: float, rng: np.random.Generator) -> ShotTruth:
        """What this body does to one shot at the marked ``f_number`` and ``exposure_s`` (draws from ``rng`` only
        for the impairments that are on, so that an ideal body draws nothing)."""
        n = real_f_number(f_number) if self.real_stops else f_number
        t = real_exposure_s(exposure_s) if self.real_stops else exposure_s
        if self.exposure_jitter > 0:
            t *= max(1.0 + self.exposure_jitter * rng.standard_normal(), 0.5)
        if self.aperture_jitter > 0:  # the aperture's area: N ∝ 1/diameter = 1/sqrt(area)
            n /= math.sqrt(max(1.0 + self.aperture_jitter * rng.standard_normal(), 0.5))
        shift = (0.0, 0.0)
        if self.motion_px > 0:
            shift = (float(self.motion_px * rng.standard_normal()), float(self.motion_px * rng.standard_normal()))
        roll = float(self.motion_deg * rng.standard_normal()) if self.motion_deg > 0 else 0.0
        corner = corner_illumination(n) if self.vignetting else 1.0
        return ShotTruth(f_number, exposure_s, n, t, corner, shift, roll)

    def apply(self, image: np.ndarray, truth: ShotTruth) -> np.ndarray:
        """The optical image [H, W, C] (working pixels) as this shot's sensor receives it: moved with the camera,
        then vignetted (the falloff is the lens's, fixed on the sensor)."""
        out = np.asarray(image, dtype=np.float64)
        if not truth.motion.is_identity:  # a point at x on the optical image lands at motion(x) on the sensor
            out = sample(out, truth.motion.inverse())
        if self.vignetting:
            out = out * relative_illumination(out.shape[:2], truth.f_number)[..., None]
        return out.astype(np.float32)


def corner_illumination(f_number: float) -> float:
    """Relative illumination of the image's corners at the real ``f_number`` (the centre's is 1)."""
    return NATURAL_CORNER * (1.0 - _mechanical_loss(f_number))


def _mechanical_loss(f_number: float) -> float:
    wider = max((MECHANICAL_FROM_F / f_number) ** 2 - 1.0, 0.0)
    return min(MECHANICAL_PER_STOP * wider, MECHANICAL_LIMIT)


def relative_illumination(shape: tuple[int, int], f_number: float) -> np.ndarray:
    """[H, W]: the illumination relative to the centre at the real ``f_number``: cos⁴ of the field angle (the corner's
    NATURAL_CORNER), times 1 − loss·ρ⁴ for the mechanical vignetting, ρ the distance from the centre over the
    corner's."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rho = np.hypot(x - (w - 1) / 2.0, y - (h - 1) / 2.0) / math.hypot((w - 1) / 2.0, (h - 1) / 2.0)
    tan_corner = math.sqrt(NATURAL_CORNER**-0.5 - 1.0)  # cos⁴θ_c = NATURAL_CORNER
    natural = np.cos(np.arctan(rho * tan_corner)) ** 4
    return natural * (1.0 - _mechanical_loss(f_number) * rho**4)
