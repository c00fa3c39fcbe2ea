#!/bin/bash
# The sixteen VTK cases of BENCHMARKS.md ("Against VTK's CPU ray caster") in one run: bonsai and
# vhf_pelvis, level 0, orthographic and perspective, 512^2 at azimuths 0, 30 and 90 and 1024^2 at
# 30 (elevation 20), each through tools/vtk_compare.py with warm frames timed in five rounds.
# Writes the raw sections to OUT/all.md (headed `### VOLUME SIZE AZ,EL [--perspective]`).
#
# usage: tools/vtk_all_views.sh PYTHON FVTOOL OUT_DIR
#   e.g. tools/vtk_all_views.sh /tmp/vtkenv/bin/python target/release/fvtool /tmp/vtk16
# PYTHON needs the PyPI packages vtk and numpy. Run it with nothing else on the machine.
set -euo pipefail
PY=$1; FV=$2; OUT=$3
mkdir -p "$OUT"
: > "$OUT/all.md"
for spec in "bonsai.nii.gz ct8 512 30,20" "bonsai.nii.gz ct8 512 30,20 p" "vhf_pelvis.nhdr ct-bone 512 30,20" "vhf_pelvis.nhdr ct-bone 512 30,20 p" \
            "bonsai.nii.gz ct8 1024 30,20" "bonsai.nii.gz ct8 1024 30,20 p" "vhf_pelvis.nhdr ct-bone 1024 30,20" "vhf_pelvis.nhdr ct-bone 1024 30,20 p" \
            "bonsai.nii.gz ct8 512 0,20" "bonsai.nii.gz ct8 512 90,20" "vhf_pelvis.nhdr ct-bone 512 0,20" "vhf_pelvis.nhdr ct-bone 512 90,20" \
            "bonsai.nii.gz ct8 512 0,20 p" "bonsai.nii.gz ct8 512 90,20 p" "vhf_pelvis.nhdr ct-bone 512 0,20 p" "vhf_pelvis.nhdr ct-bone 512 90,20 p"; do
  set -- $spec
  P=(); [ "${5:-}" = p ] && P=(--perspective)
  echo "### $1 $3 $4 ${P[*]}" >> "$OUT/all.md"
  "$PY" tools/vtk_compare.py "../shared/data/$1" --tf "$2" --view "$4" "${P[@]}" --size "$3" --runs 5 --rounds 5 --lod 0 --classify-samples 2 --fvtool "$FV" --out "$OUT/work" 2>/dev/null >> "$OUT/all.md"
done
