"""RAW → linear RGB with rawpy (LibRaw): no gamma, no tone curve, one white balance for a whole scene.

Per channel: subtract the black level, divide by (white − black), multiply by the white-balance gain;
each 2×2 Bayer quad becomes one RGB pixel (half size: R, mean of the two greens, B), then an area
average (OpenCV's INTER_AREA) brings the image to the working resolution. Both steps preserve the mean, so the
energy-balance arithmetic stays exact. Pixels at the white level are tracked as saturated.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import cv2
import numpy as np
import rawpy

from capture_agent.exif import RawFileError

SATURATION_FRACTION = 0.98
"""A raw value above black + this × (white − black) counts as saturated."""


@dataclass(frozen=True)
class LinearFrame:
    """One decoded frame.

    Attributes:
        rgb: [H, W, 3] float32 linear RGB, 1.0 = the sensor's white level after white balance of green.
        saturated: [H, W] bool, True where any raw pixel behind the output pixel was saturated.
        white_balance: (R, G, B) gains applied, green = 1.
        downsample: sensor pixels per output pixel along each axis (pixel pitch scales by this).
        sensor_size: (width, height) of the visible raw image in pixels.
    """

    rgb: np.ndarray
    saturated: np.ndarray
    white_balance: tuple[float, float, float]
    downsample: float
    sensor_size: tuple[int, int]


def as_shot_white_balance(data: bytes) -> tuple[float, float, float]:
    """The camera's as-shot white balance gains (R, G, B) of a RAW file, normalised to green = 1."""
    with _open(data) as raw:
        gains = [float(g) for g in raw.camera_whitebalance[:3]]
    if not all(np.isfinite(gains)) or min(gains) <= 0:
        raise RawFileError(f"RAW file's as-shot white balance is unusable: {gains}")
    return (gains[0] / gains[1], 1.0, gains[2] / gains[1])


def _open(data: bytes):
    try:
        return rawpy.imread(io.BytesIO(data))
    except (rawpy.LibRawError, ValueError, OSError) as error:
        raise RawFileError(f"not a readable RAW file: {error}") from None


def area_resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Exact area average of a float32 [H, W] or [H, W, C] image to ``size`` (width, height): every input
    pixel contributes by the fraction of it each output pixel covers, so the mean is preserved."""
    return cv2.resize(np.ascontiguousarray(image, dtype=np.float32), size, interpolation=cv2.INTER_AREA)


def decode_raw(
    data: bytes, white_balance: tuple[float, float, float], working_size: tuple[int, int] | None = None
) -> LinearFrame:
    """Decode RAW bytes to a :class:`LinearFrame`; ``working_size`` is (width, height), default half size."""
    with _open(data) as raw:
        try:
            mosaic = raw.raw_image_visible
        except rawpy.LibRawError as error:
            raise RawFileError(f"RAW image data could not be unpacked: {error}") from None
        pattern = np.asarray(raw.raw_pattern)
        colours = raw.color_desc.decode("ascii", "replace")
        black = np.asarray(raw.black_level_per_channel, dtype=np.float32)
        white = float(raw.white_level)
        if pattern.shape != (2, 2) or sorted(colours[int(i)] for i in pattern.ravel()) != ["B", "G", "G", "R"]:
            raise RawFileError(f"RAW file has an unsupported colour filter ({colours}, pattern {pattern.tolist()})")
        h, w = (mosaic.shape[0] // 2) * 2, (mosaic.shape[1] // 2) * 2
        planes: dict[str, list[np.ndarray]] = {"R": [], "G": [], "B": []}
        saturated = np.zeros((h // 2, w // 2), dtype=bool)
        for i in range(2):
            for j in range(2):
                index = int(pattern[i, j])
                sub = mosaic[i:h:2, j:w:2]
                level = black[index]
                if white <= level:
                    raise RawFileError(f"RAW white level {white} is not above the black level {level}")
                saturated |= sub >= level + SATURATION_FRACTION * (white - level)
                planes[colours[index]].append((sub.astype(np.float32) - level) / np.float32(white - level))
    gains = np.asarray(white_balance, dtype=np.float32)
    rgb_planes = [
        planes["R"][0] * gains[0],
        (planes["G"][0] + planes["G"][1]) * (0.5 * gains[1]),
        planes["B"][0] * gains[2],
    ]
    half = (w // 2, h // 2)
    size = half if working_size is None else tuple(int(v) for v in working_size)
    if size[0] > half[0] or size[1] > half[1] or min(size) < 1:
        raise ValueError(f"working resolution {size[0]}×{size[1]} must be at most half the sensor, {half[0]}×{half[1]}")
    if size != half:
        rgb_planes = [area_resize(p, size) for p in rgb_planes]
        saturated = area_resize(saturated.astype(np.float32), size) > 0
    return LinearFrame(
        rgb=np.stack(rgb_planes, axis=-1),
        saturated=saturated,
        white_balance=(float(gains[0]), float(gains[1]), float(gains[2])),
        downsample=w / size[0],
        sensor_size=(int(mosaic.shape[1]), int(mosaic.shape[0])),
    )
