#!/usr/bin/env python3
"""FreeVoxel against VTK's CPU ray caster (vtkFixedPointVolumeRayCastMapper) on the same volume,
transfer function, camera and image size, timed in the same run; both scored against the
FreeVoxel reference ray caster.

usage: python tools/vtk_compare.py VOLUME --tf TF [--size 512] [--view AZ,EL] [--perspective]
       [--zoom 1] [--lod 0,2,4,8] [--runs 5] [--rounds 1] [--vtk-downsample 2,4] [--occlusion 0.0077822]
       [--out DIR]

Needs the PyPI packages vtk and numpy (e.g. in a virtual environment). The volume is handed to
VTK as the float32 NRRD that `fvtool convert` writes, so both read the same samples; the
transfer function is the one stored in the packed file (relative presets resolved). VTK's time
is the median of `runs` calls of Render() after a first one (which builds its tables); ours is
the median over `runs` whole `fvtool render X.fv` commands (open, select, read, decode, splat,
write), each a cold start (the packed file evicted from the page cache first, where the
platform has posix_fadvise; a fresh process, so an empty brick cache), with the render stage
alone beside it, and the warm-frame median of `fvtool render --repeat` (the same view again,
brick cache kept: what VTK's repeated calls measure), with `--rounds R` timed R times
alternately with VTK's calls, the ratio the median of the rounds'."""
import argparse, json, math, os, statistics, subprocess, sys, time

import numpy as np
import vtk
from vtk.util import numpy_support


# Whether a file can be evicted from the page cache here (POSIX; not on macOS or Windows).
CAN_EVICT = hasattr(os, "posix_fadvise")


def evict(path):
    """Drops `path`'s pages from the page cache (POSIX_FADV_DONTNEED: clean pages of a file
    are dropped for any user, no privilege needed), so that the next command reads it from the
    disk: a cold start. Does nothing where the platform cannot (`CAN_EVICT`)."""
    if not CAN_EVICT:
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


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


def render_vtk(dims, spacing, origin, data, tf, size, az, el, zoom, perspective, runs, sample_distance, extent, unit_spacing):
    """VTK's fixed-point ray caster on the volume `data` (x fastest) with the camera of DESIGN 8
    framed on `extent` (the full-resolution volume's (origin, size), so that a downsampled
    volume is seen from the same camera), the opacity's unit distance in `unit_spacing` (the
    full-resolution volume's smallest spacing): (first call s, the later calls' times, RGB
    floats, and a function timing n more calls, for later rounds)."""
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
    prop.SetScalarOpacityUnitDistance(tf.get("unit", 1.0) * unit_spacing)
    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(img)
    mapper.AutoAdjustSampleDistancesOff()
    mapper.SetSampleDistance(sample_distance * min_spacing)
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
    win.SetSize(size, size)
    # The orbit camera of DESIGN 8.
    eorigin, ext = extent
    centre = [o + e / 2 for o, e in zip(eorigin, ext)]
    radius = math.sqrt(sum(e * e for e in ext)) / 2
    azr, elr = math.radians(az), math.radians(el)
    toward = [math.sin(azr) * math.cos(elr), math.sin(elr), math.cos(azr) * math.cos(elr)]
    up = [-math.sin(azr) * math.sin(elr), math.cos(elr), -math.cos(azr) * math.sin(elr)]
    # Zoom 1 fits the bounding sphere to the image height (orthographic) or to the field of
    # view (perspective, the eye's distance divided by the zoom), as `fvtool render --zoom` does.
    dist = radius / math.sin(math.radians(15.0)) / (zoom if perspective else 1.0)
    cam = ren.GetActiveCamera()
    cam.SetFocalPoint(*centre)
    cam.SetPosition(*[c + t * dist for c, t in zip(centre, toward)])
    cam.SetViewUp(*up)
    cam.SetViewAngle(30.0)
    if perspective:
        cam.ParallelProjectionOff()
    else:
        cam.ParallelProjectionOn()
        cam.SetParallelScale(radius / zoom)
    ren.ResetCameraClippingRange()
    t = time.perf_counter()
    win.Render()
    vtk_first = time.perf_counter() - t
    def timed(n):
        times = []
        for _ in range(n):
            volume.Modified()
            t = time.perf_counter()
            win.Render()
            times.append(time.perf_counter() - t)
        return times

    vtk_times = timed(runs)
    grab = vtk.vtkWindowToImageFilter()
    grab.SetInput(win)
    grab.SetInputBufferTypeToRGB()
    grab.ReadFrontBufferOff()
    grab.Update()
    out = grab.GetOutput()
    w, h, _ = out.GetDimensions()
    rgb = numpy_support.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, 3)[::-1].astype(np.float32) / 255.0
    return vtk_first, vtk_times, rgb, timed


def main():
    p = argparse.ArgumentParser()
    p.add_argument("volume")
    p.add_argument("--tf", required=True)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--view", default="30,20")
    p.add_argument("--perspective", action="store_true")
    p.add_argument("--zoom", type=float, default=1.0, help="fvtool render --zoom: 1 fits the bounding sphere to the image; below 1 the volume covers fewer pixels (where coarse levels of detail are meant to serve)")
    p.add_argument("--lod", default="0,2,4,8")
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--rounds", type=int, default=1, help="warm frames: this many rounds, each timing VTK's runs then ours, one after the other; the ratio is the median of the rounds' ratios (a shared machine's speed drifts between the two)")
    p.add_argument("--sample-distance", type=float, default=1.0, help="VTK sample distance, in units of the smallest spacing")
    p.add_argument("--out", default="target/vtk_compare")
    p.add_argument("--fvtool", default="target/release/fvtool")
    p.add_argument("--classify-samples", default="2", help="fvtool pack --classify-samples: one packed file per value of this comma-separated list (e.g. 1,2)")
    p.add_argument("--occlusion", default="", help="fvtool render --occlusion: FreeVoxel rows for each value of this comma-separated list besides the default (e.g. 0.0077822, the transmittance 255/32767 at which VTK's fixed-point caster ends a ray)")
    p.add_argument("--vtk-downsample", default="", help="also VTK on the volume averaged over k^3 blocks, for each k of this comma-separated list (e.g. 2,4)")
    a = p.parse_args()
    if not (math.isfinite(a.zoom) and a.zoom > 0):
        p.error(f"--zoom {a.zoom}: must be a positive number")
    os.makedirs(a.out, exist_ok=True)
    fv = a.fvtool
    az, el = [float(x) for x in a.view.split(",")]
    view = ["--azimuth", str(az), "--elevation", str(el), "--size", str(a.size), "--zoom", str(a.zoom)] + (["--perspective"] if a.perspective else [])

    nhdr = os.path.join(a.out, "volume.nhdr")
    sh([fv, "convert", a.volume, "-o", nhdr])
    samples = [int(x) for x in a.classify_samples.split(",") if x]
    packs = {}
    for k in samples:
        packs[k] = os.path.join(a.out, f"volume-c{k}.fv")
        sh([fv, "pack", a.volume, "-o", packs[k], "--tf", a.tf, "--classify-samples", str(k)])
    tf = json.loads(sh([fv, "info", packs[samples[0]], "--json"]))["tf"]
    tf.pop("classify_samples", None)
    ref = os.path.join(a.out, "reference.pfm")
    sh([fv, "render", a.volume, "--tf", a.tf, "--method", "reference", "-o", os.path.join(a.out, "reference.png"), "--float-out", ref] + view)

    # ---- VTK
    dims, spacing, origin, data = read_nhdr(nhdr)
    az_el = (az, el)
    extent = (origin, [d * s for d, s in zip(dims, spacing)])
    vtk_first, vtk_times, rgb, vtk_timed = render_vtk(dims, spacing, origin, data, tf, a.size, *az_el, a.zoom, a.perspective, a.runs, a.sample_distance, extent, min(spacing))
    vtk_pfm = os.path.join(a.out, "vtk.pfm")
    write_pfm(vtk_pfm, rgb)
    # VTK on the volume averaged over k^3 blocks (the scalars, as a ray caster's own
    # multiresolution would be built), sampled at its own spacing: what a level of detail
    # costs a ray caster in accuracy.
    coarse = []
    for k in [int(x) for x in a.vtk_downsample.split(",") if x]:
        nd = [d // k for d in dims]
        v = data.reshape(dims[2], dims[1], dims[0])[: nd[2] * k, : nd[1] * k, : nd[0] * k]
        v = v.reshape(nd[2], k, nd[1], k, nd[0], k).mean(axis=(1, 3, 5), dtype=np.float64).astype(np.float32).ravel()
        first_k, times_k, rgb_k, _ = render_vtk(nd, [s * k for s in spacing], origin, v, tf, a.size, *az_el, a.zoom, a.perspective, a.runs, a.sample_distance, extent, min(spacing))
        pfm_k = os.path.join(a.out, f"vtk-down{k}.pfm")
        write_pfm(pfm_k, rgb_k)
        coarse.append((k, nd, statistics.median(times_k), json.loads(sh([fv, "compare", ref, pfm_k, "--json"]))))
    vtk_med = statistics.median(vtk_times)
    m = json.loads(sh([fv, "compare", ref, vtk_pfm, "--json"]))
    proj = "perspective" if a.perspective else "orthographic"
    print(f"`{os.path.basename(a.volume)}`, tf `{a.tf}`, {a.size}^2, {proj}, azimuth {az}, elevation {el}{f', zoom {a.zoom:g}' if a.zoom != 1.0 else ''}; VTK {vtk.vtkVersion.GetVTKVersion()}, sample distance {a.sample_distance}\n")
    whole_label = "whole command, cold" if CAN_EVICT else "whole command"
    print(f"| renderer | PSNR dB | FLIP | bytes read | median s (render stage) | median s ({whole_label}) | VTK / this (whole) | warm frame s | VTK / this (warm) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| VTK fixed-point ray caster (first call {vtk_first:.2f} s) | {m['psnr']:.2f} | {m['flip']:.4f} | - | {vtk_med:.3f} | - | 1.00 | {vtk_med:.3f} | 1.00 |")
    for k, nd, med, mk in coarse:
        print(f"| VTK, the volume averaged over {k}^3 blocks ({nd[0]}x{nd[1]}x{nd[2]}) | {mk['psnr']:.2f} | {mk['flip']:.4f} | - | {med:.3f} | - | {vtk_med / med:.2f} | {med:.3f} | {vtk_med / med:.2f} |")
    occlusions = [None] + [x for x in a.occlusion.split(",") if x]
    for k, lp, occ in [(k, lp, occ) for k in samples for lp in a.lod.split(",") for occ in occlusions]:
        packed = packs[k]
        tag = f"c{k}-lod{lp}" + (f"-occ{occ}" if occ else "")
        render = view + (["--occlusion", occ] if occ else [])
        stats = os.path.join(a.out, f"{tag}.json")
        pfm = os.path.join(a.out, f"{tag}.pfm")
        whole, stage = [], []
        for _ in range(a.runs):
            # A cold start: the packed file out of the page cache, a fresh process (empty
            # brick cache).
            evict(packed)
            sh([fv, "render", packed, "--lod-pixels", lp, "-o", os.path.join(a.out, f"{tag}.png"), "--float-out", pfm, "--stats-json", stats] + render)
            s = json.load(open(stats))
            whole.append(s["seconds"])
            stage.append(s["seconds_render"] + s["seconds_select"])
        m = json.loads(sh([fv, "compare", ref, pfm, "--json"]))
        ws, ss = statistics.median(whole), statistics.median(stage)
        # Warm frames: the same view again with the brick cache kept, as VTK's repeated
        # Render() calls are (the first call, which builds VTK's tables, is not counted). In
        # rounds: VTK's runs, then ours, so that both see the machine at about the same speed.
        warms, ratios, vtks = [], [], []
        for r in range(a.rounds):
            v = vtk_med if r == 0 else statistics.median(vtk_timed(a.runs))
            sh([fv, "render", packed, "--lod-pixels", lp, "-o", os.path.join(a.out, f"{tag}-warm.png"), "--repeat", str(a.runs + 1), "--stats-json", stats] + render)
            w = json.load(open(stats))["seconds_warm_frame_median"]
            warms.append(w)
            vtks.append(v)
            ratios.append(v / w)
        warm, ratio = statistics.median(warms), statistics.median(ratios)
        rounds = f" ({a.rounds} rounds: VTK {statistics.median(vtks):.3f} s, ratios {min(ratios):.2f} to {max(ratios):.2f})" if a.rounds > 1 else ""
        occ_label = f" --occlusion {occ}" if occ else ""
        print(f"| FreeVoxel .fv, {k} TF sample(s) an axis, --lod-pixels {lp}{occ_label} {s['bricks_per_level']} | {m['psnr']:.2f} | {m['flip']:.4f} | {s['bytes_read'] / 1e6:.1f} MB | {ss:.3f} | {ws:.3f} | {vtk_med / ws:.2f} | {warm:.3f}{rounds} | {ratio:.2f} |")


if __name__ == "__main__":
    main()
