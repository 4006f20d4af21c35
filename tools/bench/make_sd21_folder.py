#!/usr/bin/env python3
"""Writes a full-size SD-2.1-shaped DiffCalib model folder: unet/ (12 in, 8 out),
vae/, scheduler/ configs and diffcalib.json, as the official checkpoints have them.
With --weights random it also writes random fp16 weights (3.5 GB for the U-Net
alone; needs diffusers), for benchmarks. Configs only need the standard library.

    python3 tools/bench/make_sd21_folder.py OUT [--weights random]
"""
import argparse
import json
import os

UNET = {
    "_class_name": "UNet2DConditionModel", "_diffusers_version": "0.25.0",
    "act_fn": "silu", "attention_head_dim": [5, 10, 20, 20], "block_out_channels": [320, 640, 1280, 1280],
    "center_input_sample": False, "cross_attention_dim": 1024,
    "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
    "downsample_padding": 1, "dual_cross_attention": False, "flip_sin_to_cos": True, "freq_shift": 0,
    "in_channels": 12, "layers_per_block": 2, "mid_block_scale_factor": 1, "norm_eps": 1e-05,
    "norm_num_groups": 32, "num_class_embeds": None, "only_cross_attention": False, "out_channels": 8,
    "sample_size": 96, "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
    "upcast_attention": True, "use_linear_projection": True,
}
VAE = {
    "_class_name": "AutoencoderKL", "_diffusers_version": "0.25.0", "act_fn": "silu",
    "block_out_channels": [128, 256, 512, 512],
    "down_block_types": ["DownEncoderBlock2D"] * 4, "up_block_types": ["UpDecoderBlock2D"] * 4,
    "in_channels": 3, "out_channels": 3, "latent_channels": 4, "layers_per_block": 2, "norm_num_groups": 32,
    "sample_size": 768, "scaling_factor": 0.18215,
}
SCHEDULER = {
    "_class_name": "DDIMScheduler", "_diffusers_version": "0.25.0", "beta_end": 0.012,
    "beta_schedule": "scaled_linear", "beta_start": 0.00085, "clip_sample": False, "num_train_timesteps": 1000,
    "prediction_type": "v_prediction", "set_alpha_to_one": False, "skip_prk_steps": True, "steps_offset": 1,
    "timestep_spacing": "leading", "trained_betas": None,
}
MANIFEST = {"unet_input_order": ["rgb", "depth", "incident"], "depth_latent_init": "image_latent",
            "unet_output_order": ["incident", "depth"], "processing_res": 768}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--weights", choices=["none", "random"], default="none")
    a = ap.parse_args()
    for sub, cfg in [("unet", UNET), ("vae", VAE), ("scheduler", SCHEDULER)]:
        os.makedirs(os.path.join(a.out, sub), exist_ok=True)
        name = "scheduler_config.json" if sub == "scheduler" else "config.json"
        with open(os.path.join(a.out, sub, name), "w") as f:
            json.dump(cfg, f, indent=2)
    with open(os.path.join(a.out, "diffcalib.json"), "w") as f:
        json.dump(MANIFEST, f, indent=2)
    if a.weights == "random":
        import safetensors.torch  # noqa: F401  (diffusers 0.25 expects it imported)
        import torch
        from diffusers import AutoencoderKL, UNet2DConditionModel
        for sub, cls in [("unet", UNet2DConditionModel), ("vae", AutoencoderKL)]:
            model = cls.from_config(cls.load_config(os.path.join(a.out, sub))).half()
            model.save_pretrained(os.path.join(a.out, sub), safe_serialization=True)
        torch.save(torch.zeros(1, 2, 1024, dtype=torch.float16), os.path.join(a.out, "empty_text_embed.pt"))
    print(a.out)


if __name__ == "__main__":
    main()
