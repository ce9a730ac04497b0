"""The end-to-end field workflow on one machine, with the simulated rig: ``capture-agent demo``.

Starts ``depth-server serve`` on a free loopback port (its own process, data under the run folder),
captures an aperture bracket of the shipped TUM RGB-D frame with the simulated DSLR (the DSLR body: real
stops, jitter, vignetting, motion, diffraction) and RealSense into a spool, uploads it, streams the solve's
progress, fetches the result files (depth, confidence, point cloud, report.html) and stops the server. Every run
writes a new folder::

    OUT/DATE-TIME/spool/        the captured scene (pending/ → done/ once the server verified it)
    OUT/DATE-TIME/server/       the server's data dir (and server.log beside it)
    OUT/DATE-TIME/result/       depth.npy, depth_mm.png, points.ply, report.html, metrics.json, …
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

from capture_agent.capture import capture_scene
from capture_agent.local_server import LocalServer
from capture_agent.rig import BracketConfig
from capture_agent.sim.body import BodyModel
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.sim.scene import sample_sim_scene
from capture_agent.spool import Spool, upload_pending
from defocus_common.errors import InputError
from defocus_common.results import ResultSummary, print_scores
from defocus_common.solve_options import COST_VOLUME_STAGE, SolveOptions, SolveRequest

DEMO_BRACKET = BracketConfig(iso=100.0, f_numbers=(22.0, 8.0, 4.0), base_f_number=22.0, base_exposure_s=0.25,
                             working_resolution=None)  # fmt: skip


@dataclass(frozen=True)
class DemoRun:
    folder: Path
    result: Path
    summary: ResultSummary
    report: Path


def run_demo(
    out: Path,
    *,
    resolution: tuple[int, int] | None = None,
    iterations: int = 200,
    marigold: Path | None = None,
    device: str = "cpu",
    say: Callable[[str], None] = print,
    progress: Callable[[str, int, int], None] | None = None,
) -> DemoRun:
    """Run the whole workflow into a new folder under ``out``; ``marigold`` (a local checkpoint folder)
    switches to the paper's prior. Returns where everything went."""
    from capture_agent.client import DepthClient

    if marigold is not None and not (Path(marigold) / "model_index.json").is_file():
        raise InputError(
            f"no Marigold-LCM checkpoint at {marigold} (model_index.json missing): download it once with "
            f"'hf download prs-eth/marigold-depth-lcm-v1-0 --local-dir {marigold}', "
            "or leave MARIGOLD unset"
        )
    folder = Path(out) / datetime.now().strftime("%Y%m%d-%H%M%S")
    if folder.exists():
        raise FileExistsError(f"{folder} already exists; wait a second and run again")
    folder.mkdir(parents=True)
    args = ["--device", device]
    if marigold is not None:
        args += ["--marigold", str(marigold)]
    say(f"starting depth-server ({'Marigold-LCM' if marigold else 'prior none'}, device {device}) …")
    server = LocalServer(folder / "server", *args)
    with server:
        say(f"depth-server on {server.target}; log {server.log_path}")
        scene = sample_sim_scene(resolution)
        camera, depth, settings = simulated_rig_for_scene(scene, 0.05, 0.80, DEMO_BRACKET, body=BodyModel.dslr())
        spool = Spool(folder / "spool")
        say(f"capturing f/{', f/'.join(f'{n:g}' for n in DEMO_BRACKET.f_numbers)} of the TUM frame "
            f"({scene.size[0]}×{scene.size[1]}) with the simulated rig …")  # fmt: skip
        report = capture_scene(camera, depth, settings, spool, "demo", progress=progress)
        for warning in report.warnings:
            say(f"warning: {warning}")
        request = SolveRequest(
            prior="marigold-lcm" if marigold else "none", options=SolveOptions(iterations=iterations)
        )
        with DepthClient(server.target) as client:
            sent = upload_pending(
                spool,
                lambda path: client.upload(path, None if progress is None else lambda d, t: progress("upload", d, t)),
            )
            done, scene_id = sent[-1]
            method = f"{iterations} iterations" if marigold else "the defocus cost volume (prior none)"
            say(f"uploaded {done.name} (server scene {scene_id}); solving with {method} …")
            job = client.submit(scene_id, request)
            for event in client.watch(job):
                if progress is not None and event.progress is not None:
                    p = event.progress
                    progress(p.stage if p.stage == COST_VOLUME_STAGE else "solve", p.iteration, p.iterations)
            result = folder / "result"
            summary = client.result(job, result)
        server.kill(signal.SIGTERM)
    say(f"server stopped; results in {result}/")
    return DemoRun(folder, result, summary, result / "report.html")


def main_demo(args) -> int:
    """``capture-agent demo``: run, print the metrics and where the report is."""
    import json

    from defocus_common.cli.progress import Bars

    bars = Bars()
    try:
        run = run_demo(
            args.out, resolution=args.resolution, iterations=args.iterations, marigold=args.marigold,
            device=args.device, say=bars.say, progress=bars,
        )  # fmt: skip
    finally:
        bars.close()
    if getattr(args, "json", False):
        doc = {"run_dir": str(run.folder), "result_dir": str(run.result), "report": str(run.report),
               "metrics": run.summary.metrics}  # fmt: skip
        print(json.dumps(doc, indent=2))
        return 0
    if run.summary.metrics is not None:
        print_scores(run.summary.metrics)
    print(f"report: {run.report}")
    return 0
