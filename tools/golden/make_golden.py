#!/usr/bin/env python3
"""Writes tests/golden/: tiny SD-2.1-shaped diffusers models with random weights,
their inputs and outputs, for the engine's model tests.

Development tool only (the build and the tests never run Python). Environment:
a venv over Debian's python3-torch (1.13) with
    pip install diffusers==0.25.0 huggingface_hub==0.20.3 safetensors
Run:  .venv/bin/python tools/golden/make_golden.py [--out tests/golden] [--only timestep]
"""
import argparse
import json
import os

import numpy as np
import safetensors.torch  # noqa: F401  (diffusers 0.25 expects it imported)
import torch

from diffusers import AutoencoderKL, UNet2DConditionModel  # noqa: E402

SEED = 20261214


class PlainAttnProcessor:
    """diffusers 0.25's AttnProcessor with the products written as broadcast
    multiply-and-sum. Its baddbmm(torch.empty(...), beta=0) / bmm path returned NaN
    intermittently on Debian's PyTorch 1.13 CPU (docs/reference.md; seen here in the
    2-key cross attention even with a zeroed input), so no BLAS call is left in it."""

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None, scale=1.0):
        assert attention_mask is None and attn.spatial_norm is None
        residual = hidden_states
        input_ndim = hidden_states.ndim
        if input_ndim == 4:
            b, c, h, w = hidden_states.shape
            hidden_states = hidden_states.view(b, c, h * w).transpose(1, 2)
        if attn.group_norm is not None:
            hidden_states = attn.group_norm(hidden_states.transpose(1, 2)).transpose(1, 2)
        query = attn.to_q(hidden_states)
        context = hidden_states if encoder_hidden_states is None else encoder_hidden_states
        key = attn.to_k(context)
        value = attn.to_v(context)
        q = attn.head_to_batch_dim(query).float()
        k = attn.head_to_batch_dim(key).float()
        v = attn.head_to_batch_dim(value).float()
        scores = (q[:, :, None, :] * k[:, None, :, :]).sum(-1) * attn.scale
        probs = scores.softmax(dim=-1)
        out = (probs[:, :, :, None] * v[:, None, :, :]).sum(2).to(query.dtype)
        out = attn.batch_to_head_dim(out)
        out = attn.to_out[0](out)
        out = attn.to_out[1](out)
        if input_ndim == 4:
            out = out.transpose(-1, -2).reshape(b, c, h, w)
        if attn.residual_connection:
            out = out + residual
        return out / attn.rescale_output_factor




def perturb(model, gen):
    """Random values for every parameter a fresh model initialises to constants
    (norm scales and biases, zero biases), so every weight matters to the output."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            flat = p.detach().flatten()
            if torch.all(flat == flat[0]):
                base = 1.0 if name.endswith("weight") and flat[0].item() == 1.0 else 0.0
                p.copy_(base + 0.1 * torch.randn(p.shape, generator=gen))


def save_npy(out, name, t):
    a = t.detach().cpu().numpy().astype(np.float32)
    assert np.isfinite(a).all(), f"{name} has non-finite values"
    np.save(os.path.join(out, name + ".npy"), a)


def save_model(model, folder):
    """Saves fp16 weights (to keep tests/golden small) and leaves the model in fp32
    holding exactly those values, so the reference runs on what the files hold."""
    os.makedirs(folder, exist_ok=True)
    model.half()
    model.save_pretrained(folder, safe_serialization=True)
    model.float()


def make_unet(out, gen):
    unet = UNet2DConditionModel(
        sample_size=8, in_channels=12, out_channels=8,
        down_block_types=("CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"),
        up_block_types=("UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"),
        block_out_channels=(32, 32, 32, 32), layers_per_block=2,
        attention_head_dim=(2, 2, 2, 2),  # diffusers' quirk: these are head counts
        cross_attention_dim=32, use_linear_projection=True, upcast_attention=True,
        norm_num_groups=32, norm_eps=1e-5, flip_sin_to_cos=True, freq_shift=0)
    perturb(unet, gen)
    unet.eval()
    unet.set_attn_processor(PlainAttnProcessor())
    save_model(unet, os.path.join(out, "unet"))
    n = sum(p.numel() for p in unet.parameters())
    context = torch.randn(2, 2, 32, generator=gen)
    save_npy(out, "unet_context", context)
    cases = [("8x8", 8, 8, [999, 501]), ("8x8_t1", 8, 8, [1, 1]), ("odd5x7", 5, 7, [801, 101])]
    with torch.no_grad():
        for name, h, w, ts in cases:
            sample = torch.randn(2, 12, h, w, generator=gen)
            t = torch.tensor(ts, dtype=torch.float32)
            y = unet(sample, t, encoder_hidden_states=context).sample
            save_npy(out, f"unet_{name}_sample", sample)
            save_npy(out, f"unet_{name}_t", t)
            save_npy(out, f"unet_{name}_out", y)
    return n, [c[0] for c in cases]


def make_vae(out, gen):
    vae = AutoencoderKL(
        in_channels=3, out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * 4, up_block_types=("UpDecoderBlock2D",) * 4,
        block_out_channels=(32, 32, 32, 32), layers_per_block=2, latent_channels=4,
        norm_num_groups=32, sample_size=32, scaling_factor=0.18215)
    perturb(vae, gen)
    vae.eval()
    vae.set_attn_processor(PlainAttnProcessor())
    folder = os.path.join(out, "vae")
    save_model(vae, folder)
    # the same weights as a PyTorch zip-pickle checkpoint, for the .bin reader
    torch.save({k: v.half() for k, v in vae.state_dict().items()}, os.path.join(folder, "diffusion_pytorch_model.bin"))
    n = sum(p.numel() for p in vae.parameters())
    with torch.no_grad():
        for name, h, w in [("32x32", 32, 32), ("odd24x40", 24, 40)]:
            image = torch.rand(2, 3, h, w, generator=gen) * 2 - 1
            mean = vae.encode(image).latent_dist.mean
            latent = torch.randn(mean.shape, generator=gen)
            decoded = vae.decode(latent).sample
            save_npy(out, f"vae_{name}_image", image)
            save_npy(out, f"vae_{name}_mean", mean)
            save_npy(out, f"vae_{name}_latent", latent)
            save_npy(out, f"vae_{name}_decoded", decoded)
    return n


class _RunsACommand:
    """Unpickling this would run a shell command: the engine must refuse it."""

    def __reduce__(self):
        return (os.system, ("touch /tmp/diffcalib-pickle-was-executed",))


def make_refusals(out):
    """PyTorch-style archives whose pickle calls os.system, for the loader's refusal test."""
    import pickle
    import zipfile
    folder = os.path.join(out, "refuse")
    os.makedirs(folder, exist_ok=True)
    with zipfile.ZipFile(os.path.join(folder, "os_system.pt"), "w", zipfile.ZIP_STORED) as z:
        z.writestr("os_system/data.pkl", pickle.dumps({"weight": _RunsACommand()}, protocol=2))
        z.writestr("os_system/version", "3\n")


def write_ppm(path, img):
    h, w, _ = img.shape
    with open(path, "wb") as f:
        f.write(b"P6\n%d %d\n255\n" % (w, h))
        f.write(img.astype(np.uint8).tobytes())


def make_pipeline(out, gen):
    """The reference DiffCalib inference (docs/reference.md steps 1-6) with diffusers
    components on the tiny models, with recorded noise, for both released
    conventions, at a non-square processing size (64x48: latent 8x6)."""
    from diffusers import DDIMScheduler
    sched_cfg = {"_class_name": "DDIMScheduler", "beta_end": 0.012, "beta_schedule": "scaled_linear",
                 "beta_start": 0.00085, "clip_sample": False, "num_train_timesteps": 1000,
                 "prediction_type": "v_prediction", "set_alpha_to_one": False, "skip_prk_steps": True,
                 "steps_offset": 1, "timestep_spacing": "leading", "trained_betas": None}
    os.makedirs(os.path.join(out, "scheduler"), exist_ok=True)
    with open(os.path.join(out, "scheduler", "scheduler_config.json"), "w") as f:
        json.dump(sched_cfg, f, indent=2)
    embed = torch.randn(1, 2, 32, generator=gen).half()
    torch.save(embed, os.path.join(out, "empty_text_embed.pt"))  # a bare tensor, as the official file
    embed = embed.float()
    unet = UNet2DConditionModel.from_pretrained(os.path.join(out, "unet")).float().eval()
    vae = AutoencoderKL.from_pretrained(os.path.join(out, "vae")).float().eval()
    unet.set_attn_processor(PlainAttnProcessor())
    vae.set_attn_processor(PlainAttnProcessor())
    img = (torch.rand(48, 64, 3, generator=gen) * 255).round().numpy()
    write_ppm(os.path.join(out, "pipeline_image.ppm"), img)
    # DDIM timesteps and coefficients, for the scheduler test
    s = DDIMScheduler.from_config(sched_cfg)
    s.set_timesteps(10)
    with open(os.path.join(out, "ddim.json"), "w") as f:
        json.dump({"timesteps": s.timesteps.tolist(), "alphas_cumprod": s.alphas_cumprod.tolist(),
                   "final_alpha_cumprod": float(s.final_alpha_cumprod)}, f)
    x = torch.randn(2, 4, 3, 3, generator=gen)
    v = torch.randn(2, 4, 3, 3, generator=gen)
    save_npy(out, "ddim_x", x)
    save_npy(out, "ddim_v", v)
    save_npy(out, "ddim_x_prev_901", s.step(v, 901, x).prev_sample)
    save_npy(out, "ddim_x_prev_1", s.step(v, 1, x).prev_sample)

    E, steps = 3, 4
    variants = {
        "best": (["rgb", "depth", "incident"], "image_latent"),
        "pcd": (["rgb", "incident", "depth"], "noise"),
    }
    manifests = {}
    with torch.no_grad():
        rgb = torch.from_numpy(img).float().permute(2, 0, 1)[None] / 255 * 2 - 1
        rgb_latent = vae.encode(rgb).latent_dist.mean * 0.18215
        for name, (order, depth_init) in variants.items():
            c = 4 if depth_init == "image_latent" else 8
            noise = torch.randn(E, c, 6, 8, generator=gen)
            save_npy(out, f"pipeline_{name}_noise", noise)
            incident = noise[:, :4].clone()
            depth = rgb_latent.repeat(E, 1, 1, 1) if depth_init == "image_latent" else noise[:, 4:8].clone()
            sched = DDIMScheduler.from_config(sched_cfg)
            sched.set_timesteps(steps)
            context = embed.repeat(E, 1, 1)
            for t in sched.timesteps:
                parts = {"rgb": rgb_latent.repeat(E, 1, 1, 1), "depth": depth, "incident": incident}
                pred = unet(torch.cat([parts[k] for k in order], 1), t, encoder_hidden_states=context).sample
                incident = sched.step(pred[:, :4], t, incident).prev_sample
                depth = sched.step(pred[:, 4:8], t, depth).prev_sample
            inc = torch.stack([vae.decode(incident[e:e + 1] / 0.18215).sample.clip(-1, 1)[0] for e in range(E)])
            dep = torch.stack([vae.decode(depth[e:e + 1] / 0.18215).sample.clip(-1, 1)[0] for e in range(E)])
            save_npy(out, f"pipeline_{name}_incident", inc.mean(0).permute(1, 2, 0))
            save_npy(out, f"pipeline_{name}_depth", dep.mean(0).mean(0))
            manifests[name] = {"unet_input_order": order, "depth_latent_init": depth_init,
                               "unet_output_order": ["incident", "depth"], "processing_res": 64}
    with open(os.path.join(out, "diffcalib.json"), "w") as f:
        json.dump(manifests["best"], f, indent=2)
    with open(os.path.join(out, "diffcalib_pcd.json"), "w") as f:
        json.dump(manifests["pcd"], f, indent=2)
    return {"ensemble": E, "steps": steps, "processing": [64, 48]}


# (dim, flip_sin_to_cos, downscale_freq_shift) of the engine's timestep test
TIMESTEP_CASES = [(320, True, 0.0), (32, False, 1.0), (33, True, 0.0)]
TIMESTEPS = [999.0, 801.0, 1.0, 0.0]


def make_timestep(out):
    """diffusers' own sinusoidal embedding (the U-Net's time_proj), in fp32, so the
    engine's formula is checked against numbers it did not make itself."""
    from diffusers.models.embeddings import get_timestep_embedding
    t = torch.tensor(TIMESTEPS, dtype=torch.float32)
    cases = []
    for dim, flip, shift in TIMESTEP_CASES:
        e = get_timestep_embedding(t, dim, flip_sin_to_cos=flip, downscale_freq_shift=shift)
        name = f"timestep_{dim}_{int(flip)}_{int(shift)}"
        save_npy(out, name, e.to(torch.float32))
        cases.append({"name": name, "dim": dim, "flip_sin_to_cos": flip, "freq_shift": shift})
    with open(os.path.join(out, "timestep.json"), "w") as f:
        json.dump({"timesteps": TIMESTEPS, "cases": cases, "diffusers": __import__("diffusers").__version__}, f, indent=2)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "..", "tests", "golden"))
    ap.add_argument("--only", choices=["timestep"], help="write only this part")
    args = ap.parse_args()
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    if args.only == "timestep":
        make_timestep(out)
        return
    torch.manual_seed(SEED)
    gen = torch.Generator().manual_seed(SEED)
    unet_params, unet_cases = make_unet(out, gen)
    vae_params = make_vae(out, gen)
    make_refusals(out)
    pipeline = make_pipeline(out, gen)
    make_timestep(out)
    manifest = {"generator": "tools/golden/make_golden.py", "seed": SEED, "torch": torch.__version__,
                "diffusers": __import__("diffusers").__version__, "unet_parameters": unet_params,
                "vae_parameters": vae_params, "unet_cases": unet_cases, "pipeline": pipeline}
    with open(os.path.join(out, "manifest.json"), "w") as f:
        json.dump(manifest, f, indent=2)
    print(json.dumps(manifest))


if __name__ == "__main__":
    main()
