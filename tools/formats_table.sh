#!/usr/bin/env bash
# The readers of the formats users keep volumes in, against the NRRD/NIfTI twins in
# ../shared/data: read speed (a full pass, `fvtool info`), pack time from the copy and from its
# twin (medians of 5, alternating, in the same run), whether the packs hold the same bytes, and a pack of the copy
# under a 256 MiB memory limit (`--memory-mb 128`), compared with the same pack without a limit.
# usage: [FVTOOL=build] [ROWS='copy:twin:tf[:flag] ...'] tools/formats_table.sh [DATA_DIR]   (defaults target/release/fvtool, ../shared/data)
set -euo pipefail
data=${1:-../shared/data}
F=${FVTOOL:-target/release/fvtool}
out=target/formats_table; mkdir -p $out
median() { sort -g | sed -n 3p; }
secs() { local t0 t1; t0=$(date +%s.%N); "$@" >/dev/null 2>&1; t1=$(date +%s.%N); echo "$t1 - $t0" | bc; }
echo "| copy | twin | TF | read s (copy / twin) | pack s, copy | pack s, twin | reader's share | same bytes | 256 MiB limit: cgroup peak MiB, same bytes |"
echo "|---|---|---|---|---|---|---|---|---|"
rows=${ROWS:-"vhf_pelvis_dicom:vhf_pelvis.nhdr:ct-bone vhf_hip_tiff:vhf_hip.nhdr:ct8 cranium_tiff:cranium.nhdr:ct-bone:--spacing=0.957031,0.957031,1.5 engine.tif:engine.nhdr:ct8 bonsai.ome.zarr:bonsai.nii.gz:ct8"}
for row in $rows; do
  IFS=: read -r copy twin tf extra <<<"$row"
  # Copy and twin alternate, five runs each: the machine's noise falls on both alike.
  : >$out/rc; : >$out/rt; : >$out/pc; : >$out/pt
  for r in 1 2 3 4 5; do
    secs $F info "$data/$copy" $extra >>$out/rc; secs $F info "$data/$twin" >>$out/rt
    secs $F pack "$data/$copy" $extra --tf "$tf" -o $out/copy.fv >>$out/pc; secs $F pack "$data/$twin" --tf "$tf" -o $out/twin.fv >>$out/pt
  done
  rc=$(median <$out/rc); rt=$(median <$out/rt); pc=$(median <$out/pc); pt=$(median <$out/pt)
  same=$(cmp -s $out/copy.fv $out/twin.fv && echo yes || echo "no")
  $F pack "$data/$copy" $extra --tf "$tf" --memory-mb 128 -o $out/free.fv >/dev/null 2>&1
  peak=$(../shared/tools/memlimit 256M $F pack "$data/$copy" $extra --tf "$tf" --memory-mb 128 -o $out/limited.fv 2>&1 >/dev/null | sed -n 's/.*peak=\([0-9]*\).*/\1/p')
  limited=$(cmp -s $out/free.fv $out/limited.fv && echo yes || echo NO)
  share=$(echo "scale=1; 100 * ($pc - $pt) / $pt" | bc)
  printf "| \`%s\` | \`%s\` | \`%s\` | %.2f / %.2f | %.2f | %.2f | %s%% | %s | %d, %s |\n" "$copy" "$twin" "$tf" "$rc" "$rt" "$pc" "$pt" "$share" "$same" $((peak / 1048576)) "$limited"
done
