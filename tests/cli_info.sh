#!/usr/bin/env bash
# `diffcalib info DIR` reports the architecture and parameter counts of a model folder.
set -u
bin="$1"; src="$2"
status=0
expect_line() {  # expect_line "text" args...
  local want="$1"; shift
  local out
  out=$("$bin" "$@" 2>&1) || { echo "FAIL: '$*' exited non-zero: $out"; status=1; return; }
  case "$out" in *"$want"*) echo "ok: $* -> $want" ;; *) echo "FAIL: '$*' lacks '$want'"; echo "$out"; status=1 ;; esac
}
# the full SD-2.1 DiffCalib U-Net (12 in, 8 out): about 866 M parameters
expect_line "U-Net 865,945,288" info "$src/tests/data/sd21-config"
expect_line "VAE 83,653,863" info "$src/tests/data/sd21-config"
expect_line "20 heads x 64" info "$src/tests/data/sd21-config"
# the golden model: the count diffusers reported (tests/golden/manifest.json)
expect_line "U-Net 1,090,152" info "$src/tests/golden" --processing-res 64
expect_line "latent 8x8), ensemble batch 3" info "$src/tests/golden" --processing-res 64 --batch 3
# CPU devices' graphs hold the Winograd weights of the 32x32 level's 3x3 convolutions
# (F(4x4): 4x) and of the 16x16 level's (F(2x2): 16/9)
expect_line "U-Net step (whole batch)     weights  3303 MiB" info "$src/tests/data/sd21-config" --processing-res 256 --batch 1 --precision fp32
expect_line "U-Net step (whole batch)     weights  3679 MiB" info "$src/tests/data/sd21-config" --processing-res 256 --batch 1 --precision fp32 --kernels cpu
# with --device the plan is that device's: lavapipe's 2^27 elements a binding tile the
# shipped model's decode at 4096x4096 (16 x 4096 x 4096 at its top), which the
# 64 GiB budget alone would not
expect_line "latent tiles overlapping" info "$src/models/diffcalib-default" --processing-res 4096 --batch 1 --max-device-memory 64 --device 0
expect_line "decode whole" info "$src/models/diffcalib-default" --processing-res 4096 --batch 1 --max-device-memory 64
# where the Winograd weights do not fit a budget the plan takes the direct convolutions
# (SD-2.1 at 768x768 in fp32 on CPU kernels: 4,654 MiB of U-Net weights with them,
# 3,303 without)
expect_line "5 of 10 members per call" info "$src/tests/data/sd21-config" --processing-res 768 --precision fp32 --kernels cpu --max-device-memory 4
expect_line "direct convolutions (Winograd weights would not fit)" info "$src/tests/data/sd21-config" --processing-res 768 --precision fp32 --kernels cpu --max-device-memory 4
expect_line "no device's per-binding limit applied" info "$src/models/diffcalib-default" --processing-res 4096 --batch 1 --max-device-memory 64
expect_line "fp16, cpu kernels" info "$src/tests/data/sd21-config" --kernels cpu
# the folder's diffcalib.json as the pipeline reads it
expect_line "manifest: U-Net input rgb, depth, incident, output incident, depth; depth latent from the image latent; processing 768 px, squashed" info "$src/tests/data/sd21-config"
expect_line "processing 128 px" info "$src/models/diffcalib-default"
# the device report says how outputs are bound, and the switch that forces texel buffers
expect_line "outputs: storage buffers" info
DIFFCALIB_STORAGE_OUTPUTS=0 expect_line "outputs: storage texel buffers" info
# the kernel switches, read once with the device, reach the device report and the
# graphs a run builds (lavapipe's plan: Winograd's 3679 MiB of U-Net weights, 3303 without)
DIFFCALIB_KERNELS=gpu expect_line "kernels: GPU variants" info
DIFFCALIB_WINOGRAD=0 expect_line "no Winograd (DIFFCALIB_WINOGRAD=0)" info
DIFFCALIB_ATTENTION_ROWS=0 expect_line "attention through GEMMs (DIFFCALIB_ATTENTION_ROWS=0)" info
expect_line "U-Net step (whole batch)     weights  3679 MiB" info "$src/tests/data/sd21-config" --processing-res 256 --batch 1 --precision fp32 --device 0
DIFFCALIB_WINOGRAD=0 expect_line "U-Net step (whole batch)     weights  3303 MiB" info "$src/tests/data/sd21-config" --processing-res 256 --batch 1 --precision fp32 --device 0
# bad input: one line, non-zero
err=$("$bin" info "$src/tests/golden" --processing-res 60 2>&1 >/dev/null) && { echo "FAIL: 60 accepted"; status=1; }
case "$err" in *"multiple of the VAE's factor 8"*) echo "ok: --processing-res 60 refused" ;; *) echo "FAIL: $err"; status=1 ;; esac
err=$("$bin" info "$src/tests/golden" --device 0 --kernels cpu 2>&1 >/dev/null) && { echo "FAIL: --kernels with --device accepted"; status=1; }
case "$err" in *"the device decides the kernels"*) echo "ok: --kernels with --device refused" ;; *) echo "FAIL: $err"; status=1 ;; esac
err=$("$bin" info /nonexistent 2>&1 >/dev/null) && { echo "FAIL: missing dir accepted"; status=1; }
case "$err" in *"not a directory"*) echo "ok: missing folder refused" ;; *) echo "FAIL: $err"; status=1 ;; esac
exit $status
