#!/bin/bash
# A/B timing of two fvtool builds on one pack job, alternating runs (shared, noisy machines).
#
# usage: tools/ab_pack.sh OLD_FVTOOL NEW_FVTOOL RUNS PACK_ARGS...
#   e.g. tools/ab_pack.sh /tmp/fvtool-old target/release/fvtool 5 ../shared/data/bonsai.nii.gz --tf ct8
# Prints, per build, the medians of the whole command's wall time, its CPU time (user + system),
# pack's own seconds (`seconds` of --json: without a relative transfer function's range pass)
# and M voxels/s from those; then whether the two builds' files render the same image (a 256^2
# stored-direction render, which reads every direction plane it needs) and their sizes.
set -euo pipefail
OLD=$1; NEW=$2; RUNS=$3; shift 3
DIR=$(mktemp -d)
trap 'rm -rf "$DIR"' EXIT
for i in $(seq "$RUNS"); do
  for b in old new; do
    bin=$OLD; [ $b = new ] && bin=$NEW
    /usr/bin/time -f "%e %U %S" -o "$DIR/$b.time" "$bin" pack "$@" -o "$DIR/$b.fv" --json >"$DIR/$b.json" 2>"$DIR/$b.err"
    s=$(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(d['seconds'], d['voxels'])" "$DIR/$b.json")
    echo "$b $(cat "$DIR/$b.time") $s"
  done
done | python3 -c "
import sys, statistics as st
d = {}
for l in sys.stdin:
    p = l.split(); d.setdefault(p[0], []).append((float(p[1]), float(p[2]) + float(p[3]), float(p[4]), int(p[5])))
for k, v in d.items():
    pack = st.median(c for _, _, c, _ in v)
    print(k, 'whole', round(st.median(a for a, _, _, _ in v), 3), 'cpu', round(st.median(b for _, b, _, _ in v), 3), 'pack', round(pack, 3), 'Mvox/s', round(v[0][3] / pack / 1e6, 1))
"
for b in old new; do
  bin=$OLD; [ $b = new ] && bin=$NEW
  "$bin" render "$DIR/$b.fv" -o "$DIR/$b.png" --size 256 --azimuth 30 --elevation 20 --directions interpolate >/dev/null 2>&1
done
echo "bytes: old $(stat -c %s "$DIR/old.fv") new $(stat -c %s "$DIR/new.fv")"
"$NEW" compare "$DIR/old.png" "$DIR/new.png"
