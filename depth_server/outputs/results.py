"""A solve's result folder: :func:`write_outputs` writes every file ``defocus_common.results`` names, and
:func:`result_summary` says what solve.json and metrics.json will (:mod:`depth_server.solve_job` solves a scene
folder into one)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from defocus_common.errors import InputError
from defocus_common.files import refuse_overwrite
from defocus_common.results import RESULT_FILES, ResultSummary
from defocus_common.scene import Scene
from depth_server.outputs.export import dslr_camera, write_ply
from depth_server.outputs.report import (
    PNG_OPTIONS,
    report_files,
    robust_range,
    side_counts,
    write_map_png,
    write_report,
)
from depth_server.solver.scene_solve import SceneSolve


def write_outputs(out_dir: Path, scene: Scene, solved: SceneSolve) -> None:
    """Write depth.npy, depth_mm.png, depth.png, confidence.npy, solve.json, points.ply, report.html and its
    PNGs (and metrics.json; side.npy where a focus-stepped frame told the sides of focus apart). Never overwrites."""
    from PIL import Image

    started = time.perf_counter()
    out_dir = Path(out_dir)
    refuse_overwrite(out_dir, [*RESULT_FILES, *report_files(scene, solved)])
    out_dir.mkdir(parents=True, exist_ok=True)
    result = solved.result
    np.save(out_dir / "depth.npy", result.depth_m.astype(np.float32))
    np.save(out_dir / "confidence.npy", result.confidence.astype(np.float32))
    if result.side is not None:
        np.save(out_dir / "side.npy", result.side.astype(np.uint8))
    millimetres = np.round(result.depth_m.astype(np.float64) * 1000.0)
    if millimetres.max() > np.iinfo(np.uint16).max:
        raise InputError(f"depth up to {result.depth_m.max():.1f} m does not fit a 16-bit millimetre PNG")
    Image.fromarray(millimetres.astype(np.uint16)).save(out_dir / "depth_mm.png", **PNG_OPTIONS)
    lo, hi = robust_range(result.depth_m)
    title = f"{scene.info.name or scene.info.id} — prior {solved.prior}; colours span the 1st–99th percentile"
    write_map_png(out_dir / "depth.png", result.depth_m, title, f"depth (m), {lo:.2f}–{hi:.2f}", vmin=lo, vmax=hi)
    doc = metrics_doc(solved)
    if doc is not None:
        (out_dir / "metrics.json").write_text(json.dumps(doc, indent=2) + "\n")
    h, w = result.depth_m.shape
    write_ply(out_dir / "points.ply", result.depth_m, scene.aif_image, dslr_camera(scene.info, (w, h)))
    write_report(out_dir, scene, solved)
    # solve.json last: it carries the time the writing took
    record: dict[str, Any] = {
        "scene": {"id": scene.info.id, "name": scene.info.name},  # no path: results travel to other machines
        "frames": [{"file": f.file, "f_number": f.f_number} for f in solved.frames],
        "options": result.options,
        "prior": result.prior,
        "alpha": result.alpha,
        "beta": result.beta,
        "final_loss": result.final_loss,
        "iterations_run": result.iterations_run,
        "stopped_early": result.stopped_early,
        "loss_history": result.loss_history,
        "alpha_history": result.alpha_history,
        "beta_history": result.beta_history,
        "notes": result.notes,
        "warnings": solved.frame_warnings,
        "self_calibration": _calibration_docs(solved),
        **({} if result.side is None else {"side": side_counts(result.side)}),
        "timings": {**result.timings, "writing_s": time.perf_counter() - started},
    }
    (out_dir / "solve.json").write_text(json.dumps(record, indent=2) + "\n")


def result_summary(solved: SceneSolve) -> ResultSummary:
    """The solve's summary, as solve.json and metrics.json will say it."""
    result = solved.result
    return ResultSummary(
        iterations_run=result.iterations_run, final_loss=result.final_loss, alpha_m=result.alpha,
        beta_m=result.beta, notes=tuple(result.notes), timings=dict(result.timings), metrics=metrics_doc(solved),
        warnings=tuple(solved.frame_warnings), self_calibration=tuple(_calibration_docs(solved)),
        blurred_f_numbers=tuple(f.f_number for f in solved.frames), prior=solved.prior,
    )  # fmt: skip


def _calibration_docs(solved: SceneSolve) -> list[dict[str, Any]]:
    if solved.calibration is None:
        return []
    shape = solved.result.depth_m.shape
    return [c.to_json(shape) for c in solved.calibration.calibrations]


def metrics_doc(solved: SceneSolve) -> dict[str, Any] | None:
    """metrics.json: the prediction's metrics, the view they were computed in, each baseline's on the same pixels,
    and the warnings the reference gives (:func:`defocus_common.results.score_lines` reads it); None unscored."""
    if solved.metrics is None:
        return None
    return {
        **solved.metrics.to_json(),
        "view": solved.metrics_view,
        "reference": solved.reference,
        "baselines": {name: m.to_json() for name, m in solved.baselines.items()},
        "warnings": solved.warnings,
    }
