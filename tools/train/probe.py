#!/usr/bin/env python3
"""How much of the camera can a plain regressor read from what the U-Net sees?

A diagnostic for the default model's accuracy, not part of the recipe. It fits
a small CNN (3 conv stages, coordinate channels, a linear head) that maps the
cached image latents of `train.py encode` (or the letterboxed images themselves,
with --pixels) straight to (log fx, log fy, cx, cy) on the processing canvas,
holds out the unaugmented variants 8000-11999, and prints e_f (4-DoF: the worse
of fx and fy), e_f of the geometric-mean focal (1-DoF) and e_b over the
held-out and the first 2000 training variants, beside the mean-focal baseline.

    python tools/train/probe.py --data data/train --work WORK [--pixels] [--steps 3000]
    python tools/train/probe.py --data DATA --pixels --res 256 [--pool 2] --held 6500:8000

Without --work (pixels only) it reads the rendered samples once each, with no
augmentation, onto a --res canvas; --pool P then averages P x P blocks of that
canvas, so one set of renders can be probed at several resolutions.

If this probe cannot get far below the baseline, neither can a U-Net trained on
the same inputs: the limit is then the data or the resolution, not the recipe.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import train as T  # noqa: E402


def canvas_intrinsics(data, n, fit):
    """K on the canvas of each of the n cached variants, drawn as encode_latents draws them."""
    ks = []
    for k in range(n):
        cam = data.cameras[k % len(data)]
        w, h = cam["width"], cam["height"]
        image, depth = np.zeros((h, w, 3), np.float32), np.ones((h, w), np.float32)
        *_, K = T.augment(image, depth, cam, np.random.default_rng([7, k]), 0.0 if k < len(data) else 1.0, fit=fit)
        ks.append(K)
    return torch.tensor(ks, dtype=torch.float32)


def block(ci, co, stride):
    return nn.Sequential(nn.Conv2d(ci, co, 3, stride, 1), nn.GroupNorm(8, co), nn.SiLU(),
                         nn.Conv2d(co, co, 3, 1, 1), nn.GroupNorm(8, co), nn.SiLU())


class Probe(nn.Module):
    def __init__(self, channels, size):
        super().__init__()
        stem = []
        while size > 16:  # pixels: strided stages down to the latent's 16x16
            stem += [nn.Conv2d(channels + 2 if not stem else 48, 48, 3, 2, 1), nn.SiLU()]
            size //= 2
        self.stem = nn.Sequential(*stem)
        self.features = nn.Sequential(block(48 if stem else channels + 2, 64, 1), block(64, 128, 2), block(128, 192, 2))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(192 * 16, 256), nn.SiLU(), nn.Linear(256, 4))
        self.coords = not stem

    def forward(self, x):
        b, _, h, w = x.shape
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        x = torch.cat([x, xx.expand(b, 1, h, w), yy.expand(b, 1, h, w)], 1)
        return self.head(self.features(self.stem(x)))


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, help="the diffcalib-synth training folder the latents came from")
    p.add_argument("--work", help="train.py --work holding latents.pt and latents.json (required without --pixels)")
    p.add_argument("--pixels", action="store_true", help="regress from the letterboxed images, not their latents")
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--res", type=int, default=T.PROCESSING_RES, help="--pixels: the canvas the images are resampled to")
    p.add_argument("--pool", type=int, default=1, help="--pixels: average P x P blocks of the canvas")
    p.add_argument("--fit", default="letterbox", help="without --work: squash or letterbox")
    p.add_argument("--held", default="8000:12000", help="held-out variants A:B")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=os.cpu_count())
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    if a.work is None and not a.pixels:
        sys.exit("probe.py: --work is required without --pixels")
    fit = json.load(open(os.path.join(a.work, "latents.json")))["fit"] if a.work else a.fit
    data = T.Dataset(a.data)
    latents = torch.load(os.path.join(a.work, "latents.pt")) if a.work else None
    n = latents.shape[0] if a.work else len(data)
    res = a.res if a.pixels else T.PROCESSING_RES
    if a.pixels:
        # K comes with each image from the same augment call
        start = time.time()
        x = torch.empty(n, 3, res // a.pool, res // a.pool, dtype=torch.float16)
        ks = []
        for k in range(n):
            image, depth, cam = data.load(k % len(data))
            img, _, _, Kk = T.augment(image, depth, cam, np.random.default_rng([7, k]), 0.0 if k < len(data) else 1.0,
                                      res=res, fit=fit)
            x[k] = F.avg_pool2d(img[None], a.pool)[0].half() if a.pool > 1 else img.half()
            ks.append(Kk)
        # K on the pooled canvas: pixel edges scale by 1 / pool
        K, res = torch.tensor(ks, dtype=torch.float32) / a.pool, res // a.pool
        print(f"{n} images on a {res} x {res} canvas ({time.time() - start:.0f} s)", flush=True)
    else:
        K = canvas_intrinsics(data, n, fit)
        x = latents[:, 0]
    y = torch.stack([torch.log(K[:, 0] / res), torch.log(K[:, 1] / res), K[:, 2] / res - 0.5, K[:, 3] / res - 0.5], 1)
    h0, h1 = (int(v) for v in a.held.split(":"))
    held = torch.arange(h0, min(h1, len(data)))
    train = torch.tensor([i for i in range(n) if not h0 <= i < h1])
    mean, std = y[train].mean(0), y[train].std(0)

    def errors(idx, pred):
        fx, fy = torch.exp(pred[:, 0]) * res, torch.exp(pred[:, 1]) * res
        ef = torch.maximum((fx - K[idx, 0]).abs() / K[idx, 0], (fy - K[idx, 1]).abs() / K[idx, 1])
        f1, ft = (fx * fy).sqrt(), (K[idx, 0] * K[idx, 1]).sqrt()
        cx, cy = (pred[:, 2] + 0.5) * res, (pred[:, 3] + 0.5) * res
        eb = torch.maximum(2 * (cx - K[idx, 2]).abs() / res, 2 * (cy - K[idx, 3]).abs() / res)
        return f"e_f {ef.mean():.3f} (median {ef.median():.3f}), 1-DoF {((f1 - ft).abs() / ft).mean():.3f}, e_b {eb.mean():.3f}"

    print("mean-focal baseline, held out:", errors(held, mean.expand(len(held), 4)), flush=True)
    net = Probe(x.shape[1], x.shape[-1])
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)

    def predict(idx):
        net.eval()
        with torch.no_grad():
            out = torch.cat([net(x[idx[i:i + 256]].float()) for i in range(0, len(idx), 256)]) * std + mean
        net.train()
        return out

    start = time.time()
    for step in range(a.steps):
        for g in opt.param_groups:
            g["lr"] = 1e-3 * 0.5 * (1 + math.cos(math.pi * step / a.steps))
        idx = train[torch.randint(0, len(train), (a.batch,))]
        loss = F.smooth_l1_loss(net(x[idx].float()), (y[idx] - mean) / std, beta=0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if (step + 1) % 500 == 0 or step + 1 == a.steps:
            print(f"step {step + 1}: held out {errors(held, predict(held))}; train {errors(train[:2000], predict(train[:2000]))}"
                  f" ({time.time() - start:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
