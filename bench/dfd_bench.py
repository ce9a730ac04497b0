"""Weight-free depth (prior none) against the baselines a sceptic asks for, on real RGB-D frames.

Each frame (the shipped TUM frame, ../shared/data/sun3d, ../shared/data/open3d_rgbd) is captured by the
simulated rig exactly as `capture-agent simulate` does (thin-lens renders, sensor noise, DNG files,
RAW decoding) at f/22 + f/8 + f/4 (simulate's default; or ``--f-numbers``), focus 0.8 m, 50 mm, and solved as
`depth-server solve` would with no flags and with the alternatives (:data:`VARIANTS`: the classic cost volume
with the AIF taken as sharp, one frame, a wider median, refinement). Scored against the frame's own depth in
the AIF view (measured pixels, a 16 px border left out), in one run, beside the flat plane at the ground truth's
median depth (the trivial baseline); then how far the default is from the best configuration, and the time of
each solve and its peak memory (RSS above the start). Then the time of the default solve against image size
and largest CoC (the TUM frame resampled, simulated at a pitch that gives it), beside one median alone.

``--brackets`` compares brackets instead (the default solve of each): which to shoot at a working pitch.
``--focus-step near:2`` adds a focus-stepped frame to every capture (each frame lies beyond the focus, so its
figures should equal those without).

    python -m bench.dfd_bench [--pitch-um 40] [--f-numbers 22,8] [--iterations 200]   # from the repository root
    python -m bench.dfd_bench --pitch-um 12.82 --brackets '22,8;22,16;22,11,8'   # init-rig's rig at half its sensor
    python -m bench.dfd_bench --pitch-um 12.82 --brackets '22,8;22,16' --diffraction   # its frames diffracting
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
from capture_agent.rig import BracketConfig, FocusStep, parse_focus_step
from capture_agent.sim.body import BodyModel
from capture_agent.sim.realsense import RealSensePose, default_pose
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.sim.scene import SimScene, load_rgbd, make_sim_scene, sample_sim_scene
from defocus_common.scene import read_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.evaluation.metrics import depth_metrics
from depth_server.solver.scene_solve import classic_options, solve_scene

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


def capture(
    scene: SimScene,
    out: Path,
    pitch_m: float | None,
    f_numbers: tuple[float, ...] = (22.0, 8.0, 4.0),
    body: BodyModel | None = None,
    focus_step: FocusStep | None = None,
) -> Path:
    """``scene`` captured into ``out`` as `capture-agent simulate` does (``body``: the simulated body, default
    the ideal one; ``focus_step``: a focus-stepped frame after the bracket)."""
    bracket = BracketConfig(100.0, f_numbers, 22.0, 0.25, None, focus_step=focus_step)
    base = default_pose(scene)
    pose = RealSensePose.mounted((0.03, -0.07, 0.0), (1.0, -1.5, 0.5), base.intrinsics)
    camera, depth, settings = simulated_rig_for_scene(
        scene, 0.05, 0.8, bracket, realsense=True, realsense_pose=pose, realsense_in_dslr_view=True, seed=0,
        pixel_pitch_m=pitch_m, body=body,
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


VARIANTS = {
    "the default (no flags)": SolveRequest(),
    "classic DfD (the report's baseline)": SolveRequest(classic_options(SolveOptions())),
    "--aif-blur ignore": SolveRequest(SolveOptions(aif_blur="ignore")),
    "--blurred 8 (one frame)": SolveRequest(blurred=(8.0,)),
    "--dfd-median-px 121": SolveRequest(SolveOptions(dfd_median_px=121)),
    "--dfd-polish-px 1 (no polish)": SolveRequest(SolveOptions(dfd_polish_px=1)),
}
"""The configurations solved on every frame: what a user gets with no flags, and the alternatives."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pitch-um", type=float, help="working pixel pitch in µm (default f / fx, as simulate's)")
    parser.add_argument(
        "--iterations", type=int, default=200, help="refinement iterations of the --dfd-refine row (0: no such row)"
    )
    parser.add_argument("--skip-timing", action="store_true", help="leave out the time against image size")
    parser.add_argument(
        "--f-numbers", default="22,8,4", help="the bracket, AIF first (default 22,8,4: simulate's, at its pitch)"
    )
    parser.add_argument(
        "--brackets", help="instead: the default solve of each bracket, e.g. '22,8;22,16' (which bracket to shoot)"
    )
    parser.add_argument("--diffraction", action="store_true", help="--brackets: frames with their diffraction, "
                        "as a real lens's (the ideal body otherwise)")  # fmt: skip
    parser.add_argument("--focus-step", type=lambda text: parse_focus_step(text, "--focus-step"), default=None,
                        metavar="near:N|far:N", help="add a focus-stepped frame to every capture")  # fmt: skip
    args = parser.parse_args()
    pitch = None if args.pitch_um is None else args.pitch_um * 1e-6
    if args.brackets:
        body = BodyModel(diffraction=True) if args.diffraction else None
        brackets([tuple(float(n) for n in b.split(",")) for b in args.brackets.split(";")], pitch, body)
        return
    f_numbers = tuple(float(n) for n in args.f_numbers.split(","))
    variants = dict(VARIANTS)
    if 8.0 not in f_numbers[1:]:
        del variants["--blurred 8 (one frame)"]
    if args.iterations > 0:
        variants["--dfd-refine"] = SolveRequest(SolveOptions(iterations=args.iterations, dfd_refine=True))
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in frames().items():
            data = read_scene(capture(scene, Path(tmp) / name, pitch, f_numbers, focus_step=args.focus_step))
            results = {"flat plane at the ground truth's median": score(flat_plane(scene), scene)}
            for label, request in variants.items():
                rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                start = time.perf_counter()
                result = solve_scene(data, request).result
                seconds = time.perf_counter() - start
                peak_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
                results[label] = score(result.depth_m, scene)
                cv = result.prior["cost_volume"]
                print(
                    f"{name}, {label}: {seconds:.1f} s ({cv['seconds']:.1f} s cost volume, {cv['hypotheses']} "
                    f"hypotheses; {result.iterations_run} refinement iterations), "
                    f"peak RSS growth {max(peak_mb, 0):.0f} MB"
                )
            h, w = scene.depth_m.shape
            valid = scene.measured
            print(f"\n{name} ({w}×{h}, depth {np.percentile(scene.depth_m[valid], 1):.2f}–"
                  f"{np.percentile(scene.depth_m[valid], 99):.2f} m)\n")  # fmt: skip
            print("| estimate | AbsRel | RMSE (m) | δ1 | median ratio |\n| --- | --- | --- | --- | --- |")
            for label, values in results.items():
                print(row(label, values))
            solved = {k: v for k, v in results.items() if k in variants}
            best = min(solved, key=lambda k: solved[k]["AbsRel"])
            default = solved["the default (no flags)"]["AbsRel"]
            excess = default / solved[best]["AbsRel"] - 1
            print(f"\nbest: {best}; the default's AbsRel is {excess:+.1%} from the best "
                  f"({'within' if excess <= 0.05 else 'NOT within'} 5 %)\n")  # fmt: skip
    if not args.skip_timing:
        timing([(640, 480), (1126, 750)], 15.0)


def flat_plane(scene: SimScene) -> np.ndarray:
    """The trivial baseline: a plane at the ground truth's median depth."""
    return np.full(scene.depth_m.shape, float(np.median(scene.depth_m[scene.measured])), np.float32)


def brackets(candidates: list[tuple[float, ...]], pitch_m: float | None, body: BodyModel | None = None) -> None:
    """AbsRel of the default solve of each bracket on each frame, beside the flat plane's: the bracket to shoot
    at a working pitch (init-rig's is chosen so, at the pitch its rig.toml describes); ``body`` the simulated body
    (default: the ideal one)."""
    names = list(frames())
    print("| bracket | " + " | ".join(names) + " | mean |\n|" + " --- |" * (len(names) + 2))
    scenes = frames()
    flat = [score(flat_plane(scenes[n]), scenes[n])["AbsRel"] for n in names]
    print("| flat plane | " + " | ".join(f"{v:.3f}" for v in flat) + f" | {np.mean(flat):.3f} |")
    with tempfile.TemporaryDirectory() as tmp:
        for bracket in candidates:
            values = []
            for name in names:
                folder = Path(tmp) / f"{name}-{'-'.join(f'{n:g}' for n in bracket)}"
                data = read_scene(capture(scenes[name], folder, pitch_m, bracket, body))
                values.append(score(solve_scene(data, SolveRequest()).result.depth_m, scenes[name])["AbsRel"])
            label = ", ".join(f"f/{n:g}" for n in bracket)
            print(f"| {label} | " + " | ".join(f"{v:.3f}" for v in values) + f" | {np.mean(values):.3f} |", flush=True)


def timing(sizes: list[tuple[int, int]], max_coc_px: float, rounds: int = 2) -> None:
    """Time of the default solve (two blurred frames) against image size, beside the same solve without the polish
    (``--dfd-polish-px 1``) and with one median (``--dfd-smooth-px 1``: neither the wide median nor the polish) in
    the same process, alternated ``rounds`` times: the minimum of each, the default's ratios to them, and the
    process's peak RSS."""
    import torch
    import torch.nn.functional as F

    from capture_agent.sim.optics import render_defocus as sim_render
    from defocus_common.lens import ThinLens
    from depth_server.prior import SmoothDepthPrior
    from depth_server.solver.frames import BlurredFrame
    from depth_server.solver.solve import solve

    base = sample_sim_scene()
    print("| size | largest CoC (px) | hypotheses | default (s) | no polish (s) | one median (s) | ratios | "
          "process peak RSS (MB) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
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
        variants = {"one median": SolveOptions(dfd_smooth_px=1), "no polish": SolveOptions(dfd_polish_px=1),
                    "default": SolveOptions()}  # fmt: skip
        seconds: dict[str, list[float]] = {label: [] for label in variants}
        for _ in range(rounds):
            for label, options in variants.items():
                start = time.perf_counter()
                result = solve(aif, frames, SmoothDepthPrior(h, w), options, aif_lens=lens(22.0))
                seconds[label].append(time.perf_counter() - start)
        new, unpolished, old = (min(seconds[label]) for label in ("default", "no polish", "one median"))
        peak_total = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"| {w}×{h} | {max_coc_px:g} | {result.prior['cost_volume']['hypotheses']} | {new:.2f} | "
              f"{unpolished:.2f} | {old:.2f} | {new / unpolished:.2f}×, {new / old:.2f}× | "
              f"{peak_total:.0f} |")  # fmt: skip


if __name__ == "__main__":
    main()
