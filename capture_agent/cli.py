"""``capture-agent``: the rig's command line. Thin: parse, call one library function, print.

Every failure is one line on stderr and exit status 2 (with ``--json``, also a JSON object on stdout);
Ctrl-C is one line and exit status 130, and nothing captured is lost.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import shutil
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from defocus_common import cli_args
from defocus_common.cli_args import host_port, numbers, positive, size
from defocus_common.errors import InputError
from defocus_common.progress import Bars
from defocus_common.solve_options import add_solve_arguments, solve_request_from_args

PROG = "capture-agent"
TOKEN_MIN_CHARS = 16
"""The depth server refuses shorter tokens in its --token-file."""


class CommandError(Exception):
    """A command failed for a reason its message states in the user's words (a refused call, say)."""


class Interrupted(Exception):
    """Ctrl-C, after the command tidied up; the message says what became of the work."""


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
    simulate.add_argument("--seed", type=int, default=0, help="sensor noise seed")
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


# --- connection ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Server:
    """Where a command talks to, and with which token (for its messages too)."""

    target: str
    token_file: Path | None
    token: str | None


def _server(args: argparse.Namespace, rig=None) -> _Server:
    """The depth server from the flags, then rig.toml's [server] table (``rig``, or the command's --rig)."""
    target, token_file = args.server, args.token_file
    if rig is None and (target is None or token_file is None) and getattr(args, "rig", None) is not None:
        from capture_agent.rig import read_rig

        rig = read_rig(args.rig)
    if rig is not None:
        target, token_file = target or rig.server_target, token_file or rig.token_file
    if target is None:
        raise InputError("no depth server: pass --server HOST:PORT, or --rig with a [server] target")
    return _Server(host_port(target), token_file, _read_token(token_file))


def _read_token(token_file: Path | None) -> str | None:
    import os

    if token_file is None:
        return os.environ.get("DEFOCUS_TOKEN") or None
    try:
        token = token_file.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise FileNotFoundError(f"{token_file}: no such file (--token-file)") from None
    except UnicodeDecodeError:
        raise InputError(f"{token_file}: not a text file (--token-file holds the rig's token)") from None
    if len(token) < TOKEN_MIN_CHARS or any(c.isspace() for c in token):
        raise InputError(
            f"{token_file}: a token is one word of at least {TOKEN_MIN_CHARS} characters; this one has {len(token)}"
        )
    return token


def _check_resolvable(server: str) -> None:
    import socket

    if server.startswith("unix:"):
        return
    host, _, port = server.rpartition(":")
    try:
        socket.getaddrinfo(host.strip("[]"), int(port), type=socket.SOCK_STREAM)
    except socket.gaierror:
        raise InputError(f"--server {server}: cannot resolve host {host!r} (a typo, or no network?)") from None


@contextlib.contextmanager
def _connected(args: argparse.Namespace, bars: Bars | None = None, rig=None) -> Iterator[Any]:
    """A DepthClient for the command's server; a refused call leaves as a :class:`CommandError` in the
    user's words (which server, which token)."""
    cli_args.quiet_grpc_core()
    from capture_agent.client import DepthClient, DepthServiceError

    server = _server(args, rig)
    _check_resolvable(server.target)
    if (args.tls_cert is None) != (args.tls_key is None):
        raise InputError("--tls-cert and --tls-key go together")
    client_certificate = None
    if args.tls_cert is not None:
        client_certificate = (args.tls_key.read_bytes(), args.tls_cert.read_bytes())
    roots = args.tls_ca.read_bytes() if args.tls_ca else None
    say = bars.say if bars is not None else (lambda line: print(line, file=sys.stderr))

    def tell(code, attempt: int, delay_s: float) -> None:
        if attempt == 1:
            say(f"depth server at {server.target} not answering ({code.name}); retrying for a while …")

    client = DepthClient(
        server.target, token=server.token, root_certificates=roots, client_certificate=client_certificate,
        timeout_s=args.timeout_s, keepalive_s=args.keepalive_s, on_retry=tell,
    )  # fmt: skip
    try:
        with client:
            yield client
    except DepthServiceError as error:
        raise CommandError(_server_message(server, error)) from None


# --- paths ----------------------------------------------------------------------------------------


def _scene_dir(path: Path) -> Path:
    """A scene folder as the user named it, or a one-line error saying what they named instead."""
    if path.is_file():
        if path.name == "scene.json":
            raise InputError(f"{path}: pass the scene's folder, {path.parent}, not its scene.json")
        raise InputError(f"{path}: is a file; pass the scene folder (the one holding scene.json)")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder")
    if not (path / "scene.json").is_file():
        raise InputError(f"{path}: holds no scene.json; not a scene folder")
    return path


def _out_dir(path: Path) -> Path:
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: is a file; -o names an output folder")
    return path


# --- output ---------------------------------------------------------------------------------------


def _print_report(report, as_json: bool, verb: str = "captured") -> None:
    if as_json:
        doc = {"scene_id": report.scene_id, "scene_dir": str(report.scene_dir), "warnings": report.warnings,
               "timings": report.timings}  # fmt: skip
        print(json.dumps(doc, indent=2))
        return
    for warning in report.warnings:
        cli_args.warn(warning)
    print(f"{verb} scene {report.scene_id} in {report.timings.get('total_s', 0):.1f} s → {report.scene_dir}/")


def _print_json(doc: Any) -> None:
    print(json.dumps(doc, indent=2))


# --- commands -------------------------------------------------------------------------------------


def _capture(args: argparse.Namespace) -> int:
    from capture_agent.capture import CaptureSettings, capture_scene
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    rig = read_rig(args.rig)
    spool = Spool(rig.spool_dir)
    bars = Bars()
    if args.simulate:
        from capture_agent.sim.rig import simulated_rig
        from capture_agent.sim.scene import sample_frame_size, sample_sim_scene

        resolution = rig.bracket.working_resolution
        native = sample_frame_size()
        if resolution is not None and (resolution[0] > native[0] or resolution[1] > native[1]):
            bars.say(f"note: the simulated rig's frame is {native[0]}×{native[1]}; capturing at that instead of "
                     f"bracket.working_resolution {resolution[0]}×{resolution[1]}")  # fmt: skip
            resolution = None
        scene = sample_sim_scene(resolution)
        # The simulated sensor has twice the frame's pixels per axis: rig.toml's pitch is the sensor's, so the
        # frame's CoCs in pixels are those of the rig at half its sensor's resolution.
        camera, depth, settings = simulated_rig(
            scene, rig.focal_length_m, rig.focus_distance_m, rig.bracket, realsense=rig.realsense_enabled,
            realsense_frames=rig.realsense_frames, pixel_pitch_m=2.0 * rig.sensor_pixel_pitch_m,
        )  # fmt: skip
        if rig.calibration_file is not None:  # the rig's own file wins over the simulator's exact one
            settings = dataclasses.replace(settings, calibration=rig.calibration())
    else:
        from capture_agent.camera.gphoto import GPhotoCamera

        settings = CaptureSettings.from_rig(rig)
        camera = GPhotoCamera()
        depth = None
        if rig.realsense_enabled:
            from capture_agent.realsense import RealSenseCamera

            try:
                depth = RealSenseCamera(filters=rig.realsense_filters)
            except BaseException:
                camera.close()
                raise
    before = set(spool.state().partial)
    try:
        report = capture_scene(camera, depth, settings, spool, args.scene, progress=bars)
    except KeyboardInterrupt:
        raise Interrupted(_interrupted_capture(spool, before)) from None
    finally:
        bars.close()
        camera.close()
    _print_report(report, args.json)
    if args.upload:
        return _upload_spool(args, spool, rig)
    return 0


def _interrupted_capture(spool, before: set[Path]) -> str:
    """What Ctrl-C left of a capture: its frames kept in .partial/, or nothing (an empty folder is removed)."""
    kept = []
    for folder in set(spool.state().partial) - before:
        files = [p for p in folder.rglob("*") if p.is_file()]
        if files:
            kept.append(f"{folder} ({len(files)} files)")
        else:
            shutil.rmtree(folder, ignore_errors=True)
    if not kept:
        return "stopped before any frame was captured; nothing was kept"
    return f"stopped; what was captured is kept in {', '.join(kept)}"


def _import(args: argparse.Namespace) -> int:
    from capture_agent.depth_file import RECORDING_SUFFIXES, depth_capture_from_file, depth_capture_from_recording
    from capture_agent.frames import SceneSettings
    from capture_agent.importer import RADIOMETRY, ImportOptions, find_files, import_to_folder, import_to_spool
    from capture_agent.spool import Spool

    rig = None
    if args.rig is not None:
        from capture_agent.rig import read_rig

        rig = read_rig(args.rig)
    calibration = None
    if args.calibration is not None:
        from defocus_common.calibration import read_calibration

        calibration = read_calibration(args.calibration).doc
    elif rig is not None:
        calibration = rig.calibration()
    kind = "srgb" if args.srgb else "linear" if args.linear else "raw"
    files = find_files(args.files, kind)
    settings = SceneSettings(
        focal_length_m=_first(args.focal_length_mm and args.focal_length_mm / 1000, rig and rig.focal_length_m),
        focus_distance_m=_first(args.focus_m, rig and rig.focus_distance_m),
        sensor_pixel_pitch_m=_first(
            args.pixel_pitch_um and args.pixel_pitch_um * 1e-6, rig and rig.sensor_pixel_pitch_m
        ),
        working_resolution=args.resolution or (rig.bracket.working_resolution if rig else None),
        calibration=calibration,
        source="the command line",
        radiometry=RADIOMETRY[kind],
        over_exif=args.override_exif,
    )
    options = ImportOptions(
        settings, kind, args.f_numbers, args.exposures_s, args.iso, max_megapixels=args.max_megapixels
    )
    depth = None
    if args.depth is not None and args.depth.suffix.lower() in RECORDING_SUFFIXES:
        frames = rig.realsense_frames if rig is not None else 60
        depth = depth_capture_from_recording(args.depth, frames, rig.realsense_filters if rig is not None else ())
    elif args.depth is not None:
        if args.depth_intrinsics is None or len(args.depth_intrinsics) != 4:
            raise InputError("--depth needs --depth-intrinsics FX,FY,CX,CY (pixels of the depth map)")
        depth = depth_capture_from_file(
            args.depth, args.depth_scale, args.depth_intrinsics, in_dslr_view=args.depth_in_dslr_view,
            max_megapixels=args.max_megapixels,
        )  # fmt: skip
    if args.upload and args.spool is None:
        raise InputError("--upload goes with --spool (a scene folder made with -o uploads with 'upload SCENE')")
    bars = Bars()
    try:
        if args.out is not None:
            report = import_to_folder(args.out, files, options, args.name or args.out.name, depth=depth, progress=bars)
        else:
            spool = Spool(args.spool)
            report = import_to_spool(spool, files, options, args.name or "imported", depth=depth, progress=bars)
    except KeyboardInterrupt:
        raise Interrupted("stopped; nothing was written (the files you named are untouched)") from None
    finally:
        bars.close()
    _print_report(report, args.json, "imported")
    if args.upload:
        return _upload_spool(args, spool, rig)
    return 0


def _first(*values):
    return next((v for v in values if v), None)


def _simulate(args: argparse.Namespace) -> int:
    from capture_agent.capture import capture_into
    from capture_agent.rig import BracketConfig
    from capture_agent.sim.camera import check_bracket
    from capture_agent.sim.realsense import RealSensePose, default_pose
    from capture_agent.sim.rig import simulated_rig
    from capture_agent.sim.scene import load_rgbd, make_sim_scene, sample_sim_scene

    if args.out.exists():
        raise FileExistsError(f"{args.out}: already exists; -o names a new scene folder")
    if (args.color is None) != (args.depth is None):
        raise InputError("--color and --depth go together (leave both out for the shipped TUM frame)")
    notes = []
    if args.color is None:
        scene = sample_sim_scene(args.resolution)
    else:
        if args.fx is None:
            raise InputError("--fx (focal length of the colour image in pixels) is required with --color")
        rgb, depth_m = load_rgbd(args.color, args.depth, args.depth_scale, args.max_megapixels)
        scene = make_sim_scene(rgb, depth_m, args.fx, args.fy, args.cx, args.cy, args.resolution)
        h, w = rgb.shape[:2] if args.resolution is None else args.resolution[::-1]
        if scene.size != (w, h):
            notes.append(
                f"the image is {w}×{h}; cropped to {scene.size[0]}×{scene.size[1]} (the Bayer mosaic needs even "
                "sizes): ground truth from the uncropped depth no longer lines up on the last row/column"
            )
    check_bracket(args.f_numbers, "--f-numbers")
    bracket = BracketConfig(args.iso, args.f_numbers, max(args.f_numbers), args.base_exposure_s, None)
    if len(args.realsense_at) != 3 or len(args.realsense_rotation_deg) != 3:
        raise InputError("--realsense-at and --realsense-rotation-deg take three numbers each")
    base = default_pose(scene)
    pose = RealSensePose.mounted(args.realsense_at, args.realsense_rotation_deg, base.intrinsics)
    camera, depth, settings = simulated_rig(
        scene, args.focal_length_mm / 1000.0, args.focus_m, bracket, realsense=not args.no_realsense,
        realsense_pose=pose, realsense_in_dslr_view=args.realsense_in_dslr_view, seed=args.seed,
        pixel_pitch_m=None if args.pixel_pitch_um is None else args.pixel_pitch_um * 1e-6,
    )  # fmt: skip
    bars = Bars()
    try:
        report = capture_into(
            args.out, camera, depth, settings, args.name, args.out.name, progress=bars, warnings=notes
        )
    except BaseException:  # the folder is this command's own, new: a failed run leaves nothing in the way
        shutil.rmtree(args.out, ignore_errors=True)
        raise
    finally:
        bars.close()
    _print_report(report, args.json)
    return 0


def _upload(args: argparse.Namespace) -> int:
    from capture_agent.spool import Spool

    if args.spool is not None:
        return _upload_spool(args, Spool(args.spool, create=False))
    if args.watch is not None:
        raise InputError("--watch goes with --spool")
    scene = _scene_dir(args.scene)
    bars = Bars()
    with _connected(args, bars) as client:
        try:
            scene_id = client.upload(scene, lambda done, total: bars("upload", done, total))
        finally:
            bars.close()
    if args.json:
        _print_json({"scene_dir": str(scene), "scene_id": scene_id, "bytes_sent": client.bytes_sent})
    else:
        print(f"uploaded {scene} as scene {scene_id} ({client.bytes_sent} bytes sent)")
    return 0


def _upload_spool(args: argparse.Namespace, spool, rig=None) -> int:
    """Upload a spool's pending scenes; ``rig`` (capture/import --upload) gives the server where flags do not."""
    from capture_agent.spool import upload_pending

    if getattr(args, "watch", None) is not None:
        return _watch_spool(args, spool)
    bars = Bars()
    uploaded = []
    with _connected(args, bars, rig) as client:
        try:
            upload_pending(
                spool,
                lambda path: client.upload(path, lambda done, total: bars(f"upload {path.name}", done, total)),
                lambda path, sid: (uploaded.append({"scene": path.name, "scene_id": sid}),
                                   None if args.json else print(f"uploaded {path.name} as scene {sid}", flush=True)),
            )  # fmt: skip
        finally:
            bars.close()
    pending = len(spool.state().pending)
    if args.json:
        _print_json({"uploaded": uploaded, "pending": pending})
    else:
        print(f"{len(uploaded)} scene(s) uploaded; {pending} pending")
    return 0


def _watch_spool(args: argparse.Namespace, spool) -> int:
    import signal
    import threading

    from capture_agent.spool import watch_spool

    stop, stopped_by = threading.Event(), []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda number, _frame: (stopped_by.append(number), stop.set()))

    def failed(path, error) -> None:
        print(f"not yet uploaded {path.name}: {error}; trying again in {args.watch:g} s", file=sys.stderr)

    print(f"watching {spool.root}/pending every {args.watch:g} s (Ctrl-C stops)", file=sys.stderr)
    with _connected(args) as client:
        count = watch_spool(
            spool, client.upload, stop, interval_s=args.watch,
            on_done=lambda path, sid: print(f"uploaded {path.name} as scene {sid}", flush=True), on_error=failed,
        )  # fmt: skip
    print(f"stopped; {count} scene(s) uploaded, {len(spool.state().pending)} pending")
    # Ctrl-C ends as every command's does (130); SIGTERM (a service manager's stop) is an orderly end
    return 130 if signal.SIGINT in stopped_by else 0


def _follow(client, job_id: str, bars: Bars):
    """Watch a job to its end with progress (a bar per stage: the cost volume's hypotheses, the iterations);
    returns its final status. Ctrl-C propagates."""
    from defocus.v1 import depth_service_pb2 as pb
    from defocus_common.solve_options import COST_VOLUME_STAGE

    final = None
    running = ""  # the stage whose bar shows
    for event in client.watch(job_id):
        final = event.status
        if event.HasField("progress"):
            p = event.progress
            stage = COST_VOLUME_STAGE if p.stage == COST_VOLUME_STAGE else "solve"
            if running != stage:
                bars.start(stage)
                running = stage
            note = f"loss {p.loss:.3e}" if p.HasField("loss") else ""
            bars(stage, p.iteration, max(p.iterations, p.iteration), note)
        elif event.status.state == pb.JOB_STATE_QUEUED and event.status.queue_position:
            bars.describe("solve", f"queued #{event.status.queue_position}")
        elif event.status.state == pb.JOB_STATE_RUNNING and not running:
            bars.start("solve")
            bars.describe("solve", "running")
            running = "solve"
    return final


def _job_doc(status) -> dict[str, Any]:
    from defocus.v1 import depth_service_pb2 as pb

    return {"job_id": status.job_id, "scene_id": status.scene_id,
            "state": pb.JobState.Name(status.state).removeprefix("JOB_STATE_").lower(),
            "queue_position": status.queue_position, "attempts": status.attempts, "error": status.error,
            "iteration": status.iteration, "iterations": status.iterations, "created_at": status.created_at,
            "finished_at": status.finished_at, "cancel_requested": status.cancel_requested,
            "worker": status.worker, "stage": status.stage, "step": status.step, "steps": status.steps}  # fmt: skip


def _finished_or_raise(status, job_id: str) -> None:
    from capture_agent.client import DepthServiceError
    from defocus.v1 import depth_service_pb2 as pb

    if status is None or status.state != pb.JOB_STATE_FINISHED:
        import grpc

        state = _job_doc(status)["state"] if status is not None else "unknown"
        reason = f": {status.error}" if status is not None and status.error else ""
        raise DepthServiceError(grpc.StatusCode.ABORTED, f"job {job_id} ended {state}{reason}")


def _print_result(args: argparse.Namespace, job_id: str, metadata) -> None:
    if args.json:
        doc = {"job_id": job_id, "out": str(args.out), "iterations_run": metadata.iterations_run,
               "final_loss": metadata.final_loss,
               "alpha_m": metadata.alpha if metadata.HasField("alpha") else None,
               "beta_m": metadata.beta if metadata.HasField("beta") else None,
               "metrics": json.loads(metadata.metrics_json) if metadata.metrics_json else None,
               "notes": list(metadata.notes)}  # fmt: skip
        _print_json(doc)
        return
    scale = "" if not metadata.HasField("alpha") else f", alpha {metadata.alpha:.4f} m, beta {metadata.beta:.4f} m"
    steps = f"{metadata.iterations_run} iterations" if metadata.iterations_run else "the cost volume, no iterations"
    print(f"{steps}, final loss {metadata.final_loss:.3e}{scale}")
    for note in metadata.notes:
        cli_args.warn(note, "note")
    if metadata.metrics_json:
        from defocus_common.results import print_scores

        print_scores(json.loads(metadata.metrics_json))
    print(f"wrote {args.out}/")


def _solve(args: argparse.Namespace) -> int:
    from defocus_common.files import refuse_overwrite
    from defocus_common.results import EARLIER_RESULTS
    from defocus_common.scene import read_scene

    scene = _scene_dir(args.scene)
    out = _out_dir(args.out)
    refuse_overwrite(out, EARLIER_RESULTS)
    request = solve_request_from_args(args)
    request.frames_of(read_scene(scene, mmap=True, values=False).info)  # the scene has what the options ask for
    bars = Bars()
    job_id = None
    with _connected(args, bars) as client:
        try:
            scene_id = client.upload(scene, lambda done, total: bars("upload", done, total))
            job_id = client.submit(scene_id, request)
            if args.detach:
                bars.close()
                if args.json:
                    _print_json({"job_id": job_id, "scene_id": scene_id})
                else:
                    print(job_id)
                    print(f"submitted; follow it with 'capture-agent jobs watch {job_id}'", file=sys.stderr)
                return 0
            bars.say(f"job {job_id}")
            final = _follow(client, job_id, bars)
        except KeyboardInterrupt:
            bars.close()
            if job_id is None:
                raise Interrupted("stopped before the job was submitted; nothing runs on the server") from None
            try:
                client.cancel(job_id)
            except Exception as error:  # the server away: say so, the job id lets the user cancel later
                raise Interrupted(
                    f"stopped; could not cancel job {job_id} ({cli_args.describe(error)}): "
                    f"'capture-agent jobs cancel {job_id}'"
                ) from None
            raise Interrupted(f"stopped; job {job_id} cancelled on the server") from None
        finally:
            bars.close()
        _finished_or_raise(final, job_id)
        metadata = client.result(job_id, out)
    _print_result(args, job_id, metadata)
    return 0


def _jobs(args: argparse.Namespace) -> int:
    bars = Bars()
    with _connected(args, bars) as client:
        if args.action == "list":
            statuses = list(client.jobs())
            if args.json:
                _print_json([_job_doc(s) for s in statuses])
                return 0
            from datetime import datetime

            for s in statuses:
                doc = _job_doc(s)
                when = datetime.fromtimestamp(s.created_at).strftime("%Y-%m-%d %H:%M:%S") if s.created_at else "?"
                extra = f" #{s.queue_position}" if s.queue_position else ""
                extra += f" {s.stage} {s.step}/{s.steps}" if doc["state"] == "running" and s.stage else ""
                extra += f" — {s.error}" if s.error else ""
                ran = f"  on {s.worker}" if s.worker else ""
                print(f"{s.job_id}  {when}  {doc['state']:<9}{extra}  scene {s.scene_id}  attempts {s.attempts}{ran}")
            if not statuses:
                print("no jobs", file=sys.stderr)
            return 0
        if args.action == "cancel":
            status = client.cancel(args.job)
            if args.json:
                _print_json(_job_doc(status))
            else:
                print(f"job {args.job}: {_job_doc(status)['state']}")
            return 0
        if args.action == "watch":
            try:
                final = _follow(client, args.job, bars)
            except KeyboardInterrupt:
                raise Interrupted(f"stopped watching; job {args.job} goes on on the server") from None
            finally:
                bars.close()
            if args.json:
                _print_json(_job_doc(final))
            else:
                print(f"job {args.job}: {_job_doc(final)['state']}" + (f": {final.error}" if final.error else ""))
            return 0 if final.state == _job_state("FINISHED") else 2
        out = _out_dir(args.out)
        _finished_or_raise(client.status(args.job), args.job)
        metadata = client.result(args.job, out)
    _print_result(args, args.job, metadata)
    return 0


def _job_state(name: str) -> int:
    from defocus.v1 import depth_service_pb2 as pb

    return pb.JobState.Value(f"JOB_STATE_{name}")


def _status(args: argparse.Namespace) -> int:
    from capture_agent.devices import detect_devices
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    doc: dict[str, Any] = {}
    rig_spool = read_rig(args.rig).spool_dir if args.rig and not args.spool else None
    if rig_spool is not None and not rig_spool.exists():  # a rig that has not captured yet
        doc["spool"] = {"dir": str(rig_spool), "exists": False}
    elif args.spool or rig_spool:  # a --spool that is not there is a typo: refused, nothing created
        spool_dir = args.spool or rig_spool
        doc["spool"] = {"dir": str(spool_dir), "exists": True, **Spool(spool_dir, create=False).state().to_json()}
    doc.update(detect_devices())
    if args.json:
        _print_json(doc)
        return 0
    if "spool" in doc and not doc["spool"]["exists"]:
        print(f"spool {doc['spool']['dir']}: none yet (the first capture makes it)")
    elif "spool" in doc:
        s = doc["spool"]
        print(f"spool {s['dir']}: {len(s['pending'])} pending, {len(s['done'])} uploaded, "
              f"{len(s['partial'])} interrupted, {s['free_bytes'] / 2**30:.1f} GiB free")  # fmt: skip
        for name in s["partial"]:
            print(f"  interrupted capture kept in .partial/{name} (its RAW files are in raw/)")
        for name in s["pending"]:
            print(f"  pending {name}")
    print(f"camera: {doc['camera']}")
    print(f"realsense: {doc['realsense']}")
    return 0


def _check_camera(args: argparse.Namespace) -> int:
    from capture_agent.camera.gphoto import GPhotoCamera

    camera = GPhotoCamera()
    try:
        choices, settings = camera.choices(), camera.settings()
        doc = {"camera": camera.description, "settings": settings, "choices": {
            "f_numbers": choices.f_numbers, "exposures_s": choices.exposures_s, "isos": choices.isos,
            "formats": choices.formats}}  # fmt: skip
    finally:
        camera.close()
    if args.json:
        _print_json(doc)
        return 0
    print(doc["camera"])
    for name, value in settings.items():
        print(f"  {name} = {value}")
    for key, values in doc["choices"].items():
        print(f"{key}: {', '.join(f'{v:g}' if isinstance(v, float) else str(v) for v in values) or '(no control)'}")
    return 0


def _init_rig(args: argparse.Namespace) -> int:
    from capture_agent.rig import EXAMPLE_RIG_TOML
    from defocus_common.files import write_atomic

    if args.out.exists():
        raise FileExistsError(f"{args.out}: already exists; a rig file is never overwritten")
    write_atomic(args.out, EXAMPLE_RIG_TOML.encode())
    print(f"wrote {args.out}: edit the lens, sensor and bracket to your rig, then 'capture-agent capture --rig "
          f"{args.out} --scene NAME'")  # fmt: skip
    return 0


def _demo(args: argparse.Namespace) -> int:
    from capture_agent.demo import main_demo

    try:
        return main_demo(args)
    except KeyboardInterrupt:
        raise Interrupted("stopped; the demo's server was shut down") from None


COMMANDS = {"capture": _capture, "import": _import, "simulate": _simulate, "status": _status,
            "check-camera": _check_camera, "upload": _upload, "solve": _solve, "jobs": _jobs, "init-rig": _init_rig,
            "demo": _demo}  # fmt: skip


def _server_message(server: _Server, error) -> str:
    """A refused or failed call in the user's words."""
    from capture_agent.client import TlsMismatch

    if isinstance(error, TlsMismatch):
        return {
            "untrusted": f"TLS: the certificate of the depth server at {server.target} is not trusted by --tls-ca "
            f"(not signed by that CA, or for another host name): pass the CA that signed it ({error})",
            "server-plaintext": f"the depth server at {server.target} does not speak TLS: leave out --tls-ca, or "
            "start it with --tls-cert and --tls-key",
            "server-tls": f"the depth server at {server.target} speaks TLS: pass --tls-ca CA.pem (the CA that signed "
            "its certificate)",
            "client-certificate": f"the depth server at {server.target} asks for a client certificate (mutual TLS): "
            "pass --tls-cert and --tls-key",
        }[error.problem]
    code = error.code.name
    if code == "UNAVAILABLE":
        return (f"cannot reach the depth server at {server.target}: is 'depth-server serve' running there, and is "
                f"--server right? ({error})")  # fmt: skip
    if code == "UNAUTHENTICATED":
        if server.token is None:
            return (f"the depth server at {server.target} wants a token and none was sent: pass --token-file FILE "
                    "(or set DEFOCUS_TOKEN, or [server] token_file in rig.toml)")  # fmt: skip
        source = server.token_file or "$DEFOCUS_TOKEN"
        return f"the depth server at {server.target} refused the token from {source}: it is not in its --token-file"
    return str(error)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from capture_agent.camera.base import CameraError
    from capture_agent.client import DepthServiceError
    from capture_agent.local_server import LocalServerError
    from capture_agent.realsense import RealSenseError

    # The project's own errors (InputError covers scene, RAW, rig, calibration and option errors), files and
    # disks, devices and the service: one line each. Anything else is a bug and keeps its traceback.
    errors = (InputError, OSError, CameraError, RealSenseError, LocalServerError, DepthServiceError, CommandError)
    as_json = getattr(args, "json", False)
    command = args.command + (f" {args.action}" if args.command == "jobs" else "")
    try:
        return COMMANDS[args.command](args)
    except (KeyboardInterrupt, Interrupted) as stop:
        return cli_args.fail(PROG, command, str(stop) or "interrupted", as_json, code=130)
    except errors as error:
        return cli_args.fail(PROG, command, error, as_json)


if __name__ == "__main__":
    raise SystemExit(main())
