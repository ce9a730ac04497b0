"""A simulated DSLR behind the camera interface: renders, exposes and writes a DNG for each capture."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from datetime import datetime

import numpy as np

from capture_agent.camera.base import CameraError, Choices, Exposure, Shot
from capture_agent.camera.values import nearest
from capture_agent.sim.body import BodyModel, ShotTruth, real_exposure_s, real_f_number
from capture_agent.sim.diffraction import diffract
from capture_agent.sim.dng import DngExif, write_dng
from capture_agent.sim.optics import render_defocus
from capture_agent.sim.scene import SimScene
from capture_agent.sim.sensor import SensorModel
from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.resample import Similarity, sample
from defocus_common.scene import FOCUS_STEPS

# A Canon-like body in third stops.
F_NUMBERS = (1.4, 1.6, 1.8, 2.0, 2.2, 2.5, 2.8, 3.2, 3.5, 4.0, 4.5, 5.0, 5.6, 6.3, 7.1, 8.0, 9.0, 10.0, 11.0,
             13.0, 14.0, 16.0, 18.0, 20.0, 22.0)  # fmt: skip
EXPOSURES_S = tuple(
    [30.0, 25.0, 20.0, 15.0, 13.0, 10.0, 8.0, 6.0, 5.0, 4.0, 3.2, 2.5, 2.0, 1.6, 1.3, 1.0, 0.8, 0.6, 0.5, 0.4, 0.3]
    + [1.0 / d for d in (4, 5, 6, 8, 10, 13, 15, 20, 25, 30, 40, 50, 60, 80, 100, 125, 160, 200, 250, 320, 400, 500,
                         640, 800, 1000, 1250, 1600, 2000, 2500, 3200, 4000)]
)  # fmt: skip


def check_bracket(f_numbers: tuple[float, ...], flag: str) -> None:
    """InputError naming ``flag`` unless ``f_numbers`` are at least two distinct stops the simulated body has."""
    if len(f_numbers) < 2:
        raise InputError(f"{flag} needs at least two apertures, e.g. 22,8")
    for n in f_numbers:
        if not any(math.isclose(n, stop, rel_tol=1e-6) for stop in F_NUMBERS):
            raise InputError(
                f"{flag}: the simulated body has no f/{n:g}: it offers third stops from f/{F_NUMBERS[0]:g} to "
                f"f/{F_NUMBERS[-1]:g} ({', '.join(f'{stop:g}' for stop in F_NUMBERS)})"
            )
    if len(set(f_numbers)) != len(f_numbers):
        raise InputError(f"{flag}: the apertures must be distinct, got {','.join(f'{n:g}' for n in f_numbers)}")


FOCUS_STEP_DIOPTERS = {1: 0.04, 2: 0.2, 3: 1.0}
"""The simulated lens's focus move per drive step size (Canon's Near/Far 1, 2, 3), diopters."""
FOCUS_NEAR_LIMIT_F = 8.0
"""The simulated lens focuses no nearer than this many focal lengths (0.4 m for 50 mm)."""
ISOS = (100.0, 125.0, 160.0, 200.0, 250.0, 320.0, 400.0, 500.0, 640.0, 800.0, 1000.0, 1250.0, 1600.0, 3200.0, 6400.0)


class SimulatedCamera:
    """A camera that photographs a :class:`SimScene` through a thin lens.

    The sensor is modelled at twice the working resolution along each axis, the optical image being
    constant over each Bayer quad, so that the agent's half-size decode lands back on the scene's
    grid. Each capture renders the defocus of the current f-number (numpy, :mod:`.optics`), exposes it
    with shot and read noise, and returns a DNG whose EXIF states the settings used.

    Args:
        scene: what the camera looks at.
        focal_length_m, focus_distance_m: the lens and where it is focused.
        sensor: the noise and level model.
        report_focus: write the focus distance into EXIF (SubjectDistance) as some bodies do.
        latency_s: extra time a capture takes beyond the exposure (mirror, readout, USB), slept for real.
        pixel_pitch_m: pixel pitch at the working resolution (default f / fx, the pinhole's).
        seed: noise seed (and, drawn apart from the noise, the body's impairments).
        body: what the body does beyond the ideal (:class:`~capture_agent.sim.body.BodyModel`); what it did to each
            DNG it wrote is in :attr:`truths`, in order.
    """

    def __init__(
        self,
        scene: SimScene,
        focal_length_m: float,
        focus_distance_m: float,
        *,
        sensor: SensorModel | None = None,
        report_focus: bool = True,
        latency_s: float = 0.0,
        pixel_pitch_m: float | None = None,
        seed: int = 0,
        body: BodyModel | None = None,
    ) -> None:
        self.scene = scene
        self.sensor = sensor or SensorModel()
        self.focal_length_m = focal_length_m
        self.focus_distance_m = focus_distance_m
        # the pixel pitch at the scene's (working) resolution: f / fx unless given
        pitch = focal_length_m / scene.fx if pixel_pitch_m is None else pixel_pitch_m
        self.lens = ThinLens(focal_length_m, focus_distance_m, 8.0, pitch)
        self.sensor_pixel_pitch_m = self.lens.pixel_pitch_m / 2.0
        self.report_focus = report_focus
        self.latency_s = latency_s
        self._rng = np.random.default_rng(seed)
        self.body = BodyModel.ideal() if body is None else body
        self._body_rng = np.random.default_rng([seed, 1])  # apart from the noise: an ideal body's noise is unchanged
        self.truths: list[ShotTruth] = []
        """What the body did to each DNG written, in order (none on an ideal body)."""
        self._renders: dict[tuple[float, float], np.ndarray] = {}
        self.bracket_focus_m = focus_distance_m
        self._focus_rng = np.random.default_rng([seed, 2])
        self._last_direction: str | None = None
        self._lock = threading.Lock()
        self._exposure = Exposure(8.0, 1.0 / 60.0, 100.0)
        self._count = 0

    @property
    def description(self) -> str:
        w, h = self.scene.size
        return (
            f"Simulated DSLR ({2 * w}×{2 * h} RGGB, {self.focal_length_m * 1000:g} mm at {self.focus_distance_m:g} m)"
        )

    @property
    def diffraction(self) -> bool:
        return self.body.diffraction

    def choices(self) -> Choices:
        return Choices(F_NUMBERS, EXPOSURES_S, ISOS, ("RAW",))

    def settings(self) -> dict[str, str]:
        e = self._exposure
        return {"f-number": f"f/{e.f_number:g}", "shutterspeed": f"{e.exposure_s:.6g}s", "iso": f"{e.iso:g}",
                "imageformat": "RAW"}  # fmt: skip

    def set_raw(self) -> None:
        return None

    def set_exposure(self, exposure: Exposure) -> Exposure:
        for value, offered, name in (
            (exposure.f_number, F_NUMBERS, "f-number"),
            (exposure.exposure_s, EXPOSURES_S, "exposure time"),
            (exposure.iso if exposure.iso is not None else ISOS[0], ISOS, "ISO"),
        ):
            if not any(abs(value - v) <= 1e-9 * v for v in offered):
                raise InputError(f"{name} {value:g} is not offered (nearest: {nearest(value, offered):g})")
        self._exposure = Exposure(exposure.f_number, exposure.exposure_s, exposure.iso or ISOS[0])
        return self._exposure

    def optical_image(self, f_number: float) -> np.ndarray:
        """The defocused radiance [H, W, 3] at ``f_number`` and the current focus, diffracted where the body's optics
        do (cached: rendering is deterministic)."""
        key = (f_number, self.lens.focus_distance_m)
        with self._lock:
            if key not in self._renders:
                lens = self.lens.with_f_number(f_number)
                image = render_defocus(self.scene.radiance, self.scene.depth_m, lens, self.body.aperture_blades)
                if self.body.diffraction:
                    image = diffract(image, f_number, lens.pixel_pitch_m)
                self._renders[key] = image
            return self._renders[key]

    @property
    def magnification(self) -> float:
        """The image's scale at the current focus against the bracket's: v(F) / v(F₀), v = f·F / (F − f)."""
        f = self.focal_length_m
        return (self.focus_distance_m / (self.focus_distance_m - f)) / (
            self.bracket_focus_m / (self.bracket_focus_m - f)
        )

    def drive_focus(self, direction: str, steps: int) -> None:
        """One move of the focus drive: FOCUS_STEP_DIOPTERS[steps] diopters ``direction``, varied by the body's
        ``focus_jitter``, less its ``focus_hysteresis_d`` where the last move went the other way; CameraError at
        the lens's near limit (FOCUS_NEAR_LIMIT_F focal lengths) or past infinity."""
        if direction not in FOCUS_STEPS or steps not in FOCUS_STEP_DIOPTERS:
            raise CameraError(f"the simulated body drives focus near or far by 1–3 steps, not {direction} {steps}")
        size = FOCUS_STEP_DIOPTERS[steps]
        if self.body.focus_jitter > 0:
            size *= max(1.0 + self.body.focus_jitter * float(self._focus_rng.standard_normal()), 0.2)
        if self._last_direction not in (None, direction):
            size = max(size - self.body.focus_hysteresis_d, 0.0)
        inverse = 1.0 / self.focus_distance_m + (size if direction == "near" else -size)
        if inverse <= 0.0:
            raise CameraError("the lens is at its far limit (infinity): the focus cannot move farther")
        if 1.0 / inverse < FOCUS_NEAR_LIMIT_F * self.focal_length_m:
            raise CameraError("the lens is at its near limit: the focus cannot move nearer")
        self._last_direction = direction
        self.focus_distance_m = 1.0 / inverse
        self.lens = dataclasses.replace(self.lens, focus_distance_m=self.focus_distance_m)

    def dng(self, exposure: Exposure) -> bytes:
        """The DNG file this camera writes for ``exposure`` (noise drawn anew each call); on a body that is not
        ideal, what the body did to it is appended to :attr:`truths`."""
        iso = exposure.iso or ISOS[0]
        truth, exif_stop = None, {}
        refocused = self.focus_distance_m != self.bracket_focus_m
        if self.body.is_ideal:
            image, f_number, exposure_s = self.optical_image(exposure.f_number), exposure.f_number, exposure.exposure_s
            if refocused:  # the frame breathes
                image = sample(image, Similarity(scale=self.magnification).inverse()).astype(np.float32)
        else:
            truth = self.body.shot(exposure.f_number, exposure.exposure_s, self._body_rng)
            if refocused:
                truth = dataclasses.replace(truth, magnification=self.magnification,
                                            focus_distance_m=self.focus_distance_m)  # fmt: skip
            image = self.body.apply(self.optical_image(truth.f_number), truth)
            f_number, exposure_s = truth.f_number, truth.exposure_s
            if self.body.real_stops:  # the body's own idea of its stop: the real one, without its jitter
                exif_stop = {"aperture_value": 2.0 * math.log2(real_f_number(exposure.f_number)),
                             "shutter_speed_value": -math.log2(real_exposure_s(exposure.exposure_s))}  # fmt: skip
        plane = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)
        mosaic = self.sensor.expose(plane, exposure_s, f_number, iso, self._rng)
        exif = DngExif(
            f_number=exposure.f_number,
            exposure_s=exposure.exposure_s,
            iso=int(iso),
            focal_length_m=self.focal_length_m,
            focus_distance_m=self.focus_distance_m if self.report_focus else None,
            taken_at=datetime.now(),
            pixel_pitch_m=self.sensor_pixel_pitch_m,
            **exif_stop,
        )
        data = write_dng(
            mosaic,
            black_level=self.sensor.black_level,
            white_level=self.sensor.white_level,
            as_shot_neutral=self.sensor.as_shot_neutral(),
            exif=exif,
        )
        if truth is not None:
            self.truths.append(truth)
        return data

    def capture(self) -> Shot:
        start = time.monotonic()
        data = self.dng(self._exposure)
        self._count += 1
        remaining = self._exposure.exposure_s + self.latency_s - (time.monotonic() - start)
        if self.latency_s > 0 and remaining > 0:
            time.sleep(remaining)
        return Shot(data=data, filename=f"SIM_{self._count:04d}.DNG", reported=self._exposure)

    def close(self) -> None:
        return None
