#!/usr/bin/env python3
"""One DiffCalib U-Net step, this engine against PyTorch/diffusers, same folder,
size, batch and precision, in one run on one machine.

    python tools/bench/make_sd21_folder.py /tmp/sd21 --weights random   # once
    .venv/bin/python tools/bench/unet_step.py /tmp/sd21 --res 256 --batch 1 --precision fp32

or, from the configs alone (no checkpoint; random weights on both sides):

    python3 tools/bench/make_sd21_folder.py /tmp/sd21cfg
    .venv/bin/python tools/bench/unet_step.py /tmp/sd21cfg --random --res 256

Prints the engine's `diffcalib bench --model --unet-only` JSON, PyTorch's median step time,
and the ratio (PyTorch ms / engine ms: above 1 means the engine is faster).
PyTorch runs with torch.get_num_threads() threads (all cores by default).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time


def context_tokens(folder, random):
    """Tokens of the empty-text embedding the engine uses: the folder's, else 2 (random weights, the official shape)."""
    import torch
    for name in ("empty_text_embed.pt", "empty_text_embed.safetensors", "empty_text_embed.npy"):
        path = os.path.join(folder, name)
        if os.path.exists(path):
            if name.endswith(".pt"):
                return torch.load(path).shape[-2]
            if name.endswith(".npy"):
                import numpy as np
                return np.load(path).shape[-2]
            import safetensors.torch
            return next(iter(safetensors.torch.load_file(path).values())).shape[-2]
    if not random:
        sys.exit(f"{folder}: no empty_text_embed file")
    return 2


def torch_step_ms(folder, res, batch, precision, reps, device, random):
    import safetensors.torch  # noqa: F401  (diffusers 0.25 expects it imported)
    import torch
    from diffusers import UNet2DConditionModel
    dtype = torch.float16 if precision == "fp16" else torch.float32
    if random:  # the configs only: diffusers' own random initialisation
        unet = UNet2DConditionModel.from_config(UNet2DConditionModel.load_config(os.path.join(folder, "unet")))
        unet = unet.to(dtype=dtype, device=device).eval()
    else:
        unet = UNet2DConditionModel.from_pretrained(os.path.join(folder, "unet"), torch_dtype=dtype).to(device).eval()
    h = w = res // 8
    x = torch.randn(batch, unet.config.in_channels, h, w, dtype=dtype, device=device)
    ctx = torch.randn(batch, context_tokens(folder, random), unet.config.cross_attention_dim, dtype=dtype,
                      device=device)
    t = torch.tensor(501, device=device)
    times = []
    with torch.no_grad():
        for i in range(reps + 1):
            if device == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            unet(x, t, encoder_hidden_states=ctx)
            if device == "cuda":
                torch.cuda.synchronize()
            if i:  # the first call warms up
                times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), torch.get_num_threads()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder")
    ap.add_argument("--res", type=int, default=256)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--precision", choices=["fp32", "fp16"], default="fp32")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--engine", default=os.path.join(os.path.dirname(__file__), "..", "..", "build", "diffcalib"))
    ap.add_argument("--torch-device", default="cpu")
    ap.add_argument("--max-device-memory", default="0")
    ap.add_argument("--random", action="store_true",
                    help="a folder of configs only: random weights on both sides (engine: --random-weights)")
    a = ap.parse_args()
    cmd = [a.engine, "bench", "--model", a.folder, "--processing-res", str(a.res), "--ensemble", str(a.batch),
           "--steps", str(a.reps), "--precision", a.precision, "--max-device-memory", a.max_device_memory, "--unet-only",
           "--json"] + (["--random-weights"] if a.random else [])
    engine = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout)
    torch_ms, threads = torch_step_ms(a.folder, a.res, a.batch, a.precision, a.reps, a.torch_device, a.random)
    out = {"engine": engine, "torch_step_ms": torch_ms, "torch_threads": threads, "torch_device": a.torch_device,
           "engine_step_ms": engine["unet_step_ms"], "ratio_torch_over_engine": torch_ms / engine["unet_step_ms"]}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    sys.exit(main())
