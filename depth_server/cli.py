"""``depth-server``: the depth server's command line."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from defocus_common.cli import args as cli_args
from defocus_common.cli.args import add_session_arguments, host_port, numbers, positive
from defocus_common.cli.progress import Bars
from defocus_common.cli.solve_flags import add_solve_arguments, solve_request_from_args
from defocus_common.errors import InputError
from defocus_common.lens import PAPER_LENS, ThinLens
from depth_server.service.scenes import Limits

PROG = "depth-server"


def build_parser() -> argparse.ArgumentParser:
    parser = cli_args.parser(PROG, "Metric depth from two apertures.")
    commands = cli_args.subcommands(parser)

    render = commands.add_parser(
        "render-sample",
        help="blur the shipped RGB-D sample with the thin-lens defocus model",
        description="Blur the shipped TUM RGB-D frame as the paper's lens (50 mm, s = 32 µm) would, "
        "at each f-number, and write viewable PNGs plus render.json.",
    )
    render.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    render.add_argument("--f-numbers", type=numbers, default=(4.0, 8.0, 16.0), help="apertures")
    render.add_argument("--focus-m", type=positive, default=PAPER_LENS.focus_distance_m, help="focus distance F, m")
    render.add_argument(
        "--focal-length-mm", type=positive, default=PAPER_LENS.focal_length_m * 1e3, help="focal length f"
    )
    render.add_argument(
        "--pixel-pitch-um", type=positive, default=PAPER_LENS.pixel_pitch_m * 1e6, help="pixel pitch s, µm"
    )
    render.add_argument("--psf", choices=["disc", "gaussian"], default="disc", help="point spread function")
    render.add_argument("--max-window", type=int, default=63, help="largest gather window, odd, pixels")
    render.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda:0")
    render.add_argument("--json", action="store_true", help="print render.json's summary (or the error) on stdout")

    solve = commands.add_parser(
        "solve",
        help="metric depth for a scene directory (offline, on this machine)",
        description="Optimise metric depth for a scene directory through the defocus model and write depth.npy, "
        "depth_mm.png, depth.png, confidence.npy, solve.json and, when the scene carries RealSense depth in the "
        "AIF view (or in its own view with a rig calibration), metrics.json.",
    )
    solve.add_argument("scene", type=Path, help="scene directory (scene.json + .npy arrays)")
    solve.add_argument("-o", "--out", type=Path, required=True, help="output folder (must not hold earlier results)")
    add_solve_arguments(solve)
    solve.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    solve.add_argument("--json", action="store_true", help="print the outcome (or the error) as JSON on stdout")

    limits = Limits()
    serve = commands.add_parser(
        "serve",
        help="run the gRPC depth service",
        description="Serve DepthService: resumable scene uploads, a durable job queue with one worker per device, "
        "results. State lives in --data-dir and survives restarts.",
    )
    serve.add_argument("--listen", default="127.0.0.1:50051", help="HOST:PORT (port 0 = any free port)")
    serve.add_argument("--data-dir", type=Path, default=Path("depth-server-data"), help="scenes, jobs and results")
    serve.add_argument(
        "--device",
        default="cpu",
        help="comma-separated devices, one worker each: cpu or cuda:0,cuda:1; auto: the first GPU, else cpu",
    )
    serve.add_argument(
        "--executor",
        default="local",
        choices=["local", "ray"],
        help="local: a worker thread per --device; ray: jobs on Ray actors, one device each (see README, Cluster)",
    )
    serve.add_argument(
        "--ray-address",
        metavar="HOST:PORT",
        help="an existing Ray cluster's head (its GCS port, 6379 by default); without it the server starts a Ray "
        "instance of its own on this machine",
    )
    serve.add_argument(
        "--ray-workers",
        type=int,
        default=1,
        help="Ray actors, each owning one device (a GPU where the cluster has them)",
    )
    serve.add_argument("--max-queue", type=int, default=64, help="queued jobs before RESOURCE_EXHAUSTED")
    serve.add_argument(
        "--max-rig-queue",
        type=int,
        help="queued and running jobs of one rig, its share of the queue (at most --max-queue; by default a quarter of "
        "it, 16 of 64, where --token-file names two rigs or more)",
    )
    serve.add_argument("--marigold", metavar="PATH_OR_ID", help="Marigold-LCM weights for jobs with prior marigold-lcm")
    serve.add_argument("--token-file", type=Path, help="'RIG TOKEN' lines; without it every caller is rig 'default'")
    serve.add_argument(
        "--web", type=host_port, metavar="HOST:PORT",
        help="also serve the results page there (off by default; needs --token-file: a browser logs in with a "
        "rig's token and sees that rig's scenes, jobs and results)",
    )  # fmt: skip
    add_session_arguments(serve)
    serve.add_argument("--tls-cert", type=Path, help="PEM certificate chain (gRPC and the --web page)")
    serve.add_argument("--tls-key", type=Path, help="PEM private key")
    serve.add_argument("--client-ca", type=Path, help="PEM CA bundle: require client certificates (mutual TLS)")
    serve.add_argument(
        "--max-scene-bytes",
        type=int,
        default=limits.max_scene_bytes,
        help="disk bytes of one scene while it uploads: decoded arrays plus their encoded copies",
    )
    serve.add_argument("--max-array-bytes", type=int, default=limits.max_array_bytes, help="decoded bytes per array")
    serve.add_argument("--max-image-side", type=int, default=limits.max_image_side, help="pixels per image side")
    serve.add_argument("--max-arrays", type=int, default=limits.max_arrays, help="arrays (frames + depth) per scene")
    serve.add_argument(
        "--max-rig-bytes", type=int, default=limits.max_rig_bytes,
        help="disk bytes of one rig's scenes and results (its quota)",
    )  # fmt: skip
    serve.add_argument(
        "--min-free-bytes", type=int, default=limits.min_free_bytes, help="free bytes always left on the data disk"
    )
    serve.add_argument(
        "--max-concurrent-uploads", type=int, default=limits.max_concurrent_uploads, help="upload streams at once"
    )
    serve.add_argument(
        "--max-rig-uploads", type=int, default=limits.max_rig_uploads, help="upload streams of one rig at once"
    )
    serve.add_argument(
        "--min-upload-bytes-per-s", type=int, default=limits.min_upload_bytes_per_s,
        help="close an upload stream slower than this over 30 s (0: no floor); what arrived is kept",
    )  # fmt: skip
    serve.add_argument("--max-chunk-bytes", type=int, default=limits.max_chunk_bytes, help="bytes per upload chunk")
    serve.add_argument(
        "--stream-idle-s", type=float, default=60.0, help="close an upload stream silent this long, seconds"
    )
    serve.add_argument(
        "--keepalive-s",
        type=float,
        default=30.0,
        help="ping clients this often, seconds; drop those silent a third as long",
    )
    serve.add_argument(
        "--max-attempts", type=int, default=3, help="runs of a job the server keeps stopping before it fails"
    )
    serve.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"], help="log level")
    serve.add_argument("--log-format", default="text", choices=["text", "json"], help="json: one object a line")
    return parser


def serve_config(args: argparse.Namespace):
    """The ServerConfig of parsed ``serve`` arguments (devices checked). InputError names a bad one."""
    from depth_server.service.server import ServerConfig
    from depth_server.solver.scene_solve import resolve_device

    devices = tuple(d.strip() for d in args.device.split(",") if d.strip())
    if devices == ("auto",):
        import torch

        devices = ("cuda:0",) if torch.cuda.is_available() else ("cpu",)
    for device in devices:
        resolve_device(device)
    if args.executor != "ray" and (args.ray_address or args.ray_workers != 1):
        raise InputError("--ray-address and --ray-workers need --executor ray")
    return ServerConfig(
        executor=args.executor,
        ray_address=args.ray_address,
        ray_workers=args.ray_workers,
        listen=args.listen,
        data_dir=args.data_dir,
        devices=devices,
        max_queue=args.max_queue,
        max_rig_queue=args.max_rig_queue,
        limits=Limits(
            max_scene_bytes=args.max_scene_bytes,
            max_array_bytes=args.max_array_bytes,
            max_image_side=args.max_image_side,
            max_concurrent_uploads=args.max_concurrent_uploads,
            max_rig_uploads=args.max_rig_uploads,
            min_upload_bytes_per_s=args.min_upload_bytes_per_s,
            max_chunk_bytes=args.max_chunk_bytes,
            max_arrays=args.max_arrays,
            max_rig_bytes=args.max_rig_bytes,
            min_free_bytes=args.min_free_bytes,
        ),
        stream_idle_s=args.stream_idle_s,
        keepalive_s=args.keepalive_s,
        max_attempts=args.max_attempts,
        token_file=args.token_file,
        tls_cert=args.tls_cert,
        tls_key=args.tls_key,
        client_ca=args.client_ca,
        marigold=args.marigold,
        web=args.web,
        web_sessions=(args.session_idle_h, args.session_max_h),
    )


def _run_serve(args: argparse.Namespace) -> int:
    import asyncio

    from depth_server.service.logs import configure
    from depth_server.service.server import serve

    configure(args.log_level, as_json=args.log_format == "json")
    try:
        asyncio.run(serve(serve_config(args), announce=lambda line: print(line, flush=True)))
    except (InputError, OSError) as error:
        return cli_args.fail(PROG, "serve", error, False)
    return 0


def _run_solve(args: argparse.Namespace) -> int:
    from defocus_common.results import print_summary
    from depth_server.outputs.results import result_summary
    from depth_server.solve_job import solve_scene_dir

    request = solve_request_from_args(args)
    bars = Bars()

    def progress(p) -> None:
        if p.loss is None:  # the cost volume's hypotheses
            bars(p.stage, p.iteration, p.iterations)
            return
        scale = "" if p.alpha is None else f", α {p.alpha:.3f} β {p.beta:.3f}"
        bars("solve", p.iteration, p.iterations, f"loss {p.loss:.3e}{scale}")

    try:
        solved = solve_scene_dir(args.scene, args.out, request, device=args.device, progress=progress)
    finally:
        bars.close()
    result, summary = solved.result, result_summary(solved)
    if args.json:
        doc = {"out": str(args.out), **summary.to_json(), "frames": [f.f_number for f in solved.frames],
               "unscored_reason": solved.unscored_reason}  # fmt: skip
        print(json.dumps(doc, indent=2, default=float))
        return 0
    volume = result.prior.get("cost_volume")
    if volume is not None:
        print(f"cost volume: {volume['hypotheses']} inverse-depth hypotheses in {volume['seconds']:.1f} s")
    if result.iterations_run:
        print(
            f"{result.iterations_run} iterations in {result.timings['iterations_s']:.1f} s "
            f"({result.timings['per_iteration_s']:.3f} s/it), final loss {result.final_loss:.3e}"
        )
    else:
        print(f"no iterations (--dfd-refine adds them), loss {result.final_loss:.3e}")
    print(
        f"depth {result.depth_m.min():.3f}–{result.depth_m.max():.3f} m; frames "
        + ", ".join(f"f/{f.f_number:g}" for f in solved.frames)
    )
    print_summary(summary)
    if summary.metrics is None and solved.unscored_reason:
        print(f"no metrics: {solved.unscored_reason}")
    print(f"wrote {args.out}/")
    return 0


def _run_render(args: argparse.Namespace) -> int:
    from depth_server.optics.sample_render import render_sample

    lens = ThinLens(args.focal_length_mm / 1e3, args.focus_m, args.f_numbers[0], args.pixel_pitch_um * 1e-6)
    summary = render_sample(
        args.out, lens, args.f_numbers, psf=args.psf, max_window=args.max_window, device=args.device
    )
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    lo, hi = summary["depth_range_m"]
    print(f"sample depth {lo:.2f}–{hi:.2f} m, focus {args.focus_m:g} m, {args.psf} PSF")
    for item in summary["renders"]:
        print(
            f"  f/{item['f_number']:g}: CoC {item['coc_px'][0]:.1f}–{item['coc_px'][1]:.1f} px, {item['seconds']:.2f} s"
        )
    print(f"wrote {args.out}/")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cli_args.quiet_grpc_core()
    as_json = getattr(args, "json", False)
    missing = cli_args.missing_server_extra()
    if missing is not None:
        return cli_args.fail(PROG, args.command, missing, as_json)
    try:
        return {"render-sample": _run_render, "solve": _run_solve, "serve": _run_serve}[args.command](args)
    except KeyboardInterrupt:
        return cli_args.fail(PROG, args.command, "interrupted", as_json, code=130)
    except (InputError, OSError) as error:  # the project's own (weights errors are OSErrors); a bug keeps its traceback
        return cli_args.fail(PROG, args.command, error, as_json)


if __name__ == "__main__":
    raise SystemExit(main())
