//! Run folders and checkpoints: the only code that knows their file names.
//!
//! A run folder (`RunDir`) holds the resolved `config.toml`, `metrics.jsonl`, `loss_curves.png`,
//! `samples/step-<N>.png`, `checkpoints/step-<N>/` and `best/` (a copy of the checkpoint with the best
//! validation score, with `val.json`). A checkpoint is a folder holding one `.safetensors` per network
//! group (stn, disc, smn), the optimisers' moments and the history pools (`optim.safetensors`,
//! `pool.safetensors`), the resolved config (`config.toml`) and `state.json` (step, epoch, seed, data
//! order position, RNG state, optimiser step counts, versions). It is written under a temporary name and renamed into place, so a
//! write that is cut off never replaces the previous checkpoint. The last K are kept.

use crate::config::Config;
use crate::models::Networks;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use tch::{nn, Tensor};

pub const STATE_FILE: &str = "state.json";
pub const CONFIG_FILE: &str = "config.toml";
pub const OPTIM_FILE: &str = "optim.safetensors";
pub const POOL_FILE: &str = "pool.safetensors";

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainState {
    pub step: u64,
    pub epoch: u64,
    pub seed: u64,
    /// Index of the next batch in the seeded data order (equal to `step`: one batch per iteration).
    pub data_position: u64,
    pub rng_state: u64,
    /// Steps taken by each optimiser, by name.
    pub optim_steps: HashMap<String, u64>,
    /// The factor on the SMN's learning rate (its schedule included), halved at each rollback from a
    /// dead SMN (`train.dead_smn_rollbacks`); 1 in checkpoints from before rollbacks.
    #[serde(default = "one")]
    pub smn_lr_scale: f64,
    /// Rollbacks from a dead SMN so far in this run.
    #[serde(default)]
    pub rollbacks: u32,
    pub xstereo_version: String,
    pub libtorch: String,
}

/// The best checkpoint's folder in a run folder, and its validation values beside its files.
pub const BEST_DIR: &str = "best";
pub const BEST_FILE: &str = "val.json";
pub const METRICS_FILE: &str = "metrics.jsonl";

fn one() -> f64 {
    1.0
}

/// A run folder: every path in it, its checkpoints (newest, best) and their bookkeeping.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub fn new(root: &Path) -> RunDir {
        RunDir { root: root.to_path_buf() }
    }

    pub fn config(&self) -> PathBuf {
        self.root.join(CONFIG_FILE)
    }

    pub fn metrics(&self) -> PathBuf {
        self.root.join(METRICS_FILE)
    }

    /// `ablate`'s evaluation of the run's chosen checkpoint.
    pub fn eval_record(&self) -> PathBuf {
        self.root.join("eval.json")
    }

    pub fn curves(&self) -> PathBuf {
        self.root.join("loss_curves.png")
    }

    /// The sample grid of iteration `step`.
    pub fn sample(&self, step: u64) -> PathBuf {
        self.root.join("samples").join(format!("step-{step:08}.png"))
    }

    /// The checkpoint folder of iteration `step`.
    pub fn step_dir(&self, step: u64) -> PathBuf {
        step_dir(&self.root, step)
    }

    /// Finished checkpoints, oldest first.
    pub fn checkpoints(&self) -> Vec<(u64, PathBuf)> {
        list(&self.root)
    }

    pub fn newest(&self) -> Option<PathBuf> {
        self.checkpoints().pop().map(|c| c.1)
    }

    /// The best checkpoint's folder (it may not exist yet).
    pub fn best(&self) -> PathBuf {
        self.root.join(BEST_DIR)
    }

    /// The best checkpoint where there is one, else the newest.
    pub fn best_or_newest(&self) -> Option<PathBuf> {
        let best = self.best();
        if best.join(STATE_FILE).exists() {
            Some(best)
        } else {
            self.newest()
        }
    }

    /// The best validation score recorded, if any.
    pub fn best_score(&self) -> Option<f64> {
        let text = std::fs::read_to_string(self.best().join(BEST_FILE)).ok()?;
        serde_json::from_str::<serde_json::Value>(&text).ok()?["score"].as_f64()
    }

    /// Copies checkpoint `ckpt` to `best/` with its validation record `values` (written beside it
    /// under a temporary name, then renamed into place: a cut-off copy never replaces the previous best).
    pub fn save_best(&self, ckpt: &Path, values: &serde_json::Value) -> Result<()> {
        let tmp = self.root.join(format!(".tmp-best-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        for e in std::fs::read_dir(ckpt)? {
            let e = e?;
            std::fs::copy(e.path(), tmp.join(e.file_name()))
                .with_context(|| format!("copying {} to the best checkpoint", e.path().display()))?;
        }
        std::fs::write(tmp.join(BEST_FILE), serde_json::to_string_pretty(values)?)?;
        let dst = self.best();
        let old = self.root.join(format!(".old-best-{}", std::process::id()));
        if dst.exists() {
            std::fs::rename(&dst, &old)?;
        }
        std::fs::rename(&tmp, &dst)
            .with_context(|| format!("cannot move the best checkpoint into {}", dst.display()))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(())
    }

    /// Removes what a run wrote (checkpoints, best, metrics, samples) for `--overwrite`; keeps the rest.
    pub fn clear(&self) {
        let _ = std::fs::remove_dir_all(self.root.join("checkpoints"));
        let _ = std::fs::remove_dir_all(self.best());
        let _ = std::fs::remove_file(self.metrics());
        let _ = std::fs::remove_dir_all(self.root.join("samples"));
    }
}

pub fn group_file(group: &str) -> String {
    format!("{group}.safetensors")
}

pub fn step_dir(run: &Path, step: u64) -> PathBuf {
    run.join("checkpoints").join(format!("step-{step:08}"))
}

/// Every finished checkpoint under `<run>/checkpoints`, oldest first.
pub fn list(run: &Path) -> Vec<(u64, PathBuf)> {
    let mut out: Vec<(u64, PathBuf)> = std::fs::read_dir(run.join("checkpoints"))
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let step = name.strip_prefix("step-")?.parse::<u64>().ok()?;
            e.path().join(STATE_FILE).exists().then(|| (step, e.path()))
        })
        .collect();
    out.sort();
    out
}

/// Resolves `--checkpoint DIR`: a checkpoint folder itself, or a run folder (its newest checkpoint).
pub fn resolve(dir: &Path) -> Result<PathBuf> {
    if !dir.exists() {
        bail!("checkpoint folder {} does not exist", dir.display());
    }
    if dir.join(STATE_FILE).exists() || (dir.join(CONFIG_FILE).exists() && dir.join(group_file("smn")).exists()) {
        return Ok(dir.to_path_buf());
    }
    match list(dir).pop() {
        Some((_, p)) => Ok(p),
        None => bail!(
            "{} is neither a checkpoint folder (no {STATE_FILE}) nor a run folder with finished checkpoints under checkpoints/",
            dir.display()
        ),
    }
}

/// The resolved config stored in a checkpoint folder.
pub fn read_config(ckpt: &Path) -> Result<Config> {
    let p = ckpt.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("checkpoint {} is incomplete: cannot read {}", ckpt.display(), p.display()))?;
    Config::from_toml_str(&text, &p.display().to_string())
}

pub fn read_state(ckpt: &Path) -> Result<TrainState> {
    let p = ckpt.join(STATE_FILE);
    let text = std::fs::read_to_string(&p)
        .with_context(|| format!("checkpoint {} is incomplete: cannot read {}", ckpt.display(), p.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: malformed state file", p.display()))
}

/// Everything a training checkpoint holds beyond the networks.
pub struct Extra<'a> {
    pub state: &'a TrainState,
    pub config: &'a Config,
    pub optim: Vec<(String, Tensor)>,
    pub pool: Vec<(String, Tensor)>,
}

/// Writes a checkpoint atomically, then keeps only the newest `keep`.
pub fn save(run: &Path, nets: &Networks, extra: &Extra, keep: usize) -> Result<PathBuf> {
    let final_dir = step_dir(run, extra.state.step);
    let parent = final_dir.parent().unwrap().to_path_buf();
    std::fs::create_dir_all(&parent).with_context(|| format!("cannot create {}", parent.display()))?;
    let tmp = parent.join(format!(".tmp-step-{:08}-{}", extra.state.step, std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    let write = || -> Result<()> {
        for (group, vs) in nets.groups() {
            vs.save(tmp.join(group_file(group))).with_context(|| format!("writing {group} weights"))?;
        }
        if !extra.optim.is_empty() {
            Tensor::write_safetensors(&extra.optim, tmp.join(OPTIM_FILE))?;
        }
        if !extra.pool.is_empty() {
            Tensor::write_safetensors(&extra.pool, tmp.join(POOL_FILE))?;
        }
        std::fs::write(tmp.join(CONFIG_FILE), extra.config.to_toml())?;
        // The state file goes last: a folder without it is not a checkpoint.
        std::fs::write(tmp.join(STATE_FILE), serde_json::to_string_pretty(extra.state)?)?;
        Ok(())
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e.context(format!("cannot write checkpoint {}", final_dir.display())));
    }
    if final_dir.exists() {
        let old = parent.join(format!(".old-step-{:08}-{}", extra.state.step, std::process::id()));
        std::fs::rename(&final_dir, &old)?;
        std::fs::rename(&tmp, &final_dir)?;
        let _ = std::fs::remove_dir_all(&old);
    } else {
        std::fs::rename(&tmp, &final_dir)
            .with_context(|| format!("cannot move checkpoint into {}", final_dir.display()))?;
    }
    let all = list(run);
    if all.len() > keep {
        for (_, p) in &all[..all.len() - keep] {
            let _ = std::fs::remove_dir_all(p);
        }
    }
    Ok(final_dir)
}

/// Loads one network group by name, refusing a file whose tensors do not match the network's
/// (another architecture or config), with the names of the mismatched tensors.
pub fn load_group(vs: &nn::VarStore, file: &Path) -> Result<()> {
    if !file.exists() {
        bail!("checkpoint is incomplete: {} is missing", file.display());
    }
    let saved: HashMap<String, Tensor> = Tensor::read_safetensors(file)
        .with_context(|| format!("cannot read weights {}", file.display()))?
        .into_iter()
        .collect();
    let vars = vs.variables();
    let mut missing: Vec<&String> = vars.keys().filter(|k| !saved.contains_key(*k)).collect();
    let mut unexpected: Vec<&String> = saved.keys().filter(|k| !vars.contains_key(*k)).collect();
    let mut shapes: Vec<String> = vars
        .iter()
        .filter_map(|(k, v)| {
            let s = saved.get(k)?;
            (s.size() != v.size()).then(|| format!("{k} (file {:?}, network {:?})", s.size(), v.size()))
        })
        .collect();
    if !missing.is_empty() || !unexpected.is_empty() || !shapes.is_empty() {
        missing.sort();
        unexpected.sort();
        shapes.sort();
        let show = |v: Vec<String>| {
            let n = v.len();
            let mut s = v.into_iter().take(8).collect::<Vec<_>>().join(", ");
            if n > 8 {
                s.push_str(&format!(", ... ({n} in all)"));
            }
            s
        };
        let mut msg = format!(
            "{} does not match the network built from this config (a checkpoint from another architecture?)",
            file.display()
        );
        if !shapes.is_empty() {
            msg.push_str(&format!("\n  shape mismatch: {}", show(shapes)));
        }
        if !missing.is_empty() {
            msg.push_str(&format!("\n  missing from the file: {}", show(missing.into_iter().cloned().collect())));
        }
        if !unexpected.is_empty() {
            msg.push_str(&format!("\n  not in the network: {}", show(unexpected.into_iter().cloned().collect())));
        }
        bail!(msg);
    }
    tch::no_grad(|| {
        for (k, mut v) in vars {
            v.copy_(&saved[&k]);
        }
    });
    Ok(())
}

/// Loads every group of `nets` from a checkpoint folder.
pub fn load_networks(nets: &Networks, ckpt: &Path) -> Result<()> {
    for (group, vs) in nets.groups() {
        load_group(vs, &ckpt.join(group_file(group)))?;
    }
    Ok(())
}

pub fn read_tensors(file: &Path) -> Result<HashMap<String, Tensor>> {
    if !file.exists() {
        return Ok(HashMap::new());
    }
    Ok(Tensor::read_safetensors(file).with_context(|| format!("cannot read {}", file.display()))?.into_iter().collect())
}
