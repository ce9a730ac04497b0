"""Each worker loads a checkpoint once per (weights, device, dtype), however many jobs ask, and at once."""

from __future__ import annotations

import threading

import torch

from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.prior.models import ModelCache
from depth_server.solver.scene_solve import solve_scene
from tests.support.scenes import make_scene, slanted_plane, texture
from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold


def test_one_load_per_key_even_when_jobs_ask_together(tmp_path):
    build_tiny_marigold(tmp_path)
    add_tiny_text_encoder(tmp_path)
    cache = ModelCache()
    got = []
    threads = [threading.Thread(target=lambda: got.append(cache.marigold(str(tmp_path), torch.device("cpu"))))
               for _ in range(4)]  # fmt: skip
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert cache.loads == 1 and all(g is got[0] for g in got)
    assert cache.marigold(str(tmp_path), torch.device("cpu"), torch.float64) is not got[0] and cache.loads == 2


def test_jobs_on_one_worker_share_its_model_and_get_what_a_fresh_load_gives(tmp_path):
    build_tiny_marigold(tmp_path)
    add_tiny_text_encoder(tmp_path)
    request = SolveRequest(SolveOptions(iterations=3), prior="marigold-lcm", marigold=str(tmp_path))
    scene, other = (make_scene(texture(32, 48), slanted_plane(32, 48, lo, 2.2)) for lo in (1.3, 1.5))
    cache = ModelCache()
    solve_scene(other, request, models=cache)
    shared = solve_scene(scene, request, models=cache).result.depth_m  # after another job on the same components
    fresh = solve_scene(scene, request).result.depth_m
    assert cache.loads == 1
    torch.testing.assert_close(torch.from_numpy(shared), torch.from_numpy(fresh), rtol=0, atol=0)
