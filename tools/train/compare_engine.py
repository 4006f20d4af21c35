#!/usr/bin/env python3
"""Checks that the engine runs an exported model as diffusers does: the same
image (already at the processing size, so neither side resamples) and the same
initial noise through diffusers' VAE, U-Net and DDIM scheduler, then the
engine's `calibrate --noise`; prints the largest differences.

  python tools/train/compare_engine.py MODEL_DIR IMAGE.png [--engine build/diffcalib]
"""
import argparse
import json
import os
import subprocess
import tempfile

import numpy as np
import safetensors.torch
import torch
from PIL import Image

from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel


def main():
    p = argparse.ArgumentParser()
    p.add_argument("model")
    p.add_argument("image")
    p.add_argument("--engine", default="build/diffcalib")
    p.add_argument("--ensemble", type=int, default=2)
    p.add_argument("--steps", type=int, default=10)
    args = p.parse_args()
    torch.set_num_threads(1)
    manifest = json.load(open(os.path.join(args.model, "diffcalib.json")))
    res = manifest["processing_res"]
    vae = AutoencoderKL.from_pretrained(os.path.join(args.model, "vae")).float().eval()
    unet = UNet2DConditionModel.from_pretrained(os.path.join(args.model, "unet")).float().eval()
    sched = DDIMScheduler.from_pretrained(os.path.join(args.model, "scheduler"))
    embed = next(iter(safetensors.torch.load_file(os.path.join(args.model, "empty_text_embed.safetensors")).values())).float()

    image = Image.open(args.image).convert("RGB")
    assert image.size == (res, res), f"the image must be {res}x{res} already"
    x = torch.from_numpy(np.asarray(image, dtype=np.float32) / 255.0 * 2 - 1).permute(2, 0, 1)[None]
    E, h = args.ensemble, res // 8
    noise = torch.randn(E, 8, h, h, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        z_rgb = vae.encode(x).latent_dist.mean * 0.18215
        inc, dep = noise[:, :4].clone(), noise[:, 4:].clone()
        sched.set_timesteps(args.steps)
        for t in sched.timesteps:
            parts = {"rgb": z_rgb.expand(E, -1, -1, -1), "incident": inc, "depth": dep}
            sample = torch.cat([parts[k] for k in manifest["unet_input_order"]], dim=1)
            out = unet(sample, t, embed.expand(E, -1, -1)).sample
            inc = sched.step(out[:, :4], t, inc).prev_sample
            dep = sched.step(out[:, 4:], t, dep).prev_sample
        maps = vae.decode(inc / 0.18215).sample.clamp(-1, 1)
    want = maps.mean(0).permute(1, 2, 0).numpy()

    with tempfile.TemporaryDirectory() as tmp:
        np.save(os.path.join(tmp, "noise.npy"), noise.numpy())
        subprocess.run([args.engine, "calibrate", args.image, "--model", args.model, "--noise", os.path.join(tmp, "noise.npy"),
                        "--ensemble", str(E), "--steps", str(args.steps), "--precision", "fp32", "--quiet",
                        "--out", os.path.join(tmp, "out")], check=True)
        got = np.load(os.path.join(tmp, "out", "incident.npy"))
    diff = np.abs(got - want)
    print(f"incident map {got.shape}: max |engine - diffusers| {diff.max():.2e}, mean {diff.mean():.2e}, "
          f"max |diffusers| {np.abs(want).max():.3f}")


if __name__ == "__main__":
    main()
