#!/usr/bin/env bash
# Packs each CT and MRI volume of ../shared/data under a memory limit, three times: the median
# pack time, throughput, size, RSS peak and the cgroup peak, as a BENCHMARKS.md table.
# usage: [FVTOOL=build] tools/pack_table.sh [DATA_DIR] [LIMIT]   (defaults target/release/fvtool, ../shared/data, 4G)
set -euo pipefail
data=${1:-../shared/data}; limit=${2:-4G}
F=${FVTOOL:-target/release/fvtool}
out=target/pack_table; mkdir -p $out
echo "| volume | TF | voxels | bricks (empty) | file MB | bytes/voxel | pack s (median of 3) | M voxels/s | passes s | RSS peak MiB | cgroup peak MiB |"
echo "|---|---|---|---|---|---|---|---|---|---|---|"
for row in bonsai.nii.gz:ct8 engine.nhdr:ct8 tooth.nhdr:docs/tf/tooth.json stent.nrrd:ct8 cranium.nhdr:ct-bone vhf_pelvis.nhdr:ct-bone mni152_t1.nii.gz:mri; do
  vol=${row%%:*}; tf=${row#*:}
  for r in 1 2 3; do
    ../shared/tools/memlimit "$limit" $F pack "$data/$vol" -o $out/v.fv --tf "$tf" --json >$out/r$r.json 2>$out/r$r.err
  done
  python3 - "$vol" "$tf" $out <<'EOF'
import json, re, statistics, sys
vol, tf, out = sys.argv[1:]
runs = [json.load(open(f"{out}/r{r}.json")) for r in (1, 2, 3)]
peaks = [int(re.search(r"peak=(\d+)", open(f"{out}/r{r}.err").read()).group(1)) for r in (1, 2, 3)]
runs.sort(key=lambda j: j["seconds"])
m = runs[1]
v = m["voxels"]
passes = " + ".join(f"{p:.2f}" for p in m["pass_seconds"])
print(f"| {vol} | `{tf}` | {v / 1e6:.1f} M | {m['bricks']} ({m['empty_bricks']}) | {m['file_bytes'] / 1e6:.1f} | {m['file_bytes'] / v:.2f} | {m['seconds']:.2f} | {v / m['seconds'] / 1e6:.1f} | {passes} | {max(j['peak_rss_bytes'] for j in runs) / 2**20:.0f} | {max(peaks) / 2**20:.0f} |")
EOF
done
