#!/usr/bin/env python3
"""Chart of VTK's warm-frame time over FreeVoxel's, per view, from tables of tools/vtk_compare.py.

usage: python tools/vtk_ratio_chart.py TABLES.md --out CHART.png

TABLES.md holds sections headed `## VOLUME SIZE ortho|persp AZ,EL`, each with the markdown table
vtk_compare.py prints (bench/runs/2026-12-22-history/docs-bench/issue4/vtk-2026-12-15-session13.md is one). The chart has one
panel per image size: azimuth across, VTK / FreeVoxel (level 0, warm frames) up, a line per
volume and projection, and the line at 1 where the two are equally fast. Needs matplotlib.
"""
import argparse
import re
import sys


def parse(path):
    """{(volume, size, projection): {azimuth: ratio}} from the sections' level-0 rows."""
    out = {}
    key = None
    for line in open(path):
        m = re.match(r"## (\S+) (\d+) (ortho|persp) (-?[\d.]+),(-?[\d.]+)", line)
        if m:
            key = (m.group(1), int(m.group(2)), m.group(3), float(m.group(4)))
            continue
        if key and line.startswith("| FreeVoxel") and "--lod-pixels 0 " in line:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            vol, size, proj, az = key
            out.setdefault((vol, size, proj), {})[az] = float(cells[-1])
            key = None
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tables")
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    try:
        data = parse(a.tables)
    except OSError as e:
        sys.exit(f"{a.tables}: cannot read: {e.strerror}")
    if not data:
        sys.exit(f"{a.tables}: no level-0 rows under '## VOLUME SIZE ortho|persp AZ,EL' headings")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({k[1] for k in data})
    fig, axes = plt.subplots(1, len(sizes), figsize=(5.5 * len(sizes), 4.2), squeeze=False, sharey=True)
    for ax, size in zip(axes[0], sizes):
        for (vol, s, proj), pts in sorted(data.items()):
            if s != size:
                continue
            az = sorted(pts)
            ax.plot(az, [pts[x] for x in az], marker="o", linestyle="-" if proj == "ortho" else "--", label=f"{vol} {proj}")
        ax.axhline(1.0, color="black", linewidth=1)
        ax.set_title(f"{size}^2, elevation 20")
        ax.set_xlabel("azimuth (degrees)")
        ax.set_xticks([0, 30, 60, 90])
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("VTK time / FreeVoxel time (warm, level 0)")
    axes[0][-1].legend(loc="upper right", fontsize=8)
    fig.suptitle("Above 1: FreeVoxel faster than VTK's fixed-point ray caster")
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
