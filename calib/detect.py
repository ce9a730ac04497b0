"""ChArUco detection (OpenCV ≥ 4.7: ``CharucoDetector.detectBoard``, ``board.matchImagePoints``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from calib.board import BoardSpec
from defocus_common.errors import InputError
from defocus_common.files import RAW_SUFFIXES

MIN_CORNERS = 8
"""A view with fewer ChArUco corners than this is rejected (too little to constrain a pose)."""
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


class ViewRejected(InputError):
    """A view could not be used; the message names the file and the reason."""


@dataclass(frozen=True)
class Detection:
    """The ChArUco corners found in one view: ``ids`` [N], ``image_points`` [N, 2] pixels,
    ``object_points`` [N, 3] metres on the board; ``size`` (width, height) of the image."""

    name: str
    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    size: tuple[int, int]


def read_gray(path: Path) -> np.ndarray:
    """A view as uint8 grey: ordinary images through OpenCV, RAW files demosaicked by rawpy."""
    if path.suffix.lower() in RAW_SUFFIXES:
        import rawpy

        try:
            with rawpy.imread(str(path)) as raw:
                rgb = raw.postprocess(use_camera_wb=True, output_bps=8, user_flip=0)
        except (rawpy.LibRawError, OSError, ValueError) as error:
            raise ViewRejected(f"{path.name}: not a readable RAW file ({error})") from None
        return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ViewRejected(f"{path.name}: not a readable image")
    return image


def detect(spec: BoardSpec, image: np.ndarray, name: str, min_corners: int = MIN_CORNERS) -> Detection:
    """Find the board's corners in a uint8 grey image. Raises :class:`ViewRejected` with too few."""
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(image)
    found = 0 if ids is None else len(ids)
    if found < min_corners:
        raise ViewRejected(
            f"{name}: {found} ChArUco corners found, at least {min_corners} of {spec.corners} needed "
            "(board hidden, blurred, too small or not this board?)"
        )
    object_points, image_points = board.matchImagePoints(corners, ids)
    return Detection(
        name=name,
        ids=ids.reshape(-1).astype(np.int32),
        image_points=image_points.reshape(-1, 2).astype(np.float32),
        object_points=object_points.reshape(-1, 3).astype(np.float32),
        size=(int(image.shape[1]), int(image.shape[0])),
    )


def detect_folder(spec: BoardSpec, folder: Path) -> tuple[dict[str, Detection], dict[str, str]]:
    """Detect the board in every image of ``folder``: (detections by file stem, rejected stem → reason)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ViewRejected(f"{folder} is not a folder of calibration views")
    files = sorted(
        p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES or p.suffix.lower() in RAW_SUFFIXES
    )
    if not files:
        raise ViewRejected(f"{folder} holds no images ({', '.join(IMAGE_SUFFIXES)}, or a camera's RAW files)")
    found, rejected = {}, {}
    for path in files:
        try:
            found[path.stem] = detect(spec, read_gray(path), path.name)
        except ViewRejected as error:
            rejected[path.stem] = str(error)
    sizes = {d.size for d in found.values()}
    if len(sizes) > 1:
        raise ViewRejected(f"{folder}: views of different sizes {sorted(sizes)}; one camera, one resolution")
    return found, rejected
