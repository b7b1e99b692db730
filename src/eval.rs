//! Evaluation (paper, "Benchmark Results"): on PittsStereo-RGBNIR, the RMSE of disparity per material
//! class (Common, Light, Glass, Glossy, Vegetation, Skin, Clothing, Bag) at sparse keypoints and Mean,
//! the unweighted mean of the 8 RMSEs (as Table 1); on dense ground truth (PFM, inf = none), RMSE,
//! mean end-point error and bad-1/2/3 per scene and overall. Metrics are pure functions of arrays.

use crate::data::pitts::{read_keypoints, Keypoint, PittsSource, CLASSES};
use crate::data::{PairSource, RawPair};
use crate::io::Pfm;
use anyhow::{bail, Result};
use serde::Serialize;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DenseMetrics {
    pub rmse: f64,
    pub epe: f64,
    pub bad1: f64,
    pub bad2: f64,
    pub bad3: f64,
    /// KITTI's D1: percent of pixels whose error exceeds both 3 px and 5 % of the true disparity.
    pub d1: f64,
    /// Pixels with ground truth.
    pub valid: usize,
}

/// Metrics over the pixels where the ground truth is finite (bad-N in percent).
pub fn dense_metrics(pred: &[f32], gt: &[f32]) -> DenseMetrics {
    let (mut se, mut ae, mut b1, mut b2, mut b3, mut d1, mut n) = (0f64, 0f64, 0usize, 0usize, 0usize, 0usize, 0usize);
    for (&p, &g) in pred.iter().zip(gt) {
        if !g.is_finite() {
            continue;
        }
        let e = (p as f64 - g as f64).abs();
        let e = if e.is_finite() { e } else { f64::INFINITY };
        se += e * e;
        ae += e;
        b1 += (e > 1.0) as usize;
        b2 += (e > 2.0) as usize;
        b3 += (e > 3.0) as usize;
        d1 += (e > 3.0 && e > 0.05 * (g as f64).abs()) as usize;
        n += 1;
    }
    let nf = n.max(1) as f64;
    DenseMetrics {
        rmse: (se / nf).sqrt(),
        epe: ae / nf,
        bad1: 100.0 * b1 as f64 / nf,
        bad2: 100.0 * b2 as f64 / nf,
        bad3: 100.0 * b3 as f64 / nf,
        d1: 100.0 * d1 as f64 / nf,
        valid: n,
    }
}

/// The untrained network's prediction for a `w` x `h` pair: eta of the width everywhere (its raw
/// predictions start at their bias of 1), in pixels.
pub fn untrained_constant(w: usize, h: usize, eta: f64) -> Pfm {
    Pfm::grey(w, h, vec![(eta.clamp(0.0, 1.0) * w as f64) as f32; w * h])
}

/// The oracle constant: the mean of the finite ground truth everywhere. It reads the ground truth, so
/// it is the best a model that does not match can do in EPE-like terms; a row that does not beat it is
/// not matching.
pub fn oracle_constant(gt: &Pfm) -> Pfm {
    let finite: Vec<f64> = gt.data.iter().filter(|v| v.is_finite()).map(|&v| v as f64).collect();
    let mean = finite.iter().sum::<f64>() / finite.len().max(1) as f64;
    Pfm::grey(gt.w, gt.h, vec![mean as f32; gt.w * gt.h])
}

#[derive(Debug, Clone, Serialize)]
pub struct DenseReport {
    pub scenes: Vec<(String, DenseMetrics)>,
    /// The unweighted mean over scenes.
    pub mean: DenseMetrics,
    pub seconds_per_pair: f64,
}

pub fn mean_dense(ms: &[DenseMetrics]) -> DenseMetrics {
    let n = ms.len().max(1) as f64;
    let avg = |f: fn(&DenseMetrics) -> f64| ms.iter().map(f).sum::<f64>() / n;
    DenseMetrics {
        rmse: avg(|m| m.rmse),
        epe: avg(|m| m.epe),
        bad1: avg(|m| m.bad1),
        bad2: avg(|m| m.bad2),
        bad3: avg(|m| m.bad3),
        d1: avg(|m| m.d1),
        valid: ms.iter().map(|m| m.valid).sum(),
    }
}

/// Dense evaluation of every pair of `src` that has ground truth, with `predict` giving pixels.
pub fn eval_dense(
    src: &dyn PairSource,
    mut predict: impl FnMut(&RawPair) -> Result<Pfm>,
    mut progress: impl FnMut(),
) -> Result<DenseReport> {
    let mut scenes = vec![];
    let mut secs = 0.0;
    for i in 0..src.len() {
        let p = src.load(i)?;
        let Some(gt) = &p.disp else {
            tracing::warn!("{}: no disp.pfm, not evaluated", p.name);
            progress();
            continue;
        };
        let t0 = std::time::Instant::now();
        let pred = predict(&p)?;
        secs += t0.elapsed().as_secs_f64();
        scenes.push((p.name.clone(), dense_metrics(&pred.data, &gt.data)));
        progress();
    }
    if scenes.is_empty() {
        bail!("no pair with ground truth (disp.pfm) to evaluate");
    }
    let mean = mean_dense(&scenes.iter().map(|s| s.1.clone()).collect::<Vec<_>>());
    let n = scenes.len() as f64;
    Ok(DenseReport { scenes, mean, seconds_per_pair: secs / n })
}

#[derive(Debug, Clone, Serialize)]
pub struct MaterialReport {
    /// (class name, RMSE in pixels, points) in the order of `CLASSES`; RMSE is NaN without points.
    pub classes: Vec<(String, f64, usize)>,
    /// The unweighted mean of the per-class RMSEs (over the classes that have points).
    pub mean: f64,
    pub pairs: usize,
    pub seconds_per_pair: f64,
}

/// Accumulates squared errors per class at keypoints of one pair: prediction max(0, d) in pixels.
pub fn accumulate_keypoints(pred: &Pfm, kps: &[Keypoint], sums: &mut [(f64, usize); 8]) {
    for k in kps {
        let (x, y) = k.pixel(pred.w, pred.h);
        let p = pred.data[y * pred.w + x].max(0.0) as f64;
        let gt = k.d * pred.w as f64;
        sums[k.class].0 += (p - gt).powi(2);
        sums[k.class].1 += 1;
    }
}

pub fn material_report(sums: &[(f64, usize); 8], pairs: usize, secs: f64) -> MaterialReport {
    let classes: Vec<(String, f64, usize)> = CLASSES
        .iter()
        .zip(sums)
        .map(|(n, (se, c))| (n.to_string(), if *c > 0 { (se / *c as f64).sqrt() } else { f64::NAN }, *c))
        .collect();
    let present: Vec<f64> = classes.iter().filter(|c| c.2 > 0).map(|c| c.1).collect();
    let mean = present.iter().sum::<f64>() / present.len().max(1) as f64;
    MaterialReport { classes, mean, pairs, seconds_per_pair: secs / pairs.max(1) as f64 }
}

/// Per-material evaluation on PittsStereo pairs with keypoint files.
pub fn eval_pitts(
    src: &PittsSource,
    mut predict: impl FnMut(&RawPair) -> Result<Pfm>,
    mut progress: impl FnMut(),
) -> Result<MaterialReport> {
    let mut sums = [(0.0, 0usize); 8];
    let (mut pairs, mut secs) = (0, 0.0);
    for (i, e) in src.entries.iter().enumerate() {
        if !e.keypoints.exists() {
            progress();
            continue;
        }
        let kps = read_keypoints(&e.keypoints)?;
        let p = src.load(i)?;
        let t0 = std::time::Instant::now();
        let pred = predict(&p)?;
        secs += t0.elapsed().as_secs_f64();
        accumulate_keypoints(&pred, &kps, &mut sums);
        pairs += 1;
        progress();
    }
    if pairs == 0 {
        bail!("no PittsStereo pair with a Keypoint file to evaluate");
    }
    Ok(material_report(&sums, pairs, secs))
}

fn f(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else {
        format!("{v:.2}")
    }
}

pub fn material_markdown(name: &str, r: &MaterialReport) -> String {
    let mut s = String::from("| Method |");
    for c in CLASSES {
        s.push_str(&format!(" {c} |"));
    }
    s.push_str(" Mean | Time (s) |\n|---|");
    s.push_str(&"---|".repeat(CLASSES.len() + 2));
    s.push_str(&format!("\n| {name} |"));
    for c in &r.classes {
        s.push_str(&format!(" {} |", f(c.1)));
    }
    s.push_str(&format!(" {} | {:.3} |\n", f(r.mean), r.seconds_per_pair));
    s.push_str("\nPoints per class: ");
    s.push_str(&r.classes.iter().map(|c| format!("{} {}", c.0, c.2)).collect::<Vec<_>>().join(", "));
    s.push('\n');
    s
}

pub fn dense_markdown(r: &DenseReport) -> String {
    let mut s = String::from("| Scene | RMSE (px) | EPE (px) | bad-1 (%) | bad-2 (%) | bad-3 (%) | D1 (%) | valid px |\n|---|---|---|---|---|---|---|---|\n");
    let row = |n: &str, m: &DenseMetrics| {
        format!(
            "| {n} | {:.2} | {:.2} | {:.1} | {:.1} | {:.1} | {:.1} | {} |\n",
            m.rmse, m.epe, m.bad1, m.bad2, m.bad3, m.d1, m.valid
        )
    };
    for (n, m) in &r.scenes {
        s.push_str(&row(n, m));
    }
    s.push_str(&row("**mean of scenes**", &r.mean));
    s.push_str(&format!("\n{:.3} s per pair\n", r.seconds_per_pair));
    s
}

/// The evaluation data of `eval` and `ablate`: a folder layout with dense ground truth, or a PittsStereo
/// tree with keypoints.
pub enum EvalSource {
    Dense(crate::data::folder::FolderSource),
    Pitts(PittsSource),
}

/// What an `EvalSource` reports.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum Report {
    Dense(DenseReport),
    Materials(MaterialReport),
}

impl EvalSource {
    /// `data` in `format` (folder or pittsstereo; PittsStereo's `collections`, default its test ones).
    pub fn open(
        data: &std::path::Path,
        format: crate::config::DataFormat,
        collections: Option<&[String]>,
    ) -> Result<Self> {
        use crate::config::DataFormat;
        Ok(match format {
            DataFormat::Folder => EvalSource::Dense(crate::data::folder::FolderSource::open(data)?),
            DataFormat::Pittsstereo => EvalSource::Pitts(PittsSource::open(data, collections, true)?),
            f => bail!("evaluation data in format {f:?} is not supported (folder or pittsstereo)"),
        })
    }

    pub fn len(&self) -> usize {
        match self {
            EvalSource::Dense(s) => s.entries.len(),
            EvalSource::Pitts(s) => s.entries.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Scores `predict` (disparity in pixels) on every pair, calling `progress` after each.
    pub fn run(&self, predict: impl FnMut(&RawPair) -> Result<Pfm>, progress: impl FnMut()) -> Result<Report> {
        Ok(match self {
            EvalSource::Dense(s) => Report::Dense(eval_dense(s, predict, progress)?),
            EvalSource::Pitts(s) => Report::Materials(eval_pitts(s, predict, progress)?),
        })
    }
}
