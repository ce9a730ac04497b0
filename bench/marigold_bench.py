"""Seconds per solver iteration and peak GPU memory with the full-size Marigold-LCM architecture.

The UNet (Stable Diffusion 2 layout, 8 input channels) and the VAE are instantiated from their
configs with random weights, so speed and memory are real without the checkpoint. A 750×1126 scene
(the shipped TUM frame upsampled, blurred at f/8 by the forward model) is solved at processing
resolutions 768 and 1152, in fp32 (TF32 matmuls) and bf16 autocast, with and without torch.compile
and channels-last. FLOPs of one iteration (10.5 TFLOP at 768, 26.7 at 1152) are counted with torch's
FlopCounterMode on the meta device; the achieved fraction is against --peak-tflops (H100 SXM dense bf16 by
default). Peak memory is the GPU's allocations; on the CPU, the process's peak RSS.

Seconds per iteration are timed from the iterations' own progress calls only (the cost volume that initialises
α, β reports each of its hypotheses through the same callback); the initialisation (the prior's set-up, the cost
volume, until the first iteration starts) is timed apart and printed beside them.

    python -m bench.marigold_bench                      # on a CUDA machine, from the repository root
    python -m bench.marigold_bench --cpu                # the full-size architecture on the CPU, 256 px, 2 iterations
    python -m bench.marigold_bench --dry-run            # tiny config on the CPU: checks the script runs
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time

import torch

from bench.sample_inputs import paper_range_sample
from defocus_common.lens import PAPER_LENS
from defocus_common.solve_options import ITERATIONS_STAGE, Progress, SolveOptions
from depth_server.optics import render_defocus
from depth_server.prior.marigold import MarigoldComponents, MarigoldLCMPrior
from depth_server.solver.frames import BlurredFrame
from depth_server.solver.solve import solve

MARIGOLD_UNET = {
    "act_fn": "silu",
    "attention_head_dim": [5, 10, 20, 20],
    "block_out_channels": [320, 640, 1280, 1280],
    "center_input_sample": False,
    "cross_attention_dim": 1024,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    "downsample_padding": 1,
    "flip_sin_to_cos": True,
    "freq_shift": 0,
    "in_channels": 8,
    "layers_per_block": 2,
    "mid_block_scale_factor": 1,
    "norm_eps": 1e-05,
    "norm_num_groups": 32,
    "out_channels": 4,
    "sample_size": 96,
    "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "use_linear_projection": True,
}
SD2_VAE = {
    "act_fn": "silu",
    "block_out_channels": [128, 256, 512, 512],
    "down_block_types": ["DownEncoderBlock2D"] * 4,
    "up_block_types": ["UpDecoderBlock2D"] * 4,
    "in_channels": 3,
    "out_channels": 3,
    "latent_channels": 4,
    "layers_per_block": 2,
    "norm_num_groups": 32,
    "sample_size": 768,
    "scaling_factor": 0.18215,
}
LCM = {
    "beta_start": 0.00085,
    "beta_end": 0.012,
    "beta_schedule": "scaled_linear",
    "num_train_timesteps": 1000,
    "original_inference_steps": 50,
    "prediction_type": "v_prediction",
    "set_alpha_to_one": True,
    "steps_offset": 1,
    "timestep_spacing": "leading",
    "timestep_scaling": 10.0,
}
TINY_UNET = dict(
    MARIGOLD_UNET,
    block_out_channels=[32, 64, 64, 64],
    attention_head_dim=[2, 4, 4, 4],
    cross_attention_dim=32,
    norm_num_groups=16,
    layers_per_block=1,
)
TINY_VAE = dict(SD2_VAE, block_out_channels=[16, 16, 32, 32], norm_num_groups=8, layers_per_block=1)


def build_components(device: torch.device, tiny: bool) -> MarigoldComponents:
    from diffusers import AutoencoderKL, LCMScheduler, UNet2DConditionModel

    torch.manual_seed(0)
    unet = UNet2DConditionModel(**(TINY_UNET if tiny else MARIGOLD_UNET)).to(device).eval().requires_grad_(False)
    vae = AutoencoderKL(**(TINY_VAE if tiny else SD2_VAE)).to(device).eval().requires_grad_(False)
    text = torch.randn(1, 2, unet.config.cross_attention_dim, device=device)
    return MarigoldComponents(unet, vae, LCMScheduler(**LCM), text, 768, "random weights (architecture only)")


def scene(height: int, width: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    aif, depth = paper_range_sample(height, width, device)
    with torch.no_grad():
        blurred = render_defocus(aif, depth, PAPER_LENS)
    return aif, blurred


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def count_tflop(latent_shape: tuple[int, ...], tiny: bool) -> float:
    """TFLOP of one iteration's network part (UNet, VAE decode, backward to z_T), counted on the meta device.

    The forward model's elementwise work is not counted (FlopCounterMode counts matmuls and convolutions).
    """
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        unet = UNet2DConditionModel(**(TINY_UNET if tiny else MARIGOLD_UNET)).requires_grad_(False)
        vae = AutoencoderKL(**(TINY_VAE if tiny else SD2_VAE)).requires_grad_(False)
        z_T = torch.randn(latent_shape, requires_grad=True)
        image_latent = torch.randn(latent_shape)
        text = torch.randn(1, 2, unet.config.cross_attention_dim)
    counter = FlopCounterMode(display=False)
    with counter:
        z_0 = unet(torch.cat([image_latent, z_T], dim=1), 999, encoder_hidden_states=text).sample
        vae.decode(z_0).sample.mean().backward()
    return counter.get_total_flops() / 1e12


def iteration_seconds(begun: float, stamps: list[float]) -> list[float]:
    """Each iteration's seconds from the moments its progress call came (``stamps``), the first counted from
    ``begun`` (the end of the initialisation)."""
    return [b - a for a, b in zip([begun, *stamps[:-1]], stamps, strict=True)]


def run_variant(components, aif, frame, resolution, precision, compiled, channels_last, iterations, warmup) -> dict:
    device = aif.device
    if channels_last:
        components.unet.to(memory_format=torch.channels_last)
        components.vae.to(memory_format=torch.channels_last)
    unet, decoder = components.unet, components.vae.decoder
    if compiled:
        components.unet = torch.compile(unet)
        components.vae.decoder = torch.compile(decoder)
    autocast = torch.bfloat16 if precision == "bf16" else None
    try:
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats()
        sync(device)
        start = time.perf_counter()
        prior = MarigoldLCMPrior(components, aif, processing_resolution=resolution, autocast_dtype=autocast)
        initialised = [start]  # the last moment before the iterations: the prior built, each hypothesis done
        stamps: list[float] = []

        def progress(step: Progress) -> None:
            sync(device)
            (stamps if step.stage == ITERATIONS_STAGE else initialised).append(time.perf_counter())

        solve(aif, [frame], prior, SolveOptions(iterations=warmup + iterations), progress)
        steps = iteration_seconds(initialised[-1], stamps)[warmup:]
        # on the CPU, the process's peak resident memory so far
        peak = torch.cuda.max_memory_allocated() if device.type == "cuda" else resource.getrusage(
            resource.RUSAGE_SELF).ru_maxrss * 1024  # fmt: skip
        return {"s_per_it": statistics.median(steps), "iterations_timed": len(steps), "init_s": initialised[-1] - start,
                "peak_gib": peak / 2**30, "latent": list(prior.z_T.shape[-2:])}  # fmt: skip
    finally:
        components.unet, components.vae.decoder = unet, decoder
        components.unet.to(memory_format=torch.contiguous_format)
        components.vae.to(memory_format=torch.contiguous_format)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dry-run", action="store_true", help="tiny config, small scene, CPU")
    parser.add_argument(
        "--cpu", action="store_true", help="the full-size architecture on the CPU: 256 px, 2 iterations, fp32"
    )
    parser.add_argument("--resolutions", type=int, nargs="+", default=[768, 1152])
    parser.add_argument("--iterations", type=int, default=20, help="timed iterations per variant")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--peak-tflops", type=float, default=989.0, help="for the achieved fraction")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variants")
    args = parser.parse_args()

    on_cpu = args.dry_run or args.cpu
    device = torch.device("cpu" if on_cpu or not torch.cuda.is_available() else "cuda")
    if device.type == "cpu" and not on_cpu:
        sys.exit("marigold_bench: no CUDA GPU here; use --cpu or --dry-run to check the script on the CPU")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    size = (60, 90) if args.dry_run else (240, 360) if args.cpu else (750, 1126)
    resolutions = [64] if args.dry_run else [256] if args.cpu else args.resolutions
    iterations, warmup = (2, 1) if args.dry_run else (2, 0) if args.cpu else (args.iterations, args.warmup)
    components = build_components(device, tiny=args.dry_run)
    aif, blurred = scene(*size, device)
    frame = BlurredFrame(blurred, PAPER_LENS)
    name = torch.cuda.get_device_name() if device.type == "cuda" else (
        "CPU (dry run, tiny config)" if args.dry_run else "CPU (full-size architecture)")  # fmt: skip
    print(f"{name}; torch {torch.__version__}; scene {size[0]}×{size[1]}, f/8, {iterations} timed its after {warmup}")
    variants = [("fp32", False, False)]
    if device.type == "cuda" or args.dry_run:  # the dry run takes every path the GPU run takes
        variants += [("bf16", False, False), ("bf16", False, True)]
        if not args.no_compile:
            variants += [("fp32", True, False), ("bf16", True, False), ("bf16", True, True)]
    print(
        f"{'res':>5} {'latent':>8} {'precision':>9} {'compile':>7} {'ch-last':>7} {'init s':>7} {'s/it':>8} "
        f"{'its':>4} {'peak GiB':>8} {'TFLOP/it':>8} {'% peak':>7}"
    )
    for resolution in resolutions:
        # FLOPs depend on neither precision nor compilation: counted once per resolution.
        latent = MarigoldLCMPrior(components, aif, processing_resolution=resolution).z_T.shape
        tflop = count_tflop(tuple(latent), tiny=args.dry_run)
        for precision, compiled, channels_last in variants:
            try:
                r = run_variant(
                    components, aif, frame, resolution, precision, compiled, channels_last, iterations, warmup
                )
            except Exception as error:  # report and go on: one failing variant must not hide the others
                print(
                    f"{resolution:>5} {precision:>9} compile={compiled} channels_last={channels_last}: "
                    f"{type(error).__name__}: {str(error).splitlines()[0][:100]}",
                    flush=True,
                )
                continue
            achieved = tflop / r["s_per_it"] / args.peak_tflops * 100
            print(
                f"{resolution:>5} {'×'.join(map(str, r['latent'])):>8} {precision:>9} {compiled!s:>7} "
                f"{channels_last!s:>7} {r['init_s']:>7.2f} {r['s_per_it']:>8.4f} {r['iterations_timed']:>4} "
                f"{r['peak_gib']:>8.2f} {tflop:>8.2f} {achieved:>6.1f}%",
                flush=True,
            )


if __name__ == "__main__":
    main()
