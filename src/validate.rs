//! Validation during training: the instruments that tell "learned the mean" from "matches", and a
//! translator that translates from one that does not.
//!
//! - Matching: the pairs of `data.val` (procedural scenes of their own seed, a folder or list with
//!   `disp.pfm`, or a PittsStereo tree with keypoints) go through `eval`'s own code with the trainer's
//!   networks: EPE, RMSE, bad-1/2/3 (PittsStereo: per-class RMSE and Mean). Beside them, once, the two
//!   constants every learned row must beat: the untrained network's output and each pair's mean true
//!   disparity (an oracle).
//! - Translation: fake NIR G_B(F(VIS)) against a real or exactly known NIR image of the same view, as
//!   L1 and SSIM at the networks' input size. Sources: the pixel-aligned real RGB/NIR pairs of
//!   `data.translation_root`, and for procedural validation the scenes' own NIR rendering of the left
//!   view. The grey image and (for the real pairs) the fitted cubic RGB->NIR model are scored alike,
//!   once, as the references a translator must beat.
//! - Supervision: whether the SMN's NIR appearance term, fed with the current fake NIR of the left
//!   view, prefers the true disparity to the oracle constant: `sup_nir_ratio` = appearance at the true
//!   disparity / appearance at each scene's mean disparity (procedural validation; under 1: the loss
//!   points to the truth; at 1: matching cannot be learned from it). Beside it, once, the same ratio
//!   for the true NIR of the left view (a perfect translator) and for the grey image; and with
//!   `loss.nir_fit`, for the colour map fitted through the networks' own disparity (`*_fit`).
//!
//! Every value is a flat `(name, number)` so that it goes into `metrics.jsonl` and the curves as is.

use crate::config::{Config, Spectrum, ValFormat};
use crate::data::folder::FolderSource;
use crate::data::nir::NirModel;
use crate::data::pitts::PittsSource;
use crate::data::procedural::{pair_of, scene_views};
use crate::data::{MemorySource, PairSource};
use crate::eval::{
    dense_metrics, eval_dense, eval_pitts, mean_dense, oracle_constant, untrained_constant, DenseMetrics,
};
use crate::infer;
use crate::io::Image;
use crate::losses;
use crate::models::Networks;
use anyhow::{bail, Context, Result};
use std::path::Path;
use std::sync::Arc;
use tch::{Device, Kind};

/// A VIS image and the NIR image of the same view (one channel), both at the networks' input size.
pub struct AlignedPair {
    pub vis: Image,
    pub nir: Image,
}

pub enum Matching {
    Dense(Arc<dyn PairSource>),
    Pitts(PittsSource),
}

/// A procedural validation scene as the SMN's NIR supervision sees it: left VIS, its exact NIR
/// rendering, the right NIR view and the left view's true disparity (pixels).
pub struct ProceduralScene {
    pub vis: Image,
    pub nir: Image,
    pub right_nir: Image,
    pub disp: crate::io::Pfm,
}

pub struct Validator {
    pub matching: Option<Matching>,
    /// Real aligned RGB/NIR pairs (`data.translation_root`).
    pub aligned: Vec<AlignedPair>,
    /// Procedural validation scenes (up to `data.translation_count`).
    pub procedural: Vec<ProceduralScene>,
    /// Whether `procedural[i]` is pair i of `matching` (left VIS, right NIR): its disparity from the
    /// matching pass then serves the fit's scores too.
    pub shared_views: bool,
    /// Reference scores computed once (constants, grey, cubic model).
    pub references: Vec<(String, f64)>,
}

/// The metric names of a dense report, prefixed.
pub fn dense_values(prefix: &str, m: &DenseMetrics) -> Vec<(String, f64)> {
    vec![
        (format!("{prefix}_epe"), m.epe),
        (format!("{prefix}_rmse"), m.rmse),
        (format!("{prefix}_bad1"), m.bad1),
        (format!("{prefix}_bad2"), m.bad2),
        (format!("{prefix}_bad3"), m.bad3),
    ]
}

/// Mean L1 and mean SSIM (5x5) of two one-channel images of the same size, in [0, 1].
pub fn image_scores(a: &Image, b: &Image) -> (f64, f64) {
    let (ta, tb) = (a.to_tensor(), b.to_tensor());
    let l1 = losses::l1(&ta, &tb).double_value(&[]);
    let ssim = losses::ssim(&ta, &tb, 5).mean(Kind::Float).double_value(&[]);
    (l1, ssim)
}

/// Reads up to `max` pixel-aligned pairs `<key>_rgb.*` / `<key>_nir.*` from `root`, resized to w x h.
pub fn read_aligned(root: &Path, max: usize, w: usize, h: usize) -> Result<Vec<AlignedPair>> {
    // One pair at a time at full size: only the resized images are kept.
    crate::data::aligned::list_pairs(root)
        .context("data.translation_root")?
        .into_iter()
        .take(max)
        .map(|(key, rgb, nir)| {
            let (vis, nir) = crate::data::aligned::read_pair(&key, &rgb, &nir)?;
            Ok(AlignedPair { vis: vis.resize(w, h), nir: nir.resize(w, h) })
        })
        .collect()
}

/// (L1, SSIM) means of `f(vis)` against the NIR over (VIS, NIR) views.
fn score_views<'a>(
    views: impl ExactSizeIterator<Item = (&'a Image, &'a Image)>,
    mut f: impl FnMut(&Image) -> Result<Image>,
) -> Result<(f64, f64)> {
    let made = views.map(|(vis, nir)| Ok((f(vis)?, nir))).collect::<Result<Vec<_>>>()?;
    Ok(mean_scores(made.iter().map(|(m, nir)| (m, *nir))))
}

/// (L1, SSIM) means of images against their NIR, over (image, NIR) pairs.
fn mean_scores<'a>(pairs: impl ExactSizeIterator<Item = (&'a Image, &'a Image)>) -> (f64, f64) {
    let n = pairs.len().max(1) as f64;
    let (mut l1, mut ssim) = (0.0, 0.0);
    for (img, nir) in pairs {
        let (a, b) = image_scores(img, nir);
        l1 += a;
        ssim += b;
    }
    (l1 / n, ssim / n)
}

/// `score_views` over aligned pairs.
fn score_pairs(pairs: &[AlignedPair], f: impl FnMut(&Image) -> Result<Image>) -> Result<(f64, f64)> {
    score_views(pairs.iter().map(|p| (&p.vis, &p.nir)), f)
}

/// `score_views` over procedural scenes: the left view's translation against its exact NIR.
fn score_scenes(scenes: &[ProceduralScene], f: impl FnMut(&Image) -> Result<Image>) -> Result<(f64, f64)> {
    score_views(scenes.iter().map(|s| (&s.vis, &s.nir)), f)
}

/// The SMN's appearance term (SSIM + L1, the loss's own weights) of the left image `left` against the
/// right view rebuilt at the true disparity `gt`, divided by the same at the scene's mean disparity.
/// Under 1: this supervision prefers the truth to the best constant.
pub fn supervision_ratio(left: &Image, right: &Image, gt: &crate::io::Pfm, wt: &losses::SmnWeights) -> f64 {
    let (l, r) = (left.to_grey().to_tensor(), right.to_grey().to_tensor());
    let d = tch::Tensor::from_slice(&gt.data).view([1, 1, gt.h as i64, gt.w as i64]);
    let ap = |d: &tch::Tensor| {
        let (rec, mask) = crate::warp::rebuild_left(&r, d);
        losses::appearance(&l, &rec, &mask, wt.ssim_alpha, wt.window).double_value(&[])
    };
    let mean = gt.data.iter().map(|&v| v as f64).sum::<f64>() / gt.data.len().max(1) as f64;
    ap(&d) / ap(&d.full_like(mean)).max(1e-12)
}

/// The left view's NIR as `loss.nir_fit` gives it to the SMN, for a validation scene: its colour map
/// (and that of `fake`, the scene's fake NIR, where the fit takes it) fitted to the right NIR through
/// the networks' own predicted disparity (`disp`, where the matching pass has it already).
fn fitted_nir(
    nets: &Networks,
    cfg: &Config,
    device: Device,
    s: &ProceduralScene,
    fake: Option<&Image>,
    disp: Option<&crate::io::Pfm>,
) -> Result<Image> {
    let inferred;
    let d = match disp {
        Some(d) => d,
        None => {
            inferred = infer::disparity(nets, cfg, device, &s.vis, &s.right_nir)?;
            &inferred
        }
    };
    let fake = fake.map(|f| f.to_tensor());
    let d = tch::Tensor::from_slice(&d.data).view([1, 1, d.h as i64, d.w as i64]);
    let fit = crate::colour_fit::nir_through_disparity(
        &s.vis.to_rgb().to_tensor(),
        &s.right_nir.to_tensor(),
        fake.as_ref(),
        &d,
        cfg.loss.nir_fit_tile,
    );
    Image::from_tensor(&fit)
}

impl Validator {
    /// The validator the config asks for (None when `data.val` is none and no translation root is set).
    pub fn open(cfg: &Config) -> Result<Option<Validator>> {
        let d = &cfg.data;
        let (w, h) = (d.width as usize, d.height as usize);
        // Procedural scenes are rendered once, here, for the matching pairs and the translation scores.
        let views: Vec<_> = match d.val {
            ValFormat::Procedural => (0..d.val_count as u64).map(|i| scene_views(d.val_seed, i, w, h)).collect(),
            _ => vec![],
        };
        let procedural: Vec<ProceduralScene> = views
            .iter()
            .take(d.translation_count)
            .map(|v| ProceduralScene {
                vis: v.left_vis.clone(),
                nir: v.left_nir.clone(),
                right_nir: v.right_nir.clone(),
                disp: v.disp.clone(),
            })
            .collect();
        let shared_views = d.val == ValFormat::Procedural && d.procedural_right == Spectrum::Nir;
        let matching = match d.val {
            ValFormat::None => None,
            ValFormat::Procedural => Some(Matching::Dense(Arc::new(MemorySource(
                views
                    .into_iter()
                    .enumerate()
                    .map(|(i, v)| pair_of(v, d.val_seed, i as u64, d.procedural_right))
                    .collect(),
            )))),
            ValFormat::Folder => Some(Matching::Dense(Arc::new(FolderSource::open(Path::new(&d.val_root))?))),
            ValFormat::List => Some(Matching::Dense(Arc::new(FolderSource::open_list(Path::new(&d.val_root))?))),
            ValFormat::Pittsstereo => Some(Matching::Pitts(PittsSource::open(Path::new(&d.val_root), None, true)?)),
        };
        let aligned = if d.translation_root.is_empty() {
            vec![]
        } else {
            read_aligned(Path::new(&d.translation_root), d.translation_count, w, h)?
        };
        if matching.is_none() && aligned.is_empty() {
            return Ok(None);
        }
        let mut v = Validator { matching, aligned, procedural, shared_views, references: vec![] };
        v.references = v.reference_scores(cfg)?;
        Ok(Some(v))
    }

    /// The constants and the grey / cubic translations, scored once.
    fn reference_scores(&self, cfg: &Config) -> Result<Vec<(String, f64)>> {
        let mut out = vec![];
        if let Some(Matching::Dense(src)) = &self.matching {
            // One pass over the pairs with ground truth, both constants scored on each.
            let (mut untrained, mut oracle) = (vec![], vec![]);
            for i in 0..src.len() {
                let p = src.load(i)?;
                if let Some(gt) = &p.disp {
                    untrained.push(dense_metrics(&untrained_constant(gt.w, gt.h, cfg.model.eta).data, &gt.data));
                    oracle.push(dense_metrics(&oracle_constant(gt).data, &gt.data));
                }
            }
            if oracle.is_empty() {
                bail!("data.val: no validation pair has ground truth");
            }
            out.extend(dense_values("const_untrained", &mean_dense(&untrained)));
            out.extend(dense_values("const_oracle", &mean_dense(&oracle)));
        }
        let grey = |v: &Image| Ok(v.to_grey());
        if !self.aligned.is_empty() {
            let (l1, ssim) = score_pairs(&self.aligned, grey)?;
            out.extend([("trans_real_l1_grey".into(), l1), ("trans_real_ssim_grey".into(), ssim)]);
            let cubic = NirModel::default();
            let (l1, ssim) = score_pairs(&self.aligned, |v| Ok(cubic.render(v)))?;
            out.extend([("trans_real_l1_cubic".into(), l1), ("trans_real_ssim_cubic".into(), ssim)]);
        }
        if !self.procedural.is_empty() {
            let (l1, ssim) = score_scenes(&self.procedural, grey)?;
            out.extend([("trans_proc_l1_grey".into(), l1), ("trans_proc_ssim_grey".into(), ssim)]);
            let greys: Vec<Image> = self.procedural.iter().map(|s| s.vis.to_grey()).collect();
            out.push((
                "sup_nir_ratio_true".into(),
                self.mean_supervision_ratio(cfg, self.procedural.iter().map(|s| &s.nir)),
            ));
            out.push(("sup_nir_ratio_grey".into(), self.mean_supervision_ratio(cfg, &greys)));
            // The best per-pixel colour map (a cubic fitted to these scenes' own true NIR): what a
            // translator that only recolours can reach.
            let fit = NirModel::fit(self.procedural.iter().map(|s| (&s.vis, &s.nir)))?;
            let fits: Vec<Image> = self.procedural.iter().map(|s| fit.render(&s.vis)).collect();
            let (l1, ssim) = mean_scores(fits.iter().zip(self.procedural.iter().map(|s| &s.nir)));
            out.extend([("trans_proc_l1_colourmap".into(), l1), ("trans_proc_ssim_colourmap".into(), ssim)]);
            out.push(("sup_nir_ratio_colourmap".into(), self.mean_supervision_ratio(cfg, &fits)));
        }
        Ok(out)
    }

    /// `supervision_ratio` of each scene's left image in `lefts` (in scene order) against its right NIR,
    /// averaged.
    fn mean_supervision_ratio<'a>(&self, cfg: &Config, lefts: impl IntoIterator<Item = &'a Image>) -> f64 {
        let wt = losses::SmnWeights::from(&cfg.loss);
        let sum: f64 = lefts
            .into_iter()
            .zip(&self.procedural)
            .map(|(l, s)| supervision_ratio(l, &s.right_nir, &s.disp, &wt))
            .sum();
        sum / self.procedural.len().max(1) as f64
    }

    /// Scores the networks: matching metrics (`val_*`) and translation metrics (`trans_*`).
    pub fn run(&self, nets: &Networks, cfg: &Config, device: Device) -> Result<Vec<(String, f64)>> {
        let mut out = vec![];
        let predict = |p: &crate::data::RawPair| infer::disparity(nets, cfg, device, &p.left, &p.right);
        // The matching pass's disparities, in pair order, where the procedural scenes are its pairs.
        let mut matched = vec![];
        match &self.matching {
            Some(Matching::Dense(src)) => {
                // Only the first `procedural.len()` pairs are procedural scenes the fit scores.
                let keep = if self.shared_views { self.procedural.len() } else { 0 };
                let predict = |p: &crate::data::RawPair| {
                    let d = predict(p)?;
                    if matched.len() < keep {
                        matched.push(d.clone());
                    }
                    Ok(d)
                };
                let r = eval_dense(src.as_ref(), predict, || {})?;
                out.extend(dense_values("val", &r.mean));
            }
            Some(Matching::Pitts(src)) => {
                let r = eval_pitts(src, predict, || {})?;
                for (name, rmse, n) in &r.classes {
                    if *n > 0 {
                        out.push((format!("val_rmse_{}", name.to_lowercase()), *rmse));
                    }
                }
                out.push(("val_mean_rmse".into(), r.mean));
            }
            None => {}
        }
        // The fake NIR of each procedural scene, once, for the translation scores and the fit's.
        let mut proc_fakes: Option<Vec<Image>> = None;
        if nets.gan.is_some() {
            let fake = |v: &Image| -> Result<Image> {
                Ok(infer::fake_nir(nets, cfg, device, v)?.expect("the networks have a translator"))
            };
            if !self.aligned.is_empty() {
                let (l1, ssim) = score_pairs(&self.aligned, fake)?;
                out.extend([("trans_real_l1".into(), l1), ("trans_real_ssim".into(), ssim)]);
            }
            if !self.procedural.is_empty() {
                // One translation per scene, for both scores.
                let fakes = self.procedural.iter().map(|s| fake(&s.vis)).collect::<Result<Vec<_>>>()?;
                let (l1, ssim) = mean_scores(fakes.iter().zip(self.procedural.iter().map(|s| &s.nir)));
                let ratio = self.mean_supervision_ratio(cfg, &fakes);
                out.extend([
                    ("trans_proc_l1".into(), l1),
                    ("trans_proc_ssim".into(), ssim),
                    ("sup_nir_ratio".into(), ratio),
                ]);
                proc_fakes = Some(fakes);
            }
        }
        if cfg.loss.nir_fit && !self.procedural.is_empty() {
            // What `loss.nir_fit` gives the SMN's NIR term: each scene's colour map fitted through the
            // networks' own disparity, scored like the fake NIR.
            let fakes = proc_fakes.as_ref().filter(|_| cfg.loss.nir_fit_fake);
            let fits = (0..self.procedural.len())
                .map(|i| fitted_nir(nets, cfg, device, &self.procedural[i], fakes.map(|f| &f[i]), matched.get(i)))
                .collect::<Result<Vec<_>>>()?;
            let (l1, ssim) = mean_scores(fits.iter().zip(self.procedural.iter().map(|s| &s.nir)));
            out.extend([
                ("trans_proc_ssim_fit".into(), ssim),
                ("trans_proc_l1_fit".into(), l1),
                ("sup_nir_ratio_fit".into(), self.mean_supervision_ratio(cfg, &fits)),
            ]);
        }
        Ok(out)
    }

    /// The headline number that picks the best checkpoint (lower is better): EPE, or the PittsStereo Mean.
    pub fn score(values: &[(String, f64)]) -> Option<f64> {
        values.iter().find(|(k, _)| k == "val_epe" || k == "val_mean_rmse").map(|v| v.1)
    }
}

/// The translation score on aligned RGB/NIR pairs for `eval --format aligned`: (method, L1, SSIM) for
/// the fake NIR of the networks (where they have a translator), the grey image and the cubic model.
pub fn aligned_report(
    nets: &Networks,
    cfg: &Config,
    device: Device,
    root: &Path,
    max: usize,
) -> Result<Vec<(String, f64, f64)>> {
    let pairs = read_aligned(root, max, cfg.data.width as usize, cfg.data.height as usize)?;
    let mut out = vec![];
    if nets.gan.is_some() {
        let (l1, ssim) = score_pairs(&pairs, |v| Ok(infer::fake_nir(nets, cfg, device, v)?.expect("a translator")))?;
        out.push(("fake NIR G_B(F(VIS))".to_string(), l1, ssim));
    }
    let (l1, ssim) = score_pairs(&pairs, |v| Ok(v.to_grey()))?;
    out.push(("grey (mean of R, G, B)".to_string(), l1, ssim));
    let cubic = NirModel::default();
    let (l1, ssim) = score_pairs(&pairs, |v| Ok(cubic.render(v)))?;
    out.push(("cubic RGB->NIR model (fitted on these pairs)".to_string(), l1, ssim));
    Ok(out)
}
