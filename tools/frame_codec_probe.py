#!/usr/bin/env python3
"""How much smaller would a .fv file's frames compress with a filter before zstd? A probe for
the file-size target (bytes per voxel), not part of the format.

usage: python tools/frame_codec_probe.py FILE.fv [--level 3]

Decodes every frame of every non-empty brick (26-direction files, format version 3: the
palette undone, direction values placed at the blocks that emit, docs/format.md) and
recompresses the decoded frames with zstd at the given level: as the blocks are (what version 1
stored), after version 2's filter for direction frames (a delta along x between non-zero
neighbours), and after others: the halves split into byte planes, a delta toward the direction,
and two lossy ones (halves and normals with fewer bits). "as stored" is the file's own
compressed frames (version 3). An independent decoder of the format: its own code, not the
reader's. Needs the PyPI packages numpy and zstandard."""
import argparse, struct

import numpy as np
import zstandard as zstd


def undo_palette(stored, n):
    k = struct.unpack_from("<I", stored, 0)[0]
    w = 1 if k <= 256 else 2
    pal = np.frombuffer(stored, dtype="<u2", count=4 * k, offset=4).reshape(4, k)
    idx = np.frombuffer(stored, dtype=np.uint8 if w == 1 else "<u2", count=n, offset=4 + 8 * k)
    return pal[:, idx].astype("<u2").tobytes() + stored[4 + 8 * k + w * n:]


def emitting(voxels, n):
    """The blocks whose red, green or blue half is not zero (either sign)."""
    h = np.frombuffer(voxels[:6 * n], dtype="<u2").reshape(3, n) & 0x7FFF
    return np.flatnonzero(h.any(axis=0))


def undo_sequence(stored, active, n):
    v = np.frombuffer(stored, dtype=np.uint8)
    if len(v) != len(active):
        raise SystemExit(f"a direction frame of {len(v)} values for {len(active)} blocks that emit")
    plane = np.zeros(n, dtype=np.uint8)
    plane[active] = (np.cumsum(v, dtype=np.uint64) % 256).astype(np.uint8)
    return plane.tobytes()


def frames(path):
    """Per non-empty brick: (brick side, decoded frames, stored compressed lengths)."""
    b = open(path, "rb").read()
    version = struct.unpack_from("<I", b, 8)[0]
    brick, order, quant = struct.unpack_from("<III", b, 32)
    if order != 1 or quant != 1 or version != 3:
        raise SystemExit("26-direction u8 files of format version 3 only")
    idx_off, _, count = struct.unpack_from("<QQQ", b, 120)
    n_dirs = 26
    entry = 40 + 22 * n_dirs
    d = zstd.ZstdDecompressor()
    for i in range(count):
        e = idx_off + i * entry
        if b[e + 1] & 1:
            continue
        base = e + 20 + 2 * n_dirs
        out, lens = [], []
        for f in range(n_dirs + 1):
            off, ln, _ = struct.unpack_from("<QIQ", b, base + 20 * f)
            raw = d.decompress(b[off:off + ln], max_output_size=12 * brick ** 3 + 4)
            if f == 0:
                out.append(undo_palette(raw, brick ** 3))
                active = emitting(out[0], brick ** 3)
            else:
                out.append(undo_sequence(raw, active, brick ** 3))
            lens.append(ln)
        yield brick, out, lens


def main():
    p = argparse.ArgumentParser()
    p.add_argument("fv")
    p.add_argument("--level", type=int, default=3)
    a = p.parse_args()
    c = zstd.ZstdCompressor(level=a.level)
    size = lambda x: len(c.compress(np.ascontiguousarray(x).tobytes() if isinstance(x, np.ndarray) else bytes(x)))
    tot = {}
    add = lambda k, v: tot.__setitem__(k, tot.get(k, 0) + v)
    dirs = [(x, y, z) for z in (-1, 0, 1) for y in (-1, 0, 1) for x in (-1, 0, 1) if (x, y, z) != (0, 0, 0)]
    for B, fr, lens in frames(a.fv):
        n = B ** 3
        h = np.frombuffer(fr[0][:8 * n], dtype="<u2").reshape(4, B, B, B)
        nrm = np.frombuffer(fr[0][8 * n:], dtype=np.uint8).reshape(B, B, B, 2)
        hi, lo = (h >> 8).astype(np.uint8), (h & 0xFF).astype(np.uint8)
        add("voxel frames, as stored", lens[0])
        add("voxel frames, unfiltered (version 1)", size(fr[0]))
        add("voxel frames, halves shuffled, normals planar", size(np.concatenate([hi.ravel(), lo.ravel(), nrm[..., 0].ravel(), nrm[..., 1].ravel()])))
        for drop in (2, 4):
            r = ((h.astype(np.uint32) + (1 << (drop - 1))) & (0xFFFF << drop)).astype(np.uint16)
            add(f"voxel frames, lossy: halves -{drop} mantissa bits, shuffled", size(np.concatenate([(r >> 8).astype(np.uint8).ravel(), (r & 0xFF).astype(np.uint8).ravel(), nrm.ravel()])))
        add("voxel frames, lossy: normals 6 bits a byte", size(np.concatenate([h.ravel().view(np.uint8), (nrm >> 2).ravel()])))
        for di, (x, y, z) in enumerate(dirs):
            att = np.frombuffer(fr[1 + di], dtype=np.uint8).reshape(B, B, B)
            add("direction frames, as stored", lens[1 + di])
            add("direction frames, unfiltered (version 1)", size(att))
            prev = np.zeros_like(att)
            prev[:, :, 1:] = att[:, :, :-1]
            add("direction frames, delta along x where both emit (version 2)", size(np.where((att != 0) & (prev != 0), att - prev, att)))
            nb = np.zeros_like(att)
            src = att[tuple(slice(max(0, k), B + min(0, k)) for k in (z, y, x))]
            nb[tuple(slice(max(0, -k), B - max(0, k)) for k in (z, y, x))] = src
            add("direction frames, delta toward the direction where both emit", size(np.where((att != 0) & (nb != 0), att - nb, att)))
    for k, v in tot.items():
        print(f"{k:62s} {v:11d}")


if __name__ == "__main__":
    main()
