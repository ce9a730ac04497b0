"""``capture-agent demo``: server process, simulated rig, spool, upload, solve, report — end to end."""

import json

from capture_agent.cli import main
from capture_agent.demo import run_demo


def test_demo_runs_the_whole_workflow(tmp_path):
    lines = []
    run = run_demo(tmp_path, resolution=(160, 120), iterations=10, say=lines.append)
    assert (run.folder / "spool" / "pending").is_dir() and not any((run.folder / "spool" / "pending").iterdir())
    done = list((run.folder / "spool" / "done").iterdir())
    assert len(done) == 1 and (done[0] / "upload.json").is_file()
    for name in ("report.html", "points.ply", "depth.npy", "depth_mm.png", "metrics.json", "report_depth.png"):
        assert (run.result / name).is_file(), name
    metrics = run.summary.metrics
    assert metrics["view"] == "realsense" and metrics["valid_pixels"] > 1000
    solve = json.loads((run.result / "solve.json").read_text())
    assert [f["f_number"] for f in solve["frames"]] == [8.0, 4.0]
    assert solve["iterations_run"] == 0 and solve["prior"]["cost_volume"]["hypotheses"] >= 16  # prior none
    assert set(metrics["baselines"]) == {  # no iterations: the cost volume alone is the prediction itself
        "flat plane at the reference's median depth",
        "classic DfD: the cost volume with the AIF taken as sharp",
    }
    assert any("server stopped" in line for line in lines)


def test_demo_cli_prints_the_metrics_and_the_report(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path), "--resolution", "96x72", "--iterations", "3"]) == 0
    out = capsys.readouterr().out
    assert (
        "vs Simulated RealSense (" in out
        and "realsense view): AbsRel" in out
        and "flat plane at the reference's median depth:" in out
        and "report: " in out
        and out.strip().endswith("report.html")
    )


def test_demo_names_missing_weights_before_any_work(tmp_path, capsys):
    assert main(["demo", "-o", str(tmp_path), "--marigold", str(tmp_path / "nothing-here")]) == 2
    err = capsys.readouterr().err
    assert "no Marigold-LCM checkpoint" in err and "hf download" in err and err.count("\n") == 1
    assert not any(tmp_path.iterdir())


def test_demo_with_marigold_weights_uses_the_papers_prior(tmp_path):
    from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold

    weights = tmp_path / "marigold"
    build_tiny_marigold(weights)
    add_tiny_text_encoder(weights)
    run = run_demo(tmp_path / "runs", resolution=(96, 72), iterations=3, marigold=weights, say=lambda line: None)
    solve = json.loads((run.result / "solve.json").read_text())
    assert solve["prior"]["prior"] == "marigold-lcm" and len(solve["alpha_history"]) == 3
    assert (run.result / "report_scale.png").is_file()  # α/β over the iterations
