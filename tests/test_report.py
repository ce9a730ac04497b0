"""The report and the exports: files, a point cloud that reads back, and the page in headless Chromium."""

import html
import re
import shutil
import subprocess

import numpy as np
import pytest

from capture_agent.capture import capture_into
from capture_agent.sim.rig import simulated_rig
from capture_agent.sim.scene import sample_sim_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.evaluation.reproject import undistorted_rays
from depth_server.export import dslr_camera, read_ply
from depth_server.scene_solve import solve_scene_dir
from tests.agent_helpers import BRACKET


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    camera, depth, settings = simulated_rig(sample_sim_scene((160, 120)), 0.05, 0.8, BRACKET)
    capture_into(root / "scene", camera, depth, settings, "desk", "desk-1")
    request = SolveRequest(options=SolveOptions(iterations=15, dfd_refine=True))
    return root, solve_scene_dir(root / "scene", root / "out", request)


def test_result_folder_holds_report_and_exports(solved):
    root, _ = solved
    out = root / "out"
    names = {p.name for p in out.iterdir()}
    assert {"report.html", "report_aif.png", "report_blurred_f8.png", "report_depth.png", "report_realsense.png",
            "report_error.png", "report_confidence.png", "report_loss.png", "points.ply", "depth_mm.png",
            "depth.npy", "metrics.json"} <= names  # fmt: skip
    page = (out / "report.html").read_text()
    for src in re.findall(r'<img src="([^"]+)"', page):
        assert (out / src).is_file(), src
    assert "paper, disc PSF" in page and "this scene (" in page and "http" not in page.replace("http-equiv", "")
    for row in ("flat plane at the reference's median depth (this scene)", "the cost volume alone (this scene)",
                "paper, disc PSF — paper's captures, not this scene"):  # fmt: skip
        assert html.escape(row) in page, row
    with pytest.raises(FileExistsError):
        solve_scene_dir(root / "scene", out, SolveRequest(options=SolveOptions(iterations=2)))


def test_point_cloud_reads_back_on_the_camera_rays(solved):
    root, _ = solved
    points = read_ply(root / "out" / "points.ply")
    depth = np.load(root / "out" / "depth.npy")
    assert len(points) == depth.size
    np.testing.assert_allclose(points["z"], depth.ravel(), rtol=1e-6)
    from defocus_common.scene import read_scene

    info = read_scene(root / "scene").info
    rays = undistorted_rays(dslr_camera(info, (160, 120))).reshape(-1, 2)
    np.testing.assert_allclose(points["x"] / points["z"], rays[:, 0], atol=1e-5)
    np.testing.assert_allclose(points["y"] / points["z"], rays[:, 1], atol=1e-5)
    assert points["r"].max() > 100  # coloured from the AIF, not black


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _dom(page) -> str:
    command = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=10000",
               "--dump-dom", page.as_uri()]  # fmt: skip
    return subprocess.run(command, capture_output=True, text=True, timeout=120, check=True).stdout


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it)")
def test_report_renders_in_headless_chromium(solved, tmp_path):
    root, _ = solved
    dom = _dom(root / "out" / "report.html")
    status = re.search(r'id="image-status" data-loaded="(\d+)" data-broken="(\d+)"', dom)
    assert status is not None, "the page's load check did not run"
    images = len(re.findall(r"<img ", dom))
    assert images >= 7 and status.groups() == (str(images), "0")
    assert re.search(r'<table class="metrics">.*this scene \(\d+ px, realsense view\)', dom, re.S)
    # the page alone, without its PNGs, says so
    shutil.copy(root / "out" / "report.html", tmp_path / "report.html")
    alone = _dom(tmp_path / "report.html")
    assert f'data-broken="{images}"' in alone and "images are missing" in alone
