"""The narrow interface every camera backend offers; bracketing lives above it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol


class CameraError(RuntimeError):
    """The camera could not do what was asked; the message says what to do about it."""


@dataclass(frozen=True)
class Exposure:
    """Exposure settings: f-number N, exposure time in seconds, ISO (None where the body has no ISO control)."""

    f_number: float
    exposure_s: float
    iso: float | None = None


@dataclass(frozen=True)
class Choices:
    """The values a body offers, as numbers, in the body's own order. Empty where it has no such control."""

    f_numbers: tuple[float, ...]
    exposures_s: tuple[float, ...]
    isos: tuple[float, ...]
    formats: tuple[str, ...] = ()


@dataclass(frozen=True)
class Shot:
    """One captured file as the camera delivered it, and the settings the camera reported for it."""

    data: bytes
    filename: str
    reported: Exposure


class Camera(Protocol):
    """A camera the bracket can drive. Calls come from one thread."""

    @property
    def description(self) -> str:
        """Make and model, and the port, for messages and ``check-camera``."""
        ...

    @property
    def diffraction(self) -> bool:
        """Whether its frames carry their aperture's diffraction (a real lens's always do; the scene records it)."""
        ...

    def choices(self) -> Choices: ...

    def settings(self) -> dict[str, str]:
        """Every setting the body reports, name → current value (for ``check-camera``)."""
        ...

    def set_raw(self) -> None:
        """Make the body write RAW files (a no-op where it only writes RAW)."""
        ...

    def set_exposure(self, exposure: Exposure) -> Exposure:
        """Apply the values (each one of :meth:`choices`) and return what the body reports afterwards."""
        ...

    def drive_focus(self, direction: str, steps: int) -> None:
        """Move the focus one step ``direction`` ("near" or "far") of size ``steps`` (1–3) and leave it there;
        CameraError saying why where the body or lens cannot (no such control, the lens on MF, at its limit)."""
        ...

    def capture(self) -> Shot: ...

    def close(self) -> None: ...
