#!/usr/bin/env python3
"""The performance table (README, docs/performance.md) from one run of run_all.sh:
    python3 tools/bench/table.py OUT
prints a line naming the run (date, CPU, driver, commit), the Markdown table of the
U-Net steps (OUT/run.json, OUT/step*.json), where the 768 x 768 fp32 step's GPU time
went (its --profile), and the kernels at SD-2.1's shapes beside OpenBLAS sgemm
(OUT/kernels768.json). Standard library only."""
import json
import os
import sys


def load(path):
    with open(path) as f:
        return json.load(f)


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: table.py OUT (the folder run_all.sh wrote)")
    out = sys.argv[1]
    run = load(os.path.join(out, "run.json"))
    print(f"{run['date'][:10]}, {run['cpu']}, {run['cores']} cores, {run['driver']}, commit {run['commit']}")
    print()
    print("| size, precision | engine ms / step | PyTorch 1.13 ms / step | ratio (PyTorch / engine) | peak device memory |")
    print("|---|---|---|---|---|")
    for name, size, precision in [("step256_fp32", "256 x 256", "fp32"), ("step256_fp16", "256 x 256", "fp16"),
                                  ("step768_fp32", "768 x 768", "fp32"), ("step768_fp16", "768 x 768", "fp16")]:
        path = os.path.join(out, name + ".json")
        if not os.path.exists(path) or os.path.getsize(path) == 0:
            continue
        j = load(path)
        engine = j.get("engine", j)
        torch_ms = j.get("torch_step_ms")
        torch = "-"
        ratio = "-"
        if torch_ms:
            threads = j.get("torch_threads", 0)
            torch = f"{torch_ms:,.0f} ({j.get('torch_device', 'cpu')}, {threads} thread{'' if threads == 1 else 's'})"
            ratio = f"{j['ratio_torch_over_engine']:.2f}"
        elif precision == "fp16":
            torch = "- (PyTorch's CPU convolutions have no fp16)"
        else:
            torch = "not measured"
        step = engine["unet_step_ms"]
        print(f"| {size}, {precision} | {step:,.0f} ({engine['unet_gflops_per_s']:.1f} GFLOP/s) | {torch} | {ratio} | "
              f"{engine['peak_device_bytes'] / 1e9:.1f} GB |")

    profile = os.path.join(out, "step768_fp32.json")
    if os.path.exists(profile) and os.path.getsize(profile) and "unet_profile" in load(profile):
        p = load(profile)["unet_profile"]
        print()
        print(f"Where the 768 x 768 fp32 step's {p['gpu_ms'] / 1000:.1f} s of GPU time went:")
        print()
        print("| op | share | ms |")
        print("|---|---|---|")
        rest = 0.0
        for op in p["ops"]:
            if op["share"] >= 0.02:
                print(f"| {op['op']} | {100 * op['share']:.0f} % | {op['ms']:,.0f} |")
            else:
                rest += op["share"]
        print(f"| the rest | {100 * rest:.0f} % | |")
    kernels = os.path.join(out, "kernels768.json")
    if os.path.exists(kernels) and os.path.getsize(kernels):
        print()
        print("| kernel | shape | ms | GFLOP/s | OpenBLAS sgemm GFLOP/s |")
        print("|---|---|---|---|---|")
        with open(kernels) as f:
            for line in f:
                if not line.strip():
                    continue
                k = json.loads(line)
                rate = f"{k['gflops_per_s']:.1f}" if k.get("gflops_per_s") else f"{k.get('gb_per_s', 0):.1f} GB/s"
                sgemm = f"{k['sgemm_gflops_per_s']:.0f}" if k.get("sgemm_gflops_per_s") else "-"
                shape = "x".join(str(v) for v in k["shape"])
                print(f"| {k['op']} ({k['precision']}) | {shape} | {k['ms']:,.1f} | {rate} | {sgemm} |")


if __name__ == "__main__":
    main()
