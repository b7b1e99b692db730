//! Cross-spectral stereo pairs with real VIS and NIR appearance and exact ground truth, made from
//! pixel-aligned real RGB/NIR pairs (the same scene through two filters, as EPFL RGB-NIR).
//!
//! The right view is the real NIR image as it was taken. The left view is the real RGB image warped
//! by a known disparity field: left pixel (x, y) shows what right pixel (x - d(x, y), y) shows, so
//! the ground truth `d = x_left - x_right` holds at every left pixel by construction, and the NIR
//! appearance is the camera's own (not a per-pixel function of the RGB, as `simulate render`'s
//! cubic model is, which a colour fit can represent exactly). The field has the procedural scenes'
//! shape and ranges (a background plane, far at the top and nearer at the bottom, and 2-5
//! fronto-parallel rectangles or ellipses in front of it, up to a tenth of the width), defined in
//! left-view coordinates of the output size. The warp samples the RGB image at its full resolution
//! (linear in x), then both views are shrunk to the output size by area averaging, so the sampling
//! blurs by at most a few hundredths of an output pixel. Where x - d falls left of the image the
//! edge column is repeated (those left pixels have no match, as at any stereo pair's left edge).
//! A content edge does not follow a depth edge here: the depth is the field's, not the scene's.

use super::procedural::{Plane, Region};
use crate::config::Spectrum;
use crate::io::{read_image, Image, Pfm};
use crate::rng::Rng;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The pixel-aligned pairs `<key>_rgb.*` / `<key>_nir.*` under `root`, in key order: (key, RGB path, NIR path).
pub fn list_pairs(root: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>> {
    let mut keys: Vec<(String, PathBuf, PathBuf)> = std::fs::read_dir(root)
        .with_context(|| format!("cannot list {}", root.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            let (stem, ext) = name.rsplit_once('.')?;
            stem.strip_suffix("_rgb").map(|k| (k.to_string(), e.path(), root.join(format!("{k}_nir.{ext}"))))
        })
        .collect();
    keys.sort();
    if keys.is_empty() {
        bail!("{}: no <key>_rgb.* / <key>_nir.* pairs", root.display());
    }
    Ok(keys)
}

/// Reads one aligned pair at its own size: the RGB (3 channels) and the NIR (1 channel).
pub fn read_pair(key: &str, rgb_path: &Path, nir_path: &Path) -> Result<(Image, Image)> {
    let vis = read_image(rgb_path)?;
    let nir = read_image(nir_path).with_context(|| format!("the NIR image of aligned pair {key}"))?;
    if (vis.w, vis.h) != (nir.w, nir.h) {
        bail!("{} is {}x{} but {} is {}x{}", rgb_path.display(), vis.w, vis.h, nir_path.display(), nir.w, nir.h);
    }
    if vis.c != 3 {
        bail!("{}: {} channels (expected colour)", rgb_path.display(), vis.c);
    }
    Ok((vis, nir.to_grey()))
}

/// Reads up to `max` aligned pairs under `root` in key order: (key, RGB, NIR).
pub fn read_pairs(root: &Path, max: usize) -> Result<Vec<(String, Image, Image)>> {
    list_pairs(root)?
        .into_iter()
        .take(max)
        .map(|(key, rgb, nir)| read_pair(&key, &rgb, &nir).map(|(v, n)| (key, v, n)))
        .collect()
}

/// One generated pair: the left view in VIS (the input) and in NIR (the same warp of the real NIR: what
/// a perfect translator would give), the right view in NIR (the real image) and in VIS (the same-spectrum
/// control), and the disparity of the left view, all at the output size.
pub struct AlignedViews {
    pub left_vis: Image,
    pub left_nir: Image,
    pub right_vis: Image,
    pub right_nir: Image,
    pub disp: Pfm,
}

impl AlignedViews {
    /// The right view in `right`'s spectrum.
    pub fn right(&self, right: Spectrum) -> &Image {
        match right {
            Spectrum::Nir => &self.right_nir,
            Spectrum::Vis => &self.right_vis,
        }
    }
}

/// The disparity field of pair `index` of `seed`, in output pixels of a `w` x `h` left view, as a
/// function of output coordinates (pixel centres at integers): the procedural scenes' plane and 2-5
/// of their regions.
pub fn field(seed: u64, index: u64, w: usize, h: usize) -> impl Fn(f64, f64) -> f64 {
    let mut rng = Rng::derive(seed, &[index, 0xA1_16ED]);
    let (wf, hf) = (w as f64, h as f64);
    let plane = Plane::random(&mut rng, wf, hf);
    let mut regions: Vec<Region> = (0..2 + rng.below(4)).map(|_| Region::random(&mut rng, wf, hf, &plane)).collect();
    // The nearest region that covers a pixel is the one seen there.
    regions.sort_by(|a, b| b.disp.total_cmp(&a.disp));
    move |x: f64, y: f64| regions.iter().find(|r| r.covers(x, y)).map_or_else(|| plane.disp(y), |r| r.disp)
}

/// Samples every channel of `img` at (x, y) for fractional x (linear), integer y, the edge repeated.
fn sample_row(img: &Image, x: f64, y: usize, out: &mut [f32]) {
    let x = x.clamp(0.0, (img.w - 1) as f64);
    let x0 = x.floor() as usize;
    let x1 = (x0 + 1).min(img.w - 1);
    let t = (x - x0 as f64) as f32;
    for (c, o) in out.iter_mut().enumerate() {
        *o = img.at(c, y, x0) * (1.0 - t) + img.at(c, y, x1) * t;
    }
}

/// Warps the full-resolution `img` into the left view of the field `d` (output pixels of `w` x `h`).
fn warp_left(img: &Image, d: &impl Fn(f64, f64) -> f64, w: usize, h: usize) -> Image {
    let (sx, sy) = (w as f64 / img.w as f64, h as f64 / img.h as f64);
    let mut out = Image::new(img.c, img.h, img.w);
    let mut px = vec![0f32; img.c];
    for y in 0..img.h {
        let yo = (y as f64 + 0.5) * sy - 0.5;
        for x in 0..img.w {
            let xo = (x as f64 + 0.5) * sx - 0.5;
            // The field's disparity in full-resolution pixels.
            let dx = d(xo, yo) / sx;
            sample_row(img, x as f64 - dx, y, &mut px);
            for (c, v) in px.iter().enumerate() {
                out.set(c, y, x, *v);
            }
        }
    }
    out
}

/// The pair `index` of `seed` made from the aligned `rgb` (3 channels) and `nir` (1 channel) images of one
/// scene (same size), at `w` x `h`.
pub fn aligned_views(rgb: &Image, nir: &Image, seed: u64, index: u64, w: usize, h: usize) -> AlignedViews {
    assert_eq!((rgb.c, nir.c), (3, 1), "aligned_views takes an RGB and a one-channel NIR image");
    assert_eq!((rgb.w, rgb.h), (nir.w, nir.h), "aligned_views takes images of the same size");
    let d = field(seed, index, w, h);
    let mut disp = vec![0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            disp[y * w + x] = d(x as f64, y as f64) as f32;
        }
    }
    AlignedViews {
        left_vis: warp_left(rgb, &d, w, h).resize(w, h),
        left_nir: warp_left(nir, &d, w, h).resize(w, h),
        right_vis: rgb.resize(w, h),
        right_nir: nir.resize(w, h),
        disp: Pfm::grey(w, h, disp),
    }
}
