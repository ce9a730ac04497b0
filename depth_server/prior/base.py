"""What the solver needs of a depth prior."""

from __future__ import annotations

from typing import Any, Protocol

import torch


class DepthPrior(Protocol):
    """A parameterised depth field at the AIF frame's resolution.

    ``affine`` says how the solver turns it into metres: ``True`` — a relative depth, mapped by the
    paper's d_m = s_max·σ(a)·d + s_min·σ(b); ``False`` — already depth in metres: the solver first hands
    it the cost volume's inverse depth and bounds through ``initialise(inverse_depth, inverse_bounds)``.
    """

    name: str
    affine: bool

    def param_groups(self, fix_latent: bool) -> list[dict[str, Any]]:
        """torch.optim parameter groups (each with its ``lr``); none when ``fix_latent``."""
        ...

    def relative_depth(self) -> torch.Tensor:
        """[1, 1, H, W], differentiable in the prior's parameters: in [0, 1] (affine), or metres (not)."""
        ...

    def regulariser(self) -> torch.Tensor:
        """A scalar added to the data loss (0 for priors that need none)."""
        ...

    def project(self) -> None:
        """Restore the parameters' constraints after an optimiser step."""
        ...

    def describe(self) -> dict[str, Any]:
        """Settings and state worth recording in ``solve.json``."""
        ...
