#!/usr/bin/env python3
"""Writes a full-size stand-in for the official DiffCalib release, with random
weights, for timing `diffcalib model import`: OUT/stable-diffusion-2-1/ (vae/ as a
pickled fp32 .bin, scheduler/), OUT/diffcalib-best.zip (a 12-in / 8-out U-Net,
pickled fp32, under diffcalib-best/unet/ as the release zips it) and
OUT/empty_text_embed.pt. About 3.8 GB; needs diffusers (tools/README.md's venv).

    python3 tools/bench/make_release_standin.py OUT
"""
import argparse
import json
import os
import shutil
import zipfile

import make_sd21_folder as sd21


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    out = ap.parse_args().out
    import safetensors.torch  # noqa: F401  (diffusers 0.25 expects it imported)
    import torch
    from diffusers import AutoencoderKL, UNet2DConditionModel

    base = os.path.join(out, "stable-diffusion-2-1")
    for sub, cfg, name in [("vae", sd21.VAE, "config.json"), ("scheduler", sd21.SCHEDULER, "scheduler_config.json")]:
        os.makedirs(os.path.join(base, sub), exist_ok=True)
        with open(os.path.join(base, sub, name), "w") as f:
            json.dump(cfg, f, indent=2)
    AutoencoderKL.from_config(sd21.VAE).save_pretrained(os.path.join(base, "vae"), safe_serialization=False)
    unet_dir = os.path.join(out, "diffcalib-best", "unet")
    UNet2DConditionModel.from_config(sd21.UNET).save_pretrained(unet_dir, safe_serialization=False)
    torch.save(torch.zeros(1, 77, 1024), os.path.join(out, "empty_text_embed.pt"))
    with zipfile.ZipFile(os.path.join(out, "diffcalib-best.zip"), "w", zipfile.ZIP_STORED, allowZip64=True) as z:
        for name in os.listdir(unet_dir):
            z.write(os.path.join(unet_dir, name), "diffcalib-best/unet/" + name)
    shutil.rmtree(os.path.join(out, "diffcalib-best"))


if __name__ == "__main__":
    main()
