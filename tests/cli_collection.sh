#!/usr/bin/env bash
# A photo collection as bulk users run it (docs/collections.md): 40 generated images
# in nested folders with repeated file names, calibrated once whole, once as 3 shards
# run side by side, and once killed with SIGKILL part-way, twice, and resumed. All
# three give the same bytes in every image's folder and the same summary table. Also: lists,
# --resume redoing what is incomplete or made otherwise, and inputs refused before
# any work.
set -u
bin="$1"; synth="$2"; model="$3"
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
status=0
fail() { echo "FAIL: $*"; status=1; }

photos="$tmp/photos"
"$synth" --out "$photos/street" --count 14 --long-side 64 --kinds street --seed 11 >/dev/null
"$synth" --out "$photos/room" --count 13 --long-side 64 --kinds room --seed 12 >/dev/null
"$synth" --out "$photos/room/more" --count 13 --long-side 64 --seed 13 >/dev/null
n=$(find "$photos" -name '*.png' | wc -l)
[ "$n" -eq 40 ] || fail "expected 40 images, made $n"
# the same settings every time; a run's own flags follow
run() { "$bin" calibrate --model "$model" --steps 2 --ensemble 2 --quiet "$@"; }

# whole
run "$photos" --out "$tmp/whole" --summary "$tmp/whole.jsonl" || fail "the whole run failed"
[ -f "$tmp/whole/street/000000/intrinsics.json" ] && [ -f "$tmp/whole/room/000000/intrinsics.json" ] &&
  [ -f "$tmp/whole/room/more/000000/intrinsics.json" ] || fail "repeated names did not get folders by their paths"
[ "$(find "$tmp/whole" -name intrinsics.json | wc -l)" -eq 40 ] || fail "the whole run did not write 40 results"

# 3 shards, side by side, each with its own summary
pids=()
for k in 0 1 2; do
  run "$photos" --shard "$k/3" --out "$tmp/shards" --summary "$tmp/shard-summaries/$k.jsonl" & pids+=($!)
done
for p in "${pids[@]}"; do wait "$p" || fail "a shard failed"; done
for k in 0 1 2; do
  lines=$(wc -l < "$tmp/shard-summaries/$k.jsonl")
  [ "$lines" -gt 0 ] && [ "$lines" -lt 40 ] || fail "shard $k took $lines of 40 images"
done
[ "$(cat "$tmp"/shard-summaries/*.jsonl | wc -l)" -eq 40 ] || fail "the shards did not take each image once"

# killed part-way with SIGKILL, resumed and killed again, then resumed to the end
# (the program itself, not a subshell around it, takes the signal)
kill_when_done() {
  local at="$1" pid
  "$bin" calibrate --model "$model" --steps 2 --ensemble 2 --quiet "$photos" --out "$tmp/killed" \
    --summary "$tmp/killed.jsonl" --resume 2>/dev/null &
  pid=$!
  for _ in $(seq 1 600); do
    [ "$(find "$tmp/killed" -name intrinsics.json 2>/dev/null | wc -l)" -ge "$at" ] && break
    sleep 0.05
  done
  kill -KILL $pid; wait $pid 2>/dev/null
  find "$tmp/killed" -name intrinsics.json | wc -l
}
skipped_lines() { grep -c '"status":"skipped"' "$tmp/killed.jsonl" || true; }
before=$(kill_when_done 12)
[ "$before" -ge 12 ] && [ "$before" -lt 26 ] || fail "the first kill did not land part-way ($before of 40 done)"
again=$(kill_when_done 26)
[ "$again" -ge 26 ] && [ "$again" -lt 40 ] || fail "the second kill did not land part-way ($again of 40 done)"
[ "$(skipped_lines)" -eq "$before" ] || fail "the first resumed run skipped $(skipped_lines) images, not the $before complete ones"
run "$photos" --out "$tmp/killed" --summary "$tmp/killed.jsonl" --resume || fail "the last resumed run failed"
[ "$(skipped_lines)" -eq "$((before + again))" ] ||
  fail "the resumed runs skipped $(skipped_lines) images, not the $before and $again complete ones"
[ -z "$(find "$tmp/killed" -name '.diffcalib-partial-*')" ] || fail "a staging folder was left behind"

# every byte of every image's folder is the same
diff -r "$tmp/whole" "$tmp/shards" >/dev/null || fail "3 shards differ from the whole run: $(diff -rq "$tmp/whole" "$tmp/shards" | head -3)"
diff -r "$tmp/whole" "$tmp/killed" >/dev/null || fail "the resumed run differs from the whole run: $(diff -rq "$tmp/whole" "$tmp/killed" | head -3)"

# one table from each: the same images, statuses and intrinsics (timings aside)
"$bin" summary "$tmp/whole.jsonl" --csv "$tmp/whole.csv" >/dev/null || fail "summary of the whole run failed"
"$bin" summary "$tmp/shard-summaries" --csv "$tmp/shards.csv" >"$tmp/shards.txt" || fail "summary of the shards failed"
"$bin" summary "$tmp/killed.jsonl" --csv "$tmp/killed.csv" >/dev/null || fail "summary of the resumed run failed"
grep -q "^40 images: 40 ok, 0 failed (40 lines)" "$tmp/shards.txt" || fail "shards' totals: $(tail -1 "$tmp/shards.txt")"
table() { cut -d, -f1,3-9 "$1"; }  # the output folder and the seconds differ by run
[ "$(table "$tmp/whole.csv" | wc -l)" -eq 41 ] || fail "the whole run's CSV has not 40 rows"
[ "$(table "$tmp/whole.csv")" = "$(table "$tmp/shards.csv")" ] || fail "the shards' table differs from the whole run's"
[ "$(table "$tmp/whole.csv")" = "$(table "$tmp/killed.csv")" ] || fail "the resumed run's table differs from the whole run's"

# --resume redoes a result that is incomplete, and every one made with other options
: > "$tmp/whole/room/000003/depth.npy"
run "$photos" --out "$tmp/whole" --summary "$tmp/again.jsonl" --resume || fail "resume over the whole run failed"
[ "$(grep -c '"status":"ok"' "$tmp/again.jsonl")" -eq 1 ] && grep '"status":"ok"' "$tmp/again.jsonl" | grep -q 'room/000003' ||
  fail "resume did not redo exactly the damaged result"
cmp -s "$tmp/whole/room/000003/depth.npy" "$tmp/shards/room/000003/depth.npy" || fail "the redone result differs"
run "$photos/room/more" --out "$tmp/whole/room/more" --summary "$tmp/seed.jsonl" --resume --seed 43 || fail "the reseeded run failed"
[ "$(grep -c '"status":"ok"' "$tmp/seed.jsonl")" -eq 13 ] || fail "another seed did not redo every result"

# a list (stdin), relative to the deepest folder that holds its images
find "$photos/room/more" -name '00000[0-2].png' | sort | run --list - --out "$tmp/listed" || fail "--list - failed"
[ -f "$tmp/listed/000002/intrinsics.json" ] || fail "a listed image's folder is not relative to its list's folder"

# an output folder inside the input folder is not searched for images (its PNG previews)
cp -r "$photos/street" "$tmp/inside"
run "$tmp/inside" --out "$tmp/inside/out" --shard 0/2 --summary "$tmp/inside1.jsonl" || fail "the run into its own input folder failed"
run "$tmp/inside" --out "$tmp/inside/out" --shard 0/2 --summary "$tmp/inside2.jsonl" --resume || fail "its rerun failed"
[ "$(wc -l < "$tmp/inside1.jsonl")" -gt 0 ] && [ "$(wc -l < "$tmp/inside1.jsonl")" -eq "$(wc -l < "$tmp/inside2.jsonl")" ] &&
  ! grep -q '"image":"[^"]*/out/' "$tmp/inside2.jsonl" || fail "the rerun took the previews in its output folder as images"

# refused before any work: one line, exit 1, nothing written
refused() {
  local want="$1"; shift
  out=$("$bin" calibrate --model "$model" --steps 1 --ensemble 1 --quiet "$@" --out "$tmp/refused" 2>&1 >/dev/null)
  rc=$?
  [ $rc -ne 0 ] || fail "'$*' succeeded"
  [ "$(printf '%s\n' "$out" | wc -l)" -eq 1 ] && [[ "$out" == *"$want"* ]] || fail "'$*' said: $out"
  [ ! -e "$tmp/refused" ] || { fail "'$*' left $tmp/refused"; rm -rf "$tmp/refused"; }
}
mkdir -p "$tmp/clash/a" "$tmp/empty"
cp "$photos/street/000000.png" "$tmp/clash/a/x.png"; cp "$photos/street/000001.png" "$tmp/clash/a/x.jpg"
refused "would both write" "$tmp/clash"
refused "would both write" "$photos/street/000000.png" "$photos/room/000000.png"
refused "is given twice" "$photos/street/000000.png" "$photos/street/000000.png"
refused "holds no image files" "$tmp/empty"
refused "K must be in 0..2" "$photos" --shard 3/3
refused "--shard must be K/N" "$photos" --shard 1
refused "no such file (listed in" --list <(echo "$tmp/none.png")
refused "the list names no images" --list /dev/null
refused "give the images to calibrate"
refused "do not apply to --shared" "$photos" --shared --resume
[ $status -eq 0 ] && echo "ok: whole, 3 shards and killed twice+resumed agree byte for byte ($before, then $again of 40 done at the kills)"
exit $status
