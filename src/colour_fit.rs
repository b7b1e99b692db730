//! A per-image colour map fitted through the current disparity (ours, not in the paper; config
//! `loss.nir_fit`): for each image of a batch, the least-squares map from the left view's colour (the
//! 20 monomials of degree <= 3 of r, g, b, and where a translator runs the cubic of its fake NIR) to
//! the right NIR view warped onto the left by the SMN's disparity. The SMN's NIR appearance term then
//! compares the fitted image with the right NIR. Twenty-odd coefficients per image cannot absorb a
//! wrong disparity, but they do learn each scene's own recolouring (its NIR gain, its materials), which
//! no single translation does (README, E33, E46). Pure functions of tensors.

use tch::{Kind, Tensor};

/// The 20 monomials of degree <= 3 of the channels of `rgb` [N,3,H,W] in [0, 1] (the first is 1):
/// [N,20,H,W]. Any other channel count C gives the monomials of its C channels.
pub fn cubic_terms(rgb: &Tensor) -> Tensor {
    let c = rgb.size()[1];
    let ch: Vec<Tensor> = (0..c).map(|i| rgb.narrow(1, i, 1)).collect();
    let mut terms = vec![Tensor::ones_like(&ch[0])];
    // Monomials of degree 1..3 as non-decreasing index tuples (i <= j <= k).
    for i in 0..c as usize {
        terms.push(ch[i].shallow_clone());
        for j in i..c as usize {
            terms.push(&ch[i] * &ch[j]);
            for k in j..c as usize {
                terms.push(&ch[i] * &ch[j] * &ch[k]);
            }
        }
    }
    Tensor::cat(&terms, 1)
}

/// Per image n: the coefficients c_n that minimise the mean over `mask` of (features_n . c_n -
/// target_n)^2 plus `ridge` |c_n|^2, applied to every pixel of features_n and clamped to [0, 1].
/// `features` [N,K,H,W], `target` and `mask` [N,1,H,W]; solved in double precision; returns
/// [N,1,H,W] with no graph (the fit is a constant to whatever loss uses it).
pub fn fit_map(features: &Tensor, target: &Tensor, mask: &Tensor, ridge: f64) -> Tensor {
    tch::no_grad(|| {
        let s = features.size();
        let (n, k, h, w) = (s[0], s[1], s[2], s[3]);
        let x = features.to_kind(Kind::Double).view([n, k, h * w]);
        let m = mask.to_kind(Kind::Double).view([n, 1, h * w]);
        let y = target.to_kind(Kind::Double).view([n, h * w, 1]);
        let count = m.sum_dim_intlist(&[2i64][..], true, Kind::Double).clamp_min(1.0); // [N,1,1]
        let xm = &x * &m;
        let eye = Tensor::eye(k, (Kind::Double, features.device())).unsqueeze(0);
        let a = xm.matmul(&x.transpose(1, 2)) / &count + eye * ridge; // [N,K,K]
        let b = xm.matmul(&y) / &count; // [N,K,1]
                                        // The ridge makes `a` positive definite, so the solve cannot fail; without the error check it
                                        // reads nothing back to the host (the trainer's steps never do, see `train`).
        let (coef, _) = Tensor::linalg_solve_ex(&a, &b, true, false); // [N,K,1]
        let out = coef.transpose(1, 2).matmul(&x); // [N,1,HW]
        out.view([n, 1, h, w]).clamp(0.0, 1.0).to_kind(features.kind())
    })
}

/// The left view's NIR as the fit sees it (`loss.nir_fit`): the colour map of the left VIS `vis`
/// [N,3,H,W] (and of the fake NIR `fake_nir` where there is one) fitted per image to the right NIR
/// `right_nir` rebuilt on the left at `disp_px` [N,1,H,W] (the left disparity in pixels, at the images'
/// size). All images in [0, 1]; returns [N,1,H,W] with no graph.
pub fn nir_through_disparity(
    vis: &Tensor,
    right_nir: &Tensor,
    fake_nir: Option<&Tensor>,
    disp_px: &Tensor,
    tile: i64,
) -> Tensor {
    let grey = |t: &Tensor| t.mean_dim(1, true, Kind::Float);
    let (target, mask) = crate::warp::rebuild_left(&grey(right_nir), &disp_px.detach());
    let mut feats = vec![cubic_terms(vis)];
    if let Some(f) = fake_nir {
        let f = grey(f);
        feats.extend([f.square(), f.pow_tensor_scalar(3), f]);
    }
    let feats = Tensor::cat(&feats, 1);
    if tile > 0 {
        fit_map_tiled(&feats, &target, &mask, tile)
    } else {
        fit_map(&feats, &target, &mask, RIDGE)
    }
}

/// `fit_map` in overlapping tiles: the image is cut into about `tile` x `tile` cells, a map is fitted
/// over each cell's neighbourhood (the cells around it, the support of a tent centred on it that falls
/// to 0 one cell away) and applied there, and the maps are blended with the tent weights, which sum to
/// 1 inside the image. Each object of a scene gets closer to its own recolouring than one map for the
/// whole image allows (README E47's check). Where a neighbourhood has fewer than 4 K in-view pixels
/// (K features), its map is left out; where no map covers a pixel, the whole image's is used.
pub fn fit_map_tiled(features: &Tensor, target: &Tensor, mask: &Tensor, tile: i64) -> Tensor {
    tch::no_grad(|| {
        let s = features.size();
        let (k, h, w) = (s[1], s[2], s[3]);
        let opts = (Kind::Double, features.device());
        let cells = |len: i64| (len as f64 / tile as f64).round().max(1.0) as i64;
        let (ny, nx) = (cells(h), cells(w));
        let (th, tw) = (h as f64 / ny as f64, w as f64 / nx as f64);
        // A tent over [c - t, c + t] on 0..len, as a 1-D tensor, and the window where it is positive.
        let tent = |c: f64, t: f64, len: i64| {
            let lo = ((c - t).floor() as i64 + 1).max(0);
            let hi = ((c + t).ceil() as i64).min(len);
            let x = Tensor::arange_start(lo, hi, opts);
            (lo, hi - lo, (((x + 0.5 - c).abs() / t).neg() + 1.0).clamp_min(0.0))
        };
        let acc = Tensor::zeros([s[0], 1, h, w], opts);
        let wsum = Tensor::zeros([s[0], 1, h, w], opts);
        for i in 0..ny {
            let (y0, hy, wy) = tent((i as f64 + 0.5) * th, th, h);
            for j in 0..nx {
                let (x0, wx_len, wx) = tent((j as f64 + 0.5) * tw, tw, w);
                let win = |t: &Tensor| t.narrow(2, y0, hy).narrow(3, x0, wx_len);
                let m = win(mask);
                // Images whose neighbourhood is too empty to fit get no weight from this tile.
                let enough = m.sum_dim_intlist(&[1i64, 2, 3][..], true, Kind::Double).ge((4 * k) as f64);
                let fit = fit_map(&win(features), &win(target), &m, RIDGE).to_kind(Kind::Double);
                let wt = (wy.view([1, 1, hy, 1]) * wx.view([1, 1, 1, wx_len])) * enough.to_kind(Kind::Double);
                let _ = acc.narrow(2, y0, hy).narrow(3, x0, wx_len).g_add_(&(&fit * &wt));
                let _ = wsum.narrow(2, y0, hy).narrow(3, x0, wx_len).g_add_(&wt.expand_as(&fit));
            }
        }
        let whole = fit_map(features, target, mask, RIDGE).to_kind(Kind::Double);
        let covered = wsum.gt(1e-9);
        let out = (acc / wsum.clamp_min(1e-9)).where_self(&covered, &whole);
        out.clamp(0.0, 1.0).to_kind(features.kind())
    })
}

/// The ridge of the per-image fits (on the mean of the features' products). The monomials of r, g, b
/// are nearly collinear, so it must be tiny not to bias the fit: 1e-6 costs 2 points of bad-3 in README
/// E46's check against 1e-9 (solved in double precision, it stays well-posed).
pub const RIDGE: f64 = 1e-9;
