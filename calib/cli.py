"""``rig-calib``: print a ChArUco board, solve the rig calibration from paired views, check a file."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from defocus_common.cli import args as cli_args
from defocus_common.cli.args import positive, size
from defocus_common.documents import read_json
from defocus_common.errors import InputError

PROG = "rig-calib"


def build_parser() -> argparse.ArgumentParser:
    parser = cli_args.parser(PROG, "Calibrate the DSLR + RealSense rig (ChArUco).")
    commands = cli_args.subcommands(parser)
    board = commands.add_parser("board", help="write a ChArUco board at true scale (PDF or PNG) and BOARD.json")
    board.add_argument("-o", "--out", type=Path, required=True, help="board.pdf or board.png")
    board.add_argument("--squares", type=size, default="7x5", help="squares across x down (the paper's)")
    board.add_argument("--square-mm", type=positive, default=40.0, help="square side")
    board.add_argument("--marker-mm", type=positive, default=30.0, help="ArUco marker side")
    board.add_argument("--dict", default="DICT_5X5_100", help="ArUco dictionary")
    board.add_argument("--dpi", type=int, default=300, help="PNG resolution, dots per inch")

    solve = commands.add_parser("solve", help="intrinsics of both cameras and the DSLR→RealSense pose")
    solve.add_argument("--dslr", type=Path, required=True, help="folder of full-resolution DSLR views")
    solve.add_argument("--realsense", type=Path, required=True, help="folder of RealSense colour views (same stems)")
    solve.add_argument("--board", type=Path, help="BOARD.json (default: the paper's 7×5 board)")
    solve.add_argument(
        "--realsense-sdk", type=Path, help="scene.json (or a JSON of fx, fy, cx, cy, width, height) with the SDK's "
        "RealSense colour intrinsics, to compare",
    )  # fmt: skip
    solve.add_argument("-o", "--out", type=Path, required=True, help="rig.json to write (never overwritten)")
    solve.add_argument("--json", action="store_true", help="print the calibration and report (or the error) as JSON")

    check = commands.add_parser("check", help="validate a rig calibration file and print a summary")
    check.add_argument("file", type=Path, help="rig.json")
    return parser


def _board(args: argparse.Namespace) -> int:
    from calib.board import BoardSpec, write_board

    squares_x, squares_y = args.squares
    spec = BoardSpec(squares_x, squares_y, args.square_mm / 1000.0, args.marker_mm / 1000.0, args.dict)
    page, board_json = write_board(spec, args.out, args.dpi)
    print(f"wrote {page} (print at 100 %: squares must measure {args.square_mm:.1f} mm) and {board_json}")
    return 0


def _sdk_intrinsics(path: Path) -> dict:
    doc = read_json(path, str(path))
    if not isinstance(doc, dict):
        raise InputError(f"{path}: a JSON object of intrinsics (or a scene.json) is needed")
    if "capture" in doc:  # a scene.json written by the capture agent
        doc = (doc["capture"].get("realsense") or {}).get("color_intrinsics")
        if not doc:
            raise InputError(f"{path}: the scene records no RealSense colour intrinsics")
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in doc]
    if missing:
        raise InputError(f"{path}: RealSense intrinsics lack {missing}")
    return doc


def _solve(args: argparse.Namespace) -> int:
    from calib.board import BoardSpec
    from calib.solve import solve_rig
    from defocus_common.files import refuse_overwrite, write_atomic

    refuse_overwrite(args.out.parent, [args.out.name], "a calibration is never overwritten")
    spec = BoardSpec.read(args.board) if args.board else BoardSpec()
    sdk = _sdk_intrinsics(args.realsense_sdk) if args.realsense_sdk else None
    doc, report = solve_rig(spec, args.dslr, args.realsense, sdk)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out, (json.dumps(doc, indent=2) + "\n").encode())
    if args.json:
        print(json.dumps({"out": str(args.out), "calibration": doc, "report": report}, indent=2))
        return 0
    for line in report:
        print(line)
    print(f'wrote {args.out}; reference it from rig.toml: [calibration] file = "{args.out.name}"')
    return 0


def _check(args: argparse.Namespace) -> int:
    from defocus_common.calibration import read_calibration

    cal = read_calibration(args.file)
    for what, cam in (("dslr", cal.dslr), ("realsense_color", cal.realsense_color)):
        k = cam.K
        rms = cal.doc[what].get("rms_px")
        rms_text = "" if rms is None else f", RMS {rms:.3f} px"
        print(f"{what}: {cam.size[0]}×{cam.size[1]}, fx {k[0, 0]:.2f}, fy {k[1, 1]:.2f}, "
              f"c ({k[0, 2]:.1f}, {k[1, 2]:.1f}), k1 {cam.dist[0]:+.4f}{rms_text}")  # fmt: skip
    pose = cal.realsense_from_dslr
    centre = pose.inverse().t
    print(f"realsense_from_dslr: {pose.angle_deg:.2f}° rotation, RealSense centre at "
          f"({', '.join(f'{v * 1000:.1f}' for v in centre)}) mm in DSLR coordinates, baseline "
          f"{np.linalg.norm(pose.t) * 1000:.1f} mm")  # fmt: skip
    print(f"{args.file}: valid (version {cal.doc['version']})")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    as_json = getattr(args, "json", False)
    try:
        return {"board": _board, "solve": _solve, "check": _check}[args.command](args)
    except KeyboardInterrupt:
        return cli_args.fail(PROG, args.command, "interrupted; nothing was written", as_json, code=130)
    except (InputError, OSError) as error:  # board, view, calibration errors are InputErrors; a bug keeps its traceback
        return cli_args.fail(PROG, args.command, error, as_json)


if __name__ == "__main__":
    raise SystemExit(main())
