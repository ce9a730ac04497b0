"""``depth-server``: the depth server's command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from defocus_common.lens import PAPER_LENS, ThinLens


def _odd_window(text: str) -> int:
    value = int(text)
    if value < 1 or value % 2 == 0:
        raise argparse.ArgumentTypeError(f"must be an odd integer ≥ 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="depth-server", description="Metric depth from two apertures.")
    commands = parser.add_subparsers(dest="command", required=True)

    render = commands.add_parser(
        "render-sample",
        help="blur the shipped RGB-D sample with the thin-lens defocus model",
        description="Blur the shipped TUM RGB-D frame as the paper's lens (50 mm, s = 32 µm) would, "
        "at each f-number, and write viewable PNGs plus render.json.",
    )
    render.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    render.add_argument(
        "--f-number", type=float, nargs="+", default=[4.0, 8.0, 16.0], help="apertures (default 4 8 16)"
    )
    render.add_argument("--focus-distance-m", type=float, default=PAPER_LENS.focus_distance_m, help="focus distance F")
    render.add_argument("--focal-length-m", type=float, default=PAPER_LENS.focal_length_m, help="focal length f")
    render.add_argument("--pixel-pitch-m", type=float, default=PAPER_LENS.pixel_pitch_m, help="pixel pitch s")
    render.add_argument("--psf", choices=["disc", "gaussian"], default="disc")
    render.add_argument("--max-window", type=_odd_window, default=63, help="largest gather window, odd (default 63)")
    render.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "render-sample":
        from depth_server.optics.sample_render import render_sample

        try:
            lens = ThinLens(args.focal_length_m, args.focus_distance_m, args.f_number[0], args.pixel_pitch_m)
            summary = render_sample(
                args.out, lens, args.f_number, psf=args.psf, max_window=args.max_window, device=args.device
            )
        except (ValueError, TypeError, FileExistsError) as error:
            print(f"depth-server: {error}", file=sys.stderr)
            return 2
        lo, hi = summary["depth_range_m"]
        print(f"sample depth {lo:.2f}–{hi:.2f} m, focus {args.focus_distance_m} m, {args.psf} PSF")
        for item in summary["renders"]:
            print(
                f"  f/{item['f_number']:g}: CoC {item['coc_px'][0]:.1f}–{item['coc_px'][1]:.1f} px, "
                f"{item['seconds']:.2f} s"
            )
        print(f"wrote {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
