#!/usr/bin/env python3
"""Signed error images of renders against a reference, side by side, for BENCHMARKS.md.

usage: tools/error_images.py REF.pfm LABEL=IMAGE.pfm [LABEL=IMAGE.pfm ...] --out PANEL.png
           [--scale 0.1] [--bright 0.6]

The panel shows the reference, then each image's error (image - reference, mean of the three
channels): red where it is brighter than the reference, blue where darker, full colour at
+-scale. Prints, per image, the mean signed error over all pixels and over the pixels whose
reference is brighter than --bright (a bias there is what the eye sees). Needs numpy and
Pillow (the VTK virtual environment of tools/vtk_compare.py has both)."""
import argparse

import numpy as np
from PIL import Image, ImageDraw


def read_pfm(path):
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"PF", b"Pf"):
            raise SystemExit(f"{path}: not a PFM file")
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    channels = 3 if kind == b"PF" else 1
    if data.size != w * h * channels:
        raise SystemExit(f"{path}: {data.size} values, the header says {w}x{h}x{channels}")
    # PFM rows run bottom to top.
    return data.reshape(h, w, channels)[::-1]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("reference")
    p.add_argument("images", nargs="+", help="LABEL=IMAGE.pfm")
    p.add_argument("--out", required=True)
    p.add_argument("--scale", type=float, default=0.1)
    p.add_argument("--bright", type=float, default=0.6)
    a = p.parse_args()
    ref = read_pfm(a.reference)
    lum = ref.mean(axis=2)
    bright = lum > a.bright
    panels = [("reference", (np.clip(ref, 0, 1) ** (1 / 2.2) * 255).astype(np.uint8))]
    for item in a.images:
        label, _, path = item.partition("=")
        img = read_pfm(path)
        if img.shape != ref.shape:
            raise SystemExit(f"{path}: {img.shape[1]}x{img.shape[0]}, the reference is {ref.shape[1]}x{ref.shape[0]}")
        e = (img - ref).mean(axis=2)
        print(f"{label}: mean signed error {e.mean():+.5f}, on the {int(bright.sum())} pixels brighter than {a.bright}: {e[bright].mean():+.4f}")
        t = np.clip(e / a.scale, -1, 1)
        rgb = np.stack([1 - np.maximum(-t, 0), 1 - np.abs(t), 1 - np.maximum(t, 0)], axis=2)
        panels.append((f"{label} - reference (+-{a.scale})", (rgb * 255).astype(np.uint8)))
    h, w = ref.shape[:2]
    out = Image.new("RGB", (w * len(panels), h + 20), "white")
    draw = ImageDraw.Draw(out)
    for k, (label, px) in enumerate(panels):
        out.paste(Image.fromarray(px, "RGB"), (k * w, 20))
        draw.text((k * w + 4, 4), label, fill="black")
    out.save(a.out)


if __name__ == "__main__":
    main()
