"""``capture-agent``: the rig's command line. Thin: parse, call one library function, print.

Every failure is one line on stderr and exit status 2 (with ``--json``, also a JSON object on stdout);
Ctrl-C is one line and exit status 130, and nothing captured is lost.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from capture_agent.cli_flags import PROG, build_parser
from defocus_common.cli import args as cli_args
from defocus_common.cli.progress import Bars
from defocus_common.cli.solve_flags import solve_request_from_args
from defocus_common.errors import InputError
from defocus_common.files import output_folder, private_files

__all__ = ["build_parser", "main"]


class Interrupted(Exception):
    """Ctrl-C, after the command tidied up; the message says what became of the work."""


# --- connection ---------------------------------------------------------------------------------


def _connected(args: argparse.Namespace, bars: Bars | None = None, rig=None):
    """A DepthClient for the command's server flags (``rig``: a rig.toml already read gives the rest)."""
    from capture_agent.connection import ConnectionOptions, connect

    options = ConnectionOptions(
        server=args.server, token_file=args.token_file, rig_file=getattr(args, "rig", None), tls_ca=args.tls_ca,
        tls_cert=args.tls_cert, tls_key=args.tls_key, timeout_s=args.timeout_s, keepalive_s=args.keepalive_s,
    )  # fmt: skip
    return connect(options, bars.say if bars is not None else _say, rig)


def _say(line: str) -> None:
    print(line, file=sys.stderr)


# --- output ---------------------------------------------------------------------------------------


def _emit(args: argparse.Namespace, doc: Any, text: str | None = None) -> None:
    """The outcome: ``doc`` as JSON on stdout with --json, else ``text`` (nothing when None)."""
    if args.json:
        print(json.dumps(doc, indent=2))
    elif text is not None:
        print(text)


def _print_report(args: argparse.Namespace, report, verb: str = "captured") -> None:
    for warning in [] if args.json else report.warnings:
        cli_args.warn(warning)
    doc = {"scene_id": report.scene_id, "scene_dir": str(report.scene_dir), "warnings": report.warnings,
           "timings": report.timings, "frames": report.frames}  # fmt: skip
    lines = [f"{verb} scene {report.scene_id} in {doc['timings'].get('total_s', 0):.1f} s → {report.scene_dir}/"]
    for frame in report.frames:
        if "focus_step" in frame:
            hint = frame["exif_focus_distance_m"]
            lines.append(
                f"focus-stepped frame (focus driven {frame['focus_step']}, f/{frame['f_number']:g}): "
                f"{frame['raw_file']} ← {cli_args.terminal_safe(frame['source_file'])}"
                + (f"; its EXIF records focus at {hint:.3g} m (a hint; the solve fits the step)" if hint else "")
            )
    _emit(args, doc, "\n".join(lines))


def _print_result(args: argparse.Namespace, job_id: str, summary) -> None:
    from defocus_common.results import print_summary

    if args.json:
        return _emit(args, {"job_id": job_id, "out": str(args.out), **summary.to_json()})
    print(summary.steps_words())
    print_summary(summary)
    print(f"wrote {args.out}/")


def _print_job(args: argparse.Namespace, status) -> None:
    _emit(
        args,
        status.to_json(),
        f"job {status.job_id}: {status.state.label}" + (f": {status.error}" * bool(status.error)),
    )


# --- commands -------------------------------------------------------------------------------------


def _capture(args: argparse.Namespace) -> int:
    from capture_agent.capture import capture_scene, left_by_interrupt
    from capture_agent.devices import open_devices
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    rig = read_rig(args.rig)
    if hasattr(args, "focus_step"):  # the flag wins over rig.toml
        rig = dataclasses.replace(rig, bracket=dataclasses.replace(rig.bracket, focus_step=args.focus_step))
    spool = Spool(rig.spool_dir)
    bars = Bars()
    camera, depth, settings = open_devices(rig, simulate=args.simulate, say=bars.say)
    before = set(spool.state().partial)
    try:
        report = capture_scene(camera, depth, settings, spool, args.scene, progress=bars)
    except KeyboardInterrupt:
        raise Interrupted(left_by_interrupt(spool, before)) from None
    finally:
        bars.close()
        camera.close()
    _print_report(args, report)
    return _upload_spool(args, spool, rig) if args.upload else 0


def _import(args: argparse.Namespace) -> int:
    from capture_agent.depth_file import depth_for_import
    from capture_agent.importer import find_files, import_options, import_to_folder, import_to_spool
    from capture_agent.rig import read_rig
    from capture_agent.spool import Spool

    if args.upload and args.spool is None:
        raise InputError("--upload goes with --spool (a scene folder made with -o uploads with 'upload SCENE')")
    rig = read_rig(args.rig) if args.rig is not None else None
    kind = "srgb" if args.srgb else "linear" if args.linear else "raw"
    step = None if args.focus_step_frame is None else (args.focus_step_frame[0], Path(args.focus_step_frame[1]))
    files = find_files(args.files, kind, step[1] if step else None)
    options = import_options(
        kind, rig=rig, calibration_file=args.calibration, focal_length_m=_si(args.focal_length_mm, 1e-3),
        focus_distance_m=args.focus_m, sensor_pixel_pitch_m=_si(args.pixel_pitch_um, 1e-6),
        working_resolution=args.resolution, f_numbers=args.f_numbers, exposures_s=args.exposures_s, iso=args.iso,
        over_exif=args.override_exif, max_megapixels=args.max_megapixels, focus_step=step,
    )  # fmt: skip
    depth = None
    if args.depth is not None:
        depth = depth_for_import(
            args.depth, depth_scale=args.depth_scale, intrinsics=args.depth_intrinsics,
            in_dslr_view=args.depth_in_dslr_view, max_megapixels=args.max_megapixels,
            **({"frames": rig.realsense_frames, "filters": rig.realsense_filters} if rig is not None else {}),
        )  # fmt: skip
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
    _print_report(args, report, "imported")
    return _upload_spool(args, spool, rig) if args.upload else 0


def _si(value: float | None, unit: float) -> float | None:
    return None if value is None else value * unit


def _simulate(args: argparse.Namespace) -> int:
    from capture_agent.capture import capture_into, new_scene_folder
    from capture_agent.sim.body import BODY_TRUTH_FILE
    from capture_agent.sim.rig import SimulateRequest, simulated_rig_for_request
    from defocus_common.files import write_atomic

    bars = Bars()
    with new_scene_folder(args.out) as folder:  # refused before any set-up; removed again if anything fails
        camera, depth, settings, notes = simulated_rig_for_request(SimulateRequest(
            focal_length_m=args.focal_length_mm / 1000.0, focus_m=args.focus_m, f_numbers=args.f_numbers,
            color=args.color, depth=args.depth, depth_scale=args.depth_scale, max_megapixels=args.max_megapixels,
            fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy, resolution=args.resolution, iso=args.iso,
            base_exposure_s=args.base_exposure_s, pixel_pitch_m=_si(args.pixel_pitch_um, 1e-6),
            realsense=not args.no_realsense, realsense_at=args.realsense_at,
            realsense_rotation_deg=args.realsense_rotation_deg, realsense_in_dslr_view=args.realsense_in_dslr_view,
            seed=args.seed, body=_body(args), focus_step=args.focus_step,
        ))  # fmt: skip
        try:
            report = capture_into(folder, camera, depth, settings, args.name, folder.name, progress=bars,
                                  warnings=notes)  # fmt: skip
        finally:
            bars.close()
        if not camera.body.is_ideal:  # what a real body hides: kept beside the scene, for benchmarks to score against
            doc = {"body": camera.body.to_json(), "shots": [truth.to_json() for truth in camera.truths]}
            write_atomic(report.scene_dir / BODY_TRUTH_FILE, (json.dumps(doc, indent=2) + "\n").encode())
    _print_report(args, report)
    return 0


def _body(args: argparse.Namespace):
    """The simulated body ``--body`` names, with each impairment flag given changing its one setting."""
    from capture_agent.sim.body import BodyModel

    body = BodyModel.dslr() if args.body == "dslr" else BodyModel.ideal()
    changes = {
        "real_stops": None if args.stops is None else args.stops == "real",
        "exposure_jitter": args.exposure_jitter, "aperture_jitter": args.aperture_jitter,
        "vignetting": None if args.vignetting is None else args.vignetting == "on",
        "motion_px": args.motion_px, "motion_deg": args.motion_deg,
        "diffraction": None if args.diffraction is None else args.diffraction == "on",
        "aperture_blades": args.aperture_blades,
    }  # fmt: skip
    return dataclasses.replace(body, **{k: v for k, v in changes.items() if v is not None})


def _upload(args: argparse.Namespace) -> int:
    from capture_agent.spool import Spool
    from defocus_common.scene import scene_folder

    if args.spool is not None:
        return _upload_spool(args, Spool(args.spool, create=False))
    if args.watch is not None:
        raise InputError("--watch goes with --spool")
    scene = scene_folder(args.scene)
    bars = Bars()
    with _connected(args, bars) as client:
        try:
            scene_id = client.upload(scene, lambda done, total: bars("upload", done, total))
        finally:
            bars.close()
    _emit(args, {"scene_dir": str(scene), "scene_id": scene_id, "bytes_sent": client.bytes_sent},
          f"uploaded {scene} as scene {scene_id} ({client.bytes_sent} bytes sent)")  # fmt: skip
    return 0


def _upload_spool(args: argparse.Namespace, spool, rig=None) -> int:
    """Upload a spool's pending scenes; ``rig`` (capture/import --upload) gives the server where flags do not."""
    from capture_agent.spool import upload_pending

    if getattr(args, "watch", None) is not None:
        return _watch_spool(args, spool)
    bars = Bars()
    uploaded = []

    def done(path: Path, scene_id: str) -> None:
        uploaded.append({"scene": path.name, "scene_id": scene_id})
        if not args.json:
            print(f"uploaded {path.name} as scene {scene_id}", flush=True)

    skipped = []

    def skip(path: Path, reason: str) -> None:
        skipped.append({"scene": path.name, "reason": reason})
        if not args.json:
            cli_args.warn(f"pending/{path.name} skipped, not a readable scene ({reason}); the others go on")

    with _connected(args, bars, rig) as client:
        try:
            upload_pending(
                spool, lambda path: client.upload(path, functools.partial(bars, f"upload {path.name}")), done, skip
            )
        finally:
            bars.close()
    pending = len(spool.state().pending)
    _emit(args, {"uploaded": uploaded, "skipped": skipped, "pending": pending},
          f"{len(uploaded)} scene(s) uploaded; {pending} pending")  # fmt: skip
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


def _solve(args: argparse.Namespace) -> int:
    from capture_agent.job_status import JobNotFinished, JobState, follow
    from defocus_common.files import refuse_overwrite
    from defocus_common.results import EARLIER_RESULTS
    from defocus_common.scene import read_scene, scene_folder

    scene, out = scene_folder(args.scene), output_folder(args.out)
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
                _emit(args, {"job_id": job_id, "scene_id": scene_id}, job_id)
                if not args.json:
                    print(f"submitted; follow it with 'capture-agent jobs watch {job_id}'", file=sys.stderr)
                return 0
            bars.say(f"job {job_id}")
            final = follow(client.watch(job_id), bars)
        except KeyboardInterrupt:
            bars.close()
            raise Interrupted(_cancel_after_interrupt(client, job_id)) from None
        finally:
            bars.close()
        if final is None or final.state != JobState.FINISHED:
            raise JobNotFinished(job_id, final)
        summary = client.result(job_id, out)
    _print_result(args, job_id, summary)
    return 0


def _cancel_after_interrupt(client, job_id: str | None) -> str:
    """Ctrl-C during solve: cancel its job on the server, and say what became of it."""
    if job_id is None:
        return "stopped before the job was submitted; nothing runs on the server"
    try:
        client.cancel(job_id)
    except Exception as error:  # the server away: say so, the job id lets the user cancel later
        why = cli_args.describe(error)
        return f"stopped; could not cancel job {job_id} ({why}): 'capture-agent jobs cancel {job_id}'"
    return f"stopped; job {job_id} cancelled on the server"


def _jobs(args: argparse.Namespace) -> int:
    from capture_agent.job_status import JobNotFinished, JobState, follow

    bars = Bars()
    with _connected(args, bars) as client:
        if args.action == "list":
            statuses = list(client.jobs())
            _emit(args, [status.to_json() for status in statuses], "\n".join(s.line() for s in statuses) or None)
            if not statuses and not args.json:
                print("no jobs", file=sys.stderr)
            return 0
        if args.action == "cancel":
            _print_job(args, client.cancel(args.job))
            return 0
        if args.action == "watch":
            try:
                final = follow(client.watch(args.job), bars)
            except KeyboardInterrupt:
                raise Interrupted(f"stopped watching; job {args.job} goes on on the server") from None
            finally:
                bars.close()
            _print_job(args, final)
            return 0 if final.state == JobState.FINISHED else 2
        out = output_folder(args.out)
        status = client.status(args.job)
        if status.state != JobState.FINISHED:
            raise JobNotFinished(args.job, status)
        summary = client.result(args.job, out)
    _print_result(args, args.job, summary)
    return 0


def _status(args: argparse.Namespace) -> int:
    from capture_agent.devices import rig_status, status_lines

    doc = rig_status(args.rig, args.spool)
    _emit(args, doc, "\n".join(status_lines(doc)))
    return 0


def _check_camera(args: argparse.Namespace) -> int:
    from capture_agent.devices import camera_lines, camera_report

    doc = camera_report()
    _emit(args, doc, "\n".join(camera_lines(doc)))
    return 0


def _init_rig(args: argparse.Namespace) -> int:
    from capture_agent.rig import write_example_rig

    write_example_rig(args.out)
    print(f"wrote {args.out}: edit the lens, sensor and bracket to your rig, then 'capture-agent capture --rig "
          f"{args.out} --scene NAME'")  # fmt: skip
    return 0


def _ui(args: argparse.Namespace) -> int:
    from capture_agent.web.app import serve_page
    from defocus_common.web_session import session_policy

    policy = session_policy(args.session_idle_h, args.session_max_h)
    serve_page(args.rig, args.listen, simulate=args.simulate, policy=policy, tls_cert=args.tls_cert,
               tls_key=args.tls_key, warn=cli_args.warn)  # fmt: skip
    return 0


def _demo(args: argparse.Namespace) -> int:
    from capture_agent.demo import main_demo

    try:
        return main_demo(args)
    except KeyboardInterrupt:
        raise Interrupted("stopped; the demo's server was shut down") from None


COMMANDS = {"capture": _capture, "import": _import, "simulate": _simulate, "status": _status,
            "check-camera": _check_camera, "upload": _upload, "solve": _solve, "jobs": _jobs, "init-rig": _init_rig,
            "demo": _demo, "ui": _ui}  # fmt: skip


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    private_files()  # the spool, its results and logs: the rig user's alone
    from capture_agent.camera.base import CameraError
    from capture_agent.client import DepthServiceError
    from capture_agent.connection import ServerRefused
    from capture_agent.job_status import JobNotFinished
    from capture_agent.local_server import LocalServerError
    from capture_agent.realsense import RealSenseError

    # The project's own errors (InputError covers scene, RAW, rig, calibration and option errors), files and
    # disks, devices and the service: one line each. Anything else is a bug and keeps its traceback.
    errors = (InputError, OSError, CameraError, RealSenseError, LocalServerError, DepthServiceError, ServerRefused,
              JobNotFinished)  # fmt: skip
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
