"""``capture-agent``: the rig's command line. Thin: parse, call one library function, print."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from defocus_common.scene import SceneError
from defocus_common.solve_options import add_solve_arguments, solve_request_from_args


def _connection(parser: argparse.ArgumentParser, required: bool = True) -> None:
    parser.add_argument("--server", required=required, help="depth server HOST:PORT")
    parser.add_argument("--token-file", type=Path, help="file holding this rig's bearer token (or $DEFOCUS_TOKEN)")
    parser.add_argument("--tls-ca", type=Path, help="PEM CA bundle: talk TLS and verify the server")
    parser.add_argument("--tls-cert", type=Path, help="PEM client certificate chain, for mutual TLS")
    parser.add_argument("--tls-key", type=Path, help="PEM client key, for mutual TLS")
    parser.add_argument("--timeout-s", type=float, default=60.0, help="deadline of each call (default 60)")
    parser.add_argument(
        "--keepalive-s", type=float, default=10.0, help="give up on a server silent this long twice over (default 10)"
    )


def _numbers(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    return values


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 640x480, got {text!r}") from None
    return w, h


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="capture-agent", description="Capture aperture brackets on the rig and get metric depth."
    )
    commands = parser.add_subparsers(dest="command", required=True)

    capture = commands.add_parser("capture", help="bracket one scene into the spool (DSLR + RealSense)")
    capture.add_argument("--rig", type=Path, required=True, help="rig.toml")
    capture.add_argument("--scene", required=True, help="scene name (the id adds the time)")
    capture.add_argument(
        "--simulate", action="store_true", help="use the simulated rig on the shipped RGB-D frame instead of hardware"
    )
    capture.add_argument("--upload", action="store_true", help="then upload pending scenes to [server] / --server")
    _connection(capture, required=False)
    capture.add_argument("--json", action="store_true", help="print the report as JSON")

    simulate = commands.add_parser("simulate", help="simulate a capture of an RGB-D pair into a scene directory")
    simulate.add_argument("--color", type=Path, help="colour image (sRGB PNG/JPEG); default the shipped TUM frame")
    simulate.add_argument("--depth", type=Path, help="depth: .npy in metres, or 16-bit PNG with --depth-scale")
    simulate.add_argument("--depth-scale", type=float, help="PNG depth units per metre (TUM: 5000)")
    simulate.add_argument("--fx", type=float, help="focal length in pixels of the colour image")
    simulate.add_argument("--fy", type=float)
    simulate.add_argument("--cx", type=float)
    simulate.add_argument("--cy", type=float)
    simulate.add_argument("--focal-length-mm", type=float, default=50.0)
    simulate.add_argument("--focus-m", type=float, default=0.8, help="focus distance, metres")
    simulate.add_argument("--f-numbers", type=_numbers, default=(22.0, 8.0), help="bracket, e.g. 22,8 (default)")
    simulate.add_argument("--iso", type=float, default=100.0)
    simulate.add_argument("--base-exposure-s", type=float, default=0.25, help="exposure at the largest f-number")
    simulate.add_argument("--resolution", type=_size, help="working resolution WIDTHxHEIGHT (default the image's)")
    simulate.add_argument(
        "--pixel-pitch-um", type=float, help="pixel pitch at the working resolution, µm (default focal length / fx)"
    )
    simulate.add_argument("--no-realsense", action="store_true", help="leave the simulated RealSense depth out")
    simulate.add_argument(
        "--realsense-at", type=_numbers, default=(0.03, -0.07, 0.0),
        help="RealSense centre in DSLR coordinates X,Y,Z metres (x right, y down, z forward; default 0.03,-0.07,0)",
    )  # fmt: skip
    simulate.add_argument(
        "--realsense-rotation-deg", type=_numbers, default=(1.0, -1.5, 0.5), help="RealSense rotation vector, degrees"
    )
    simulate.add_argument(
        "--realsense-in-dslr-view", action="store_true", help="register the RealSense depth to the DSLR (no pose)"
    )
    simulate.add_argument("--seed", type=int, default=0)
    simulate.add_argument("--name", default="simulated", help="scene name")
    simulate.add_argument("-o", "--out", type=Path, required=True, help="scene directory to create (must not exist)")
    simulate.add_argument("--json", action="store_true", help="print the report as JSON")

    upload = commands.add_parser("upload", help="upload a scene directory, or every pending scene of a spool")
    target = upload.add_mutually_exclusive_group(required=True)
    target.add_argument("scene", type=Path, nargs="?", help="scene directory")
    target.add_argument("--spool", type=Path, help="spool folder: upload pending/ scenes, move each to done/")
    upload.add_argument(
        "--watch", type=float, metavar="SECONDS",
        help="with --spool: keep running beside capture, looking for pending scenes every SECONDS (stop: Ctrl-C)",
    )  # fmt: skip
    _connection(upload)

    solve = commands.add_parser("solve", help="upload a scene, solve it on the server and fetch the result files")
    solve.add_argument("scene", type=Path, help="scene directory")
    solve.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    _connection(solve)
    add_solve_arguments(solve, marigold_path=False)

    status = commands.add_parser("status", help="spool contents; camera and RealSense detected?")
    status.add_argument("--rig", type=Path, help="rig.toml (for its spool folder)")
    status.add_argument("--spool", type=Path, help="spool folder (default: the rig's)")
    status.add_argument("--json", action="store_true")

    check = commands.add_parser("check-camera", help="list the camera's settings and the values it offers")
    check.add_argument("--json", action="store_true")

    demo = commands.add_parser("demo", help="the whole workflow on this machine: server, simulated rig, report")
    demo.add_argument("-o", "--out", type=Path, default=Path("demo-out"), help="runs go to OUT/DATE-TIME/")
    demo.add_argument("--resolution", type=_size, help="working resolution WIDTHxHEIGHT (default the frame's 640x480)")
    demo.add_argument("--iterations", type=int, default=200)
    demo.add_argument("--marigold", type=Path, help="local Marigold-LCM checkpoint folder: the paper's prior")
    demo.add_argument("--device", default="cpu", help="the server's device: cpu, cuda:0 or auto")
    return parser


def _client(args: argparse.Namespace):
    from capture_agent.client import DepthClient

    token = args.token_file.read_text().strip() if args.token_file else os.environ.get("DEFOCUS_TOKEN")
    client_certificate = None
    if (args.tls_cert is None) != (args.tls_key is None):
        raise ValueError("--tls-cert and --tls-key go together")
    if args.tls_cert is not None:
        client_certificate = (args.tls_key.read_bytes(), args.tls_cert.read_bytes())
    roots = args.tls_ca.read_bytes() if args.tls_ca else None

    def tell(code, attempt: int, delay_s: float) -> None:
        if attempt == 1:
            print(f"depth server at {args.server} not answering ({code.name}); retrying for a while …", file=sys.stderr)

    return DepthClient(
        args.server,
        token=token,
        root_certificates=roots,
        client_certificate=client_certificate,
        timeout_s=args.timeout_s,
        keepalive_s=args.keepalive_s,
        on_retry=tell,
    )


class _Bars:
    """One progress bar per stage, on a terminal only."""

    def __init__(self) -> None:
        from tqdm import tqdm

        self._tqdm, self._bars = tqdm, {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        bar = self._bars.get(stage)
        if bar is None:
            unit = {"unit": "B", "unit_scale": True} if stage.startswith("upload") else {}
            bar = self._bars[stage] = self._tqdm(
                total=total, desc=stage, disable=not sys.stderr.isatty(), leave=False, **unit
            )
        bar.update(done - bar.n)

    def close(self) -> None:
        for bar in self._bars.values():
            bar.close()


def _print_report(report, as_json: bool) -> None:
    if as_json:
        doc = {"scene_id": report.scene_id, "scene_dir": str(report.scene_dir), "warnings": report.warnings,
               "timings": report.timings}  # fmt: skip
        print(json.dumps(doc, indent=2))
        return
    for warning in report.warnings:
        print(f"warning: {warning}", file=sys.stderr)
    print(f"captured scene {report.scene_id} in {report.timings.get('total_s', 0):.1f} s → {report.scene_dir}/")


def _capture(args: argparse.Namespace) -> int:
    from capture_agent.capture import CaptureSettings, capture_scene
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    rig = read_rig(args.rig)
    spool = Spool(rig.spool_dir)
    if args.simulate:
        from capture_agent.sim.rig import simulated_rig
        from capture_agent.sim.scene import sample_frame_size, sample_sim_scene

        resolution = rig.bracket.working_resolution
        native = sample_frame_size()
        if resolution is not None and (resolution[0] > native[0] or resolution[1] > native[1]):
            print(f"note: the simulated rig's frame is {native[0]}×{native[1]}; capturing at that instead of "
                  f"bracket.working_resolution {resolution[0]}×{resolution[1]}", file=sys.stderr)  # fmt: skip
            resolution = None
        scene = sample_sim_scene(resolution)
        camera, depth, settings = simulated_rig(
            scene, rig.focal_length_m, rig.focus_distance_m, rig.bracket, realsense=rig.realsense_enabled,
            realsense_frames=rig.realsense_frames,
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
    bars = _Bars()
    try:
        report = capture_scene(camera, depth, settings, spool, args.scene, progress=bars)
    finally:
        bars.close()
        camera.close()
    _print_report(report, args.json)
    if args.upload:
        args.server = args.server or rig.server_target
        args.token_file = args.token_file or rig.token_file
        if args.server is None:
            raise ValueError("--upload needs --server HOST:PORT or [server] target in rig.toml")
        return _upload_spool(args, spool)
    return 0


def _upload_spool(args: argparse.Namespace, spool) -> int:
    from capture_agent.spool import upload_pending

    if getattr(args, "watch", None) is not None:
        return _watch_spool(args, spool)
    bars = _Bars()
    with _client(args) as client:
        try:
            sent = upload_pending(
                spool,
                lambda path: client.upload(path, lambda done, total: bars(f"upload {path.name}", done, total)),
                lambda path, sid: print(f"uploaded {path.name} as scene {sid}"),
            )
        finally:
            bars.close()
    print(f"{len(sent)} scene(s) uploaded; {len(spool.state().pending)} pending")
    return 0


def _watch_spool(args: argparse.Namespace, spool) -> int:
    import signal
    import threading

    from capture_agent.spool import watch_spool

    if args.watch <= 0:
        raise ValueError(f"--watch must be > 0 seconds, got {args.watch}")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def failed(path, error) -> None:
        print(f"not yet uploaded {path.name}: {error}; trying again in {args.watch:g} s", file=sys.stderr)

    print(f"watching {spool.root}/pending every {args.watch:g} s (Ctrl-C stops)", file=sys.stderr)
    with _client(args) as client:
        count = watch_spool(
            spool, client.upload, stop, interval_s=args.watch,
            on_done=lambda path, sid: print(f"uploaded {path.name} as scene {sid}", flush=True), on_error=failed,
        )  # fmt: skip
    print(f"stopped; {count} scene(s) uploaded, {len(spool.state().pending)} pending")
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from capture_agent.capture import capture_into
    from capture_agent.rig import BracketConfig
    from capture_agent.sim.realsense import RealSensePose, default_pose
    from capture_agent.sim.rig import simulated_rig
    from capture_agent.sim.scene import load_rgbd, make_sim_scene, sample_sim_scene

    if (args.color is None) != (args.depth is None):
        raise ValueError("--color and --depth go together (leave both out for the shipped TUM frame)")
    if args.color is None:
        scene = sample_sim_scene(args.resolution)
    else:
        if args.fx is None:
            raise ValueError("--fx (focal length of the colour image in pixels) is required with --color")
        rgb, depth_m = load_rgbd(args.color, args.depth, args.depth_scale)
        scene = make_sim_scene(rgb, depth_m, args.fx, args.fy, args.cx, args.cy, args.resolution)
    if len(args.f_numbers) < 2:
        raise ValueError("--f-numbers needs at least two apertures, e.g. 22,8")
    bracket = BracketConfig(args.iso, args.f_numbers, max(args.f_numbers), args.base_exposure_s, None)
    if len(args.realsense_at) != 3 or len(args.realsense_rotation_deg) != 3:
        raise ValueError("--realsense-at and --realsense-rotation-deg take three numbers each")
    base = default_pose(scene)
    pose = RealSensePose.mounted(args.realsense_at, args.realsense_rotation_deg, base.intrinsics)
    camera, depth, settings = simulated_rig(
        scene, args.focal_length_mm / 1000.0, args.focus_m, bracket, realsense=not args.no_realsense,
        realsense_pose=pose, realsense_in_dslr_view=args.realsense_in_dslr_view, seed=args.seed,
        pixel_pitch_m=None if args.pixel_pitch_um is None else args.pixel_pitch_um * 1e-6,
    )  # fmt: skip
    if args.out.exists():
        raise FileExistsError(f"{args.out} already exists; choose a new scene directory")
    bars = _Bars()
    try:
        report = capture_into(args.out, camera, depth, settings, args.name, args.out.name, progress=bars)
    finally:
        bars.close()
    _print_report(report, args.json)
    return 0


def _status(args: argparse.Namespace) -> int:
    from capture_agent.devices import detect_devices
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    doc: dict[str, Any] = {}
    spool_dir = args.spool or (read_rig(args.rig).spool_dir if args.rig else None)
    if spool_dir is not None:
        doc["spool"] = {"dir": str(spool_dir), **Spool(spool_dir).state().to_json()}
    doc.update(detect_devices())
    if args.json:
        print(json.dumps(doc, indent=2))
        return 0
    if "spool" in doc:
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
        print(json.dumps(doc, indent=2))
        return 0
    print(doc["camera"])
    for name, value in settings.items():
        print(f"  {name} = {value}")
    for key, values in doc["choices"].items():
        print(f"{key}: {', '.join(f'{v:g}' if isinstance(v, float) else str(v) for v in values) or '(no control)'}")
    return 0


def _remote(args: argparse.Namespace) -> int:
    if args.command == "upload" and args.spool is not None:
        from capture_agent.spool import Spool

        return _upload_spool(args, Spool(args.spool))
    with _client(args) as client:
        if args.command == "upload":
            bars = _Bars()
            try:
                scene_id = client.upload(args.scene, lambda done, total: bars("upload", done, total))
            finally:
                bars.close()
            print(f"uploaded {args.scene} as scene {scene_id} ({client.bytes_sent} bytes sent)")
            return 0
        request = solve_request_from_args(args)
        from tqdm import tqdm

        bar = tqdm(total=request.options.iterations, desc="solve", unit="it", disable=not sys.stderr.isatty())

        def progress(event) -> None:
            if event.HasField("progress"):
                bar.update(event.progress.iteration - bar.n)
                bar.set_postfix_str(f"loss={event.progress.loss:.3e}", refresh=False)
            elif event.status.queue_position:
                bar.set_description(f"queued #{event.status.queue_position}")

        metadata = client.solve(args.scene, args.out, request, progress)
        bar.close()
        scale = "" if not metadata.HasField("alpha") else f", alpha {metadata.alpha:.4f} m, beta {metadata.beta:.4f} m"
        steps = f"{metadata.iterations_run} iterations" if metadata.iterations_run else "the cost volume, no iterations"
        print(f"{steps}, final loss {metadata.final_loss:.3e}{scale}")
        print(f"wrote {args.out}/")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from capture_agent.demo import main_demo

    return main_demo(args)


COMMANDS = {"capture": _capture, "simulate": _simulate, "status": _status, "check-camera": _check_camera,
            "upload": _remote, "solve": _remote, "demo": _demo}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from capture_agent.camera.base import CameraError
    from capture_agent.exif import RawFileError
    from capture_agent.realsense import RealSenseError
    from capture_agent.rig import RigFileError

    errors: tuple[type[BaseException], ...] = (
        CameraError, RealSenseError, RigFileError, RawFileError, SceneError, ValueError, FileExistsError, OSError,
        RuntimeError, TimeoutError,
    )  # fmt: skip
    if args.command in ("upload", "solve", "demo") or getattr(args, "upload", False):
        from capture_agent.client import DepthServiceError

        errors = (DepthServiceError, *errors)
    try:
        return COMMANDS[args.command](args)
    except errors as error:
        message = str(error)
        if getattr(error, "code", None) is not None and error.code.name == "UNAVAILABLE":
            server = getattr(args, "server", None) or "the server"
            message = (
                f"cannot reach the depth server at {server}: is 'depth-server serve' running there, and is "
                f"--server right? ({error})"
            )
        print(f"capture-agent {args.command}: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
