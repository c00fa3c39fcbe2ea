//! The command line as a user meets it: the demo, renders, compare, and clear errors with a
//! non-zero exit and no output file for bad input.

use crate::util::data_file;
use std::path::Path;
use std::process::{Command, Output};

fn fvtool(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fvtool")).args(args).output().expect("run fvtool")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).to_string()
}

/// Fails the test unless `args` exit non-zero, say `needle` on stderr, and leave no `out`.
fn fails_with(args: &[&str], needle: &str, out: &Path) {
    let o = fvtool(args);
    assert!(!o.status.success(), "{args:?} succeeded");
    let e = stderr(&o);
    assert!(e.contains(needle), "{args:?}: stderr lacks {needle:?}:\n{e}");
    assert!(!e.contains("panicked"), "{args:?} panicked:\n{e}");
    assert!(!out.exists(), "{args:?} left {}", out.display());
}

#[test]
fn demo_writes_a_png_of_the_shipped_volume() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo.png");
    let o = fvtool(&["demo", "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let img = image::open(&out).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (512, 512));
    let lit = img.pixels().filter(|p| p.0.iter().any(|&c| c > 40)).count();
    assert!(lit > 5000, "only {lit} pixels show anything");
}

#[test]
fn render_compare_and_float_output() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let input = data_file("neghip_64x64x64_uint8.raw");
    let input = input.to_str().unwrap();
    let common = ["--dims", "64x64x64", "--dtype", "u8", "--tf", "ramp", "--size", "96", "--azimuth", "20", "--elevation", "-10"];
    let run = |extra: &[&str]| {
        let mut a = vec!["render", input];
        a.extend_from_slice(&common);
        a.extend_from_slice(extra);
        let o = fvtool(&a);
        assert!(o.status.success(), "{a:?}: {}", stderr(&o));
    };
    run(&["-o", &p("fv.png"), "--float-out", &p("fv.pfm"), "--stats-json", &p("stats.json")]);
    run(&["-o", &p("ref.png"), "--float-out", &p("ref.exr"), "--method", "reference"]);
    run(&["-o", &p("blend.png"), "--method", "blend"]);
    run(&["-o", &p("wboit.png"), "--method", "wboit"]);
    run(&["-o", &p("oracle.png"), "--method", "oracle", "--light", "30,40,1,0.9,0.8"]);
    let o = fvtool(&["compare", &p("ref.exr"), &p("fv.pfm"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in ["rmse", "psnr", "ssim", "flip"] {
        assert!(m[k].is_number(), "{k} missing in {m}");
    }
    assert!(m["psnr"].as_f64().unwrap() > 25.0, "{m}");
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("stats.json")).unwrap()).unwrap();
    assert!(stats["seconds"].as_f64().unwrap() > 0.0 && stats["peak_rss_bytes"].as_u64().unwrap() > 0);
}

#[test]
fn bad_input_gives_clear_errors_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.png");
    let o = out.to_str().unwrap();
    let raw = data_file("neghip_64x64x64_uint8.raw");
    let raw = raw.to_str().unwrap();
    fails_with(&["render", "/no/such/file.nrrd", "-o", o], "No such file", &out);
    let nodir = dir.path().join("missing/out.png");
    fails_with(&["render", raw, "--dims", "64x64x64", "--dtype", "u8", "-o", nodir.to_str().unwrap()], "does not exist", &nodir);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x65", "--dtype", "u8"], "header implies", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x63", "--dtype", "u8"], "holds", &out);
    fails_with(&["render", raw, "-o", o], "unknown volume format", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--tf", "bone-ish"], "unknown transfer-function preset", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--size", "0"], "--size", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x0x64", "--dtype", "u8"], "--dims", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--method", "magic"], "invalid value", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--light", "10,abc"], "not a number", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--grid-cells", "0"], "--grid-cells", &out);
    // A view angle that is not a number (it once rendered a black image).
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--azimuth", "inf"], "--azimuth", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--elevation", "NaN"], "--elevation", &out);
    // The faces emission is the oracle's diagnostic; a misspelt emission is named.
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--emission", "faces"], "--method oracle", &out);
    fails_with(&["render", raw, "-o", o, "--dims", "64x64x64", "--dtype", "u8", "--emission", "chords"], "invalid value", &out);
    // A truncated copy of a real file.
    let cut = dir.path().join("cut.nii.gz");
    let bytes = std::fs::read(data_file("bonsai.nii.gz")).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    fails_with(&["render", cut.to_str().unwrap(), "-o", o], "cut.nii.gz", &out);
    // NaN in a float volume.
    let nan = dir.path().join("nan.raw");
    let mut v = vec![0.25f32; 8];
    v[5] = f32::NAN;
    std::fs::write(&nan, v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
    fails_with(&["render", nan.to_str().unwrap(), "-o", o, "--dims", "2x2x2", "--dtype", "f32"], "NaN", &out);
    // An unsupported NRRD field.
    let nrrd = dir.path().join("u.nrrd");
    std::fs::write(&nrrd, b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 2 2 2\nencoding: hex\n\n").unwrap();
    fails_with(&["render", nrrd.to_str().unwrap(), "-o", o], "encoding", &out);
    // Images of different sizes.
    fails_with(&["compare", "/no/a.png", "/no/b.png"], "a.png", &out);
    // Charts drawn again: from a folder without a run, from a damaged results file, and with
    // flags that would be ignored. No chart is written.
    let run = dir.path().join("run");
    std::fs::create_dir(&run).unwrap();
    let r = run.to_str().unwrap();
    let chart = run.join("pareto_x.png");
    fails_with(&["bench", "--replot", "-o", r], "results.csv", &chart);
    let head = "dataset,view,variant,knob,value,seconds,bytes_read,bricks,blocks,rmse,psnr,ssim,flip";
    std::fs::write(run.join("results.csv"), format!("{head}\nx,lattice,oracle,-,0,fast,0,0,0,0.1,20,0.9,0.1\n")).unwrap();
    std::fs::write(run.join("sources.csv"), "dataset,view,total,total_interpolate,reconstruction,angular,angular_refined,quantisation_u8,quantisation_u16,lod_pixels,lod\n").unwrap();
    fails_with(&["bench", "--replot", "-o", r], "line 2: seconds \"fast\" is not a number", &chart);
    fails_with(&["bench", "--replot", "--quick", "-o", r], "--quick would be ignored", &chart);
}

#[test]
fn pack_info_verify_and_synth() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let o = fvtool(&["synth", "shells", "--size", "24", "-o", &p("shells.nhdr")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = fvtool(&["pack", &p("shells.nhdr"), "-o", &p("s.fv"), "--tf", "ramp", "--brick", "8", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["voxels"], 24 * 24 * 24);
    let o = fvtool(&["pack", "--synthetic", "shells:24", "-o", &p("t.fv"), "--tf", "ramp", "--brick", "8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // The NRRD round trip through float32 and the synthetic source give the same file.
    assert_eq!(std::fs::read(p("s.fv")).unwrap(), std::fs::read(p("t.fv")).unwrap());
    let o = fvtool(&["info", &p("s.fv"), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    for k in ["dims", "levels", "bricks", "file_bytes", "bytes_per_voxel"] {
        assert!(!info[k].is_null(), "info lacks {k}: {info}");
    }
    assert_eq!(info["levels"], 3);
    let o = fvtool(&["verify", &p("s.fv")]);
    assert!(o.status.success(), "{}", stderr(&o));
    // A flipped byte in a frame: verify fails and names the brick.
    let mut b = std::fs::read(p("s.fv")).unwrap();
    b[300] ^= 0xff;
    std::fs::write(p("bad.fv"), &b).unwrap();
    let o = fvtool(&["verify", &p("bad.fv")]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("brick"), "{}", stderr(&o));
    // Bad input to pack leaves no output.
    fails_with(&["pack", "--synthetic", "cubes:8", "-o", &p("x.fv"), "--tf", "ramp"], "unknown kind", Path::new(&p("x.fv")));
    fails_with(&["pack", "--synthetic", "shells:8", "-o", &p("x.fv"), "--tf", "ramp", "--brick", "12"], "brick size", Path::new(&p("x.fv")));
    // info of a source volume describes it; of a damaged .fv file, refuses it.
    let src = info_json(&p("shells.nhdr"));
    assert_eq!((src["format"].as_str(), src["dims"].clone()), (Some("nrrd"), serde_json::json!([24, 24, 24])), "{src}");
    std::fs::write(p("bad.fv"), b"FVOX not really").unwrap();
    fails_with(&["info", &p("bad.fv")], "bad.fv", Path::new(&p("x.fv")));
    // A denser direction set: said by info, rendered by the stored lookup, refused out of range.
    let o = fvtool(&["pack", "--synthetic", "shells:24", "-o", &p("d.fv"), "--tf", "ramp", "--brick", "8", "--direction-order", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = fvtool(&["info", &p("d.fv"), "--json"]);
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((info["directions"].as_u64(), info["direction_order"].as_u64()), (Some(98), Some(2)), "{info}");
    let o = fvtool(&["render", &p("d.fv"), "--directions", "interpolate", "--azimuth", "26.565", "--size", "48", "-o", &p("d.png")]);
    assert!(o.status.success() && Path::new(&p("d.png")).exists(), "{}", stderr(&o));
    fails_with(&["pack", "--synthetic", "shells:8", "-o", &p("x.fv"), "--tf", "ramp", "--direction-order", "5"], "direction-order", Path::new(&p("x.fv")));
    // The classification: said by info, another file at the centres only, refused out of range
    // and when rendering a file (it was fixed at pack time).
    assert_eq!(info_json(&p("s.fv"))["classify_samples"], 2);
    let o = fvtool(&["pack", "--synthetic", "shells:24", "-o", &p("c.fv"), "--tf", "ramp", "--brick", "8", "--classify-samples", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(info_json(&p("c.fv"))["classify_samples"], 1);
    assert_ne!(std::fs::read(p("s.fv")).unwrap(), std::fs::read(p("c.fv")).unwrap());
    fails_with(&["pack", "--synthetic", "shells:8", "-o", &p("x.fv"), "--tf", "ramp", "--classify-samples", "5"], "classify-samples", Path::new(&p("x.fv")));
    fails_with(&["pack", "--synthetic", "shells:8", "-o", &p("x.fv"), "--tf", "ramp", "--classify-samples", "0"], "classify-samples", Path::new(&p("x.fv")));
    fails_with(&["render", &p("s.fv"), "-o", &p("y.png"), "--classify-samples", "1"], "classified when it was packed", Path::new(&p("y.png")));
}

fn info_json(file: &str) -> serde_json::Value {
    let o = fvtool(&["info", file, "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    serde_json::from_slice(&o.stdout).unwrap()
}

#[test]
fn partial_renders_composite_to_the_single_process_image() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let o = fvtool(&["pack", "--synthetic", "blobs:40", "-o", &p("b.fv"), "--tf", "ramp", "--brick", "8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let view = ["--size", "80x64", "--azimuth", "25", "--elevation", "15", "--perspective", "--lod-pixels", "1.5", "--light", "30,40"];
    let render = |extra: &[&str]| {
        let mut a = vec!["render", p("b.fv").leak() as &str];
        a.extend_from_slice(&view);
        a.extend_from_slice(extra);
        let o = fvtool(&a);
        assert!(o.status.success(), "{a:?}: {}", stderr(&o));
    };
    render(&["-o", &p("whole.png")]);
    for r in 0..3 {
        render(&["-o", &p(&format!("part{r}.fvp")), "--part", &format!("{r}/3")]);
    }
    let o = fvtool(&["composite", &p("part2.fvp"), &p("part0.fvp"), &p("part1.fvp"), "-o", &p("sum.png")]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(std::fs::read(p("whole.png")).unwrap(), std::fs::read(p("sum.png")).unwrap(), "the composite differs from the single-process image");
    // A partial of another view, a missing rank, a repeated rank, a damaged file: refused.
    render(&["-o", &p("other1.fvp"), "--part", "1/3", "--zoom", "1.1"]);
    let out = p("bad.png");
    fails_with(&["composite", &p("part0.fvp"), &p("other1.fvp"), &p("part2.fvp"), "-o", &out], "job key", Path::new(&out));
    fails_with(&["composite", &p("part0.fvp"), &p("part2.fvp"), "-o", &out], "[1] of 3 missing", Path::new(&out));
    fails_with(&["composite", &p("part0.fvp"), &p("part0.fvp"), &p("part1.fvp"), &p("part2.fvp"), "-o", &out], "again", Path::new(&out));
    let mut bytes = std::fs::read(p("part1.fvp")).unwrap();
    bytes[100] ^= 1;
    std::fs::write(p("damaged.fvp"), &bytes).unwrap();
    fails_with(&["composite", &p("part0.fvp"), &p("damaged.fvp"), &p("part2.fvp"), "-o", &out], "checksum", Path::new(&out));
    fails_with(&["composite", &p("whole.png"), "-o", &out], "not a FreeVoxel partial", Path::new(&out));
    let fvp = p("x.fvp");
    fails_with(&["render", &p("b.fv"), "-o", &fvp, "--part", "3/3"], "out of range", Path::new(&fvp));
    fails_with(&["render", &p("b.fv"), "-o", &fvp, "--part", "0/2", "--orbit", "4"], "--orbit", Path::new(&fvp));
}

#[test]
fn balance_writes_the_figure_8_table_csv_and_chart() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let o = fvtool(&["pack", "--synthetic", "blobs:48", "-o", &p("b.fv"), "--tf", "ramp", "--brick", "8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = fvtool(&["balance", &p("b.fv"), "--ranks", "2,4,8", "--views", "12", "--size", "128", "-o", &p("fig")]);
    assert!(o.status.success(), "{}", stderr(&o));
    let csv = std::fs::read_to_string(p("fig/balance.csv")).unwrap();
    // A row per view, distribution and rank count.
    assert_eq!(csv.lines().count(), 1 + 12 * 2 * 3);
    // Speedup never exceeds the rank count and is at least 1.
    for line in csv.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let (r, s): (f64, f64) = (f[4].parse().unwrap(), f[10].parse().unwrap());
        assert!((1.0..=r + 1e-9).contains(&s), "{line}");
    }
    assert!(image::open(p("fig/balance.png")).is_ok());
    assert!(std::fs::read_to_string(p("fig/balance.md")).unwrap().contains("| 8 |"));
}

#[test]
fn repeat_renders_one_view_warm_and_writes_the_last_frame() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let o = fvtool(&["pack", "--synthetic", "shells:24", "-o", &p("s.fv"), "--tf", "ramp", "--brick", "8"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let view = ["--size", "48", "--azimuth", "31", "--elevation", "17"];
    let fv = p("s.fv");
    let run = |extra: &[&str]| {
        let mut a = vec!["render", fv.as_str()];
        a.extend(view.iter().chain(extra));
        let o = fvtool(&a);
        assert!(o.status.success(), "{a:?}: {}", stderr(&o));
    };
    run(&["-o", &p("once.png")]);
    run(&["-o", &p("again.png"), "--repeat", "3", "--stats-json", &p("st.json")]);
    // The warm frames are the same image, and only the last is written.
    assert_eq!(std::fs::read(p("once.png")).unwrap(), std::fs::read(p("again.png")).unwrap());
    let st: serde_json::Value = serde_json::from_slice(&std::fs::read(p("st.json")).unwrap()).unwrap();
    assert_eq!(st["frames"], 3);
    assert!(st["seconds_warm_frame_median"].as_f64().unwrap() > 0.0);
    let entries = std::fs::read_dir(dir.path()).unwrap().count();
    assert_eq!(entries, 4, "s.fv, once.png, again.png, st.json and nothing else");
    let out = p("bad.png");
    fails_with(&["render", &p("s.fv"), "-o", &out, "--repeat", "0"], "--repeat 0", Path::new(&out));
    fails_with(&["render", &p("s.fv"), "-o", &out, "--repeat", "2", "--orbit", "3"], "does not combine with --orbit", Path::new(&out));
    let input = data_file("neghip_64x64x64_uint8.raw");
    fails_with(&["render", input.to_str().unwrap(), "--dims", "64x64x64", "--dtype", "u8", "--tf", "ramp", "-o", &out, "--repeat", "2"], "--repeat renders .fv files", Path::new(&out));
}

/// `docs/cli.md` as `--help` gives it, command by command (`FV_BLESS=1 cargo test` writes it).
fn cli_reference() -> String {
    let help = |args: &[&str]| {
        let o = fvtool(args);
        assert!(o.status.success(), "{args:?}");
        String::from_utf8(o.stdout).unwrap().trim_end().to_string()
    };
    let mut doc = String::from(
        "# `fvtool` command-line reference\n\nEvery subcommand's `--help`, as the current build prints it (a test checks that this page\nand the program agree; `FV_BLESS=1 cargo test --release the_cli_reference` rewrites it).\n",
    );
    doc += &format!("\n## `fvtool`\n\n```text\n{}\n```\n", help(&["--help"]));
    for sub in ["demo", "render", "pack", "info", "verify", "compare", "composite", "bench", "balance", "synth", "convert"] {
        doc += &format!("\n## `fvtool {sub}`\n\n```text\n{}\n```\n", help(&[sub, "--help"]));
    }
    doc
}

#[test]
fn the_cli_reference_is_what_help_prints() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/cli.md");
    let want = cli_reference();
    if std::env::var_os("FV_BLESS").is_some() {
        std::fs::write(&path, &want).unwrap();
    }
    let have = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(have == want, "docs/cli.md differs from --help: run FV_BLESS=1 cargo test --release the_cli_reference");
}
