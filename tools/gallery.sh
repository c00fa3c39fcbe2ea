#!/bin/bash
# Re-renders the README's pictures from the volumes in ../shared/data (see its README for their
# terms) with the current build: docs/demo.png, docs/gallery/*.png, docs/turntable.gif.
#
# usage: tools/gallery.sh [DATA_DIR]   (default ../shared/data; run from the repository root)
set -euo pipefail
D=${1:-../shared/data}
cargo build --release --locked -q
F=target/release/fvtool
mkdir -p docs/gallery
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
$F demo -o docs/demo.png
# Head CT (ct-bone), MNI152 MRI (mri), engine CT (ct8), 320^2, each with one light.
$F render "$D/cranium.nhdr" -o docs/gallery/cranium.png --tf ct-bone --light 20,60 --size 320 \
  --eye 300,700,54 --look-at 128,128,54 --up 0,0,1
$F render "$D/mni152_t1.nii.gz" -o docs/gallery/mni152.png --tf mri --light 20,60 --size 320 \
  --eye 500,-150,230 --look-at 91,109,91 --up 0,0,1
$F render "$D/engine.nhdr" -o docs/gallery/engine.png --tf ct8 --light 30,40 --size 320 \
  --azimuth 30 --elevation 25
# The turntable streams from a packed file, its brick cache kept between frames.
$F pack "$D/engine.nhdr" -o "$T/engine.fv" --tf ct8
$F render "$T/engine.fv" -o docs/turntable.gif --orbit 36 --elevation 25 --light 30,40 --size 240
