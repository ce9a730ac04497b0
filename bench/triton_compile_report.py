"""Compile the Triton defocus kernels for a CUDA target without a GPU and print their resource use.

Runs the whole compiler (Triton IR → PTX → cubin with ptxas) for every kernel, PSF and input dtype,
and prints registers, local memory (spills), stack and shared memory per kernel, read from the cubin
by Triton's bundled cuobjdump. Exit status 1 if any kernel fails to compile or uses local memory.
Needs TRITON_INTERPRET unset (the interpreter compiles nothing).

    python bench/triton_compile_report.py [--arch 90]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

if os.environ.get("TRITON_INTERPRET") == "1":
    sys.exit("triton_compile_report: unset TRITON_INTERPRET (the interpreter compiles nothing)")

import triton
import triton.language as tl
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource

from depth_server.optics import triton_defocus as td

COMMON = {
    "H": "i32",
    "W": "i32",
    "tiles_x": "i32",
    "n_tiles": "i32",
    "k": "fp32",
    "focus": "fp32",
    "cap": "fp32",
    "sigma0": "fp32",
}


def variants(tile: tuple[int, int]):
    th, tw = tile
    for psf in (0, 1):
        for image_t, acc_t in (("fp32", "fp32"), ("bf16", "fp32"), ("fp16", "fp32"), ("fp64", "fp64")):
            acc = tl.float64 if acc_t == "fp64" else tl.float32
            yield (
                f"normaliser psf={psf} acc={acc_t}",
                td._normaliser_kernel,
                {
                    "depth_ptr": f"*{image_t}",
                    "inv_norm_ptr": f"*{acc_t}",
                    "radius_ptr": "*i32",
                    **COMMON,
                    "PSF": "constexpr",
                    "TH": "constexpr",
                    "TW": "constexpr",
                },
                {"PSF": psf, "TH": th, "TW": tw},
            )
            yield (
                f"forward psf={psf} in={image_t}",
                td._forward_kernel,
                {
                    "image_ptr": f"*{image_t}",
                    "depth_ptr": f"*{image_t}",
                    "inv_norm_ptr": f"*{acc_t}",
                    "out_ptr": f"*{image_t}",
                    "radius_ptr": "*i32",
                    "C": "i32",
                    **COMMON,
                    "PSF": "constexpr",
                    "BLOCK_C": "constexpr",
                    "TH": "constexpr",
                    "TW": "constexpr",
                },
                {"PSF": psf, "BLOCK_C": 4, "TH": th, "TW": tw},
            )
            yield (
                f"backward psf={psf} in={image_t}",
                td._backward_kernel,
                {
                    "image_ptr": f"*{image_t}",
                    "depth_ptr": f"*{image_t}",
                    "grad_out_ptr": f"*{image_t}",
                    "grad_image_ptr": f"*{image_t}",
                    "grad_depth_ptr": f"*{image_t}",
                    "radius_ptr": "*i32",
                    "C": "i32",
                    **COMMON,
                    "PSF": "constexpr",
                    "NEED_IMAGE": "constexpr",
                    "NEED_DEPTH": "constexpr",
                    "ACC": "constexpr",
                    "BLOCK_C": "constexpr",
                    "TH": "constexpr",
                    "TW": "constexpr",
                },
                {"PSF": psf, "NEED_IMAGE": True, "NEED_DEPTH": True, "ACC": acc, "BLOCK_C": 4, "TH": th, "TW": tw},
            )


def resource_usage(cubin: bytes) -> dict[str, int]:
    """REG, STACK, SHARED and LOCAL of the kernel in ``cubin``, from Triton's bundled cuobjdump."""
    tool = Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"
    with tempfile.NamedTemporaryFile(suffix=".cubin") as handle:
        handle.write(cubin)
        handle.flush()
        text = subprocess.run([str(tool), "-res-usage", handle.name], capture_output=True, text=True, check=True).stdout
    return {key: int(value) for key, value in re.findall(r"\b(REG|STACK|SHARED|LOCAL):(\d+)", text)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arch", type=int, default=90, help="compute capability ×10 (90 = Hopper)")
    args = parser.parse_args()
    target = GPUTarget("cuda", args.arch, 32)
    failed = False
    print(f"triton {triton.__version__}, target sm_{args.arch}, tile {td.TILE}")
    print(f"{'kernel':<28} {'regs':>5} {'local':>6} {'stack':>6} {'shared B':>8}")
    for name, fn, signature, constexprs in variants(td.TILE):
        try:
            kernel = triton.compile(ASTSource(fn=fn, signature=signature, constexprs=constexprs), target=target)
        except Exception as error:  # report every variant, then fail
            print(f"{name:<28} failed: {type(error).__name__}: {str(error).splitlines()[0][:200]}")
            failed = True
            continue
        usage = resource_usage(kernel.asm["cubin"])
        failed |= usage["LOCAL"] > 0 or usage["STACK"] > 0
        print(f"{name:<28} {usage['REG']:>5} {usage['LOCAL']:>6} {usage['STACK']:>6} {usage['SHARED']:>8}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
