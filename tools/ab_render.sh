#!/bin/bash
# A/B timing of two fvtool builds on one render job, alternating runs (shared, noisy machines).
#
# usage: tools/ab_render.sh OLD_FVTOOL NEW_FVTOOL RUNS RENDER_ARGS...
#   e.g. tools/ab_render.sh /tmp/fvtool-old target/release/fvtool 5 bonsai.fv --size 512 \
#        --azimuth 30 --elevation 20 --repeat 6
# Prints, per build, the medians of the whole command's wall time, its CPU time (user + system)
# and the warm-frame median (`seconds_warm_frame_median` of --stats-json, or the command's time
# for one frame), then how the two builds' last images compare.
set -euo pipefail
OLD=$1; NEW=$2; RUNS=$3; shift 3
DIR=$(mktemp -d)
trap 'rm -rf "$DIR"' EXIT
for i in $(seq "$RUNS"); do
  for b in old new; do
    bin=$OLD; [ $b = new ] && bin=$NEW
    /usr/bin/time -f "%e %U %S" -o "$DIR/$b.time" "$bin" render "$@" -o "$DIR/$b.png" --stats-json "$DIR/$b.json" >/dev/null 2>"$DIR/$b.err"
    w=$(python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(d.get('seconds_warm_frame_median') or d['seconds'])" "$DIR/$b.json")
    echo "$b $(cat "$DIR/$b.time") $w"
  done
done | python3 -c "
import sys, statistics as st
d = {}
for l in sys.stdin:
    p = l.split(); d.setdefault(p[0], []).append((float(p[1]), float(p[2]) + float(p[3]), float(p[4])))
for k, v in d.items():
    print(k, 'whole', round(st.median(a for a, _, _ in v), 3), 'cpu', round(st.median(b for _, b, _ in v), 3), 'warm', round(st.median(c for _, _, c in v), 3))
"
"$NEW" compare "$DIR/old.png" "$DIR/new.png"
