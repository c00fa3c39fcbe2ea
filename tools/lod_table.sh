#!/usr/bin/env bash
# Streaming render of a packed file at several --lod-pixels against the reference ray caster
# of the source volume: time (median of 3), bricks per level, bytes read, PSNR and FLIP.
# usage: tools/lod_table.sh VOLUME TF [SIZE] [VIEW_FLAGS...]
set -euo pipefail
vol=$1; tf=$2; size=${3:-512}; shift 3 || true
F=target/release/fvtool
out=target/lod_table; mkdir -p $out
$F pack "$vol" -o $out/v.fv --tf "$tf" >/dev/null 2>&1
$F render "$vol" --tf "$tf" --size $size "$@" --method reference -o $out/ref.png --float-out $out/ref.pfm
echo "| --lod-pixels | bricks per level | bytes read | median s | PSNR dB | FLIP |"
echo "|---|---|---|---|---|---|"
for lp in 0 1 2 4 8 16; do
  ts=()
  for r in 1 2 3; do
    $F render $out/v.fv --size $size "$@" --lod-pixels $lp -o $out/l$lp.png --float-out $out/l$lp.pfm --stats-json $out/l$lp.json
    ts+=($(python3 -c "import json;print(json.load(open('$out/l$lp.json'))['seconds'])"))
  done
  med=$(printf '%s\n' "${ts[@]}" | sort -g | sed -n 2p)
  m=$($F compare $out/ref.pfm $out/l$lp.pfm --json)
  python3 - "$lp" "$med" "$m" "$out/l$lp.json" <<'PY'
import json, sys
lp, med, m, st = sys.argv[1], float(sys.argv[2]), json.loads(sys.argv[3]), json.load(open(sys.argv[4]))
print(f"| {lp} | {st['bricks_per_level']} | {st['bytes_read']/1e6:.1f} MB | {med:.3f} | {m['psnr']:.2f} | {m['flip']:.4f} |")
PY
done
