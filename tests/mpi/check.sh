#!/usr/bin/env bash
# MPI: images rendered by 4 ranks (oversubscribed on a 2-core machine) are byte-identical to the
# single-process ones, and a rank that fails stops every rank with an error and no output.
# Usage: tests/mpi/check.sh FVTOOL (a build with --features mpi).
set -euo pipefail
B=$(realpath "${1:?usage: check.sh path/to/fvtool}")
cd "$(dirname "$0")/../.."
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1 OMPI_MCA_rmaps_base_oversubscribe=1
T=$(mktemp -d)
trap 'rm -rf "$T"' EXIT
"$B" pack data/bonsai.nii.gz --tf ct8 -o "$T/b.fv" --brick 16 2>/dev/null
views=(
  "--azimuth 30 --elevation 20 --size 256"
  "--perspective --azimuth -40 --elevation 10 --zoom 1.5 --lod-pixels 2 --light 30,40 --size 320x240"
  "--eye 128,128,128 --look-at 128,128,300 --perspective --size 200"
)
for v in "${views[@]}"; do
  # shellcheck disable=SC2086
  "$B" render "$T/b.fv" $v -o "$T/one.png"
  # shellcheck disable=SC2086
  timeout 300 mpirun -np 4 "$B" render "$T/b.fv" $v -o "$T/mpi.png" --stats-json "$T/stats.json"
  cmp "$T/one.png" "$T/mpi.png"
  python3 - "$T/stats.json" <<'PY'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["part"] == {"rank": 0, "ranks": 4}, s["part"]
ranks = s["ranks"]
assert [r["rank"] for r in ranks] == [0, 1, 2, 3], ranks
assert all(r["bricks_rendered"] > 0 for r in ranks), ranks
PY
  echo "mpi: 4 ranks = 1 process, byte for byte ($v)"
done
# A damaged brick: the rank that reads it fails, the others stop too (no hang: the timeout),
# nothing is written. Stored directions, so that only the brick's owner reads it (refined
# attenuation reads the whole level on every rank).
cp "$T/b.fv" "$T/bad.fv"
python3 - "$T/bad.fv" <<'PY'
# Flip a byte in the middle of the voxel frame of the middle non-empty level-0 brick
# (docs/format.md: index_offset at byte 120, 612-byte entries, frame 0 at entry byte 72).
import struct, sys
with open(sys.argv[1], "r+b") as f:
    data = f.read()
    index_offset, index_len = struct.unpack_from("<QQ", data, 120)
    entries = [index_offset + i for i in range(0, index_len, 612)]
    full = [e for e in entries if data[e] == 0 and not data[e + 1] & 1]
    e = full[len(full) // 2]
    offset, length = struct.unpack_from("<QI", data, e + 72)
    f.seek(offset + length // 2)
    f.write(bytes([data[offset + length // 2] ^ 0x55]))
PY
if timeout 300 mpirun -np 4 "$B" render "$T/bad.fv" --size 128 --lod-pixels 0 --occlusion 0 --directions interpolate -o "$T/bad.png" 2>"$T/err.txt"; then
  echo "mpi: a damaged file rendered without error"; exit 1
fi
grep -q "checksum" "$T/err.txt" || { cat "$T/err.txt"; echo "mpi: the error does not name the checksum"; exit 1; }
test ! -e "$T/bad.png" || { echo "mpi: a failed render left an image"; exit 1; }
echo "mpi: a damaged brick stops all 4 ranks with its error, no output"
