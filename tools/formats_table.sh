#!/usr/bin/env bash
# The readers of the formats users keep volumes in, against the NRRD/NIfTI twins in
# ../shared/data: read speed (a full pass, `fvtool info`), pack time from the copy and from its
# twin (median of 3, the same run), whether the packs hold the same bytes, and a pack of the copy
# under a 256 MiB memory limit (`--memory-mb 128`), compared with the same pack without a limit.
# usage: [FVTOOL=build] tools/formats_table.sh [DATA_DIR]   (defaults target/release/fvtool, ../shared/data)
set -euo pipefail
data=${1:-../shared/data}
F=${FVTOOL:-target/release/fvtool}
out=target/formats_table; mkdir -p $out
median() { sort -g | sed -n 2p; }
secs() { local t0 t1; t0=$(date +%s.%N); "$@" >/dev/null 2>&1; t1=$(date +%s.%N); echo "$t1 - $t0" | bc; }
echo "| copy | twin | TF | read s (copy / twin) | pack s, copy | pack s, twin | reader's share | same bytes | 256 MiB limit: cgroup peak MiB, same bytes |"
echo "|---|---|---|---|---|---|---|---|---|"
for row in vhf_pelvis_dicom:vhf_pelvis.nhdr:ct-bone vhf_hip_tiff:vhf_hip.nhdr:ct8 cranium_tiff:cranium.nhdr:ct-bone:--spacing=0.957,0.957,1.5 engine.tif:engine.nhdr:ct8 bonsai.ome.zarr:bonsai.nii.gz:ct8; do
  IFS=: read -r copy twin tf extra <<<"$row"
  rc=$(for r in 1 2 3; do secs $F info "$data/$copy" $extra; done | median)
  rt=$(for r in 1 2 3; do secs $F info "$data/$twin"; done | median)
  pc=$(for r in 1 2 3; do secs $F pack "$data/$copy" $extra --tf "$tf" -o $out/copy.fv; done | median)
  pt=$(for r in 1 2 3; do secs $F pack "$data/$twin" --tf "$tf" -o $out/twin.fv; done | median)
  same=$(cmp -s $out/copy.fv $out/twin.fv && echo yes || echo "no")
  $F pack "$data/$copy" $extra --tf "$tf" --memory-mb 128 -o $out/free.fv >/dev/null 2>&1
  peak=$(../shared/tools/memlimit 256M $F pack "$data/$copy" $extra --tf "$tf" --memory-mb 128 -o $out/limited.fv 2>&1 >/dev/null | sed -n 's/.*peak=\([0-9]*\).*/\1/p')
  limited=$(cmp -s $out/free.fv $out/limited.fv && echo yes || echo NO)
  share=$(echo "scale=1; 100 * ($pc - $pt) / $pt" | bc)
  printf "| \`%s\` | \`%s\` | \`%s\` | %.2f / %.2f | %.2f | %.2f | %s%% | %s | %d, %s |\n" "$copy" "$twin" "$tf" "$rc" "$rt" "$pc" "$pt" "$share" "$same" $((peak / 1048576)) "$limited"
done
