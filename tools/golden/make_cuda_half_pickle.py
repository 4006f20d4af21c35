#!/usr/bin/env python3
"""Writes tests/golden/cuda_half_embed.pt (+ .npy): a tensor in the format of the
official DiffCalib empty_text_embed.pt, an fp16 [1, 2, 1024] torch.save archive whose
storage was pickled on "cuda:0", with values of our own (the official file is not
ours to commit). No GPU is needed: torch.save is told the storage's location.

Run:  .venv/bin/python tools/golden/make_cuda_half_pickle.py [--out tests/golden]
"""
import argparse
import os

import numpy as np
import torch
import torch.serialization


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--out", default="tests/golden")
    args = p.parse_args()
    t = (torch.randn(1, 2, 1024, generator=torch.Generator().manual_seed(1024)) * 0.8).half()
    tag = torch.serialization.location_tag
    torch.serialization.location_tag = lambda storage: "cuda:0"
    try:
        torch.save(t, os.path.join(args.out, "cuda_half_embed.pt"))
    finally:
        torch.serialization.location_tag = tag
    np.save(os.path.join(args.out, "cuda_half_embed.npy"), t.float().numpy())


if __name__ == "__main__":
    main()
