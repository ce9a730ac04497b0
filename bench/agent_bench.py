"""Capture-agent cost on a six-frame bracket at the paper's working resolution (1126×750).

The simulated DSLR (sensor 2252×1500 RGGB) takes f/22 plus f/16, 13, 11, 8, 4 — the paper's bracket.
Its DNG files are made before timing (the simulator's rendering is not the agent's cost); the camera
then hands each over after its exposure plus ``--latency`` seconds (mirror, readout, USB transfer of a
real body), so "camera time" is what a camera would take. The simulated RealSense averages 60 frames
meanwhile. Prints, from one run in this process:

- camera time (the sum of the capture calls), RealSense time, and the whole capture, decode,
  normalise and spool write; the pipeline overhead is (whole − device time) / device time, device
  time being the longer of the two devices' (they run side by side);
- the agent's peak memory: peak RSS during the capture minus the RSS just before it (which holds the
  camera's files), sampled every 5 ms.

    python -m bench.agent_bench [--latency 0.5] [--size 1126x750]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from capture_agent.bracket import plan_bracket
from capture_agent.camera.base import Exposure, Shot
from capture_agent.capture import capture_scene
from capture_agent.rig import BracketConfig
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.sim.scene import make_sim_scene
from capture_agent.spool import Spool
from defocus_common.scene import read_scene

PAPER_BRACKET = (22.0, 16.0, 13.0, 11.0, 8.0, 4.0)


def rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class PeakRss:
    """Samples RSS in a thread between start() and stop()."""

    def __init__(self, period_s: float = 0.005) -> None:
        self.period_s, self.peak, self._stop = period_s, 0, threading.Event()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, rss_bytes())
            time.sleep(self.period_s)

    def __enter__(self) -> PeakRss:
        self.peak = rss_bytes()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, rss_bytes())


def bench_scene(width: int, height: int):
    rng = np.random.default_rng(0)
    texture = rng.uniform(0.05, 0.8, (height // 8 + 1, width // 8 + 1, 3)).astype(np.float32)
    rgb = np.kron(texture, np.ones((8, 8, 1), np.float32))[:height, :width]
    depth = np.linspace(1.5, 3.5, width, dtype=np.float32)[None].repeat(height, 0)
    # fx for a 50 mm lens at the paper's 32 µm working pitch
    return make_sim_scene(rgb, depth, fx=0.05 / 32e-6)


class ReplayRealSense:
    """The simulated RealSense, paced like the device (frames at ``fps``), replaying a few noise draws:
    a real SDK hands frames over at 30 fps and costs the agent next to nothing to produce them."""

    def __init__(self, simulated, fps: float, draws: int = 4) -> None:
        self._simulated, self._period = simulated, 1.0 / fps
        self._frames = list(simulated.depth_frames(draws))

    def start(self):
        return self._simulated.start()

    def depth_frames(self, count: int):
        start = time.perf_counter()
        for i in range(count):
            time.sleep(max(0.0, start + (i + 1) * self._period - time.perf_counter()))
            yield self._frames[i % len(self._frames)]
        self.seconds = time.perf_counter() - start

    def color_image(self):
        return self._simulated.color_image()

    def stop(self) -> None:
        self._simulated.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--latency", type=float, default=0.5, help="seconds a capture takes beyond its exposure")
    parser.add_argument("--size", default="1126x750", help="working resolution WIDTHxHEIGHT")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    scene = bench_scene(width, height)
    bracket = BracketConfig(100.0, PAPER_BRACKET, 22.0, 0.25, None)
    camera, depth, settings = simulated_rig_for_scene(scene, 0.05, 0.8, bracket, latency_s=args.latency)
    t = time.perf_counter()
    files = {}
    for frame in plan_bracket(bracket, camera.choices()):
        exposure = Exposure(frame.f_number, frame.exposure_s, frame.iso)
        files[frame.f_number] = Shot(camera.dng(exposure), f"IMG_{len(files):04d}.DNG", exposure)
    print(f"simulator: made {len(files)} DNG files of a {width}×{height} scene in {time.perf_counter() - t:.1f} s")

    durations: list[float] = []
    ends: list[float] = []
    current: list[Exposure] = []
    set_exposure = camera.set_exposure

    def remember(exposure):
        current[:] = [set_exposure(exposure)]
        return current[0]

    def replay() -> Shot:
        start = time.perf_counter()
        time.sleep(current[0].exposure_s + args.latency)
        durations.append(time.perf_counter() - start)
        ends.append(time.perf_counter())
        return files[current[0].f_number]

    camera.set_exposure, camera.capture = remember, replay
    depth = ReplayRealSense(depth, fps=30.0)
    with tempfile.TemporaryDirectory() as tmp:
        spool = Spool(Path(tmp) / "spool")
        before = rss_bytes()
        with PeakRss() as peak:
            start = time.perf_counter()
            report = capture_scene(camera, depth, settings, spool, "bench")
            whole = time.perf_counter() - start
        raw_mb = sum(p.stat().st_size for p in (report.scene_dir / "raw").glob("*.dng")) / 2**20
        exposures = sum(f.exposure_s for f in read_scene(report.scene_dir, mmap=True, values=False).info.frames)
    camera_time = sum(durations)
    print(f"bracket: {len(durations)} frames, {raw_mb:.0f} MB of DNG, sensor {2 * width}×{2 * height}")
    print(f"camera time {camera_time:.2f} s (exposures {exposures:.2f} s "
          f"+ {args.latency:g} s latency each); whole capture {whole:.2f} s")  # fmt: skip
    device_time = max(camera_time, depth.seconds)
    print(f"RealSense: 60 frames at 30 fps in {depth.seconds:.2f} s, beside the DSLR; device time {device_time:.2f} s")
    print(f"pipeline overhead: {100 * (whole - device_time) / device_time:.1f} % of device time; "
          f"after the last frame {whole - (ends[-1] - start):.2f} s to decode it and write the scene")  # fmt: skip
    print(f"agent peak memory: {(peak.peak - before) / 2**20:.0f} MiB above the {before / 2**20:.0f} MiB "
          f"before the capture (process peak {peak.peak / 2**20:.0f} MiB)")  # fmt: skip


if __name__ == "__main__":
    main()
