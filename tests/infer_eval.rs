//! Inference and evaluation: PFM and colour map, `infer` from a tiny checkpoint at any input size,
//! per-material RMSE on a PittsStereo tree with known predictions, dense metrics on known arrays, and
//! clear errors for bad inputs and incomplete checkpoints.

mod common;
use common::{tiny_run, tiny_with};
use tch::Device;
use xstereo::data::pitts::PittsSource;
use xstereo::draw::{colorize, finite_range, turbo};
use xstereo::eval::{dense_metrics, eval_pitts};
use xstereo::infer::Model;
use xstereo::io::{encode_pfm, parse_pfm, read_pfm, write_pfm, write_png, Image, Pfm};

#[test]
fn pfm_byte_layout_matches_a_file_written_by_hand() {
    // 2x2 grey, rows top to bottom [1, 2; 3, 4]: the file stores the bottom row first, little-endian.
    let mut hand = b"Pf\n2 2\n-1.0\n".to_vec();
    for v in [3f32, 4.0, 1.0, 2.0] {
        hand.extend_from_slice(&v.to_le_bytes());
    }
    let p = Pfm::grey(2, 2, vec![1.0, 2.0, 3.0, 4.0]);
    assert_eq!(encode_pfm(&p, false), hand);
    assert_eq!(parse_pfm(&hand).unwrap(), p);
    // Big-endian (positive scale).
    let mut big = b"Pf\n2 2\n1.0\n".to_vec();
    for v in [3f32, 4.0, 1.0, 2.0] {
        big.extend_from_slice(&v.to_be_bytes());
    }
    assert_eq!(encode_pfm(&p, true), big);
    assert_eq!(parse_pfm(&big).unwrap(), p);
}

#[test]
fn pfm_round_trips_with_one_and_three_channels_and_inf() {
    let dir = tempfile::tempdir().unwrap();
    let grey = Pfm::grey(3, 2, vec![0.5, f32::INFINITY, -2.0, 7.25, 1e-9, 3.0]);
    write_pfm(&dir.path().join("g.pfm"), &grey).unwrap();
    let back = read_pfm(&dir.path().join("g.pfm")).unwrap();
    assert_eq!(
        back.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        grey.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let colour = Pfm { w: 2, h: 1, channels: 3, data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0] };
    let bytes = encode_pfm(&colour, false);
    assert!(bytes.starts_with(b"PF\n2 1\n"));
    assert_eq!(parse_pfm(&bytes).unwrap(), colour);
    for big in [false, true] {
        assert_eq!(parse_pfm(&encode_pfm(&colour, big)).unwrap(), colour);
    }
    // The shared real ground truth parses with the expected size.
    if let Some(p) = common::shared_data("stereo_gt/mb2001_tsukuba/disp.pfm") {
        let d = read_pfm(&p).unwrap();
        assert_eq!((d.w, d.h), (384, 288));
    }
    // Malformed files are reported with the file name.
    std::fs::write(dir.path().join("bad.pfm"), b"P5\n2 2\n255\n").unwrap();
    let e = format!("{:#}", read_pfm(&dir.path().join("bad.pfm")).unwrap_err());
    assert!(e.contains("bad.pfm") && e.contains("magic"), "{e}");
    std::fs::write(dir.path().join("short.pfm"), b"Pf\n2 2\n-1.0\n\x00\x00").unwrap();
    let e = format!("{:#}", read_pfm(&dir.path().join("short.pfm")).unwrap_err());
    assert!(e.contains("short.pfm") && e.contains("bytes"), "{e}");
}

#[test]
fn colour_map_spans_its_range() {
    let lo = turbo(0.0);
    let hi = turbo(1.0);
    assert!(lo.iter().sum::<f32>() < 0.5, "turbo starts dark: {lo:?}");
    let blue = turbo(0.15);
    assert!(blue[2] > blue[0], "then blue: {blue:?}");
    assert!(hi[0] > hi[2], "turbo ends red: {hi:?}");
    for i in 0..=20 {
        let c = turbo(i as f32 / 20.0);
        assert!(c.iter().all(|v| (0.0..=1.0).contains(v)));
    }
    assert_eq!(turbo(-5.0), lo, "clamped below");
    assert_eq!(turbo(5.0), hi, "clamped above");
    let vals = [2.0f32, 4.0, f32::INFINITY, 3.0];
    let r = finite_range(&vals);
    assert_eq!(r, (2.0, 4.0), "the range ignores non-finite values");
    let img = colorize(&vals, 4, 1, r);
    let px = |i: usize| [img.data[i], img.data[4 + i], img.data[8 + i]];
    assert_eq!(px(0), lo);
    assert_eq!(px(1), hi);
    assert_eq!(px(2), [0.0, 0.0, 0.0], "no ground truth is black");
}

#[test]
fn dense_metrics_on_known_arrays() {
    let gt = [1.0f32, 2.0, 3.0, f32::INFINITY, 5.0];
    let pred = [1.5f32, 2.0, 6.0, 100.0, 3.5];
    let m = dense_metrics(&pred, &gt);
    // Errors 0.5, 0, 3, 1.5 over the 4 valid pixels.
    assert_eq!(m.valid, 4);
    assert!((m.epe - 5.0 / 4.0).abs() < 1e-9);
    assert!((m.rmse - ((0.25 + 9.0 + 2.25) / 4.0f64).sqrt()).abs() < 1e-9);
    assert!((m.bad1 - 50.0).abs() < 1e-9, "0.5 and 0 are within 1 px");
    assert!((m.bad2 - 25.0).abs() < 1e-9);
    assert!((m.bad3 - 0.0).abs() < 1e-9, "3.0 is not more than 3");
}

#[test]
fn per_material_rmse_and_mean_on_a_tree_with_known_predictions() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    std::fs::create_dir_all(root.join("lists")).unwrap();
    let col = "20170223_1639";
    std::fs::write(root.join(format!("lists/{col}.txt")), format!("{col} a 1 1 1 1\n{col} b 1 1 1 1\n")).unwrap();
    let (w, h) = (100usize, 50usize);
    for (key, kps) in
        [("a", "0.5 0.5 0.02 0\n0.2 0.4 0.05 1\n"), ("b", "0.7 0.2 0.01 0\n0.3 0.8 0.08 6\n0.31 0.8 0.06 6\n")]
    {
        let d = root.join("data").join(col);
        write_png(&d.join(format!("RGBResize/{key}_RGBResize.png")), &Image::new(3, h, w)).unwrap();
        write_png(&d.join(format!("NIRResize/{key}_NIRResize.png")), &Image::new(1, h, w)).unwrap();
        std::fs::create_dir_all(d.join("Keypoint")).unwrap();
        std::fs::write(d.join(format!("Keypoint/{key}_Keypoint.txt")), kps).unwrap();
    }
    let src = PittsSource::open(root, None, true).unwrap();
    // Known predictions: pair a is 3 px everywhere, pair b is -1 px (counted as max(0, d) = 0).
    let r =
        eval_pitts(&src, |p| Ok(Pfm::grey(w, h, vec![if p.name.ends_with("/a") { 3.0 } else { -1.0 }; w * h])), || {})
            .unwrap();
    // Ground truth in px = d * width (100): a: Common 2, Light 5; b: Common 1, Clothing 8 and 6.
    // Common: errors (3-2)=1 and (0-1)=-1 -> RMSE 1. Light: (3-5) -> 2. Clothing: 8 and 6 -> sqrt(50).
    let get = |n: &str| r.classes.iter().find(|c| c.0 == n).unwrap().clone();
    assert!((get("Common").1 - 1.0).abs() < 1e-9);
    assert_eq!(get("Common").2, 2);
    assert!((get("Light").1 - 2.0).abs() < 1e-9);
    assert!((get("Clothing").1 - 50f64.sqrt()).abs() < 1e-9);
    assert!(get("Glass").1.is_nan() && get("Glass").2 == 0);
    let mean = (1.0 + 2.0 + 50f64.sqrt()) / 3.0;
    assert!((r.mean - mean).abs() < 1e-9, "Mean over the classes with points: {} vs {mean}", r.mean);
    assert_eq!(r.pairs, 2);
    let md = xstereo::eval::material_markdown("known", &r);
    assert!(md.contains("| Common |") && md.contains("Vegetation") && md.contains("7.07"), "{md}");
}

#[test]
fn infer_from_a_tiny_checkpoint_writes_a_pfm_of_the_input_size() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let model = Model::load(&run, Device::Cpu).unwrap();
    assert!(model.checkpoint.ends_with("step-00000004"));
    // Any size works, NIR with 1 or 3 channels.
    let left = xstereo::data::procedural::scene(1, 0, 150, 70);
    let d1 = model.disparity(&left.left, &left.right).unwrap();
    assert_eq!((d1.w, d1.h, d1.data.len()), (150, 70, 150 * 70));
    assert!(
        d1.data.iter().all(|v| v.is_finite() && *v >= 0.0 && *v <= 150.0),
        "pixels of the input, within [0, width]"
    );
    let d3 = model.disparity(&left.left, &left.right.to_rgb()).unwrap();
    assert_eq!(d1.data, d3.data, "a 1-channel NIR is replicated to 3 channels");
    // Through files, as the command line does.
    let l = dir.path().join("l.png");
    let r = dir.path().join("r.png");
    write_png(&l, &left.left).unwrap();
    write_png(&r, &left.right).unwrap();
    let out = dir.path().join("d.pfm");
    let bin = env!("CARGO_BIN_EXE_xstereo");
    let o = std::process::Command::new(bin)
        .args([
            "infer",
            l.to_str().unwrap(),
            r.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--png",
            dir.path().join("d.png").to_str().unwrap(),
            "--checkpoint",
            run.to_str().unwrap(),
            "--device",
            "cpu",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let back = read_pfm(&out).unwrap();
    assert_eq!((back.w, back.h), (150, 70));
    assert!(String::from_utf8_lossy(&o.stdout).contains("disparity written to"));
    // Quiet apart from its result: no trainer log lines at the default verbosity.
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!e.contains("INFO"), "infer logged at the default verbosity: {e}");
    let png = xstereo::io::read_image(&dir.path().join("d.png")).unwrap();
    assert_eq!(png.w, 150);
    assert!(png.h > 70, "the picture carries a colour bar and its range below the map");
}

#[test]
fn infer_fails_clearly_on_bad_inputs_and_incomplete_checkpoints() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let bin = env!("CARGO_BIN_EXE_xstereo");
    let l = dir.path().join("l.png");
    let r = dir.path().join("r.png");
    write_png(&l, &Image::new(3, 40, 60)).unwrap();
    write_png(&r, &Image::new(1, 40, 50)).unwrap();
    let infer = |args: &[&str]| {
        let o = std::process::Command::new(bin).arg("infer").args(args).args(["--device", "cpu"]).output().unwrap();
        assert!(!o.status.success(), "infer {args:?} should fail");
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(!e.contains("panicked") && !e.contains("frame #"), "no panic or libtorch backtrace: {e}");
        e
    };
    let (ls, rs, rn) = (l.to_str().unwrap(), r.to_str().unwrap(), run.to_str().unwrap());
    let e = infer(&[ls, rs, "-o", "/tmp/x.pfm", "--checkpoint", rn]);
    assert!(e.contains("size mismatch") && e.contains("r.png") && e.contains("50x40"), "{e}");
    let tiny = dir.path().join("tiny.png");
    write_png(&tiny, &Image::new(3, 1, 1)).unwrap();
    let ts = tiny.to_str().unwrap();
    let e = infer(&[ts, ts, "-o", "/tmp/x.pfm", "--checkpoint", rn]);
    assert!(e.contains("tiny.png") && e.contains("1x1") && e.contains("too small"), "{e}");
    let e = infer(&[ls, "/nonexistent/right.png", "-o", "/tmp/x.pfm", "--checkpoint", rn]);
    assert!(e.contains("/nonexistent/right.png") && e.contains("does not exist"), "{e}");
    let e = infer(&[ls, ls, "-o", "/tmp/x.pfm", "--checkpoint", "/nonexistent/run"]);
    assert!(e.contains("/nonexistent/run") && e.contains("does not exist"), "{e}");
    let ck = xstereo::checkpoint::resolve(&run).unwrap();
    std::fs::remove_file(ck.join("smn.safetensors")).unwrap();
    let e = infer(&[ls, ls, "-o", "/tmp/x.pfm", "--checkpoint", ck.to_str().unwrap()]);
    assert!(e.contains("incomplete") && e.contains("smn.safetensors"), "{e}");
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let e = infer(&[ls, ls, "-o", "/tmp/x.pfm", "--checkpoint", empty.to_str().unwrap()]);
    assert!(e.contains("neither a checkpoint folder"), "{e}");
}

/// EPE of the constant `c` against the finite pixels of `gt`, computed here by hand.
fn constant_epe(gt: &Pfm, c: f64) -> f64 {
    let finite: Vec<f64> = gt.data.iter().filter(|v| v.is_finite()).map(|&v| v as f64).collect();
    finite.iter().map(|g| (c - g).abs()).sum::<f64>() / finite.len() as f64
}

/// Two procedural 64x48 pairs of `seed` (`xstereo simulate procedural`) in `dir/pairs`, and a tiny
/// trained run in `dir`: the data and checkpoint of the `eval` tests.
fn pairs_and_tiny_run(dir: &std::path::Path, seed: u64) -> (std::path::PathBuf, std::path::PathBuf) {
    let data = dir.join("pairs");
    let seed = seed.to_string();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_xstereo"))
        .args(["simulate", "procedural", "--count", "2", "--size", "64x48", "--seed", &seed, "--out"])
        .arg(&data)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (data, tiny_run(dir, tiny_with(&[])))
}

#[test]
fn eval_constant_scores_the_two_reference_constants_and_refuses_what_it_cannot() {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_xstereo");
    let run = |args: &[&str]| std::process::Command::new(bin).args(args).output().unwrap();
    let (data, ckpt) = pairs_and_tiny_run(dir.path(), 5);
    let eta = Model::load(&ckpt, Device::Cpu).unwrap().cfg.model.eta;
    for (kind, value) in [("oracle", None), ("untrained", Some(eta * 64.0))] {
        let json = dir.path().join(format!("{kind}.json"));
        let o = run(&[
            "eval",
            "--constant",
            kind,
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{kind}: {}", String::from_utf8_lossy(&o.stderr));
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let scenes = r["scenes"].as_array().unwrap();
        assert_eq!(scenes.len(), 2);
        for s in scenes {
            let gt = read_pfm(&data.join(s[0].as_str().unwrap()).join("disp.pfm")).unwrap();
            let finite: Vec<f64> = gt.data.iter().filter(|v| v.is_finite()).map(|&v| v as f64).collect();
            let mean = finite.iter().sum::<f64>() / finite.len() as f64;
            let c = value.unwrap_or(mean);
            let epe = s[1]["epe"].as_f64().unwrap();
            assert!((epe - constant_epe(&gt, c)).abs() < 1e-3, "{kind}: EPE {epe} against {}", constant_epe(&gt, c));
        }
    }
    // The oracle needs no checkpoint; the untrained constant names the one it cannot read; a constant
    // has no translation to score.
    let o =
        run(&["eval", "--constant", "oracle", "--checkpoint", "/nonexistent-ckpt", "--data", data.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (args, want) in [
        (
            vec![
                "eval",
                "--constant",
                "untrained",
                "--checkpoint",
                "/nonexistent-ckpt",
                "--data",
                data.to_str().unwrap(),
            ],
            "/nonexistent-ckpt",
        ),
        (
            vec!["eval", "--constant", "oracle", "--format", "aligned", "--data", data.to_str().unwrap()],
            "--format folder",
        ),
    ] {
        let o = run(&args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(want) && !e.contains("panicked"), "{args:?}: {e}");
    }
}

#[test]
fn ablate_with_other_rows_adds_to_the_table_of_the_same_folder() {
    use xstereo::commands::ablate::{ablate, AblateOptions};
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("pairs");
    xstereo::commands::simulate::procedural(2, 64, 48, 5, xstereo::config::Spectrum::Nir, &data, |_| {}).unwrap();
    let repo = common::repo();
    let opts = |rows: &[&str]| AblateOptions {
        base: Some(repo.join("configs/tiny.toml")),
        overlays_dir: repo.join("configs/ablations"),
        sets: vec![],
        rows: rows.iter().map(|r| r.to_string()).collect(),
        eval_data: data.clone(),
        eval_format: xstereo::config::DataFormat::Folder,
        out: dir.path().join("ablate"),
        device: Device::Cpu,
        seed: 7,
        quiet: true,
    };
    let names = |r: &[xstereo::commands::ablate::RowResult]| r.iter().map(|r| r.name.clone()).collect::<Vec<_>>();
    let first = ablate(&opts(&["stn_smn"])).unwrap();
    assert_eq!(names(&first), ["stn_smn", "const_untrained", "const_oracle"]);
    // A second run with another row keeps the first (evaluated again, with the same scores), in the
    // paper's order, in the returned rows and in the CSV.
    let second = ablate(&opts(&["only_smn"])).unwrap();
    assert_eq!(names(&second), ["only_smn", "stn_smn", "const_untrained", "const_oracle"]);
    let scores = |r: &xstereo::commands::ablate::RowResult| {
        r.values.iter().filter(|v| v.0 != "s/pair").cloned().collect::<Vec<_>>()
    };
    assert_eq!(scores(&first[0]), scores(&second[1]));
    let csv = std::fs::read_to_string(dir.path().join("ablate/ablation.csv")).unwrap();
    let csv_rows: Vec<&str> = csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).collect();
    assert_eq!(csv_rows, ["only_smn", "stn_smn", "const_untrained", "const_oracle"]);
    // A row name that matches nothing is refused.
    assert!(ablate(&opts(&["no_such_row"])).is_err());
}

#[test]
fn eval_lr_fill_scores_the_filled_maps_and_refuses_a_threshold_that_is_no_number_of_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let bin = env!("CARGO_BIN_EXE_xstereo");
    let run = |args: &[&str]| std::process::Command::new(bin).args(args).output().unwrap();
    let (data, ckpt) = pairs_and_tiny_run(dir.path(), 6);
    let json = dir.path().join("filled.json");
    let o = run(&[
        "eval",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--lr-fill",
        "1",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(r["lr_fill_px"].as_f64(), Some(1.0));
    // Each scene's EPE is that of the model's left disparity filled by `outputs::lr_fill` at 1 px.
    let model = Model::load(&ckpt, Device::Cpu).unwrap();
    for s in r["scenes"].as_array().unwrap() {
        let scene = data.join(s[0].as_str().unwrap());
        let read = |f: &str| xstereo::io::read_image(&scene.join(f)).unwrap();
        let (l, rt) = (read("left.png"), read("right.png"));
        let (d_l, d_r) = model.disparity_lr(&l, &rt).unwrap();
        let filled = xstereo::outputs::lr_fill(&d_l, &d_r, 1.0);
        let gt = read_pfm(&scene.join("disp.pfm")).unwrap();
        let want = xstereo::eval::dense_metrics(&filled.data, &gt.data).epe;
        let got = s[1]["epe"].as_f64().unwrap();
        assert!((got - want).abs() < 1e-4, "{}: EPE {got} against {want}", s[0]);
    }
    for bad in ["0", "-1", "nan", "px"] {
        let o =
            run(&["eval", "--checkpoint", ckpt.to_str().unwrap(), "--data", data.to_str().unwrap(), "--lr-fill", bad]);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains("--lr-fill") && e.contains("pixels"), "{bad}: {e}");
    }
}
