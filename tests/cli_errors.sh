#!/usr/bin/env bash
# Bad command-line input ends with a non-zero exit and one line on stderr.
set -u
bin="$1"
status=0
expect_error() {
  local want="$1"; shift
  local err rc
  err=$("$bin" "$@" 2>&1 >/dev/null); rc=$?
  if [ $rc -eq 0 ]; then echo "FAIL: '$*' exited 0"; status=1; return; fi
  if [ "$(printf '%s\n' "$err" | wc -l)" -ne 1 ]; then echo "FAIL: '$*' printed more than one line: $err"; status=1; return; fi
  case "$err" in *"$want"*) echo "ok: $* -> $err" ;; *) echo "FAIL: '$*' said '$err', expected '$want'"; status=1 ;; esac
}
expect_error "no Vulkan device matches 'no-such-gpu'" info --device no-such-gpu
expect_error "--kernels must be gpu, cpu or coopmat, not 'npu'" info "$(dirname "$0")/data/sd21-config" --kernels npu
DIFFCALIB_KERNELS=tpu expect_error "kernel variants must be 'cpu', 'gpu' or 'coopmat', not 'tpu'" info
# the system's lavapipe has no matrix units (Debian sid's does: docs/cooperative-matrix.md)
DIFFCALIB_KERNELS=coopmat expect_error "has no matrix units the cooperative-matrix kernels can use" info
expect_error "--check checks the device, not a model folder" info "$(dirname "$0")/data/sd21-config" --check
expect_error "--op must be gemm, geglu, matmul, conv, attention or groupnorm" bench --op nope --shape 1,2,3
expect_error "matmul --shape is B,M,N,K" bench --op matmul --shape 1,2,3
expect_error "not a comma-separated list" bench --op gemm --shape 1,x,3
expect_error "gemm --shape is M,N,K" bench --op gemm --shape 1,2
expect_error "--precision must be fp16 or fp32" bench --op gemm --precision fp64
expect_error "geglu --shape is M,N,K" bench --op geglu --shape 4,4
expect_error "its tensors need 19073493 MiB, more than the device's" bench --op geglu --shape 1000000,1000000,1000000
# 1.6 GB of weights: more than lavapipe's 128 MiB binding (a GPU with 4 GiB bindings would run it)
expect_error "operand (400000000 elements) exceeds the device's binding limit" bench --op gemm --shape 4,20000,20000
# flags parsed into their real range, or refused in one line (a negative seed used
# to wrap to 2^64 - 1, NaN and 1e30 to turn the size guard off)
src=$(dirname "$0")/..
img="$src/examples/street.png"
expect_error "--seed: 'abc' is not a whole number" calibrate "$img" --seed abc
expect_error "--seed: '-1' is not a whole number" calibrate "$img" --seed -1
expect_error "--seed: '18446744073709551616' is past 2^64 - 1" calibrate "$img" --seed 18446744073709551616
expect_error "--batch: '-5' must be between 0 and 1000" calibrate "$img" --batch -5
expect_error "--max-pixels: '-1' must be between 1 and" calibrate "$img" --max-pixels -1
expect_error "--max-pixels: 'nan' must be between 1 and" calibrate "$img" --max-pixels nan
expect_error "--max-pixels: '1e30' must be between 1 and" calibrate "$img" --max-pixels 1e30
expect_error "--steps: '0' must be between 1 and 1000" calibrate "$img" --steps 0
expect_error "--ensemble: '99999999999' must be between 1 and 1000" calibrate "$img" --ensemble 99999999999
expect_error "--max-device-memory: 'inf' must be between 0 and" calibrate "$img" --max-device-memory inf
expect_error "--limit: '-3' must be between 0 and" eval "$src/examples" --limit -3
# model import and model check (tests/test_import.cpp has the release-shaped cases)
expect_error "/nonexistent-sd21: the SD-2.1 base folder is not found" model import --base /nonexistent-sd21 \
  --unet "$src/tests/golden" --text-embed "$src/tests/golden/empty_text_embed.pt" --variant best --out /tmp/never-made
expect_error "--variant must be best or pcd, not 'both'" model import --base "$src/tests/golden" \
  --unet "$src/tests/golden" --text-embed "$src/tests/golden/empty_text_embed.pt" --variant both --out /tmp/never-made
expect_error "--precision must be fp16 or fp32, not 'int8'" model import --base "$src/tests/golden" \
  --unet "$src/tests/golden" --text-embed "$src/tests/golden/empty_text_embed.pt" --variant best --out /tmp/x --precision int8
expect_error "/nonexistent-model: model folder not found" model check /nonexistent-model
expect_error "--f-threshold: 'nan' must be between" eval "$src/examples" --f-threshold nan
expect_error "--reps: '0' must be between 1 and" bench --op gemm --reps 0
expect_error "--batch: '0' must be between 1 and 1000" info "$src/tests/data/sd21-config" --batch 0
expect_error "give the images to calibrate" calibrate
exit $status
