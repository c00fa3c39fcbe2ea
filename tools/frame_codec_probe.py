#!/usr/bin/env python3
"""How much smaller would a .fv file's frames compress with a filter before zstd? A probe for
issue 3's size target, not part of the format.

usage: python tools/frame_codec_probe.py FILE.fv [--level 3]

Decodes every frame of every non-empty brick (26-direction files) and recompresses it with
zstd at the given level as stored and after lossless filters: the halves split into high and
low byte planes (a shuffle), the normals' two bytes planar, a delta along x, and for direction
frames a delta against the neighbour toward the direction where both emit ("masked"). Also
two lossy ones: the halves rounded to fewer mantissa bits, the normals to fewer bits. Needs
the PyPI packages numpy and zstandard."""
import argparse, struct

import numpy as np
import zstandard as zstd


def frames(path):
    b = open(path, "rb").read()
    brick, order = struct.unpack_from("<II", b, 32)
    if order != 1:
        raise SystemExit("26-direction files only")
    idx_off, _, count = struct.unpack_from("<QQQ", b, 120)
    n_dirs = 26
    entry = 40 + 22 * n_dirs
    d = zstd.ZstdDecompressor()
    for i in range(count):
        e = idx_off + i * entry
        if b[e + 1] & 1:
            continue
        base = e + 20 + 2 * n_dirs
        out = []
        for f in range(n_dirs + 1):
            off, ln, _ = struct.unpack_from("<QIQ", b, base + 20 * f)
            out.append(d.decompress(b[off:off + ln]))
        yield brick, out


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
    for B, fr in frames(a.fv):
        n = B ** 3
        h = np.frombuffer(fr[0][:8 * n], dtype="<u2").reshape(4, B, B, B)
        nrm = np.frombuffer(fr[0][8 * n:], dtype=np.uint8).reshape(B, B, B, 2)
        hi, lo = (h >> 8).astype(np.uint8), (h & 0xFF).astype(np.uint8)
        add("voxel frames, as stored", size(fr[0]))
        add("voxel frames, halves shuffled, normals planar", size(np.concatenate([hi.ravel(), lo.ravel(), nrm[..., 0].ravel(), nrm[..., 1].ravel()])))
        for drop in (2, 4):
            r = ((h.astype(np.uint32) + (1 << (drop - 1))) & (0xFFFF << drop)).astype(np.uint16)
            add(f"voxel frames, lossy: halves -{drop} mantissa bits, shuffled", size(np.concatenate([(r >> 8).astype(np.uint8).ravel(), (r & 0xFF).astype(np.uint8).ravel(), nrm.ravel()])))
        add("voxel frames, lossy: normals 6 bits a byte", size(np.concatenate([h.ravel().view(np.uint8), (nrm >> 2).ravel()])))
        for di, (x, y, z) in enumerate(dirs):
            att = np.frombuffer(fr[1 + di], dtype=np.uint8).reshape(B, B, B)
            add("direction frames, as stored", size(att))
            prev = np.zeros_like(att)
            prev[:, :, 1:] = att[:, :, :-1]
            add("direction frames, delta along x where both emit", size(np.where((att != 0) & (prev != 0), att - prev, att)))
            nb = np.zeros_like(att)
            src = att[tuple(slice(max(0, k), B + min(0, k)) for k in (z, y, x))]
            nb[tuple(slice(max(0, -k), B - max(0, k)) for k in (z, y, x))] = src
            add("direction frames, delta toward the direction where both emit", size(np.where((att != 0) & (nb != 0), att - nb, att)))
    for k, v in tot.items():
        print(f"{k:62s} {v:11d}")


if __name__ == "__main__":
    main()
