//! Procedural cross-spectral stereo scenes with exact dense ground truth, deterministic from a seed:
//! the embedded default data of the README's main command, and a user's sanity check.
//!
//! A scene is a textured background (a slanted plane, far at the top and nearer at the bottom, like a
//! ground plane) and 4-8 fronto-parallel objects at known disparities in front of it, with occlusions.
//! Textures are continuous value-noise functions of left-image coordinates, so the right view
//! (NIR) at x_r sees the surface point x_l = x_r + d: the ground truth (disparity of the left view, in
//! pixels, `d = x_left - x_right`) is exact. Materials change appearance between spectra as in real NIR:
//! generic paint follows the real-fitted RGB->NIR model (`nir.rs`), vegetation is dark green in VIS and
//! bright in NIR, dark clothing turns bright, lights blaze in NIR, and printed patterns are visible in
//! VIS only. Appearance is shading times albedo: the shading (geometry) is shared by both spectra, the
//! albedo is each material's own in each (see `Surface::shade`). The NIR camera has its own gain and
//! offset.

use super::nir::NirModel;
use super::{PairSource, RawPair};
use crate::config::Spectrum;
use crate::io::{Image, Pfm};
use crate::rng::Rng;
use anyhow::Result;
use std::path::PathBuf;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Material {
    Paint,
    Vegetation,
    DarkCloth,
    Light,
    /// A pattern printed in VIS-absorbing, NIR-transparent ink: texture in VIS, flat in NIR.
    Print,
}

#[derive(Debug, Clone)]
struct Surface {
    material: Material,
    colour: [f64; 3],
    /// Texture cell size in pixels and noise seed.
    cell: f64,
    tex_seed: u64,
    stripes: Option<f64>,
}

/// The background's disparity: a plane, far at the top and nearer at the bottom (like a ground plane),
/// in pixels of a `w` x `h` left view. Shared with `aligned`'s fields.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Plane {
    far: f64,
    near: f64,
    hf: f64,
}

impl Plane {
    pub(crate) fn random(rng: &mut Rng, wf: f64, hf: f64) -> Self {
        let far = rng.range_f(0.005, 0.02) * wf;
        let near = far + rng.range_f(0.005, 0.03) * wf;
        Plane { far, near, hf }
    }

    pub(crate) fn disp(&self, y: f64) -> f64 {
        self.far + (self.near - self.far) * (y / (self.hf - 1.0).max(1.0))
    }
}

/// A fronto-parallel rectangle or ellipse in front of the plane, up to a tenth of the width in
/// disparity, in left-view coordinates. Shared with `aligned`'s fields.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Region {
    ellipse: bool,
    cx: f64,
    cy: f64,
    rx: f64,
    ry: f64,
    pub(crate) disp: f64,
}

impl Region {
    pub(crate) fn random(rng: &mut Rng, wf: f64, hf: f64, plane: &Plane) -> Self {
        let d_max = 0.1 * wf;
        Region {
            ellipse: rng.uniform() < 0.4,
            cx: rng.range_f(0.05, 0.95) * wf,
            cy: rng.range_f(0.1, 0.95) * hf,
            rx: rng.range_f(0.05, 0.2) * wf,
            ry: rng.range_f(0.06, 0.25) * hf,
            disp: rng.range_f(plane.near + 1.0, d_max.max(plane.near + 2.0)),
        }
    }

    pub(crate) fn covers(&self, x: f64, y: f64) -> bool {
        let (u, v) = ((x - self.cx) / self.rx, (y - self.cy) / self.ry);
        if self.ellipse {
            u * u + v * v <= 1.0
        } else {
            u.abs() <= 1.0 && v.abs() <= 1.0
        }
    }
}

#[derive(Debug, Clone)]
struct Object {
    surface: Surface,
    region: Region,
}

fn hash(ix: i64, iy: i64, seed: u64) -> f64 {
    let mut r = Rng::derive(seed, &[ix as u64, iy as u64]);
    r.uniform()
}

/// Smooth value noise in [0, 1] with 3 octaves, cell size `cell` pixels.
fn fbm(x: f64, y: f64, cell: f64, seed: u64) -> f64 {
    let mut total = 0.0;
    let mut amp = 0.5;
    let mut norm = 0.0;
    let mut c = cell;
    for o in 0..3u64 {
        let (fx, fy) = (x / c, y / c);
        let (ix, iy) = (fx.floor() as i64, fy.floor() as i64);
        let (tx, ty) = (fx - ix as f64, fy - iy as f64);
        let s = |t: f64| t * t * (3.0 - 2.0 * t);
        let (sx, sy) = (s(tx), s(ty));
        let sd = seed.wrapping_add(o * 7919);
        let a = hash(ix, iy, sd) * (1.0 - sx) + hash(ix + 1, iy, sd) * sx;
        let b = hash(ix, iy + 1, sd) * (1.0 - sx) + hash(ix + 1, iy + 1, sd) * sx;
        total += amp * (a * (1.0 - sy) + b * sy);
        norm += amp;
        amp *= 0.5;
        c *= 0.5;
    }
    total / norm
}

impl Surface {
    fn random(rng: &mut Rng, scale: f64, background: bool) -> Surface {
        let material = if background {
            if rng.uniform() < 0.5 {
                Material::Vegetation
            } else {
                Material::Paint
            }
        } else {
            match rng.below(10) {
                0..=3 => Material::Paint,
                4 | 5 => Material::Vegetation,
                6 | 7 => Material::DarkCloth,
                8 => Material::Light,
                _ => Material::Print,
            }
        };
        let colour = match material {
            Material::Paint | Material::Print => {
                [rng.range_f(0.1, 0.95), rng.range_f(0.1, 0.95), rng.range_f(0.1, 0.95)]
            }
            Material::Vegetation => [rng.range_f(0.05, 0.25), rng.range_f(0.3, 0.6), rng.range_f(0.05, 0.2)],
            Material::DarkCloth => {
                let v = rng.range_f(0.05, 0.18);
                [v, v * rng.range_f(0.8, 1.2), v * rng.range_f(0.8, 1.4)]
            }
            Material::Light => [rng.range_f(0.8, 1.0), rng.range_f(0.7, 0.9), rng.range_f(0.4, 0.6)],
        };
        Surface {
            material,
            colour,
            cell: rng.range_f(6.0, 28.0) * scale,
            tex_seed: rng.next_u64(),
            stripes: (rng.uniform() < 0.25).then(|| rng.range_f(4.0, 12.0) * scale),
        }
    }

    /// (VIS rgb, NIR) of the surface point at left-image coordinates (x, y).
    ///
    /// Appearance is shading times albedo. The shading `s` (folds, leaves, relief: geometry) is the same
    /// at every wavelength; the albedo is the material's own in each spectrum: the paint's NIR albedo
    /// follows the real-fitted model, vegetation and dark cloth are bright in NIR with an
    /// NIR-only variation `t2`, a print's pattern is ink that NIR does not see. With this split the
    /// band-passed texture of the scenes is about as predictable from VIS as in the 52 real aligned
    /// pairs (README, "The procedural scenes").
    fn shade(&self, x: f64, y: f64, nir: &NirModel) -> ([f64; 3], f64) {
        let t = fbm(x, y, self.cell, self.tex_seed);
        let t2 = fbm(x, y, self.cell * 0.7, self.tex_seed ^ 0xABCD);
        let stripe =
            self.stripes.map(|p| if ((x + y * 0.3) / p).floor() as i64 % 2 == 0 { 1.0 } else { 0.55 }).unwrap_or(1.0);
        let s = 0.45 + 0.55 * t;
        let vis = self.colour.map(|c| (c * s * stripe).clamp(0.0, 1.0));
        let n = match self.material {
            // The model was fitted on real pixels, shading included: it takes the shaded colour.
            Material::Paint => nir.apply(vis[0], vis[1], vis[2]),
            Material::Vegetation => (0.75 + 0.25 * t2) * s,
            Material::DarkCloth => (0.65 + 0.25 * t2) * s * stripe,
            Material::Light => 1.0,
            // The VIS pattern (`t`, stripes) is the ink; NIR sees the plain substrate.
            Material::Print => 0.55 + 0.1 * t2,
        };
        (vis, n.clamp(0.0, 1.0))
    }
}

/// Both spectra of both views of one scene, and the dense ground truth of the left view.
pub struct SceneViews {
    pub left_vis: Image,
    pub left_nir: Image,
    pub right_vis: Image,
    pub right_nir: Image,
    pub disp: Pfm,
}

/// Renders scene `index` of `seed` at `w` x `h` in both spectra.
pub fn scene_views(seed: u64, index: u64, w: usize, h: usize) -> SceneViews {
    let mut rng = Rng::derive(seed, &[index, 0x5CE7E]);
    let nir = NirModel::default();
    let scale = w as f64 / 256.0;
    let (wf, hf) = (w as f64, h as f64);
    let bg = Surface::random(&mut rng, scale, true);
    let plane = Plane::random(&mut rng, wf, hf);
    let n_obj = 4 + rng.below(5);
    let mut objects: Vec<Object> = (0..n_obj)
        .map(|_| {
            let surface = Surface::random(&mut rng, scale, false);
            Object { surface, region: Region::random(&mut rng, wf, hf, &plane) }
        })
        .collect();
    // Search from the nearest surface: the first one that covers a pixel is the visible one.
    objects.sort_by(|a, b| b.region.disp.total_cmp(&a.region.disp));
    let nir_gain = rng.range_f(0.8, 1.1);
    let nir_offset = rng.range_f(-0.03, 0.05);
    let noise_seed = rng.next_u64();

    let mut v = SceneViews {
        left_vis: Image::new(3, h, w),
        left_nir: Image::new(1, h, w),
        right_vis: Image::new(3, h, w),
        right_nir: Image::new(1, h, w),
        disp: Pfm::grey(w, h, vec![0f32; w * h]),
    };
    for y in 0..h {
        let yf = y as f64;
        for x in 0..w {
            let xf = x as f64;
            let noise = |k: u64| (hash(x as i64, y as i64, noise_seed.wrapping_add(k)) - 0.5) * 0.02;
            // Left view: surface point (x, y), disparity of the front-most covering surface.
            let (surf, d) = match objects.iter().find(|o| o.region.covers(xf, yf)) {
                Some(o) => (&o.surface, o.region.disp),
                None => (&bg, plane.disp(yf)),
            };
            let (vis, n) = surf.shade(xf, yf, &nir);
            for (c, val) in vis.iter().enumerate() {
                v.left_vis.set(c, y, x, (val + noise(c as u64)).clamp(0.0, 1.0) as f32);
            }
            v.left_nir.set(0, y, x, (n * nir_gain + nir_offset + noise(3)).clamp(0.0, 1.0) as f32);
            v.disp.data[y * w + x] = d as f32;
            // Right view: pixel x_r sees the surface point x_r + d of the front-most surface there.
            let (surf, xs) = match objects.iter().find(|o| o.region.covers(xf + o.region.disp, yf)) {
                Some(o) => (&o.surface, xf + o.region.disp),
                None => (&bg, xf + plane.disp(yf)),
            };
            let (vis, n) = surf.shade(xs, yf, &nir);
            for (c, val) in vis.iter().enumerate() {
                v.right_vis.set(c, y, x, (val + noise(4 + c as u64)).clamp(0.0, 1.0) as f32);
            }
            v.right_nir.set(0, y, x, (n * nir_gain + nir_offset + noise(7)).clamp(0.0, 1.0) as f32);
        }
    }
    v
}

/// One scene as a cross-spectral pair: left VIS (3 channels), right NIR (1 channel), ground truth.
pub fn scene(seed: u64, index: u64, w: usize, h: usize) -> RawPair {
    scene_with(seed, index, w, h, Spectrum::Nir)
}

/// One scene with the right view in the given spectrum (`Vis`: the same-spectrum control).
pub fn scene_with(seed: u64, index: u64, w: usize, h: usize, right: Spectrum) -> RawPair {
    pair_of(scene_views(seed, index, w, h), seed, index, right)
}

/// The rendered views `v` of scene `index` of `seed` as a pair: left VIS, the right view in `right`,
/// the ground truth.
pub fn pair_of(v: SceneViews, seed: u64, index: u64, right: Spectrum) -> RawPair {
    let name = format!("proc_{seed}_{index:05}");
    RawPair {
        name: name.clone(),
        left_path: PathBuf::from(format!("<procedural {name} left>")),
        right_path: PathBuf::from(format!("<procedural {name} right>")),
        left: v.left_vis,
        right: match right {
            Spectrum::Nir => v.right_nir,
            Spectrum::Vis => v.right_vis,
        },
        disp: Some(v.disp),
        left_nir: Some(v.left_nir),
    }
}

/// `count` procedural scenes of `w` x `h` from `seed`, made when loaded.
pub struct ProceduralSource {
    pub count: usize,
    pub seed: u64,
    pub w: usize,
    pub h: usize,
    pub right: Spectrum,
}

impl ProceduralSource {
    pub fn new(count: usize, seed: u64, w: usize, h: usize) -> Self {
        ProceduralSource { count, seed, w, h, right: Spectrum::Nir }
    }

    pub fn with_right(mut self, right: Spectrum) -> Self {
        self.right = right;
        self
    }
}

impl PairSource for ProceduralSource {
    fn len(&self) -> usize {
        self.count
    }
    fn name(&self, i: usize) -> String {
        format!("proc_{}_{i:05}", self.seed)
    }
    fn load(&self, i: usize) -> Result<RawPair> {
        Ok(scene_with(self.seed, i as u64, self.w, self.h, self.right))
    }
}
