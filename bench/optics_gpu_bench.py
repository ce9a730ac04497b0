"""render_defocus on the GPU: Triton kernels vs the PyTorch path vs the unfold baseline, forward + backward.

750×1126×3, depth spanning 0.3–3.8 m (the shipped TUM depth, rescaled and upsampled), the paper's
lens at f/8 (CoC up to 21.7 px), max_window 21 and 63. Median of ≥ 20 timed passes after warm-up,
CUDA events; peak memory above what the inputs occupy; Triton checked against the PyTorch path.

    python -m bench.optics_gpu_bench             # on a CUDA machine, from the repository root
    python -m bench.optics_gpu_bench --dry-run   # CPU, TRITON_INTERPRET=1, a tiny frame: checks the script
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

if "--dry-run" in sys.argv:
    os.environ["TRITON_INTERPRET"] = "1"  # before triton defines the kernels

import torch

from bench.sample_inputs import paper_range_sample
from bench.unfold_baseline import unfold_disc_blur
from defocus_common.lens import PAPER_LENS
from depth_server.optics import coc_diameter_px, render_defocus


def inputs(height: int, width: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    image, depth = paper_range_sample(height, width, device)
    return image.requires_grad_(True), depth.requires_grad_(True), torch.rand_like(image)


def step(method: str, x, d, grad, window):
    """One forward + backward on the leaf inputs ``x`` and ``d``; returns output and both gradients."""
    x.grad = d.grad = None
    if method == "unfold":
        out = unfold_disc_blur(x, coc_diameter_px(d, PAPER_LENS).clamp(max=float(window)), window)
    else:
        out = render_defocus(x, d, PAPER_LENS, max_window=window, backend=method)
    out.backward(grad)
    return out.detach(), x.grad, d.grad


def timed(method, image, depth, grad, window, repeats, warmup) -> dict:
    device = image.device
    try:
        for _ in range(warmup):
            step(method, image, depth, grad, window)
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        times = []
        for _ in range(repeats):
            if device.type == "cuda":
                start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                start.record()
                step(method, image, depth, grad, window)
                end.record()
                torch.cuda.synchronize()
                times.append(start.elapsed_time(end) / 1000)
            else:
                import time

                t0 = time.perf_counter()
                step(method, image, depth, grad, window)
                times.append(time.perf_counter() - t0)
        peak = (torch.cuda.max_memory_allocated() - base) / 2**20 if device.type == "cuda" else float("nan")
        return {"s": statistics.median(times), "peak_mib": peak}
    except torch.cuda.OutOfMemoryError:
        return {"error": "cannot allocate (out of GPU memory)"}
    finally:
        if device.type == "cuda":
            torch.cuda.empty_cache()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dry-run", action="store_true")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    args = parser.parse_args()
    device = torch.device("cpu" if args.dry_run else "cuda")
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("optics_gpu_bench: no CUDA GPU here; use --dry-run to check the script on the CPU")
    size, repeats, warmup = ((12, 20), 1, 0) if args.dry_run else ((750, 1126), args.repeats, args.warmup)
    image, depth, grad = inputs(*size, device)
    # Peak memory is what one pass allocates beyond the inputs and the upstream gradient, output and
    # both gradients included.
    input_mib = (image.numel() + depth.numel()) * 4 / 2**20
    name = torch.cuda.get_device_name() if device.type == "cuda" else "CPU (dry run, interpreter)"
    print(
        f"{name}; {size[0]}×{size[1]}×3 fp32, depth 0.3–3.8 m, f/8 (max CoC "
        f"{float(coc_diameter_px(depth.min(), PAPER_LENS)):.1f} px); inputs {input_mib:.1f} MiB"
    )
    print(f"{'K':>3} {'method':>7} {'fwd+bwd s':>10} {'peak MiB':>9} {'× inputs':>8}  note")
    for window in (21, 63):
        rows = {m: timed(m, image, depth, grad, window, repeats, warmup) for m in ("triton", "torch", "unfold")}
        for method, r in rows.items():
            if "error" in r:
                print(f"{window:>3} {method:>7} {'-':>10} {'-':>9} {'-':>8}  {r['error']}")
            else:
                print(
                    f"{window:>3} {method:>7} {r['s']:>10.4f} {r['peak_mib']:>9.1f} {r['peak_mib'] / input_mib:>8.2f}"
                )
        ours = [t.clone() for t in step("triton", image, depth, grad, window)]
        ref = step("torch", image, depth, grad, window)
        errors = [float((a - b).norm() / b.norm()) for a, b in zip(ours, ref, strict=True)]
        print(
            f"    triton vs torch, ‖Δ‖/‖ref‖: out {errors[0]:.1e}, grad image {errors[1]:.1e}, "
            f"grad depth {errors[2]:.1e}"
        )
        for method in ("torch", "unfold"):
            if "error" not in rows[method] and "error" not in rows["triton"]:
                print(f"    {method} / triton: {rows[method]['s'] / rows['triton']['s']:.1f}× the time")


if __name__ == "__main__":
    main()
