#!/usr/bin/env bash
# The installed package as an embedding tool meets it: `cmake --install` into a
# temporary prefix, then a separate project (examples/embed) finds it with
# find_package(diffcalib), builds, and calibrates with the installed model; its
# intrinsics equal the installed command line's, which finds that model by itself.
set -eu
build="$1"; src="$2"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
fail() { echo "FAIL: $*"; exit 1; }
cmake --install "$build" --prefix "$tmp/prefix" > "$tmp/install.log" || fail "install: $(tail -n 3 "$tmp/install.log")"
model="$tmp/prefix/share/diffcalib/models/diffcalib-default"
[ -f "$model/unet/config.json" ] || fail "the model was not installed"
[ -f "$tmp/prefix/include/diffcalib/calib/calibrator.h" ] || fail "calib/calibrator.h was not installed"
cmake -S "$src/examples/embed" -B "$tmp/embed" -DCMAKE_PREFIX_PATH="$tmp/prefix" > "$tmp/configure.log" 2>&1 ||
  fail "configure: $(tail -n 5 "$tmp/configure.log")"
cmake --build "$tmp/embed" -j2 > "$tmp/build.log" 2>&1 || fail "build: $(grep -m 3 -i error "$tmp/build.log")"
# the engine needs no HDF5 (only `diffcalib eval` reads HDF5 datasets)
! grep -rqi hdf5 "$tmp/prefix/lib/cmake/diffcalib" || fail "the CMake package asks for HDF5"
! readelf -d "$tmp/embed/calibrate-images" | grep -qi hdf5 || fail "the embedding program links HDF5"
image="$src/examples/street.png"
got=$("$tmp/embed/calibrate-images" --model "$model" "$image") || fail "calibrate-images exited non-zero"
echo "embedded: $got"
case "$got" in *", 4 U-Net calls"*) ;; *) fail "expected 4 progress reports of U-Net calls" ;; esac
cli=$("$tmp/prefix/bin/diffcalib" calibrate "$image" --ensemble 2 --steps 4 --out "$tmp/out" 2>/dev/null) ||
  fail "the installed diffcalib did not find its model"
echo "command line: $cli"
camera() { sed -n 's/^.*: \(fx .* cy [-0-9.]*\) (.*$/\1/p'; }
want=$(printf '%s\n' "$cli" | camera); have=$(printf '%s\n' "$got" | camera)
[ -n "$want" ] || fail "no intrinsics in the command line's output"
[ "$have" = "$want" ] || fail "the embedded result '$have' differs from the command line's '$want'"
echo "ok: $have"
