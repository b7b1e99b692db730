//! 3x3 stride-1 convolution by Winograd's minimal filtering (Lavin & Gray, "Fast Algorithms for
//! Convolutional Neural Networks", CVPR 2016), written in libtorch tensor operations so that autograd
//! differentiates it. The same function as a valid `conv2d` with a 3x3 kernel (up to float rounding),
//! with fewer multiplications: F(2, 3) turns each 4-row strip d of the input into B^T d, each kernel g
//! into G g, multiplies the transforms position by position (a product over channels) and folds the
//! result back with A^T.
//!
//! Two forms, both used on the CPU for the residual blocks' 256-channel convolutions, where libtorch's
//! direct convolutions already run at this machine's GEMM peak (README, "Speed"):
//! - `tiles`, F(2x2, 3x3) in both directions: 16 multiplications per 2x2 outputs instead of 36, 16
//!   matrix products over channels. Its backward pass needs the transformed input, 4x the input's size.
//!   About 40 % less time forward + backward; used where no graph is recorded (inference, frozen passes).
//! - `rows`, F(2, 3) down the rows and a 1x3 convolution along them: 24 multiplications instead of 36,
//!   one grouped convolution. It keeps 2x the input (the plain convolution keeps it once: at the
//!   paper's widths this sets the peak memory above PyTorch's, README "Speed"). About 23 % less time;
//!   used where a graph is recorded unless `XSTEREO_WINOGRAD=frozen` keeps the plain one there.
//!
//! Elsewhere (few channels, few tiles, odd sizes, CUDA, and CPUs with AVX-512, whose oneDNN kernels
//! beat both forms: `forms`) the plain convolution is as fast or faster, and `conv3x3` takes it.

use tch::{Device, Kind, Tensor};

/// Fewest input channels for which the transforms cost less than the multiplications they save.
const MIN_CHANNELS: i64 = 128;

/// G of F(2, 3): the 3 kernel taps to the 4 transformed positions.
const G: [[f32; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];

/// Whether a Winograd form beats the plain convolution of the padded input `xp` ([N, C, H+2, W+2]): on
/// the CPU, float, output H and W even, at least 128 input channels and at least twice as many 2x2
/// output tiles as input channels (measured at 512x384 and 128x128: below either bound the plain
/// convolution is as fast or faster).
pub fn suits(xp: &Tensor) -> bool {
    let s = xp.size();
    if xp.device() != Device::Cpu || xp.kind() != Kind::Float || s.len() != 4 {
        return false;
    }
    let (n, c, h, w) = (s[0], s[1], s[2] - 2, s[3] - 2);
    h > 0 && w > 0 && h % 2 == 0 && w % 2 == 0 && c >= MIN_CHANNELS && n * (h / 2) * (w / 2) >= 2 * c
}

/// Where the Winograd forms are used: nowhere, only in passes that record no graph (inference, frozen
/// translations: the tile form, which keeps nothing for a backward pass), or also where a graph is
/// recorded (the row form, which keeps twice its padded input for the backward pass where the plain
/// convolution keeps it once).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Forms {
    Off,
    Frozen,
    On,
}

/// The machine's rule: `XSTEREO_WINOGRAD=on`, `frozen` or `off`, or by default `on` on x86 CPUs without
/// AVX-512 and `off` elsewhere. Measured both ways: on an AMD EPYC (Zen 1, AVX2) oneDNN's direct 3x3
/// convolutions ran at the machine's GEMM peak and the forms took the paper preset's iteration to 0.80
/// of PyTorch's; on an Intel Xeon with AVX-512 and AMX, oneDNN's own kernels are faster (256x192, paper
/// widths: iteration 9.5 s against 10.3 s, inference 0.66 s against 0.85 s, peak memory 3.5 against
/// 3.9 GB without the forms).
pub fn forms() -> Forms {
    static F: std::sync::OnceLock<Forms> = std::sync::OnceLock::new();
    *F.get_or_init(|| {
        let (f, warning) = forms_from(std::env::var("XSTEREO_WINOGRAD").ok().as_deref(), cpu_has_avx512());
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        f
    })
}

/// `forms`' rule as a pure function of the variable's value and the CPU: the forms, and a warning
/// where the value is none of `on`, `frozen`, `off` (the machine's default is taken then).
pub fn forms_from(value: Option<&str>, avx512: bool) -> (Forms, Option<String>) {
    let default = if avx512 { Forms::Off } else { Forms::On };
    match value {
        Some("on") => (Forms::On, None),
        Some("frozen") => (Forms::Frozen, None),
        Some("off") => (Forms::Off, None),
        None => (default, None),
        Some(other) => (
            default,
            Some(format!(
                "XSTEREO_WINOGRAD={other:?} is none of on, frozen, off: using this machine's default ({default:?})"
            )),
        ),
    }
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_avx512() -> bool {
    false
}

/// Whether `conv3x3` takes a Winograd form for `xp` on this machine.
pub fn used(xp: &Tensor) -> bool {
    suits(xp)
        && match forms() {
            Forms::On => true,
            Forms::Frozen => !xp.requires_grad(),
            Forms::Off => false,
        }
}

/// A 3x3 convolution of the padded input `xp` with kernels `w` [Co, Ci, 3, 3] and bias `b`, stride 1:
/// a Winograd form where this machine's rule (`forms`) and the input (`suits`) say it is the faster
/// one, `conv2d` otherwise. The same function either way (tested).
pub fn conv3x3(xp: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    conv3x3_with(xp, w, b, forms())
}

/// `conv3x3` under rule `forms`: `tiles` where no graph is recorded and (`On`) `rows` where one is,
/// wherever a form `suits` the input; otherwise, and elsewhere, the plain convolution.
pub fn conv3x3_with(xp: &Tensor, w: &Tensor, b: Option<&Tensor>, forms: Forms) -> Tensor {
    let plain = || xp.conv2d(w, b, [1, 1], [0, 0], [1, 1], 1);
    if forms == Forms::Off || !suits(xp) {
        return plain();
    }
    // G applied down the kernels' rows; the result needs a gradient exactly when a graph is recorded.
    let g_rows = kernel_rows(w);
    match (xp.requires_grad() || g_rows.requires_grad(), forms) {
        (false, _) => tiles(xp, &g_rows, b),
        (true, Forms::On) => rows(xp, &g_rows, b),
        (true, _) => plain(),
    }
}

/// G as a [4, 3] tensor on `like`'s device, of its kind.
fn g_matrix(like: &Tensor) -> Tensor {
    Tensor::from_slice(G.as_flattened()).view([4, 3]).to(like.device()).to_kind(like.kind())
}

/// G g for every kernel, down its rows: [4, Co, Ci, 3] (transformed row position first).
pub fn kernel_rows(w: &Tensor) -> Tensor {
    let s = w.size();
    g_matrix(w).mm(&w.permute([2, 0, 1, 3]).reshape([3, -1])).view([4, s[0], s[1], 3])
}

/// The even and odd halves of `x` along `dim` (of even size), each shifted by 0 and by 1: the rows (or
/// columns) 2i, 2i+1, 2i+2, 2i+3 of every tile i, as views of `x`.
fn tile_rows(x: &Tensor, dim: i64, tiles: i64) -> [Tensor; 4] {
    let mut shape = x.size();
    let d = dim as usize;
    shape[d] /= 2;
    shape.insert(d + 1, 2);
    let halves = x.reshape(shape.as_slice()).unbind(dim + 1);
    let (even, odd) = (&halves[0], &halves[1]);
    [even.narrow(dim, 0, tiles), odd.narrow(dim, 0, tiles), even.narrow(dim, 1, tiles), odd.narrow(dim, 1, tiles)]
}

/// B^T of F(2, 3) along `dim`: rows d0..d3 of each 4-row tile to d0 - d2, d1 + d2, d2 - d1, d1 - d3.
fn input_transform(x: &Tensor, dim: i64, tiles: i64) -> [Tensor; 4] {
    let [d0, d1, d2, d3] = tile_rows(x, dim, tiles);
    [&d0 - &d2, &d1 + &d2, &d2 - &d1, &d1 - &d3]
}

/// A^T of F(2, 3): four products m0..m3 to the two outputs m0 + m1 + m2 and m1 - m2 - m3.
fn output_transform(m: [&Tensor; 4]) -> [Tensor; 2] {
    [m[0] + m[1] + m[2], m[1] - m[2] - m[3]]
}

/// F(2, 3) down the rows of `xp`, then for each of the 4 transformed row positions a 1x3 convolution
/// along the rows by that position's kernels `g_rows` ([4, Co, Ci, 3], from `kernel_rows`), the four
/// as one grouped convolution.
pub fn rows(xp: &Tensor, g_rows: &Tensor, b: Option<&Tensor>) -> Tensor {
    let s = xp.size();
    let (n, ci, h, wd) = (s[0], s[1], s[2] - 2, s[3] - 2);
    let co = g_rows.size()[1];
    let t = Tensor::stack(&input_transform(xp, 2, h / 2), 1).view([n, 4 * ci, h / 2, wd + 2]);
    // Both outputs of A^T take m1 with coefficient 1, so the bias rides on position 1's convolution.
    let bias = b.map(|b| {
        let z = b.zeros_like();
        Tensor::cat(&[&z, b, &z, &z], 0)
    });
    let m = t.conv2d(&g_rows.reshape([4 * co, ci, 1, 3]), bias.as_ref(), [1, 1], [0, 0], [1, 1], 4);
    let m = m.view([n, 4, co, h / 2, wd]).unbind(1);
    Tensor::stack(&output_transform([&m[0], &m[1], &m[2], &m[3]]), 3).reshape([n, co, h, wd])
}

/// F(2x2, 3x3): B^T over the rows of each 4x4 tile and then over its columns, the 16 positions' products
/// over channels as 16 matrix products, A^T back over both. `g_rows` as for `rows`.
pub fn tiles(xp: &Tensor, g_rows: &Tensor, b: Option<&Tensor>) -> Tensor {
    let s = xp.size();
    let (n, ci, h, wd) = (s[0], s[1], s[2] - 2, s[3] - 2);
    let (th, tw) = (h / 2, wd / 2);
    let co = g_rows.size()[1];
    // U = G g G^T: [16, Co, Ci], position (r, c) at 4r + c.
    let u = g_rows.matmul(&g_matrix(g_rows).tr()).permute([0, 3, 1, 2]).reshape([16, co, ci]);
    // V: 16 x [Ci, N, th, tw], channels before the batch (a transposed view; the stack writes V in that
    // order), so that the products over channels are plain matrix products for any batch.
    let xt = xp.transpose(0, 1);
    let mut v = Vec::with_capacity(16);
    for r in input_transform(&xt, 2, th) {
        v.extend(input_transform(&r, 3, tw));
    }
    let v = Tensor::stack(&v, 0).reshape([16, ci, n * th * tw]);
    let m = u.matmul(&v).view([16, co, n, th, tw]);
    // [N, Co, th, tw] each. A^T over the row position r for each column position c, then over c; the
    // 2x2 outputs of each tile interleaved back into [N, Co, H, W].
    let m: Vec<Tensor> = m.unbind(0).iter().map(|t| t.transpose(0, 1)).collect();
    let over_r: Vec<[Tensor; 2]> =
        (0..4).map(|c| output_transform([&m[c], &m[4 + c], &m[8 + c], &m[12 + c]])).collect();
    let out_rows: Vec<Tensor> = (0..2)
        .map(|a| Tensor::stack(&output_transform([&over_r[0][a], &over_r[1][a], &over_r[2][a], &over_r[3][a]]), -1))
        .collect();
    let y = Tensor::stack(&out_rows, 3).reshape([n, co, h, wd]);
    match b {
        Some(b) => y + b.view([1, co, 1, 1]),
        None => y,
    }
}
