#!/bin/bash
# Where a kernel's time goes inside lavapipe's JIT-compiled code. llvmpipe keeps no
# symbols for the machine code it generates, so `perf report` shows only raw
# addresses; this samples a running command, groups the samples by 256-byte region
# of code and disassembles the hottest region from the live process with gdb.
#
#   tools/bench/jit_hotspots.sh [--warm S] [--seconds S] [--lines N] -- COMMAND...
#
# COMMAND must run for longer than --warm + --seconds (for example a `diffcalib bench
# --op ... --reps 500`); it is stopped once the sample is taken. Needs perf and gdb
# (Debian: linux-perf, gdb) and the right to attach to the process (root, or
# kernel.perf_event_paranoid <= 1 and ptrace_scope 0).
#
# Reading the output: a hot region that ends in `ret` and holds eight 128-bit loads
# followed by vpunpck* shuffles is the texel-fetch helper (one call per vec4
# texelFetch, eight lanes); stores into storage buffers show as a per-lane loop with
# bounds checks; the kernel's own FMAs are spread over a long unrolled body.
set -euo pipefail

warm=8 seconds=3 lines=160
while [ $# -gt 0 ]; do
  case "$1" in
    --warm) warm=$2; shift 2 ;;
    --seconds) seconds=$2; shift 2 ;;
    --lines) lines=$2; shift 2 ;;
    --) shift; break ;;
    *) echo "jit_hotspots: unknown option $1 (usage: [--warm S] [--seconds S] [--lines N] -- COMMAND...)" >&2; exit 2 ;;
  esac
done
[ $# -gt 0 ] || { echo "jit_hotspots: no command given (usage: ... -- COMMAND...)" >&2; exit 2; }
for tool in perf gdb python3; do
  command -v "$tool" >/dev/null || { echo "jit_hotspots: $tool is not installed" >&2; exit 2; }
done

pid=""
work=$(mktemp -d)
trap '[ -z "$pid" ] || kill "$pid" 2>/dev/null || true; rm -rf "$work"' EXIT
"$@" >"$work/command.out" 2>&1 &
pid=$!
sleep "$warm"
kill -0 "$pid" 2>/dev/null || { echo "jit_hotspots: the command ended within --warm $warm s:" >&2; tail -3 "$work/command.out" >&2; exit 1; }

perf record -q -F 2000 -p "$pid" -o "$work/perf.data" -- sleep "$seconds" >/dev/null 2>&1
perf report -i "$work/perf.data" --sort dso,sym --stdio 2>/dev/null | grep '%' >"$work/report.txt" || true
[ -s "$work/report.txt" ] || { echo "jit_hotspots: perf recorded no samples (permissions?)" >&2; exit 1; }

# shares per shared object, then the JIT samples by 256-byte region of code
python3 - "$work/report.txt" "$work/hottest" <<'EOF'
import collections, sys
by_dso, regions, addrs = collections.Counter(), collections.Counter(), collections.Counter()
for line in open(sys.argv[1]):
    f = line.split()
    if len(f) < 4 or not f[0].endswith('%'):
        continue
    share = float(f[0][:-1])
    jit = f[1] == '[JIT]'
    by_dso['JIT-compiled kernels' if jit else f[1]] += share
    if jit and f[-1].startswith('0x'):
        addrs[int(f[-1], 16)] += share
        regions[int(f[-1], 16) // 256 * 256] += share
print('share of samples by code:')
for name, share in by_dso.most_common(6):
    print('  %6.2f %%  %s' % (share, name))
print('hottest 256-byte regions of JIT code:')
for addr, share in regions.most_common(8):
    print('  %6.2f %%  0x%x' % (share, addr))
if regions:
    top = regions.most_common(1)[0][0]
    print('hottest addresses in 0x%x:' % top)
    inside = collections.Counter({a: s for a, s in addrs.items() if a // 256 * 256 == top})
    for addr, share in inside.most_common(5):
        print('  %6.2f %%  0x%x' % (share, addr))
    open(sys.argv[2], 'w').write('0x%x' % (top - 64))
EOF

if [ -s "$work/hottest" ]; then
  start=$(cat "$work/hottest")
  echo "disassembly from $start, 64 bytes before the hottest region (the first lines may be"
  echo "misdecoded until x86 decoding falls into step; samples land just after slow instructions):"
  timeout 60 gdb -q -p "$pid" -batch -ex "x/${lines}i $start" 2>/dev/null | grep -E '^ *(=> )?0x' | sed 's/^ *//' || true
fi
