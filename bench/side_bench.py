"""Both sides of focus: scenes that straddle the focus distance, solved with a focus-stepped frame.

Each scene is rendered by the simulator's thin-lens defocus (f/22 AIF, f/8, f/4, sensor-like noise of σ 0.002) and
once more at f/4 focused ``--step`` diopters nearer, then solved weight-free four ways in one run: the default
(``--side auto``: the step fitted from the images, each pixel's side chosen), ``--side far`` and ``--side near``
without the extra frame, and an oracle side map (each pixel taken from the one-sided solve of its true side).
Beside them the flat plane at the true median depth. Scenes: the TUM frame's own depth focused at 2.4 m at 32 µm,
a textured slant from 1.2 to 5 m focused at 2.2 m, a step 1.5 | 3.5 m focused at 2.3 m. Per scene: AbsRel of
each, the fitted Δ against the true one, and where the widest frame's CoC is ≥ 2 px and the confidence is not low
(above its 10th percentile), the share of pixels whose depth lies on the right side; the time of each solve, and
its FFT work (the pixels the cross residual inverse-transforms over the solve: on a machine whose speed drifts, the
ratio of the default's to ``--side far``'s is the figure that does not).

``--warning`` instead solves twelve scenes with the bracket alone (the three above, a vertical slant through the
focus, and eight that lie on one side of it) and prints whether each got the warning that the scene probably
straddles the focus (:mod:`depth_server.solver.straddle`).

    python -m bench.side_bench [--step 0.2]   # from the repository root; about 8 min on 2 cores
    python -m bench.side_bench --size 1600x1200   # the same field of view at a working frame's pitch; about 20 min
    python -m bench.side_bench --warning      # about 1 min
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import torch

from capture_agent.sim.optics import render_defocus
from capture_agent.sim.scene import sample_sim_scene
from defocus_common.lens import ThinLens
from defocus_common.solve_options import SolveOptions
from depth_server.optics.cross_residual import CrossResidual
from depth_server.prior import SmoothDepthPrior
from depth_server.solver.focus_step import SIDE_UNDECIDED, stepped_lens
from depth_server.solver.frames import BlurredFrame
from depth_server.solver.solve import solve

PITCH_M, BORDER, NOISE = 32e-6, 16, 0.002


def scenes() -> dict[str, tuple[np.ndarray, np.ndarray, float]]:
    """name: (radiance [H, W, 3], depth [H, W] m, focus distance m)."""
    tum = sample_sim_scene()
    h, w = tum.depth_m.shape
    slant = np.tile(np.linspace(1.2, 5.0, w, dtype=np.float32), (h, 1))
    step = np.where(np.arange(w)[None, :] < w // 2, 1.5, 3.5).repeat(h, 0).astype(np.float32)
    return {
        "TUM depth, focus 2.4 m": (tum.radiance, tum.depth_m, 2.4),
        "slant 1.2–5 m, focus 2.2 m": (tum.radiance, slant, 2.2),
        "step 1.5 | 3.5 m, focus 2.3 m": (tum.radiance, step, 2.3),
    }


def renderer(radiance: np.ndarray, depth: np.ndarray, seed: int = 0) -> Callable[[ThinLens], torch.Tensor]:
    """frame(lens): the scene rendered through ``lens`` by the simulator's defocus, with noise of σ NOISE, as
    [1, 3, H, W] (each call draws fresh noise from one seeded generator)."""
    rng = np.random.default_rng(seed)

    def frame(optics: ThinLens) -> torch.Tensor:
        image = render_defocus(radiance, depth, optics) + rng.normal(0.0, NOISE, radiance.shape)
        return torch.from_numpy(np.ascontiguousarray(image, np.float32)).permute(2, 0, 1)[None]

    return frame


@contextlib.contextmanager
def fft_work() -> Iterator[list[int]]:
    """[pixels]: what every cross residual computed within inverse-transforms (its output's elements, the channels
    and the batch counted), summed: the solve's dominant work, whatever the machine's speed."""
    counted = [0]
    transform = CrossResidual.__call__

    def call(self: CrossResidual, *args: object) -> torch.Tensor:
        out = transform(self, *args)  # type: ignore[arg-type]
        counted[0] += out.numel()
        return out

    CrossResidual.__call__ = call  # type: ignore[method-assign]
    try:
        yield counted
    finally:
        CrossResidual.__call__ = transform  # type: ignore[method-assign]


def abs_rel(pred: np.ndarray, truth: np.ndarray) -> float:
    inner = (slice(BORDER, -BORDER), slice(BORDER, -BORDER))
    return float(np.mean(np.abs(pred[inner] - truth[inner]) / truth[inner]))


def resized(radiance: np.ndarray, depth: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """The scene at ``width``×``height``: radiance by bicubic interpolation (clipped at 0), depth by the nearest
    pixel (an edge stays a step)."""
    radiance = cv2.resize(radiance, (width, height), interpolation=cv2.INTER_CUBIC).clip(0.0, None)
    return radiance, cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST)


def run(name: str, radiance: np.ndarray, depth: np.ndarray, focus: float, step_d: float, pitch_m: float = PITCH_M
        ) -> None:  # fmt: skip
    frame = renderer(radiance, depth)

    def lens(n: float, at: float = focus) -> ThinLens:
        return ThinLens(0.05, at, n, pitch_m)

    aif = frame(lens(22.0))
    bracket = [BlurredFrame(frame(lens(n)), lens(n)) for n in (8.0, 4.0)]
    stepped = BlurredFrame(frame(stepped_lens(lens(4.0), focus, step_d)), lens(4.0), focus_step="near")
    h, w = depth.shape
    solved, seconds, work = {}, {}, {}
    for label, frames, side in (("auto", [*bracket, stepped], "auto"), ("far", bracket, "far"),
                                ("near", bracket, "near")):  # fmt: skip
        start = time.perf_counter()
        with fft_work() as counted:
            solved[label] = solve(aif, frames, SmoothDepthPrior(h, w), SolveOptions(side=side), aif_lens=lens(22.0))
        seconds[label], work[label] = time.perf_counter() - start, counted[0]
    auto = solved["auto"]
    truth_near = depth < focus
    oracle = np.where(truth_near, solved["near"].depth_m, solved["far"].depth_m)
    flat = np.full_like(depth, float(np.median(depth)))
    coc = lens(4.0).coc_scale_px * np.abs(1.0 - focus / depth)
    judged = (coc >= 2.0) & (auto.confidence > np.quantile(auto.confidence, 0.1))
    inner = np.zeros_like(judged)
    inner[BORDER:-BORDER, BORDER:-BORDER] = True
    judged &= inner
    right = ((auto.depth_m < focus) == truth_near)[judged].mean()
    fit = auto.prior["focus_step"]
    undecided = float(np.mean(auto.side == SIDE_UNDECIDED))
    print(f"\n{name} ({w}×{h}; step {step_d:g} D, f/4's CoC step {fit['coc_step_px']:.2f} px)\n")
    print("| estimate | AbsRel | time (s) |\n| --- | --- | --- |")
    print(
        f"| default (`--side auto`, focus-stepped frame) | {abs_rel(auto.depth_m, depth):.3f} | {seconds['auto']:.1f} |"
    )
    print(f"| oracle side map | {abs_rel(oracle, depth):.3f} | |")
    print(f"| `--side far`, bracket alone | {abs_rel(solved['far'].depth_m, depth):.3f} | {seconds['far']:.1f} |")
    print(f"| `--side near`, bracket alone | {abs_rel(solved['near'].depth_m, depth):.3f} | {seconds['near']:.1f} |")
    print(f"| flat plane at the median depth | {abs_rel(flat, depth):.3f} | |")
    print(f"\nfitted Δ {fit['diopters']:.4f} D (true {step_d:g}, {fit['diopters'] / step_d - 1:+.1%}; "
          f"{fit['seconds']:.1f} s); side right on {right:.2%} of {judged.sum()} pixels with CoC ≥ 2 px and "
          f"confidence not low; {undecided:.1%} of all pixels undecided", flush=True)  # fmt: skip
    ratio = abs_rel(auto.depth_m, depth) / abs_rel(oracle, depth)
    print(f"the default's AbsRel {ratio:.2f}× the oracle's (floor 1.1×); its time "
          f"{seconds['auto'] / seconds['far']:.1f}× `--side far`'s (floor 1.5×); its FFT work {work['auto'] / 1e6:.0f} "
          f"against {work['far'] / 1e6:.0f} Mpx, {work['auto'] / work['far']:.2f}×", flush=True)  # fmt: skip


def warning_cases() -> list[tuple[str, np.ndarray, float, str, bool]]:
    """(name, depth [H, W] m, focus distance m, side solved, whether the scene straddles the focus)."""
    straddling = scenes()
    (_, tum, _), (_, slant, _), (_, step, _) = straddling.values()
    h, w = tum.shape
    vertical = np.tile(np.linspace(5.0, 1.2, h, dtype=np.float32)[:, None], (1, w))
    plane = np.full((h, w), 2.0, np.float32)
    return [
        *((name, depth, focus, "far", True) for name, (_, depth, focus) in straddling.items()),
        ("vertical slant 5–1.2 m, focus 2.2 m", vertical, 2.2, "far", True),
        ("TUM depth, focus 0.8 m", tum, 0.8, "far", False),
        ("TUM depth, focus 1.3 m", tum, 1.3, "far", False),
        ("TUM depth, focus 1.5 m (its nearest)", tum, 1.5, "far", False),
        ("TUM depth, focus 7.3 m (its farthest), --side near", tum, 7.3, "near", False),
        ("slant 1.2–5 m, focus 1.2 m (its nearest)", slant, 1.2, "far", False),
        ("slant 1.2–5 m, focus 1.0 m", slant, 1.0, "far", False),
        ("plane at 2 m, focus 1.0 m", plane, 1.0, "far", False),
        ("step 1.5 | 3.5 m, focus 1.5 m (its near half)", step, 1.5, "far", False),
    ]


def warnings_run() -> None:
    radiance = sample_sim_scene().radiance
    print("| scene | straddles | warned |\n| --- | --- | --- |")
    for name, depth, focus, side, straddles in warning_cases():
        frame = renderer(radiance, depth)
        lenses = [ThinLens(0.05, focus, n, PITCH_M) for n in (22.0, 8.0, 4.0)]
        aif, bracket = frame(lenses[0]), [BlurredFrame(frame(lens), lens) for lens in lenses[1:]]
        h, w = depth.shape
        result = solve(aif, bracket, SmoothDepthPrior(h, w), SolveOptions(side=side), aif_lens=lenses[0])
        said = result.warnings[0].split(": ")[1].split(" of ")[0] if result.warnings else "no"
        print(f"| {name} | {'yes' if straddles else 'no'} | {said} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=float, default=0.2, help="the focus step, diopters nearer (default 0.2)")
    parser.add_argument("--warning", action="store_true", help="the straddle warning on twelve bracket-only solves")
    parser.add_argument("--size", type=size_arg, default=None, metavar="WxH",
                        help="each scene resampled to W×H, the pitch scaled to keep the field of view (1600x1200: "
                        "12.8 µm, a 21 MP body's working frame at half its sensor)")  # fmt: skip
    args = parser.parse_args()
    if args.warning:
        return warnings_run()
    for name, (radiance, depth, focus) in scenes().items():
        pitch = PITCH_M
        if args.size is not None:
            radiance, depth = resized(radiance, depth, *args.size)
            pitch = PITCH_M * 640 / args.size[0]
        run(name, radiance, depth, focus, args.step, pitch)


def size_arg(text: str) -> tuple[int, int]:
    try:
        width, height = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must be WxH, e.g. 1600x1200, got {text!r}") from None
    if not (64 <= width <= 8192 and 64 <= height <= 8192):
        raise argparse.ArgumentTypeError(f"--size must be 64–8192 px a side, got {text!r}")
    return width, height


if __name__ == "__main__":
    main()
