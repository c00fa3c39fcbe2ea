#!/bin/bash
# The paper's (voxel) emission against chord and facing, at level 0 and coarser, against the
# reference ray caster: PSNR, mean FLIP and the image's total light over the reference's
# (energy), as a Markdown table (BENCHMARKS.md, "Emission off the axes").
#
# usage: tools/emission_compare.sh OUT_DIR NAME VOLUME TF FILE.fv [SPEC...]
#   SPEC is SIZE,AZIMUTH,ELEVATION,o|p,LOD_PIXELS (default: the views of BENCHMARKS.md)
#   e.g. tools/emission_compare.sh /tmp/em bonsai ../shared/data/bonsai.nii.gz ct8 bonsai.fv
# References are rendered once into OUT_DIR and kept.
set -euo pipefail
F=${FVTOOL:-target/release/fvtool}
OUT=$1; NAME=$2; SRC=$3; TF=$4; FV=$5; shift 5
SPECS=("$@")
[ ${#SPECS[@]} -gt 0 ] || SPECS=(512,30,20,o,1 512,30,20,p,1 512,0,20,o,1 512,90,20,o,1 512,60,45,o,1 512,0,0,o,1 256,30,20,o,2 256,30,20,o,4)
mkdir -p "$OUT"
energy() { python3 - "$1" "$2" <<'PY'
import sys, array
def total(p):
    with open(p, 'rb') as f:
        f.readline(); w, h = map(int, f.readline().split()); s = float(f.readline())
        d = array.array('f'); d.frombytes(f.read())
    if s > 0: d.byteswap()
    return sum(d)
print('%.3f' % (total(sys.argv[1]) / total(sys.argv[2])))
PY
}
echo "| volume | view | size | lod-pixels | PSNR voxel | chord | facing | energy voxel | chord | facing | FLIP voxel | chord | facing |"
echo "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
for spec in "${SPECS[@]}"; do
  IFS=, read -r size az el proj lp <<<"$spec"
  P=(); [ "$proj" = p ] && P=(--perspective)
  ref="$OUT/ref-$NAME-$size-$az-$el-$proj.pfm"
  [ -f "$ref" ] || "$F" render "$SRC" --tf "$TF" --method reference --size "$size" --azimuth "$az" --elevation "$el" "${P[@]}" -o "$ref" 2>/dev/null
  ps=""; es=""; fl=""
  for em in voxel chord facing; do
    img="$OUT/$NAME-$spec-$em.pfm"
    "$F" render "$FV" --size "$size" --azimuth "$az" --elevation "$el" "${P[@]}" --lod-pixels "$lp" --emission $em -o "$OUT/x.png" --float-out "$img" 2>/dev/null
    c=$("$F" compare "$img" "$ref" 2>&1 | tr '\n' ' ')
    ps="$ps $(sed 's/.*psnr \([0-9.]*\).*/\1/' <<<"$c") |"
    fl="$fl $(sed 's/.*flip \([0-9.]*\).*/\1/' <<<"$c") |"
    es="$es $(energy "$img" "$ref") |"
  done
  echo "| $NAME | $az,$el $([ "$proj" = p ] && echo persp || echo ortho) | $size | $lp |$ps$es$fl"
done
