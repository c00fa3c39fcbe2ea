#!/usr/bin/env python3
"""FreeVoxel against VTK's CPU ray caster (vtkFixedPointVolumeRayCastMapper) on the same volume,
transfer function, camera and image size, timed in the same run; both scored against the
FreeVoxel reference ray caster.

usage: python tools/vtk_compare.py VOLUME --tf TF [--size 512] [--view AZ,EL] [--perspective]
       [--lod 0,2,4,8] [--runs 5] [--out DIR]

Needs the PyPI packages vtk and numpy (e.g. in a virtual environment). The volume is handed to
VTK as the float32 NRRD that `fvtool convert` writes, so both read the same samples; the
transfer function is the one stored in the packed file (relative presets resolved). VTK's time
is the median of `runs` calls of Render() after a first one (which builds its tables); ours is
the median over `runs` whole `fvtool render X.fv` commands (open, select, read, decode, splat,
write), with the render stage alone beside it, and the warm-frame median of `fvtool render
--repeat` (the same view again, brick cache kept: what VTK's repeated calls measure)."""
import argparse, json, math, os, statistics, subprocess, sys, time

import numpy as np
import vtk
from vtk.util import numpy_support


def sh(args):
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"{' '.join(args)} failed:\n{r.stderr}")
    return r.stdout


def read_nhdr(path):
    fields = {}
    for line in open(path):
        if ":" in line and not line.startswith("#"):
            k, v = line.split(":", 1)
            fields[k.strip()] = v.strip()
    dims = [int(x) for x in fields["sizes"].split()]
    spacing = [float(x) for x in fields["spacings"].split()]
    origin = [float(x) for x in fields["space origin"].strip("()").split(",")]
    raw = os.path.join(os.path.dirname(path), fields["data file"])
    data = np.fromfile(raw, dtype="<f4")
    return dims, spacing, origin, data


def write_pfm(path, rgb):
    h, w, _ = rgb.shape
    with open(path, "wb") as f:
        f.write(f"PF\n{w} {h}\n-1.0\n".encode())
        f.write(np.ascontiguousarray(rgb[::-1].astype("<f4")).tobytes())


def main():
    p = argparse.ArgumentParser()
    p.add_argument("volume")
    p.add_argument("--tf", required=True)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--view", default="30,20")
    p.add_argument("--perspective", action="store_true")
    p.add_argument("--lod", default="0,2,4,8")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--sample-distance", type=float, default=1.0, help="VTK sample distance, in units of the smallest spacing")
    p.add_argument("--out", default="target/vtk_compare")
    p.add_argument("--fvtool", default="target/release/fvtool")
    a = p.parse_args()
    os.makedirs(a.out, exist_ok=True)
    fv = a.fvtool
    az, el = [float(x) for x in a.view.split(",")]
    view = ["--azimuth", str(az), "--elevation", str(el), "--size", str(a.size)] + (["--perspective"] if a.perspective else [])

    nhdr = os.path.join(a.out, "volume.nhdr")
    packed = os.path.join(a.out, "volume.fv")
    sh([fv, "convert", a.volume, "-o", nhdr])
    sh([fv, "pack", a.volume, "-o", packed, "--tf", a.tf])
    tf = json.loads(sh([fv, "info", packed, "--json"]))["tf"]
    ref = os.path.join(a.out, "reference.pfm")
    sh([fv, "render", a.volume, "--tf", a.tf, "--method", "reference", "-o", os.path.join(a.out, "reference.png"), "--float-out", ref] + view)

    # ---- VTK
    dims, spacing, origin, data = read_nhdr(nhdr)
    img = vtk.vtkImageData()
    img.SetDimensions(*dims)
    img.SetSpacing(*spacing)
    # FreeVoxel puts sample i at the centre of voxel i: origin + (i + 0.5) spacing.
    img.SetOrigin(*[o + 0.5 * s for o, s in zip(origin, spacing)])
    img.GetPointData().SetScalars(numpy_support.numpy_to_vtk(data, deep=True, array_type=vtk.VTK_FLOAT))
    colour = vtk.vtkColorTransferFunction()
    for x, r, g, b in tf["colour"]:
        colour.AddRGBPoint(x, r, g, b)
    opacity = vtk.vtkPiecewiseFunction()
    for x, o in tf["opacity"]:
        opacity.AddPoint(x, o)
    prop = vtk.vtkVolumeProperty()
    prop.SetColor(colour)
    prop.SetScalarOpacity(opacity)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOff()
    min_spacing = min(spacing)
    prop.SetScalarOpacityUnitDistance(tf.get("unit", 1.0) * min_spacing)
    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(img)
    mapper.AutoAdjustSampleDistancesOff()
    mapper.SetSampleDistance(a.sample_distance * min_spacing)
    mapper.SetImageSampleDistance(1.0)
    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)
    ren = vtk.vtkRenderer()
    ren.AddVolume(volume)
    ren.SetBackground(0, 0, 0)
    win = vtk.vtkRenderWindow()
    win.SetOffScreenRendering(1)
    win.AddRenderer(ren)
    win.SetSize(a.size, a.size)
    # The orbit camera of DESIGN 8.
    ext = [d * s for d, s in zip(dims, spacing)]
    centre = [o + e / 2 for o, e in zip(origin, ext)]
    radius = math.sqrt(sum(e * e for e in ext)) / 2
    azr, elr = math.radians(az), math.radians(el)
    toward = [math.sin(azr) * math.cos(elr), math.sin(elr), math.cos(azr) * math.cos(elr)]
    up = [-math.sin(azr) * math.sin(elr), math.cos(elr), -math.cos(azr) * math.sin(elr)]
    dist = radius / math.sin(math.radians(15.0))
    cam = ren.GetActiveCamera()
    cam.SetFocalPoint(*centre)
    cam.SetPosition(*[c + t * dist for c, t in zip(centre, toward)])
    cam.SetViewUp(*up)
    cam.SetViewAngle(30.0)
    if a.perspective:
        cam.ParallelProjectionOff()
    else:
        cam.ParallelProjectionOn()
        cam.SetParallelScale(radius)
    ren.ResetCameraClippingRange()
    t = time.perf_counter()
    win.Render()
    vtk_first = time.perf_counter() - t
    vtk_times = []
    for _ in range(a.runs):
        volume.Modified()
        t = time.perf_counter()
        win.Render()
        vtk_times.append(time.perf_counter() - t)
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    grab.Update()
    out = grab.GetOutput()
    w, h, _ = out.GetDimensions()
    rgb = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, 3)[::-1].astype(np.float32) / 255.0
    vtk_pfm = os.path.join(a.out, "vtk.pfm")
    write_pfm(vtk_pfm, rgb)
    vtk_med = statistics.median(vtk_times)
    m = json.loads(sh([fv, "compare", ref, vtk_pfm, "--json"]))
    proj = "perspective" if a.perspective else "orthographic"
    print(f"`{os.path.basename(a.volume)}`, tf `{a.tf}`, {a.size}^2, {proj}, azimuth {az}, elevation {el}; VTK {vtk.vtkVersion.GetVTKVersion()}, sample distance {a.sample_distance}\n")
    print("| renderer | PSNR dB | FLIP | bytes read | median s (render stage) | median s (whole command) | VTK / this (whole) | warm frame s | VTK / this (warm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| VTK fixed-point ray caster (first call {vtk_first:.2f} s) | {m['psnr']:.2f} | {m['flip']:.4f} | - | {vtk_med:.3f} | - | 1.00 | {vtk_med:.3f} | 1.00 |")
    for lp in a.lod.split(","):
        stats = os.path.join(a.out, f"lod{lp}.json")
        pfm = os.path.join(a.out, f"lod{lp}.pfm")
        whole, stage = [], []
        for _ in range(a.runs):
            sh([fv, "render", packed, "--lod-pixels", lp, "-o", os.path.join(a.out, f"lod{lp}.png"), "--float-out", pfm, "--stats-json", stats] + view)
            s = json.load(open(stats))
            whole.append(s["seconds"])
            stage.append(s["seconds_render"] + s["seconds_select"])
        m = json.loads(sh([fv, "compare", ref, pfm, "--json"]))
        ws, ss = statistics.median(whole), statistics.median(stage)
        # Warm frames: the same view again with the brick cache kept, as VTK's repeated
        # Render() calls are (the first call, which builds VTK's tables, is not counted).
        sh([fv, "render", packed, "--lod-pixels", lp, "-o", os.path.join(a.out, f"lod{lp}-warm.png"), "--repeat", str(a.runs + 1), "--stats-json", stats] + view)
        warm = json.load(open(stats))["seconds_warm_frame_median"]
        print(f"| FreeVoxel .fv, --lod-pixels {lp} {s['bricks_per_level']} | {m['psnr']:.2f} | {m['flip']:.4f} | {s['bytes_read'] / 1e6:.1f} MB | {ss:.3f} | {ws:.3f} | {vtk_med / ws:.2f} | {warm:.3f} | {vtk_med / warm:.2f} |")


if __name__ == "__main__":
    main()
