"""Forward + backward time and peak memory of ``render_defocus`` against the unfold baseline (CPU).

Every measurement runs in a fresh child process. Time: both methods in one child, their forward+backward passes
(gradients for both the image and the depth) interleaved, the order alternating each round, so that load on
the machine falls on both; the minimum and the median of each, and their ratios. Memory: a child per method,
with glibc's mmap threshold
lowered so that freed tensors go back to the kernel and resident memory follows live memory; the
operator's own peak is the peak RSS during one pass minus what was resident before it (inputs) and
minus its outputs (blurred image and both gradients), also printed as a multiple of the image's size.

    python bench/optics_bench.py            # 256×384 and 750×1126, windows 21 and 63
    python bench/optics_bench.py --quick    # 128×192, window 21 only
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MEMORY_LIMIT_FRACTION = 0.85  # of physical memory: each child's address-space limit
METHODS = ("render_defocus", "unfold")


def _status_bytes(field: str) -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith(field + ":"):
                return int(line.split()[1]) * 1024
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak_rss() -> None:
    """Set the process's peak RSS (VmHWM) back to its current RSS (Linux ≥ 4.0)."""
    with open("/proc/self/clear_refs", "w") as clear_refs:
        clear_refs.write("5")


def _setup(height: int, width: int, window: int):
    """The inputs of one case, and a forward+backward pass of a method over them (returns its output bytes)."""
    import torch

    from bench.unfold_baseline import unfold_disc_blur
    from defocus_common.lens import PAPER_LENS
    from depth_server.optics import coc_diameter_px, render_defocus

    torch.manual_seed(0)
    # Depth spans 0.3–3.8 m; the f-number is chosen so that the CoC at 0.3 m just fills the window.
    unit = PAPER_LENS.with_f_number(1.0)
    lens = unit.with_f_number(float(coc_diameter_px(torch.tensor(0.3, dtype=torch.float64), unit)) / (window - 0.01))
    image = torch.rand(1, 3, height, width, requires_grad=True)
    depth = (0.3 + 3.5 * torch.rand(1, 1, height, width)).requires_grad_(True)
    grad_out = torch.rand(1, 3, height, width)

    def step(method: str, x: torch.Tensor, d: torch.Tensor, g: torch.Tensor) -> int:
        x.grad = d.grad = None
        if method == "render_defocus":
            y = render_defocus(x, d, lens, max_window=window)
        else:
            y = unfold_disc_blur(x, coc_diameter_px(d, lens), window)
        y.backward(g)
        return sum(t.numel() * t.element_size() for t in (y, x.grad, d.grad))

    def warm_up(method: str) -> None:
        """One pass on a small crop with the same depth range (so the same window): one-time allocations (thread
        pools, the offset table) are not counted."""
        crop = (..., slice(0, 48), slice(0, 48))
        depth_crop = depth.detach()[crop].clone()
        depth_crop[0, 0, 0, :2] = torch.stack([depth.detach().min(), depth.detach().max()])
        step(method, image.detach()[crop].clone().requires_grad_(True), depth_crop.requires_grad_(True), grad_out[crop])

    facts = {"image_bytes": image.numel() * image.element_size(),
             "max_coc_px": float(coc_diameter_px(depth.detach().min(), lens))}  # fmt: skip
    return (lambda method: step(method, image, depth, grad_out)), warm_up, facts


def time_case(methods: list[str], height: int, width: int, window: int, rounds: int) -> dict:
    """Inside the child: ``rounds`` forward+backward passes of each method, interleaved (the order alternating
    each round), so that a load that comes and goes falls on both; every pass's seconds."""
    run, warm_up, facts = _setup(height, width, window)
    for method in methods:
        warm_up(method)
    gc.collect()
    out = {m: {"times": [], **facts} for m in methods}
    for r in range(rounds):
        for method in methods if r % 2 == 0 else methods[::-1]:
            if "error" in out[method]:
                continue
            try:
                start = time.perf_counter()
                run(method)
                out[method]["times"].append(time.perf_counter() - start)
            except (RuntimeError, MemoryError) as error:
                out[method]["error"] = f"cannot allocate: {str(error).splitlines()[0][:120]}"
            gc.collect()
    return out


def memory_case(method: str, height: int, width: int, window: int) -> dict:
    """Inside the child: the method's own peak over one pass (peak RSS less the inputs and the outputs)."""
    run, warm_up, facts = _setup(height, width, window)
    warm_up(method)
    gc.collect()
    _reset_peak_rss()
    before = _status_bytes("VmRSS")
    try:
        output_bytes = run(method)
    except (RuntimeError, MemoryError) as error:
        return {"error": f"cannot allocate: {str(error).splitlines()[0][:120]}"}
    return {"own_peak_bytes": max(_status_bytes("VmHWM") - before - output_bytes, 0), **facts}


def _child(kind: str, methods: list[str], height: int, width: int, window: int, rounds: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if kind == "memory":
        env["MALLOC_MMAP_THRESHOLD_"] = "65536"
    limit = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") * MEMORY_LIMIT_FRACTION)
    proc = subprocess.run(
        [sys.executable, __file__, "--child", kind, ",".join(methods), str(height), str(width), str(window),
         str(rounds)],
        capture_output=True,
        text=True,
        env=env,
        preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_AS, (limit, limit)),
    )  # fmt: skip
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        return {"error": f"child exited {proc.returncode}: {tail[:160]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def measure(methods: list[str], height: int, width: int, window: int, rounds: int) -> dict[str, dict]:
    """Times of the methods interleaved in one child; each method's memory in a child of its own."""
    timed = _child("time", methods, height, width, window, rounds)
    if "error" in timed:
        return {m: timed for m in methods}
    out = {}
    for method in methods:
        result = timed[method]
        if "error" not in result:
            memory = _child("memory", [method], height, width, window, 1)
            result = memory if "error" in memory else dict(result, own_peak_bytes=memory["own_peak_bytes"])
        out[method] = result
    return out


def estimated_baseline_bytes(height: int, width: int, window: int) -> int:
    """Rough peak of the unfold baseline: four B·C·K²·H·W float32 intermediates."""
    return 4 * 3 * window * window * height * width * 4


def _row(size: str, window: int, method: str, result: dict) -> str:
    if "error" in result:
        return f"{size:>10} {window:>3} {method:>15} {'-':>9} {'-':>9} {'-':>10} {'-':>8}  {result['error']}"
    peak, times = result["own_peak_bytes"], result["times"]
    return (
        f"{size:>10} {window:>3} {method:>15} {min(times):>9.3f} {statistics.median(times):>9.3f} "
        f"{peak / 2**20:>8.0f}MB {peak / result['image_bytes']:>8.2f}  {len(times)} passes, max CoC "
        f"{result['max_coc_px']:.1f} px"
    )


def main() -> None:
    started = time.perf_counter()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="one small case only")
    parser.add_argument("--rounds", type=int, help="passes of each method, interleaved (default 5 quick, 3 else)")
    parser.add_argument("--child", nargs=6, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        kind, methods, h, w, k, rounds = args.child
        if kind == "time":
            print(json.dumps(time_case(methods.split(","), int(h), int(w), int(k), int(rounds))))
        else:
            print(json.dumps(memory_case(methods, int(h), int(w), int(k))))
        return

    import torch

    rounds = args.rounds or (5 if args.quick else 3)
    sizes = [(128, 192)] if args.quick else [(256, 384), (750, 1126)]
    windows = [21] if args.quick else [21, 63]
    memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores, "
        f"{memory / 2**30:.1f} GiB, load average {os.getloadavg()[0]:.1f}; forward+backward wrt image and depth, "
        f"float32, batch 1, 3 channels; {rounds} passes of each method, interleaved"
    )
    header = f"{'size':>10} {'K':>3} {'method':>15} {'min s':>9} {'median s':>9} {'own peak':>10} {'× image':>8}  note"
    print(header + "\n" + "-" * len(header), flush=True)
    for h, w in sizes:
        for k in windows:
            need = estimated_baseline_bytes(h, w, k)
            methods = list(METHODS)
            if need > MEMORY_LIMIT_FRACTION * memory:
                methods.remove("unfold")
            results = measure(methods, h, w, k, rounds)
            results.setdefault("unfold", {"error": f"skipped: needs about {need / 2**30:.0f} GiB"})
            for method in METHODS:
                print(_row(f"{h}x{w}", k, method, results[method]), flush=True)
            ours, base = results["render_defocus"], results["unfold"]
            if "error" not in ours and "error" not in base:
                fastest = min(base["times"]) / min(ours["times"])
                typical = statistics.median(base["times"]) / statistics.median(ours["times"])
                print(
                    f"{'':>10} {'':>3} {'ratio':>15} {fastest:>8.1f}x {typical:>8.1f}x "
                    f"{base['own_peak_bytes'] / max(ours['own_peak_bytes'], 1):>9.1f}x  unfold / render_defocus "
                    "(min, median, peak)",
                    flush=True,
                )
    print(f"wall time {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
