//! The training run around the four steps: run folders, the background loader, a progress bar with
//! losses, rate and ETA, `metrics.jsonl`, sample grids (left VIS, fake NIR, right NIR, fake VIS,
//! disparity, as the paper's Fig. 5), a loss-curve plot, periodic atomic checkpoints, resume, a rollback
//! from a dead SMN (`train.dead_smn_rollbacks`), and a clean stop on Ctrl-C or SIGTERM (finish the step,
//! write a checkpoint, exit).

use crate::checkpoint::{self, RunDir};
use crate::config::Config;
use crate::data::{
    self,
    loader::{Loader, LoaderOptions},
    Prepare,
};
use crate::draw;
use crate::io::Image;
use crate::train::{budget, finest_pixels, to_unit, Trainer};
use crate::validate::Validator;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;
use std::time::Instant;
use tch::{Device, Tensor};

static STOP: OnceLock<&'static AtomicBool> = OnceLock::new();

/// Installs the Ctrl-C / SIGTERM handler once per process and returns the flag it sets.
pub fn stop_flag() -> &'static AtomicBool {
    STOP.get_or_init(|| {
        let flag: &'static AtomicBool = Box::leak(Box::new(AtomicBool::new(false)));
        let _ = ctrlc::set_handler(move || {
            if flag.swap(true, Ordering::SeqCst) {
                eprintln!("second interrupt: exiting at once (the last checkpoint stays loadable)");
                std::process::exit(130);
            }
            eprintln!("interrupt: finishing this step, then writing a checkpoint");
        });
        flag
    })
}

pub struct TrainOptions {
    pub cfg: Config,
    pub run_dir: PathBuf,
    /// Continue from the newest checkpoint in `run_dir`.
    pub resume: bool,
    /// Start over in a run folder that already holds checkpoints.
    pub overwrite: bool,
    pub device: Device,
    pub seed: u64,
    pub quiet: bool,
    /// Stop after this many iterations in this process (the budget stays the config's).
    pub max_steps: Option<u64>,
    /// Start from the weights of this checkpoint (or run folder's newest), with fresh optimisers,
    /// pools and schedule: fine-tuning, as monodepth2's `--load_weights_folder`.
    pub init: Option<PathBuf>,
}

pub use crate::checkpoint::{BEST_DIR, BEST_FILE, METRICS_FILE};

/// Trains; returns the folder of the last checkpoint written.
pub fn train(opts: TrainOptions) -> Result<PathBuf> {
    let run = &opts.run_dir;
    let dir = RunDir::new(run);
    let existing = dir.checkpoints();
    // `auto` translations resolved, so that the run folder's config says what the run does.
    let cfg = opts.cfg.resolved();
    tracing::info!(
        "translations: train.gan_translations = {:?}, train.aux_translations = {:?}",
        cfg.train.gan_translations,
        cfg.train.aux_translations
    );
    let mut seed = opts.seed;
    let resume_from = if opts.resume {
        match existing.last() {
            Some((_, p)) => {
                // The seed, like everything else, comes from the checkpoint.
                seed = checkpoint::read_state(p)?.seed;
                Some(p.clone())
            }
            None => None,
        }
    } else {
        if !existing.is_empty() && !opts.overwrite {
            bail!(
                "run folder {} already holds checkpoints: pass --resume {} to continue it, or --overwrite to start again",
                run.display(),
                run.display()
            );
        }
        if opts.overwrite && run.exists() {
            dir.clear();
        }
        None
    };
    std::fs::create_dir_all(run).with_context(|| format!("cannot create run folder {}", run.display()))?;
    std::fs::write(dir.config(), cfg.to_toml()).with_context(|| format!("cannot write {}", dir.config().display()))?;

    let src = data::open_source(&cfg)?;
    let validator = Validator::open(&cfg)?;
    crate::device::tune_for(opts.device);
    let mut trainer = Trainer::new(&cfg, opts.device, seed);
    let mut last_ckpt = None;
    if let Some(p) = &resume_from {
        let st = trainer.restore(p)?;
        tracing::info!("resumed {} at step {} (epoch {})", p.display(), st.step, st.epoch);
        last_ckpt = Some(p.clone());
    } else if let Some(init) = &opts.init {
        let ckpt = checkpoint::resolve(init)?;
        checkpoint::load_networks(&trainer.nets, &ckpt)
            .with_context(|| format!("--init {}: its networks do not fit this config", ckpt.display()))?;
        tracing::info!("initialised the networks from {} (fresh optimisers and schedule)", ckpt.display());
    }
    let mut best = dir.best_score();
    let (total, warmup) = budget(&cfg, src.len());
    trainer.smn_steps = total.saturating_sub(warmup);
    let per_epoch = data::loader::batches_per_epoch(src.len(), cfg.train.batch);
    if trainer.step >= total {
        tracing::info!("run {} is already complete ({} of {} iterations)", run.display(), trainer.step, total);
        return match last_ckpt {
            Some(p) => Ok(p),
            None => trainer.save(run, trainer.step / per_epoch),
        };
    }
    tracing::info!(
        "training {} pairs, {} iterations ({} warm-up), batch {}, input {:?}, on {:?}, run folder {}",
        src.len(),
        total,
        warmup,
        cfg.train.batch,
        cfg.input_size(),
        opts.device,
        run.display()
    );
    let mut loader =
        Loader::new(src.clone(), Prepare::from_config(&cfg), LoaderOptions::from_config(&cfg, seed, trainer.step));
    let mut metrics = MetricsWriter::open(&dir, loader.waited)?;
    if let (Some(v), true) = (&validator, trainer.step == 0) {
        metrics.values(0, "reference", &v.references)?;
        tracing::info!("validation references: {}", short_values(&v.references));
    }
    let mut val_msg = String::new();
    let bar = if opts.quiet { ProgressBar::hidden() } else { ProgressBar::new(total) };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {per_sec} ETA {eta} {msg}")
            .unwrap()
            .progress_chars("=> "),
    );
    bar.set_position(trainer.step);
    let stop = stop_flag();
    let started = trainer.step;
    let t = &cfg.train;
    let mut msg: Vec<String> = vec![];
    let mut warned_dead = false;
    // The last logged iteration at which the SMN was healthy (under 10 % of its disparities at the
    // head's bounds): a rollback from a dead SMN goes to the newest checkpoint up to it.
    let mut last_healthy = last_healthy_logged(&dir, trainer.step);
    while trainer.step < total {
        if opts.max_steps.is_some_and(|m| trainer.step - started >= m) {
            break;
        }
        let hb = loader.next_batch()?;
        let (a, b) = hb.to_tensors(opts.device);
        trainer.truth = hb.disp_tensor(opts.device);
        trainer.left_nir = hb.left_nir_tensor(opts.device);
        let warm = trainer.step < warmup;
        let step = trainer.step;
        let rep = match trainer.train_step(&a, &b, warm) {
            Ok(r) => r,
            Err(e) => {
                bar.abandon();
                return Err(e);
            }
        };
        metrics.tick();
        let done = trainer.step;
        bar.set_position(done);
        if due(t.log_every, done, total) {
            // The one host read-back of the losses for these log_every iterations (and the NaN guard).
            let losses = match trainer.flush() {
                Ok(v) => v,
                Err(e) => {
                    bar.abandon();
                    return Err(e);
                }
            };
            msg = losses
                .iter()
                .filter(|(k, _)| ["d", "g", "smn", "aux"].contains(k))
                .map(|(k, v)| format!("{k} {v:.3}"))
                .collect();
            bar.set_message(format!("{}{}{val_msg}", if warm { "warm-up " } else { "" }, msg.join(" ")));
            let phase = if warm { "warmup" } else { "full" };
            let lrs = (t.lr, trainer.opt_s.lr);
            metrics.losses(done, step / per_epoch, phase, &losses, lrs, rep.step_s, loader.waited)?;
            let clamped = losses.iter().find(|(k, _)| *k == "smn_clamped").map(|(_, v)| *v);
            if clamped.is_some_and(|c| c < HEALTHY_CLAMPED) {
                last_healthy = Some(done);
            }
            if clamped.is_some_and(|c| c > t.rollback_clamped) {
                let target = (trainer.rollbacks < t.dead_smn_rollbacks)
                    .then(|| last_healthy.and_then(|h| dir.checkpoints().into_iter().rev().find(|(s, _)| *s <= h)))
                    .flatten();
                if let Some((to, ckpt)) = target {
                    roll_back(
                        &mut trainer,
                        &dir,
                        &mut metrics,
                        (to, &ckpt),
                        done,
                        clamped.unwrap(),
                        t.dead_smn_rollbacks,
                    )?;
                    loader = Loader::new(
                        src.clone(),
                        Prepare::from_config(&cfg),
                        LoaderOptions::from_config(&cfg, seed, trainer.step),
                    );
                    metrics.window_wait = loader.waited;
                    last_ckpt = Some(ckpt);
                    last_healthy = Some(to);
                    bar.set_position(trainer.step);
                    continue;
                }
                if !warned_dead && clamped.is_some_and(|c| c > DEAD_CLAMPED) {
                    warned_dead = true;
                    tracing::warn!(
                        "step {done}: the SMN's disparities sit at the head's bounds on over 99 % of pixels, where \
                         the clamp passes no gradient: it has stopped learning (the best checkpoint is kept; no \
                         rollback left: train.dead_smn_rollbacks = {})",
                        t.dead_smn_rollbacks
                    );
                }
            }
        }
        if due(t.sample_every, done, total) {
            sample_grid(&trainer, &a, &b).and_then(|c| c.save(&dir.sample(done))).context("writing sample grid")?;
        }
        let stopping = stop.load(Ordering::SeqCst);
        let mut saved = false;
        if due(t.checkpoint_every, done, total) || stopping {
            last_ckpt = Some(trainer.save(run, done / per_epoch)?);
            saved = true;
        }
        if let (Some(v), true) = (&validator, due(t.val_every, done, total)) {
            let values = v.run(&trainer.nets, &cfg, opts.device).context("validation")?;
            metrics.values(done, "val", &values)?;
            val_msg = format!(" | val {}", short_values(&values));
            bar.set_message(format!("{}{val_msg}", msg.join(" ")));
            if !opts.quiet {
                bar.println(format!("step {done}: {}", short_values(&values)));
            }
            if let Some(score) = Validator::score(&values) {
                if !warm && best.is_none_or(|b| score < b) {
                    if !saved {
                        last_ckpt = Some(trainer.save(run, done / per_epoch)?);
                    }
                    let mut rec = tagged_record(done, "val", &values);
                    rec["score"] = serde_json::json!(score);
                    dir.save_best(last_ckpt.as_ref().unwrap(), &rec)?;
                    best = Some(score);
                }
            }
        }
        if stopping {
            bar.abandon_with_message("interrupted");
            tracing::warn!("stopped at step {done}; resume with --resume {}", run.display());
            break;
        }
    }
    bar.finish();
    let skipped = loader.skipped.load(Ordering::Relaxed);
    if skipped > 0 {
        tracing::warn!("skipped {skipped} unreadable samples (--skip-bad)");
    }
    if last_ckpt.as_ref() != Some(&dir.step_dir(trainer.step)) {
        last_ckpt = Some(trainer.save(run, trainer.step / per_epoch)?);
    }
    if let Err(e) = plot_metrics(run) {
        tracing::warn!("could not draw the loss curves: {e:#}");
    }
    let ckpt = last_ckpt.unwrap();
    tracing::info!("checkpoint {}", ckpt.display());
    Ok(ckpt)
}

/// A rollback from a dead or blown-up SMN (README "Training"), logged at step `done` with `clamped` of its
/// disparities at the head's bounds: `trainer` restored from checkpoint `ckpt` of step `to`, the
/// SMN's learning rate halved, the checkpoints after `to` removed (they hold the dying network, and a
/// resume must not take them), a `rollback` record in `metrics.jsonl` and a warning. The caller
/// rebuilds the loader at the restored step.
fn roll_back(
    trainer: &mut Trainer,
    dir: &RunDir,
    metrics: &mut MetricsWriter,
    (to, ckpt): (u64, &Path),
    done: u64,
    clamped: f64,
    most: u32,
) -> Result<()> {
    let (n, scale) = (trainer.rollbacks + 1, trainer.smn_lr_scale * 0.5);
    trainer.restore(ckpt)?;
    trainer.rollbacks = n;
    trainer.set_smn_lr_scale(scale);
    for (s, p) in dir.checkpoints() {
        if s > to {
            std::fs::remove_dir_all(&p).with_context(|| format!("cannot remove {}", p.display()))?;
        }
    }
    let rec = [
        ("from_step".to_string(), done as f64),
        ("smn_clamped".to_string(), clamped),
        ("smn_lr_scale".to_string(), scale),
    ];
    metrics.values(to, "rollback", &rec)?;
    tracing::warn!(
        "step {done}: the SMN's disparities sit at the head's bounds on {:.1} % of pixels (over \
         train.rollback_clamped), where the clamp passes no gradient: rolled back to step {to} ({}), the SMN's \
         learning rate now x{scale} (rollback {n} of at most {most})",
        clamped * 100.0,
        ckpt.display()
    );
    Ok(())
}

/// The last iteration up to `step` whose logged losses show a healthy SMN (`smn_clamped` under 10 %)
/// in the run's `metrics.jsonl`, leaving out what a later rollback superseded (`curves_of`): where a
/// resumed run's rollback may go.
fn last_healthy_logged(dir: &RunDir, step: u64) -> Option<u64> {
    let curves = curves_of(&std::fs::read_to_string(dir.metrics()).ok()?);
    let (_, clamped) = curves.series.iter().find(|(name, _)| name == "smn_clamped")?;
    clamped.iter().filter(|(s, c)| *c < HEALTHY_CLAMPED && *s <= step as f64).map(|(s, _)| *s as u64).max()
}

/// The share of the SMN's finest disparities at the head's bounds above which it is dead (no gradient
/// reaches it again: the warning's), and under which it is healthy (in runs that learn the share's
/// median is 1-5 %, single logs up to 26 %). The rollback acts above `train.rollback_clamped`.
const DEAD_CLAMPED: f64 = 0.99;
const HEALTHY_CLAMPED: f64 = 0.1;

/// Whether a cadence of `every` iterations (0: never) is due after `done` of `total`: the last
/// iteration always is.
fn due(every: u64, done: u64, total: u64) -> bool {
    (every > 0 && done.is_multiple_of(every)) || done == total
}

/// `metrics.jsonl`: one loss record every `log_every` iterations (the terms, learning rates, seconds
/// per iteration and data wait over the window since the last record) and the tagged value records.
struct MetricsWriter {
    file: std::fs::File,
    window_t: Instant,
    window_n: u64,
    window_wait: std::time::Duration,
}

impl MetricsWriter {
    fn open(dir: &RunDir, waited: std::time::Duration) -> Result<MetricsWriter> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.metrics())
            .with_context(|| format!("cannot open {}", dir.metrics().display()))?;
        Ok(MetricsWriter { file, window_t: Instant::now(), window_n: 0, window_wait: waited })
    }

    /// One more iteration in the window.
    fn tick(&mut self) {
        self.window_n += 1;
    }

    /// The loss record after iteration `done`; `lrs` = (GAN steps', SMN's); `waited`: the loader's total.
    #[allow(clippy::too_many_arguments)]
    fn losses(
        &mut self,
        done: u64,
        epoch: u64,
        phase: &str,
        losses: &[(&str, f64)],
        lrs: (f64, f64),
        step_s: [f64; 4],
        waited: std::time::Duration,
    ) -> Result<()> {
        let n = self.window_n.max(1) as f64;
        let mut rec = serde_json::Map::new();
        rec.insert("step".into(), done.into());
        rec.insert("epoch".into(), epoch.into());
        rec.insert("phase".into(), phase.into());
        for (k, v) in losses {
            rec.insert((*k).into(), serde_json::json!(v));
        }
        rec.insert("lr".into(), lrs.0.into());
        // The SMN's learning rate ("smn_lr" is its left-right consistency term).
        rec.insert("lr_smn".into(), lrs.1.into());
        rec.insert("sec_per_step".into(), serde_json::json!(self.window_t.elapsed().as_secs_f64() / n));
        rec.insert("data_wait_s".into(), serde_json::json!(waited.saturating_sub(self.window_wait).as_secs_f64() / n));
        rec.insert("steps_s".into(), serde_json::json!(step_s));
        self.write(&serde_json::Value::Object(rec))?;
        (self.window_t, self.window_n, self.window_wait) = (Instant::now(), 0, waited);
        Ok(())
    }

    /// A record of `kind` ("reference", "val") at `step` with flat values.
    fn values(&mut self, step: u64, kind: &str, values: &[(String, f64)]) -> Result<()> {
        self.write(&tagged_record(step, kind, values))
    }

    fn write(&mut self, v: &serde_json::Value) -> Result<()> {
        writeln!(self.file, "{v}")?;
        self.file.flush()?;
        Ok(())
    }
}

/// A `metrics.jsonl` record of `kind` ("reference", "val") at `step` with flat values.
fn tagged_record(step: u64, kind: &str, values: &[(String, f64)]) -> serde_json::Value {
    let mut rec = serde_json::Map::new();
    rec.insert("step".into(), step.into());
    rec.insert("kind".into(), kind.into());
    for (k, x) in values {
        rec.insert(k.clone(), serde_json::json!(x));
    }
    serde_json::Value::Object(rec)
}

/// The headline values for the progress line and the log.
fn short_values(values: &[(String, f64)]) -> String {
    let keys = ["val_epe", "val_bad3", "val_mean_rmse", "trans_proc_l1", "trans_real_l1", "const_oracle_epe"];
    values
        .iter()
        .filter(|(k, _)| keys.contains(&k.as_str()))
        .map(|(k, v)| format!("{} {v:.3}", k.trim_start_matches("val_")))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Up to 4 rows of: left VIS, fake NIR, right NIR, fake VIS, left disparity (colour, shared range).
pub fn sample_grid(trainer: &Trainer, a: &Tensor, b: &Tensor) -> Result<draw::Canvas> {
    let n = a.size()[0].min(4);
    let (a, b) = (a.narrow(0, 0, n), b.narrow(0, 0, n));
    let (h, w) = (a.size()[2], a.size()[3]);
    let (fake_b, fake_a, disp) = tch::no_grad(|| {
        let (fb, fa) = match trainer.nets.stn() {
            Some(stn) => (Some(stn.to_b(&a)), Some(stn.to_a(&b))),
            None => (None, None),
        };
        let d = trainer.predict(&a, &b);
        (fb, fa, finest_pixels(&d, h, w))
    });
    let disp_img = Image::from_tensor(&disp.view([n, h, w]))?;
    let range = draw::finite_range(&disp_img.data);
    let mut rows = vec![];
    for i in 0..n {
        let img = |t: &Tensor| Image::from_tensor(&to_unit(&t.get(i)));
        let grey = |w: usize, h: usize| {
            let mut g = Image::new(3, h, w);
            g.data.fill(0.5);
            g
        };
        let mut row = vec![img(&a)?];
        row.push(match &fake_b {
            Some(t) => img(t)?,
            None => grey(w as usize, h as usize),
        });
        row.push(img(&b)?);
        row.push(match &fake_a {
            Some(t) => img(t)?,
            None => grey(w as usize, h as usize),
        });
        let plane = (w * h) as usize;
        let vals = &disp_img.data[i as usize * plane..(i as usize + 1) * plane];
        row.push(draw::colorize(vals, w as usize, h as usize, range));
        rows.push(row);
    }
    let title = format!("DISP {:.1}-{:.1} PX", range.0, range.1);
    Ok(draw::image_grid(&["LEFT VIS", "FAKE NIR", "RIGHT NIR", "FAKE VIS", &title], &rows))
}

/// Draws `loss_curves.png` from the run's `metrics.jsonl` (`curves_of`).
pub fn plot_metrics(run: &Path) -> Result<PathBuf> {
    let dir = RunDir::new(run);
    let c = curves_of(&std::fs::read_to_string(dir.metrics())?);
    let path = dir.curves();
    draw::plot_curves(&c.series, &c.markers, &c.refs).save(&path)?;
    Ok(path)
}

/// What the loss curves draw, read from a `metrics.jsonl`.
pub struct Curves {
    /// (term, points (step, value)), in the order the terms first appear.
    pub series: Vec<(String, Vec<(f64, f64)>)>,
    /// (step, label): the end of the warm-up, and each step a rollback went back to.
    pub markers: Vec<(f64, String)>,
    /// Reference levels by term: (label, value).
    pub refs: std::collections::BTreeMap<String, Vec<(String, f64)>>,
}

/// The curves of a `metrics.jsonl` text: every numeric term of the loss and value records by step,
/// the references as levels, and for each rollback the points after its step left out (superseded by
/// the rerun from there) and its step marked.
pub fn curves_of(text: &str) -> Curves {
    let mut names: Vec<String> = vec![];
    let mut warmup_end = None;
    let mut rollbacks: Vec<f64> = vec![];
    let mut refs: std::collections::BTreeMap<String, Vec<(String, f64)>> = Default::default();
    let mut series: std::collections::BTreeMap<String, Vec<(f64, f64)>> = Default::default();
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        if v["kind"] == "reference" {
            // const_untrained_epe -> a level "UNTRAINED" on val_epe; trans_proc_l1_grey -> "GREY" on trans_proc_l1.
            for (k, x) in v.as_object().into_iter().flatten() {
                let Some(x) = x.as_f64() else { continue };
                let (target, label) = if let Some(m) = k.strip_prefix("const_untrained_") {
                    (format!("val_{m}"), "UNTRAINED")
                } else if let Some(m) = k.strip_prefix("const_oracle_") {
                    (format!("val_{m}"), "ORACLE CONSTANT")
                } else if let Some(t) = k.strip_suffix("_grey") {
                    (t.to_string(), "GREY")
                } else if let Some(t) = k.strip_suffix("_cubic") {
                    (t.to_string(), "CUBIC MODEL")
                } else {
                    continue;
                };
                refs.entry(target).or_default().push((label.to_string(), x));
            }
            continue;
        }
        let step = v["step"].as_f64().unwrap_or(0.0);
        if v["kind"] == "rollback" {
            // Training went back to `step`: the points after it were superseded.
            for s in series.values_mut() {
                s.retain(|p| p.0 <= step);
            }
            rollbacks.retain(|r| *r < step);
            rollbacks.push(step);
            continue;
        }
        if v["phase"] == "warmup" {
            warmup_end = Some(warmup_end.unwrap_or(0.0f64).max(step));
        }
        if let Some(obj) = v.as_object() {
            for (k, val) in obj {
                if ["step", "epoch", "phase", "kind", "lr", "lr_smn", "steps_s", "data_wait_s", "sec_per_step"]
                    .contains(&k.as_str())
                {
                    continue;
                }
                if let Some(x) = val.as_f64() {
                    if !names.contains(k) {
                        names.push(k.clone());
                    }
                    series.entry(k.clone()).or_default().push((step, x));
                }
            }
        }
    }
    let series = names.iter().map(|n| (n.clone(), series.remove(n).unwrap_or_default())).collect();
    let mut markers: Vec<(f64, String)> = warmup_end.map(|w| (w, "WARM-UP".to_string())).into_iter().collect();
    markers.extend(rollbacks.into_iter().map(|r| (r, "ROLLBACK".to_string())));
    Curves { series, markers, refs }
}
