"""``rig-calib``: print a ChArUco board, solve the rig calibration from paired views, check a file."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rig-calib", description="Calibrate the DSLR + RealSense rig (ChArUco).")
    commands = parser.add_subparsers(dest="command", required=True)
    board = commands.add_parser("board", help="write a ChArUco board at true scale (PDF or PNG) and BOARD.json")
    board.add_argument("-o", "--out", type=Path, required=True, help="board.pdf or board.png")
    board.add_argument("--squares", default="7x5", help="squares across x down (default 7x5, the paper's)")
    board.add_argument("--square-mm", type=float, default=40.0)
    board.add_argument("--marker-mm", type=float, default=30.0)
    board.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary (default DICT_5X5_100)")
    board.add_argument("--dpi", type=int, default=300)

    solve = commands.add_parser("solve", help="intrinsics of both cameras and the DSLR→RealSense pose")
    solve.add_argument("--dslr", type=Path, required=True, help="folder of full-resolution DSLR views")
    solve.add_argument("--realsense", type=Path, required=True, help="folder of RealSense colour views (same stems)")
    solve.add_argument("--board", type=Path, help="BOARD.json (default: the paper's 7×5 board)")
    solve.add_argument(
        "--realsense-sdk", type=Path, help="scene.json (or a JSON of fx, fy, cx, cy, width, height) with the SDK's "
        "RealSense colour intrinsics, to compare",
    )  # fmt: skip
    solve.add_argument("-o", "--out", type=Path, required=True, help="rig.json to write (never overwritten)")

    check = commands.add_parser("check", help="validate a rig calibration file and print a summary")
    check.add_argument("file", type=Path)
    return parser


def _board(args: argparse.Namespace) -> int:
    from calib.board import BoardError, BoardSpec, write_board

    try:
        squares_x, squares_y = (int(v) for v in args.squares.lower().split("x"))
    except ValueError:
        raise BoardError(f"--squares must be like 7x5, got {args.squares!r}") from None
    spec = BoardSpec(squares_x, squares_y, args.square_mm / 1000.0, args.marker_mm / 1000.0, args.dict)
    page, board_json = write_board(spec, args.out, args.dpi)
    print(f"wrote {page} (print at 100 %: squares must measure {args.square_mm:.1f} mm) and {board_json}")
    return 0


def _sdk_intrinsics(path: Path) -> dict:
    doc = json.loads(path.read_text(encoding="utf-8"))
    if "capture" in doc:  # a scene.json written by the capture agent
        doc = (doc["capture"].get("realsense") or {}).get("color_intrinsics")
        if not doc:
            raise ValueError(f"{path}: the scene records no RealSense colour intrinsics")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in doc]
    if missing:
        raise ValueError(f"{path}: RealSense intrinsics lack {missing}")
    return doc


def _solve(args: argparse.Namespace) -> int:
    from calib.board import BoardSpec
    from calib.solve import solve_rig
    from defocus_common.files import refuse_overwrite, write_atomic

    refuse_overwrite(args.out.parent, [args.out.name], "a calibration is never overwritten")
    spec = BoardSpec.read(args.board) if args.board else BoardSpec()
    sdk = _sdk_intrinsics(args.realsense_sdk) if args.realsense_sdk else None
    doc, report = solve_rig(spec, args.dslr, args.realsense, sdk)
    for line in report:
        print(line)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, (json.dumps(doc, indent=2) + "\n").encode())
    print(f'wrote {args.out}; reference it from rig.toml: [calibration] file = "{args.out.name}"')
    return 0


def _check(args: argparse.Namespace) -> int:
    from defocus_common.calibration import read_calibration, rotation_angle_deg

    cal = read_calibration(args.file)
    for what, cam in (("dslr", cal.dslr), ("realsense_color", cal.realsense_color)):
        k = cam.K
        rms = cal.doc[what].get("rms_px")
        rms_text = "" if rms is None else f", RMS {rms:.3f} px"
        print(f"{what}: {cam.size[0]}×{cam.size[1]}, fx {k[0, 0]:.2f}, fy {k[1, 1]:.2f}, "
              f"c ({k[0, 2]:.1f}, {k[1, 2]:.1f}), k1 {cam.dist[0]:+.4f}{rms_text}")  # fmt: skip
    centre = -cal.R.T @ cal.t
    print(f"realsense_from_dslr: {rotation_angle_deg(cal.R):.2f}° rotation, RealSense centre at "
          f"({', '.join(f'{v * 1000:.1f}' for v in centre)}) mm in DSLR coordinates, baseline "
          f"{np.linalg.norm(cal.t) * 1000:.1f} mm")  # fmt: skip
    print(f"{args.file}: valid (version {cal.doc['version']})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from calib.board import BoardError
    from calib.detect import ViewRejected
    from calib.solve import CalibrationFailed
    from defocus_common.calibration import CalibrationError

    try:
        return {"board": _board, "solve": _solve, "check": _check}[args.command](args)
    except (
        BoardError,
        ViewRejected,
        CalibrationFailed,
        CalibrationError,
        ValueError,
        FileExistsError,
        OSError,
    ) as error:
        print(f"rig-calib {args.command}: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
