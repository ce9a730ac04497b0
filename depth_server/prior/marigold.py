"""Prior ``marigold-lcm``: Marigold-LCM's one-step depth from a learnable noise latent z_T.

    z^(x) = E(x) · scaling_factor                      (cached; the image is fixed)
    z_0   = LCM step of UNet([z^(x), z_T], t, ∅)      (one step from the first timestep, no noise)
    d     = (clip(mean_c D(z_0 / scaling_factor), −1, 1) + 1) / 2 ∈ [0, 1]

The components load from a local diffusers-format directory in the ``prs-eth/marigold-depth-lcm-v1-0``
layout (``unet/``, ``vae/``, ``scheduler/``, ``text_encoder/``, ``tokenizer/``, ``model_index.json``),
or by hub id where the machine is online. Every constant comes from the checkpoint's configs: the VAE
scaling factor and downsampling, the scheduler's prediction type, timesteps and boundary scalings,
and the pipeline's default processing resolution. Pre- and postprocessing are diffusers' own
(``MarigoldImageProcessor``): resize to the processing resolution on the long edge, pad to the VAE
factor, and after decoding unpad and resize back. Only z_T carries gradients.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from defocus_common.errors import InputError
from depth_server.solver.filters import quantile

LAYOUT = ("model_index.json", "unet", "vae", "scheduler")
DEFAULT_PROCESSING_RESOLUTION = 768
"""The processing resolution of a checkpoint whose model_index.json names none (diffusers' Marigold default)."""
WEIGHTS_HELP = (
    "Marigold-LCM weights are needed for --prior marigold-lcm: download them once on a machine with network "
    "access (`hf download prs-eth/marigold-depth-lcm-v1-0 --local-dir marigold-depth-lcm-v1-0`) "
    "and pass that folder with --marigold PATH, or run with --prior none."
)


class MarigoldWeightsError(FileNotFoundError):
    """The Marigold-LCM weights could not be found or are incomplete."""


@dataclass
class MarigoldComponents:
    """The loaded parts of a Marigold-LCM checkpoint."""

    unet: Any
    vae: Any
    scheduler: Any
    empty_text_embedding: torch.Tensor  # [1, T, D]
    default_processing_resolution: int
    source: str

    @property
    def vae_scale_factor(self) -> int:
        return 2 ** (len(self.vae.config.block_out_channels) - 1)


def _empty_text_embedding(root: str, subfolder_kwargs: dict[str, Any]) -> torch.Tensor:
    try:
        from transformers import CLIPTextModel, CLIPTokenizer
    except ImportError:
        raise MarigoldWeightsError(
            "computing Marigold's empty-text embedding needs the transformers package (pip install transformers), "
            "or pass the embedding precomputed"
        ) from None
    tokenizer = CLIPTokenizer.from_pretrained(root, subfolder="tokenizer", **subfolder_kwargs)
    encoder = CLIPTextModel.from_pretrained(root, subfolder="text_encoder", **subfolder_kwargs)
    ids = tokenizer(
        "", padding="do_not_pad", max_length=tokenizer.model_max_length, truncation=True, return_tensors="pt"
    ).input_ids
    with torch.no_grad():
        return encoder(ids)[0]


def load_marigold(
    path_or_id: str | Path,
    *,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    empty_text_embedding: torch.Tensor | None = None,
) -> MarigoldComponents:
    """Load Marigold-LCM's UNet, VAE and scheduler (and the empty-text embedding) for optimisation.

    ``path_or_id`` is a local directory or a hub id (only tried when no such directory exists; it
    needs network access or a populated hub cache). ``empty_text_embedding`` skips the text encoder.
    Raises :class:`MarigoldWeightsError` with instructions when the weights are missing or incomplete.
    """
    from diffusers import AutoencoderKL, LCMScheduler, UNet2DConditionModel

    root = Path(path_or_id)
    kwargs: dict[str, Any] = {}
    if root.is_dir():
        missing = [name for name in LAYOUT if not (root / name).exists()]
        if empty_text_embedding is None:
            missing += [name for name in ("text_encoder", "tokenizer") if not (root / name).exists()]
        if missing:
            raise MarigoldWeightsError(
                f"{root} is not a complete Marigold-LCM checkpoint: missing {missing}. {WEIGHTS_HELP}"
            )
        model_index = json.loads((root / "model_index.json").read_text())
        source = str(root)
        kwargs["local_files_only"] = True
    else:
        if "/" not in str(path_or_id) or str(path_or_id).startswith((".", "/")):
            raise MarigoldWeightsError(f"no Marigold-LCM checkpoint at {path_or_id}. {WEIGHTS_HELP}")
        try:
            from huggingface_hub import hf_hub_download

            model_index = json.loads(Path(hf_hub_download(str(path_or_id), "model_index.json")).read_text())
        except Exception as error:  # offline, unknown repo, no cache: all mean the same to the user
            raise MarigoldWeightsError(
                f"could not fetch {path_or_id} ({type(error).__name__}). {WEIGHTS_HELP}"
            ) from None
        source = str(path_or_id)
    name = str(root) if root.is_dir() else str(path_or_id)
    kwargs["torch_dtype"] = dtype
    try:
        unet = UNet2DConditionModel.from_pretrained(name, subfolder="unet", **kwargs)
        vae = AutoencoderKL.from_pretrained(name, subfolder="vae", **kwargs)
        scheduler = LCMScheduler.from_pretrained(name, subfolder="scheduler", **kwargs)
    except (OSError, ValueError) as error:
        raise MarigoldWeightsError(f"could not load Marigold-LCM from {name}: {error}. {WEIGHTS_HELP}") from None
    if unet.config.in_channels != 2 * vae.config.latent_channels:
        raise MarigoldWeightsError(
            f"{name}: the UNet takes {unet.config.in_channels} channels, a Marigold UNet takes image and depth "
            f"latents ({2 * vae.config.latent_channels})"
        )
    if empty_text_embedding is None:
        empty_text_embedding = _empty_text_embedding(name, {k: v for k, v in kwargs.items() if k != "torch_dtype"})
    for module in (unet, vae):
        module.requires_grad_(False).eval().to(device=device)
    resolution = int(model_index.get("default_processing_resolution") or DEFAULT_PROCESSING_RESOLUTION)
    return MarigoldComponents(
        unet=unet,
        vae=vae,
        scheduler=scheduler,
        empty_text_embedding=empty_text_embedding.to(device=device, dtype=dtype),
        default_processing_resolution=resolution,
        source=source,
    )


def prior_input(aif_linear: torch.Tensor) -> torch.Tensor:
    """Marigold's input from a linear AIF [1, 3, H, W]: scaled to its 99.9th percentile, sRGB-encoded, in [−1, 1].

    Marigold was trained on display-referred (sRGB) photographs; a linear frame would look to it like
    a dark, low-contrast image.
    """
    from kornia.color import linear_rgb_to_rgb  # the sRGB transfer curve, differentiable

    scale = quantile(aif_linear.detach().float(), 0.999).clamp_min(1e-12)
    return linear_rgb_to_rgb((aif_linear / scale).clamp(0.0, 1.0)) * 2.0 - 1.0


class MarigoldLCMPrior:
    """The learnable latent z_T and the differentiable one-step path to relative depth.

    ``autocast_dtype`` (e.g. ``torch.bfloat16`` on a GPU) runs the UNet and the decoder under autocast;
    z_T, the depth map and the forward model stay float32.
    """

    name = "marigold-lcm"
    affine = True

    def __init__(
        self,
        components: MarigoldComponents,
        aif_linear: torch.Tensor,
        *,
        processing_resolution: int | None = None,
        lr: float = 1.5e-3,
        seed: int = 0,
        autocast_dtype: torch.dtype | None = None,
    ) -> None:
        from diffusers.pipelines.marigold.marigold_image_processing import MarigoldImageProcessor

        self.c = components
        self.lr = lr
        self.autocast_dtype = autocast_dtype
        self.resolution = processing_resolution or components.default_processing_resolution
        factor = components.vae_scale_factor
        if self.resolution % factor != 0:
            raise InputError(
                f"processing_resolution must be a multiple of the VAE factor {factor}, got {self.resolution}"
            )
        self.processor = MarigoldImageProcessor
        self.output_size = tuple(aif_linear.shape[-2:])
        device, dtype = components.empty_text_embedding.device, components.empty_text_embedding.dtype
        image = prior_input(aif_linear.to(device=device, dtype=dtype))
        image = self.processor.resize_to_max_edge(image, self.resolution, "bilinear")
        image, self.padding = self.processor.pad_image(image, factor)
        with torch.no_grad():
            latent_dist = components.vae.encode(image).latent_dist
            self.image_latent = latent_dist.mode() * components.vae.config.scaling_factor
        generator = torch.Generator(device="cpu").manual_seed(seed)
        z = torch.randn(self.image_latent.shape, generator=generator, dtype=torch.float32).to(
            device=device, dtype=dtype
        )
        self.latent_norm = math.sqrt(z.numel())
        self.z_T = (z * (self.latent_norm / z.norm())).requires_grad_(True)
        # A scheduler of its own: stepping one mutates it, and the components are shared by every job of a worker.
        self.scheduler = type(components.scheduler).from_config(components.scheduler.config)
        self.scheduler.set_timesteps(1, device=device)
        self.timestep = int(self.scheduler.timesteps[0])  # a host int: stepping with it reads nothing back

    def param_groups(self, fix_latent: bool) -> list[dict[str, Any]]:
        return [] if fix_latent else [{"params": [self.z_T], "lr": self.lr}]

    def denoise(self, z_T: torch.Tensor) -> torch.Tensor:
        """z_0 from z_T: one LCM step of the UNet conditioned on the image latent and the empty text."""
        scheduler = self.scheduler
        scheduler.set_timesteps(1, device=z_T.device)  # resets the step index: every call is the one final step
        scheduler.set_begin_index(0)  # so that stepping does not look the timestep up on the device
        model_input = torch.cat([self.image_latent, z_T], dim=1)
        model_output = self.c.unet(model_input, self.timestep, encoder_hidden_states=self.c.empty_text_embedding).sample
        return scheduler.step(model_output, self.timestep, z_T).prev_sample

    def relative_depth(self) -> torch.Tensor:
        device_type = self.z_T.device.type
        with torch.autocast(
            device_type, dtype=self.autocast_dtype or torch.float32, enabled=self.autocast_dtype is not None
        ):
            z_0 = self.denoise(self.z_T)
            decoded = self.c.vae.decode(z_0 / self.c.vae.config.scaling_factor).sample
        depth = (decoded.float().mean(dim=1, keepdim=True).clip(-1.0, 1.0) + 1.0) / 2.0
        depth = self.processor.unpad_image(depth, self.padding)
        return self.processor.resize_antialias(depth, self.output_size, "bilinear", is_aa=False).float()

    def regulariser(self) -> torch.Tensor:
        return torch.zeros((), device=self.z_T.device)

    def project(self) -> None:
        with torch.no_grad():
            self.z_T.mul_(self.latent_norm / self.z_T.norm())

    def describe(self) -> dict[str, Any]:
        return {
            "prior": self.name,
            "weights": self.c.source,
            "processing_resolution": self.resolution,
            "latent_shape": list(self.z_T.shape),
            "latent_norm": float(self.z_T.detach().norm()),
            "timestep": int(self.timestep),
            "prediction_type": self.c.scheduler.config.prediction_type,
            "autocast": None if self.autocast_dtype is None else str(self.autocast_dtype).removeprefix("torch."),
        }
