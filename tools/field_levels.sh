#!/usr/bin/env bash
# A packed volume's views at each --lod-pixels with the refined fields swept at the level
# rendered (--field-finer 0, the default), one level finer, and at level 0 (--field-finer 9):
# warm-frame median (--repeat 5), bytes read, the field's level and slabs, PSNR and FLIP
# against the reference ray caster of the source volume.
# usage: tools/field_levels.sh VOLUME TF SIZE OUT [VIEW_FLAGS...]
#   e.g. tools/field_levels.sh ../shared/data/vhf_hip.nhdr ct8 512 target/fl --azimuth 30 --elevation 20
set -euo pipefail
vol=$1; tf=$2; size=$3; out=$4; shift 4
F=${FVTOOL:-target/release/fvtool}
mkdir -p "$out"
[ -f "$out/v.fv" ] || $F pack "$vol" -o "$out/v.fv" --tf "$tf" >/dev/null 2>&1
[ -f "$out/ref.pfm" ] || $F render "$vol" --tf "$tf" --size "$size" "$@" --method reference -o "$out/ref.png" --float-out "$out/ref.pfm" >/dev/null 2>&1
echo "| --lod-pixels | --field-finer | bricks per level | field level (slabs) | bytes read | warm s | PSNR dB | FLIP |"
echo "|---|---|---|---|---|---|---|---|"
for lp in 0 1 2 4 8; do
  for ff in 0 1 9; do
    j="$out/l$lp-f$ff.json"
    $F render "$out/v.fv" --size "$size" "$@" --lod-pixels $lp --field-finer $ff --repeat 5 -o "$out/l$lp-f$ff.png" --float-out "$out/l$lp-f$ff.pfm" --stats-json "$j" >/dev/null 2>&1
    m=$($F compare "$out/ref.pfm" "$out/l$lp-f$ff.pfm" --json)
    python3 - "$lp" "$ff" "$m" "$j" <<'PY'
import json, sys
lp, ff, m, st = sys.argv[1], sys.argv[2], json.loads(sys.argv[3]), json.load(open(sys.argv[4]))
print(f"| {lp} | {ff} | {st['bricks_per_level']} | {st['grid_level']} ({st['grid_slabs']}) | {st['bytes_read']/1e6:.1f} MB | {st['seconds_warm_frame_median']:.3f} | {m['psnr']:.2f} | {m['flip']:.4f} |")
PY
  done
done
