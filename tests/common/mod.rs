//! Helpers shared by the integration tests: the tiny preset, the shared real data (skipped with a
//! message where it is absent), and a tiny trained checkpoint.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use xstereo::config::Config;

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

pub fn tiny() -> Config {
    Config::load(Some(&repo().join("configs/tiny.toml")), &[] as &[&Path], &[]).expect("tiny preset")
}

pub fn tiny_with(sets: &[&str]) -> Config {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(Some(&repo().join("configs/tiny.toml")), &[] as &[&Path], &sets).expect("tiny preset")
}

/// `../shared/data` (or $XSTEREO_SHARED_DATA), or None with a message saying the test is skipped.
/// Under `CI=true` the data is always there, so its absence fails the test instead of skipping it.
pub fn shared_data(sub: &str) -> Option<PathBuf> {
    let root =
        std::env::var("XSTEREO_SHARED_DATA").map(PathBuf::from).unwrap_or_else(|_| repo().join("../shared/data"));
    let p = root.join(sub);
    if p.exists() {
        Some(p)
    } else if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{} is absent, and under CI=true the shared real data must be present", p.display());
    } else {
        eprintln!("SKIPPED: {} is absent (the shared real data lies beside the checkout)", p.display());
        None
    }
}

/// Trains the tiny preset for its few iterations into `dir` and returns the run folder.
pub fn tiny_run(dir: &Path, cfg: Config) -> PathBuf {
    let run = dir.join("run");
    xstereo::run::train(xstereo::run::TrainOptions {
        cfg,
        run_dir: run.clone(),
        resume: false,
        overwrite: false,
        device: tch::Device::Cpu,
        seed: 7,
        quiet: true,
        max_steps: None,
        init: None,
    })
    .expect("tiny training run");
    run
}

pub fn max_abs_diff(a: &tch::Tensor, b: &tch::Tensor) -> f64 {
    (a - b).abs().max().double_value(&[])
}
