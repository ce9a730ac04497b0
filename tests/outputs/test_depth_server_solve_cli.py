import json

import numpy as np
import pytest
from PIL import Image

from depth_server.cli import main
from tests.support.scenes import slanted_plane, texture, write_test_scene
from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold


@pytest.fixture
def scene_dir(tmp_path):
    return write_test_scene(tmp_path / "scene", texture(64, 96), slanted_plane(64, 96, 1.6, 2.4), f_numbers=(8.0, 16.0))


def test_solve_writes_every_result_file(tmp_path, scene_dir, capsys):
    out = tmp_path / "out"
    assert main(["solve", str(scene_dir), "-o", str(out), "--iterations", "60", "--blurred", "8", "--dfd-refine"]) == 0
    depth = np.load(out / "depth.npy")
    assert depth.shape == (64, 96) and depth.dtype == np.float32
    millimetres = np.asarray(Image.open(out / "depth_mm.png"))
    np.testing.assert_array_equal(millimetres, np.round(depth.astype(np.float64) * 1000).astype(np.uint16))
    assert Image.open(out / "depth.png").mode in ("RGB", "RGBA")
    assert np.load(out / "confidence.npy").shape == (64, 96)
    record = json.loads((out / "solve.json").read_text())
    assert record["frames"] == [{"file": "f8.npy", "f_number": 8.0}]
    assert record["options"]["iterations"] == 60 and 0 < len(record["loss_history"]) <= 60  # early stop on
    assert record["iterations_run"] == len(record["loss_history"]) and record["options"]["dfd_refine"]
    assert record["prior"]["prior"] == "none" and record["alpha"] is None
    metrics = json.loads((out / "metrics.json").read_text())
    keys = {
        "abs_rel",
        "rmse_m",
        "log10",
        "delta1",
        "delta2",
        "delta3",
        "valid_pixels",
        "view",
        "reference",
        "baselines",
        "warnings",
    }
    assert set(metrics) == keys
    assert metrics["view"] == "aif"
    assert metrics["rmse_m"] < 0.2 and metrics["valid_pixels"] == 64 * 96
    flat = metrics["baselines"]["flat plane at the reference's median depth"]
    assert set(metrics["baselines"]) == {
        "flat plane at the reference's median depth",
        "classic DfD: the cost volume with the AIF taken as sharp",
        "the cost volume alone",  # refined: the cost volume's own depth is a baseline
    }
    assert metrics["abs_rel"] < flat["abs_rel"] and metrics["rmse_m"] < flat["rmse_m"] and metrics["warnings"] == []
    printed = capsys.readouterr()
    assert f"{record['iterations_run']} iterations" in printed.out and "warning" not in printed.err
    line = f"vs RealSense ({64 * 96} px, aif view): AbsRel {metrics['abs_rel']:.3f}, RMSE {metrics['rmse_m']:.3f} m"
    assert line in printed.out
    assert f"flat plane at the reference's median depth: AbsRel {flat['abs_rel']:.3f}" in printed.out

    assert main(["solve", str(scene_dir), "-o", str(out), "--iterations", "1"]) == 2
    assert "already holds depth.npy" in capsys.readouterr().err


def test_a_solve_that_loses_to_the_flat_plane_or_takes_the_wrong_side_says_so(tmp_path, capsys):
    """A fronto-parallel plane: the flat plane at its median is exact, so no depth map can beat it; a scene
    nearer than the focus distance solved with the default --side far is named as such."""
    plane = write_test_scene(tmp_path / "plane", texture(64, 96), np.full((64, 96), 1.6, np.float32))
    assert main(["solve", str(plane), "-o", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "warning: this depth does not beat a flat plane at the reference's median depth (AbsRel" in err
    assert "--side" not in err
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["warnings"][0].startswith("this depth does not")

    near = write_test_scene(tmp_path / "near", texture(64, 96), slanted_plane(64, 96, 0.5, 0.7))
    assert main(["solve", str(near), "-o", str(tmp_path / "b")]) == 0
    err = capsys.readouterr().err
    assert "100% of the reference depth lies nearer than the focus distance 0.8 m" in err
    assert "solve again with --side near" in err
    assert main(["solve", str(near), "-o", str(tmp_path / "c"), "--side", "near"]) == 0
    assert "--side" not in capsys.readouterr().err


def test_solve_with_marigold_weights_from_a_directory(tmp_path, scene_dir, capsys):
    weights = tmp_path / "marigold"
    build_tiny_marigold(weights)
    add_tiny_text_encoder(weights)
    out = tmp_path / "out"
    args = ["solve", str(scene_dir), "-o", str(out), "--prior", "marigold-lcm", "--marigold", str(weights)]
    assert main([*args, "--iterations", "3", "--blurred", "all"]) == 0
    record = json.loads((out / "solve.json").read_text())
    assert record["prior"]["prior"] == "marigold-lcm" and record["prior"]["processing_resolution"] == 64
    assert [f["f_number"] for f in record["frames"]] == [8.0, 16.0]
    assert 0 < record["alpha"] < 3.5 and "alpha" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--prior", "marigold-lcm"], "needs --marigold PATH_OR_ID"),
        (["--prior", "marigold-lcm", "--marigold", "/nonexistent/weights"], "no Marigold-LCM checkpoint at"),
        (["--s-min", "3", "--s-max", "2"], "--s-min must be < --s-max, got --s-min=3.0 ≥ --s-max=2.0"),
        (["--blurred", "5.6"], "no blurred frame at f/5.6; it has f/8, f/16"),
        (["--blurred", "8,16", "--blurred-weights", "1"], "1 weights for 2 blurred frames"),
        (["--device", "cuda"], "sees no CUDA GPU"),
    ],
)
def test_solve_reports_bad_options(tmp_path, scene_dir, capsys, extra, message):
    assert main(["solve", str(scene_dir), "-o", str(tmp_path / "out"), "--iterations", "1", *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "depth.npy").exists()


def test_incomplete_marigold_directory_is_named(tmp_path, scene_dir, capsys):
    weights = tmp_path / "marigold"
    build_tiny_marigold(weights)  # no text encoder or tokenizer
    args = ["solve", str(scene_dir), "-o", str(tmp_path / "o"), "--prior", "marigold-lcm", "--marigold", str(weights)]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "missing ['text_encoder', 'tokenizer']" in err and "hf download" in err


def test_solve_reports_a_broken_scene(tmp_path, capsys):
    (tmp_path / "scene.json").write_text(json.dumps({"schema": 9}))
    assert main(["solve", str(tmp_path), "-o", str(tmp_path / "out")]) == 2
    assert "unknown schema version 9" in capsys.readouterr().err
