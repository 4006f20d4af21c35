#!/usr/bin/env python3
"""Trains a small DiffCalib (AutoencoderKL + 12-in/8-out UNet2DConditionModel)
on a diffcalib-synth dataset and writes a diffusers model folder the engine
loads. The recipe follows the DiffCalib paper (AAAI'25) at small scale:

  vae     AutoencoderKL trained on images, incident maps and depth replicated
          to 3 channels (L1 reconstruction + a small KL term).
  encode  freezes the VAE and caches latents of (image, incident, depth) for
          several intrinsic augmentations of every sample: random enlarge up
          to 2x and crop (DiffCalib / CtRL-Ctrl), then the square resize to the
          processing size, with the incident map computed from the resulting K.
  unet    v-prediction, DDPM 1000 steps with SD's scaled-linear betas,
          multi-resolution (pyramid) noise, joint incident + depth loss, the
          U-Net input = concat(image, incident, depth) latents ("pcd" order).
  export  writes DIR/{vae,unet,scheduler}, empty_text_embed.safetensors and
          diffcalib.json, fp16 weights.

Every stage checkpoints to --work and resumes from its last checkpoint, so an
interrupted run continues where it stopped:

  python tools/train/train.py all --data DATA --work WORK --out models/diffcalib-default
"""
import argparse
import json
import math
import os
import shutil
import sys
import time

import numpy as np
import safetensors.torch  # noqa: F401  (must load before diffusers on Debian's torch 1.13)
import torch
import torch.nn.functional as F
from PIL import Image

from diffusers import AutoencoderKL, DDIMScheduler, UNet2DConditionModel

PROCESSING_RES = 128
VAE_CONFIG = dict(in_channels=3, out_channels=3, down_block_types=["DownEncoderBlock2D"] * 4,
                  up_block_types=["UpDecoderBlock2D"] * 4, block_out_channels=[16, 32, 64, 128],
                  layers_per_block=1, latent_channels=4, norm_num_groups=16, sample_size=PROCESSING_RES,
                  scaling_factor=0.18215)
UNET_CONFIG = dict(sample_size=PROCESSING_RES // 8, in_channels=12, out_channels=8,
                   down_block_types=["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
                   up_block_types=["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
                   block_out_channels=[64, 128, 192], layers_per_block=1, attention_head_dim=[2, 4, 6],
                   cross_attention_dim=64, use_linear_projection=True, norm_num_groups=32,
                   flip_sin_to_cos=True, freq_shift=0, upcast_attention=True)
SCHEDULER_CONFIG = dict(_class_name="DDIMScheduler", num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012,
                        beta_schedule="scaled_linear", prediction_type="v_prediction", set_alpha_to_one=False,
                        steps_offset=1, timestep_spacing="leading", clip_sample=False)
LATENT_SCALE = 0.18215


def log(*args):
    print(time.strftime("%H:%M:%S"), *args, flush=True)


# ---------------------------------------------------------------- data

class Dataset:
    """A diffcalib-synth folder: NNNNNN.png, NNNNNN.depth.npy, cameras.json."""

    def __init__(self, folder):
        with open(os.path.join(folder, "cameras.json")) as f:
            cameras = json.load(f)
        self.folder = folder
        self.names = sorted(cameras)
        self.cameras = [cameras[n] for n in self.names]

    def __len__(self):
        return len(self.names)

    def load(self, i):
        image = np.asarray(Image.open(os.path.join(self.folder, self.names[i])).convert("RGB"), dtype=np.float32) / 255.0
        depth = np.load(os.path.join(self.folder, self.cameras[i]["depth"])).astype(np.float32)
        return image, depth, self.cameras[i]


def incident_map(fx, fy, cx, cy, width, height):
    """normalize(K^-1 [u, v, 1]) at pixel centres, [3, H, W]."""
    u = (torch.arange(width, dtype=torch.float64) + 0.5 - cx) / fx
    v = (torch.arange(height, dtype=torch.float64) + 0.5 - cy) / fy
    x = u[None, :].expand(height, width)
    y = v[:, None].expand(height, width)
    ray = torch.stack([x, y, torch.ones_like(x)])
    return (ray / ray.norm(dim=0, keepdim=True)).float()


def normalise_depth(depth, region=None):
    """Affine-invariant depth in [-1, 1] from the 2nd and 98th percentiles, as Marigold trains;
    region (x0, y0, w, h) limits the percentiles to the image's content (letterbox)."""
    x0, y0, w, h = region if region else (0, 0, depth.shape[1], depth.shape[0])
    content = depth[y0:y0 + h, x0:x0 + w]
    lo, hi = torch.quantile(content.flatten(), torch.tensor([0.02, 0.98], dtype=depth.dtype))
    return ((depth - lo) / (hi - lo).clamp_min(1e-6) * 2 - 1).clamp(-1, 1)


def fit_region(w, h, res, fit):
    """Where a w x h image lands on the res x res canvas: (x0, y0, cw, ch). "squash"
    fills the canvas (the reference); "letterbox" keeps the aspect ratio, the long
    side spanning the canvas, centred. Rounding as the engine's io::fit_region."""
    if fit == "squash":
        return 0, 0, res, res
    scale = res / max(w, h)
    cw, ch = max(1, math.floor(w * scale + 0.5)), max(1, math.floor(h * scale + 0.5))
    return (res - cw) // 2, (res - ch) // 2, cw, ch


def augment(image, depth, cam, rng, enlarge_probability, res=PROCESSING_RES, fit="squash"):
    """Intrinsic augmentation then the resize to the res x res canvas.

    Enlarge by s in [1, 2] and crop back to the original size, the crop placed
    so the principal point stays within 8% of the centre (the generator's own
    range); then resample onto the canvas as the engine does (fit_region). A
    letterbox's padding is 0 in the image and the content's edge in depth; the
    incident map covers the whole canvas (its rays follow K past the content).
    Returns image in [-1, 1] [3, res, res], incident [3, res, res], depth
    [3, res, res] and K on the canvas."""
    h, w = depth.shape
    s = rng.uniform(1.0, 2.0) if rng.random() < enlarge_probability else 1.0
    fx, fy, cx, cy = cam["fx"] * s, cam["fy"] * s, cam["cx"] * s, cam["cy"] * s
    ox_lo, ox_hi = max(0.0, cx - 0.58 * w), min(w * s - w, cx - 0.42 * w)
    oy_lo, oy_hi = max(0.0, cy - 0.58 * h), min(h * s - h, cy - 0.42 * h)
    ox = rng.uniform(ox_lo, ox_hi) if ox_hi > ox_lo else 0.0
    oy = rng.uniform(oy_lo, oy_hi) if oy_hi > oy_lo else 0.0
    cx, cy = cx - ox, cy - oy
    x0, y0, cw, ch = fit_region(w, h, res, fit)
    # canvas pixel centre i + 0.5 -> (i + 0.5 - x0) * w / cw in the crop (clamped to the
    # content) -> (x + ox) / s in the original
    xs = ((torch.arange(res, dtype=torch.float32) + 0.5 - x0).clamp(0.5, cw - 0.5) * w / cw + ox) / s
    ys = ((torch.arange(res, dtype=torch.float32) + 0.5 - y0).clamp(0.5, ch - 0.5) * h / ch + oy) / s
    grid = torch.stack(torch.meshgrid(2 * xs / w - 1, 2 * ys / h - 1, indexing="xy"), dim=-1)[None]
    img = torch.from_numpy(image).permute(2, 0, 1)[None]
    img = F.grid_sample(img, grid, mode="bicubic", padding_mode="border", align_corners=False)[0].clamp(0, 1) * 2 - 1
    if (cw, ch) != (res, res):
        pad = torch.ones(res, res, dtype=torch.bool)
        pad[y0:y0 + ch, x0:x0 + cw] = False
        img[:, pad] = 0.0
    dep = F.grid_sample(torch.from_numpy(depth)[None, None], grid, mode="nearest", padding_mode="border",
                        align_corners=False)[0, 0]
    sx, sy = cw / w, ch / h
    K = (fx * sx, fy * sy, cx * sx + x0, cy * sy + y0)
    inc = incident_map(*K, res, res)
    return img, inc, normalise_depth(dep, (x0, y0, cw, ch))[None].expand(3, res, res), K


# ---------------------------------------------------------------- stages

def save_checkpoint(path, state):
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def train_vae(args):
    data = Dataset(args.data)
    ckpt = os.path.join(args.work, "vae.ckpt")
    vae = AutoencoderKL(**VAE_CONFIG)
    opt = torch.optim.AdamW(vae.parameters(), lr=args.vae_lr, weight_decay=0.0)
    step = 0
    if os.path.exists(ckpt):
        state = torch.load(ckpt)
        vae.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step = state["step"]
        log(f"vae: resumed at step {step}")
    rng = np.random.default_rng(1000 + step)
    gen = torch.Generator().manual_seed(1000 + step)
    crop = args.vae_crop
    start = time.time()
    while step < args.vae_steps:
        batch = []
        for _ in range(args.vae_batch):
            image, depth, cam = data.load(int(rng.integers(len(data))))
            img, inc, dep, _ = augment(image, depth, cam, rng, 0.5, fit=args.fit)
            x0, y0 = rng.integers(0, PROCESSING_RES - crop + 1, size=2)
            # the three modalities share the autoencoder; incident and depth are what it must decode well
            which = rng.choice(3, p=[0.25, 0.5, 0.25])
            x = (img, inc, dep)[which]
            batch.append(x[:, y0:y0 + crop, x0:x0 + crop])
        x = torch.stack(batch)
        posterior = vae.encode(x).latent_dist
        z = posterior.sample(generator=gen)
        rec = vae.decode(z).sample
        loss = (rec - x).abs().mean() + 1e-6 * posterior.kl().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            log(f"vae step {step}/{args.vae_steps} loss {loss.item():.4f} ({(time.time() - start) / 25:.2f} s/step)")
            start = time.time()
        if step % 200 == 0 or step == args.vae_steps:
            save_checkpoint(ckpt, {"model": vae.state_dict(), "opt": opt.state_dict(), "step": step})
    return vae


def load_vae(args, decoder_tuned=True):
    """The trained VAE; with decoder_tuned, its decoder from the `decoder` stage when that ran.
    A --work with no VAE of its own takes the one of the --init-from model."""
    ckpt = os.path.join(args.work, "vae.ckpt")
    if not os.path.exists(ckpt) and args.init_from:
        return AutoencoderKL.from_pretrained(os.path.join(args.init_from, "vae")).float().eval()
    vae = AutoencoderKL(**VAE_CONFIG)
    vae.load_state_dict(torch.load(ckpt)["model"])
    tuned = os.path.join(args.work, "decoder-best.ckpt")
    if decoder_tuned and os.path.exists(tuned):
        vae.load_state_dict(torch.load(tuned)["model"])
    return vae.eval()


def roundtrip_errors(vae, data, indices, seed):
    """Mean e_f, e_b of ground-truth incident maps encoded, decoded and solved."""
    rng = np.random.default_rng(seed)
    ef, eb = [], []
    for i in indices:
        image, depth, cam = data.load(i)
        _, inc, _, K = augment(image, depth, cam, rng, 0.0)
        with torch.no_grad():
            rec = vae.decode(vae.encode(inc[None]).latent_dist.mean).sample.clamp(-1, 1)[0]
        fx, fy, cx, cy = fit_intrinsics(rec)
        ef.append(max(abs(fx - K[0]) / K[0], abs(fy - K[1]) / K[1]))
        eb.append(max(2 * abs(cx - K[2]) / PROCESSING_RES, 2 * abs(cy - K[3]) / PROCESSING_RES))
    return float(np.mean(ef)), float(np.mean(eb))


def tune_decoder(args):
    """Fine-tunes the decoder (encoder frozen, so the latent space the U-Net learns
    stays the same) on the maps it must decode: incident maps and depth, at the
    processing size, from the encoder's mean as at inference. The last 300
    training samples are held out; the checkpoint with the lowest round-trip e_f
    on them is kept."""
    data = Dataset(args.data)
    vae = load_vae(args, decoder_tuned=False)
    for p in list(vae.encoder.parameters()) + list(vae.quant_conv.parameters()):
        p.requires_grad_(False)
    params = list(vae.decoder.parameters()) + list(vae.post_quant_conv.parameters())
    opt = torch.optim.AdamW(params, lr=args.decoder_lr, weight_decay=0.0)
    ckpt, best_path = os.path.join(args.work, "decoder.ckpt"), os.path.join(args.work, "decoder-best.ckpt")
    step, best = 0, float("inf")
    if os.path.exists(ckpt):
        state = torch.load(ckpt)
        vae.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step, best = state["step"], state["best"]
        log(f"decoder: resumed at step {step}")
    held_out = list(range(len(data) - 300, len(data)))[::10]
    if step == 0:
        best = roundtrip_errors(vae, data, held_out, 5)[0]
        log(f"decoder: before tuning, held-out round-trip e_f {best:.4f}")
    rng = np.random.default_rng(3000 + step)
    vae.train()
    while step < args.decoder_steps:
        xs = []
        for _ in range(args.vae_batch):
            image, depth, cam = data.load(int(rng.integers(len(data) - 300)))
            _, inc, dep, _ = augment(image, depth, cam, rng, 0.5, fit=args.fit)
            xs.append(inc if rng.random() < 0.7 else dep)
        x = torch.stack(xs)
        with torch.no_grad():
            z = vae.encode(x).latent_dist.mean
        loss = (vae.decode(z).sample - x).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            log(f"decoder step {step}/{args.decoder_steps} loss {loss.item():.4f}")
        if step % 150 == 0 or step == args.decoder_steps:
            vae.eval()
            ef, eb = roundtrip_errors(vae, data, held_out, 5)
            vae.train()
            log(f"decoder step {step}: held-out round-trip e_f {ef:.4f} e_b {eb:.4f} (best {best:.4f})")
            if ef < best:
                best = ef
                save_checkpoint(best_path, {"model": vae.state_dict(), "step": step, "e_f": ef, "e_b": eb})
            save_checkpoint(ckpt, {"model": vae.state_dict(), "opt": opt.state_dict(), "step": step, "best": best})


def encode_latents(args):
    """Caches [N, 3, 4, h, w] fp16 latents (image, incident, depth), scaled by 0.18215."""
    path, meta_path = os.path.join(args.work, "latents.pt"), os.path.join(args.work, "latents.json")
    meta = {"fit": args.fit, "variants": args.variants}
    if os.path.exists(path):
        # latents made before the fit was recorded were squashed
        done = json.load(open(meta_path)) if os.path.exists(meta_path) else {"fit": "squash"}
        if done["fit"] != args.fit:
            sys.exit(f"{path} holds --fit {done['fit']} latents, not {args.fit}: use another --work")
        return torch.load(path)
    data = Dataset(args.data)
    vae = load_vae(args)
    rng = np.random.default_rng(7)
    chunks, parts = [], os.path.join(args.work, "latents-part")
    os.makedirs(parts, exist_ok=True)
    chunk = 256
    total = args.variants
    start = time.time()
    for c0 in range(0, total, chunk):
        part = os.path.join(parts, f"{c0:08d}.pt")
        if os.path.exists(part):
            chunks.append(torch.load(part))
            continue
        items = []
        for k in range(c0, min(total, c0 + chunk)):
            image, depth, cam = data.load(k % len(data))
            rng_k = np.random.default_rng([7, k])
            img, inc, dep, _ = augment(image, depth, cam, rng_k, 0.0 if k < len(data) else 1.0, fit=args.fit)
            items.append(torch.stack([img, inc, dep]))
        x = torch.stack(items)  # [B, 3, 3, H, W]
        with torch.no_grad():
            z = vae.encode(x.flatten(0, 1)).latent_dist.mean * LATENT_SCALE
        z = z.unflatten(0, (x.shape[0], 3)).half()
        save_checkpoint(part, z)
        chunks.append(z)
        log(f"encode {min(total, c0 + chunk)}/{total} ({time.time() - start:.0f} s)")
    latents = torch.cat(chunks)
    save_checkpoint(path, latents)
    with open(meta_path, "w") as f:
        json.dump(meta, f)
    return latents


def fit_intrinsics(incident):
    """Least-squares K from an incident map [3, H, W]: u = fx x/z + cx, v = fy y/z + cy."""
    _, h, w = incident.shape
    a = (incident[0] / incident[2]).flatten().double()
    b = (incident[1] / incident[2]).flatten().double()
    u = (torch.arange(w, dtype=torch.float64) + 0.5).repeat(h)
    v = (torch.arange(h, dtype=torch.float64) + 0.5).repeat_interleave(w)
    fx, cx = torch.linalg.lstsq(torch.stack([a, torch.ones_like(a)], 1), u[:, None]).solution.flatten().tolist()
    fy, cy = torch.linalg.lstsq(torch.stack([b, torch.ones_like(b)], 1), v[:, None]).solution.flatten().tolist()
    return fx, fy, cx, cy


def check_vae(args):
    """The accuracy bound the VAE sets: ground-truth incident maps encoded, decoded
    and solved (least squares), e_f and e_b at the processing size."""
    data = Dataset(args.data)
    n = min(args.check_samples, len(data))
    ef, eb = roundtrip_errors(load_vae(args), data, range(n), 99)
    log(f"vae round trip over {n} samples: e_f mean {ef:.4f}, e_b mean {eb:.4f}")


def pyramid_noise(shape, gen, strength):
    """Multi-resolution noise (Whitaker 2023) as Marigold trains with it, unit
    variance; `strength` [B] is annealed with the timestep by the caller."""
    b, c, h, w = shape
    noise = torch.randn(shape, generator=gen)
    strength = strength.view(b, 1, 1, 1)
    scale = torch.ones_like(strength)
    size_h, size_w = h, w
    while min(size_h, size_w) > 1:
        size_h, size_w = max(1, size_h // 2), max(1, size_w // 2)
        scale *= strength
        coarse = torch.randn((b, c, size_h, size_w), generator=gen)
        noise = noise + F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=False) * scale
    return noise / noise.flatten(1).std(dim=1).view(b, 1, 1, 1)


def train_unet(args):
    latents = encode_latents(args)
    n = latents.shape[0]
    ckpt = os.path.join(args.work, "unet.ckpt")
    unet = UNet2DConditionModel(**UNET_CONFIG)
    # the "empty text" conditioning: no text encoder runs, so it is learnt with the U-Net
    embed = torch.nn.Parameter(torch.randn(1, 2, UNET_CONFIG["cross_attention_dim"], generator=torch.Generator().manual_seed(3)))
    params = list(unet.parameters()) + [embed]
    opt = torch.optim.AdamW(params, lr=args.unet_lr, weight_decay=1e-2)
    ema = [p.detach().clone() for p in params]
    step, base_steps = 0, base_trained_steps(args)
    if os.path.exists(ckpt):
        state = torch.load(ckpt)
        unet.load_state_dict(state["model"])
        embed.data.copy_(state["embed"])
        opt.load_state_dict(state["opt"])
        ema = state["ema"]
        step = state["step"]
        base_steps = state.get("base_steps", 0)  # a fine-tune resumed keeps its base's steps
        log(f"unet: resumed at step {step}")
    elif args.init_from:
        # fine-tuning an exported model: its (EMA) weights start both the model and
        # the EMA; the optimiser and the schedule start afresh at step 0
        base = UNet2DConditionModel.from_pretrained(os.path.join(args.init_from, "unet")).float()
        unet.load_state_dict(base.state_dict())
        saved = safetensors.torch.load_file(os.path.join(args.init_from, "empty_text_embed.safetensors"))
        embed.data.copy_(saved["empty_text_embed"].float())
        ema = [p.detach().clone() for p in params]
        log(f"unet: starting from {args.init_from}")
    sched = DDIMScheduler(**{k: v for k, v in SCHEDULER_CONFIG.items() if not k.startswith("_")})
    alphas = sched.alphas_cumprod.float()
    gen = torch.Generator().manual_seed(2000 + step)
    start = time.time()
    while step < args.unet_steps:
        lr = args.unet_lr * min(1.0, (step + 1) / 200) * (0.5 * (1 + math.cos(math.pi * step / args.unet_steps)) * 0.9 + 0.1)
        for g in opt.param_groups:
            g["lr"] = lr
        idx = torch.randint(0, n, (args.unet_batch,), generator=gen)
        z = latents[idx].float()  # [B, 3, 4, h, w]
        z_img, z_target = z[:, 0], z[:, 1:].flatten(1, 2)  # target: incident then depth, 8 channels
        b = z.shape[0]
        t = torch.randint(0, 1000, (b,), generator=gen)
        # annealed multi-resolution noise, per latent
        strength = args.mr_strength * t.float() / 1000
        noise = torch.cat([pyramid_noise(z_target[:, :4].shape, gen, strength),
                           pyramid_noise(z_target[:, 4:].shape, gen, strength)], dim=1)
        a = alphas[t].view(b, 1, 1, 1)
        noisy = a.sqrt() * z_target + (1 - a).sqrt() * noise
        v_target = a.sqrt() * noise - (1 - a).sqrt() * z_target
        pred = unet(torch.cat([z_img, noisy], dim=1), t, embed.expand(b, -1, -1)).sample
        # the incident latents vary little around their mean (rms 0.054 against the depth
        # latents' 0.34 on diffcalib-synth), so an unweighted loss is met by the mean camera
        err = (pred - v_target).pow(2).mean(dim=(0, 2, 3))
        loss = (args.incident_weight * err[:4].sum() + err[4:].sum()) / (4 * args.incident_weight + 4)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        with torch.no_grad():
            decay = min(args.ema, (1 + step) / (10 + step))
            for e, p in zip(ema, params):
                e.mul_(decay).add_(p.detach(), alpha=1 - decay)
        step += 1
        if step % 25 == 0:
            log(f"unet step {step}/{args.unet_steps} loss {loss.item():.4f} lr {lr:.2e} ({(time.time() - start) / 25:.2f} s/step)")
            start = time.time()
        if step % 100 == 0 or step == args.unet_steps:
            save_checkpoint(ckpt, {"model": unet.state_dict(), "embed": embed.detach(), "opt": opt.state_dict(),
                                   "ema": ema, "step": step, "base_steps": base_steps})
            if args.keep_every and step % args.keep_every == 0:
                shutil.copyfile(ckpt, os.path.join(args.work, f"unet-step{step}.ckpt"))


def check_base_model(args):
    """Exits with one line when the --init-from model was made for other latents than
    this run's: another resize, processing size or U-Net input order."""
    path = os.path.join(args.init_from, "diffcalib.json")
    try:
        with open(path) as f:
            conf = json.load(f)
    except (OSError, ValueError) as e:
        sys.exit(f"--init-from: cannot read {path}: {e}")
    resize = conf.get("resize", "squash")  # the engine's default
    if resize != args.fit:
        sys.exit(f"--init-from {args.init_from} was trained with --fit {resize}, not {args.fit}: pass --fit {resize}")
    if conf.get("processing_res") != PROCESSING_RES:
        sys.exit(f"--init-from {args.init_from} has processing_res {conf.get('processing_res')}, "
                 f"this recipe {PROCESSING_RES}")
    if conf.get("unet_input_order") != ["rgb", "incident", "depth"]:
        sys.exit(f"--init-from {args.init_from} has unet_input_order {conf.get('unet_input_order')}, "
                 "this recipe rgb, incident, depth")


def base_trained_steps(args):
    """The U-Net steps of the --init-from model (0 without one): export adds them to its own."""
    if not args.init_from:
        return 0
    with open(os.path.join(args.init_from, "diffcalib.json")) as f:
        return int(json.load(f).get("trained_steps", 0))


def export(args):
    out = args.out
    unet = UNet2DConditionModel(**UNET_CONFIG)
    state = torch.load(os.path.join(args.work, "unet.ckpt"))
    params = list(unet.parameters())
    unet.load_state_dict(state["model"])
    # EMA weights: ema[i] follows parameters() order, the embedding last
    with torch.no_grad():
        for p, e in zip(params, state["ema"][:len(params)]):
            p.copy_(e)
    embed = state["ema"][len(params)].detach()
    vae = load_vae(args)
    tmp = out + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    vae.half().save_pretrained(os.path.join(tmp, "vae"), safe_serialization=True)
    unet.half().save_pretrained(os.path.join(tmp, "unet"), safe_serialization=True)
    os.makedirs(os.path.join(tmp, "scheduler"))
    with open(os.path.join(tmp, "scheduler", "scheduler_config.json"), "w") as f:
        json.dump(SCHEDULER_CONFIG, f, indent=2)
    safetensors.torch.save_file({"empty_text_embed": embed.half().contiguous()}, os.path.join(tmp, "empty_text_embed.safetensors"))
    with open(os.path.join(tmp, "diffcalib.json"), "w") as f:
        json.dump({"unet_input_order": ["rgb", "incident", "depth"], "depth_latent_init": "noise",
                   "unet_output_order": ["incident", "depth"], "processing_res": PROCESSING_RES,
                   "resize": args.fit, "trained_steps": state.get("base_steps", 0) + state["step"]}, f, indent=2)
    if os.path.exists(out):
        shutil.rmtree(out)
    os.replace(tmp, out)
    log(f"exported {out}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("stage", choices=["vae", "vaecheck", "decoder", "encode", "unet", "export", "all"])
    p.add_argument("--data", required=True, help="diffcalib-synth training folder")
    p.add_argument("--work", required=True, help="checkpoints and cached latents")
    p.add_argument("--out", default="models/diffcalib-default")
    p.add_argument("--threads", type=int, default=os.cpu_count())
    p.add_argument("--check-samples", type=int, default=100)
    p.add_argument("--vae-steps", type=int, default=1500)
    p.add_argument("--vae-batch", type=int, default=8)
    p.add_argument("--vae-crop", type=int, default=PROCESSING_RES,
                   help="training crop; smaller crops train faster but decode whole maps worse (group norm statistics)")
    p.add_argument("--vae-lr", type=float, default=3e-4)
    p.add_argument("--decoder-steps", type=int, default=1500)
    p.add_argument("--decoder-lr", type=float, default=5e-5)
    p.add_argument("--variants", type=int, default=16000,
                   help="latents cached: every sample once as rendered, the rest augmented")
    p.add_argument("--unet-steps", type=int, default=4000)
    p.add_argument("--unet-batch", type=int, default=32)
    p.add_argument("--unet-lr", type=float, default=3e-4)
    p.add_argument("--mr-strength", type=float, default=0.9)
    p.add_argument("--incident-weight", type=float, default=20.0,
                   help="weight of the incident latent's 4 channels in the U-Net loss against depth's 4")
    p.add_argument("--ema", type=float, default=0.999)
    p.add_argument("--keep-every", type=int, default=0,
                   help="also keep the U-Net checkpoint of every N-th step as unet-stepN.ckpt (N a multiple of 100)")
    p.add_argument("--fit", choices=["squash", "letterbox"], default="letterbox",
                   help="how images meet the square processing size: squash as the reference does, "
                        "or letterbox (aspect kept, padded), which diffcalib.json's \"resize\" tells the engine")
    p.add_argument("--init-from", metavar="MODEL_DIR",
                   help="fine-tune an exported model folder (models/diffcalib-default, say): its VAE "
                        "where --work has none, and its U-Net and embedding where --work has no unet.ckpt")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.init_from:
        check_base_model(args)
    os.makedirs(args.work, exist_ok=True)
    if args.stage in ("vae", "all"):
        train_vae(args)
    if args.stage == "vaecheck":
        check_vae(args)
    if args.stage == "decoder":
        tune_decoder(args)
    if args.stage in ("encode", "all"):
        encode_latents(args)
    if args.stage in ("unet", "all"):
        train_unet(args)
    if args.stage in ("export", "all"):
        export(args)


if __name__ == "__main__":
    sys.exit(main())
