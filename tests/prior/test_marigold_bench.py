"""``bench.marigold_bench`` measures what it prints: its seconds per iteration come from the iterations alone, not
from the cost volume's hypotheses that report through the same progress callback, and its initialisation is timed
apart (the tiny configuration on the CPU, as ``--dry-run`` runs it)."""

from __future__ import annotations

import torch

from bench import marigold_bench as bench
from defocus_common.lens import PAPER_LENS
from depth_server.solver.frames import BlurredFrame


def test_seconds_per_iteration_count_the_iterations_only():
    assert bench.iteration_seconds(10.0, [12.0, 12.5, 13.5]) == [2.0, 0.5, 1.0]
    device = torch.device("cpu")
    components = bench.build_components(device, tiny=True)
    aif, blurred = bench.scene(60, 90, device)
    result = bench.run_variant(components, aif, BlurredFrame(blurred, PAPER_LENS), 64, "fp32", False, False, 2, 1)
    assert result["iterations_timed"] == 2  # the cost volume's dozens of hypotheses are not among them
    assert result["init_s"] > 0 and result["s_per_it"] > 0 and result["peak_gib"] > 0
