//! The command line: every subcommand has --help, global flags go before or after the subcommand,
//! and config errors reach the user with the key's name and no panic.

use std::process::Command;

fn xstereo(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_xstereo")).args(args).output().unwrap()
}

#[test]
fn every_subcommand_has_help() {
    for sub in ["train", "infer", "eval", "ablate", "simulate", "summary", "bench"] {
        let o = xstereo(&[sub, "--help"]);
        assert!(o.status.success(), "{sub} --help");
        let text = String::from_utf8_lossy(&o.stdout);
        assert!(text.contains("Usage: xstereo"), "{sub}: {text}");
        assert!(text.contains("--device"), "{sub}: global flags are listed");
    }
    let o = xstereo(&["simulate", "procedural", "--help"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("--count"));
}

#[test]
fn global_flags_before_or_after_the_subcommand() {
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");
    for args in [
        vec!["--device", "cpu", "--threads", "1", "summary", "--config", cfg, "--no-shapes"],
        vec!["summary", "--config", cfg, "--no-shapes", "--device", "cpu", "--threads", "1", "-v"],
    ] {
        let o = xstereo(&args);
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        assert!(String::from_utf8_lossy(&o.stdout).contains("total"));
    }
}

#[test]
fn config_errors_name_the_key_without_a_panic() {
    let o = xstereo(&["summary", "--set", "train.lrr=1"]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("lrr") && !e.contains("panicked"), "{e}");
    // Flags are typed: a bad value is refused before anything runs, naming the accepted ones.
    for (args, want) in [
        (&["train", "--format", "zip", "--out", "/tmp/xstereo-cli-never"][..], "folder"),
        (&["bench", "--what", "speed"][..], "losses"),
        (&["eval", "--data", "/tmp", "--format", "kitti"][..], "aligned"),
        (&["simulate", "procedural", "--size", "12", "--out", "/tmp/xstereo-cli-never"][..], "WxH"),
        (
            &["simulate", "aligned", "--data", "/nonexistent-pairs", "--out", "/tmp/xstereo-cli-never"][..],
            "/nonexistent-pairs",
        ),
    ] {
        let o = xstereo(args);
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(want) && !e.contains("panicked"), "{args:?}: {e}");
    }
    let o = xstereo(&["summary", "--config", "/nonexistent.toml"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("/nonexistent.toml"), "{e}");
    // summary builds on the CPU whatever the device; commands that use one report a bad one.
    let o =
        xstereo(&["--device", "tpu", "summary", "--config", concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = xstereo(&[
        "train",
        "--config",
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml"),
        "--device",
        "tpu",
        "--out",
        "/tmp/xstereo-cli-test-never",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("tpu"), "{e}");
}

#[test]
fn simulate_procedural_writes_the_folder_layout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("proc");
    let o = xstereo(&[
        "simulate",
        "procedural",
        "--count",
        "2",
        "--size",
        "96x64",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for s in ["proc_3_00000", "proc_3_00001"] {
        for f in ["left.png", "right.png", "disp.pfm", "meta.json"] {
            assert!(out.join(s).join(f).exists(), "{s}/{f}");
        }
    }
    let d = xstereo::io::read_pfm(&out.join("proc_3_00001/disp.pfm")).unwrap();
    assert_eq!((d.w, d.h), (96, 64));
    let expect = xstereo::data::procedural::scene(3, 1, 96, 64);
    assert_eq!(d.data, expect.disp.unwrap().data, "the written ground truth is the scene's, exactly");
}

/// Waits until `child` is training (a few lines in its `metrics`), sends it SIGTERM and returns its
/// output.
fn sigterm_once_training(child: std::process::Child, metrics: &std::path::Path) -> std::process::Output {
    let t0 = std::time::Instant::now();
    while std::fs::read_to_string(metrics).map(|s| s.lines().count()).unwrap_or(0) < 3 {
        assert!(t0.elapsed().as_secs() < 120, "training did not start");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let st = Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    assert!(st.success());
    child.wait_with_output().unwrap()
}

#[test]
fn sigterm_finishes_the_step_writes_a_checkpoint_and_resume_continues() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");
    let child = Command::new(env!("CARGO_BIN_EXE_xstereo"))
        .args(["train", "--config", cfg, "--set", "train.iterations=100000", "--set", "train.checkpoint_every=1000"])
        .args(["--out", run.to_str().unwrap(), "--quiet", "--device", "cpu", "--threads", "1"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let metrics = run.join("metrics.jsonl");
    let out = sigterm_once_training(child, &metrics);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("interrupt") && err.contains("--resume"), "{err}");
    let ck = xstereo::checkpoint::list(&run);
    let (step, _) = ck.last().expect("a checkpoint was written on SIGTERM");
    assert!(*step >= 3 && *step < 1000, "checkpoint at the interrupted step, not a scheduled one: {step}");
    let lines = std::fs::read_to_string(&metrics).unwrap().lines().count() as u64;
    assert_eq!(lines, *step, "the step in progress was finished and logged");
    // Resume picks it up and continues.
    let o = Command::new(env!("CARGO_BIN_EXE_xstereo"))
        .args(["train", "--resume", run.to_str().unwrap(), "--max-steps", "2", "--quiet", "--device", "cpu"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(xstereo::checkpoint::list(&run).last().unwrap().0, step + 2);
}

#[test]
fn sigterm_during_an_ablation_row_stops_without_scoring_the_unfinished_row() {
    let dir = tempfile::tempdir().unwrap();
    let (data, out) = (dir.path().join("pairs"), dir.path().join("ablate"));
    xstereo::commands::simulate::procedural(2, 64, 48, 5, xstereo::config::Spectrum::Nir, &data, |_| {}).unwrap();
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");
    let child = Command::new(env!("CARGO_BIN_EXE_xstereo"))
        .args(["ablate", "--config", cfg, "--set", "train.iterations=100000", "--rows", "only_smn"])
        .args(["--eval-data", data.to_str().unwrap(), "--out", out.to_str().unwrap(), "--quiet", "--device", "cpu"])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let o = sigterm_once_training(child, &out.join("only_smn/metrics.jsonl"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "an interrupted ablation is not a success: {err}");
    assert!(err.contains("interrupted in row only_smn") && err.contains("again to resume"), "{err}");
    assert!(
        !out.join("only_smn/eval.json").exists() && !out.join("ablation.md").exists(),
        "no score for a partial row"
    );
    assert!(!xstereo::checkpoint::list(&out.join("only_smn")).is_empty(), "its checkpoint is there to resume from");
}

#[test]
fn bench_prints_one_json_line_with_its_figures() {
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/tiny.toml");
    let common =
        ["--config", cfg, "--size", "64x64", "--iters", "1", "--warmup", "1", "--device", "cpu", "--threads", "1"];
    let run = |what: &str| {
        // With the translator on every 4th iteration in the config, bench still times all four steps.
        let o = xstereo(&[&["bench", "--what", what, "--set", "train.stn_every=4"][..], &common[..]].concat());
        assert!(o.status.success(), "bench --what {what}: {}", String::from_utf8_lossy(&o.stderr));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON line");
        v
    };
    let v = run("train");
    for key in ["iteration_s", "infer_s", "data_s", "peak_rss_mb"] {
        assert!(v[key].as_f64().is_some_and(|x| x >= 0.0 && x.is_finite()), "train: {key} in {v}");
    }
    for step in ["d", "g", "smn", "aux"] {
        assert!(v["steps_s"][step].as_f64().is_some_and(|x| x > 0.0), "train: step {step} in {v}");
    }
    assert_eq!(v["size"], "64x64");
    // --iters 1 times at least 3 inference passes; --infer-passes sets the count, and with --iters 0
    // inference is timed alone.
    assert_eq!(v["infer_passes"], 3, "{v}");
    let o = xstereo(&[
        "bench",
        "--config",
        cfg,
        "--size",
        "64x64",
        "--iters",
        "0",
        "--infer-passes",
        "2",
        "--device",
        "cpu",
    ]);
    assert!(o.status.success(), "bench --iters 0: {}", String::from_utf8_lossy(&o.stderr));
    let alone: serde_json::Value = serde_json::from_slice(&o.stdout).expect("one JSON line");
    assert_eq!(alone["infer_passes"], 2, "{alone}");
    assert!(alone["infer_s"].as_f64().is_some_and(|x| x > 0.0) && alone["iteration_s"].is_null(), "{alone}");
    let v = run("convs");
    for form in
        ["res_conv_libtorch", "res_conv_winograd_rows", "res_conv_winograd_tiles", "head_libtorch", "head_narrow_conv"]
    {
        let (f, fb) = (v[format!("{form}_forward_s")].as_f64(), v[format!("{form}_forward_backward_s")].as_f64());
        assert!(f.is_some_and(|f| f > 0.0) && fb >= f, "convs: {form} in {v}");
    }
    let o = xstereo(&[&["bench", "--what", "nothing"][..], &common[..]].concat());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("nothing") && !e.contains("panicked"), "{e}");
}
