#!/bin/bash
# Every measurement of the performance table (README, docs/performance.md), in one run:
#   tools/bench/run_all.sh [OUT]   (default /tmp/perf-<UTC date and time>; needs build/,
#                                   .venv and /tmp/sd21, see tools/bench/make_sd21_folder.py;
#                                   a folder of configs alone, without weights, runs both
#                                   sides on random weights)
# Each result is a JSON or text file in OUT; OUT/run.json says when, on what machine
# and driver, and at which commit. Stop anything else that uses the CPU first: the
# figures swing with load.
set -eu
cd "$(dirname "$0")/../.."
out=${1:-/tmp/perf-$(date -u +%Y%m%d-%H%M)}
model=${SD21:-/tmp/sd21}
mkdir -p "$out"
cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -n 1)
family=$(lscpu | sed -n 's/^CPU family: *//p' | head -n 1)
driver=$(build/diffcalib info 2>/dev/null | grep -m1 -o 'Mesa [0-9.]* (LLVM [0-9.]*)' || true)
commit=$(git rev-parse --short HEAD)$(git diff --quiet HEAD -- . ':!docs' ':!README.md' || echo "+changes")
printf '{"date": "%s", "cpu": "%s (family %s)", "cores": %s, "driver": "%s", "commit": "%s", "model": "%s"}\n' \
  "$(date -u +%Y-%m-%dT%H:%MZ)" "$cpu" "$family" "$(nproc)" "$driver" "$commit" "$model" > "$out/run.json"
# no U-Net checkpoint in the folder: random weights on both sides
py_random=() random=()
shopt -s nullglob
weights=("$model"/unet/*.safetensors "$model"/unet/*.bin)
shopt -u nullglob
if [ ${#weights[@]} -eq 0 ]; then py_random=(--random) random=(--random-weights); fi
.venv/bin/python tools/bench/unet_step.py "$model" "${py_random[@]}" --res 256 --batch 1 --precision fp32 --reps 3 > "$out/step256_fp32.json"
build/diffcalib bench --model "$model" "${random[@]}" --processing-res 256 --unet-only --steps 3 --precision fp16 --json > "$out/step256_fp16.json"
build/diffcalib bench --model "$model" "${random[@]}" --processing-res 768 --unet-only --steps 2 --precision fp32 --profile --json > "$out/step768_fp32.json"
build/diffcalib bench --model "$model" "${random[@]}" --processing-res 768 --unet-only --steps 1 --precision fp16 --json > "$out/step768_fp16.json"
for p in fp32 fp16; do
  build/diffcalib info "$model" --processing-res 768 --batch 10 --precision $p --max-device-memory 4 > "$out/plan768_$p.txt"
done
build/diffcalib bench --reps 2 --json > "$out/kernels768.json"
echo "results in $out"
