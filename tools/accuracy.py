#!/usr/bin/env python3
"""Accuracy and speed of every method against the reference ray caster, for BENCHMARKS.md.

usage: tools/accuracy.py VOLUME --tf PRESET [--size N] [--runs K] [--out DIR] [--view NAME:AZ,EL ...]

For each view, renders the reference once (timed K times) and each splatting method K times,
then prints a markdown table of PSNR, SSIM and mean FLIP against the reference and the median
render time (the splat stage and the whole command, both from --stats-json)."""
import argparse, json, os, statistics, subprocess, sys

METHODS = [
    ("reference", ["--method", "reference"]),
    ("freevoxel nearest", ["--method", "freevoxel", "--directions", "nearest"]),
    ("freevoxel interpolate", ["--method", "freevoxel", "--directions", "interpolate"]),
    ("oracle (true-direction attenuation)", ["--method", "oracle"]),
    ("blend (sorted alpha blending)", ["--method", "blend"]),
    ("wboit", ["--method", "wboit"]),
]


def run(fvtool, args):
    r = subprocess.run([fvtool] + args, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"fvtool {' '.join(args)} failed:\n{r.stderr}")
    return r.stdout


def main():
    p = argparse.ArgumentParser()
    p.add_argument("volume")
    p.add_argument("--tf", required=True)
    p.add_argument("--size", default="512")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--out", default="target/accuracy")
    p.add_argument("--view", action="append", default=None, help="NAME:AZ,EL")
    p.add_argument("--extra", default="", help="more render flags, space-separated")
    p.add_argument("--fvtool", default="target/release/fvtool")
    a = p.parse_args()
    views = a.view or ["lattice-aligned:0,0", "30 degrees:30,0"]
    os.makedirs(a.out, exist_ok=True)
    print(f"volume `{a.volume}`, tf `{a.tf}`, {a.size}x{a.size}, median of {a.runs} runs\n")
    print("| view | method | PSNR dB | SSIM | FLIP | splat s | total s | total / reference |")
    print("|---|---|---|---|---|---|---|---|")
    for view in views:
        name, angles = view.split(":")
        az, el = angles.split(",")
        base = [a.volume, "--tf", a.tf, "--size", a.size, "--azimuth", az, "--elevation", el] + a.extra.split()
        ref_pfm = None
        ref_total = None
        for label, flags in METHODS:
            tag = label.split()[0] + ("-" + label.split()[1] if label.startswith("freevoxel") else "")
            png = os.path.join(a.out, f"{name.replace(' ', '_')}-{tag}.png")
            pfm = png[:-4] + ".pfm"
            stats = png[:-4] + ".json"
            render_s, total_s = [], []
            for _ in range(a.runs):
                run(a.fvtool, ["render"] + base + flags + ["-o", png, "--float-out", pfm, "--stats-json", stats])
                s = json.load(open(stats))
                render_s.append(s["seconds_render"])
                total_s.append(s["seconds"])
            rs, ts = statistics.median(render_s), statistics.median(total_s)
            if ref_pfm is None:
                ref_pfm, ref_total = pfm, ts
                print(f"| {name} | {label} | - | - | - | {rs:.3f} | {ts:.3f} | 1.00 |")
                continue
            m = json.loads(run(a.fvtool, ["compare", ref_pfm, pfm, "--json"]))
            print(f"| {name} | {label} | {m['psnr']:.2f} | {m['ssim']:.4f} | {m['flip']:.4f} | {rs:.3f} | {ts:.3f} | {ts / ref_total:.2f} |")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
