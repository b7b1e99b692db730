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
    let o = xstereo(&["summary", "--config", "/nonexistent.toml"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("/nonexistent.toml"), "{e}");
    let o = xstereo(&["--device", "tpu", "summary"]);
    // summary builds on the CPU; a bad device is reported by commands that use one.
    let _ = o;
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
