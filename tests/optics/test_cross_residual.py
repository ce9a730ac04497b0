"""The exact two-frame data term h_b ⊛ I_aif − h_aif ⊛ I_b against brute-force numpy convolutions: equal to them
for any kernels, zero at the true pair for the disc, the Gaussian and a polygonal aperture, and normalised so that
pure noise costs the same for every pair of kernels."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from depth_server.optics import cross_residual
from depth_server.optics.cross_residual import CrossResidual
from depth_server.optics.diffraction import psf_energy
from depth_server.optics.psf import psf_kernels
from tests.support.scenes import texture


def convolve(image: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """[C, H, W] ⊛ a centred kernel, zero outside the frame, by summing shifted copies (every source pixel
    spreads its light by the kernel, as the scatter model does for a constant depth)."""
    r = kernel.shape[0] // 2
    c, h, w = image.shape
    out = np.zeros((c, h, w))
    for i in range(-r, r + 1):
        for j in range(-r, r + 1):
            weight = kernel[i + r, j + r]
            if weight == 0.0:
                continue
            ys, yd = slice(max(0, -i), min(h, h - i)), slice(max(0, i), min(h, h + i))
            xs, xd = slice(max(0, -j), min(w, w - j)), slice(max(0, j), min(w, w + j))
            out[:, yd, xd] += weight * image[:, ys, xs]
    return out


def polygon_kernel(diameter_px: float, sides: int = 8, rotation: float = 0.3, samples: int = 8) -> np.ndarray:
    """A normalised kernel of a regular polygonal aperture (a real lens's blades), rotated so that it is not even
    in either axis, rasterised by counting sub-pixel samples inside it."""
    r = math.ceil(diameter_px / 2) + 1
    offsets = (np.arange(samples) + 0.5) / samples - 0.5
    kernel = np.zeros((2 * r + 1, 2 * r + 1))
    apothem = diameter_px / 2 * math.cos(math.pi / sides)
    normals = [(math.cos(rotation + 2 * math.pi * k / sides), math.sin(rotation + 2 * math.pi * k / sides))
               for k in range(sides)]  # fmt: skip
    for i in range(-r, r + 1):
        for j in range(-r, r + 1):
            y = i + offsets[:, None]
            x = j + offsets[None, :]
            inside = np.ones_like(y * x, dtype=bool)
            for ny, nx in normals:
                inside &= ny * y + nx * x <= apothem
            kernel[i + r, j + r] = inside.mean()
    return kernel / kernel.sum()


def _tensor(image: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].to(torch.float64)


def _residual(aif: np.ndarray, blurred: np.ndarray, kernel_b: np.ndarray, kernel_aif: np.ndarray) -> np.ndarray:
    reach = max(kernel_b.shape[0], kernel_aif.shape[0]) // 2
    cross = CrossResidual([_tensor(aif)], [_tensor(blurred)], reach)
    spectra = [cross.kernel_spectrum(torch.from_numpy(k)) for k in (kernel_b, kernel_aif)]
    return cross(0, *spectra)[0].numpy()


def test_the_residual_equals_brute_force_convolutions_for_any_kernels():
    rng = np.random.default_rng(3)
    aif, blurred = rng.random((21, 26, 3)), rng.random((21, 26, 3))
    kernel_b, kernel_aif = rng.random((7, 7)), rng.random((3, 3))  # neither symmetric nor normalised
    want = convolve(aif.transpose(2, 0, 1), kernel_b) - convolve(blurred.transpose(2, 0, 1), kernel_aif)
    np.testing.assert_allclose(_residual(aif, blurred, kernel_b, kernel_aif), want, atol=1e-11)


def test_a_padded_crop_gives_the_brute_force_residual_of_its_inner_part():
    rng = np.random.default_rng(5)
    aif, blurred = rng.random((30, 34, 3)), rng.random((30, 34, 3))
    kernel_b, kernel_aif = rng.random((7, 7)), rng.random((5, 5))
    want = convolve(aif.transpose(2, 0, 1), kernel_b) - convolve(blurred.transpose(2, 0, 1), kernel_aif)
    rows, cols = slice(4, 23), slice(9, 31)  # a crop carrying 3 px of its frame around what it scores
    cross = CrossResidual([_tensor(aif[rows, cols])], [_tensor(blurred[rows, cols])], 3, padded=True)
    assert (cross.height, cross.width) == (19 - 6, 22 - 6)
    spectra = [cross.kernel_spectrum(torch.from_numpy(k)) for k in (kernel_b, kernel_aif)]
    np.testing.assert_allclose(cross(0, *spectra)[0].numpy(), want[:, 7:20, 12:28], atol=1e-11)


@pytest.mark.parametrize("joint_bytes", [8 << 20, 0])  # every channel at once, and a channel at a time
def test_the_residual_is_scaled_as_asked_and_a_batch_of_spectra_gives_one_residual_each(monkeypatch, joint_bytes):
    monkeypatch.setattr(cross_residual, "JOINT_SPECTRA_BYTES", joint_bytes)
    rng = np.random.default_rng(6)
    aif, blurred = rng.random((16, 19, 3)), rng.random((16, 19, 3))
    kernels = [rng.random((5, 5)) for _ in range(3)]
    kernel_aif = rng.random((3, 3))
    cross = CrossResidual([_tensor(aif)], [_tensor(blurred)], 2)
    spectra = [cross.kernel_spectrum(torch.from_numpy(k)) for k in kernels]
    aif_spectrum = cross.kernel_spectrum(torch.from_numpy(kernel_aif))
    scaled = cross(0, spectra[0], aif_spectrum, -2.5)
    assert scaled.shape == (1, 3, 16, 19) and scaled.is_contiguous()
    want = convolve(aif.transpose(2, 0, 1), kernels[0]) - convolve(blurred.transpose(2, 0, 1), kernel_aif)
    np.testing.assert_allclose(scaled[0].numpy(), -2.5 * want, atol=1e-10)
    batch = cross(0, torch.stack(spectra)[:, None], aif_spectrum)  # [3, 1, …] spectra: [3, C, H, W]
    assert batch.shape == (3, 3, 16, 19)
    for kernel, residual in zip(kernels, batch, strict=True):
        want = convolve(aif.transpose(2, 0, 1), kernel) - convolve(blurred.transpose(2, 0, 1), kernel_aif)
        np.testing.assert_allclose(residual.numpy(), want, atol=1e-11)


def test_each_frame_is_scored_against_its_own_aif_where_it_has_one():
    rng = np.random.default_rng(4)
    aifs, images = rng.random((2, 15, 18, 3)), rng.random((2, 15, 18, 3))
    kernel_b, kernel_aif = rng.random((5, 5)), rng.random((3, 3))
    cross = CrossResidual([_tensor(a) for a in aifs], [_tensor(b) for b in images], 2)
    spectra = [cross.kernel_spectrum(torch.from_numpy(k)) for k in (kernel_b, kernel_aif)]
    for j in range(2):
        want = convolve(aifs[j].transpose(2, 0, 1), kernel_b) - convolve(images[j].transpose(2, 0, 1), kernel_aif)
        np.testing.assert_allclose(cross(j, *spectra)[0].numpy(), want, atol=1e-11)
    with pytest.raises(ValueError, match="give one, or one each"):
        CrossResidual([_tensor(aifs[0])] * 2, [_tensor(images[0])] * 3, 2)


def test_symmetric_spectra_equal_the_fft_of_kernels_even_in_both_axes():
    cross = CrossResidual([torch.zeros(1, 1, 17, 23)], [torch.zeros(1, 1, 17, 23)], 6)
    kernels = torch.stack([psf_kernels(psf, torch.tensor(c), 6)[0] for psf, c in (("disc", 7.3), ("gaussian", 4.1))])
    fast = cross.symmetric_spectra(kernels)
    for kernel, spectrum in zip(kernels, fast, strict=True):
        full = cross.kernel_spectrum(kernel.float())
        assert torch.allclose(spectrum, full.real, atol=1e-6) and float(full.imag.abs().max()) < 1e-6
    # folded onto the offsets 0…r, any kernel gives the spectrum of its mean over the four mirror images
    uneven = torch.rand(2, 9, 9, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    for kernel, spectrum in zip(uneven, cross.symmetric_spectra(uneven), strict=True):
        mirrored = (kernel + kernel.flip(-1) + kernel.flip(-2) + kernel.flip(-2, -1)) / 4
        assert torch.allclose(spectrum, cross.kernel_spectrum(mirrored).real, atol=1e-5)


@pytest.mark.parametrize("aperture", ["disc", "gaussian", "octagon"])
def test_the_residual_is_zero_at_the_true_pair_of_kernels_for_any_psf(aperture):
    sharp = texture(40, 48).astype(np.float64)

    def kernel(c: float) -> np.ndarray:
        if aperture == "octagon":
            return polygon_kernel(c)
        return psf_kernels(aperture, torch.tensor(c), math.ceil(c / 2) + 2)[0].numpy()

    c_b, c_aif = 5.2, 1.9  # f/8 and f/22 at one depth: the AIF's CoC is 8/22 of the blurred frame's
    aif = convolve(sharp.transpose(2, 0, 1), kernel(c_aif)).transpose(1, 2, 0)
    blurred = convolve(sharp.transpose(2, 0, 1), kernel(c_b)).transpose(1, 2, 0)
    inner = (slice(None), slice(8, -8), slice(8, -8))  # beyond both kernels' reach from the frame's edge
    exact = _residual(aif, blurred, kernel(c_b), kernel(c_aif))[inner]
    wrong = _residual(aif, blurred, kernel(c_b + 0.5), kernel((c_b + 0.5) * c_aif / c_b))[inner]
    scale = np.abs(blurred).mean()
    assert np.abs(exact).max() < 1e-9 * scale
    assert np.sqrt((wrong**2).mean()) > 1e-3 * scale


def test_the_normalised_cost_of_pure_noise_is_the_same_for_every_pair_of_kernels():
    rng = np.random.default_rng(0)
    aif, blurred = rng.standard_normal((256, 256, 3)), rng.standard_normal((256, 256, 3))  # σ = 1, independent
    raw, normalised = [], []
    for c_b in (0.5, 1.5, 3.0, 6.0, 12.0):
        kernel_b = psf_kernels("disc", torch.tensor(c_b), 7)[0]
        kernel_aif = psf_kernels("disc", torch.tensor(c_b * 8.0 / 22.0), 7)[0]
        r = _residual(aif, blurred, kernel_b.numpy(), kernel_aif.numpy())[:, 16:-16, 16:-16]
        raw.append(float((r**2).mean()))
        normalised.append(raw[-1] / float(psf_energy(kernel_b) + psf_energy(kernel_aif)))
    np.testing.assert_allclose(normalised, 1.0, rtol=0.03)  # σ² whatever the blur
    assert max(raw) > 1.9 * min(raw)  # without the normalisation, more blur would look better
