"""The weight-free default solve's speed as a user meets it: ``depth-server solve`` timed as a whole process, from
its start to its last line, with its own accounting (solve.json's timings) and its peak resident memory.

Scenes: the demo scene (the shipped TUM frame captured by the simulated DSLR at f/22 + f/8 + f/4, 640×480, with its
RealSense depth), and the same frame upscaled to each larger size asked for (``simulate --color/--depth`` with the
focal length in pixels scaled alike, so the same scene in more pixels). Each size is solved scored (with the
reference depth) and unscored (without it). ``--baseline REF`` runs the same commands from a checkout of REF (a git
worktree, its gRPC code generated) in the same run, interleaved, and prints the ratios: on a noisy machine the
ratio is the figure that counts. ``--variant FLAGS`` runs this tree with other solve flags beside (a scored
solve prints its AbsRel and RMSE, so what a flag costs in accuracy shows beside its time). ``--device cuda``
solves on a GPU (the time at 2808×1872 is what ``bench/gpu_check.sh`` prints). ``--cancel-after S…`` instead
cancels a scored solve S seconds in (as a cancelled job's ``should_stop`` does) and prints how soon it stopped.

    python -m bench.solve_speed                                  # 640×480 and 1126×750, this tree only
    python -m bench.solve_speed --baseline f2c32d3 --repeats 3   # beside an earlier commit
    python -m bench.solve_speed --sizes 2808x1872 --device cuda  # a full working frame on a GPU
    python -m bench.solve_speed --sizes 2808x1872 --variant '--dfd-coarse-to-fine off' --unscored no
    python -m bench.solve_speed --sizes 2808x1872 --cancel-after 20 40 70   # how soon a cancel stops it
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

from defocus_common.sample import sample_dir

ROOT = Path(__file__).resolve().parents[1]
DEMO_SIZE = (640, 480)
TUM_FX = 525.0


def make_scene(folder: Path, size: tuple[int, int], scored: bool) -> Path:
    """The demo scene at ``size`` (width, height): the shipped frame, upscaled where larger, captured by the
    simulated DSLR at f/22 + f/8 + f/4 (without its RealSense depth where not ``scored``)."""
    out = folder / f"scene-{size[0]}x{size[1]}-{'scored' if scored else 'unscored'}"
    flags = [] if scored else ["--no-realsense"]
    if size != DEMO_SIZE:
        scale = size[0] / DEMO_SIZE[0]
        color = Image.open(sample_dir() / "color.png").convert("RGB").resize(size, Image.Resampling.LANCZOS)
        depth_mm = np.asarray(Image.open(sample_dir() / "depth.png"), dtype=np.float32) / 5.0  # TUM: 5000 per m
        depth = Image.fromarray(depth_mm).resize(size, Image.Resampling.NEAREST)  # 0 stays "no depth"
        color.save(folder / "color.png")
        Image.fromarray(np.asarray(depth).round().astype(np.uint16)).save(folder / "depth.png")
        flags += ["--color", str(folder / "color.png"), "--depth", str(folder / "depth.png"), "--depth-scale",
                  "1000", "--fx", str(TUM_FX * scale), "--max-megapixels", "64"]  # fmt: skip
    subprocess.run([sys.executable, "-m", "capture_agent.cli", "simulate", "-o", str(out), *flags], check=True,
                   capture_output=True)  # fmt: skip
    return out


def baseline_tree(ref: str, folder: Path) -> Path:
    """A checkout of ``ref`` with its gRPC code generated: what ``--baseline`` runs."""
    tree = folder / f"baseline-{ref}"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), ref], check=True,
                   capture_output=True)  # fmt: skip
    subprocess.run([sys.executable, "proto/generate.py"], cwd=tree, check=True, capture_output=True)
    return tree


def timed_solve(tree: Path, scene: Path, out: Path, device: str, flags: list[str]) -> dict[str, float]:
    """``depth-server solve`` (with ``flags``) of ``tree``'s code: wall seconds from process start to exit,
    solve.json's own total and its stages, the process's peak RSS (MB, from its own resource usage), and where the
    scene is scored the depth's AbsRel and RMSE (m)."""
    env = dict(os.environ, PYTHONPATH=f"{tree}{os.pathsep}{tree / 'proto'}")  # its own code, gRPC code included
    with tempfile.TemporaryFile() as err:
        start = time.perf_counter()
        proc = subprocess.Popen([sys.executable, "-m", "depth_server.cli", "solve", str(scene), "-o", str(out),
                                 "--device", device, *flags], cwd=tree, env=env, stdout=subprocess.DEVNULL,
                                stderr=err)  # fmt: skip
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            err.seek(0)
            raise RuntimeError(f"depth-server solve failed in {tree}: {err.read().decode()[-2000:]}")
    timings = json.loads((out / "solve.json").read_text())["timings"]
    scores = {}
    if (out / "metrics.json").exists():
        metrics = json.loads((out / "metrics.json").read_text())
        scores = {"abs_rel": metrics["abs_rel"], "rmse_m": metrics["rmse_m"]}
    shutil.rmtree(out)
    return {"wall_s": wall, "peak_mb": usage.ru_maxrss / 1024, **timings, **scores}


def cancel_latency(scene: Path, after_s: float, device: str) -> tuple[float, str]:
    """Seconds from a cancel (``should_stop`` turning True ``after_s`` into the solve, in this process) to the solve
    returning stopped, and the last progress report before it (stage, step of steps)."""
    from defocus_common.scene import read_scene
    from depth_server.solver.scene_solve import solve_scene

    asked: list[float] = []
    stages = ["no progress yet"]
    timer = threading.Timer(after_s, lambda: asked.append(time.perf_counter()))
    timer.start()
    try:
        solved = solve_scene(read_scene(scene), device=device, should_stop=lambda: bool(asked),
                             progress=lambda p: stages.append(f"{p.stage} {p.iteration}/{p.iterations}"))  # fmt: skip
    finally:
        timer.cancel()
    if not solved.result.stopped or not asked:
        raise RuntimeError(f"the solve of {scene} ended before the cancel at {after_s} s")
    return time.perf_counter() - asked[0], stages[-1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["640x480", "1126x750"], help="WIDTHxHEIGHT, each")
    parser.add_argument("--baseline", metavar="REF", help="also run this git commit's code, interleaved")
    parser.add_argument("--repeats", type=int, default=1, help="runs of each case (the median is printed)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variant", action="append", default=[], metavar="FLAGS",
                        help="also run this tree with these solve flags, e.g. '--dfd-coarse-to-fine off'")  # fmt: skip
    parser.add_argument("--unscored", choices=("yes", "no"), default="yes", help="solve each size unscored too")
    parser.add_argument("--cancel-after", nargs="+", type=float, metavar="S",
                        help="instead: cancel this tree's scored solve of each size this many seconds in, each, and "
                        "print how long it took to stop")  # fmt: skip
    args = parser.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        if args.cancel_after:
            for size in sizes:
                scene = make_scene(folder, size, True)
                for after in args.cancel_after:
                    latency, stage = cancel_latency(scene, after, args.device)
                    print(f"{size[0]}×{size[1]}: cancelled {after:g} s in ({stage}), stopped {latency:.3f} s later",
                          flush=True)  # fmt: skip
            return
        trees: dict[str, tuple[Path, list[str]]] = {"this tree": (ROOT, [])}
        for flags in args.variant:
            trees[flags] = (ROOT, flags.split())
        if args.baseline:
            trees[args.baseline] = (baseline_tree(args.baseline, folder), [])
        try:
            print(f"weight-free default solve, {args.device}, median of {args.repeats}; cpu count {os.cpu_count()}")
            print(f"{'size':>10} {'scored':>6} {'code':>24} {'wall s':>7} {'solve s':>7} {'cost vol':>8} "
                  f"{'classic':>7} {'writing':>7} {'peak MB':>8} {'AbsRel':>7} {'RMSE m':>7}")  # fmt: skip
            for size in sizes:
                for scored in (True, False) if args.unscored == "yes" else (True,):
                    scene = make_scene(folder, size, scored)
                    runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
                    for _ in range(args.repeats):
                        for name, (tree, flags) in trees.items():
                            runs[name].append(timed_solve(tree, scene, folder / "out", args.device, flags))
                    medians = {name: {k: statistics.median(r.get(k, 0.0) for r in rs) for k in rs[0]}
                               for name, rs in runs.items()}  # fmt: skip
                    for name, m in medians.items():
                        accuracy = f"{m['abs_rel']:>7.4f} {m['rmse_m']:>7.4f}" if "abs_rel" in m else ""
                        print(f"{size[0]:>5}×{size[1]:<4} {'yes' if scored else 'no':>6} {name[:24]:>24} "
                              f"{m['wall_s']:>7.2f} {m['total_s']:>7.2f} {m.get('cost_volume_s', 0):>8.2f} "
                              f"{m.get('classic_dfd_s', 0):>7.2f} {m.get('writing_s', 0):>7.2f} "
                              f"{m['peak_mb']:>8.0f} {accuracy}", flush=True)  # fmt: skip
                    if args.baseline:
                        now, then = medians["this tree"], medians[args.baseline]
                        print(f"{'':>10} {'':>6} {'ratio':>24} {now['wall_s'] / then['wall_s']:>7.2f} "
                              f"{now['total_s'] / then['total_s']:>7.2f}")  # fmt: skip
        finally:
            if args.baseline:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(trees[args.baseline][0])],
                               capture_output=True)  # fmt: skip


if __name__ == "__main__":
    main()
