"""MarigoldLCMPrior.relative_depth is diffusers' MarigoldDepthPipeline: the same tiny checkpoint, one LCM step
from the same latent, the same image — the pipeline itself is the reference."""

import numpy as np
import torch
from diffusers import MarigoldDepthPipeline

from depth_server.prior.marigold import MarigoldLCMPrior, load_marigold, prior_input
from tests.support.tiny_marigold import add_tiny_text_encoder, build_tiny_marigold


def test_relative_depth_matches_the_diffusers_pipeline(tmp_path):
    build_tiny_marigold(tmp_path, processing_resolution=64)
    add_tiny_text_encoder(tmp_path)
    components = load_marigold(tmp_path)  # the empty-text embedding from the text encoder, as the pipeline does
    rng = np.random.default_rng(0)
    aif = torch.from_numpy(rng.uniform(0.02, 0.8, (1, 3, 45, 70)).astype(np.float32))
    prior = MarigoldLCMPrior(components, aif, processing_resolution=64, seed=3)
    ours = prior.relative_depth().detach()

    pipe = MarigoldDepthPipeline.from_pretrained(tmp_path)
    image = (prior_input(aif) + 1.0) / 2.0  # the pipeline maps [0, 1] to [−1, 1] itself
    out = pipe(image, num_inference_steps=1, ensemble_size=1, processing_resolution=64,
               match_input_resolution=True, latents=prior.z_T.detach().clone(), output_type="pt")  # fmt: skip
    theirs = out.prediction.reshape(ours.shape)
    assert ours.shape == (1, 1, 45, 70)
    assert float(ours.std()) > 1e-4  # a depth map, not a constant
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-5)
