#!/usr/bin/env bash
# SIGTERM (or Ctrl-C) during `calibrate`: the run stops after its current U-Net
# call, exits non-zero with one error line, and leaves no result behind.
set -u
bin="$1"; golden="$2"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
# 500 steps of 10 members: far longer than the wait below
"$bin" calibrate "$golden/pipeline_image.ppm" --model "$golden" --processing-res 64x48 --ensemble 10 --steps 500 \
  --out "$tmp/out" 2>"$tmp/err" >/dev/null &
pid=$!
for _ in $(seq 1 300); do grep -q "members x" "$tmp/err" && break; sleep 0.1; done
grep -q "members x" "$tmp/err" || { echo "FAIL: no header line: $(cat "$tmp/err")"; kill -9 $pid; exit 1; }
sleep 1
kill -TERM $pid
wait $pid; rc=$?
status=0
[ $rc -ne 0 ] || { echo "FAIL: exit status 0 after SIGTERM"; status=1; }
[ $rc -ne 143 ] || { echo "FAIL: killed by the signal, not stopped by it"; status=1; }
last=$(tail -n 1 "$tmp/err")
case "$last" in *"error: cancelled"*) echo "ok: $last" ;; *) echo "FAIL: last line '$last'"; status=1 ;; esac
[ "$(wc -l < "$tmp/err")" -eq 2 ] || { echo "FAIL: stderr is not the header and one error line:"; cat "$tmp/err"; status=1; }
if [ -e "$tmp/out" ] && [ -n "$(ls -A "$tmp/out")" ]; then echo "FAIL: left behind: $(ls -A "$tmp/out")"; status=1; fi
exit $status
