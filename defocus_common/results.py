"""The files of a solve's result folder, by name: written by ``depth_server.outputs.results``, sent by the service in
this order, fetched by the client. Torch-free, so the servicer and the agent need nothing else to know them.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

RESULT_FILES = (
    "depth.npy", "depth_mm.png", "depth.png", "confidence.npy", "side.npy", "solve.json", "metrics.json",
    "points.ply", "report.html",
)  # fmt: skip
"""The fixed files, in the order results travel (``metrics.json`` only when the scene was scored, ``side.npy`` only
when a focus-stepped frame told the sides of focus apart)."""
SIDE_UNDECIDED, SIDE_NEAR, SIDE_FAR = 0, 1, 2
"""side.npy's codes (uint8 [H, W]): each pixel's side of the focus distance, where a focus-stepped frame told the
sides apart; undecided within the depth of field, where both fit alike."""
REPORT_IMAGES = "report_*.png"
"""report.html's pictures, beside it."""
EARLIER_RESULTS = ("depth.npy", "solve.json")
"""A folder holding these holds an earlier result: a new one is never written over it."""
_NAME = re.compile(r"(?!\.)[A-Za-z0-9._-]{1,128}")


def result_paths(folder: Path) -> list[Path]:
    """A result folder's files in the order they travel: the fixed ones, then the report's pictures by name."""
    fixed = [folder / name for name in RESULT_FILES if (folder / name).is_file()]
    return fixed + sorted(p for p in folder.glob(REPORT_IMAGES) if p.is_file())


def result_file(folder: Path, name: str) -> Path | None:
    """The result file called ``name`` in ``folder``, found in its listing (:func:`result_paths`), never by joining
    the name to the folder; None when there is none."""
    return next((p for p in result_paths(folder) if p.name == name), None) if folder.is_dir() else None


def is_result_name(name: str) -> bool:
    """A plain file name a result may carry (no folder, not hidden)."""
    return bool(_NAME.fullmatch(name))


@dataclass(frozen=True)
class ResultSummary:
    """What a finished solve says of itself, the same wherever it is read: solve.json and metrics.json of a
    result folder, the service's ``ResultMetadata``, the two CLIs' output.

    ``alpha_m``/``beta_m`` are the affine depth scale and shift in metres (None without a prior that has
    them); ``metrics`` is metrics.json's content (None when the scene could not be scored); ``timings`` are
    seconds by stage; ``notes`` say, in words, how the depth was reached; ``warnings`` what may be wrong with the
    frames; ``self_calibration`` each blurred frame's measured gain, vignetting and pose (solve.json's documents,
    :func:`calibration_line`); ``blurred_f_numbers`` the blurred frames solved beside the all-in-focus frame,
    ``prior`` the prior the iterations ran with.
    """

    iterations_run: int
    final_loss: float
    alpha_m: float | None = None
    beta_m: float | None = None
    notes: tuple[str, ...] = ()
    timings: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, Any] | None = None
    warnings: tuple[str, ...] = ()
    self_calibration: tuple[dict[str, Any], ...] = ()
    blurred_f_numbers: tuple[float, ...] = ()
    prior: str = ""

    @classmethod
    def from_folder(cls, folder: Path) -> ResultSummary:
        """Read a result folder's solve.json (and metrics.json where it was scored)."""
        solve = json.loads((folder / "solve.json").read_text(encoding="utf-8"))
        metrics_file = folder / "metrics.json"
        metrics = json.loads(metrics_file.read_text(encoding="utf-8")) if metrics_file.exists() else None
        return cls(
            iterations_run=solve["iterations_run"], final_loss=solve["final_loss"], alpha_m=solve["alpha"],
            beta_m=solve["beta"], notes=tuple(solve.get("notes", ())), timings=solve["timings"], metrics=metrics,
            warnings=tuple(solve.get("warnings", ())), self_calibration=tuple(solve.get("self_calibration", ())),
            blurred_f_numbers=tuple(f["f_number"] for f in solve.get("frames", ())),
            prior=_prior_name(solve.get("prior")),
        )  # fmt: skip

    def to_json(self) -> dict[str, Any]:
        """The CLIs' ``--json`` fields."""
        return {"iterations_run": self.iterations_run, "final_loss": self.final_loss, "alpha_m": self.alpha_m,
                "beta_m": self.beta_m, "metrics": self.metrics, "notes": list(self.notes),
                "timings": self.timings, "warnings": list(self.warnings),
                "self_calibration": list(self.self_calibration), "blurred_f_numbers": list(self.blurred_f_numbers),
                "prior": self.prior}  # fmt: skip

    def steps_words(self) -> str:
        """What was solved, for a person in the field: ``depth from the cost volume of the all-in-focus frame and 2
        blurred (f/8, f/4)``, then ``, refined by N iterations of the … prior`` where iterations ran."""
        said = "depth from the cost volume"
        if self.blurred_f_numbers:
            shown = ", ".join(f"f/{n:g}" for n in self.blurred_f_numbers)
            said += f" of the all-in-focus frame and {len(self.blurred_f_numbers)} blurred ({shown})"
        if self.iterations_run:
            said += f", refined by {self.iterations_run} iterations of the {self.prior or 'depth'} prior"
        return said

    def lines(self) -> list[str]:
        """The summary for a page, a line each: steps and loss, the scale, the scores beside the baselines
        (:func:`score_lines`) with their warnings, or that it was not scored, then the notes."""
        lines = [self.steps_words(), *([self.scale_words()] if self.alpha_m is not None else [])]
        lines += [calibration_line(doc) for doc in self.self_calibration]
        lines += [f"warning: {w}" for w in self.warnings]
        if self.metrics is None:
            lines.append("no metrics (the scene could not be scored)")
        else:
            scores, warnings = score_lines(self.metrics)
            lines += scores + [f"warning: {w}" for w in warnings]
        return lines + [f"note: {note}" for note in self.notes]

    def scale_words(self) -> str:
        """``alpha … m, beta … m``, or empty without a scale."""
        return "" if self.alpha_m is None else f"alpha {self.alpha_m:.4f} m, beta {self.beta_m:.4f} m"


def _prior_name(described: Any) -> str:
    """The prior's name from solve.json's description of it (``{"prior": "smooth", …}``), "" where it has none."""
    name = described.get("prior") if isinstance(described, dict) else None
    return name if isinstance(name, str) else ""


def calibration_line(doc: dict[str, Any]) -> str:
    """One blurred frame's self-calibration in words, from its solve.json document: the gain per channel and how
    far it is from the metadata's, the corners' illumination relative to the AIF's, the shift, roll and scale."""
    where = f"self-calibration f/{doc['f_number']:g}"
    if not doc["registered"]:
        return f"{where}: left out ({doc['reason']})"
    gains = "/".join(f"{g:.3f}" for g in doc["gain"])
    off = 100.0 * (sum(doc["gain"]) / len(doc["gain"]) - 1.0)
    dx, dy = doc["shift_px"]
    kept = [k for k, v in (doc.get("applied") or {}).items() if v is False]
    within = f"; left as it was, within the fit's precision: {', '.join(kept)}" if kept else ""
    return (f"{where}: gain R/G/B {gains} ({off:+.1f} % from the metadata), corners {doc['corner_illumination']:.3f} "
            f"of the AIF's, shift ({dx:+.2f}, {dy:+.2f}) px, roll {doc['rotation_deg']:+.3f}°, "
            f"scale {doc['scale']:.5f}{within}")  # fmt: skip


def _scores(doc: dict[str, Any]) -> str:
    return f"AbsRel {doc['abs_rel']:.3f}, RMSE {doc['rmse_m']:.3f} m, δ1 {doc['delta1']:.3f}"


def score_lines(metrics: dict[str, Any]) -> tuple[list[str], list[str]]:
    """What a person reads at the end of a scored solve, from metrics.json's content: the prediction's scores
    beside each baseline's (same pixels, same view), and the warnings (each one line)."""
    reference = metrics.get("reference", "RealSense")
    lines = [f"vs {reference} ({metrics['valid_pixels']} px, {metrics['view']} view): {_scores(metrics)}"]
    lines += [f"  {name}: {_scores(b)}" for name, b in metrics.get("baselines", {}).items()]
    return lines, list(metrics.get("warnings", []))


def print_scores(metrics: dict[str, Any]) -> None:
    """:func:`score_lines` printed: the scores on stdout, each warning on stderr."""
    from defocus_common.cli.args import terminal_safe, warn

    lines, warnings = score_lines(metrics)
    print("\n".join(terminal_safe(line) for line in lines))
    for warning in warnings:
        warn(warning)


def print_summary(summary: ResultSummary) -> None:
    """The lines both CLIs end a solve with: the scale and each frame's self-calibration (stdout), each warning and
    note (stderr), the scores."""
    from defocus_common.cli.args import terminal_safe, warn

    if summary.alpha_m is not None:
        print(summary.scale_words())
    for doc in summary.self_calibration:
        print(terminal_safe(calibration_line(doc)))
    for warning in summary.warnings:
        warn(warning)
    for note in summary.notes:
        warn(note, "note")
    if summary.metrics is not None:
        print_scores(summary.metrics)
