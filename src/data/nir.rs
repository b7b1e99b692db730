//! The cubic per-pixel RGB -> NIR model used to render a cross-spectral version of RGB stereo data
//! (METHOD.md "A cross-spectral benchmark with real ground truth"). The coefficients below were fitted
//! on the 52 aligned real RGB/NIR pairs of the EPFL RGB-NIR scene dataset, category 'country' (Brown &
//! Susstrunk, CVPR 2011), as shipped in `shared/data/nir_poly3.json`: held-out R^2 0.5855, RMSE 0.1281.
//! Inputs r, g, b in [0, 1] (sRGB as stored); output NIR intensity, clamped to [0, 1].

use anyhow::{bail, Context, Result};
use std::path::Path;

use crate::io::Image;

/// The 20 monomials of degree <= 3 in (r, g, b), in the order of the JSON file's "terms".
pub const TERMS: [&str; 20] = [
    "1", "r", "g", "b", "r*r", "g*g", "b*b", "r*g", "r*b", "g*b", "r*r*r", "g*g*g", "b*b*b", "r*g*b", "r*r*g", "r*r*b",
    "g*g*r", "g*g*b", "b*b*r", "b*b*g",
];

/// Coefficients fitted on EPFL 'country' (see the module header), one per entry of `TERMS`.
pub const EPFL_COUNTRY: [f64; 20] = [
    0.23776584156307698,
    -0.5156713347214675,
    3.167271282556424,
    -1.0936858245664425,
    2.3909266225102437,
    6.505052839050736,
    -1.6659083862545272,
    -10.373502221695574,
    4.608781170847305,
    -3.787943045931661,
    3.0298885443938217,
    -36.948268476416274,
    6.858429061341337,
    -41.40695561953271,
    -27.74434154774645,
    13.97104826812816,
    56.28903142446575,
    44.35800863827534,
    6.726401102242924,
    -23.83035494697574,
];

#[derive(Debug, Clone, PartialEq)]
pub struct NirModel {
    pub coefficients: [f64; 20],
}

impl Default for NirModel {
    fn default() -> Self {
        NirModel { coefficients: EPFL_COUNTRY }
    }
}

impl NirModel {
    /// Reads a model in the format of `nir_poly3.json` ("terms" in the order of `TERMS`, "coefficients").
    pub fn from_json(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read NIR model {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))?;
        let terms: Vec<String> = serde_json::from_value(v["terms"].clone())
            .with_context(|| format!("{}: no \"terms\" list", path.display()))?;
        let coefs: Vec<f64> = serde_json::from_value(v["coefficients"].clone())
            .with_context(|| format!("{}: no \"coefficients\" list", path.display()))?;
        if terms != TERMS {
            bail!("{}: terms {:?} differ from the expected cubic terms {:?}", path.display(), terms, TERMS);
        }
        if coefs.len() != 20 {
            bail!("{}: expected 20 coefficients, found {}", path.display(), coefs.len());
        }
        let mut c = [0.0; 20];
        c.copy_from_slice(&coefs);
        Ok(NirModel { coefficients: c })
    }

    /// The least-squares cubic model of `(rgb, nir)` pairs of images (3 and 1 channels, same size),
    /// over all their pixels; a tiny ridge keeps the normal equations solvable on narrow colour ranges.
    /// With the true NIR of a scene this is the best any per-pixel colour map can do (an oracle).
    pub fn fit<'a>(pairs: impl IntoIterator<Item = (&'a Image, &'a Image)>) -> Result<NirModel> {
        let (mut ata, mut atb) = ([[0.0f64; 20]; 20], [0.0f64; 20]);
        for (rgb, nir) in pairs {
            let (rgb, nir) = (rgb.to_rgb(), nir.to_grey());
            if (rgb.w, rgb.h) != (nir.w, nir.h) {
                bail!("NIR fit: RGB {}x{} against NIR {}x{}", rgb.w, rgb.h, nir.w, nir.h);
            }
            let n = rgb.w * rgb.h;
            for i in 0..n {
                let t = Self::terms(rgb.data[i] as f64, rgb.data[n + i] as f64, rgb.data[2 * n + i] as f64);
                for j in 0..20 {
                    atb[j] += t[j] * nir.data[i] as f64;
                    for k in 0..20 {
                        ata[j][k] += t[j] * t[k];
                    }
                }
            }
        }
        let scale = (0..20).map(|j| ata[j][j]).fold(0.0, f64::max);
        if scale == 0.0 {
            bail!("NIR fit: no pixels");
        }
        for (j, row) in ata.iter_mut().enumerate() {
            row[j] += 1e-9 * scale;
        }
        Ok(NirModel { coefficients: solve(ata, atb) })
    }

    /// The monomials of `TERMS` at one pixel.
    fn terms(r: f64, g: f64, b: f64) -> [f64; 20] {
        [
            1.0,
            r,
            g,
            b,
            r * r,
            g * g,
            b * b,
            r * g,
            r * b,
            g * b,
            r * r * r,
            g * g * g,
            b * b * b,
            r * g * b,
            r * r * g,
            r * r * b,
            g * g * r,
            g * g * b,
            b * b * r,
            b * b * g,
        ]
    }

    /// NIR intensity of one pixel.
    pub fn apply(&self, r: f64, g: f64, b: f64) -> f64 {
        let t = Self::terms(r, g, b);
        t.iter().zip(self.coefficients.iter()).map(|(t, c)| t * c).sum::<f64>().clamp(0.0, 1.0)
    }

    /// Renders a 3-channel RGB image as a 1-channel NIR image.
    pub fn render(&self, rgb: &Image) -> Image {
        let rgb = rgb.to_rgb();
        let n = rgb.w * rgb.h;
        let mut out = Image::new(1, rgb.h, rgb.w);
        for i in 0..n {
            out.data[i] = self.apply(rgb.data[i] as f64, rgb.data[n + i] as f64, rgb.data[2 * n + i] as f64) as f32;
        }
        out
    }
}

/// Solves the symmetric positive definite system `a x = b` by Gaussian elimination with partial pivoting.
fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> [f64; N] {
    for col in 0..N {
        let p = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs())).unwrap_or(col);
        a.swap(col, p);
        b.swap(col, p);
        let (top, below) = a.split_at_mut(col + 1);
        let pivot = &top[col];
        for (i, r) in below.iter_mut().enumerate() {
            let f = r[col] / pivot[col];
            for (x, p) in r[col..].iter_mut().zip(&pivot[col..]) {
                *x -= f * p;
            }
            b[col + 1 + i] -= f * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let s: f64 = (row + 1..N).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_cubic_from_its_own_rendering() {
        let mut rgb = Image::new(3, 24, 24);
        let mut rng = crate::rng::Rng::new(7);
        for v in rgb.data.iter_mut() {
            *v = rng.uniform() as f32;
        }
        // A model whose output stays inside [0, 1] on the unit cube, so the clamp never acts.
        let mut truth = NirModel { coefficients: [0.0; 20] };
        truth.coefficients[..4].copy_from_slice(&[0.1, 0.3, 0.2, 0.1]);
        truth.coefficients[13] = 0.2;
        let nir = truth.render(&rgb);
        let fitted = NirModel::fit([(&rgb, &nir)]).unwrap();
        let out = fitted.render(&rgb);
        let worst = out.data.iter().zip(&nir.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "worst pixel error {worst}");
        assert!(NirModel::fit(std::iter::empty()).is_err());
    }
}
