"""A real bracket's impairments against the self-calibration, measured as a user would meet them.

1. **The check a user would run.** The TUM frame captured by the ideal simulated body (`capture-agent simulate`
   with its defaults: f/22 + f/8 + f/4, the RealSense in the DSLR's view), its blurred frames then changed the
   way a real body changes them (shifts, gains, vignetting, a roll), each solved as `depth-server solve` would
   with no flags, with ``--self-calibrate off``, and with the change undone exactly (what a perfect estimate
   gives back: a fractional Fourier shift of a sampled frame loses its Nyquist content for good). Beside them, in
   the same run: the flat plane at the reference's median depth and the classic DfD, and the ratio of each AbsRel
   to the unchanged scene's (floor: ≤ 1.1×, δ1 ≥ 0.96).
2. **The estimates against what was applied**, one impairment at a time over a sweep (shifts in any direction,
   rolls, gains, corner illumination), and where each estimate fails (floors: 0.05 px, 0.01°, 0.5 %, 2 %).
3. **Time**: the default solve of the unchanged scene with the self-calibration on and off, in this process.

``--bodies`` instead solves each of `bench.dfd_bench`'s frames captured by the ideal and the DSLR body (floor:
the DSLR body within 10 % of the ideal body's AbsRel).

``--diffraction`` instead captures the TUM frame at init-rig's 12.82 µm with each bracket twice, its frames with
and without their apertures' diffraction, and solves the diffracting ones with ``--diffraction on`` and ``off``
(floor: f/22 + f/8 with diffraction modelled within 15 % of the frames without it).

    python -m bench.bracket_bench            # from the repository root
    python -m bench.bracket_bench --bodies
    python -m bench.bracket_bench --diffraction
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.dfd_bench import capture, flat_plane, frames, score
from capture_agent.sim.body import BodyModel
from capture_agent.sim.scene import sample_sim_scene
from defocus_common.resample import Similarity, sample
from defocus_common.scene import Scene, read_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.solver.hypotheses import widest_coc_px
from depth_server.solver.scene_solve import CLASSIC_BASELINE, FLAT_BASELINE, solve_scene
from depth_server.solver.self_calibration import calibrate_frame

Change = dict[float, tuple[Similarity, float | tuple[float, float, float], float]]
"""Per blurred f-number: the pose (an AIF pixel's position in the frame), the gain, the corners' illumination."""

NONE = (Similarity(), 1.0, 1.0)
CHANGES: dict[str, Change] = {
    "nothing": {},
    "shifted 0.25 px (f/8 and f/4 alike)": {8.0: (Similarity((0.25, 0.25)), 1.0, 1.0),
                                           4.0: (Similarity((0.25, 0.25)), 1.0, 1.0)},
    "shifted 0.5 px": {8.0: (Similarity((0.5, 0.5)), 1.0, 1.0), 4.0: (Similarity((0.5, 0.5)), 1.0, 1.0)},
    "shifted f/8 (0.6, −0.35) px, f/4 (−1.3, 0.8) px": {8.0: (Similarity((0.6, -0.35)), 1.0, 1.0),
                                                      4.0: (Similarity((-1.3, 0.8)), 1.0, 1.0)},
    "gain: f/8 × 1.03": {8.0: (Similarity(), 1.03, 1.0)},
    "gain: f/8 × 1.06, f/4 × 0.93": {8.0: (Similarity(), 1.06, 1.0), 4.0: (Similarity(), 0.93, 1.0)},
    "vignetting relative to the AIF: corners f/8 0.85, f/4 0.65": {8.0: (Similarity(), 1.0, 0.85),
                                                                   4.0: (Similarity(), 1.0, 0.65)},
    "all of the above, f/4 also rotated 0.1°": {8.0: (Similarity((0.6, -0.35)), 1.06, 0.85),
                                               4.0: (Similarity((-1.3, 0.8), 0.1), 0.93, 0.65)},
}  # fmt: skip
"""The issue's table: what a real body does to the blurred frames of a bracket."""


def vignetting(shape: tuple[int, int], corner: float) -> np.ndarray:
    """[H, W]: 1 at the centre, ``corner`` at the corners, falling as ρ⁴ (a mechanical vignetting's shape)."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rho2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    return 1.0 - (1.0 - corner) * rho2**2


def changed(image: np.ndarray, pose: Similarity, gain: float | tuple[float, float, float], corner: float) -> np.ndarray:
    """``image`` [H, W, 3] as a frame whose pixel pose(x) shows what the AIF's pixel x shows, with a gain and a
    vignetting (:func:`vignetting`)."""
    moved = image if pose.is_identity else sample(image, pose.inverse())
    return (moved * vignetting(image.shape[:2], corner)[..., None] * np.asarray(gain)).astype(np.float32)


def change_scene(scene: Scene, change: Change) -> Scene:
    arrays = dict(scene.frames)
    for frame in scene.info.blurred:
        if frame.f_number in change:
            arrays[frame.file] = changed(arrays[frame.file], *change[frame.f_number])
    return replace(scene, frames=arrays)


def undone(scene: Scene, change: Change) -> Scene:
    """``scene`` (changed by ``change``) with the change undone exactly: what the best estimate could give back."""
    arrays = dict(scene.frames)
    for frame in scene.info.blurred:
        if frame.f_number in change:
            pose, gain, corner = change[frame.f_number]
            field = vignetting(arrays[frame.file].shape[:2], corner)[..., None] * np.asarray(gain)
            image = arrays[frame.file] / field
            arrays[frame.file] = (image if pose.is_identity else sample(image, pose)).astype(np.float32)
    return replace(scene, frames=arrays)


def scores(scene: Scene, request: SolveRequest) -> tuple[dict[str, float], float]:
    """AbsRel and δ1 of the solve and of its flat-plane and classic baselines; the solve's seconds."""
    started = time.perf_counter()
    solved = solve_scene(scene, request)
    seconds = time.perf_counter() - started
    m = solved.metrics
    flat, classic = solved.baselines[FLAT_BASELINE], solved.baselines[CLASSIC_BASELINE]
    out = {"AbsRel": m.abs_rel, "δ1": m.delta1, "flat": flat.abs_rel, "classic": classic.abs_rel}
    return out, seconds


def user_check(scene: Scene) -> None:
    print("\n## 1. The TUM frame, simulate's defaults (ideal body), its blurred frames changed\n")
    print("| what changed in the blurred frames | AbsRel | δ1 | × unchanged | --self-calibrate off: AbsRel | δ1 | "
          "the change undone exactly: AbsRel | flat plane | classic DfD |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    base = None
    for label, change in CHANGES.items():
        variant = change_scene(scene, change)
        on, _ = scores(variant, SolveRequest())
        off, _ = scores(variant, SolveRequest(SolveOptions(self_calibrate="off")))
        exact, _ = scores(undone(variant, change), SolveRequest(SolveOptions(self_calibrate="off")))
        base = base or on["AbsRel"]
        ratio = on["AbsRel"] / base
        verdict = "" if ratio <= 1.1 and on["δ1"] >= 0.96 else " (floor missed)"
        print(f"| {label} | {on['AbsRel']:.3f} | {on['δ1']:.3f} | {ratio:.2f}×{verdict} | {off['AbsRel']:.3f} | "
              f"{off['δ1']:.3f} | {exact['AbsRel']:.3f} | {on['flat']:.3f} | {on['classic']:.3f} |")  # fmt: skip


SWEEPS: dict[str, tuple[list[float], Callable[[float], tuple[Similarity, float, float]]]] = {
    "shift (px, at 30° from x)": ([0.1, 0.5, 1.0, 2.0, 3.0, 10.0, 40.0, 80.0, 160.0, 240.0],
                                  lambda v: (Similarity((v * math.cos(0.52), v * math.sin(0.52))), 1.0, 1.0)),
    "roll (°)": ([0.01, 0.05, 0.1, 0.2, 0.5, 2.0, 4.0, 8.0, 15.0], lambda v: (Similarity(rotation_deg=v), 1.0, 1.0)),
    "gain": ([0.2, 0.5, 0.85, 0.95, 1.05, 1.15, 2.0, 5.0], lambda v: (Similarity(), v, 1.0)),
    "corner illumination": ([0.95, 0.85, 0.7, 0.55, 0.4, 0.25, 0.1], lambda v: (Similarity(), 1.0, v)),
}  # fmt: skip
FLOORS = {"shift (px, at 30° from x)": 0.05, "roll (°)": 0.01, "gain": 0.005, "corner illumination": 0.02}


def estimate_sweep(scene: Scene) -> None:
    print("\n## 2. The estimates against what was applied (f/8 and f/4 of the TUM frame; the worse of the two)\n")
    aif = scene.aif_image
    lenses = [scene.info.lens.at(f.optics_f_number) for f in (scene.info.aif, *scene.info.blurred)]
    widest = widest_coc_px(lenses, "far", None, None)
    for name, (values, make) in SWEEPS.items():
        print(f"| {name} | error | floor | registered |\n| --- | --- | --- | --- |")
        for value in values:
            pose, gain, corner = make(value)
            errors, registered = [], True
            for frame in scene.info.blurred:
                found = calibrate_frame(aif, changed(scene.image(frame), pose, gain, corner), widest)
                registered &= found.registered
                if name.startswith("shift"):
                    errors.append(float(np.hypot(*np.subtract(found.pose.shift_px, pose.shift_px))))
                elif name.startswith("roll"):
                    errors.append(abs(found.pose.rotation_deg - pose.rotation_deg))
                elif name == "gain":
                    errors.append(abs(float(np.mean(found.gain)) / gain - 1.0))
                else:
                    errors.append(abs(found.corner_illumination / corner - 1.0))
            error, floor = max(errors), FLOORS[name]
            shown = f"{error:.4f}" if name.startswith(("shift", "roll")) else f"{100 * error:.2f} %"
            print(f"| {value:g} | {shown} | {'within' if error <= floor else 'beyond'} | {registered} |")
        print()


def timing(scene: Scene, rounds: int = 3) -> None:
    print("## 3. Time of the default solve of the unchanged scene (median of 3, this process)\n")
    seconds = {"on": [], "off": []}
    for _ in range(rounds):
        for mode in ("off", "on"):
            seconds[mode].append(scores(scene, SolveRequest(SolveOptions(self_calibrate=mode)))[1])
    on, off = float(np.median(seconds["on"])), float(np.median(seconds["off"]))
    print(f"self-calibration on {on:.2f} s, off {off:.2f} s: {on / off:.2f}× (floor ≤ 1.2×)")


def bodies() -> None:
    print("| frame | ideal body: AbsRel | δ1 | DSLR body: AbsRel | δ1 | × ideal | flat plane |\n"
          "| --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        for name, sim in frames().items():
            results = {}
            for body in ("ideal", "dslr"):
                model = BodyModel.ideal() if body == "ideal" else BodyModel.dslr()
                data = read_scene(capture(sim, Path(tmp) / f"{name}-{body}", None, body=model))
                results[body] = score(solve_scene(data, SolveRequest()).result.depth_m, sim)
            ideal, dslr = results["ideal"], results["dslr"]
            ratio = dslr["AbsRel"] / ideal["AbsRel"]
            flat = score(flat_plane(sim), sim)["AbsRel"]
            print(f"| {name} | {ideal['AbsRel']:.3f} | {ideal['δ1']:.3f} | {dslr['AbsRel']:.3f} | {dslr['δ1']:.3f} | "
                  f"{ratio:.2f}×{'' if ratio <= 1.1 else ' (floor missed)'} | {flat:.3f} |")  # fmt: skip


RIG_PITCH_M = 12.82e-6
"""init-rig's working pixels: the 5D Mark II's 6.41 µm at half the sensor."""
DIFFRACTION_BRACKETS = ((22.0, 8.0), (22.0, 8.0, 4.0), (22.0, 16.0), (22.0, 11.0), (22.0, 16.0, 11.0))


def diffraction(brackets: tuple[tuple[float, ...], ...] = DIFFRACTION_BRACKETS) -> None:
    print(f"## The TUM frame at {RIG_PITCH_M * 1e6:g} µm, frames with and without their apertures' diffraction\n")
    print("| bracket | no diffraction: AbsRel | δ1 | diffracting, --diffraction on: AbsRel | δ1 | × none | "
          "--diffraction off: AbsRel | δ1 | flat plane | classic DfD |\n"
          "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")  # fmt: skip
    sim = sample_sim_scene()
    with tempfile.TemporaryDirectory() as tmp:
        for bracket in brackets:
            label = "-".join(f"{n:g}" for n in bracket)
            runs = {}
            for diffracts in (False, True):
                folder = Path(tmp) / f"{label}-{diffracts}"
                scene = read_scene(capture(sim, folder, RIG_PITCH_M, bracket, BodyModel(diffraction=diffracts)))
                for mode in ("on", "off") if diffracts else ("auto",):
                    runs[diffracts, mode], _ = scores(scene, SolveRequest(SolveOptions(diffraction=mode)))
            none, on, off = runs[False, "auto"], runs[True, "on"], runs[True, "off"]
            ratio = on["AbsRel"] / none["AbsRel"]
            verdict = " (floor missed)" if bracket == (22.0, 8.0) and ratio > 1.15 else ""
            print(f"| {', '.join(f'f/{n:g}' for n in bracket)} | {none['AbsRel']:.3f} | {none['δ1']:.3f} | "
                  f"{on['AbsRel']:.3f} | {on['δ1']:.3f} | {ratio:.2f}×{verdict} | {off['AbsRel']:.3f} | "
                  f"{off['δ1']:.3f} | {on['flat']:.3f} | {on['classic']:.3f} |", flush=True)  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bodies", action="store_true", help="instead: dfd_bench's frames, ideal and DSLR body")
    parser.add_argument("--diffraction", action="store_true", help="instead: brackets at 12.82 µm, with diffraction")
    args = parser.parse_args()
    if args.bodies:
        bodies()
        return
    if args.diffraction:
        diffraction()
        return
    with tempfile.TemporaryDirectory() as tmp:
        scene = read_scene(capture(sample_sim_scene(), Path(tmp) / "tum", None))
        user_check(scene)
        estimate_sweep(scene)
        timing(scene)


if __name__ == "__main__":
    main()
