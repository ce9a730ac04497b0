"""Both sides of focus: the focus step of a frame taken after the focus was driven, fitted from the images, and the
side of the focus distance each pixel lies on.

An aperture bracket focused at F sees blur k·|1 − F·u| (u = 1/d): a point in front of the focus plane and one behind
it blur alike in every frame. A frame focused at F₂ blurs k₂·|1 − F₂·u|, with its zero elsewhere: with
Δ = 1/F₂ − 1/F the two sides predict blurs that differ by about 2·k·F·min(|u − 1/F|, |Δ|), so the cost volume over
both sides (:mod:`.cost_volume`, side "both") picks each pixel's side wherever the bracket sees blur. Inside the
depth of field the two sides fit alike; there the pixel is *undecided* (and choosing either costs little depth).

Δ is one number for the whole image, fitted here: the drive's direction gives its sign, and the lowest cost of the
cost volume, summed over the pixels, is lowest at the true Δ (a wrong one leaves the stepped frame's blur
disagreeing with the bracket's on either side). The volume is evaluated on the image's best-textured window at full
resolution over a geometric grid of the stepped frame's CoC at the bracket's focus distance, then refined by a
golden-section search in log Δ. One volume over the whole image at a reduced resolution then says which depths
the solve's volume need cover.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.results import SIDE_FAR, SIDE_NEAR, SIDE_UNDECIDED
from defocus_common.scene import FOCUS_STEPS
from depth_server.solver.cost_volume import CostVolumeResult, cost_volume
from depth_server.solver.filters import quantile
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.hypotheses import FAR_LIMIT_M, widest_coc_px

FIT_PIXELS = 30_000
"""The fit's volumes run on a window of about this many pixels, the image's best-textured, at full resolution (a
volume at a reduced one lands up to 25 % off on a step scene: decimation aliases what small CoCs tell apart)."""
OVERVIEW_SHORT_PX = 120
"""The depth range the solve's volume covers comes from one volume at about this many pixels on the shorter side."""
STEP_RANGE_PX = (0.5, 16.0)
"""The stepped frame's CoC at the bracket's focus distance searched over (px at the working resolution)."""
GRID = 7
GOLDEN_STEPS = 6
"""Evaluations of the golden-section search (its bracket shrinks to 0.618⁴ of two grid steps)."""
FIT_STEP_PX = 0.5
"""The CoC step between the fit's hypotheses (px at its resolution)."""
RANGE_QUANTILES = (0.002, 0.998)
RANGE_MARGIN_PX = 3.0
"""The depth range a coarser volume found, widened at either end by this much of the widest frame's CoC (px at the
working resolution), bounds the next. A margin in CoC, not in depth: far beyond the focus the CoC nears its value
at infinity, and a coarse volume that sees 6.6 m for 9.3 m is off by under a pixel there."""
LONE_SHARE = 0.01
"""Where fewer than this share of the coarse volume's confident pixels lie on one side of the focus (beyond
RANGE_MARGIN_PX of CoC from it), the scene lies on the other side alone, and its depth is solved there from the
bracket alone: on a one-sided scene both sides cost precision (each pixel's mirror on the other side competes with
it), and so does the stepped frame itself (a near step adds blur to a far scene)."""
SMALL_STEP_PX = 2.0
"""A fitted step under this CoC (px) is said to be too small: the README's advice is 3–5 px."""
HINT_FACTOR = 2.0
"""Where the body recorded the stepped frame's focus distance, the fit searches Δ within this factor of the step it
implies: a body's focus distance is coarse, but the mirror solution of a scene of one depth lies further off."""
SIDE_MARGIN = 0.2
"""A pixel's side is decided where one side's lowest cost is below the other's by more than this fraction."""


@dataclass(frozen=True)
class FocusStepFit:
    """The fitted step: ``diopters`` Δ = 1/F₂ − 1/F (1/m; > 0 when the focus moved nearer), ``focus_distance_m`` F₂,
    ``coc_step_px`` the stepped frame's CoC at the bracket's focus distance (px, working resolution), and the fit's
    ``evaluations`` ((Δ, mean lowest cost), in the order taken) on a window of ``window_px`` (w, h)."""

    direction: str
    diopters: float
    focus_distance_m: float
    coc_step_px: float
    evaluations: tuple[tuple[float, float], ...]
    window_px: tuple[int, int]
    seconds: float
    depth_range_m: tuple[float | None, float | None] = (None, None)
    """The depths the fit's volumes found (:func:`seen_range_m`; None: unbounded): what the solve's volume covers."""
    lone_side: str | None = None
    """"far" or "near" where the whole scene lies on that side of the focus distance (:func:`lone_side`), else None."""

    @property
    def bracket_focus_m(self) -> float:
        """The bracket's focus distance F (m): 1/F = 1/F₂ − Δ."""
        return 1.0 / (1.0 / self.focus_distance_m - self.diopters)

    def describe(self) -> dict[str, object]:
        return {
            "direction": self.direction,
            "diopters": round(self.diopters, 6),
            "focus_distance_m": round(self.focus_distance_m, 5),
            "coc_step_px": round(self.coc_step_px, 3),
            "evaluations": len(self.evaluations),
            "fit_window_px": list(self.window_px),
            "depth_range_m": list(self.depth_range_m),
            "lone_side": self.lone_side,
            "seconds": round(self.seconds, 3),
        }


def hinted_diopters(frame: BlurredFrame, bracket_focus_m: float) -> float | None:
    """The step Δ (1/m) the body's recorded focus distance of ``frame`` implies, None without one."""
    if frame.focus_hint_m is None or not frame.focus_hint_m > 0:
        return None
    return 1.0 / frame.focus_hint_m - 1.0 / bracket_focus_m


def stepped_lens(lens: ThinLens, bracket_focus_m: float, diopters: float) -> ThinLens:
    """``lens`` focused at 1 / (1/``bracket_focus_m`` + ``diopters``); InputError where that is not in front of the
    lens."""
    inverse = 1.0 / bracket_focus_m + diopters
    if inverse <= 0 or 1.0 / inverse <= lens.focal_length_m:
        raise InputError(f"a focus step of {diopters:+.4f} diopters from {bracket_focus_m:g} m leaves no focus "
                         "distance")  # fmt: skip
    return replace(lens, focus_distance_m=1.0 / inverse)


def coc_per_diopter_px(lens: ThinLens) -> float:
    """|dc/du| = k·F: the CoC (px) that one diopter of defocus gives at ``lens``'s aperture."""
    return lens.coc_scale_px * lens.focus_distance_m


def _reduced(inputs: DefocusInputs, scale: int) -> DefocusInputs:
    """``inputs`` at 1/``scale`` of the resolution: images box-averaged, every pitch × ``scale``."""
    if scale == 1:
        return inputs

    def pitch(lens: ThinLens) -> ThinLens:
        return replace(lens, pixel_pitch_m=lens.pixel_pitch_m * scale)

    def pooled(image: torch.Tensor) -> torch.Tensor:
        return F.avg_pool2d(image, scale)

    frames = tuple(replace(f, image=pooled(f.image), lens=pitch(f.lens)) for f in inputs.frames)
    diffraction = inputs.diffraction
    if diffraction is not None:
        diffraction = replace(diffraction, pixel_pitch_m=diffraction.pixel_pitch_m * scale)
    aif_lens = None if inputs.aif_lens is None else pitch(inputs.aif_lens)
    return replace(inputs, aif=pooled(inputs.aif), frames=frames, aif_lens=aif_lens, diffraction=diffraction)


def _cropped(inputs: DefocusInputs, pixels: int, margin: int) -> tuple[DefocusInputs, tuple[slice, slice]]:
    """``inputs`` cut to the window of about ``pixels`` (the image's aspect) whose AIF has the most gradient energy
    ``margin`` px inside its edges, and the window's inner part: ``margin`` px in from every edge the cut made (blur
    from beyond it reached the frames, not the model; the image's own edges the model holds exactly)."""
    h, w = inputs.aif.shape[-2:]
    factor = min(1.0, math.sqrt(pixels / (h * w)))
    ch, cw = (
        max(min(h, round(h * factor)), min(h, 2 * margin + 16)),
        max(min(w, round(w * factor)), min(w, 2 * margin + 16)),
    )
    luminance = inputs.aif.mean(dim=1, keepdim=True).double()
    energy = (luminance[..., 1:, :-1] - luminance[..., :-1, :-1]) ** 2 + (
        luminance[..., :-1, 1:] - luminance[..., :-1, :-1]
    ) ** 2
    ih, iw = ch - 2 * margin, cw - 2 * margin
    window = F.avg_pool2d(energy, (min(ih, energy.shape[-2]), min(iw, energy.shape[-1])), stride=8)
    row, col = divmod(int(window.flatten().argmax()), window.shape[-1])
    top, left = min(8 * row, h - ch), min(8 * col, w - cw)
    box = (slice(top, top + ch), slice(left, left + cw))

    def cut(image: torch.Tensor) -> torch.Tensor:
        return image[..., box[0], box[1]]

    def inside(start: int, size: int, whole: int) -> slice:  # only a cut edge loses what blurred in across it
        return slice(margin if start > 0 else 0, size - margin if start + size < whole else size)

    frames = tuple(replace(f, image=cut(f.image)) for f in inputs.frames)
    return replace(inputs, aif=cut(inputs.aif), frames=frames), (inside(top, ch, h), inside(left, cw, w))


def fit_focus_step(inputs: DefocusInputs) -> FocusStepFit:
    """Δ of ``inputs``' focus-stepped frame (exactly one, its ``focus_step`` the drive's direction), side "both".

    The mean lowest cost of the cost volume on the best-textured window of about FIT_PIXELS over a geometric grid of
    the stepped frame's CoC at the bracket's focus distance in STEP_RANGE_PX, then a golden-section search in log Δ
    between the lowest point's neighbours (the volumes now over the depths the grid's best found), ended by the
    parabola through its lowest three; then the depth range of one volume over the whole image at about
    OVERVIEW_SHORT_PX (:attr:`FocusStepFit.depth_range_m`)."""
    stepped = [i for i, f in enumerate(inputs.frames) if f.focus_step is not None]
    if len(stepped) != 1:
        raise InputError(f"a focus-step fit needs exactly one focus-stepped frame, got {len(stepped)}")
    index = stepped[0]
    frame = inputs.frames[index]
    if frame.focus_step not in FOCUS_STEPS:
        raise InputError(f"focus_step must be one of {FOCUS_STEPS}, got {frame.focus_step!r}")
    start = time.perf_counter()
    focus = inputs.focus_distance_m
    sign = 1.0 if frame.focus_step == "near" else -1.0
    base = replace(frame.lens, focus_distance_m=focus)
    per_diopter = coc_per_diopter_px(base)
    seen: dict[float, float] = {}
    best_volume: list = []  # the lowest evaluation's value and volume

    def objective(at: DefocusInputs, log_delta: float, record: bool = False) -> float:
        lens = stepped_lens(at.frames[index].lens, focus, sign * math.exp(log_delta))
        frames = list(at.frames)
        frames[index] = replace(frames[index], lens=lens)
        volume = cost_volume(replace(at, frames=tuple(frames)), step_px=FIT_STEP_PX)
        value = float(volume.cost[..., inner[0], inner[1]].mean())
        if not best_volume or value < best_volume[0]:
            best_volume[:] = [value, volume]
        if record:
            seen[log_delta] = value
        return value

    lo, hi = (math.log(px / per_diopter) for px in STEP_RANGE_PX)
    # a near step cannot focus inside the focal length, a far one beyond infinity
    limit = 1.0 / base.focal_length_m - 1.0 / focus if sign > 0 else 1.0 / focus
    hi = min(hi, math.log(0.95 * limit))
    hint = hinted_diopters(frame, focus)
    if hint is not None and sign * hint > 0:  # a single depth fits two steps (its side's and its mirror's)
        lo, hi = max(lo, math.log(abs(hint) / HINT_FACTOR)), min(hi, math.log(abs(hint) * HINT_FACTOR))
        if lo >= hi:  # the hint and the CoC range disagree: the images decide
            lo, hi = (math.log(px / per_diopter) for px in STEP_RANGE_PX)
            hi = min(hi, math.log(0.95 * limit))
    margin = math.ceil(widest_coc_px([*inputs.lenses, *([inputs.aif_lens] if inputs.aif_lens else [])], "both",
                                      inputs.near_m, inputs.far_m) / 2) + 2  # fmt: skip
    window, inner = _cropped(replace(inputs, side="both"), FIT_PIXELS, margin)
    grid = [lo + (hi - lo) * i / (GRID - 1) for i in range(GRID)]
    values = [objective(window, x, record=True) for x in grid]
    best = min(range(GRID), key=values.__getitem__)
    near_m, far_m = seen_range_m(best_volume[1], inputs)  # what the search's volumes on this window need cover
    narrowed = replace(window, near_m=near_m, far_m=far_m)
    a, b = grid[max(best - 1, 0)], grid[min(best + 1, GRID - 1)]
    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = objective(narrowed, c, record=True), objective(narrowed, d, record=True)
    for _ in range(GOLDEN_STEPS - 2):  # the minimum of a unimodal curve stays within [a, b]
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = objective(narrowed, c, record=True)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = objective(narrowed, d, record=True)
    ranked = sorted(seen, key=seen.__getitem__)[:3]
    x = _parabola_minimum(sorted(ranked), [seen[p] for p in sorted(ranked)])
    delta = sign * math.exp(x)
    lens = stepped_lens(frame.lens, focus, delta)
    evaluations = tuple((sign * math.exp(k), v) for k, v in seen.items())
    # the depths the whole image holds, from one volume at a reduced resolution: what the solve's volume need cover
    overview = _reduced(replace(inputs, side="both"), max(1, round(min(inputs.aif.shape[-2:]) / OVERVIEW_SHORT_PX)))
    frames = list(overview.frames)
    frames[index] = replace(frames[index], lens=stepped_lens(frames[index].lens, focus, delta))
    whole = cost_volume(replace(overview, frames=tuple(frames)), step_px=FIT_STEP_PX)
    size = (window.aif.shape[-1], window.aif.shape[-2])
    return FocusStepFit(frame.focus_step, delta, lens.focus_distance_m, per_diopter * abs(delta), evaluations, size,
                        time.perf_counter() - start, seen_range_m(whole, inputs), lone_side(whole, inputs))  # fmt: skip


def _confident_inverse(volume: CostVolumeResult) -> torch.Tensor:
    """The inverse depths (1/m) of the volume's more confident half of the pixels, flat."""
    inverse, confidence = volume.inverse_depth.flatten().double(), volume.confidence.flatten().double()
    return inverse[confidence >= confidence.median()]


def _margin_diopters(inputs: DefocusInputs) -> float:
    """RANGE_MARGIN_PX of the widest bracket frame's CoC, in diopters."""
    return RANGE_MARGIN_PX / max(coc_per_diopter_px(f.lens) for f in inputs.frames if f.focus_step is None)


def lone_side(volume: CostVolumeResult, inputs: DefocusInputs) -> str | None:
    """ "far" ("near") where under LONE_SHARE of ``volume``'s (side "both") confident pixels lie nearer (farther)
    than the focus distance by more than RANGE_MARGIN_PX of CoC; None where the scene holds both sides."""
    kept = _confident_inverse(volume)
    if kept.numel() < 16:
        return None
    at, margin = 1.0 / inputs.focus_distance_m, _margin_diopters(inputs)
    nearer, farther = (float(share.double().mean()) for share in (kept > at + margin, kept < at - margin))
    if max(nearer, farther) < 0.5:  # most of the scene within the depth of field: nothing says it is one-sided
        return None
    return "far" if nearer < LONE_SHARE else "near" if farther < LONE_SHARE else None


def seen_range_m(volume: CostVolumeResult, inputs: DefocusInputs) -> tuple[float | None, float | None]:
    """The depths (m) a volume's more confident half of the pixels found, widened by RANGE_MARGIN_PX (None:
    unbounded, or the inputs' own bound), within the inputs' bounds and holding the focus distance: what a finer
    volume need cover."""
    kept = _confident_inverse(volume)
    if kept.numel() < 16:
        return inputs.near_m, inputs.far_m
    low, high = (float(quantile(kept, q)) for q in RANGE_QUANTILES)  # 1/m
    at, margin = 1.0 / inputs.focus_distance_m, _margin_diopters(inputs)
    near = 1.0 / (max(high, at) + margin)
    farthest = min(low, at) - margin
    far = None if farthest <= 2.0 / FAR_LIMIT_M else 1.0 / farthest
    near = near if inputs.near_m is None else max(near, inputs.near_m)
    if inputs.far_m is not None:
        far = inputs.far_m if far is None else min(far, inputs.far_m)
    return near, far


def _parabola_minimum(xs: list[float], ys: list[float]) -> float:
    """The vertex of the parabola through three points, kept within them (their lowest where it opens downward)."""
    (x0, x1, x2), (y0, y1, y2) = xs, ys
    denominator = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / denominator
    b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / denominator
    if a <= 0:
        return xs[min(range(3), key=ys.__getitem__)]
    return min(max(-b / (2 * a), x0), x2)


def side_map(depth_m: torch.Tensor, side_margin: torch.Tensor, focus_distance_m: float) -> torch.Tensor:
    """[1, 1, H, W] uint8: SIDE_NEAR / SIDE_FAR where the depth lies before / beyond ``focus_distance_m`` and the cost
    volume's ``side_margin`` says the same by more than SIDE_MARGIN; SIDE_UNDECIDED elsewhere (within the depth of
    field, or where the filled and filtered depth left the side its own costs chose)."""
    near = depth_m < focus_distance_m
    decided = torch.where(near, side_margin > SIDE_MARGIN, side_margin < -SIDE_MARGIN)
    side = torch.where(near, SIDE_NEAR, SIDE_FAR).to(torch.uint8)
    return torch.where(decided, side, torch.full_like(side, SIDE_UNDECIDED))


def lone_side_map(depth_m: torch.Tensor, side: str, lens: ThinLens) -> torch.Tensor:
    """[1, 1, H, W] uint8 for a scene that lies on ``side`` alone (:func:`lone_side`): that side's code, and
    SIDE_UNDECIDED where ``lens`` (the bracket's widest) blurs by under a pixel (the depth of field)."""
    code = SIDE_FAR if side == "far" else SIDE_NEAR
    blurred = lens.coc_scale_px * (1.0 - lens.focus_distance_m / depth_m).abs() >= 1.0
    return torch.where(blurred, code, SIDE_UNDECIDED).to(torch.uint8)


def step_note(fit: FocusStepFit, side: torch.Tensor | None) -> str:
    """What the fit found, and (``side``: the side map) how many pixels each side holds, in words."""
    text = (
        f"focus step {fit.direction}: fitted {fit.diopters:+.4f} diopters, the frame focused at "
        f"{fit.focus_distance_m:.3f} m ({fit.coc_step_px:.2f} px of CoC at the bracket's focus distance)"
    )
    near, far = fit.depth_range_m
    if fit.lone_side == "far":  # the volume then covered that side alone
        near = max(near or 0.0, fit.bracket_focus_m)
    elif fit.lone_side == "near":
        far = fit.bracket_focus_m if far is None else min(far, fit.bracket_focus_m)
    if near is not None or far is not None:
        shown = "∞" if far is None else f"{far:.2f}"
        text += f"; the cost volume covered {near or 0:.2f}–{shown} m, what a coarser volume found"
    if fit.coc_step_px < SMALL_STEP_PX:
        text += (f"; a step of under {SMALL_STEP_PX:g} px of CoC is fitted poorly (on a scene of little relief it "
                 "can cost a few % of depth): step the focus further")  # fmt: skip
    if fit.lone_side is not None:
        text += (f"; it found the whole scene {'beyond' if fit.lone_side == 'far' else 'in front of'} the focus "
                 f"distance, so its depth was solved from the bracket alone, on the {fit.lone_side} side")  # fmt: skip
    if side is None:
        return text
    total = side.numel()
    shares = [float((side == code).sum()) / total for code in (SIDE_NEAR, SIDE_FAR, SIDE_UNDECIDED)]
    return text + (f"; near {shares[0]:.0%}, far {shares[1]:.0%}, undecided (within the depth of field) "
                   f"{shares[2]:.0%} of the pixels")  # fmt: skip
