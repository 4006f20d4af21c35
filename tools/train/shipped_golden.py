#!/usr/bin/env python3
"""Reference outputs of the shipped model for tests/test_models.cpp
(ShippedModelMatchesDiffusers): its VAE encoder mean and decoder, and one
U-Net call, computed by diffusers 0.25 in fp32 from its fp16 weights.

  python tools/train/shipped_golden.py models/diffcalib-default tests/golden/shipped
"""
import os
import sys

import numpy as np
import safetensors.torch
import torch

from diffusers import AutoencoderKL, UNet2DConditionModel


def main():
    model, out = sys.argv[1], sys.argv[2]
    os.makedirs(out, exist_ok=True)
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    vae = AutoencoderKL.from_pretrained(os.path.join(model, "vae")).float().eval()
    unet = UNet2DConditionModel.from_pretrained(os.path.join(model, "unet")).float().eval()
    embed = next(iter(safetensors.torch.load_file(os.path.join(model, "empty_text_embed.safetensors")).values())).float()
    image = torch.rand(1, 3, 128, 128, generator=g) * 2 - 1
    latent = torch.randn(1, 4, 16, 16, generator=g)
    sample = torch.randn(2, 12, 16, 16, generator=g)
    t = torch.tensor([901.0, 1.0])
    with torch.no_grad():
        mean = vae.encode(image).latent_dist.mean
        decoded = vae.decode(latent).sample
        unet_out = unet(sample, t, embed.expand(2, -1, -1)).sample
    for name, v in dict(vae_image=image, vae_mean=mean, vae_latent=latent, vae_decoded=decoded, unet_sample=sample,
                        unet_t=t, unet_context=embed.expand(2, -1, -1), unet_out=unet_out).items():
        assert torch.isfinite(v).all(), name
        np.save(os.path.join(out, name + ".npy"), v.contiguous().numpy().astype(np.float32))


if __name__ == "__main__":
    main()
