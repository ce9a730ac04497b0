"""Render the shipped sample RGB-D frame through the defocus forward model and write viewable files."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from defocus_common.errors import InputError
from defocus_common.files import refuse_overwrite
from defocus_common.lens import ThinLens
from defocus_common.sample import fill_invalid_nearest, linear_to_srgb8, load_sample_scene
from depth_server.optics.coc import coc_diameter_px
from depth_server.optics.render import render_defocus


def render_sample(
    out_dir: Path,
    lens: ThinLens,
    f_numbers: Sequence[float],
    *,
    psf: str = "disc",
    max_window: int = 63,
    device: str = "cpu",
) -> dict:
    """Blur the sample frame at each f-number and write ``aif.png``, ``blurred_f{N}.png``, ``coc_f{N}.png``.

    Depth holes of the sample are filled from the nearest valid pixel. ``lens`` gives the focal length,
    focus distance and pixel pitch; its f-number is replaced by each of ``f_numbers``. Writes and
    returns a summary (``render.json``): per f-number the CoC range in pixels and the seconds taken.
    Refuses to overwrite files that are already in ``out_dir``.
    """
    if not f_numbers:
        raise InputError("f_numbers must name at least one aperture")
    lenses = [lens.with_f_number(n) for n in f_numbers]  # validates every f-number before writing
    out_dir = Path(out_dir)
    names = ["aif.png", "render.json"] + [f"{kind}_f{n:g}.png" for n in f_numbers for kind in ("blurred", "coc")]
    refuse_overwrite(out_dir, names)
    out_dir.mkdir(parents=True, exist_ok=True)

    scene = load_sample_scene()
    aif = torch.from_numpy(scene.rgb_linear).permute(2, 0, 1)[None].contiguous().to(device)
    depth = torch.from_numpy(fill_invalid_nearest(scene.depth_m))[None, None].to(device)
    Image.fromarray(linear_to_srgb8(scene.rgb_linear)).save(out_dir / "aif.png")
    summary: dict = {
        "sample": str(scene.source),
        "lens": {
            "focal_length_m": lens.focal_length_m,
            "focus_distance_m": lens.focus_distance_m,
            "pixel_pitch_m": lens.pixel_pitch_m,
        },
        "depth_range_m": [float(depth.min()), float(depth.max())],
        "psf": psf,
        "max_window": max_window,
        "renders": [],
    }
    for n, stopped in zip(f_numbers, lenses, strict=True):
        start = time.perf_counter()
        with torch.no_grad():
            blurred = render_defocus(aif, depth, stopped, psf=psf, max_window=max_window)
        seconds = time.perf_counter() - start
        coc = coc_diameter_px(depth, stopped)[0, 0].cpu().numpy()
        Image.fromarray(linear_to_srgb8(blurred[0].permute(1, 2, 0).cpu().numpy())).save(
            out_dir / f"blurred_f{n:g}.png"
        )
        Image.fromarray(np.round(255.0 * coc / max(float(coc.max()), 1e-12)).astype(np.uint8)).save(
            out_dir / f"coc_f{n:g}.png"
        )
        summary["renders"].append(
            {"f_number": n, "coc_px": [float(coc.min()), float(coc.max())], "seconds": round(seconds, 4)}
        )
    (out_dir / "render.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
