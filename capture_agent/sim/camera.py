"""A simulated DSLR behind the camera interface: renders, exposes and writes a DNG for each capture."""

from __future__ import annotations

import math
import threading
import time
from datetime import datetime

import numpy as np

from capture_agent.camera.base import Choices, Exposure, Shot
from capture_agent.camera.values import nearest
from capture_agent.sim.body import BodyModel, ShotTruth, real_exposure_s, real_f_number
from capture_agent.sim.diffraction import diffract
from capture_agent.sim.dng import DngExif, write_dng
from capture_agent.sim.optics import render_defocus
from capture_agent.sim.scene import SimScene
from capture_agent.sim.sensor import SensorModel
from defocus_common.errors import InputError
from defocus_common.lens import ThinLens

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
        self._renders: dict[float, np.ndarray] = {}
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
        """The defocused radiance [H, W, 3] at ``f_number``, diffracted where the body's optics do (cached: rendering
        is deterministic)."""
        with self._lock:
            if f_number not in self._renders:
                lens = self.lens.with_f_number(f_number)
                image = render_defocus(self.scene.radiance, self.scene.depth_m, lens, self.body.aperture_blades)
                if self.body.diffraction:
                    image = diffract(image, f_number, lens.pixel_pitch_m)
                self._renders[f_number] = image
            return self._renders[f_number]

    def dng(self, exposure: Exposure) -> bytes:
        """The DNG file this camera writes for ``exposure`` (noise drawn anew each call); on a body that is not
        ideal, what the body did to it is appended to :attr:`truths`."""
        iso = exposure.iso or ISOS[0]
        truth, exif_stop = None, {}
        if self.body.is_ideal:
            image, f_number, exposure_s = self.optical_image(exposure.f_number), exposure.f_number, exposure.exposure_s
        else:
            truth = self.body.shot(exposure.f_number, exposure.exposure_s, self._body_rng)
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
