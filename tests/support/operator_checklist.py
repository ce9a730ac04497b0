"""One checklist for every operator of the forward model, in the spirit of kornia's ``BaseTester``: an operator is
declared once (:class:`Operator`) and ``tests/optics/test_operator_checklist.py`` runs each check on each:

- smoke: the output's shape, dtype and finiteness on a small real texture;
- bad input: each declared misuse raises its error, and the message names the field;
- float64 gradcheck through every differentiable input;
- ``torch.compile`` (the ``aot_eager`` backend: Dynamo and AOTAutograd, no C compiler): the eager values and
  gradients;
- device and dtype: float32 and float64, on the CPU and on CUDA where the run has one: the output follows the
  input, and float32 agrees with float64.

A check that does not apply to an operator is declared with the reason (``not_differentiable``, ``not_compiled``),
never left out silently.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from defocus_common.errors import InputError
from defocus_common.lens import ThinLens
from defocus_common.solve_options import SolveOptions
from depth_server.optics import coc_diameter_px, render_defocus
from depth_server.optics.cross_residual import kernel_energy
from depth_server.solver.confidence import confidence_map
from depth_server.solver.cost_volume import cost_volume
from depth_server.solver.forward_model import ForwardModel
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from tests.support.scenes import LENS, blur, texture

H, W = 10, 12
AIF_LENS, LENS_8 = LENS.at(22.0), LENS.at(8.0)
"""f/22 and f/8 of the paper's lens at 32 µm: CoCs of about 3 and 8 px at 2.1 m."""

Built = tuple[Callable[..., torch.Tensor], tuple[torch.Tensor, ...]]


@dataclass(frozen=True)
class Operator:
    """An operator under the checklist.

    Attributes:
        name: as test ids show it.
        build: ``build(dtype, device)`` → (fn, inputs): ``fn(*inputs)`` is the operator's output; the inputs are the
            differentiable ones (the rest, images and lenses, is bound inside ``fn``).
        shape: the output's shape.
        bad: (misuse, error type, words the message must hold): ``misuse()`` calls the operator wrongly.
        not_differentiable, not_compiled: why gradcheck or torch.compile does not apply ("" = it does).
        float32_rtol: how closely float32 follows float64 (None: only dtype, device and finiteness are checked).
    """

    name: str
    build: Callable[[torch.dtype, torch.device], Built]
    shape: tuple[int, ...]
    bad: tuple[tuple[Callable[[], object], type[Exception], str], ...]
    not_differentiable: str = ""
    not_compiled: str = ""
    float32_rtol: float | None = 1e-4


def _images(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The AIF (f/22) and the f/8 frame of a textured plane at 2.1 m, rendered by the simulator: [1, 3, H, W]."""
    sharp = texture(H, W).astype(np.float64)
    plane = np.full((H, W), 2.1)

    def tensor(image: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(device, dtype)

    return tensor(blur(sharp, plane, 22.0)), tensor(blur(sharp, plane, 8.0))


def _depth(dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Depths 1.9–2.3 m [1, 1, H, W], away from the focus distance (where |d − F| has its kink)."""
    generator = torch.Generator().manual_seed(0)
    return (1.9 + 0.4 * torch.rand(1, 1, H, W, generator=generator, dtype=torch.float64)).to(device, dtype)


def _render(dtype: torch.dtype, device: torch.device) -> Built:
    aif, _ = _images(dtype, device)
    return (lambda x, d: render_defocus(x, d, LENS_8, max_window=15)), (aif, _depth(dtype, device))


def _coc(dtype: torch.dtype, device: torch.device) -> Built:
    return (lambda d: coc_diameter_px(d, LENS_8)), (_depth(dtype, device),)


def _residual(aif_lens: ThinLens | None) -> Callable[[torch.dtype, torch.device], Built]:
    """The forward model's residual of the f/8 frame: exact two-frame (h_b ⊛ I_aif − h_aif ⊛ I_b over its noise)
    with the AIF's blur modelled, h_b ⊛ I_aif − I_b with the AIF taken as sharp."""

    def build(dtype: torch.dtype, device: torch.device) -> Built:
        aif, blurred = _images(dtype, device)
        mask = torch.ones(1, 1, H, W, dtype=dtype, device=device)
        model = ForwardModel(aif, [BlurredFrame(blurred, LENS_8)], mask, SolveOptions(), aif_lens)

        def residual(depth: torch.Tensor) -> torch.Tensor:
            windows, _ = model.windows(depth.detach())
            return model.residuals(depth, windows)[0]

        return residual, (_depth(dtype, device),)

    return build


def _kernel_energy(dtype: torch.dtype, device: torch.device) -> Built:
    coc = (0.3 + 7.0 * torch.rand(20, generator=torch.Generator().manual_seed(1), dtype=torch.float64)).to(
        device, dtype
    )
    return (lambda c: kernel_energy("disc", c, 8.0)), (coc,)


def _confidence(dtype: torch.dtype, device: torch.device) -> Built:
    _, blurred = _images(dtype, device)
    residual = 0.01 + 0.01 * torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    frames = [BlurredFrame(blurred, LENS_8)]
    return (lambda d: confidence_map(d, frames, [residual.to(device, dtype)], SolveOptions())), (_depth(dtype, device),)


def _cost_volume(dtype: torch.dtype, device: torch.device) -> Built:
    def depth(aif: torch.Tensor, blurred: torch.Tensor) -> torch.Tensor:
        inputs = DefocusInputs(aif, (BlurredFrame(blurred, LENS_8),), AIF_LENS, near_m=1.2, far_m=4.0)
        return cost_volume(inputs).depth_m

    return depth, _images(dtype, device)


def _cost_volume_with(near_m: float | None = None, far_m: float | None = None, **changes: object) -> object:
    aif, blurred = _images(torch.float64, torch.device("cpu"))
    return cost_volume(DefocusInputs(aif, (BlurredFrame(blurred, LENS_8),), AIF_LENS, near_m=near_m, far_m=far_m),
                       **changes)  # fmt: skip


def _cpu(build: Callable[[torch.dtype, torch.device], Built]) -> Built:
    return build(torch.float64, torch.device("cpu"))


OPERATORS = (
    Operator(
        "render_defocus", _render, (1, 3, H, W),
        bad=((lambda: render_defocus(*_images(torch.float64, torch.device("cpu"))[:1], torch.zeros(1, 1, H, W,
                                     dtype=torch.float64), LENS_8), InputError, "depth_m must be finite and > 0"),
             (lambda: render_defocus(*_cpu(_render)[1], LENS_8, max_window=4), InputError, "max_window must be an odd"),
             (lambda: render_defocus(_cpu(_render)[1][0], torch.ones(1, 1, H, W + 1, dtype=torch.float64), LENS_8),
              InputError, "depth_m must have shape [B, 1, H, W]")),
    ),
    Operator(
        "coc_diameter_px", _coc, (1, 1, H, W),
        bad=((lambda: ThinLens(0.05, 0.8, -1.0, 3.2e-5), InputError, "ThinLens.f_number must be a finite number > 0"),
             (lambda: ThinLens(0.05, 0.04, 8.0, 3.2e-5), InputError, "focus_distance_m")),
    ),
    Operator(
        "exact two-frame residual", _residual(AIF_LENS), (1, 3, H, W),
        bad=((lambda: _residual(AIF_LENS)(torch.float64, torch.device("cpu"))[0](torch.full((1, 1, H, W), float("nan"),
              dtype=torch.float64)), InputError, "depth_m holds non-finite values"),),
        float32_rtol=2e-3,  # the difference of two renders of one texture: float32 cancels
    ),
    Operator(
        "residual, AIF taken as sharp", _residual(None), (1, 3, H, W),
        bad=((lambda: _residual(None)(torch.float64, torch.device("cpu"))[0](torch.full((1, 1, H, W), float("inf"),
              dtype=torch.float64)), InputError, "depth_m holds non-finite values"),),
        float32_rtol=2e-3,
    ),
    Operator(
        "kernel_energy", _kernel_energy, (20,),
        bad=((lambda: kernel_energy("box", torch.ones(3), 2.0), InputError, "psf must be one of"),),
    ),
    Operator(
        "confidence_map", _confidence, (1, 1, H, W),
        bad=((lambda: confidence_map(_cpu(_coc)[1][0], [], [torch.ones(1, 3, H, W)], SolveOptions()), ValueError,
              "one residual per frame"),
             (lambda: confidence_map(_cpu(_coc)[1][0], [BlurredFrame(torch.ones(1, 3, H, W), LENS_8)],
                                     [torch.ones(1, 3, H, W + 2)], SolveOptions()),
              InputError, "its residual must be")),
    ),
    Operator(
        "cost_volume", _cost_volume, (1, 1, H, W),
        bad=((lambda: _cost_volume_with(aggregation="median"), InputError, "aggregation must be one of"),
             (lambda: _cost_volume_with(near_m=3.0, far_m=2.0), InputError, "the depth range [3.0, 2.0] m")),
        not_differentiable="an arg-min over inverse-depth hypotheses, refined by a fit: piecewise constant in the "
        "images, its gradient is not the operator's (the refinement and Marigold differentiate the renders instead)",
        not_compiled="a host-side loop over hypotheses, asking should_stop and telling progress between them; what "
        "it runs per hypothesis is the renders and filters checked above",
        float32_rtol=None,  # an arg-min: float32 may pick the neighbouring hypothesis at a tie
    ),
)  # fmt: skip
