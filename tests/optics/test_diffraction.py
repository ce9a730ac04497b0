"""Diffraction in the optics: the server's analytic transfer of a circular pupil against the simulator's own
Fraunhofer pattern and against a brute-force pupil overlap, its convolution and kernel energies against spatial
sums, and the cross residual made exact again for frames that diffract (a plane found where it is; left out of the
model, the same frames put it elsewhere)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from capture_agent.sim.diffraction import airy_kernel, diffract
from capture_agent.sim.optics import render_defocus as sim_render
from defocus_common.errors import InputError
from defocus_common.lens import CHANNEL_WAVELENGTHS_M, ThinLens, airy_diameter_px
from depth_server.optics.cross_residual import kernel_energy
from depth_server.optics.diffraction import Diffraction, airy_transfer, psf_energy
from depth_server.optics.psf import psf_kernels
from depth_server.solver.cost_volume import cost_volume
from depth_server.solver.frames import BlurredFrame, DefocusInputs
from tests.optics.test_cross_residual import convolve
from tests.support.scenes import texture

PITCH = 12.82e-6  # init-rig's working pixels: f/22.6 is 2.3 px wide to its first zero
GREEN = CHANNEL_WAVELENGTHS_M[1]


def test_the_first_zero_is_2_44_lambda_n():
    assert airy_diameter_px(22.63, PITCH) == pytest.approx(2.44 * 0.53 * 22.63 / 12.82)


def test_the_transfer_is_the_overlap_of_two_shifted_pupils():
    # The incoherent OTF is the normalised autocorrelation of the pupil: the overlap area of two discs of diameter
    # 1 a distance s apart (in pupil diameters), counted on a fine grid.
    grid = (np.arange(801) - 400) / 400.0
    x, y = np.meshgrid(grid, grid)
    disc = x**2 + y**2 <= 0.25
    for s in (0.0, 0.1, 0.35, 0.6, 0.9, 1.0, 1.2):
        shifted = (x - s) ** 2 + y**2 <= 0.25
        overlap = (disc & shifted).sum() / disc.sum()
        cutoff = PITCH / (GREEN * 22.63)  # cycles per pixel
        got = float(airy_transfer(torch.tensor(s * cutoff, dtype=torch.float64), 22.63, PITCH, GREEN))
        assert got == pytest.approx(overlap, abs=4e-3)


def test_the_simulators_pattern_is_the_fourier_transform_of_its_pupil_squared():
    # The simulator counts its pupil's autocorrelation; the same kernel by the long way round: |FFT(pupil)|²
    # sampled finely, transformed back, kept below the grid's Nyquist, times the pixel's sinc.
    for f_number, pitch, wavelength in ((22.63, PITCH, 0.6e-6), (4.0, PITCH, 0.46e-6), (8.0, 6.41e-6, GREEN)):
        got = airy_kernel(f_number, pitch, wavelength)
        extent = got.shape[0]
        per_lambda_n = pitch / (wavelength * f_number)
        size = extent * (2 * int(np.ceil(per_lambda_n)) + 3)  # the pupil fits twice over: no wrap
        xi = (np.arange(size) - (size - 1) / 2.0) / (extent * per_lambda_n)
        pupil = (xi[:, None] ** 2 + xi[None, :] ** 2 <= 0.25).astype(np.float64)
        pattern = np.abs(np.fft.fft2(np.fft.ifftshift(pupil))) ** 2
        spectrum = np.fft.fftshift(np.fft.fft2(pattern).real)
        keep = slice((size - extent) // 2, (size + extent) // 2)
        nu = np.sinc(np.arange(-(extent // 2), extent // 2 + 1) / extent)
        want = np.fft.fftshift(np.fft.ifft2(np.fft.ifftshift(spectrum[keep, keep] * np.outer(nu, nu))).real)
        np.testing.assert_allclose(got, want / want.sum(), atol=1e-12)


def test_a_pattern_far_below_a_pixel_costs_little():
    # At 0.5 mm pixels an f/4 pattern is a thousandth of a pixel wide: the kernel is the pixel's own sinc
    # (its pupil, counted 9,000 samples across, does not make the work grow with it).
    kernel = airy_kernel(4.0, 500e-6, 0.46e-6)
    f = np.fft.fftfreq(kernel.shape[0])
    spectrum = np.fft.fft2(np.fft.ifftshift(kernel)).real
    np.testing.assert_allclose(spectrum, np.outer(np.sinc(f), np.sinc(f)), atol=2e-3)


@pytest.mark.parametrize(("f_number", "pitch"), [(22.63, PITCH), (4.0, PITCH), (22.63, 32e-6), (8.0, 6.41e-6)])
def test_the_simulators_pattern_has_the_servers_transfer(f_number, pitch):
    # The simulator: |FT(pupil)|² sampled finely, integrated over each pixel, band-limited to the grid. Its
    # spectrum is the server's D times the pixel's own sinc transfer (common to every frame).
    for wavelength in CHANNEL_WAVELENGTHS_M:
        kernel = airy_kernel(f_number, pitch, wavelength)
        assert kernel.shape[0] % 2 == 1 and kernel.sum() == pytest.approx(1.0)
        f = np.fft.fftfreq(kernel.shape[0])
        spectrum = np.fft.fft2(np.fft.ifftshift(kernel))
        assert np.abs(spectrum.imag).max() < 1e-9  # centred and symmetric
        nu = torch.tensor(np.hypot(f[:, None], f[None, :]))
        want = airy_transfer(nu, f_number, pitch, wavelength).numpy() * np.outer(np.sinc(f), np.sinc(f))
        np.testing.assert_allclose(spectrum.real, want, atol=4e-3)


def test_apply_convolves_each_channel_with_its_wavelengths_pattern():
    image = texture(40, 44).astype(np.float64)
    d = Diffraction(PITCH, 22.63)
    got = d.apply(torch.from_numpy(image).permute(2, 0, 1)[None], 8.0)[0].numpy()
    for c, wavelength in enumerate(CHANNEL_WAVELENGTHS_M):
        # the pattern whose spectrum is D: the simulator's, its pixel sinc divided out on a fine enough grid
        kernel = airy_kernel(8.0, PITCH, wavelength)
        f = np.fft.fftfreq(kernel.shape[0])
        spectrum = np.fft.fft2(np.fft.ifftshift(kernel)).real / np.outer(np.sinc(f), np.sinc(f))
        pattern = np.fft.fftshift(np.fft.ifft2(spectrum).real)
        want = convolve(image[None, ..., c], pattern)[0]
        inner = (slice(8, -8), slice(8, -8))  # the Airy pattern's far rings: each side wraps or cuts them apart
        np.testing.assert_allclose(got[c][inner], want[inner], atol=4e-3)
    assert not np.allclose(got[0], got[2], atol=1e-3)  # red diffracts more than blue


def test_the_kernel_energy_is_the_squares_of_the_diffracted_kernel():
    d = Diffraction(PITCH, 22.63)
    kernels, _ = psf_kernels("disc", torch.tensor([0.0, 2.5, 6.0], dtype=torch.float64), 4)
    got = d.kernel_energy(kernels, 16.0)
    delta = torch.zeros(1, 3, 41, 41, dtype=torch.float64)
    delta[..., 20, 20] = 1.0
    patterns = d.apply(delta, 16.0)[0].numpy()  # the Airy pattern per channel, on a field wide enough
    for k, kernel in enumerate(kernels.numpy()):
        want = np.mean([(convolve(patterns[c][None], kernel)[0] ** 2).sum() for c in range(3)])
        assert float(got[k]) == pytest.approx(want, rel=2e-3)
    assert float(psf_energy(kernels[:1])) == 1.0 and float(got[0]) < 0.6  # diffraction spreads even a sharp pixel


def test_the_energy_table_with_diffraction_is_differentiable_and_follows_the_kernels():
    d = Diffraction(PITCH, 22.63)
    coc = torch.tensor([1.437, 3.314, 7.9071], dtype=torch.float64, requires_grad=True)  # between the table's nodes
    table = kernel_energy("disc", coc, 8.0, d, 8.0)
    kernels, _ = psf_kernels("disc", coc.detach(), 5)
    np.testing.assert_allclose(table.detach().numpy(), d.kernel_energy(kernels, 8.0).numpy(), rtol=2e-3)
    assert torch.autograd.gradcheck(lambda c: kernel_energy("disc", c, 8.0, d, 8.0), (coc,))


def test_bad_input_names_the_field():
    with pytest.raises(InputError, match="Diffraction.pixel_pitch_m"):
        Diffraction(0.0, 22.0)
    with pytest.raises(InputError, match="Diffraction.aif_f_number"):
        Diffraction(PITCH, float("nan"))
    with pytest.raises(InputError, match=r"image must have shape \[1, 3, H, W\]"):
        Diffraction(PITCH, 22.0).apply(torch.zeros(1, 2, 8, 8), 8.0)
    with pytest.raises(InputError, match="wavelengths for 3 channels, the images 2"):
        Diffraction(PITCH, 22.0).for_channels(2)
    assert Diffraction(PITCH, 22.0).for_channels(1).wavelengths_m == (GREEN,)
    with pytest.raises(InputError, match="f_number must be finite and > 0"):
        airy_kernel(0.0, PITCH, GREEN)
    with pytest.raises(InputError, match=r"image must have shape \[H, W, 1 or 3\]"):
        diffract(np.zeros((4, 4, 2)), 8.0, PITCH)


def _plane(diffracts: bool, model: bool) -> float:
    """The median depth the cost volume finds on a textured plane at 2 m, f/22.6 + f/8 at 12.82 µm, the frames
    rendered by the simulator with or without their diffraction and solved with or without it in the model."""
    lens = ThinLens(0.05, 0.8, 8.0, PITCH)
    sharp = texture(72, 80)
    depth = np.full((72, 80), 2.0)
    images = {}
    for n in (22.63, 8.0):
        image = sim_render(sharp, depth, lens.with_f_number(n))
        images[n] = diffract(image, n, PITCH) if diffracts else image
    t = {n: torch.from_numpy(np.ascontiguousarray(x)).permute(2, 0, 1)[None].double() for n, x in images.items()}
    inputs = DefocusInputs(t[22.63], (BlurredFrame(t[8.0], lens.with_f_number(8.0)),), lens.with_f_number(22.63),
                           near_m=1.2, far_m=4.0, diffraction=Diffraction(PITCH, 22.63) if model else None)  # fmt: skip
    return float(cost_volume(inputs).depth_m[0, 0, 12:-12, 12:-12].median())


def test_a_plane_seen_through_diffraction_is_found_where_it_is_only_with_diffraction_in_the_model():
    assert _plane(True, True) == pytest.approx(2.0, rel=0.01)
    assert abs(_plane(True, False) - 2.0) > 0.03  # read as defocus, the difference moves the plane
    assert abs(_plane(False, True) - 2.0) > 0.03  # and diffraction modelled where frames have none does too
    assert _plane(False, False) == pytest.approx(2.0, rel=0.01)
