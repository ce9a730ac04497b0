"""Precision of the weight-free depth: the shipped real photo on fronto-parallel planes, across depth.

Each plane is captured by the simulated rig exactly as `capture-agent simulate` does (thin-lens renders of the
TUM colour frame at one depth, sensor noise, DNG files, RAW decoding) with the bracket f/22 + f/8 + f/4, and
solved as `depth-server solve --prior none` does, twice: with the f/8 frame (the bracket f/22 + f/8) and with
both blurred frames (`--blurred all`). Far side: focus 0.8 m, 16 depths from 0.9 to 6 m; near side
(`--side near`): focus 3 m, 6 depths from 1.1 to 2.6 m; at the demo's pitch (f / fx, 95 µm) and at 32 µm.

Per plane, a 16 px border left out: the median of predicted/true depth, its robust spread (1.4826·MAD of the
ratio), the RMSE, and the mean confidence; and the RMSE with `--dfd-median-px 121` (for smooth surfaces). A
depth is identifiable where the widest blurred frame's CoC is ≥ 1.5 px and (far side) differs from its value
at infinity by ≥ 0.5 px; the floor there is |median − 1| ≤ 0.3 % and a spread ≤ 1 %. Beside the default, the
simplest classic method, the same cost volume with the AIF taken as a pinhole image (`--aif-blur ignore`, the
paper's model). A flat plane at the true median depth is the trivial baseline of a scene with relief; here the
scene *is* that plane, so it is exact and left out.

``--body dslr`` captures every plane with the DSLR body instead of the ideal one (real stops, jitter, vignetting,
motion and diffraction, each plane its own seed); the floor there is |median − 1| ≤ 0.5 %.

``--focus-step near:2`` adds a focus-stepped frame to every capture and solves with ``--side auto`` (the default
with such a frame), which must find each plane's side itself.

    python -m bench.plane_bench [--quick] [--body dslr] [--focus-step near:2]   # about 20 min on 2 cores
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from capture_agent.capture import capture_into
from capture_agent.rig import BracketConfig, FocusStep, parse_focus_step
from capture_agent.sim.body import BodyModel
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.sim.scene import SimScene, make_sim_scene, sample_sim_scene
from defocus_common.lens import ThinLens
from defocus_common.scene import read_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.solver.scene_solve import solve_scene

BORDER = 16
FOCAL_M = 0.05
CASES = {  # side: (focus distance, depths)
    "far": (0.8, tuple(float(d) for d in np.round(np.geomspace(0.9, 6.0, 16), 3))),
    "near": (3.0, (1.1, 1.3, 1.6, 1.9, 2.2, 2.6)),
}


@dataclass(frozen=True)
class PlaneScore:
    ratio: float
    spread: float
    rmse_mm: float
    confidence: float


def plane_scene(depth_m: float) -> SimScene:
    base = sample_sim_scene()
    return make_sim_scene(base.radiance, np.full(base.depth_m.shape, depth_m, np.float32), base.fx)


def identifiable(depth_m: float, focus_m: float, widest: float, pitch_m: float, side: str) -> tuple[bool, float]:
    """Whether the widest blurred frame's CoC is ≥ 1.5 px and (far side) ≥ 0.5 px from its value at infinity."""
    lens = ThinLens(FOCAL_M, focus_m, widest, pitch_m)
    coc = lens.coc_scale_px * abs(depth_m - focus_m) / depth_m
    return coc >= 1.5 and (side == "near" or lens.coc_scale_px - coc >= 0.5), coc


def score(depth: np.ndarray, confidence: np.ndarray, truth: float) -> PlaneScore:
    inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
    ratio = depth[inner] / truth
    median = float(np.median(ratio))
    spread = float(1.4826 * np.median(np.abs(ratio - median)))
    rmse = float(np.sqrt(np.mean((depth[inner] - truth) ** 2)))
    return PlaneScore(median, spread, 1000 * rmse, float(confidence[inner].mean()))


def sweep(
    pitch_m: float, side: str, depths: tuple[float, ...], focus_m: float, root: Path, body: BodyModel,
    focus_step: FocusStep | None = None,
) -> list[dict]:  # fmt: skip
    rows = []
    for index, depth in enumerate(depths):
        folder = root / f"{side}-{pitch_m * 1e6:.0f}um-{depth:.3f}"
        bracket = BracketConfig(100.0, (22.0, 8.0, 4.0), 22.0, 0.25, None, focus_step=focus_step)
        camera, _, settings = simulated_rig_for_scene(plane_scene(depth), FOCAL_M, focus_m, bracket, realsense=False,
                                                      seed=0 if body.is_ideal else index, pixel_pitch_m=pitch_m,
                                                      body=body)  # fmt: skip
        capture_into(folder, camera, None, settings, folder.name, folder.name)
        scene = read_scene(folder)
        for blurred, widest in (((8.0,), 8.0), ("all", 4.0)):
            ok, coc = identifiable(depth, focus_m, widest, pitch_m, side)
            found = {}
            variants = {"default": {}, "pinhole AIF": {"aif_blur": "ignore"}, "no polish": {"dfd_polish_px": 1}}
            for label, changes in variants.items():
                start = time.perf_counter()
                options = SolveOptions(side="auto" if focus_step else side, **changes)
                request = SolveRequest(options, prior="none", blurred=blurred)
                result = solve_scene(scene, request).result
                found[label] = (score(result.depth_m, result.confidence, depth), time.perf_counter() - start)
            rows.append({"depth": depth, "bracket": "f/22+f/8" if widest == 8.0 else "f/22+f/8+f/4", "coc": coc,
                         "identifiable": ok, **found})  # fmt: skip
    return rows


def report(rows: list[dict], title: str, floor: float) -> None:
    print(f"\n{title}\n")
    print("| bracket | depth (m) | widest CoC (px) | identifiable | median ratio | spread | RMSE (mm) | confidence "
          "| pinhole AIF: median ratio | no polish: median ratio | seconds |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        s, seconds = r["default"]
        p, m = r["pinhole AIF"][0], r["no polish"][0]
        print(f"| {r['bracket']} | {r['depth']:.3f} | {r['coc']:.2f} | {'yes' if r['identifiable'] else 'no'} | "
              f"{s.ratio:.4f} | {s.spread:.4f} | {s.rmse_mm:.1f} | {s.confidence:.3f} | {p.ratio:.4f} | "
              f"{m.ratio:.4f} | {seconds:.1f} |")  # fmt: skip
    for bracket in sorted({r["bracket"] for r in rows}):
        inside = [r for r in rows if r["bracket"] == bracket and r["identifiable"]]
        outside = [r for r in rows if r["bracket"] == bracket and not r["identifiable"]]
        if inside:
            worst = max(abs(r["default"][0].ratio - 1) for r in inside)
            spread = max(r["default"][0].spread for r in inside)
            within = sum(abs(r["default"][0].ratio - 1) <= floor for r in inside)
            classic = max(abs(r["pinhole AIF"][0].ratio - 1) for r in inside)
            unpolished = sum(abs(r["no polish"][0].ratio - 1) <= floor for r in inside)
            confidence = np.mean([r["default"][0].confidence for r in inside])
            print(f"\n{bracket}, identifiable ({len(inside)}): worst |median − 1| {100 * worst:.2f} % "
                  f"({within}/{len(inside)} within {100 * floor:g} %), worst spread {100 * spread:.2f} %, mean "
                  f"confidence {confidence:.3f}; pinhole AIF worst {100 * classic:.2f} %; without the polish "
                  f"{unpolished}/{len(inside)} within {100 * floor:g} %")  # fmt: skip
        if outside:
            confidence = np.mean([r["default"][0].confidence for r in outside])
            print(f"{bracket}, not identifiable ({len(outside)}): mean confidence {confidence:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="four far-side depths at the demo's pitch only")
    parser.add_argument("--body", choices=("ideal", "dslr"), default="ideal", help="the simulated body (default "
                        "ideal: frames that differ only in the aperture)")  # fmt: skip
    parser.add_argument("--focus-step", type=lambda text: parse_focus_step(text, "--focus-step"), default=None,
                        metavar="near:N|far:N", help="add a focus-stepped frame and solve --side auto")  # fmt: skip
    args = parser.parse_args()
    body = BodyModel.dslr() if args.body == "dslr" else BodyModel.ideal()
    floor = 3e-3 if body.is_ideal else 5e-3
    demo_pitch = FOCAL_M / sample_sim_scene().fx
    pitches = [demo_pitch] if args.quick else [demo_pitch, 32e-6]
    with tempfile.TemporaryDirectory() as tmp:
        for pitch in pitches:
            for side, (focus, depths) in CASES.items():
                if args.quick:
                    if side == "near":
                        continue
                    depths = (1.3, 1.6, 2.5, 4.0)
                rows = sweep(pitch, side, depths, focus, Path(tmp), body, args.focus_step)
                stepped = f", focus step {args.focus_step}" if args.focus_step else ""
                report(rows, f"{side} side, focus {focus:g} m, pitch {pitch * 1e6:.1f} µm, {args.body} body{stepped}",
                       floor)  # fmt: skip


if __name__ == "__main__":
    main()
