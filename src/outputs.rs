//! What stereo users feed a disparity map into, as pure functions of arrays: depth in the baseline's
//! units (`f B / (d + doffs)`, Middlebury's `calib.txt` accepted), a per-pixel confidence from the
//! left-right consistency of the SMN's two disparities (the paper's L_lr) and the occlusion filling
//! it allows, KITTI's 16-bit PNG disparity (value = d * 256, 0 = invalid) both ways, and a coloured
//! binary PLY point cloud.
//! Invalid depth is +inf, the convention of our PFM ground truth and Middlebury's; a disparity masked
//! by its confidence is NaN.

use crate::io::{ensure_parent, write_png16, Image, Pfm};
use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;

/// Camera parameters for depth: focal length in pixels, baseline (its unit is the depth's), the
/// difference of the principal points' x (Middlebury's doffs, 0 for rectified rigs) and the principal
/// point (None: the image centre).
#[derive(Debug, Clone, PartialEq)]
pub struct Calib {
    pub focal: f64,
    pub baseline: f64,
    pub doffs: f64,
    pub cx: Option<f64>,
    pub cy: Option<f64>,
}

impl Calib {
    /// Parses a Middlebury `calib.txt`: `cam0=[f 0 cx; 0 f cy; 0 0 1]`, `doffs=`, `baseline=` (mm);
    /// other keys are ignored.
    pub fn parse_middlebury(text: &str, origin: &str) -> Result<Calib> {
        let mut focal = None;
        let (mut cx, mut cy, mut doffs, mut baseline) = (None, None, 0.0, None);
        for (n, line) in text.lines().enumerate() {
            let Some((k, v)) = line.split_once('=') else { continue };
            let num = |s: &str| -> Result<f64> {
                s.trim().parse::<f64>().with_context(|| format!("{origin}:{}: {:?} is not a number", n + 1, s.trim()))
            };
            match k.trim() {
                "cam0" => {
                    let inner = v.trim().trim_start_matches('[').trim_end_matches(']');
                    let vals: Vec<f64> = inner
                        .split(|c: char| c == ';' || c.is_whitespace())
                        .filter(|s| !s.is_empty())
                        .map(num)
                        .collect::<Result<_>>()?;
                    if vals.len() != 9 {
                        bail!("{origin}:{}: cam0 needs a 3x3 matrix, found {} numbers", n + 1, vals.len());
                    }
                    focal = Some(vals[0]);
                    cx = Some(vals[2]);
                    cy = Some(vals[5]);
                }
                "doffs" => doffs = num(v)?,
                "baseline" => baseline = Some(num(v)?),
                _ => {}
            }
        }
        let focal = focal.with_context(|| format!("{origin}: no cam0 line"))?;
        let baseline = baseline.with_context(|| format!("{origin}: no baseline line"))?;
        Ok(Calib { focal, baseline, doffs, cx, cy })
    }

    pub fn read_middlebury(path: &Path) -> Result<Calib> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read calibration {}", path.display()))?;
        Self::parse_middlebury(&text, &path.display().to_string())
    }
}

/// Depth `f B / (d + doffs)` per pixel, +inf where `d + doffs <= 0` or `d` is not finite.
pub fn depth(disp: &Pfm, c: &Calib) -> Pfm {
    let data = disp
        .data
        .iter()
        .map(|&d| {
            let s = d as f64 + c.doffs;
            if d.is_finite() && s > 0.0 {
                (c.focal * c.baseline / s) as f32
            } else {
                f32::INFINITY
            }
        })
        .collect();
    Pfm::grey(disp.w, disp.h, data)
}

/// |d_l(x) - d_r(x - d_l(x))| per pixel of the left view, +inf where x - d_l falls outside the image
/// or d_l is not finite: the left-right check of the SMN's two disparities (the paper's L_lr).
/// Disparities in pixels, one row after another; `d_r` sampled with linear interpolation along the row.
pub fn lr_difference(d_l: &Pfm, d_r: &Pfm) -> Vec<f64> {
    let (w, h) = (d_l.w, d_l.h);
    let mut out = vec![f64::INFINITY; w * h];
    for y in 0..h {
        let row_r = &d_r.data[y * w..(y + 1) * w];
        for x in 0..w {
            let dl = d_l.data[y * w + x] as f64;
            let xs = x as f64 - dl;
            if !dl.is_finite() || xs < 0.0 || xs > (w - 1) as f64 {
                continue;
            }
            let x0 = xs.floor() as usize;
            let x1 = (x0 + 1).min(w - 1);
            let t = xs - x0 as f64;
            let dr = row_r[x0] as f64 * (1.0 - t) + row_r[x1] as f64 * t;
            out[y * w + x] = (dl - dr).abs();
        }
    }
    out
}

/// Confidence in [0, 1] of the left disparity from its agreement with the right one:
/// exp(-|d_l(x) - d_r(x - d_l(x))| / tau), 0 where x - d_l falls outside the image (`lr_difference`).
pub fn lr_confidence(d_l: &Pfm, d_r: &Pfm, tau: f64) -> Pfm {
    let out = lr_difference(d_l, d_r).iter().map(|&e| (-e / tau).exp() as f32).collect();
    Pfm::grey(d_l.w, d_l.h, out)
}

/// Occlusion filling by the left-right check (the classical post-processing of stereo matchers, e.g.
/// Hirschmueller's SGM): every left pixel whose disparity disagrees with the right one by more than
/// `max_diff` px, or whose match falls outside the right image (`lr_difference`), takes the lower of
/// the nearest consistent disparities left and right of it in its row (the background: an occluded
/// pixel belongs to the farther surface), or the one that exists. A row with no consistent pixel is
/// left as it is. Disparities in pixels.
pub fn lr_fill(d_l: &Pfm, d_r: &Pfm, max_diff: f64) -> Pfm {
    let (w, h) = (d_l.w, d_l.h);
    let ok: Vec<bool> = lr_difference(d_l, d_r).iter().map(|&e| e <= max_diff).collect();
    let mut out = d_l.data.clone();
    let mut from_left = vec![f32::NAN; w];
    for y in 0..h {
        let (row, ok) = (&d_l.data[y * w..(y + 1) * w], &ok[y * w..(y + 1) * w]);
        let mut last = f32::NAN;
        for x in 0..w {
            if ok[x] {
                last = row[x];
            }
            from_left[x] = last;
        }
        let mut from_right = f32::NAN;
        for x in (0..w).rev() {
            if ok[x] {
                from_right = row[x];
                continue;
            }
            // f32::min returns the other operand where one is NaN; both NaN: no consistent pixel.
            let fill = from_left[x].min(from_right);
            if !fill.is_nan() {
                out[y * w + x] = fill;
            }
        }
    }
    Pfm::grey(w, h, out)
}

/// `disp` with NaN where `conf` < `threshold` (the depth made from it is then +inf there).
pub fn mask_below(disp: &Pfm, conf: &Pfm, threshold: f32) -> Pfm {
    let data = disp.data.iter().zip(&conf.data).map(|(&d, &c)| if c < threshold { f32::NAN } else { d }).collect();
    Pfm::grey(disp.w, disp.h, data)
}

/// KITTI's disparity PNG values: round(d * 256) as u16, 0 where d is not finite or not positive.
pub fn kitti_values(disp: &Pfm) -> Vec<u16> {
    disp.data
        .iter()
        .map(|&d| if d.is_finite() && d > 0.0 { (d as f64 * 256.0).round().clamp(1.0, 65535.0) as u16 } else { 0 })
        .collect()
}

/// Writes `disp` as a KITTI 16-bit disparity PNG.
pub fn write_kitti_png(path: &Path, disp: &Pfm) -> Result<()> {
    write_png16(path, disp.w, disp.h, kitti_values(disp))
}

/// Reads a KITTI disparity PNG (16-bit grey, d = value / 256, 0 = no ground truth -> +inf).
pub fn read_kitti_png(path: &Path) -> Result<Pfm> {
    let img = image::open(path).with_context(|| format!("cannot read KITTI disparity {}", path.display()))?;
    if !matches!(img.color(), image::ColorType::L16) {
        bail!("{}: a KITTI disparity PNG is 16-bit grey, this one is {:?}", path.display(), img.color());
    }
    let g = img.to_luma16();
    let (w, h) = (g.width() as usize, g.height() as usize);
    let data = g.into_raw().into_iter().map(|v| if v == 0 { f32::INFINITY } else { v as f32 / 256.0 }).collect();
    Ok(Pfm::grey(w, h, data))
}

/// Depth in millimetres as a 16-bit PNG (0 = invalid or beyond 65.535 m); `depth` in metres.
pub fn depth_png_values(depth_m: &Pfm) -> Vec<u16> {
    depth_m
        .data
        .iter()
        .map(|&z| {
            let mm = z as f64 * 1000.0;
            if z.is_finite() && mm > 0.0 && mm <= 65535.0 {
                mm.round() as u16
            } else {
                0
            }
        })
        .collect()
}

/// A binary little-endian PLY of the pixels with finite depth: x, y, z (float, the depth's units;
/// x right, y down, z forward, from the principal point and focal length) and the VIS colour (uchar).
/// Returns the number of points.
pub fn write_ply(path: &Path, depth: &Pfm, colour: &Image, c: &Calib) -> Result<usize> {
    let (w, h) = (depth.w, depth.h);
    if (colour.w, colour.h) != (w, h) {
        bail!("point cloud: colour image {}x{} but depth {}x{}", colour.w, colour.h, w, h);
    }
    let rgb = colour.to_rgb();
    let cx = c.cx.unwrap_or((w as f64 - 1.0) / 2.0);
    let cy = c.cy.unwrap_or((h as f64 - 1.0) / 2.0);
    let mut body = Vec::new();
    let mut n = 0usize;
    let plane = w * h;
    for y in 0..h {
        for x in 0..w {
            let z = depth.data[y * w + x] as f64;
            if !z.is_finite() {
                continue;
            }
            let px = (x as f64 - cx) * z / c.focal;
            let py = (y as f64 - cy) * z / c.focal;
            for v in [px as f32, py as f32, z as f32] {
                body.extend_from_slice(&v.to_le_bytes());
            }
            for k in 0..3 {
                body.push((rgb.data[k * plane + y * w + x].clamp(0.0, 1.0) * 255.0).round() as u8);
            }
            n += 1;
        }
    }
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment xstereo point cloud\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    );
    ensure_parent(path)?;
    let mut f = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    f.write_all(header.as_bytes())?;
    f.write_all(&body)?;
    Ok(n)
}
