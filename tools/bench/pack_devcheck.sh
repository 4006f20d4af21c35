#!/bin/bash
# Packs what a GPU check needs into devcheck/ (git-ignored, about 20 MB), for the
# device tool's `carry`: build/diffcalib-devcheck (info + bench, linked against
# Vulkan and the C++ runtime only), this machine's libvulkan and libstdc++ as a
# fallback, and diffusers / huggingface_hub / safetensors from .venv for the
# PyTorch side, because the GPU machine reaches no package registry.
#   cmake --build build --target diffcalib-devcheck && tools/bench/pack_devcheck.sh
set -eu
cd "$(dirname "$0")/../.."
rm -rf devcheck
mkdir -p devcheck/lib devcheck/py
cp build/diffcalib-devcheck devcheck/
for lib in libvulkan.so.1 libstdc++.so.6; do
  cp -L "$(ldd build/diffcalib-devcheck | awk -v l=$lib '$1 == l {print $3}')" devcheck/lib/
done
site=$(.venv/bin/python -c 'import diffusers, os; print(os.path.dirname(os.path.dirname(diffusers.__file__)))')
for pkg in diffusers huggingface_hub safetensors; do cp -r "$site/$pkg" devcheck/py/; done
find devcheck/py -name __pycache__ -prune -exec rm -rf {} +
du -sh devcheck
