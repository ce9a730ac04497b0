"""The ChArUco board: its parameters (BOARD.json), the OpenCV board, and a print at true scale."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image, ImageDraw, ImageFont

from defocus_common import validate
from defocus_common.documents import read_json
from defocus_common.errors import InputError
from defocus_common.files import refuse_overwrite, write_atomic

MM_PER_INCH = 25.4


class BoardError(InputError):
    """Board parameters or BOARD.json broke a rule; the message names the field."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` × ``squares_y`` chessboard squares of ``square_m`` with ArUco
    markers of ``marker_m`` from ``dictionary`` in the white squares. Defaults: the paper's 7×5."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.040
    marker_m: float = 0.030
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            validate.number(getattr(self, name), f"board: {name}", BoardError, minimum=3, maximum=40, integer=True)
        for name in ("square_m", "marker_m"):
            validate.number(getattr(self, name), f"board: {name}", BoardError, minimum=0, maximum=1, open_min=True,
                            open_max=True, unit="m")  # fmt: skip
        if self.marker_m >= self.square_m:
            raise BoardError(f"board: marker_m ({self.marker_m}) must be smaller than square_m ({self.square_m})")
        validate.string(self.dictionary, "board: dictionary", BoardError)
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise BoardError(f"board: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_100)")
        markers = (self.squares_x * self.squares_y) // 2
        size = int(self.dictionary.rsplit("_", 1)[1]) if self.dictionary.rsplit("_", 1)[1].isdigit() else 1000
        if markers > size:
            raise BoardError(f"board: {markers} markers do not fit {self.dictionary} ({size} markers)")

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary)

    @property
    def corners(self) -> int:
        """Inner chessboard corners, the points calibration uses."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def image(self, px_per_m: float) -> np.ndarray:
        """The board alone, uint8 grey, ``px_per_m`` pixels per metre (square side = square_m · px_per_m)."""
        size = (round(self.squares_x * self.square_m * px_per_m), round(self.squares_y * self.square_m * px_per_m))
        return self.board().generateImage(size, marginSize=0, borderBits=1)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Any) -> BoardSpec:
        validate.mapping(doc, "BOARD.json", BoardError)
        unknown = sorted(set(doc) - {f for f in cls.__dataclass_fields__})
        if unknown:
            raise BoardError(f"BOARD.json: unknown keys {unknown}")
        return cls(**doc)

    @classmethod
    def read(cls, path: str | Path) -> BoardSpec:
        doc = read_json(Path(path), f"board file {path}", BoardError)
        try:
            return cls.from_json(doc)
        except TypeError as error:
            raise BoardError(f"board file {path}: {error}") from None


def write_board(spec: BoardSpec, out: str | Path, dpi: int = 300) -> tuple[Path, Path]:
    """Write the board as a PDF or PNG page at true scale (``dpi``), with its size stated to check with
    a ruler, and ``BOARD.json`` beside it. Returns both paths; refuses to overwrite either."""
    out = Path(out)
    if out.suffix.lower() not in (".pdf", ".png"):
        raise BoardError(f"board output must end in .pdf or .png, got {out.name}")
    if not 72 <= dpi <= 2400:
        raise BoardError(f"--dpi must be in [72, 2400], got {dpi}")
    board_json = out.parent / "BOARD.json"
    same_board = board_json.exists() and BoardSpec.read(board_json) == spec
    refuse_overwrite(out.parent, [out.name] + ([] if same_board else [board_json.name]), "choose another folder")
    px_per_m = dpi / MM_PER_INCH * 1000.0
    board = spec.image(px_per_m)
    margin = round(15 / MM_PER_INCH * dpi)
    caption = round(22 / MM_PER_INCH * dpi)
    page = Image.new("L", (board.shape[1] + 2 * margin, board.shape[0] + 2 * margin + caption), 255)
    page.paste(Image.fromarray(board), (margin, margin))
    font = ImageFont.load_default(size=max(10, round(3.2 / MM_PER_INCH * dpi)))
    lines = [
        f"ChArUco {spec.squares_x}x{spec.squares_y}, {spec.dictionary}: squares {spec.square_m * 1000:.1f} mm, "
        f"markers {spec.marker_m * 1000:.1f} mm; board {spec.squares_x * spec.square_m * 1000:.0f} x "
        f"{spec.squares_y * spec.square_m * 1000:.0f} mm",
        "Print at 100 % (no fit-to-page). Check with a ruler: one square side must measure "
        f"{spec.square_m * 1000:.1f} mm.",
        "Mount it flat and rigid; rig-calib solve reads these parameters from BOARD.json.",
    ]
    draw = ImageDraw.Draw(page)
    y = board.shape[0] + margin + round(4 / MM_PER_INCH * dpi)
    for line in lines:
        draw.text((margin, y), line, fill=0, font=font)
        y += round(5 / MM_PER_INCH * dpi)
    fmt = "PDF" if out.suffix.lower() == ".pdf" else "PNG"
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, lambda h: page.save(h, fmt, resolution=float(dpi), dpi=(dpi, dpi)))
    if not same_board:
        write_atomic(board_json, (json.dumps(spec.to_json(), indent=2) + "\n").encode())
    return out, board_json
