#!/bin/bash
# Renders and packs a fixed set of jobs with one fvtool build into DIR, so that two builds can be
# compared byte for byte (`cmp`) after a change meant to keep every output the same.
#
# usage: tools/same_bytes.sh FVTOOL DIR
#   then: tools/same_bytes.sh target/release/fvtool /tmp/new && diff -r /tmp/old /tmp/new
# Covers: orthographic and perspective, lit, the eye inside, LOD, every
# method and direction lookup; packs with both filters, u8 and u16 attenuation, a dense
# direction set, a small memory budget (many passes), centred classification; renders of those
# packs; a turntable; a partial image and its composite.
set -euo pipefail
FV=$1; OUT=$2
mkdir -p "$OUT"
B=data/bonsai.nii.gz
S="--size 96"
r() { local name=$1; shift; "$FV" render "$@" -o "$OUT/$name.png" >/dev/null 2>&1 || { echo "render $name failed" >&2; exit 1; }; }
p() { local name=$1; shift; "$FV" pack "$@" -o "$OUT/$name.fv" >/dev/null 2>&1 || { echo "pack $name failed" >&2; exit 1; }; }

r ortho $B --tf ct8 $S --azimuth 30 --elevation 20
r persp $B --tf ct8 $S --azimuth 30 --elevation 20 --perspective
r lit $B --tf ct8 $S --azimuth 50 --elevation -15 --light 30,40 --light 200,10,1,0.5,0.2
r inside $B --tf ct8 $S --eye 128,128,128 --look-at 20,128,128 --perspective
for m in reference blend wboit oracle; do r "method-$m" $B --tf ct8 $S --azimuth 30 --elevation 20 --method $m; done
for d in nearest interpolate; do r "dir-$d" $B --tf ct8 $S --azimuth 30 --elevation 20 --directions $d; done
for e in chord facing; do r "emission-$e" $B --tf ct8 $S --azimuth 30 --elevation 20 --emission $e; done
r neghip data/neghip_64x64x64_uint8.raw --dims 64x64x64 --dtype u8 $S --azimuth 10
r respaced $B --tf ct8 $S --spacing 1,1,2 --azimuth 30
r stent data/stent.nrrd --tf ramp $S --azimuth 100 --elevation 35 --perspective

p bonsai $B --tf ct8
p geometric $B --tf ct8 --filter geometric
p u16 data/tooth.nhdr --tf ramp --quant u16
p dense data/neghip_64x64x64_uint8.raw --dims 64x64x64 --dtype u8 --tf ramp --direction-order 3
p shells --synthetic shells:96 --tf ramp --brick 16
p budget $B --tf ct8 --memory-mb 8
p centred data/tooth.nhdr --tf ramp --classify-samples 1 --memory-mb 16

F=$OUT/bonsai.fv
r fv-ortho $F $S --azimuth 30 --elevation 20
r fv-persp $F $S --azimuth 30 --elevation 20 --perspective
r fv-lit $F $S --azimuth 50 --elevation -15 --light 30,40
r fv-inside $F $S --eye 128,128,128 --look-at 20,128,128 --perspective
r fv-lod2 $F --size 256 --azimuth 30 --elevation 20 --lod-pixels 2
r fv-lod8 $F --size 256 --azimuth 30 --elevation 20 --lod-pixels 8
r fv-interp $F $S --azimuth 30 --elevation 20 --directions interpolate --lod-pixels 2
r fv-cache $F $S --azimuth 30 --elevation 20 --cache-mb 2 --loaders 3 --threads 1
r fv-geometric "$OUT/geometric.fv" $S --azimuth 70 --elevation 10
r fv-u16 "$OUT/u16.fv" $S --azimuth 70 --elevation 10 --perspective
r fv-dense "$OUT/dense.fv" $S --azimuth 20 --directions interpolate
r fv-shells "$OUT/shells.fv" $S --azimuth 30 --elevation 20 --lod-pixels 2
"$FV" render "$OUT/shells.fv" $S --azimuth 30 --elevation 20 --orbit 3 -o "$OUT/turn.png" >/dev/null 2>&1
for k in 0 1 2; do "$FV" render $F $S --azimuth 30 --elevation 20 --part $k/3 -o "$OUT/part$k.fvp" >/dev/null 2>&1; done
"$FV" composite "$OUT"/part0.fvp "$OUT"/part1.fvp "$OUT"/part2.fvp -o "$OUT/composite.png" >/dev/null 2>&1
"$FV" info "$F" --json | sed 's|"file":"[^"]*",||' > "$OUT/info.json"
echo "$(ls "$OUT" | wc -l) outputs in $OUT"
