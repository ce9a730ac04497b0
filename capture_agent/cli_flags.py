"""``capture-agent``'s flags: every command, its options and their help (:mod:`capture_agent.cli` runs them)."""

from __future__ import annotations

import argparse
from pathlib import Path

from defocus_common.cli import args as cli_args
from defocus_common.cli.args import add_session_arguments, host_port, numbers, positive, size
from defocus_common.cli.solve_flags import add_solve_arguments
from defocus_common.errors import InputError
from defocus_common.ids import TOKEN_MIN_CHARS

PROG = "capture-agent"


def _connection(parser: argparse.ArgumentParser, *, rig: bool = True) -> None:
    """The depth server flags; ``rig=False`` for commands whose own --rig also gives the [server] table."""
    group = parser.add_argument_group("depth server")
    group.add_argument("--server", type=host_port, help="depth server HOST:PORT (default: rig.toml's [server] target)")
    if rig:
        group.add_argument("--rig", type=Path, help="rig.toml: its [server] target and token_file, where not given")
    group.add_argument(
        "--token-file", type=Path,
        help=f"file holding this rig's bearer token, ≥ {TOKEN_MIN_CHARS} characters (default: $DEFOCUS_TOKEN)",
    )  # fmt: skip
    group.add_argument("--tls-ca", type=Path, help="PEM CA bundle: talk TLS and verify the server")
    group.add_argument("--tls-cert", type=Path, help="PEM client certificate chain, for mutual TLS")
    group.add_argument("--tls-key", type=Path, help="PEM client key, for mutual TLS")
    group.add_argument("--timeout-s", type=positive, default=60.0, help="deadline of each call, seconds")
    group.add_argument(
        "--keepalive-s", type=positive, default=10.0, help="give up on a server silent this long twice over, seconds"
    )


def _json_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the outcome (or the error) as JSON on stdout")


def _lens_flags(parser: argparse.ArgumentParser, *, defaults: bool) -> None:
    """Lens, sensor and bracket values, the same flags on simulate and import."""
    parser.add_argument("--focal-length-mm", type=positive, default=50.0 if defaults else None, help="focal length")
    parser.add_argument("--focus-m", type=positive, default=0.8 if defaults else None, help="focus distance, metres")
    parser.add_argument("--iso", type=positive, default=100.0 if defaults else None, help="ISO of every frame")
    parser.add_argument("--resolution", type=size, help="working resolution WIDTHxHEIGHT (default: half the sensor)")


def _depth_flags(parser: argparse.ArgumentParser, recording: bool = False) -> None:
    also = "; or a RealSense recording (.bag, .db3)" if recording else ""
    parser.add_argument("--depth", type=Path, help=f"depth map: .npy in metres, or 16-bit PNG with --depth-scale{also}")
    parser.add_argument("--depth-scale", type=positive, help="PNG depth units per metre (TUM 5000, RealSense 1000)")


def _max_megapixels(parser: argparse.ArgumentParser) -> None:
    from capture_agent.raw import DEFAULT_MAX_MEGAPIXELS

    parser.add_argument(
        "--max-megapixels", type=positive, default=DEFAULT_MAX_MEGAPIXELS,
        help="refuse images and depth maps larger than this, checked before decoding (default %(default)g: about "
        "20 bytes of memory per pixel)",
    )  # fmt: skip


def _focus_step_flag(parser: argparse.ArgumentParser, default: str) -> None:
    def parsed(text: str):
        from capture_agent.rig import parse_focus_step

        try:
            return parse_focus_step(text, "--focus-step")
        except InputError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    parser.add_argument(
        "--focus-step", type=parsed, metavar="near:N|far:N|off",
        default=argparse.SUPPRESS if default == "rig" else None,
        help="after the bracket, drive the focus one step (N 1–3, the body's step size) and take one more frame at the "
        "widest blurred aperture: it tells near from far (solve --side auto)" + (
            " (default: rig.toml's bracket.focus_step)" if default == "rig" else " (default: off)"),
    )  # fmt: skip


def _body_flags(parser: argparse.ArgumentParser) -> None:
    """The simulated body and each of its impairments on its own (capture_agent.sim.body.BodyModel)."""
    parser.add_argument(
        "--body", choices=("ideal", "dslr"), default="dslr",
        help="dslr (the default): real stops, exposure and aperture jitter, vignetting, motion and diffraction as a "
        "DSLR has them (the flags below change one each); ideal: frames that agree in everything but the aperture",
    )  # fmt: skip
    parser.add_argument("--stops", choices=("marked", "real"), help="expose at the marked stop or the real one "
                        "(f/22 is 2^4.5 = 22.63; EXIF carries the marked value, APEX the real one)")  # fmt: skip
    parser.add_argument("--exposure-jitter", type=float, help="relative σ of each shot's exposure time (dslr: 0.015)")
    parser.add_argument("--aperture-jitter", type=float, help="relative σ of each shot's aperture area (dslr: 0.03)")
    parser.add_argument("--vignetting", choices=("on", "off"), help="the natural and mechanical falloff (dslr: on)")
    parser.add_argument("--motion-px", type=float, help="σ of each frame's shift per axis, working px (dslr: 0.5)")
    parser.add_argument("--motion-deg", type=float, help="σ of each frame's roll, degrees (dslr: 0.03)")
    parser.add_argument("--diffraction", choices=("on", "off"), help="each frame's Airy pattern at its real stop, per "
                        "colour channel (dslr: on); the scene records whether its frames have it")  # fmt: skip
    parser.add_argument("--aperture-blades", type=int, help="a diaphragm of this many straight blades (5–32): the "
                        "defocus through a regular polygon of the disc's area (default 0: round)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = cli_args.parser(PROG, "Capture aperture brackets on the rig and get metric depth.")
    commands = cli_args.subcommands(parser)

    capture = commands.add_parser("capture", help="bracket one scene into the spool (DSLR + RealSense)")
    capture.add_argument("--rig", type=Path, required=True, help="rig.toml (capture-agent init-rig writes one)")
    capture.add_argument("--scene", required=True, help="scene name (the id adds the time)")
    capture.add_argument(
        "--simulate", action="store_true", help="use the simulated rig on the shipped RGB-D frame instead of hardware"
    )
    capture.add_argument("--upload", action="store_true", help="then upload pending scenes to the depth server")
    _focus_step_flag(capture, "rig")
    _connection(capture, rig=False)
    _json_flag(capture)

    imp = commands.add_parser(
        "import", help="a scene from RAW files shot elsewhere (grouped by f-number; the largest is the AIF)"
    )
    imp.add_argument("files", type=Path, nargs="+", metavar="FILE_OR_DIR", help="RAW files, or folders of them")
    where = imp.add_mutually_exclusive_group(required=True)
    where.add_argument("-o", "--out", type=Path, help="scene folder to create (must not exist)")
    where.add_argument("--spool", type=Path, help="spool folder: queue the scene in pending/ for upload")
    imp.add_argument("--name", help="scene name (default: the -o folder's name, or 'imported')")
    imp.add_argument("--rig", type=Path, help="rig.toml: lens, sensor and calibration where the flags leave them out")
    imp.add_argument(
        "--focus-step-frame", nargs=2, metavar=("near|far", "FILE"),
        help="a frame shot after the focus was driven near or far, at one of the blurred apertures: the solve then "
        "tells the sides of the focus apart (it comes last in --f-numbers and --exposures-s)",
    )  # fmt: skip
    imp.add_argument("--f-numbers", type=numbers, help="f-number of each file, in order, where its EXIF has none")
    imp.add_argument("--exposures-s", type=numbers, help="exposure time of each file, seconds, where EXIF has none")
    _lens_flags(imp, defaults=False)
    imp.add_argument("--pixel-pitch-um", type=positive, help="sensor pixel pitch, µm (default: EXIF, or the rig's)")
    kind = imp.add_mutually_exclusive_group()
    kind.add_argument("--srgb", action="store_true", help="the files are 8-bit sRGB JPEG/PNG/TIFF (approximate)")
    kind.add_argument(
        "--linear", action="store_true", help="the files are linear 16-bit or float PNG/TIFF (a RAW developer's)"
    )
    _max_megapixels(imp)
    imp.add_argument(
        "--override-exif",
        action="store_true",
        help="--focus-m, --f-numbers, --exposures-s and --iso win over the files' EXIF (recorded as such), for "
        "files whose EXIF is wrong; without it they fill gaps only",
    )
    _depth_flags(imp, recording=True)
    imp.add_argument(
        "--depth-intrinsics",
        type=numbers,
        metavar="FX,FY,CX,CY",
        help="pinhole of a depth map, px (a recording has its own)",
    )
    imp.add_argument(
        "--depth-in-dslr-view", action="store_true", help="the depth map is registered to the all-in-focus frame"
    )
    imp.add_argument("--calibration", type=Path, help="rig-calib's rig.json (depth in its own view needs it)")
    imp.add_argument("--upload", action="store_true", help="with --spool: then upload pending scenes")
    _connection(imp, rig=False)
    _json_flag(imp)

    simulate = commands.add_parser("simulate", help="simulate a capture of an RGB-D pair into a scene directory")
    simulate.add_argument("--color", type=Path, help="colour image (sRGB PNG/JPEG); default the shipped TUM frame")
    _depth_flags(simulate)
    _max_megapixels(simulate)
    simulate.add_argument("--fx", type=positive, help="focal length in pixels of the colour image")
    simulate.add_argument("--fy", type=positive, help="default: fx")
    simulate.add_argument("--cx", type=float, help="default: the image centre")
    simulate.add_argument("--cy", type=float, help="default: the image centre")
    _lens_flags(simulate, defaults=True)
    simulate.add_argument(
        "--f-numbers", type=numbers, default=(22.0, 8.0, 4.0),
        help="the bracket, distinct f-numbers of the simulated body's third stops (f/1.4–f/22), the largest the AIF",
    )  # fmt: skip
    simulate.add_argument("--base-exposure-s", type=positive, default=0.25, help="exposure at the largest f-number")
    _focus_step_flag(simulate, "off")
    simulate.add_argument(
        "--pixel-pitch-um", type=positive, help="pixel pitch at the working resolution, µm (default: focal length / fx)"
    )
    simulate.add_argument("--no-realsense", action="store_true", help="leave the simulated RealSense depth out")
    simulate.add_argument(
        "--realsense-at", type=numbers, default=(0.03, -0.07, 0.0),
        help="RealSense centre in DSLR coordinates X,Y,Z metres (x right, y down, z forward)",
    )  # fmt: skip
    simulate.add_argument(
        "--realsense-rotation-deg", type=numbers, default=(1.0, -1.5, 0.5), help="RealSense rotation vector, degrees"
    )
    simulate.add_argument(
        "--realsense-in-dslr-view", action="store_true", help="register the RealSense depth to the DSLR (no pose)"
    )
    simulate.add_argument("--seed", type=int, default=0, help="sensor noise seed (and the body's impairments')")
    _body_flags(simulate)
    simulate.add_argument("--name", default="simulated", help="scene name")
    simulate.add_argument("-o", "--out", type=Path, required=True, help="scene directory to create (must not exist)")
    _json_flag(simulate)

    upload = commands.add_parser("upload", help="upload a scene directory, or every pending scene of a spool")
    target = upload.add_mutually_exclusive_group(required=True)
    target.add_argument("scene", type=Path, nargs="?", help="scene directory")
    target.add_argument("--spool", type=Path, help="spool folder: upload pending/ scenes, move each to done/")
    upload.add_argument(
        "--watch", type=positive, metavar="SECONDS",
        help="with --spool: keep running beside capture, looking for pending scenes every SECONDS (stop: Ctrl-C)",
    )  # fmt: skip
    _connection(upload)
    _json_flag(upload)

    solve = commands.add_parser("solve", help="upload a scene, solve it on the server and fetch the result files")
    solve.add_argument("scene", type=Path, help="scene directory")
    solve.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    solve.add_argument(
        "--detach", action="store_true", help="submit, print the job id and exit (fetch later with 'jobs result')"
    )
    _connection(solve)
    add_solve_arguments(solve, marigold_path=False)
    _json_flag(solve)

    jobs = commands.add_parser("jobs", help="this rig's jobs on the server: list, watch, cancel, fetch results")
    actions = cli_args.subcommands(jobs, dest="action")
    listing = actions.add_parser("list", help="every job, oldest first")
    watch = actions.add_parser("watch", help="follow a job until it ends")
    cancel = actions.add_parser("cancel", help="cancel a queued or running job")
    result = actions.add_parser("result", help="fetch a finished job's files")
    for sub in (watch, cancel, result):
        sub.add_argument("job", help="job id (32 hex digits, as solve or jobs list print it)")
    result.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    for sub in (listing, watch, cancel, result):
        _connection(sub)
        _json_flag(sub)

    status = commands.add_parser("status", help="spool contents; camera and RealSense detected?")
    status.add_argument("--rig", type=Path, help="rig.toml (for its spool folder)")
    status.add_argument("--spool", type=Path, help="spool folder (default: the rig's)")
    _json_flag(status)

    check = commands.add_parser("check-camera", help="list the camera's settings and the values it offers")
    _json_flag(check)

    ui = commands.add_parser("ui", help="the field page: devices, capture, spool, uploads and jobs in a browser")
    ui.add_argument("--rig", type=Path, required=True, help="rig.toml (its spool, bracket, [server] and token)")
    ui.add_argument(
        "--listen", type=host_port, default="127.0.0.1:8470",
        help="HOST:PORT to serve on (default %(default)s, this machine only; 0.0.0.0:8470 for the rig's Wi-Fi)",
    )  # fmt: skip
    ui.add_argument("--simulate", action="store_true", help="the simulated rig on the shipped RGB-D frame")
    ui.add_argument("--tls-cert", type=Path, help="PEM certificate chain: serve the page over HTTPS (with --tls-key)")
    ui.add_argument("--tls-key", type=Path, help="PEM private key of --tls-cert")
    add_session_arguments(ui)

    init = commands.add_parser("init-rig", help="write an example rig.toml to edit (every key, commented)")
    init.add_argument("-o", "--out", type=Path, default=Path("rig.toml"), help="file to write (never overwritten)")

    demo = commands.add_parser("demo", help="the whole workflow on this machine: server, simulated rig, report")
    demo.add_argument("-o", "--out", type=Path, default=Path("demo-out"), help="runs go to OUT/DATE-TIME/")
    demo.add_argument("--resolution", type=size, help="working resolution WIDTHxHEIGHT (default: the frame's 640x480)")
    demo.add_argument("--iterations", type=int, default=200, help="solver iterations (prior marigold-lcm)")
    demo.add_argument("--marigold", type=Path, help="local Marigold-LCM checkpoint folder: the paper's prior")
    demo.add_argument("--device", default="cpu", help="the server's device: cpu, cuda:0 or auto")
    _json_flag(demo)
    return parser
