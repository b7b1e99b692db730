//! The horizontal bilinear warper omega of the paper's SMN section, on `grid_sampler_2d` (bilinear,
//! zeros outside, align_corners = true). Convention (METHOD.md): disparity d >= 0 in pixels; left pixel
//! (x, y) matches right pixel (x - d, y). The left view rebuilt from the right samples it at x - d_l
//! (`sign = -1`); the right view rebuilt from the left samples it at x + d_r (`sign = +1`).

use tch::{Kind, Tensor};

/// Samples `img` [N,C,H,W] at (x + sign * disp, y) for `disp` [N,1,H,W] in pixels. Returns the warped
/// image and the in-bounds mask [N,1,H,W] (1 where the sample position lies inside the image).
/// Gradients reach both the image and the disparity.
pub fn warp(img: &Tensor, disp: &Tensor, sign: f64) -> (Tensor, Tensor) {
    let size = img.size();
    let (n, h, w) = (size[0], size[2], size[3]);
    let kind = if img.kind() == Kind::Double { Kind::Double } else { Kind::Float };
    let opts = (kind, img.device());
    let xs = Tensor::arange(w, opts).view([1, 1, 1, w]);
    let ys = Tensor::arange(h, opts).view([1, 1, h, 1]);
    let x_src = xs + disp.to_kind(kind) * sign; // [N,1,H,W]
    let gx = &x_src * (2.0 / (w - 1).max(1) as f64) - 1.0;
    let gy = (ys * (2.0 / (h - 1).max(1) as f64) - 1.0).expand([n, 1, h, w], false);
    let grid = Tensor::cat(&[gx, gy], 1).permute([0, 2, 3, 1]); // [N,H,W,2] as (x, y)
    let warped = img.grid_sampler_2d(&grid, 0, 0, true);
    let inside = x_src.ge(0.0).logical_and(&x_src.le((w - 1) as f64));
    (warped, inside.to_kind(kind).detach())
}

/// Left view rebuilt from the right: I~l(x) = I_r(x - d_l(x)).
pub fn rebuild_left(right: &Tensor, disp_left_px: &Tensor) -> (Tensor, Tensor) {
    warp(right, disp_left_px, -1.0)
}

/// Right view rebuilt from the left: I~r(x) = I_l(x + d_r(x)).
pub fn rebuild_right(left: &Tensor, disp_right_px: &Tensor) -> (Tensor, Tensor) {
    warp(left, disp_right_px, 1.0)
}
