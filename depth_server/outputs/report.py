"""The result a person looks at: ``report.html`` and its PNGs, beside the result files.

A self-contained page (no network; the PNGs sit next to it): the AIF and blurred inputs, the predicted
depth and the RealSense depth in the same view and colour scale, the absolute error where the metrics
were computed, the confidence, the loss curve and α/β over the iterations, the metrics beside the
paper's Table 1, the solve options and the timings.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from defocus_common.results import SIDE_FAR, SIDE_NEAR, SIDE_UNDECIDED
from defocus_common.sample import linear_to_srgb8
from defocus_common.scene import reference_name
from depth_server.evaluation.realsense_panel import realsense_panel

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap
    from matplotlib.figure import Figure

    from defocus_common.scene import FrameInfo, Scene
    from depth_server.solver.scene_solve import SceneSolve

PAPER_TABLE1 = (
    ("Depth Pro", 0.468, 0.246, 0.105, 0.597, 0.821, 0.990),
    ("UniDepth", 0.644, 0.376, 0.157, 0.259, 0.684, 0.954),
    ("Metric3D", 0.459, 0.295, 0.106, 0.650, 0.825, 0.895),
    ("paper, Gaussian PSF", 0.528, 0.279, 0.142, 0.422, 0.695, 0.928),
    ("paper, a,b only (z_T fixed)", 0.297, 0.156, 0.069, 0.743, 0.957, 0.990),
    ("paper, disc PSF", 0.273, 0.125, 0.052, 0.879, 0.975, 0.991),
)
"""The paper's Table 1 (7 real indoor scenes, f/8): RMSE (m), AbsRel, log10, δ1, δ2, δ3."""


def _plot(width_in: float, height_in: float) -> tuple[Figure, Axes]:
    """A figure of ``width_in`` × ``height_in`` inches at 100 dpi and its axes: matplotlib's Figure without pyplot,
    which keeps no global state (a server writes reports from its workers' threads) and takes a third less to
    import."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    return fig, fig.subplots()


UNDER, OVER = "black", "magenta"
"""The colours of values below and above a map's colour range (:func:`write_map_png`'s ``mark_outside``)."""
MAP_SHOWN_PX = 800
"""A map is drawn from every k-th pixel of it, k = its width // this (at least 1): its figure shows about 700 px
across, and matplotlib resamples all it is given on both of its renders (a 2808 px wide map took 0.55 s a figure)."""
PNG_OPTIONS = {"compress_level": 1}
"""Every picture's PNG compression: zlib's fastest (a third less time per figure for a third more bytes)."""
ERROR_SCALE = 0.25
"""The error map's colour bar spans 0 to this fraction of the depth colour range: the same scale for every report
of a scene, whatever its errors."""


def _outside(values: np.ndarray, lo: float, hi: float) -> str:
    """A caption's note of the share of valid pixels outside [lo, hi], marked on the map."""
    valid = np.asarray(values)[np.asarray(values) > 0]
    if valid.size == 0:
        return ""
    below, above = float((valid < lo).mean()), float((valid > hi).mean())
    parts = [f"{share:.1%} {side} ({colour})" for share, side, colour in
             ((below, "below", UNDER), (above, "above", OVER)) if share > 0]  # fmt: skip
    return f"; outside the colour range, marked: {', '.join(parts)}" if parts else ""


def write_map_png(
    path: Path,
    values: np.ndarray,
    title: str,
    label: str,
    *,
    cmap: str | Colormap = "turbo_r",
    vmin: float | None = None,
    vmax: float | None = None,
    hide_zero: bool = False,
    mark_outside: bool = False,
) -> None:
    """A colour-mapped [H, W] map with a colour bar labelled ``label``; ``hide_zero`` leaves 0 (no data) blank;
    ``mark_outside`` paints values below ``vmin`` and above ``vmax`` in :data:`UNDER` and :data:`OVER` (the colour
    bar's end arrows) instead of clipping them to the ends of the scale."""
    import matplotlib

    h, w = np.shape(values)
    step = max(1, w // MAP_SHOWN_PX)
    values = np.asarray(values)[step // 2 :: step, step // 2 :: step]  # what the figure can show of it
    shown_values = np.where(values > 0, values, np.nan) if hide_zero else values
    fig, ax = _plot(8.0, 8.0 * h / w + 0.6)
    colours = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
    if mark_outside:
        colours = colours.with_extremes(under=UNDER, over=OVER)
    shown = ax.imshow(shown_values, cmap=colours, vmin=vmin, vmax=vmax)
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)
    fig.colorbar(shown, ax=ax, fraction=0.046, pad=0.02, label=label, extend="both" if mark_outside else "neither")
    fig.savefig(path, bbox_inches="tight", pil_kwargs=PNG_OPTIONS)


def _write_image_png(path: Path, linear: np.ndarray, white: float) -> None:
    from PIL import Image

    Image.fromarray(linear_to_srgb8(np.asarray(linear) / white)).save(path, **PNG_OPTIONS)


def _write_curves(path: Path, series: list[tuple[str, list[float]]], title: str, log: bool) -> None:
    fig, ax = _plot(7.0, 3.2)
    for name, values in series:
        ax.plot(np.arange(1, len(values) + 1), values, label=name)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend()
    fig.savefig(path, bbox_inches="tight", pil_kwargs=PNG_OPTIONS)


def report_files(scene: Scene, solved: SceneSolve) -> list[str]:
    """The names :func:`write_report` will write (for overwrite checks before any work is done)."""
    names = ["report.html", "report_aif.png", "report_depth.png", "report_confidence.png"]
    if solved.result.loss_history:
        names.append("report_loss.png")
    names += [_input_name(f) for f in solved.frames]
    if solved.result.side is not None:
        names.append("report_side.png")
    if solved.result.alpha_history:
        names.append("report_scale.png")
    if scene.realsense_depth_m is not None:
        names.append("report_realsense.png")
    if solved.aligned is not None and scene.realsense_depth_m is not None:
        names.append("report_error.png")
    return names


def robust_range(depth_m: np.ndarray) -> tuple[float, float]:
    """The 1st–99th percentile of a depth map's valid values (m): the colour range of every depth picture, so a
    few outliers do not wash out the rest."""
    valid = np.asarray(depth_m)[np.asarray(depth_m) > 0]
    if valid.size == 0:
        return 0.0, 1.0
    lo, hi = float(np.percentile(valid, 1)), float(np.percentile(valid, 99))
    return (lo, hi) if hi > lo else (lo, lo + 1e-3)


def _table(rows: list[list[str]], header: list[str], cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _figure(name: str, caption: str) -> str:
    text = html.escape(caption)
    return f'<figure><img src="{name}" alt="{text}"><figcaption>{text}</figcaption></figure>'


def write_report(out_dir: Path, scene: Scene, solved: SceneSolve) -> list[str]:
    """Write report.html and its PNGs into ``out_dir`` (depth.png, metrics.json and solve.json are the
    solve's own files, referenced from the page). Returns the names written."""
    out = Path(out_dir)
    figures = _input_figures(out, scene, solved) + _depth_figures(out, scene, solved)
    figures += _side_figure(out, solved, scene.info.lens.focus_distance_m)
    curves, curves_note = _curve_figures(out, solved.result)
    summary, lens_line = _summary_lines(scene, solved)
    metrics_section = _metrics_section(solved)
    calibration_section = _calibration_section(solved)
    solve_tables = _solve_tables(solved.result)
    files_note = ", <code>metrics.json</code>" if solved.metrics is not None else ""
    info = scene.info
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>defocus-rig — {html.escape(info.id)}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; max-width: 1400px; }}
.grid {{ display: flex; flex-wrap: wrap; gap: 1em; }}
figure {{ margin: 0; width: 430px; }} figure img {{ width: 100%; border: 1px solid #ccc; }}
figcaption {{ font-size: 0.85em; color: #555; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }} td, th {{ border: 1px solid #ccc; padding: 0.2em 0.6em; }}
table.metrics tbody tr:first-child {{ font-weight: bold; }}
#image-status.missing, .warning {{ color: #b00; font-weight: bold; }}
</style></head><body>
<h1>Metric depth from defocus</h1>
<p>{summary}</p>
<p>{lens_line}</p>
<p id="image-status"></p>
{"".join(f'<p class="warning">Warning: {html.escape(w)}.</p>' for w in solved.result.warnings)}
<h2>Inputs and depth</h2><div class="grid">{"".join(figures)}</div>
<h2>Optimisation</h2>{curves_note}<div class="grid">{"".join(curves)}</div>
{calibration_section}
{metrics_section}
{solve_tables}
<h2>Files</h2><p><code>depth.npy</code> (float32 metres), <code>depth_mm.png</code> (16-bit millimetres),
<code>depth.png</code> (colour map),
<code>points.ply</code> (coloured point cloud, DSLR camera coordinates), <code>confidence.npy</code>,
<code>solve.json</code>{files_note}.</p>
<script>
// Say so when the PNGs did not travel with this page.
window.addEventListener("load", function () {{
  var images = Array.prototype.slice.call(document.images);
  var broken = images.filter(function (img) {{ return !(img.complete && img.naturalWidth > 0); }});
  var status = document.getElementById("image-status");
  status.dataset.loaded = String(images.length - broken.length);
  status.dataset.broken = String(broken.length);
  if (broken.length) {{
    status.className = "missing";
    status.textContent = broken.length + " of " + images.length +
      " images are missing: keep the report_*.png files beside report.html.";
  }}
}});
</script>
</body></html>
"""
    (out / "report.html").write_text(page, encoding="utf-8")
    return report_files(scene, solved)


def _input_figures(out: Path, scene: Scene, solved: SceneSolve) -> list[str]:
    """The AIF and each blurred frame solved with, on one white level."""
    info = scene.info
    white = max(float(np.percentile(scene.aif_image, 99.5)), 1e-6)
    _write_image_png(out / "report_aif.png", scene.aif_image, white)
    figures = [_figure("report_aif.png", f"all-in-focus input, f/{info.aif.f_number:g}, {info.aif.exposure_s:.4g} s")]
    for frame in solved.frames:
        name = _input_name(frame)
        _write_image_png(out / name, scene.image(frame), white)
        what = "blurred input" if frame.focus_step is None else f"after a focus step {frame.focus_step}"
        figures.append(_figure(name, f"{what}, f/{frame.f_number:g} (energy-normalised to the AIF)"))
    return figures


def _input_name(frame: FrameInfo) -> str:
    return f"report_{'blurred' if frame.focus_step is None else 'focus_step'}_f{frame.f_number:g}.png"


def _side_figure(out: Path, solved: SceneSolve, focus_m: float) -> list[str]:
    """Each pixel's side of the focus distance, where a focus-stepped frame told them apart."""
    side = solved.result.side
    if side is None:
        return []
    from matplotlib.colors import ListedColormap

    colours = ListedColormap(["#bbbbbb", "#d95f02", "#1b9e77"])  # undecided, near, far
    write_map_png(out / "report_side.png", side.astype(np.float32), f"side of the focus distance {focus_m:g} m",
                  "0 undecided (depth of field) · 1 near · 2 far", cmap=colours, vmin=-0.5, vmax=2.5)  # fmt: skip
    counts = side_counts(side)
    return [_figure("report_side.png", f"side of the focus distance: near {counts['near']:.1%}, far "
                    f"{counts['far']:.1%}, undecided {counts['undecided']:.1%} of the pixels (grey: within the "
                    "depth of field, where both sides fit alike)")]  # fmt: skip


def side_counts(side: np.ndarray) -> dict[str, float]:
    """The share of pixels on each side (side.npy's codes)."""
    total = max(side.size, 1)
    return {name: float(np.count_nonzero(side == code)) / total
            for code, name in ((SIDE_NEAR, "near"), (SIDE_FAR, "far"), (SIDE_UNDECIDED, "undecided"))}  # fmt: skip


def _depth_figures(out: Path, scene: Scene, solved: SceneSolve) -> list[str]:
    """The predicted depth and the RealSense's on one colour scale, their error in the DSLR view, the confidence."""
    result = solved.result
    depth = result.depth_m
    figures = []
    lo, hi = robust_range(depth)
    panel = realsense_panel(scene, depth.shape)
    if panel is not None:
        valid = panel.raw[panel.raw > 0]
        if valid.size:
            lo, hi = min(lo, float(np.percentile(valid, 1))), max(hi, float(np.percentile(valid, 99)))
    scale_note = "on the RealSense's colour scale" if panel is not None else "colour range: 1st–99th percentile"
    write_map_png(out / "report_depth.png", depth, "predicted metric depth", "depth (m)", vmin=lo, vmax=hi,
                  mark_outside=True)  # fmt: skip
    figures.append(_figure(
        "report_depth.png", f"predicted metric depth (m), {scale_note}: {lo:.2f}–{hi:.2f} m{_outside(depth, lo, hi)}"
    ))  # fmt: skip
    if panel is not None:
        reference = reference_name(scene.info)
        title = f"{reference} depth, " + ("DSLR view" if panel.in_dslr_view else "its own view")
        write_map_png(out / "report_realsense.png", panel.shown, title, "depth (m)",
                      vmin=lo, vmax=hi, hide_zero=True)  # fmt: skip
        figures.append(_figure("report_realsense.png", f"{reference} depth ({panel.where}; blank: no measurement)"))
    if solved.aligned is not None and panel is not None and panel.in_dslr_view:
        # In the DSLR view, beside the depth maps (the metrics themselves are computed in the aligned view).
        error = np.where((depth > 0) & (panel.shown > 0), np.abs(depth - panel.shown), 0.0)
        top = ERROR_SCALE * (hi - lo)
        write_map_png(out / "report_error.png", error, "|predicted − RealSense| in the DSLR view", "error (m)",
                      cmap="magma", vmin=0.0, vmax=top, hide_zero=True, mark_outside=True)  # fmt: skip
        figures.append(_figure(
            "report_error.png", f"absolute error (m) in the DSLR view against the RealSense panel, 0–{top:.2f} m "
            f"({ERROR_SCALE:.0%} of the depth colour range){_outside(error, -1.0, top)} (metrics are computed in the "
            f"{solved.aligned.view} view)"))  # fmt: skip
    write_map_png(out / "report_confidence.png", result.confidence, "confidence", "confidence (0–1)", cmap="viridis",
                  vmin=0.0, vmax=1.0)  # fmt: skip
    reference_cm = result.options["confidence_ref_m"] * 100
    figures.append(_figure("report_confidence.png", f"confidence: 1 / (1 + σ_d / {reference_cm:g} cm)"))
    return figures


def _curve_figures(out: Path, result) -> tuple[list[str], str]:
    """The loss and α/β over the iterations, and a note for each curve there is none of (and why)."""
    curves = []
    if result.loss_history:  # none when the weight-free estimate is not refined
        _write_curves(out / "report_loss.png", [("loss", result.loss_history)], "defocus loss", log=True)
        curves.append(_figure("report_loss.png", "loss over the iterations"))
    if result.alpha_history:
        _write_curves(out / "report_scale.png", [("α (m)", result.alpha_history), ("β (m)", result.beta_history)],
                      "affine depth scale", log=False)  # fmt: skip
        curves.append(_figure("report_scale.png", "α = s_max·σ(a) and β = s_min·σ(b) over the iterations"))
    curves_note = ""
    if not result.alpha_history:
        curves_note = ("<p>No α/β plot: prior none takes metric depth from the defocus cost volume directly, with no "
                       "affine scale to fit.</p>")  # fmt: skip
    if not result.loss_history:
        curves_note += "<p>No loss curve: the cost volume's depth was not refined (<code>--dfd-refine</code> does).</p>"

    return curves, curves_note


def _metrics_section(solved: SceneSolve) -> str:
    """The metrics table (this scene, its baselines, the paper's Table 1), the warnings and how to read them."""
    header = ["", "RMSE (m) ↓", "AbsRel ↓", "log10 ↓", "δ1 ↑", "δ2 ↑", "δ3 ↑"]
    rows = []
    if solved.metrics is not None:
        m = solved.metrics
        scored = [(f"this scene ({m.valid_pixels} px, {solved.metrics_view} view)", m)]
        scored += [(f"{name} (this scene)", b) for name, b in solved.baselines.items()]
        for label, b in scored:
            rows.append([label] + [f"{v:.3f}" for v in (b.rmse_m, b.abs_rel, b.log10, b.delta1, b.delta2, b.delta3)])
    rows += [[f"{name} — paper's captures, not this scene"] + [f"{v:.3f}" for v in values]
             for name, *values in PAPER_TABLE1]  # fmt: skip
    warnings_note = "".join(f'<p class="warning">Warning: {html.escape(w)}.</p>' for w in solved.warnings)
    metrics_note = ""
    if solved.metrics is None:
        reason = solved.unscored_reason or "it carries no RealSense depth"
        metrics_note = f"<p>No metrics for this scene: {html.escape(reason)}.</p>"
    return f"""<h2>Metrics</h2>{metrics_note}{_table(rows, header, "metrics")}
{warnings_note}<p>The first rows are this scene: the prediction, then the baselines on the same pixels: a flat plane
at the reference's median depth; the simplest classic depth from defocus (the cost volume with the AIF taken as
sharp, a box window, no median); where the solve went past it, the cost volume's depth before any iterations. The
rows marked
"paper's captures" are the paper's Table 1, measured on its 7 real indoor scenes at f/8 against the RealSense
D435, not on this scene: they are not comparable with a simulated score.</p>"""


def _calibration_section(solved: SceneSolve) -> str:
    """What the self-calibration measured of each blurred frame against the AIF, and its warnings."""
    if solved.calibration is None:
        why = solved.calibration_skipped or "Off (--self-calibrate off)."
        return f"<h2>Self-calibration</h2><p>{html.escape(why)}</p>"
    rows = []
    for c in solved.calibration.calibrations:
        doc = c.to_json(solved.result.depth_m.shape)
        if not c.registered:
            rows.append([f"f/{c.f_number:g}", "left out: " + (c.reason or ""), *[""] * 6])
            continue
        off = 100.0 * (float(np.mean(c.gain)) - 1.0)
        rows.append([
            f"f/{c.f_number:g}", " / ".join(f"{g:.3f}" for g in c.gain) + f" ({off:+.1f} %)",
            f"{c.corner_illumination:.3f}", "({:+.2f}, {:+.2f})".format(*doc["shift_px"]),
            f"{doc['rotation_deg']:+.3f}", f"{doc['scale']:.5f}", f"{100 * c.outlier_fraction:.1f} %",
            ", ".join(k for k, v in doc["applied"].items() if v) or "none (all within the fit's precision)",
        ])  # fmt: skip
    header = ["frame", "gain R / G / B (from the metadata's)", "corners (of the AIF's)", "shift (px)", "roll (°)",
              "scale", "unexplained", "undone"]  # fmt: skip
    warnings = "".join(f'<p class="warning">Warning: {html.escape(w)}.</p>' for w in solved.calibration.warnings)
    return f"""<h2>Self-calibration</h2>{_table(rows, header)}
{warnings}<p>Each blurred frame against the AIF, from their low-passed images (where defocus keeps the local mean):
the light it got per channel over what its metadata says, the relative illumination of its corners, and where an
AIF pixel lies in it (x right, y down; roll counter-clockwise as seen). The solve read each frame moved back onto
the AIF's pixels with these divided out; pixels it could not explain (a subject that moved) have confidence 0.</p>"""


def _iterations_stage(result) -> str:
    return "Marigold iterations" if result.alpha_history else "refinement iterations"


def _solve_tables(result) -> str:
    """The solve's options and its timings by stage."""
    options = [[k, json.dumps(v)] for k, v in sorted(result.options.items())]
    iterations_stage = _iterations_stage(result)
    labels = {"cost_volume_s": "cost volume", "setup_s": "setup (prior, forward model)",
              "iterations_s": f"{iterations_stage} ({result.iterations_run})", "per_iteration_s": "per iteration",
              "classic_dfd_s": "classic DfD baseline (scoring)", "total_s": "total, solve",
              "self_calibration_s": "self-calibration"}  # fmt: skip
    timings = [[labels.get(k, k), f"{v:.3f}"] for k, v in result.timings.items()]
    return (f"<h2>Solve options</h2>{_table(options, ['option', 'value'])}\n"
            f"<h2>Timings (s)</h2>{_table(timings, ['stage', 'seconds'])}")  # fmt: skip


def _summary_lines(scene: Scene, solved: SceneSolve) -> tuple[str, str]:
    """The page's first two lines (HTML): what was solved and how it ended; the scene and its lens."""
    result, info = solved.result, scene.info
    depth = result.depth_m
    iterations_stage = _iterations_stage(result)
    scale = "" if result.alpha is None else f", α {result.alpha:.4f} m, β {result.beta:.4f} m"
    if result.iterations_run:
        steps = f"{result.iterations_run} {iterations_stage}"
    else:
        steps = "the cost volume's depth, not refined (the iterations option applies to --dfd-refine)"
    summary = (
        f"{html.escape(info.name or info.id)} — prior {html.escape(solved.prior)}, {steps}, "
        f"final loss {result.final_loss:.3e}{scale}; depth {float(depth.min()):.3f}–{float(depth.max()):.3f} m"
    )
    lens = info.lens
    lens_line = (
        f"Scene <code>{html.escape(info.id)}</code>, captured {html.escape(info.captured_at)}; lens "
        f"{lens.focal_length_m * 1000:g} mm focused at {lens.focus_distance_m:g} m, "
        f"{lens.pixel_pitch_m * 1e6:.2f} µm per pixel at {depth.shape[1]}×{depth.shape[0]}."
    )
    return summary, lens_line
