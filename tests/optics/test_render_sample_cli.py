import json

import numpy as np
import pytest
from PIL import Image

from depth_server.cli import main
from tests.support import reference


def test_render_sample_writes_viewable_files_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "render"
    assert main(["render-sample", "-o", str(out), "--f-numbers", "8,16", "--max-window", "31"]) == 0
    summary = json.loads((out / "render.json").read_text())
    assert [r["f_number"] for r in summary["renders"]] == [8.0, 16.0]
    # Sample depth 1.464–9.331 m behind a 0.8 m focus: f/8 CoC ≈ 5.9–11.9 px, halved at f/16.
    lo, hi = summary["renders"][0]["coc_px"]
    assert lo == pytest.approx(reference.coc_px(1.464, 0.05, 0.8, 8.0, 32e-6), rel=1e-5)
    assert hi == pytest.approx(reference.coc_px(9.331, 0.05, 0.8, 8.0, 32e-6), rel=1e-5)
    assert summary["renders"][1]["coc_px"][1] == pytest.approx(hi / 2, rel=1e-6)
    aif = np.asarray(Image.open(out / "aif.png"))
    blurred = np.asarray(Image.open(out / "blurred_f8.png"))
    assert aif.shape == blurred.shape == (480, 640, 3)
    # Blur removes detail: neighbouring-pixel differences shrink.
    detail = np.abs(np.diff(aif.astype(float), axis=1)).mean()
    assert np.abs(np.diff(blurred.astype(float), axis=1)).mean() < 0.6 * detail
    assert "f/8: CoC" in capsys.readouterr().out

    before = (out / "aif.png").read_bytes()
    assert main(["render-sample", "-o", str(out), "--f-numbers", "8"]) == 2
    assert "already holds aif.png" in capsys.readouterr().err
    assert (out / "aif.png").read_bytes() == before


def test_render_sample_reports_bad_arguments(tmp_path, capsys):
    assert main(["render-sample", "-o", str(tmp_path / "x"), "--f-numbers", "0"]) == 2
    assert "ThinLens.f_number must be a finite number > 0" in capsys.readouterr().err
    assert main(["render-sample", "-o", str(tmp_path / "z"), "--f-numbers", "8,-2"]) == 2
    assert "ThinLens.f_number must be a finite number > 0, got -2.0" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()
    assert main(["render-sample", "-o", str(tmp_path / "y"), "--focus-m", "0.01"]) == 2
    assert "focus_distance_m must be > focal_length_m" in capsys.readouterr().err
