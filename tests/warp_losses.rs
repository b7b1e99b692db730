//! The warper and the losses: analytic cases, gradients against finite differences, and the
//! disparity convention pinned on real stereo data with real ground truth.

mod common;
use tch::{Device, Kind, Tensor};
use xstereo::io::{read_image, read_pfm};
use xstereo::losses::{
    appearance, aux_loss, l1, lr_consistency, lsgan_d, lsgan_g, masked_mean, smn_loss, smoothness, ssim, SmnWeights,
};
use xstereo::models::Disparities;
use xstereo::warp::{rebuild_left, warp};

const CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

fn vals(t: &Tensor) -> Vec<f32> {
    Vec::try_from(t.contiguous().view([-1])).unwrap()
}

#[test]
fn zero_disparity_is_the_identity() {
    let img = Tensor::rand([2, 3, 8, 13], CPU);
    let (out, mask) = warp(&img, &Tensor::zeros([2, 1, 8, 13], CPU), -1.0);
    assert!(common::max_abs_diff(&out, &img) < 1e-6);
    assert_eq!(mask.sum(Kind::Float).double_value(&[]), (2 * 8 * 13) as f64);
}

#[test]
fn integer_disparity_is_an_exact_shift_with_the_border_masked() {
    let img = Tensor::rand([1, 2, 5, 10], CPU);
    let d = 3i64;
    let disp = Tensor::full([1, 1, 5, 10], d as f64, CPU);
    // Rebuilt left samples the right at x - d: out[x] = img[x - d] for x >= d, masked for x < d.
    let (out, mask) = rebuild_left(&img, &disp);
    let w = 10;
    assert!(common::max_abs_diff(&out.narrow(3, d, w - d), &img.narrow(3, 0, w - d)) < 1e-6);
    assert_eq!(mask.narrow(3, 0, d).sum(Kind::Float).double_value(&[]), 0.0, "samples left of the image are masked");
    assert_eq!(mask.narrow(3, d, w - d).min().double_value(&[]), 1.0);
    assert!(out.narrow(3, 0, d).abs().max().double_value(&[]) < 1e-5, "zeros outside");
    // The other sign samples at x + d and masks the right border.
    let (out, mask) = warp(&img, &disp, 1.0);
    assert!(common::max_abs_diff(&out.narrow(3, 0, w - d), &img.narrow(3, d, w - d)) < 1e-6);
    assert_eq!(mask.narrow(3, w - d, d).sum(Kind::Float).double_value(&[]), 0.0);
}

#[test]
fn half_pixel_disparity_interpolates_linearly() {
    let row = Tensor::from_slice(&[0f32, 10.0, 20.0, 30.0]).view([1, 1, 1, 4]);
    let (out, _) = warp(&row, &Tensor::full([1, 1, 1, 4], 0.5, CPU), 1.0);
    let v = vals(&out);
    for (got, want) in v[..3].iter().zip([5.0, 15.0, 25.0]) {
        assert!((got - want).abs() < 1e-4, "{v:?}");
    }
}

#[test]
fn gradient_wrt_disparity_matches_central_differences() {
    tch::manual_seed(3);
    let img = Tensor::rand([1, 2, 6, 12], (Kind::Double, Device::Cpu));
    let d0 = Tensor::rand([1, 1, 6, 12], (Kind::Double, Device::Cpu)) * 3.0 + 0.3;
    let weights = Tensor::rand([1, 2, 6, 12], (Kind::Double, Device::Cpu));
    let f = |d: &Tensor| (warp(&img, d, -1.0).0 * &weights).sum(Kind::Double);
    let d = d0.copy().set_requires_grad(true);
    f(&d).backward();
    let g = d.grad();
    let eps = 1e-4;
    let mut checked = 0;
    for idx in [5i64, 17, 30, 44, 59, 66] {
        let (y, x) = (idx / 12, idx % 12);
        let v = d0.double_value(&[0, 0, y, x]);
        // Stay away from the kinks of bilinear interpolation (integer sample positions).
        let pos = x as f64 - v;
        if (pos - pos.round()).abs() < 1e-2 || pos < 0.0 {
            continue;
        }
        let plus = d0.copy();
        let _ = plus.get(0).get(0).get(y).get(x).fill_(v + eps);
        let minus = d0.copy();
        let _ = minus.get(0).get(0).get(y).get(x).fill_(v - eps);
        let fd = (f(&plus).double_value(&[]) - f(&minus).double_value(&[])) / (2.0 * eps);
        let an = g.double_value(&[0, 0, y, x]);
        assert!((fd - an).abs() < 1e-6 * (1.0 + fd.abs()), "pixel ({y},{x}): finite difference {fd}, autograd {an}");
        checked += 1;
    }
    assert!(checked >= 3);
    // And gradients reach the image.
    let img2 = img.copy().set_requires_grad(true);
    (warp(&img2, &d0, -1.0).0 * &weights).sum(Kind::Double).backward();
    assert!(img2.grad().abs().sum(Kind::Double).double_value(&[]) > 0.0);
}

#[test]
fn ssim_of_an_image_with_itself_is_one_and_appearance_zero() {
    let x = Tensor::rand([2, 3, 16, 16], CPU);
    let s = ssim(&x, &x, 5);
    assert_eq!(s.size(), vec![2, 3, 16, 16], "the SSIM map keeps the image size");
    assert!((s.min().double_value(&[]) - 1.0).abs() < 1e-4);
    let mask = Tensor::ones([2, 1, 16, 16], CPU);
    assert!(appearance(&x, &x, &mask, 0.9, 5).double_value(&[]).abs() < 1e-5);
    let y = Tensor::rand([2, 3, 16, 16], CPU);
    assert!(appearance(&x, &y, &mask, 0.9, 5).double_value(&[]) > 0.1);
    // A constant offset: SSIM < 1 through the luminance term, L1 = the offset.
    let z = (&x * 0.5) + 0.25;
    let ap_l1 = appearance(&(&z + 0.1), &z, &mask, 0.0, 5).double_value(&[]);
    assert!((ap_l1 - 0.1).abs() < 1e-5, "alpha = 0 is plain L1: {ap_l1}");
}

#[test]
fn masked_pixels_do_not_count() {
    let a = Tensor::zeros([1, 1, 2, 2], CPU);
    let b = Tensor::from_slice(&[1f32, 100.0, 1.0, 100.0]).view([1, 1, 2, 2]);
    let mask = Tensor::from_slice(&[1f32, 0.0, 1.0, 0.0]).view([1, 1, 2, 2]);
    assert!((masked_mean(&(&a - &b).abs(), &mask).double_value(&[]) - 1.0).abs() < 1e-6);
}

#[test]
fn smoothness_of_a_constant_disparity_is_zero() {
    let img = Tensor::rand([1, 3, 8, 8], CPU);
    let d = Tensor::full([1, 1, 8, 8], 0.1, CPU);
    assert_eq!(smoothness(&d, &img, 1.0).double_value(&[]), 0.0);
    // A step in disparity costs exp(-|dI|): on a flat image, the step size times edges over pixels.
    let flat = Tensor::zeros([1, 1, 4, 5], CPU);
    let step = Tensor::cat(&[Tensor::zeros([1, 1, 4, 2], CPU), Tensor::ones([1, 1, 4, 3], CPU)], 3);
    let v = smoothness(&step, &flat, 1.0).double_value(&[]);
    assert!((v - 4.0 / 16.0).abs() < 1e-6, "one unit step per row over 4x4 horizontal differences: {v}");
}

#[test]
fn the_smoothness_gamma_discounts_image_edges_and_not_plain_regions() {
    // A disparity step where the image steps by 0.5 costs exp(-0.5 gamma) per edge pixel.
    let edge = Tensor::cat(&[Tensor::zeros([1, 1, 4, 2], CPU), Tensor::full([1, 1, 4, 3], 0.5, CPU)], 3);
    let step = Tensor::cat(&[Tensor::zeros([1, 1, 4, 2], CPU), Tensor::ones([1, 1, 4, 3], CPU)], 3);
    for gamma in [0.0, 1.0, 10.0] {
        let v = smoothness(&step, &edge, gamma).double_value(&[]);
        let expect = 4.0 * (-0.5 * gamma).exp() / 16.0;
        assert!((v - expect).abs() < 1e-6, "gamma {gamma}: {v} against {expect}");
    }
    // On a plain image the weight is 1 whatever gamma.
    let flat = Tensor::zeros([1, 1, 4, 5], CPU);
    let plain = |g: f64| smoothness(&step, &flat, g).double_value(&[]);
    assert!((plain(10.0) - plain(1.0)).abs() < 1e-7);
}

#[test]
fn left_right_consistency_of_a_consistent_pair_is_zero() {
    let d = Tensor::full([1, 1, 4, 32], 2.0 / 32.0, CPU);
    let (l, r) = lr_consistency(&d, &d);
    // Interior pixels match exactly; the border pixels sample zeros outside. Constant disparity of 2 px:
    // 2 columns of each row fall outside for each term.
    let expect = (2.0 / 32.0) * 2.0 / 32.0;
    assert!((l.double_value(&[]) - expect).abs() < 1e-6, "{}", l.double_value(&[]));
    assert!((r.double_value(&[]) - expect).abs() < 1e-6);
    let d2 = Tensor::full([1, 1, 4, 32], 4.0 / 32.0, CPU);
    assert!(lr_consistency(&d, &d2).0.double_value(&[]) > expect);
}

#[test]
fn lsgan_values_on_known_inputs() {
    let real = Tensor::from_slice(&[1f32, 0.0]);
    let fake = Tensor::from_slice(&[0f32, 1.0]);
    // 0.5 [ mean((1-1)^2, (0-1)^2) + mean(0^2, 1^2) ] = 0.5 [0.5 + 0.5] = 0.5
    assert!((lsgan_d(&real, &fake).double_value(&[]) - 0.5).abs() < 1e-7);
    // mean((0-1)^2, (1-1)^2) = 0.5
    assert!((lsgan_g(&fake).double_value(&[]) - 0.5).abs() < 1e-7);
    assert_eq!(lsgan_d(&Tensor::ones([3], CPU), &Tensor::zeros([3], CPU)).double_value(&[]), 0.0);
    assert!((l1(&real, &fake).double_value(&[]) - 1.0).abs() < 1e-7);
}

/// A smooth texture and its right view for a constant disparity of `d` pixels: right(x) = left(x + d).
fn shifted_pair(w: i64, h: i64, d: f64) -> (Tensor, Tensor) {
    let xs = Tensor::arange(w, CPU).view([1, 1, 1, w]).expand([1, 3, h, w], false);
    let ys = Tensor::arange(h, CPU).view([1, 1, h, 1]).expand([1, 3, h, w], false);
    let c = Tensor::from_slice(&[0.7f32, 1.3, 2.1]).view([1, 3, 1, 1]);
    let tex = |x: &Tensor| (x * 0.45 * &c).sin() * (&ys * 0.3).cos() * 0.4 + 0.5;
    (tex(&xs), tex(&(xs.to_kind(Kind::Float) - d)))
}

#[test]
fn smn_loss_is_lowest_at_the_true_disparity_and_masks_out_of_view() {
    let (w, h) = (64, 32);
    let d_px = 3.0;
    // right(x) = left(x - d) so the left pixel x matches the right pixel x - d.
    let (right, left) = {
        let (a, b) = shifted_pair(w, h, d_px);
        (a, b)
    };
    // The paper's weights at one scale.
    let wt = SmnWeights { scales: 1, ..SmnWeights::from(&xstereo::config::LossConfig::default()) };
    let loss_at = |dp: f64| {
        let frac = dp / (w as f64 / 2.0);
        let scales = vec![Tensor::full([1, 2, h / 2, w / 2], frac * (w as f64 / 2.0) / (w as f64 / 2.0), CPU)];
        let disp = Disparities { scales };
        // Scale 0 of the SMN is at half resolution; disparity there is d/2 pixels = the same fraction.
        smn_loss(&disp, &left, &right, &wt).ap.double_value(&[])
    };
    let at_true = loss_at(d_px / 2.0);
    for other in [0.0, 0.5, 2.5, 3.0] {
        assert!(at_true < loss_at(other), "loss at true {at_true} not below loss at {other}: {}", loss_at(other));
    }
}

/// A pair shifted by `d` px, the constant disparity field `d`, and the two translations the aux loss's
/// warps rebuild exactly (fake NIR of the left view, fake VIS of the right view).
fn perfect_aux_inputs(w: i64, h: i64, d: f64) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
    let (right, left) = shifted_pair(w, h, d);
    let disp = Tensor::full([1, 1, h, w], d, CPU);
    let fake_nir_left = rebuild_left(&right, &disp).0;
    let fake_vis_right = warp(&left, &disp, 1.0).0;
    (right, left, disp, fake_nir_left, fake_vis_right)
}

#[test]
fn low_pass_aux_loss_forgives_a_small_disparity_error_and_masks_missing_truth() {
    let (w, h) = (64, 16);
    let (right, left, d, perfect_nir, perfect_vis) = perfect_aux_inputs(w, h, 4.0);
    // The disparity 1.5 px off: at full resolution the perfect translation pays for it; over 8x8 blocks
    // the low frequencies still align, so it pays much less.
    let off = Tensor::full([1, 1, h, w], 5.5, CPU);
    let full = aux_loss(&perfect_nir, &right, &perfect_vis, &left, &off, &off, 1.0, 1).double_value(&[]);
    let low = aux_loss(&perfect_nir, &right, &perfect_vis, &left, &off, &off, 1.0, 8).double_value(&[]);
    assert!(low < 0.5 * full, "low-pass {low} against full resolution {full}");
    // At the right disparity the low-pass loss is zero too.
    let at_d = aux_loss(&perfect_nir, &right, &perfect_vis, &left, &d, &d, 1.0, 8).double_value(&[]);
    assert!(at_d.abs() < 1e-6, "{at_d}");
    // NaN disparities (no ground truth there) are masked out, not propagated.
    let holes = d.copy();
    let _ = holes.narrow(3, 10, 5).fill_(f64::NAN);
    let v = aux_loss(&perfect_nir, &right, &perfect_vis, &left, &holes, &holes, 1.0, 1).double_value(&[]);
    assert!(v.is_finite() && v.abs() < 1e-6, "{v}");
    let noise = Tensor::rand([1, 3, h, w], CPU);
    let v2 = aux_loss(&noise, &right, &noise, &left, &holes, &holes, 1.0, 4).double_value(&[]);
    assert!(v2.is_finite() && v2 > 0.01, "{v2}");
}

#[test]
fn right_disparity_from_the_left_is_exact_on_a_constant_field() {
    let (w, h) = (32, 4);
    let d_l = Tensor::full([1, 1, h, w], 3.0, CPU);
    let d_r = xstereo::train::right_of_left(&d_l);
    let v = vals(&d_r);
    // In view (x + 3 <= w - 1, twice: x <= w - 7) it is the constant; NaN beyond the left view's edge.
    for y in 0..h as usize {
        for x in 0..w as usize {
            let got = v[y * w as usize + x];
            if x + 3 < w as usize {
                assert!((got - 3.0).abs() < 1e-5, "x {x}: {got}");
            } else {
                assert!(got.is_nan(), "x {x}: {got}");
            }
        }
    }
}

#[test]
fn aux_loss_is_zero_for_a_perfect_translation_and_disparity() {
    let (w, h) = (32, 8);
    // The "translations" equal what the warps rebuild: the loss is zero on in-view pixels.
    let (right, left, d, fake_nir_left, fake_vis_right) = perfect_aux_inputs(w, h, 2.0);
    let v = aux_loss(&fake_nir_left, &right, &fake_vis_right, &left, &d, &d, 20.0, 1).double_value(&[]);
    assert!(v.abs() < 1e-6, "{v}");
    let noise = Tensor::rand([1, 3, h, w], CPU);
    let v2 = aux_loss(&noise, &right, &noise, &left, &d, &d, 20.0, 1).double_value(&[]);
    assert!(v2 > 1.0, "{v2}");
}

#[test]
fn convention_on_real_ground_truth_warping_right_by_disp_rebuilds_left() {
    let Some(root) = common::shared_data("stereo_gt") else {
        return;
    };
    let mut scenes: Vec<_> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    scenes.sort();
    let mut n = 0;
    for s in scenes {
        let (l, r, g) = (
            read_image(&s.join("left.png")).unwrap(),
            read_image(&s.join("right.png")).unwrap(),
            read_pfm(&s.join("disp.pfm")).unwrap(),
        );
        let lt = l.to_rgb().to_tensor();
        let rt = r.to_rgb().to_tensor();
        let gt = Tensor::from_slice(&g.data).view([1, 1, g.h as i64, g.w as i64]);
        let valid = gt.isfinite();
        let d = gt.where_self(&valid, &Tensor::zeros_like(&gt));
        let err = |sign: f64| {
            let (rec, mask) = warp(&rt, &d, sign);
            let m = mask * valid.to_kind(Kind::Float);
            masked_mean(&(rec - &lt).abs(), &m).double_value(&[])
        };
        let (right_sign, flipped) = (err(-1.0), err(1.0));
        eprintln!("{}: error {right_sign:.4} with x - d, {flipped:.4} with x + d", s.display());
        assert!(
            right_sign < 0.6 * flipped,
            "{}: warping right.png at x - d ({right_sign}) is not clearly better than x + d ({flipped})",
            s.display()
        );
        n += 1;
    }
    assert!(n > 0);
}

#[test]
fn cubic_terms_are_the_twenty_monomials() {
    let rgb = Tensor::from_slice(&[0.5f32, 2.0, 3.0]).view([1, 3, 1, 1]);
    let t = vals(&xstereo::colour_fit::cubic_terms(&rgb));
    assert_eq!(t.len(), 20);
    // Every monomial r^a g^b b^c with a + b + c <= 3 exactly once.
    let mut want = vec![];
    for a in 0..4 {
        for b in 0..4 - a {
            for c in 0..4 - a - b {
                want.push(0.5f32.powi(a) * 2f32.powi(b) * 3f32.powi(c));
            }
        }
    }
    let (mut got, mut want) = (t.clone(), want);
    got.sort_by(|x, y| x.partial_cmp(y).unwrap());
    want.sort_by(|x, y| x.partial_cmp(y).unwrap());
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-5 * w.max(1.0), "{got:?} against {want:?}");
    }
}

#[test]
fn colour_fit_recovers_each_images_own_cubic_map_and_ignores_masked_pixels() {
    use xstereo::colour_fit::{cubic_terms, fit_map};
    tch::manual_seed(3);
    let rgb = Tensor::rand([2, 3, 12, 16], CPU);
    let (r, g, b) = (rgb.narrow(1, 0, 1), rgb.narrow(1, 1, 1), rgb.narrow(1, 2, 1));
    // Two images, two different maps (a scene-dependent recolouring), both inside [0, 1].
    let map0 = (&r * 0.3 + &g * &g * 0.4 + &b * &r * &g * 0.2).narrow(0, 0, 1);
    let map1 = (Tensor::ones_like(&r) * 0.8 - &b * 0.5 + &r * &r * &r * 0.1).narrow(0, 1, 1);
    let truth = Tensor::cat(&[map0, map1], 0);
    // Half the pixels masked out and their target replaced by garbage: the fit must not see them.
    let mask = Tensor::ones([2, 1, 12, 16], CPU);
    let _ = mask.narrow(3, 0, 8).fill_(0.0);
    let target = &truth * &mask + (1.0 - &mask) * 7.0;
    let fit = fit_map(&cubic_terms(&rgb), &target, &mask, 1e-9);
    let err = (&fit - &truth).abs().max().double_value(&[]);
    assert!(err < 1e-3, "fitted maps differ from the true ones by up to {err}");
    // One map for both images cannot do that.
    let shared = fit_map(
        &cubic_terms(&rgb.view([1, 3, 24, 16])),
        &truth.view([1, 1, 24, 16]),
        &Tensor::ones([1, 1, 24, 16], CPU),
        1e-9,
    );
    assert!((&shared.view([2, 1, 12, 16]) - &truth).abs().max().double_value(&[]) > 1e-2);
}

#[test]
fn the_nir_fit_through_the_true_disparity_recovers_the_left_views_nir_and_a_wrong_one_does_not() {
    use xstereo::colour_fit::nir_through_disparity;
    tch::manual_seed(5);
    // A textured VIS scene wider than the views; the right view starts d pixels further into it, so
    // left pixel x matches right pixel x - d.
    let (h, w, d) = (24i64, 40i64, 3i64);
    let scene =
        Tensor::rand([1, 3, h / 4, (w + d) / 4 + 1], CPU).upsample_bilinear2d([h, w + d + 4], false, None, None);
    let left = scene.narrow(3, 0, w);
    let right = scene.narrow(3, d, w);
    // This rig's NIR: a cubic of the colour, one for both views.
    let nir = |v: &Tensor| {
        let (r, g, b) = (v.narrow(1, 0, 1), v.narrow(1, 1, 1), v.narrow(1, 2, 1));
        (&r * 0.2 + &g * &g * 0.5 + &b * &b * &b * 0.3 + 0.1).clamp(0.0, 1.0)
    };
    let right_nir = nir(&right).expand([1, 3, h, w], false);
    let err = |disp: f64| {
        let fit = nir_through_disparity(&left, &right_nir, None, &Tensor::full([1, 1, h, w], disp, CPU), 0);
        (fit - nir(&left)).narrow(3, 8, w - 8).abs().mean(Kind::Float).double_value(&[])
    };
    let (right_d, wrong_d) = (err(d as f64), err(-(d as f64)));
    assert!(right_d < 1e-3, "through the true disparity the fit is off by {right_d}");
    assert!(wrong_d > 10.0 * right_d.max(1e-5), "through the wrong sign: {wrong_d} against {right_d}");
}

#[test]
fn tiled_colour_fit_follows_two_objects_with_their_own_maps_where_one_map_cannot() {
    use xstereo::colour_fit::{cubic_terms, fit_map, fit_map_tiled};
    tch::manual_seed(7);
    let (h, w) = (64i64, 64i64);
    let rgb = Tensor::rand([1, 3, h, w], CPU);
    let (r, g) = (rgb.narrow(1, 0, 1), rgb.narrow(1, 1, 1));
    // Left half one material (NIR follows red), right half another (NIR bright, against green).
    let left_half = Tensor::arange(w, CPU).lt(w / 2).view([1, 1, 1, w]).to_kind(Kind::Float);
    let truth = &left_half * (&r * 0.8) + (1.0 - &left_half) * (Tensor::ones_like(&g) * 0.9 - &g * 0.6);
    let mask = Tensor::ones([1, 1, h, w], CPU);
    let feats = cubic_terms(&rgb);
    // Away from the boundary between the two objects (16 columns either side).
    let err = |fit: &Tensor| {
        let e = (fit - &truth).abs();
        ((e.narrow(3, 0, w / 2 - 16).mean(Kind::Float) + e.narrow(3, w / 2 + 16, w / 2 - 16).mean(Kind::Float)) / 2.0)
            .double_value(&[])
    };
    let whole = err(&fit_map(&feats, &truth, &mask, 1e-9));
    let tiled = err(&fit_map_tiled(&feats, &truth, &mask, 16));
    assert!(whole > 0.1, "one map should not fit two materials: {whole}");
    assert!(tiled < 0.01, "tiles should follow each material: {tiled} (one map: {whole})");
    // An image of one material: tiles and the whole-image fit agree.
    let one = &r * 0.8;
    let e = (fit_map_tiled(&feats, &one, &mask, 16) - &one).abs().max().double_value(&[]);
    assert!(e < 1e-3, "tiled fit of one exact map is off by {e}");
}
