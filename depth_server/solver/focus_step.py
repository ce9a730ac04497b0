"""Both sides of focus: the focus step of a frame taken after the focus was driven, fitted from the images, and the
side of the focus distance each pixel lies on.

An aperture bracket focused at F sees blur k·|1 − F·u| (u = 1/d): a point in front of the focus plane and one behind
it blur alike in every frame. A frame focused at F₂ blurs k₂·|1 − F₂·u|, with its zero elsewhere: with
Δ = 1/F₂ − 1/F the two sides predict blurs that differ by about 2·k·F·min(|u − 1/F|, |Δ|), so the cost volume over
both sides (:mod:`.cost_volume`, side "both") picks each pixel's side wherever the bracket sees blur. Inside the
depth of field the two sides fit alike; there the pixel is *undecided* (and choosing either costs little depth).

Δ is one number for the whole image, fitted here (the drive's direction gives its sign) on the image's best-textured
window at full resolution. The bracket's frames share one focus distance, so they tell each pixel's defocus
|u − 1/F| but not its sign: 1/F ± |u − 1/F| fit them alike. At the true Δ the stepped frame fits one of the two at
every pixel. So a grid over the stepped frame's CoC at the bracket's focus distance first scores every frame at
each pixel's two depths, from one cost volume of the bracket alone (each evaluation then scores one frame at two
depths a pixel, not a volume, and from tables of its kernels' convolutions that serve every trial:
:mod:`.stepped_table`). That brackets Δ. A golden-section search in log Δ narrows it, each pixel at its
bracket's own depth on either side. The cost volume over both sides ends it: its lowest cost, the log averaged over
the window (a wrong Δ leaves the stepped frame's blur disagreeing with the bracket's on either side), over the depths
the bracket's defocus reaches, at a few Δ around the search's, and the parabola through the lowest three. One volume
over the whole image at a reduced resolution then says which depths the solve's volume need cover.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.results import SIDE_FAR, SIDE_NEAR, SIDE_UNDECIDED
from defocus_common.scene import FOCUS_STEPS
from depth_server.solver.cost_volume import CostVolumeResult, cost_volume
from depth_server.solver.filters import quantile
from depth_server.solver.folded_volume import costs_at, folded_bracket, folded_cost_volume, mirrored_depths
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.hypotheses import FAR_LIMIT_M, coc_slope_px, widest_coc_px
from depth_server.solver.stepped_table import SteppedCosts
from depth_server.solver.volume_depth import FILL_QUANTILE, SIDE_MARGIN

FIT_PIXELS = 20_000
"""The fit runs on a window of about this many pixels, the image's best-textured, at full resolution (a volume at a
reduced one lands up to 25 % off on a step scene: decimation aliases what small CoCs tell apart). A window must hold
more than one depth: a plane fits its mirror step as well (:data:`HINT_FACTOR`). At 12,500 px the step scene's window
at 0.26 D took the mirror (+113 %); at 20,000 every case of ``bench.side_bench`` is within 0.6 % in two seeds of
noise, in 0.6 of the time 30,000 took (which fitted the TUM frame at 0.14 D 2.9 % long). On the simulated DSLR body
(``capture-agent simulate --focus-step near:2 --pixel-pitch-um 32 --focus-m 2.4``, seeds 0–2): −1.7 / +1.9 / −2.2 %
at 20,000 px, +0.0 / +3.0 / −1.2 % at 30,000."""
OVERVIEW_SHORT_PX = 120
"""The depth range the solve's volume covers comes from one volume at about this many pixels on the shorter side."""
STEP_RANGE_PX = (0.5, 16.0)
"""The stepped frame's CoC at the bracket's focus distance searched over (px at the working resolution)."""
GRID = 9
BRACKET_STEPS = 2
"""The search runs between the grid points this many steps either side of the grid's lowest: the grid's objective
is flat near the true step, and on a scene with textureless parts its lowest point lies up to a step off."""
GOLDEN_STEPS = 7
"""Evaluations of the golden-section search (its bracket shrinks to 0.618⁵ of four grid steps). The grid and the
search score each pixel at the bracket's own estimate of its depth, either side, from the tables of
:class:`~.stepped_table.SteppedCosts` (the 16 scorings of the step scene at 640×480: 0.6–1.2 s scored anew, 0.12 s
with the tables' build). On the TUM frame they land up to 6 % short of the step (where the bracket's depth is poor
the stepped frame fits a shorter one). The grid once scored each pixel within ±1 px of CoC of that estimate (18
depths, 2.3× the time), and bracketed the same Δ on every scene and step of ``bench.side_bench``."""
VOLUME_SPACING, VOLUME_WALK = 0.03, 5
"""Then the solve's own volume over both sides (:func:`~.folded_volume.folded_cost_volume`, the bracket's volume
computed once) at the search's Δ and VOLUME_SPACING (in log Δ, 3 %) either side, and on by that spacing (at most
VOLUME_WALK more) until its lowest has one either side: 3–6 volumes, and the fit's Δ at 0.14 / 0.2 / 0.26 D the
step scene's +0.4 / −0.1 / +0.5 %, the slant's −0.1 / −0.1 / −0.0 %, the TUM frame's +0.5 / −0.2 / −0.1 % (on a
30,000 px window, with the volume of all the frames over both sides, 1.7× the time: within 2.9 % alike; the golden
section alone: the TUM frame −5.9 / −2.6 %)."""
FIT_STEP_PX = 0.5
"""The CoC step between the hypotheses of the fit's cost volumes (px)."""
FIT_WINDOW_PX = 7
"""The box each pixel's costs are averaged over (the cost volume's)."""
RANGE_QUANTILES = (0.002, 0.998)
TRUSTED_SHARE = 1.0 - FILL_QUANTILE
"""The depth range and the lone side are read from the pixels the depth map trusts
(:func:`~.volume_depth.fill_unconfident`), not from the more confident half. Over both sides whole parts of a scene
share a low confidence: where the mirror on the other side fits nearly as well, or where every frame blurs and the
cost curve is flat. On a slant from 1.2 m the range read from that half ended at 1.35 m or at 2.2 m as Δ moved by
0.2 % (the solve's AbsRel 0.004 → 0.017). On a step 1.5 | 3.5 m the far half's confidence was a fiftieth of the
near half's, and the scene was taken to lie wholly in front of the focus."""
RANGE_MARGIN_PX = 3.0
"""The depth range a coarser volume found, widened at either end by this much of the widest frame's CoC (px at the
working resolution), bounds the next. A margin in CoC, not in depth: far beyond the focus the CoC nears its value
at infinity, and a coarse volume that sees 6.6 m for 9.3 m is off by under a pixel there."""
OVERVIEW_MARGIN_PX = 0.75
"""The whole image's volume (at about OVERVIEW_SHORT_PX) is off by a share of its own pixels of CoC, whatever the
working resolution: its range is widened by at least this much of its own CoC (RANGE_MARGIN_PX at 640×480, where it
is a quarter of the resolution; at 1600×1200, a tenth, 7.5 px of the working CoC). At 3 px there the range of a
slant from 1.2 m began at 1.29 m, and its nearest 2 % came out 7 % off."""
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


@dataclass(frozen=True)
class FocusStepFit:
    """The fitted step: ``diopters`` Δ = 1/F₂ − 1/F (1/m; > 0 when the focus moved nearer), ``focus_distance_m`` F₂,
    ``coc_step_px`` the stepped frame's CoC at the bracket's focus distance (px, working resolution), and the
    cost volumes' ``evaluations`` ((Δ, :func:`_log_mean` of the volume's lowest cost), in the order
    taken) on a window of ``window_px`` (w, h)."""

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

    On the best-textured window of about FIT_PIXELS: over a geometric grid of the stepped frame's CoC at the bracket's
    focus distance in STEP_RANGE_PX, each pixel's lower cost at the two depths the bracket's estimate gives it
    (:func:`_defocus_band`, :func:`_lowest_joint_cost`); then between the grid points BRACKET_STEPS either side of
    its lowest a golden-section search in log Δ of the same; then the log mean lowest cost of the solve's volume over
    both sides (:func:`~.folded_volume.folded_cost_volume`, within the depths the bracket's defocus reaches) at the
    search's Δ and VOLUME_SPACING apart until the lowest lies between two, and the parabola through the lowest three;
    then the depth range of one volume over the whole image at about OVERVIEW_SHORT_PX
    (:attr:`FocusStepFit.depth_range_m`)."""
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
    margin = math.ceil(widest_coc_px(inputs.kernel_lenses, "both", inputs.near_m, inputs.far_m) / 2) + 2
    window, inner = _cropped(replace(inputs, side="both"), FIT_PIXELS, margin)
    band = _defocus_band(window)
    scored = SteppedCosts(window, band.mirrored, FIT_WINDOW_PX)

    def lens_at(log_delta: float) -> ThinLens:
        return stepped_lens(frame.lens, focus, sign * math.exp(log_delta))

    def rough(log_delta: float) -> float:  # each pixel at the bracket's own estimate of its depth, either side
        joint = _lowest_joint_cost(band, scored.costs(lens_at(log_delta)), window.stepped_share)
        return _log_mean(joint[..., inner[0], inner[1]])

    narrowed = replace(window, near_m=band.range_m[0], far_m=band.range_m[1])
    narrowed_scored = SteppedCosts(narrowed, mirrored_depths(narrowed, band.volume)[0], FIT_WINDOW_PX, shared=scored)
    seen: dict[float, float] = {}

    def objective(log_delta: float) -> float:  # the solve's own volume over both sides of the focus
        lens, frames = lens_at(log_delta), list(narrowed.frames)
        frames[index] = replace(frames[index], lens=lens)
        volume = folded_cost_volume(replace(narrowed, frames=tuple(frames)), step_px=FIT_STEP_PX, bracket=band.volume,
                                    stepped_costs=narrowed_scored.costs(lens))  # fmt: skip
        seen[log_delta] = _log_mean(volume.cost[..., inner[0], inner[1]])
        return seen[log_delta]

    grid = [lo + (hi - lo) * i / (GRID - 1) for i in range(GRID)]
    scored.reserve([lens_at(lo), lens_at(hi)])
    values = [rough(x) for x in grid]
    best = min(range(GRID), key=values.__getitem__)
    a, b = grid[max(best - BRACKET_STEPS, 0)], grid[min(best + BRACKET_STEPS, GRID - 1)]
    x = _lowest_of(_golden_section(rough, a, b, GOLDEN_STEPS))
    for step in (-VOLUME_SPACING, 0.0, VOLUME_SPACING):
        objective(x + step)
    for _ in range(VOLUME_WALK):  # on until the lowest volume has one on either side
        low = min(seen, key=seen.__getitem__)
        if min(seen) < low < max(seen):
            break
        objective(low + (VOLUME_SPACING if low == max(seen) else -VOLUME_SPACING))
    x = _lowest_of(seen)
    delta = sign * math.exp(x)
    lens = lens_at(x)
    evaluations = tuple((sign * math.exp(k), v) for k, v in seen.items())
    # the depths the whole image holds, from one volume at a reduced resolution: what the solve's volume need cover
    scale = max(1, round(min(inputs.aif.shape[-2:]) / OVERVIEW_SHORT_PX))
    overview = _reduced(replace(inputs, side="both"), scale)
    frames = list(overview.frames)
    frames[index] = replace(frames[index], lens=stepped_lens(frames[index].lens, focus, delta))
    whole = cost_volume(replace(overview, frames=tuple(frames)), step_px=FIT_STEP_PX)
    # light from beyond the frame's edge, and the stepped frame's registration, reach in as far as the widest blur
    edge = math.ceil(widest_coc_px(overview.kernel_lenses, "both", inputs.near_m, inputs.far_m)) + 2
    margin_px = max(RANGE_MARGIN_PX, OVERVIEW_MARGIN_PX * scale)
    size = (window.aif.shape[-1], window.aif.shape[-2])
    return FocusStepFit(frame.focus_step, delta, lens.focus_distance_m, per_diopter * abs(delta), evaluations, size,
                        time.perf_counter() - start, seen_range_m(whole, inputs, edge, margin_px),
                        lone_side(whole, inputs, edge, margin_px))  # fmt: skip


def _golden_section(objective: Callable[[float], float], a: float, b: float, steps: int) -> dict[float, float]:
    """``steps`` evaluations of a golden-section search for the minimum of ``objective`` in [a, b]: {x: value}."""
    seen: dict[float, float] = {}

    def value(x: float) -> float:
        seen[x] = objective(x)
        return seen[x]

    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = value(c), value(d)
    for _ in range(steps - 2):  # the minimum of a unimodal curve stays within [a, b]
        if fc <= fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = value(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = value(d)
    return seen


def _lowest_of(seen: dict[float, float]) -> float:
    """The minimum of the parabola through the lowest three of ``seen`` ({x: value})."""
    ranked = sorted(sorted(seen, key=seen.__getitem__)[:3])
    return _parabola_minimum(ranked, [seen[p] for p in ranked])


def _log_mean(cost: torch.Tensor) -> float:
    """The mean log of the finite ``cost`` values: what the fit minimises. Each pixel has its say alike; the plain mean
    is a few pixels' (where nothing fits well, at depth edges: it is 30× the median on a step scene), and they fit a
    step 1 % off where the rest fit the true one (which sets the far side's depth 0.5 % off)."""
    finite = cost[torch.isfinite(cost)].double()
    return float(finite.clamp_min(1e-30).log().mean())


@dataclass(frozen=True)
class _Band:
    """What each pixel is tried at: ``volume`` the bracket's over the defocus m
    (:func:`~.folded_volume.folded_bracket`), ``bracket`` [1, 1, H, W] the bracket's cost at m, alike on either side
    of F, and ``mirrored`` [2, 1, H, W] the two depths 1/F ± m (1/m; near first), ``valid`` where each lies within
    the depth range (:func:`~.folded_volume.mirrored_depths`)."""

    volume: CostVolumeResult
    bracket: torch.Tensor
    mirrored: torch.Tensor
    valid: torch.Tensor
    range_m: tuple[float | None, float | None]
    """The depths either side of F that the bracket's defocus reaches (:func:`mirrored_range_m`)."""


def _defocus_band(inputs: DefocusInputs) -> _Band:
    """The bracket's part of each pixel's trial (:class:`_Band`): the bracket's frames share one focus distance F, so
    its cost is the same at 1/F + m and 1/F − m; its cost volume over the larger of the two sides' defocus ranges
    gives each pixel's m."""
    bracket = folded_bracket(inputs)
    volume = cost_volume(bracket, window=FIT_WINDOW_PX)
    return _Band(volume, costs_at(bracket, volume.inverse_depth.double(), FIT_WINDOW_PX),
                 *mirrored_depths(inputs, volume), mirrored_range_m(volume, inputs))  # fmt: skip


def _lowest_joint_cost(band: _Band, stepped: torch.Tensor, share: float) -> torch.Tensor:
    """[1, 1, H, W]: each pixel's lower joint cost at its two mirrored depths: the bracket's and the focus-stepped
    frame's (``stepped`` [2, 1, H, W], :class:`~.stepped_table.SteppedCosts`), ``share`` the stepped frame's; inf where
    neither depth is in the range."""
    joint = (1.0 - share) * band.bracket.double() + share * stepped.double()
    return torch.where(band.valid, joint, math.inf).amin(dim=0, keepdim=True)


def _confident_inverse(volume: CostVolumeResult, edge: int = 0) -> torch.Tensor:
    """The inverse depths (1/m) of the volume's TRUSTED_SHARE most confident pixels ``edge`` px or more inside the
    frame's edges (where the frame is too small for that, all of it), flat."""
    h, w = volume.inverse_depth.shape[-2:]
    if min(h, w) > 4 * edge:
        inside = (..., slice(edge, h - edge), slice(edge, w - edge))
    else:
        inside = (...,)
    inverse = volume.inverse_depth[inside].flatten().double()
    confidence = volume.confidence[inside].flatten().double()
    return inverse[confidence >= quantile(confidence, 1.0 - TRUSTED_SHARE)]


def bracket_coc_per_diopter_px(inputs: DefocusInputs) -> float:
    """The widest bracket frame's :func:`coc_per_diopter_px` (a focus-stepped frame left out)."""
    return coc_slope_px(inputs.bracket.lenses)


def _margin_diopters(inputs: DefocusInputs, margin_px: float) -> float:
    """``margin_px`` of the widest bracket frame's CoC, in diopters."""
    return margin_px / bracket_coc_per_diopter_px(inputs)


def lone_side(
    volume: CostVolumeResult, inputs: DefocusInputs, edge: int = 0, margin_px: float = RANGE_MARGIN_PX
) -> str | None:
    """ "far" ("near") where under LONE_SHARE of ``volume``'s (side "both") trusted pixels (:func:`_confident_inverse`)
    ``edge`` px or more inside the frame's edges lie nearer (farther) than the focus distance by more than
    ``margin_px`` of CoC; None where the scene holds both sides. Near an edge the frames hold light from beyond it
    that the model has not (and a focus-stepped frame, registered with a scale, lacks some): a scene wholly beyond
    the focus had 5 % of its confident pixels found near, nearly all within its widest blur of the edge."""
    kept = _confident_inverse(volume, edge)
    if kept.numel() < 16:
        return None
    at, margin = 1.0 / inputs.focus_distance_m, _margin_diopters(inputs, margin_px)
    nearer, farther = (float(share.double().mean()) for share in (kept > at + margin, kept < at - margin))
    if max(nearer, farther) < 0.5:  # most of the scene within the depth of field: nothing says it is one-sided
        return None
    return "far" if nearer < LONE_SHARE else "near" if farther < LONE_SHARE else None


def seen_range_m(
    volume: CostVolumeResult, inputs: DefocusInputs, edge: int = 0, margin_px: float = RANGE_MARGIN_PX
) -> tuple[float | None, float | None]:
    """The depths (m) a volume's trusted pixels (:func:`_confident_inverse`, ``edge`` px or more inside the frame's
    edges) found, widened by ``margin_px`` of CoC (None: unbounded, or the inputs' own bound), within the inputs'
    bounds and holding the focus distance: what a finer volume need cover."""
    kept = _confident_inverse(volume, edge)
    if kept.numel() < 16:
        return inputs.near_m, inputs.far_m
    low, high = (float(quantile(kept, q)) for q in RANGE_QUANTILES)  # 1/m
    at = 1.0 / inputs.focus_distance_m
    return _widened_range_m(max(high, at), min(low, at), inputs, margin_px)


def mirrored_range_m(volume: CostVolumeResult, inputs: DefocusInputs) -> tuple[float | None, float | None]:
    """As :func:`seen_range_m`, for a volume of the bracket alone (one focus distance F, side "near"): the defocus
    |u − 1/F| its confident pixels found, taken on both sides of F (it cannot tell which)."""
    kept = _confident_inverse(volume)
    if kept.numel() < 16:
        return inputs.near_m, inputs.far_m
    at = 1.0 / inputs.focus_distance_m
    reach = float(quantile((kept - at).abs(), RANGE_QUANTILES[1]))
    return _widened_range_m(at + reach, at - reach, inputs, RANGE_MARGIN_PX)


def _widened_range_m(
    nearest: float, farthest: float, inputs: DefocusInputs, margin_px: float
) -> tuple[float | None, float | None]:
    """The depths (m) from inverse depth ``nearest`` to ``farthest`` (1/m), each widened by ``margin_px`` of the
    widest bracket frame's CoC, within ``inputs``' bounds; None for a far end at infinity."""
    margin = _margin_diopters(inputs, margin_px)
    near = 1.0 / (nearest + margin)
    far = None if farthest - margin <= 2.0 / FAR_LIMIT_M else 1.0 / (farthest - margin)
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
