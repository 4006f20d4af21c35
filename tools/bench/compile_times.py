#!/usr/bin/env python3
"""How long lavapipe takes to compile each kernel a run needs, one at a time.

A cold run compiles every kernel at its first dispatch. To see which ones cost
the most, record the kernels a run uses, then compile them again one after the
other in a single diffcalib-prewarm process over an empty Mesa shader cache:

    DIFFCALIB_PREWARM=1 DIFFCALIB_PREWARM_LOG=/tmp/kernels.txt \\
        build/diffcalib calibrate examples/street.png --out /tmp/out --quiet
    python3 tools/bench/compile_times.py /tmp/kernels.txt

The log holds one line per kernel use, in the compile process's own format
(shader, output variant, specialization constants, binding formats; see
engine/vk/prewarm.cpp). Repeated lines are compiled once. Prints each kernel's
wall-clock seconds, longest first, and the total. Nothing else should run
meanwhile: the figures are only as steady as the machine.
"""
import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", help="file written through DIFFCALIB_PREWARM_LOG")
    ap.add_argument("--program", default=os.path.join(os.path.dirname(__file__), "..", "..", "build",
                                                      "diffcalib-prewarm"),
                    help="the diffcalib-prewarm of the same build (default: build/diffcalib-prewarm)")
    ap.add_argument("--device", default="", help="Vulkan device index or name substring (default: the engine's)")
    args = ap.parse_args()

    try:
        with open(args.log) as f:
            kernels = list(dict.fromkeys(line for line in f if line.strip()))
    except OSError as e:
        sys.exit(f"compile_times: cannot read {args.log}: {e.strerror}")
    if not kernels:
        sys.exit(f"compile_times: {args.log} holds no kernels (was DIFFCALIB_PREWARM=1 set for the run?)")
    if not os.access(args.program, os.X_OK):
        sys.exit(f"compile_times: no program at {args.program} (--program names one)")
    cache = tempfile.mkdtemp(prefix="compile_times_")
    try:
        env = dict(os.environ, MESA_SHADER_CACHE_DIR=cache)
        proc = subprocess.Popen([args.program, args.device, "0"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, env=env, text=True)
        hello = proc.stdout.readline().strip()
        if not hello.startswith("ready "):
            sys.exit(f"compile_times: {args.program} did not start: {hello or 'no answer'}")
        times = []
        for line in kernels:
            start = time.monotonic()
            proc.stdin.write(line)
            proc.stdin.flush()
            reply = proc.stdout.readline().strip()
            seconds = time.monotonic() - start
            if not reply.startswith("ok "):
                sys.exit(f"compile_times: {line.strip()}: {reply or 'the program ended'}")
            for _ in range(int(reply.split()[1])):  # validation messages
                proc.stdout.readline()
            times.append((seconds, line.strip()))
        proc.stdin.close()
        proc.wait()
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    for seconds, line in sorted(times, reverse=True):
        print(f"{seconds:7.2f} s  {line}")
    print(f"{sum(t for t, _ in times):7.2f} s  in all, {len(times)} kernels")


if __name__ == "__main__":
    main()
