"""The scorers of one plan share their kernels and spectra (KernelMemo): the same residuals as scorers that share
nothing, the spectra built once a grid, held within their budget."""

import dataclasses

import numpy as np
import torch

from defocus_common.lens import ThinLens
from depth_server.optics.cross_residual import CrossResidual
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from depth_server.solver.hypotheses import coc_at_inverse
from depth_server.solver.scorer import SPECTRA_BYTES_PER_PIXEL, KernelMemo, plan_scoring
from depth_server.solver.volume_tiles import plan_tiles, tile_scorers


def _inputs(h: int = 48, w: int = 64) -> DefocusInputs:
    rng = np.random.default_rng(4)
    lenses = [ThinLens(0.05, 1.5, n, 6.41e-6) for n in (8.0, 4.0)]
    images = [torch.from_numpy(rng.uniform(0.1, 0.9, (1, 3, h, w)).astype(np.float32)) for _ in range(3)]
    frames = tuple(BlurredFrame(image, lens) for image, lens in zip(images[1:], lenses, strict=True))
    return DefocusInputs(images[0], frames, ThinLens(0.05, 1.5, 22.0, 6.41e-6))


def test_tiles_of_one_plan_score_as_scorers_that_share_nothing(monkeypatch):
    inputs = _inputs()
    plan = plan_scoring(inputs, 0.25)
    assert plan.kernel_memo.budget_bytes == SPECTRA_BYTES_PER_PIXEL * 48 * 64  # the frame's pixels set the budget
    plan = dataclasses.replace(plan, kernel_memo=KernelMemo(1 << 30))  # room for every spectrum below
    u = plan.hypotheses.inverse_depth
    built = []
    spectra = CrossResidual.symmetric_spectra
    monkeypatch.setattr(
        CrossResidual, "symmetric_spectra", lambda self, k: built.append(self.shape) or spectra(self, k)
    )
    tiles = plan_tiles(48, 64, 8, 16)  # 3 × 4 tiles with margins: the inner ones on one FFT grid, the edge ones not
    shared = list(tile_scorers(inputs, plan, tiles))
    alone = [dataclasses.replace(plan, noise_memo={}, kernel_memo=KernelMemo(1 << 30)) for _ in tiles]  # a plan a tile
    fresh = [next(tile_scorers(inputs, own, [tile]))[1] for own, tile in zip(alone, tiles, strict=True)]
    # hypotheses where every kernel blurs (none is the delta, whose residual a scorer keeps apart)
    cocs = torch.stack([coc_at_inverse(lens, u) for lens in [*inputs.lenses, inputs.aif_lens]])
    blurred = torch.nonzero(cocs.min(dim=0).values > 1.5)[:6, 0].tolist()
    assert len(blurred) == 6
    for k in blurred:
        for (_, scorer), own in zip(shared, fresh, strict=True):
            for r, reference in zip(scorer.scaled_residuals(u[k : k + 1]), own.scaled_residuals(u[k : k + 1]),
                                    strict=True):  # fmt: skip
                assert torch.equal(r, reference)
    grids = {scorer.residual.shape for _, scorer in shared}
    assert len(grids) > 1
    # the shared scorers built each hypothesis's three spectra (two frames, the AIF) once a grid, the fresh ones once
    # a tile
    assert len(built) == 6 * 3 * len(grids) + 6 * 3 * len(tiles)
    # a plan of one scorer (a frame swept whole) holds no spectrum: none would be asked for again
    assert plan.kernel_memo.held_bytes > 0 and all(own.kernel_memo.held_bytes == 0 for own in alone)


def test_the_spectra_are_held_within_their_budget_least_recently_used_first():
    spectrum = torch.zeros(1000, dtype=torch.float32)  # 4000 bytes
    memo = KernelMemo(3 * spectrum.nbytes)
    builds = []

    def build(name):
        return lambda: builds.append(name) or spectrum.clone()

    grid, alone = (64, 64), (32, 48)
    memo.scorer_on(grid)
    memo.scorer_on(alone)
    memo.spectrum(grid, ("a",), build("a"))  # one scorer on the grid: nothing is held
    memo.spectrum(grid, ("a",), build("a"))
    assert builds == ["a", "a"] and memo.held_bytes == 0
    memo.scorer_on(grid)
    for name in "abc":
        memo.spectrum(grid, (name,), build(name))
    memo.spectrum(grid, ("a",), build("a"))  # held: a is now the most recently used
    memo.spectrum(grid, ("d",), build("d"))  # over the budget: b, the least recently used, is let go
    assert builds == ["a", "a", "a", "b", "c", "d"] and memo.held_bytes == 3 * spectrum.nbytes
    for name in "cab":
        memo.spectrum(grid, (name,), build(name))
    memo.spectrum(alone, ("c",), build("c"))  # the same key on another grid is another spectrum, not held
    assert builds == ["a", "a", "a", "b", "c", "d", "b", "c"] and memo.held_bytes == 3 * spectrum.nbytes
