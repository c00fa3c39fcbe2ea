#!/usr/bin/env python3
"""Chart of PSNR against warm-frame time, VTK's point beside FreeVoxel's levels of detail, from
tables of tools/vtk_compare.py.

usage: python tools/vtk_lod_chart.py TABLES.md --out CHART.png

TABLES.md holds sections headed `## TITLE`, each with the markdown table vtk_compare.py prints
(bench/runs/2026-12-22-history/docs-bench/issue4/vtk-2026-12-22-session19-zoom.md is one). The chart has a panel per section:
warm-frame seconds across (log scale), PSNR against the reference up, VTK's fixed-point ray
caster as a star, FreeVoxel's `--lod-pixels` settings as a line of points labelled by setting,
and the band 1 dB below level 0's PSNR shaded (the LOD target's accuracy condition). Needs
matplotlib.
"""
import argparse
import re
import sys


def cells(line):
    return [c.strip() for c in line.strip().strip("|").split("|")]


def parse(path):
    """[(title, vtk (seconds, psnr) or None, [(lod, seconds, psnr)])] in the file's order."""
    out = []
    for line in open(path):
        if line.startswith("## "):
            out.append((line[3:].strip(), None, []))
            continue
        if not out or not line.startswith("| "):
            continue
        title, vtk, rows = out[-1]
        c = cells(line)
        if len(c) < 9:
            continue
        # The warm-frame column: the time before any "(3 rounds: ...)" remark.
        warm = re.match(r"[\d.]+", c[7])
        if not warm:
            continue
        seconds, psnr = float(warm.group(0)), float(c[1])
        if c[0].startswith("VTK fixed-point"):
            out[-1] = (title, (seconds, psnr), rows)
        elif c[0].startswith("FreeVoxel"):
            m = re.search(r"--lod-pixels (\S+)", c[0])
            rows.append((m.group(1) if m else "?", seconds, psnr))
    return [s for s in out if s[2]]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tables")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    try:
        sections = parse(a.tables)
    except OSError as e:
        sys.exit(f"{a.tables}: cannot read: {e.strerror}")
    if not sections:
        sys.exit(f"{a.tables}: no FreeVoxel rows under '## TITLE' headings")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(sections))
    rows = (len(sections) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.8 * rows), squeeze=False)
    for ax, (title, vtk, fv) in zip(axes.flat, sections):
        level0 = [p for lod, s, p in fv if float(lod) == 0.0]
        if level0:
            ax.axhspan(level0[0] - 1.0, level0[0], color="tab:green", alpha=0.12, label="within 1 dB of level 0")
        ax.plot([s for _, s, _ in fv], [p for _, _, p in fv], "o-", color="tab:blue", label="FreeVoxel, --lod-pixels")
        for lod, s, p in fv:
            ax.annotate(lod, (s, p), textcoords="offset points", xytext=(5, 4), fontsize=8)
        if vtk:
            ax.plot([vtk[0]], [vtk[1]], "*", color="tab:red", markersize=12, label="VTK fixed-point")
        ax.set_xscale("log")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("warm frame, s")
        ax.set_ylabel("PSNR against the reference, dB")
        ax.grid(True, which="both", alpha=0.3)
    for ax in list(axes.flat)[len(sections):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}: {len(sections)} panels")


if __name__ == "__main__":
    main()
