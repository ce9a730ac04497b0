"""Upload throughput on loopback: DepthClient → depth-server vs a plain TCP copy of the same bytes.

A 300 MB scene (six 2504×1664 float32 RGB frames, the shipped TUM texture upsampled with sensor-like
noise) is uploaded to a real server process; the baseline sends the same zstd-encoded bytes over one
TCP socket to a receiver that writes them to disk, in the same run. Prints both throughputs, their
ratio (the service's includes verifying every array), and the server's peak RSS above its resting
RSS during the upload.

    python -m bench.upload_bench [--size H W]      # from the repository root
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from capture_agent.client import DepthClient, encode_scene
from defocus_common.energy import energy_factor
from defocus_common.sample import load_sample_scene
from defocus_common.scene import FrameInfo, LensInfo, Scene, SceneInfo, write_scene
from tests.support.server_process import ServerProcess


def big_scene(root: Path, height: int, width: int) -> Path:
    """A scene of six float32 RGB frames (f/22 AIF and f/4–f/16), the TUM texture upsampled plus noise."""
    rgb = torch.from_numpy(load_sample_scene().rgb_linear).permute(2, 0, 1)[None]
    aif = F.interpolate(rgb, (height, width), mode="bilinear", align_corners=False)[0].permute(1, 2, 0).numpy()
    rng = np.random.default_rng(0)
    frames = [FrameInfo("aif.npy", 22.0, 0.5, 100.0, "aif", 1.0)]
    arrays = {"aif.npy": np.ascontiguousarray(aif, dtype=np.float32)}
    for n in (4.0, 8.0, 11.0, 13.0, 16.0):
        t = 0.5 * (n / 22.0) ** 2
        frames.append(FrameInfo(f"f{n:g}.npy", n, t, 100.0, "blurred", energy_factor(t, n, 0.5, 22.0)))
        arrays[frames[-1].file] = np.clip(aif + rng.normal(0, 0.004, aif.shape), 0, None).astype(np.float32)
    info = SceneInfo(
        id="bench-300mb",
        name="upload bench",
        captured_at="2026-12-13T12:00:00+00:00",
        lens=LensInfo(0.05, 0.8, 6.41e-6 * 5616 / width),
        frames=tuple(frames),
    )
    return write_scene(root / "scene", Scene(info=info, frames=arrays, realsense_depth_m=None))


def _status(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(field)


def tcp_copy(payload: list[bytes], target_dir: Path) -> float:
    """Seconds to send ``payload`` over one loopback TCP connection to a receiver that writes it to disk."""
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    done = threading.Event()

    def receive():
        conn, _ = server.accept()
        with conn, open(target_dir / "tcp.bin", "wb") as out:
            while block := conn.recv(1 << 20):
                out.write(block)
            out.flush()
            os.fsync(out.fileno())
        done.set()

    thread = threading.Thread(target=receive)
    thread.start()
    start = time.perf_counter()
    with socket.create_connection(("127.0.0.1", port)) as conn:
        for data in payload:
            for offset in range(0, len(data), 1 << 20):
                conn.sendall(data[offset : offset + (1 << 20)])
    done.wait()
    elapsed = time.perf_counter() - start
    thread.join()
    server.close()
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--size", type=int, nargs=2, default=[1664, 2504], metavar=("H", "W"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=os.environ.get("BENCH_TMP")) as tmp:
        root = Path(tmp)
        scene_dir = big_scene(root, *args.size)
        raw = sum(p.stat().st_size for p in scene_dir.glob("*.npy"))
        start = time.perf_counter()
        encoded = encode_scene(scene_dir)
        encode_s = time.perf_counter() - start
        payload = [e.data for e in encoded.arrays.values()]
        wire = sum(len(p) for p in payload)
        with ServerProcess(root / "data", "--max-array-bytes", str(1 << 31)) as server:
            pid = server.proc.pid
            time.sleep(1.0)
            Path(f"/proc/{pid}/clear_refs").write_text("5")
            resting = _status(pid, "VmRSS")
            with DepthClient(server.target) as client:
                start = time.perf_counter()
                client.upload(encoded)
                upload_s = time.perf_counter() - start
            peak = _status(pid, "VmHWM") - resting
        tcp_s = tcp_copy(payload, root)
        print(f"scene {raw / 1e6:.0f} MB as .npy, {wire / 1e6:.0f} MB zstd-encoded on the wire ({len(payload)} arrays)")
        print(f"client read + check + zstd level 3: {encode_s:.2f} s (before the upload, not in its time)")
        print(f"gRPC upload, verified on arrival  : {upload_s:.2f} s  {wire / upload_s / 1e6:7.1f} MB/s")
        print(f"plain TCP copy of the same bytes  : {tcp_s:.2f} s  {wire / tcp_s / 1e6:7.1f} MB/s")
        print(f"throughput ratio gRPC / TCP       : {tcp_s / upload_s:.2f}")
        print(f"server peak RSS above resting     : {peak / 2**20:.0f} MiB (chunks of 1 MiB)")


if __name__ == "__main__":
    main()
