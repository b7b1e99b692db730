//! The paper's losses as pure functions of tensors (equations numbered as in Liang et al. 2019):
//! LSGAN adversarial terms for D and G (Eq. adv_D, adv_G), cycle and reconstruction L1 (Eq. cyc, rec),
//! the SMN loss of monodepth (appearance with SSIM 5x5 + L1, edge-aware smoothness, left-right
//! consistency, over four scales; Eq. SMN loss) and the auxiliary STN loss (Eq. aux loss).
//! Images for the SMN terms are in [0, 1]; disparities are fractions of the width unless named `_px`.

use crate::models::Disparities;
use crate::warp::{rebuild_left, rebuild_right, warp};
use tch::{Kind, Tensor};

/// LSGAN loss of a discriminator: 0.5 [(D(real) - 1)^2 + D(fake)^2], means over patches.
pub fn lsgan_d(real_score: &Tensor, fake_score: &Tensor) -> Tensor {
    ((real_score - 1.0).square().mean(Kind::Float) + fake_score.square().mean(Kind::Float)) * 0.5
}

/// LSGAN loss of a generator: (D(fake) - 1)^2, mean over patches.
pub fn lsgan_g(fake_score: &Tensor) -> Tensor {
    (fake_score - 1.0).square().mean(Kind::Float)
}

/// Mean absolute difference.
pub fn l1(a: &Tensor, b: &Tensor) -> Tensor {
    (a - b).abs().mean(Kind::Float)
}

/// Mean of `x` [N,C,H,W] over the pixels where `mask` [N,1,H,W] is 1 (0 where nothing is in view).
pub fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    let c = x.size()[1] as f64;
    let total = (x * mask).sum(Kind::Float);
    total / (mask.sum(Kind::Float) * c).clamp_min(1.0)
}

/// SSIM map of two images in [0, 1] over a `window` x `window` box (average pooling, reflection
/// padding so the map keeps the image's size), constants C1 = 0.01^2, C2 = 0.03^2.
pub fn ssim(x: &Tensor, y: &Tensor, window: i64) -> Tensor {
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let r = window / 2;
    let pool =
        |t: &Tensor| t.reflection_pad2d([r, r, r, r]).avg_pool2d([window, window], [1, 1], [0, 0], false, true, None);
    let mu_x = pool(x);
    let mu_y = pool(y);
    let sigma_x = pool(&(x * x)) - mu_x.square();
    let sigma_y = pool(&(y * y)) - mu_y.square();
    let sigma_xy = pool(&(x * y)) - &mu_x * &mu_y;
    let num = (&mu_x * &mu_y * 2.0 + c1) * (sigma_xy * 2.0 + c2);
    let den = (mu_x.square() + mu_y.square() + c1) * (sigma_x + sigma_y + c2);
    num / den
}

/// Appearance matching: alpha (1 - SSIM) / 2 + (1 - alpha) |I - I~|, averaged over in-view pixels.
pub fn appearance(img: &Tensor, rebuilt: &Tensor, mask: &Tensor, alpha: f64, window: i64) -> Tensor {
    let s: Tensor = ssim(img, rebuilt, window);
    let dssim = ((s.neg() + 1.0) * 0.5).clamp(0.0, 1.0);
    let per_pixel = dssim * alpha + (img - rebuilt).abs() * (1.0 - alpha);
    masked_mean(&per_pixel, mask)
}

/// Edge-aware smoothness |dx d| exp(-gamma |dx I|) + |dy d| exp(-gamma |dy I|), the image gradient
/// averaged over colour. gamma = 1 is monodepth's (and the paper's) weight; a larger gamma lets the
/// disparity jump more freely at image edges and holds it flatter inside plain regions.
pub fn smoothness(disp: &Tensor, img: &Tensor, gamma: f64) -> Tensor {
    let (h, w) = (disp.size()[2], disp.size()[3]);
    let dx = |t: &Tensor| t.narrow(3, 0, w - 1) - t.narrow(3, 1, w - 1);
    let dy = |t: &Tensor| t.narrow(2, 0, h - 1) - t.narrow(2, 1, h - 1);
    let wx = (dx(img).abs().mean_dim(1, true, Kind::Float) * -gamma).exp();
    let wy = (dy(img).abs().mean_dim(1, true, Kind::Float) * -gamma).exp();
    (dx(disp).abs() * wx).mean(Kind::Float) + (dy(disp).abs() * wy).mean(Kind::Float)
}

/// Left-right consistency: (|d_l - d_r(x - d_l)|, |d_r - d_l(x + d_r)|), disparities as fractions of width.
pub fn lr_consistency(d_l: &Tensor, d_r: &Tensor) -> (Tensor, Tensor) {
    let w = d_l.size()[3] as f64;
    let (d_r_at_l, _) = rebuild_left(d_r, &(d_l * w));
    let (d_l_at_r, _) = rebuild_right(d_l, &(d_r * w));
    (l1(d_l, &d_r_at_l), l1(d_r, &d_l_at_r))
}

/// Weights of the SMN loss (alpha_ap, alpha_ds, alpha_lr), the smoothness's edge factor, SSIM's alpha
/// and window, and scales used.
#[derive(Debug, Clone, Copy)]
pub struct SmnWeights {
    pub alpha_ap: f64,
    pub alpha_ds: f64,
    /// gamma of the smoothness's edge weight exp(-gamma |dI|) (1: monodepth's).
    pub smooth_gamma: f64,
    pub alpha_lr: f64,
    pub ssim_alpha: f64,
    pub window: i64,
    pub scales: usize,
    /// Appearance at full resolution: every scale's disparity upsampled to the supervision images'
    /// size before warping (monodepth2), instead of the images downsampled to each scale (monodepth).
    pub full_res: bool,
}

impl From<&crate::config::LossConfig> for SmnWeights {
    fn from(l: &crate::config::LossConfig) -> Self {
        SmnWeights {
            alpha_ap: l.alpha_ap,
            alpha_ds: l.alpha_ds,
            smooth_gamma: l.smooth_gamma,
            alpha_lr: l.alpha_lr,
            ssim_alpha: l.ssim_alpha,
            window: l.ssim_window,
            scales: l.scales,
            full_res: l.full_res,
        }
    }
}

/// The SMN loss and its three terms (each summed over left, right and scales, before weighting).
pub struct SmnLoss {
    pub total: Tensor,
    pub ap: Tensor,
    pub ds: Tensor,
    pub lr: Tensor,
}

/// L_SMN of Eq. (SMN loss) over the given scales. `sup_l`, `sup_r` [N,C,H,W] in [0, 1] are the images the
/// appearance term compares (any pair of the same channel count: NIR against fake NIR, VIS against NIR,
/// ...). They are area-downsampled to each scale; warped pixels out of view are masked out.
#[allow(clippy::assign_op_pattern)] // Tensor has no `+=` that keeps the graph intact
pub fn smn_loss(disp: &Disparities, sup_l: &Tensor, sup_r: &Tensor, wt: &SmnWeights) -> SmnLoss {
    let zero = || Tensor::zeros([], (Kind::Float, sup_l.device()));
    let (mut ap, mut ds, mut lr) = (zero(), zero(), zero());
    for s in 0..wt.scales.min(disp.scales.len()) {
        let d_l = disp.left(s);
        let d_r = disp.right(s);
        let (h, w) = (d_l.size()[2], d_l.size()[3]);
        let img_l = sup_l.adaptive_avg_pool2d([h, w]);
        let img_r = sup_r.adaptive_avg_pool2d([h, w]);
        let (ap_l, ap_r, ap_dl, ap_dr) = if wt.full_res {
            let (fh, fw) = (sup_l.size()[2], sup_l.size()[3]);
            let up = |d: &Tensor| d.upsample_bilinear2d([fh, fw], false, None, None);
            (sup_l.shallow_clone(), sup_r.shallow_clone(), up(&d_l), up(&d_r))
        } else {
            (img_l.shallow_clone(), img_r.shallow_clone(), d_l.shallow_clone(), d_r.shallow_clone())
        };
        let aw = ap_l.size()[3] as f64;
        let (rec_l, mask_l) = rebuild_left(&ap_r, &(&ap_dl * aw));
        let (rec_r, mask_r) = rebuild_right(&ap_l, &(&ap_dr * aw));
        ap = ap
            + appearance(&ap_l, &rec_l, &mask_l, wt.ssim_alpha, wt.window)
            + appearance(&ap_r, &rec_r, &mask_r, wt.ssim_alpha, wt.window);
        let scale_div = 2f64.powi(s as i32);
        ds = ds + (smoothness(&d_l, &img_l, wt.smooth_gamma) + smoothness(&d_r, &img_r, wt.smooth_gamma)) / scale_div;
        let (lr_l, lr_r) = lr_consistency(&d_l, &d_r);
        lr = lr + lr_l + lr_r;
    }
    let total = &ap * wt.alpha_ap + &ds * wt.alpha_ds + &lr * wt.alpha_lr;
    SmnLoss { total, ap, ds, lr }
}

/// Auxiliary STN loss, alpha_aux (|G_B(F(I_l)) - omega(I_r, d_l)| + |G_A(F(I_r)) - omega(I_l, d_r)|),
/// masked to in-view pixels (and to finite disparities). Disparities in pixels of these images, already
/// detached by the caller. With `lowpass` k > 1 both sides are area-averaged over k x k blocks first,
/// and a block counts only where all of its pixels are in view. The sum of two `aux_term`s.
#[allow(clippy::too_many_arguments)]
pub fn aux_loss(
    fake_nir_left: &Tensor,
    right: &Tensor,
    fake_vis_right: &Tensor,
    left: &Tensor,
    d_l_px: &Tensor,
    d_r_px: &Tensor,
    alpha_aux: f64,
    lowpass: i64,
) -> Tensor {
    (aux_term(fake_nir_left, right, d_l_px, -1.0, lowpass) + aux_term(fake_vis_right, left, d_r_px, 1.0, lowpass))
        * alpha_aux
}

/// One view's half of `aux_loss` (without alpha_aux): the masked mean of |fake - omega(other, d)|,
/// `other` warped by `d` pixels with `sign` (-1: the right view to the left, 1: the left to the right).
pub fn aux_term(fake: &Tensor, other: &Tensor, d: &Tensor, sign: f64, lowpass: i64) -> Tensor {
    let valid = d.isfinite().to_kind(Kind::Float);
    let (warped, mask) = warp(other, &d.nan_to_num(0.0, 0.0, 0.0), sign);
    let mask = mask * valid;
    if lowpass > 1 {
        let pool = |t: &Tensor| t.avg_pool2d([lowpass, lowpass], [lowpass, lowpass], [0, 0], true, true, None);
        let full = pool(&mask).ge(1.0 - 1e-6).to_kind(Kind::Float);
        masked_mean(&(pool(fake) - pool(&warped)).abs(), &full)
    } else {
        masked_mean(&(fake - warped).abs(), &mask)
    }
}
