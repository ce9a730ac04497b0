"""The report and the exports: files, a point cloud that reads back, and the page in headless Chromium."""

import html
import re
import shutil
import subprocess

import numpy as np
import pytest

from capture_agent.capture import capture_into
from capture_agent.sim.rig import simulated_rig_for_scene
from capture_agent.sim.scene import sample_sim_scene
from defocus_common.solve_options import SolveOptions, SolveRequest
from depth_server.outputs.export import dslr_camera, read_ply
from depth_server.solve_job import solve_scene_dir
from tests.support.agent_helpers import BRACKET


@pytest.fixture(scope="module")
def solved(tmp_path_factory):
    root = tmp_path_factory.mktemp("report")
    camera, depth, settings = simulated_rig_for_scene(sample_sim_scene((160, 120)), 0.05, 0.8, BRACKET)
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
    rays = dslr_camera(info, (160, 120)).rays().reshape(-1, 2)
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


def test_cracks_of_a_coarser_camera_are_closed_and_holes_kept():
    from depth_server.evaluation.realsense_panel import close_cracks

    plane = np.linspace(1.0, 2.0, 60, dtype=np.float32)[None].repeat(40, 0)
    splatted = np.zeros_like(plane)
    splatted[::2, ::2] = plane[::2, ::2]  # a camera half as fine: every other pixel hit
    splatted[10:30, 20:40] = 0.0  # and a region it did not measure
    closed = close_cracks(splatted, 2.0)
    hit = splatted > 0
    np.testing.assert_array_equal(closed[hit], splatted[hit])
    inside = np.ones_like(hit)
    inside[9:31, 19:41] = False
    assert (closed[inside & ~hit] > 0).all()  # every crack filled from a neighbour
    np.testing.assert_allclose(closed[inside & ~hit], plane[inside & ~hit], atol=2 * (1.0 / 59) + 1e-6)
    assert (closed[12:28, 22:38] == 0).all()  # the unmeasured region stays blank
    assert close_cracks(splatted, 1.0) is splatted


def test_a_report_without_realsense_claims_nothing_of_it(tmp_path):
    camera, _, settings = simulated_rig_for_scene(sample_sim_scene((96, 72)), 0.05, 0.8, BRACKET)
    capture_into(tmp_path / "scene", camera, None, settings, "desk", "desk-2")
    solve_scene_dir(tmp_path / "scene", tmp_path / "out", SolveRequest())
    page = (tmp_path / "out" / "report.html").read_text()
    assert "RealSense&#x27;s colour scale" not in page and "RealSense's colour scale" not in page
    assert "colour range: 1st–99th percentile" in page and "metrics.json" not in page
    assert "No α/β plot: prior none" in page and "report_error.png" not in page
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_the_realsense_panel_is_in_the_dslr_view(solved):
    from defocus_common.scene import read_scene
    from depth_server.evaluation.realsense_panel import realsense_panel

    root, result = solved
    scene = read_scene(root / "scene")
    panel = realsense_panel(scene, result.result.depth_m.shape)
    assert panel.in_dslr_view and panel.raw.shape == result.result.depth_m.shape
    assert "reprojected into the DSLR view" in panel.where
    hit = panel.raw > 0
    np.testing.assert_array_equal(panel.shown[hit], panel.raw[hit])
    # the simulated RealSense is coarser than this DSLR view: its splat is a grid of cracks until closed
    assert np.mean(hit) < 0.5 < np.mean(panel.shown > 0)
