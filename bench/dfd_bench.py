"""Weight-free depth (prior none) against the baselines a sceptic asks for, on real RGB-D frames.

Each frame (the shipped TUM frame, ../shared/data/sun3d, ../shared/data/open3d_rgbd) is captured by the
simulated rig exactly as `capture-agent simulate` does (thin-lens renders, sensor noise, DNG files,
RAW decoding) at f/22 + f/8 + f/4 (or ``--f-numbers``), focus 0.8 m, 50 mm, and solved as
`depth-server solve --prior none --blurred all` would. Scored against the frame's own depth in the AIF
view (measured pixels, a 16 px border left out), in one run:

    flat plane at the ground truth's median depth     (the trivial baseline)
    cost volume, AIF blur ignored                      (the simplest classic method, the paper's model)
    cost volume, AIF blur modelled                     (the default solve of prior none)
    cost volume, then --dfd-refine                     (refinement through the exact scatter model)

and the time of each solve and its peak memory (RSS above the start). Then the time of the default
solve against image size and largest CoC (the TUM frame resampled, simulated at a pitch that gives it).

    python -m bench.dfd_bench [--pitch-um 40] [--f-numbers 22,8] [--iterations 200]   # from the repository root
"""

from __future__ import annotations

import argparse
import json
import resource
import tempfile
import time
from pathlib import Path

import numpy as np

from capture_agent.capture import capture_into
from capture_agent.rig import BracketConfig
from capture_agent.sim.realsense import RealSensePose, default_pose
from capture_agent.sim.rig import simulated_rig
from capture_agent.sim.scene import SimScene, load_rgbd, make_sim_scene, sample_sim_scene
from defocus_common.scene import read_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.evaluation.metrics import depth_metrics
from depth_server.scene_solve import solve_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BORDER = 16


def frames() -> dict[str, SimScene]:
    out = {"tum": sample_sim_scene()}
    for name in ("sun3d", "open3d_rgbd"):
        folder = DATA / name
        if not folder.is_dir():
            print(f"({folder} not found: {name} left out)")
            continue
        camera = json.loads((folder / "camera.json").read_text())
        rgb, depth = load_rgbd(folder / "color.png", folder / "depth.png", camera["depth_scale"])
        out[name] = make_sim_scene(rgb, depth, camera["fx"], camera["fy"], camera["cx"], camera["cy"])
    return out


def capture(scene: SimScene, out: Path, pitch_m: float | None, f_numbers: tuple[float, ...] = (22.0, 8.0, 4.0)) -> Path:
    bracket = BracketConfig(100.0, f_numbers, 22.0, 0.25, None)
    base = default_pose(scene)
    pose = RealSensePose.mounted((0.03, -0.07, 0.0), (1.0, -1.5, 0.5), base.intrinsics)
    camera, depth, settings = simulated_rig(
        scene, 0.05, 0.8, bracket, realsense=True, realsense_pose=pose, realsense_in_dslr_view=True, seed=0,
        pixel_pitch_m=pitch_m,
    )  # fmt: skip
    capture_into(out, camera, depth, settings, out.name, out.name)
    return out


def score(pred: np.ndarray, scene: SimScene) -> dict[str, float]:
    valid = scene.measured.copy()
    valid[:BORDER], valid[-BORDER:], valid[:, :BORDER], valid[:, -BORDER:] = False, False, False, False
    reference = np.where(valid, scene.depth_m, 0.0).astype(np.float32)
    m = depth_metrics(pred.astype(np.float32), reference)
    ratio = float(np.median(pred[valid] / scene.depth_m[valid]))
    return {"AbsRel": m.abs_rel, "RMSE": m.rmse_m, "δ1": m.delta1, "median ratio": ratio}


def row(name: str, values: dict[str, float]) -> str:
    cells = " | ".join(
        f"{values[key]:.{4 if key == 'median ratio' else 3}f}" for key in ("AbsRel", "RMSE", "δ1", "median ratio")
    )
    return f"| {name} | {cells} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pitch-um", type=float, help="working pixel pitch in µm (default f / fx, as the demo)")
    parser.add_argument(
        "--iterations", type=int, default=200, help="refinement iterations of the --dfd-refine row (0: no such row)"
    )
    parser.add_argument("--skip-timing", action="store_true", help="leave out the time against image size")
    parser.add_argument("--f-numbers", default="22,8,4", help="the bracket, AIF first (default 22,8,4)")
    args = parser.parse_args()
    pitch = None if args.pitch_um is None else args.pitch_um * 1e-6
    f_numbers = tuple(float(n) for n in args.f_numbers.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in frames().items():
            folder = capture(scene, Path(tmp) / name, pitch, f_numbers)
            data = read_scene(folder)
            valid = scene.measured
            flat = np.full(scene.depth_m.shape, float(np.median(scene.depth_m[valid])), np.float32)
            results = {"flat plane at the ground truth's median": score(flat, scene)}
            variants = {
                "cost volume, AIF blur ignore": SolveOptions(aif_blur="ignore"),
                "cost volume, AIF blur model (default)": SolveOptions(),
            }
            if args.iterations > 0:
                variants["cost volume, then --dfd-refine"] = SolveOptions(iterations=args.iterations, dfd_refine=True)
            for label, options in variants.items():
                rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                start = time.perf_counter()
                solved = solve_scene(data, SolveRequest(options, prior="none", blurred="all"))
                seconds = time.perf_counter() - start
                peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
                result = solved.result
                results[label] = score(result.depth_m, scene)
                cv = result.prior["cost_volume"]
                print(
                    f"{name}, {label}: {seconds:.1f} s ({cv['seconds']:.1f} s cost volume, {cv['hypotheses']} "
                    f"hypotheses; {result.iterations_run} refinement iterations), "
                    f"peak RSS growth {max(peak_mb, 0):.0f} MB"
                )
            h, w = scene.depth_m.shape
            print(f"\n{name} ({w}×{h}, depth {np.percentile(scene.depth_m[valid], 1):.2f}–"
                  f"{np.percentile(scene.depth_m[valid], 99):.2f} m)\n")  # fmt: skip
            print("| estimate | AbsRel | RMSE (m) | δ1 | median ratio |\n| --- | --- | --- | --- | --- |")
            for label, values in results.items():
                print(row(label, values))
            print()
    if not args.skip_timing:
        timing([(640, 480), (1126, 750)], 15.0)


def timing(sizes: list[tuple[int, int]], max_coc_px: float) -> None:
    """Time and peak RSS of the default solve (two blurred frames) against image size."""
    import torch
    import torch.nn.functional as F

    from capture_agent.sim.optics import render_defocus as sim_render
    from defocus_common.lens import ThinLens
    from depth_server.prior import SmoothDepthPrior
    from depth_server.solve import BlurredFrame, solve

    base = sample_sim_scene()
    print("| size | largest CoC (px) | hypotheses | seconds | peak RSS growth (MB) | process peak RSS (MB) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for w, h in sizes:
        rgb = torch.from_numpy(base.radiance).permute(2, 0, 1)[None]
        rgb = F.interpolate(rgb, (h, w), mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
        depth = F.interpolate(torch.from_numpy(base.depth_m)[None, None], (h, w), mode="nearest")[0, 0].numpy()
        far = float(depth.max())
        # the pitch at which f/4's CoC at the farthest depth is max_coc_px
        pitch = 0.05**2 / (4.0 * (0.8 - 0.05)) * (far - 0.8) / far / max_coc_px
        lens = lambda n, p=pitch: ThinLens(0.05, 0.8, n, p)  # noqa: E731
        tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a, np.float32)).permute(2, 0, 1)[None]  # noqa: E731
        aif = tensor(sim_render(rgb, depth, lens(22.0)))
        frames = [BlurredFrame(tensor(sim_render(rgb, depth, lens(n))), lens(n)) for n in (8.0, 4.0)]
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        start = time.perf_counter()
        result = solve(aif, frames, SmoothDepthPrior(h, w), SolveOptions(), aif_lens=lens(22.0))
        seconds = time.perf_counter() - start
        peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
        peak_total = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"| {w}×{h} | {max_coc_px:g} | {result.prior['cost_volume']['hypotheses']} | {seconds:.1f} | "
              f"{max(peak_mb, 0):.0f} | {peak_total:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
