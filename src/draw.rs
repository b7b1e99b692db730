//! Pictures a person would rather look at than read: a colour map for disparity (turbo), labelled
//! sample grids (left VIS, fake NIR, right NIR, fake VIS, disparity, as the paper's Fig. 5) and loss
//! curves, drawn on a plain RGB canvas with a small built-in 3x5 bitmap font (no system fonts needed).

use crate::io::Image;
use anyhow::Result;
use std::path::Path;

/// An 8-bit RGB canvas.
pub struct Canvas {
    pub w: usize,
    pub h: usize,
    pub rgb: Vec<u8>,
}

impl Canvas {
    pub fn new(w: usize, h: usize, bg: [u8; 3]) -> Self {
        let mut rgb = vec![0u8; w * h * 3];
        for px in rgb.chunks_mut(3) {
            px.copy_from_slice(&bg);
        }
        Canvas { w, h, rgb }
    }

    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    pub fn fill(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: [u8; 3]) {
        for y in y0..y0 + h {
            for x in x0..x0 + w {
                self.put(x, y, c);
            }
        }
    }

    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
        let n = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let t = i as f64 / n as f64;
            self.put((x0 + (x1 - x0) * t).round() as i64, (y0 + (y1 - y0) * t).round() as i64, c);
        }
    }

    /// Draws text in the 3x5 font at `scale` pixels per font pixel; lower case is drawn as upper case.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: [u8; 3]) {
        let mut cx = x;
        for ch in s.chars() {
            let g = glyph(ch.to_ascii_uppercase());
            for row in 0..5 {
                for col in 0..3 {
                    if g >> (14 - (row * 3 + col)) & 1 == 1 {
                        self.fill(cx + col * scale, y + row * scale, scale, scale, c);
                    }
                }
            }
            cx += 4 * scale;
        }
    }

    /// Copies an image (1 or 3 channels, values in [0, 1]) with its top-left corner at (x, y).
    pub fn blit(&mut self, img: &Image, x: i64, y: i64) {
        let n = img.w * img.h;
        for yy in 0..img.h {
            for xx in 0..img.w {
                let i = yy * img.w + xx;
                let v =
                    |c: usize| (img.data[(if img.c == 1 { 0 } else { c }) * n + i].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                self.put(x + xx as i64, y + yy as i64, [v(0), v(1), v(2)]);
            }
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        crate::io::write_rgb8(path, self.w, self.h, &self.rgb)
    }
}

pub fn text_width(s: &str, scale: i64) -> i64 {
    s.chars().count() as i64 * 4 * scale
}

/// 3x5 glyphs, 15 bits row-major from the top-left (bit 14).
fn glyph(c: char) -> u16 {
    let rows: [u8; 5] = match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        'A' => [2, 5, 7, 5, 5],
        'B' => [6, 5, 6, 5, 6],
        'C' => [3, 4, 4, 4, 3],
        'D' => [6, 5, 5, 5, 6],
        'E' => [7, 4, 6, 4, 7],
        'F' => [7, 4, 6, 4, 4],
        'G' => [3, 4, 5, 5, 3],
        'H' => [5, 5, 7, 5, 5],
        'I' => [7, 2, 2, 2, 7],
        'J' => [1, 1, 1, 5, 2],
        'K' => [5, 5, 6, 5, 5],
        'L' => [4, 4, 4, 4, 7],
        'M' => [5, 7, 7, 5, 5],
        'N' => [6, 5, 5, 5, 5],
        'O' => [2, 5, 5, 5, 2],
        'P' => [6, 5, 6, 4, 4],
        'Q' => [2, 5, 5, 6, 3],
        'R' => [6, 5, 6, 5, 5],
        'S' => [3, 4, 2, 1, 6],
        'T' => [7, 2, 2, 2, 2],
        'U' => [5, 5, 5, 5, 7],
        'V' => [5, 5, 5, 5, 2],
        'W' => [5, 5, 7, 7, 5],
        'X' => [5, 5, 2, 5, 5],
        'Y' => [5, 5, 2, 2, 2],
        'Z' => [7, 1, 2, 4, 7],
        '.' => [0, 0, 0, 0, 2],
        ',' => [0, 0, 0, 2, 4],
        '-' => [0, 0, 7, 0, 0],
        '+' => [0, 2, 7, 2, 0],
        '_' => [0, 0, 0, 0, 7],
        ':' => [0, 2, 0, 2, 0],
        '/' => [1, 1, 2, 4, 4],
        '=' => [0, 7, 0, 7, 0],
        '(' => [1, 2, 2, 2, 1],
        ')' => [4, 2, 2, 2, 4],
        '%' => [5, 1, 2, 4, 5],
        _ => [0, 0, 0, 0, 0],
    };
    rows.iter().fold(0u16, |acc, r| (acc << 3) | *r as u16)
}

/// The turbo colour map (Mikhailov 2019; the `colorous` crate's table), t in [0, 1].
pub fn turbo(t: f32) -> [f32; 3] {
    let c = colorous::TURBO.eval_continuous(t.clamp(0.0, 1.0) as f64);
    [c.r, c.g, c.b].map(|v| v as f32 / 255.0)
}

/// The range a disparity map is shown in: (min, max) of its finite values, or (0, 1) if none.
pub fn finite_range(values: &[f32]) -> (f32, f32) {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in values.iter().filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if lo > hi {
        (0.0, 1.0)
    } else if hi - lo < 1e-6 {
        (lo, lo + 1.0)
    } else {
        (lo, hi)
    }
}

/// Colour-maps a single-channel map into a 3-channel image; non-finite values are black.
pub fn colorize(values: &[f32], w: usize, h: usize, range: (f32, f32)) -> Image {
    let n = w * h;
    let mut out = Image::new(3, h, w);
    for (i, &v) in values.iter().enumerate().take(n) {
        let rgb = if v.is_finite() { turbo((v - range.0) / (range.1 - range.0)) } else { [0.0; 3] };
        for (c, val) in rgb.iter().enumerate() {
            out.data[c * n + i] = *val;
        }
    }
    out
}

/// A disparity picture with a colour bar and its range written below it.
pub fn disparity_picture(values: &[f32], w: usize, h: usize, range: (f32, f32)) -> Canvas {
    let bar = 12;
    let scale = if w >= 300 { 2 } else { 1 };
    let text_h = 5 * scale + 6;
    let mut cv = Canvas::new(w, h + bar + text_h as usize, [255, 255, 255]);
    cv.blit(&colorize(values, w, h, range), 0, 0);
    for x in 0..w {
        let c = turbo(x as f32 / (w.max(2) - 1) as f32).map(|v| (v * 255.0) as u8);
        cv.fill(x as i64, h as i64 + 2, 1, bar as i64 - 4, c);
    }
    let y = (h + bar) as i64 + 2;
    cv.text(2, y, &format!("{:.2}", range.0), scale, [0, 0, 0]);
    let hi = format!("{:.2} PX", range.1);
    cv.text(w as i64 - text_width(&hi, scale) - 2, y, &hi, scale, [0, 0, 0]);
    cv
}

/// A grid of labelled tiles: one row per sample, one column per named image.
pub fn image_grid(columns: &[&str], rows: &[Vec<Image>]) -> Canvas {
    let (tw, th) = rows.first().and_then(|r| r.first()).map(|i| (i.w, i.h)).unwrap_or((64, 64));
    let scale = if tw >= 200 { 2 } else { 1 };
    let head = (5 * scale + 6) as usize;
    let pad = 2;
    let mut cv = Canvas::new(columns.len() * (tw + pad) + pad, head + rows.len() * (th + pad) + pad, [255, 255, 255]);
    for (j, name) in columns.iter().enumerate() {
        cv.text((pad + j * (tw + pad)) as i64, 3, name, scale, [0, 0, 0]);
    }
    for (i, row) in rows.iter().enumerate() {
        for (j, img) in row.iter().enumerate() {
            cv.blit(img, (pad + j * (tw + pad)) as i64, (head + pad + i * (th + pad)) as i64);
        }
    }
    cv
}

/// Centred moving average over `window` points (shrinking at the ends), for curves over noisy losses.
pub fn smooth(values: &[f64], window: usize) -> Vec<f64> {
    let half = window / 2;
    (0..values.len())
        .map(|i| {
            let (lo, hi) = (i.saturating_sub(half), (i + half + 1).min(values.len()));
            values[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect()
}

/// Loss and validation curves: one panel per series (name, points (step, value)), with axes, five
/// ticks on each with their values, the raw points in a light shade and their moving average over it
/// (window 1/15 of the points), `markers` (step, label: the end of the warm-up, a rollback) as dashed
/// vertical lines, and reference levels (`refs`: series name -> (label, value)) as dashed horizontal
/// lines.
pub fn plot_curves(
    series: &[(String, Vec<(f64, f64)>)],
    markers: &[(f64, String)],
    refs: &std::collections::BTreeMap<String, Vec<(String, f64)>>,
) -> Canvas {
    let (pw, ph) = (380usize, 190usize);
    let cols = 3usize;
    let rows = series.len().div_ceil(cols).max(1);
    let mut cv = Canvas::new(cols * pw, rows * ph, [255, 255, 255]);
    let colours = [[31, 119, 180], [214, 39, 40], [44, 160, 44], [148, 103, 189], [255, 127, 14], [23, 190, 207]];
    let (axis, grid, ink) = ([90, 90, 90], [232, 232, 232], [0, 0, 0]);
    for (k, (name, pts)) in series.iter().enumerate() {
        let (ox, oy) = (((k % cols) * pw) as f64, ((k / cols) * ph) as f64);
        let (l, r, t, b) = (ox + 56.0, ox + pw as f64 - 12.0, oy + 20.0, oy + ph as f64 - 30.0);
        cv.text(l as i64, oy as i64 + 4, name, 2, ink);
        let finite: Vec<&(f64, f64)> = pts.iter().filter(|p| p.1.is_finite()).collect();
        let levels = refs.get(name).cloned().unwrap_or_default();
        if finite.is_empty() {
            cv.line(l, b, r, b, axis);
            cv.line(l, t, l, b, axis);
            continue;
        }
        let (x0, x1) = (finite[0].0, finite[finite.len() - 1].0.max(finite[0].0 + 1.0));
        let (mut y0, mut y1) = finite
            .iter()
            .map(|p| p.1)
            .chain(levels.iter().map(|v| v.1).filter(|v| v.is_finite()))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
        if y1 - y0 < 1e-12 {
            y0 -= 0.5;
            y1 += 0.5;
        }
        let px = |x: f64, y: f64| (l + (x - x0) / (x1 - x0) * (r - l), b - (y - y0) / (y1 - y0) * (b - t));
        for i in 0..5 {
            let f = i as f64 / 4.0;
            let (gy, gx) = (b - f * (b - t), l + f * (r - l));
            cv.line(l, gy, r, gy, grid);
            cv.line(l - 4.0, gy, l, gy, axis);
            let yl = short(y0 + f * (y1 - y0));
            cv.text(l as i64 - 6 - text_width(&yl, 1), gy as i64 - 2, &yl, 1, ink);
            cv.line(gx, b, gx, b + 4.0, axis);
            let xl = format!("{}", (x0 + f * (x1 - x0)).round() as i64);
            cv.text(gx as i64 - text_width(&xl, 1) / 2, b as i64 + 7, &xl, 1, ink);
        }
        cv.text(r as i64 - text_width("STEP", 1), b as i64 + 16, "STEP", 1, axis);
        cv.line(l, b, r, b, axis);
        cv.line(l, t, l, b, axis);
        for (mx, label) in markers.iter().filter(|m| m.0 > x0 && m.0 < x1) {
            let (x, _) = px(*mx, y0);
            for seg in 0..((b - t) / 6.0) as i64 {
                let ya = t + seg as f64 * 6.0;
                cv.line(x, ya, x, ya + 3.0, axis);
            }
            cv.text(x as i64 + 3, t as i64 + 2, label, 1, axis);
        }
        for (label, v) in levels.iter().filter(|v| v.1.is_finite()) {
            let (_, y) = px(x0, *v);
            for seg in 0..((r - l) / 8.0) as i64 {
                let xa = l + seg as f64 * 8.0;
                cv.line(xa, y, xa + 4.0, y, [150, 150, 150]);
            }
            cv.text(r as i64 - text_width(label, 1), y as i64 - 7, label, 1, [110, 110, 110]);
        }
        let c = colours[k % colours.len()];
        let light = c.map(|v| ((v as u16 + 2 * 255) / 3) as u8);
        let line = |cv: &mut Canvas, ys: &[f64], col: [u8; 3]| {
            for (i, wnd) in finite.windows(2).enumerate() {
                let (a, bb) = (px(wnd[0].0, ys[i]), px(wnd[1].0, ys[i + 1]));
                cv.line(a.0, a.1, bb.0, bb.1, col);
            }
        };
        let raw: Vec<f64> = finite.iter().map(|p| p.1).collect();
        if raw.len() == 1 {
            let (x, y) = px(finite[0].0, raw[0]);
            cv.fill(x as i64 - 2, y as i64 - 2, 5, 5, c);
            continue;
        }
        line(&mut cv, &raw, light);
        line(&mut cv, &smooth(&raw, (raw.len() / 15).max(1)), c);
    }
    cv
}

fn short(v: f64) -> String {
    if v.abs() >= 100.0 || (v != 0.0 && v.abs() < 0.01) {
        format!("{v:.1e}")
    } else {
        format!("{v:.3}")
    }
}
