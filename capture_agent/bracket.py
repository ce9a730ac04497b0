"""The aperture bracket: plan the exposures, then drive the camera through them.

Exposure is held constant across apertures at fixed ISO: t(N) = t_base · (N / N_base)², snapped to
the nearest speed the body offers. The snapped value is what the camera is asked for; what it
reports, and what the RAW file's EXIF says, are recorded — never the plan.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

from capture_agent.camera.base import Camera, CameraError, Choices, Exposure, Shot
from capture_agent.camera.values import nearest
from capture_agent.rig import BracketConfig, FocusStep


@dataclass(frozen=True)
class PlannedFrame:
    """One frame of the plan. ``ideal_exposure_s`` is t_base · (N / N_base)² before snapping."""

    role: str
    f_number: float
    exposure_s: float
    ideal_exposure_s: float
    iso: float | None
    focus_step: FocusStep | None = None
    """Role ``focus_step``: the focus move made before it."""

    @property
    def snap_error_stops(self) -> float:
        return math.log2(self.exposure_s / self.ideal_exposure_s)


def _offered(value: float, offered: tuple[float, ...], what: str) -> float:
    for v in offered:
        if abs(v - value) <= 1e-6 * max(v, value):
            return v
    near = ", ".join(f"{v:g}" for v in sorted(offered, key=lambda v: abs(math.log(v / value)))[:3])
    raise CameraError(f"the camera does not offer {what} {value:g} (nearest: {near}); change rig.toml's bracket")


def plan_bracket(config: BracketConfig, choices: Choices) -> list[PlannedFrame]:
    """The frames to take, all-in-focus (largest f-number) first, then the others by decreasing f-number."""
    if not choices.f_numbers or not choices.exposures_s:
        raise CameraError(
            "the camera reports no f-number or shutter-speed control (is the lens attached, mode dial on M?)"
        )
    iso = _offered(config.iso, choices.isos, "ISO") if choices.isos else None
    frames = []
    for n in sorted(config.f_numbers, reverse=True):
        f_number = _offered(n, choices.f_numbers, "f-number")
        ideal = config.base_exposure_s * (f_number / config.base_f_number) ** 2
        frames.append(
            PlannedFrame(
                role="aif" if not frames else "blurred",
                f_number=f_number,
                exposure_s=nearest(ideal, choices.exposures_s),
                ideal_exposure_s=ideal,
                iso=iso,
            )
        )
    step = config.focus_step
    if step is not None:
        n = min(config.f_numbers) if step.f_number is None else step.f_number
        like = next((f for f in frames if math.isclose(f.f_number, n, rel_tol=1e-6)), None)
        if like is None or like.role == "aif":
            raise CameraError(f"the focus step's f/{n:g} must be one of the bracket's blurred apertures")
        frames.append(dataclasses.replace(like, role="focus_step", focus_step=step))
    return frames


def run_bracket(
    camera: Camera, plan: list[PlannedFrame], say: Callable[[str], None] = print
) -> Iterator[tuple[PlannedFrame, Exposure, Shot]]:
    """Set each planned exposure, capture, and yield (plan, what the body reported after setting, shot). Before a
    focus-step frame, the focus is driven (and left there, which ``say`` tells); where the body cannot drive it,
    ``say`` tells why and what to do instead, and the frame is not taken (the bracket is kept)."""
    camera.set_raw()
    for frame in plan:
        if frame.focus_step is not None:
            try:
                camera.drive_focus(frame.focus_step.direction, frame.focus_step.steps)
            except CameraError as error:
                say(f"no focus-step frame: {error}. Without it, near and far cannot be told apart: focus in front "
                    "of the nearest object, or give --side when solving")  # fmt: skip
                return
            say(f"the focus was driven {frame.focus_step} for the last frame and left there: refocus before the "
                "next scene")  # fmt: skip
        reported = camera.set_exposure(Exposure(frame.f_number, frame.exposure_s, frame.iso))
        yield frame, reported, camera.capture()
