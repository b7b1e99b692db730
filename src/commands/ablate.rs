//! `xstereo ablate`: the paper's Table 1 as an experiment. Every row of METHOD.md's ablation table is
//! an overlay in `configs/ablations/`; each is trained with the same seed and budget on the same data,
//! evaluated on the same held-out data, and one table is written (Markdown and CSV).

use crate::config::{Config, DataFormat};
use crate::data::folder::FolderSource;
use crate::data::RawPair;
use crate::eval::{eval_dense, oracle_constant, untrained_constant, DenseReport, EvalSource, Report};
use crate::infer::Model;
use crate::io::Pfm;
use crate::run::{train, TrainOptions};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use tch::Device;

/// The rows in the paper's order, by overlay file stem.
pub const ROWS: [(&str, &str); 5] = [
    ("only_smn", "Only SMN"),
    ("stn_smn", "STN + SMN"),
    ("stnf_smn", "STN(F) + SMN"),
    ("stnf_smn_aux_ori", "STN(F) + SMN(aux)(ori)"),
    ("stnf_smn_aux", "STN(F) + SMN(aux) (full)"),
];

pub struct AblateOptions {
    pub base: Option<PathBuf>,
    pub overlays_dir: PathBuf,
    pub sets: Vec<String>,
    pub rows: Vec<String>,
    pub eval_data: PathBuf,
    pub eval_format: DataFormat,
    pub out: PathBuf,
    pub device: Device,
    pub seed: u64,
    pub quiet: bool,
}

pub struct RowResult {
    pub name: String,
    pub label: String,
    /// (column name, value).
    pub values: Vec<(String, f64)>,
}

/// Trains (or resumes, so a rerun only finishes what is missing) and evaluates every row named by
/// `rows` (all when empty). Rows outside `rows` that an earlier run in the same folder trained and
/// evaluated (their `eval.json` exists) are evaluated again on this run's data and kept in the table,
/// so a rerun with other `--rows` adds to the table instead of replacing it.
pub fn ablate(o: &AblateOptions) -> Result<Vec<RowResult>> {
    let selected = |n: &str| o.rows.is_empty() || o.rows.iter().any(|r| r == n);
    if !ROWS.iter().any(|(n, _)| selected(n)) {
        bail!("--rows {:?}: none of the known rows {:?}", o.rows, ROWS.iter().map(|r| r.0).collect::<Vec<_>>());
    }
    let mut results = vec![];
    for (name, label) in ROWS {
        let run_dir = o.out.join(name);
        let dir = crate::checkpoint::RunDir::new(&run_dir);
        let ckpt = if selected(name) {
            let overlay = o.overlays_dir.join(format!("{name}.toml"));
            if !overlay.exists() {
                bail!("ablation overlay {} does not exist", overlay.display());
            }
            let cfg = Config::load(o.base.as_deref(), &[&overlay], &o.sets)?;
            tracing::info!("ablation row {name} ({label}) -> {}", run_dir.display());
            let last = train(TrainOptions {
                cfg,
                run_dir: run_dir.clone(),
                resume: true,
                overwrite: false,
                device: o.device,
                seed: o.seed,
                quiet: o.quiet,
                max_steps: None,
                init: None,
            })?;
            // An interrupted row is not a result: stop, so that a rerun resumes it.
            if crate::run::stop_flag().load(std::sync::atomic::Ordering::SeqCst) {
                bail!("interrupted in row {name} ({}): run the same command again to resume it", last.display());
            }
            // The best checkpoint by validation where the config validates, else the last.
            dir.best_or_newest().unwrap_or(last)
        } else if dir.eval_record().exists() {
            let ckpt = dir
                .best_or_newest()
                .with_context(|| format!("{} has an eval.json but no checkpoint", run_dir.display()))?;
            tracing::info!("ablation row {name} ({label}): kept from an earlier run, evaluated again");
            ckpt
        } else {
            continue;
        };
        let model = Model::load(&ckpt, o.device)?;
        let values = evaluate(&model, &o.eval_data, o.eval_format)?;
        std::fs::write(dir.eval_record(), serde_json::to_string_pretty(&values)?)?;
        results.push(RowResult { name: name.into(), label: label.into(), values });
    }
    if o.eval_format == DataFormat::Folder {
        let eta = Config::load(o.base.as_deref(), &[] as &[&Path], &o.sets)?.model.eta;
        results.extend(constant_rows(&o.eval_data, eta)?);
    }
    write_tables(&o.out, &results)?;
    Ok(results)
}

/// Evaluates a model: per-material RMSE and Mean on PittsStereo, or dense RMSE / EPE / bad-N.
pub fn evaluate(model: &Model, data: &Path, format: DataFormat) -> Result<Vec<(String, f64)>> {
    match EvalSource::open(data, format, None)?.run(|p| model.disparity_pair(p), || {})? {
        Report::Materials(r) => {
            let mut v: Vec<(String, f64)> = r.classes.iter().map(|c| (c.0.clone(), c.1)).collect();
            v.push(("Mean".into(), r.mean));
            v.push(("s/pair".into(), r.seconds_per_pair));
            Ok(v)
        }
        Report::Dense(r) => Ok(dense_values(&r)),
    }
}

/// Dense evaluation of any predictor on the folder layout at `data`: per-scene RMSE and bad-2, mean
/// RMSE, EPE, bad-2 and bad-3, seconds per pair.
pub fn evaluate_dense(data: &Path, predict: impl FnMut(&RawPair) -> Result<Pfm>) -> Result<Vec<(String, f64)>> {
    Ok(dense_values(&eval_dense(&FolderSource::open(data)?, predict, || {})?))
}

/// A dense report as the table's values: per-scene RMSE and bad-2, the means, seconds per pair.
fn dense_values(r: &DenseReport) -> Vec<(String, f64)> {
    let mut v = vec![];
    for (n, m) in &r.scenes {
        v.push((format!("{n} RMSE"), m.rmse));
        v.push((format!("{n} bad-2"), m.bad2));
    }
    v.push(("mean RMSE".into(), r.mean.rmse));
    v.push(("mean EPE".into(), r.mean.epe));
    v.push(("mean bad-2".into(), r.mean.bad2));
    v.push(("mean bad-3".into(), r.mean.bad3));
    v.push(("s/pair".into(), r.seconds_per_pair));
    v
}

/// The two constants every learned row must beat, on dense ground truth: the untrained network's
/// output (eta of the width everywhere: raw predictions start at their bias of 1) and each scene's mean
/// true disparity (an oracle: it reads the ground truth). A row that does not beat the oracle is not
/// matching.
pub fn constant_rows(data: &Path, eta: f64) -> Result<Vec<RowResult>> {
    let untrained = evaluate_dense(data, |p| Ok(untrained_constant(p.left.w, p.left.h, eta)))?;
    let oracle =
        evaluate_dense(data, |p| Ok(oracle_constant(p.disp.as_ref().expect("evaluated pairs have ground truth"))))?;
    Ok(vec![
        RowResult {
            name: "const_untrained".into(),
            label: "constant: untrained network (eta W)".into(),
            values: untrained,
        },
        RowResult {
            name: "const_oracle".into(),
            label: "constant: mean true disparity (oracle)".into(),
            values: oracle,
        },
    ])
}

pub fn write_tables(out: &Path, rows: &[RowResult]) -> Result<()> {
    let Some(first) = rows.first() else {
        return Ok(());
    };
    let cols: Vec<&String> = first.values.iter().map(|v| &v.0).collect();
    let mut md = format!(
        "| Method | {} | matching |\n|---|{}---|\n",
        cols.iter().map(|c| c.as_str()).collect::<Vec<_>>().join(" | "),
        "---|".repeat(cols.len())
    );
    let mut csv =
        format!("row,method,{},matching\n", cols.iter().map(|c| c.replace(',', ";")).collect::<Vec<_>>().join(","));
    let epe = |r: &RowResult| r.values.iter().find(|v| v.0 == "mean EPE").map(|v| v.1);
    let oracle = rows.iter().find(|r| r.name == "const_oracle").and_then(epe);
    for r in rows {
        let vals: Vec<String> =
            r.values.iter().map(|v| if v.1.is_nan() { "-".into() } else { format!("{:.3}", v.1) }).collect();
        let matching = match (oracle, epe(r), r.name.starts_with("const_")) {
            (_, _, true) => "-",
            (Some(o), Some(e), false) if e < o => "yes",
            (Some(_), Some(_), false) => "no (not under the oracle constant's EPE)",
            _ => "-",
        };
        md.push_str(&format!("| {} | {} | {matching} |\n", r.label, vals.join(" | ")));
        csv.push_str(&format!("{},{},{},{}\n", r.name, r.label, vals.join(","), matching.split(' ').next().unwrap()));
    }
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("ablation.md"), &md)
        .with_context(|| format!("cannot write {}", out.join("ablation.md").display()))?;
    std::fs::write(out.join("ablation.csv"), &csv)?;
    println!("{md}");
    Ok(())
}
