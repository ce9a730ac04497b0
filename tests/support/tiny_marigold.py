"""A tiny, randomly initialised Marigold-LCM checkpoint of the real structure, saved in the diffusers layout."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from diffusers import AutoencoderKL, LCMScheduler, UNet2DConditionModel

CROSS_ATTENTION_DIM = 32


def build_tiny_marigold(root: Path, *, seed: int = 0, processing_resolution: int = 64) -> torch.Tensor:
    """Write unet/, vae/, scheduler/ and model_index.json under ``root``; return an empty-text embedding.

    The UNet takes 8 channels (image latent first, then the depth latent) like Marigold's; the VAE
    downsamples by 2 (two blocks) instead of 8 to keep the test small.
    """
    torch.manual_seed(seed)
    unet = UNet2DConditionModel(
        sample_size=32,
        in_channels=8,
        out_channels=4,
        layers_per_block=1,
        block_out_channels=(16, 32),
        down_block_types=("CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D"),
        cross_attention_dim=CROSS_ATTENTION_DIM,
        attention_head_dim=4,
        norm_num_groups=8,
    )
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        latent_channels=4,
        block_out_channels=(16, 32),
        down_block_types=("DownEncoderBlock2D", "DownEncoderBlock2D"),
        up_block_types=("UpDecoderBlock2D", "UpDecoderBlock2D"),
        layers_per_block=1,
        norm_num_groups=8,
        sample_size=64,
    )
    scheduler = LCMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        num_train_timesteps=1000,
        original_inference_steps=50,
        prediction_type="v_prediction",
        set_alpha_to_one=True,
        steps_offset=1,
        timestep_spacing="leading",
        timestep_scaling=10.0,
    )
    unet.save_pretrained(root / "unet")
    vae.save_pretrained(root / "vae")
    scheduler.save_pretrained(root / "scheduler")
    (root / "model_index.json").write_text(
        json.dumps(
            {
                "_class_name": "MarigoldDepthPipeline",
                "default_denoising_steps": 1,
                "default_processing_resolution": processing_resolution,
                "unet": ["diffusers", "UNet2DConditionModel"],
                "vae": ["diffusers", "AutoencoderKL"],
                "scheduler": ["diffusers", "LCMScheduler"],
            }
        )
    )
    return torch.randn(1, 2, CROSS_ATTENTION_DIM, generator=torch.Generator().manual_seed(seed))


def add_tiny_text_encoder(root: Path, *, seed: int = 0) -> None:
    """Add text_encoder/ and tokenizer/ (a random CLIP text model, a minimal BPE vocabulary) under ``root``."""
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPTokenizer

    torch.manual_seed(seed)
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, "a</w>": 2, "b</w>": 3}
    tokenizer_dir = root / "tokenizer"
    tokenizer_dir.mkdir(parents=True)
    (tokenizer_dir / "vocab.json").write_text(json.dumps(vocab))
    (tokenizer_dir / "merges.txt").write_text("#version: 0.2\n")
    CLIPTokenizer(
        str(tokenizer_dir / "vocab.json"), str(tokenizer_dir / "merges.txt"), model_max_length=77
    ).save_pretrained(tokenizer_dir)
    config = CLIPTextConfig(
        vocab_size=len(vocab),
        hidden_size=CROSS_ATTENTION_DIM,
        intermediate_size=64,
        num_hidden_layers=1,
        num_attention_heads=4,
        max_position_embeddings=77,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    CLIPTextModel(config).save_pretrained(root / "text_encoder")
    index = json.loads((root / "model_index.json").read_text())
    index.update(text_encoder=["transformers", "CLIPTextModel"], tokenizer=["transformers", "CLIPTokenizer"])
    (root / "model_index.json").write_text(json.dumps(index))
