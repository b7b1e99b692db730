//! Data: the dataset layouts (PittsStereo-RGBNIR as the paper trains on, a plain folder layout and a
//! list file for users' own rigs, and procedural scenes), the preparation every sample gets (NIR to 3
//! channels, resize to the network size, optional random crop), the background loader, and the
//! simulators that make cross-spectral data with exact ground truth.

pub mod aligned;
pub mod folder;
pub mod loader;
pub mod nir;
pub mod pitts;
pub mod procedural;

use crate::config::{Config, DataFormat};
use crate::io::{Image, Pfm};
use crate::rng::Rng;
use anyhow::{bail, Result};
use std::path::PathBuf;
use std::sync::Arc;

/// One stereo pair as stored: VIS left (3 channels), NIR right (1 or 3), optional dense ground truth.
#[derive(Debug, Clone)]
pub struct RawPair {
    pub name: String,
    pub left_path: PathBuf,
    pub right_path: PathBuf,
    pub left: Image,
    pub right: Image,
    pub disp: Option<Pfm>,
    /// The left view in NIR, where the data renders it (procedural scenes): not an input, only for
    /// `loss.nir_oracle`.
    pub left_nir: Option<Image>,
}

/// A dataset: a numbered collection of stereo pairs that worker threads may load concurrently.
pub trait PairSource: Send + Sync {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// A short name for sample `i` (scene or key), for messages and outputs.
    fn name(&self, i: usize) -> String;
    fn load(&self, i: usize) -> Result<RawPair>;
}

/// Pairs held in memory (validation scenes rendered once, not at every validation).
pub struct MemorySource(pub Vec<RawPair>);

impl PairSource for MemorySource {
    fn len(&self) -> usize {
        self.0.len()
    }
    fn name(&self, i: usize) -> String {
        self.0[i].name.clone()
    }
    fn load(&self, i: usize) -> Result<RawPair> {
        Ok(self.0[i].clone())
    }
}

/// Checks the channel counts and that left and right agree in size, naming the files.
pub fn check_pair(p: &RawPair) -> Result<()> {
    if p.left.c != 3 && p.left.c != 1 {
        bail!("{}: {} channels (expected 1 or 3)", p.left_path.display(), p.left.c);
    }
    if p.right.c != 3 && p.right.c != 1 {
        bail!("{}: {} channels (expected 1 or 3)", p.right_path.display(), p.right.c);
    }
    if (p.left.w, p.left.h) != (p.right.w, p.right.h) {
        bail!(
            "left/right size mismatch: {} is {}x{} but {} is {}x{}",
            p.left_path.display(),
            p.left.w,
            p.left.h,
            p.right_path.display(),
            p.right.w,
            p.right.h
        );
    }
    if let Some(d) = &p.disp {
        if (d.w, d.h) != (p.left.w, p.left.h) {
            bail!("ground truth of {} is {}x{}, its left image {}x{}", p.name, d.w, d.h, p.left.w, p.left.h);
        }
    }
    Ok(())
}

/// How every training sample is prepared: resize to `size`, then (optionally) a random `crop`; with
/// `truth`, the ground-truth disparity too (for `loss.aux_disparity = "truth"`), and with `left_nir`
/// the left view's NIR rendering (for `loss.nir_oracle`).
#[derive(Debug, Clone, Copy)]
pub struct Prepare {
    pub size: (usize, usize),
    pub crop: Option<(usize, usize)>,
    pub truth: bool,
    pub left_nir: bool,
}

/// One prepared sample: left and right as 3-channel images, and where asked the true disparity (one
/// channel, pixels of the output) and the left view's NIR (3 channels), all under the same crop.
pub struct Prepared {
    pub left: Image,
    pub right: Image,
    pub disp: Option<Image>,
    pub left_nir: Option<Image>,
}

impl Prepare {
    pub fn from_config(cfg: &Config) -> Self {
        let crop = (cfg.data.crop_width > 0).then_some((cfg.data.crop_width as usize, cfg.data.crop_height as usize));
        let truth = cfg.loss.aux && cfg.loss.aux_disparity == crate::config::AuxDisparity::Truth;
        let left_nir = cfg.loss.nir_oracle;
        Prepare { size: (cfg.data.width as usize, cfg.data.height as usize), crop, truth, left_nir }
    }

    pub fn out_size(&self) -> (usize, usize) {
        self.crop.unwrap_or(self.size)
    }

    /// Left and right as 3-channel images of `out_size()`; the crop window is the same in both views
    /// (a crop keeps the horizontal epipolar geometry and the disparities).
    pub fn apply(&self, p: &RawPair, rng: &mut Rng) -> (Image, Image) {
        let s = self.prepare(p, rng);
        (s.left, s.right)
    }

    /// As `apply`, and where `truth` is set the left view's true disparity in pixels of the output
    /// (resized as the images, its values times the width ratio; NaN where the data has none, which
    /// includes pairs without ground truth); where `left_nir` is set the left view's NIR rendering
    /// (None where the data has none).
    pub fn prepare(&self, p: &RawPair, rng: &mut Rng) -> Prepared {
        let (w, h) = self.size;
        let l = p.left.to_rgb().resize(w, h);
        let r = p.right.to_rgb().resize(w, h);
        let d = self.truth.then(|| match &p.disp {
            Some(d) => {
                let valid = |v: f32| if v.is_finite() && v > 0.0 { v } else { f32::NAN };
                let data = d.data.iter().step_by(d.channels.max(1)).map(|&v| valid(v)).collect();
                let mut img = Image { c: 1, h: d.h, w: d.w, data }.resize(w, h);
                let ratio = w as f32 / d.w as f32;
                img.data.iter_mut().for_each(|v| *v *= ratio);
                img
            }
            None => Image { c: 1, h, w, data: vec![f32::NAN; w * h] },
        });
        let n = if self.left_nir { p.left_nir.as_ref().map(|n| n.to_rgb().resize(w, h)) } else { None };
        match self.crop {
            Some((cw, ch)) => {
                let x0 = rng.below(w - cw + 1);
                let y0 = rng.below(h - ch + 1);
                let crop = |i: Image| i.crop(x0, y0, cw, ch);
                Prepared { left: crop(l), right: crop(r), disp: d.map(crop), left_nir: n.map(crop) }
            }
            None => Prepared { left: l, right: r, disp: d, left_nir: n },
        }
    }
}

/// The training source the config names.
pub fn open_source(cfg: &Config) -> Result<Arc<dyn PairSource>> {
    let d = &cfg.data;
    let src: Arc<dyn PairSource> = match d.format {
        DataFormat::Procedural => Arc::new(
            procedural::ProceduralSource::new(
                d.procedural_count,
                d.procedural_seed,
                d.width as usize,
                d.height as usize,
            )
            .with_right(d.procedural_right),
        ),
        DataFormat::Folder => Arc::new(folder::FolderSource::open(std::path::Path::new(&d.root))?),
        DataFormat::List => Arc::new(folder::FolderSource::open_list(std::path::Path::new(&d.root))?),
        DataFormat::Pittsstereo => {
            let cols = if d.collections.is_empty() { None } else { Some(d.collections.clone()) };
            Arc::new(pitts::PittsSource::open(std::path::Path::new(&d.root), cols.as_deref(), false)?)
        }
    };
    if src.is_empty() {
        bail!("data: no stereo pairs found under {:?} (format {:?})", d.root, d.format);
    }
    Ok(src)
}
