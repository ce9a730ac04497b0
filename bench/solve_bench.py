"""Seconds per solver iteration with prior ``none`` (its ``--dfd-refine`` steps) on the CPU, against the forward
model's own cost.

The baseline, run in the same process on the same inputs, is one forward + backward of
``render_defocus`` alone (the floor an iteration cannot go below); the ratio shows what the
solver adds (prior, loss, optimiser). Also prints the process's peak RSS.

    python bench/solve_bench.py                 # 256×384 at f/8, depth field within 1.49–3.5 m
    python bench/solve_bench.py --size 750 1126
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time

import torch

from defocus_common.lens import PAPER_LENS
from defocus_common.solve_options import SolveOptions
from depth_server.optics import render_defocus
from depth_server.prior import SmoothDepthPrior
from depth_server.solver.frames import BlurredFrame
from depth_server.solver.solve import solve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=[256, 384], metavar=("H", "W"))
    parser.add_argument("--iterations", type=int, default=30)
    args = parser.parse_args()
    h, w = args.size
    torch.manual_seed(0)
    aif = torch.rand(1, 3, h, w)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    depth = (1.6 + 1.5 * (0.5 + 0.5 * torch.sin(6 * xx) * torch.cos(4 * yy)))[None, None]
    with torch.no_grad():
        blurred = render_defocus(aif, depth, PAPER_LENS)

    times = []
    for _ in range(5):
        d = depth.clone().requires_grad_(True)
        start = time.perf_counter()
        render_defocus(aif, d, PAPER_LENS).backward(torch.ones_like(aif))
        times.append(time.perf_counter() - start)
    forward_backward = statistics.median(times)

    # prior none's iterations are its refinement of the cost volume's depth (--dfd-refine), run to the end
    options = SolveOptions(iterations=args.iterations, dfd_refine=True, early_stop_patience=10**6)
    result = solve(aif, [BlurredFrame(blurred, PAPER_LENS)], SmoothDepthPrior(h, w), options)
    per_iteration = result.timings["per_iteration_s"]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads; {h}×{w}, f/8, prior none, {args.iterations} its"
    )
    print(f"render_defocus forward+backward : {forward_backward:.4f} s")
    print(f"cost volume (the setup)         : {result.prior['cost_volume']['seconds']:.2f} s")
    ratio = per_iteration / forward_backward
    print(f"solver iteration                : {per_iteration:.4f} s  ({ratio:.2f}× the forward model)")
    print(f"200 iterations (paper's count)  : {200 * per_iteration:.1f} s")
    print(f"peak RSS of this process        : {peak:.0f} MiB")


if __name__ == "__main__":
    main()
