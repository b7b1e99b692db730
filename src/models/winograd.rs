//! 3x3 stride-1 convolution by Winograd's minimal filtering (Lavin & Gray, "Fast Algorithms for
//! Convolutional Neural Networks", CVPR 2016), written in libtorch tensor operations so that autograd
//! differentiates it. The same function as a valid `conv2d` with a 3x3 kernel (up to float rounding),
//! with fewer multiplications: F(m, 3) turns each (m+2)-row strip d of the input into B^T d, each
//! kernel g into G g, multiplies the transforms position by position (a product over channels) and
//! folds the result back with A^T.
//!
//! Three forms for the residual blocks' 256-channel convolutions on the CPU (README, "Speed"):
//! - `tiles_4x4`, F(4x4, 3x3): 36 multiplications per 4x4 outputs instead of 144, the products over
//!   channels one grouped 1x1 convolution (oneDNN's). Where no graph is recorded (inference, frozen
//!   passes) and the output's sides are multiples of 4; the kernels' transform is kept for weights
//!   that convolve twice without a graph (`KernelCache`: inference, evaluation). On an AMD EPYC with
//!   AVX-512 (Zen 4) 0.55-0.7x the plain convolution's time with the kernels kept.
//! - `tiles`, F(2x2, 3x3) in both directions: 16 multiplications per 2x2 outputs instead of 36, 16
//!   matrix products over channels. Its backward pass needs the transformed input, 4x the input's size.
//!   Where no graph is recorded and F(4x4) does not fit, on machines without AVX-512 (rule `On`).
//! - `rows_4`, F(4, 3) down the rows and a 1x3 convolution along them: 18 multiplications per 4x1
//!   outputs instead of 36, one grouped convolution (6 groups). It keeps 1.5x the input for the
//!   backward pass (the plain convolution keeps it once). Used where a graph is recorded under rule
//!   `On` and the output's height is a multiple of 4: forward and backward 0.68-0.71x the plain
//!   convolution's time and 0.82-0.83x `rows`' on an AVX2 EPYC (Zen 3; `bench --what convs`).
//! - `rows`, F(2, 3) down the rows and a 1x3 convolution along them: 12 multiplications per 2x1
//!   outputs instead of 18 (4 groups). It keeps 2x the input. About 23 % less time than the plain
//!   convolution on an AVX2 EPYC (Zen 1), 14-18 % on a Zen 3; used where a graph is recorded under
//!   rule `On` and the output's height is even but not a multiple of 4.
//!
//! - `weight_grad_4x4`: F(4x4)'s kernel gradient, for `layers::LeanBlock`, whose backward pass is
//!   written out (no graph): the residual blocks in training then take F(4x4) for the forward pass,
//!   the input's gradient and the kernels' gradient, and keep no transformed input at all.
//!
//! On CPUs with AVX-512 the F(4x4) pieces (`kernels_4x4`, `tiles_4x4_with`, `weight_grad_4x4`) run in
//! `src/winograd4x4.cpp`'s kernels (`kernels_serve`): one pass per transform and a register-blocked
//! product over channels, where libtorch's matrix products ran at a third of oneDNN's direct
//! convolution's rate on an AMD EPYC (Zen 5). `bench --what convs` at 256x192 (paper widths, 2
//! threads): one residual convolution without a graph 5.4 ms with kept kernels against 10.3 ms in
//! libtorch operations and 11.6 ms for libtorch's convolution; the kernels' gradient 9.6 against
//! 16.4 and 13.5 ms. The `_ops` functions are the same algorithm in libtorch operations, for the
//! other CPUs and to compare. Where no graph is recorded the kernels take F(4x4) from 32 input
//! channels (`kernels_suit`; the rule `suits` asks 128): cpu-small's blocks at inference, 6-8 %
//! faster.
//!
//! Elsewhere (few channels, few tiles, odd sizes, CUDA, and on CPUs with AVX-512 everywhere but
//! F(4x4): `forms`) the plain convolution is as fast or faster, or was not measured slower, and
//! `conv3x3` takes it.

use tch::{Device, Kind, Tensor};

/// Fewest input channels for which the transforms cost less than the multiplications they save.
const MIN_CHANNELS: i64 = 128;

/// Fewest input channels for which F(4x4) in `src/winograd4x4.cpp`'s kernels beats oneDNN's plain
/// convolution in a pass without a graph (measured at cpu-small's 32-channel blocks: inference 6-8 %
/// faster, `bench --what infer-forms`).
const KERNELS_MIN_CHANNELS: i64 = 32;

/// G of F(2, 3): the 3 kernel taps to the 4 transformed positions.
const G: [[f32; 3]; 4] = [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]];

/// Whether a Winograd form beats the plain convolution of the padded input `xp` ([N, C, H+2, W+2]): on
/// the CPU, float, output H and W even, at least 128 input channels and at least twice as many 2x2
/// output tiles as input channels (measured at 512x384 and 128x128: below either bound the plain
/// convolution is as fast or faster).
pub fn suits(xp: &Tensor) -> bool {
    suits_size(xp, 2)
}

/// `suits` for an input whose output is `pad` smaller on each axis (2: the padded input; 0: its size).
pub fn suits_size(xp: &Tensor, pad: i64) -> bool {
    suits_channels(xp, pad, MIN_CHANNELS)
}

/// `suits_size` with `min_channels` for the bound on the input's channels.
fn suits_channels(xp: &Tensor, pad: i64, min_channels: i64) -> bool {
    let s = xp.size();
    if xp.device() != Device::Cpu || xp.kind() != Kind::Float || s.len() != 4 {
        return false;
    }
    let (n, c, h, w) = (s[0], s[1], s[2] - pad, s[3] - pad);
    h > 0 && w > 0 && h % 2 == 0 && w % 2 == 0 && c >= min_channels && n * (h / 2) * (w / 2) >= 2 * c
}

/// Where the Winograd forms are used: nowhere, only in passes that record no graph (inference, frozen
/// translations: F(4x4) tiles, which keep nothing for a backward pass), or also where a graph is
/// recorded (the row forms, which keep 1.5x or 2x their padded input for the backward pass where the
/// plain convolution keeps it once) and F(2x2) tiles where F(4x4) does not fit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Forms {
    Off,
    Frozen,
    On,
}

/// The machine's rule: `XSTEREO_WINOGRAD=on`, `frozen` or `off`, or by default `on` on x86 CPUs without
/// AVX-512 and `frozen` with it. Measured: on an AMD EPYC (Zen 1, AVX2) oneDNN's direct 3x3
/// convolutions ran at the machine's GEMM peak and the F(2, 3) forms took the paper preset's
/// iteration to 0.80 of PyTorch's; on an Intel Xeon with AVX-512 and AMX, oneDNN's own kernels beat
/// them (256x192, paper widths: iteration 9.5 s against 10.3 s, inference 0.66 s against 0.85 s, peak
/// memory 3.5 against 3.9 GB without the forms); on an AMD EPYC with AVX-512 (Zen 4) they beat
/// `tiles` without a graph (`rows` was not measured in a whole iteration there), and F(4x4) with kept
/// kernels beats them (inference 0.59-0.73 s against 0.82-0.93 s at 256x192, `bench --what
/// infer-forms`). F(4x4) was not measured on the other two machines.
pub fn forms() -> Forms {
    static F: std::sync::OnceLock<Forms> = std::sync::OnceLock::new();
    match OVERRIDE.load(std::sync::atomic::Ordering::Relaxed) {
        1 => return Forms::Off,
        2 => return Forms::Frozen,
        3 => return Forms::On,
        _ => {}
    }
    *F.get_or_init(|| {
        let (f, warning) = forms_from(std::env::var("XSTEREO_WINOGRAD").ok().as_deref(), cpu_has_avx512());
        if let Some(w) = warning {
            tracing::warn!("{w}");
        }
        f
    })
}

/// `set_forms`' setting: 0 none (the machine's rule), 1-3 Off, Frozen, On.
static OVERRIDE: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(0);

/// Overrides `forms` for the whole process (None: back to the machine's rule). For `bench --what
/// infer-forms`, which alternates the forms pass by pass within one process.
pub fn set_forms(f: Option<Forms>) {
    let v = match f {
        None => 0,
        Some(Forms::Off) => 1,
        Some(Forms::Frozen) => 2,
        Some(Forms::On) => 3,
    };
    OVERRIDE.store(v, std::sync::atomic::Ordering::Relaxed);
}

/// `forms`' rule as a pure function of the variable's value and the CPU: the forms, and a warning
/// where the value is none of `on`, `frozen`, `off` (the machine's default is taken then).
pub fn forms_from(value: Option<&str>, avx512: bool) -> (Forms, Option<String>) {
    let default = if avx512 { Forms::Frozen } else { Forms::On };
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

/// `conv3x3`, the F(4x4) tile form's kernels from `cache` (the residual blocks').
pub fn conv3x3_cached(xp: &Tensor, w: &Tensor, b: Option<&Tensor>, cache: &KernelCache) -> Tensor {
    conv3x3_kept(xp, w, b, forms(), Some(cache))
}

/// `conv3x3` under rule `forms`.
pub fn conv3x3_with(xp: &Tensor, w: &Tensor, b: Option<&Tensor>, forms: Forms) -> Tensor {
    conv3x3_kept(xp, w, b, forms, None)
}

/// `conv3x3` under rule `forms`, wherever a form `suits` the input: where no graph is recorded
/// `tiles_4x4` (its kernels from `cache` where one is given) if the output's sides are multiples of 4,
/// else (`On`) `tiles`; where one is recorded (`On`) `rows_4` if the output's height is a multiple of
/// 4, else `rows`; otherwise, and elsewhere, the plain convolution.
pub fn conv3x3_kept(xp: &Tensor, w: &Tensor, b: Option<&Tensor>, forms: Forms, cache: Option<&KernelCache>) -> Tensor {
    let plain = || xp.conv2d(w, b, [1, 1], [0, 0], [1, 1], 1);
    if forms == Forms::Off {
        return plain();
    }
    let suited = suits(xp);
    let f4 = (suited || kernels_suit(xp)) && fits_4x4(xp);
    if !suited && !f4 {
        return plain();
    }
    let recorded = records_graph(xp, w);
    if !recorded && f4 {
        let u = match cache {
            Some(c) => c.kernels(w),
            None => kernels_4x4(w),
        };
        return tiles_4x4_with(xp, &u, b);
    }
    if !suited {
        return plain();
    }
    match (recorded, forms) {
        // F(2x2) where F(4x4) does not fit, on machines that take the forms everywhere (without
        // AVX-512: there F(2x2) was the faster; with it, F(2x2) is slower than oneDNN's own kernels).
        (false, Forms::On) => tiles(xp, &kernel_rows(w), b),
        (true, Forms::On) if fits_rows_4(xp) => rows_4(xp, &kernel_rows_4(w), b),
        (true, Forms::On) => rows(xp, &kernel_rows(w), b),
        _ => plain(),
    }
}

/// Whether an operation on `x` with the parameter `w` records a graph: `x` needs a gradient, or `w`
/// does and grad mode is on (tch does not say whether it is: the negation of one tap, 9 values, needs
/// a gradient where it is; a view would report the kernels' own flag).
pub fn records_graph(x: &Tensor, w: &Tensor) -> bool {
    x.requires_grad() || w.narrow(0, 0, 1).narrow(1, 0, 1).neg().requires_grad()
}

/// The F(4x4) input transforms V = B^T d B of every 6x6 tile (stride 4) of the padded input `xp`, as
/// [P, 36, Ci] (P = N (H/4) (W/4) tiles), gathered from the channels-last input.
fn input_tiles_4x4(xp: &Tensor) -> Tensor {
    let s = xp.size();
    let (n, ci, hp, wp) = (s[0], s[1], s[2], s[3]);
    let (th, tw) = ((hp - 2) / 4, (wp - 2) / 4);
    let xc = xp.permute([0, 2, 3, 1]).contiguous();
    let tiles = xc.as_strided([n, th, tw, 6, 6, ci], [hp * wp * ci, 4 * wp * ci, 4 * ci, wp * ci, ci, 1], None);
    let bt = matrix(&BT4, xp);
    bt.kron(&bt).matmul(&tiles.reshape([n * th * tw, 36, ci]))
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

/// G g of F(4, 3) for every kernel, down its rows: [6, Co, Ci, 3] (transformed row position first).
pub fn kernel_rows_4(w: &Tensor) -> Tensor {
    let s = w.size();
    matrix(&G4, w).mm(&w.permute([2, 0, 1, 3]).reshape([3, -1])).view([6, s[0], s[1], 3])
}

/// Whether the output's height is a multiple of 4 (`rows_4` fits).
fn fits_rows_4(xp: &Tensor) -> bool {
    (xp.size()[2] - 2) % 4 == 0
}

/// F(4, 3) down the rows of `xp`, then for each of the 6 transformed row positions a 1x3 convolution
/// along the rows by that position's kernels `g_rows` ([6, Co, Ci, 3], from `kernel_rows_4`), the six as
/// one grouped convolution: 18 multiplications per 4x1 outputs instead of 36 (`rows`: 12 per 2x1), and
/// its transformed input, which the backward pass keeps, 1.5x the input (`rows`: 2x; the plain
/// convolution keeps the input once). Output height a multiple of 4 (`conv3x3_kept` checks). B^T and
/// A^T as `BT4` and `AT4`, factored (Lavin & Gray): rows d0..d5 of each 6-row tile (stride 4) to
/// 4 d0 - 5 d2 + d4, (d4 - 4 d2) +- (d3 - 4 d1), (d4 - d2) +- 2 (d3 - d1), 4 d1 - 5 d3 + d5.
pub fn rows_4(xp: &Tensor, g_rows: &Tensor, b: Option<&Tensor>) -> Tensor {
    let s = xp.size();
    let (n, ci, h, wd) = (s[0], s[1], s[2] - 2, s[3] - 2);
    let th = h / 4;
    let co = g_rows.size()[1];
    let d: Vec<Tensor> = (0..6).map(|k| xp.slice(2, k, k + 4 * th - 3, 4)).collect();
    let (p, q) = (&d[4] - &d[2] * 4.0, &d[3] - &d[1] * 4.0);
    let (r, u) = (&d[4] - &d[2], (&d[3] - &d[1]) * 2.0);
    let t = Tensor::stack(
        &[&d[0] * 4.0 - &d[2] * 5.0 + &d[4], &p + &q, &p - &q, &r + &u, &r - &u, &d[1] * 4.0 - &d[3] * 5.0 + &d[5]],
        1,
    )
    .view([n, 6 * ci, th, wd + 2]);
    // Every output of A^T takes m1 with coefficient 1, so the bias rides on position 1's convolution.
    let bias = b.map(|b| {
        let z = b.zeros_like();
        Tensor::cat(&[&z, b, &z, &z, &z, &z], 0)
    });
    let m = t.conv2d(&g_rows.reshape([6 * co, ci, 1, 3]), bias.as_ref(), [1, 1], [0, 0], [1, 1], 6);
    let m = m.view([n, 6, co, th, wd]).unbind(1);
    // A^T: with a = m1 + m2, c = m3 + m4 and their differences e, f: m0 + a + c, e + 2f, a + 4c, e + 8f + m5.
    let (a, c) = (&m[1] + &m[2], &m[3] + &m[4]);
    let (e, f) = (&m[1] - &m[2], &m[3] - &m[4]);
    let y = [&m[0] + &a + &c, &e + &f * 2.0, &a + &c * 4.0, &e + &f * 8.0 + &m[5]];
    Tensor::stack(&y, 3).reshape([n, co, h, wd])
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

/// G of F(4, 3): the 3 kernel taps to the 6 transformed positions (interpolation points 0, 1, -1, 2,
/// -2 and infinity; Lavin & Gray, section 5).
const G4: [[f64; 3]; 6] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// B^T of F(4, 3): the 6 rows of an input tile to its 6 transformed rows.
const BT4: [[f64; 6]; 6] = [
    [4.0, 0.0, -5.0, 0.0, 1.0, 0.0],
    [0.0, -4.0, -4.0, 1.0, 1.0, 0.0],
    [0.0, 4.0, -4.0, -1.0, 1.0, 0.0],
    [0.0, -2.0, -1.0, 2.0, 1.0, 0.0],
    [0.0, 2.0, -1.0, -2.0, 1.0, 0.0],
    [0.0, 4.0, 0.0, -5.0, 0.0, 1.0],
];

/// A^T of F(4, 3): the 6 products of a row to its 4 outputs.
const AT4: [[f64; 6]; 4] = [
    [1.0, 1.0, 1.0, 1.0, 1.0, 0.0],
    [0.0, 1.0, -1.0, 2.0, -2.0, 0.0],
    [0.0, 1.0, 1.0, 4.0, 4.0, 0.0],
    [0.0, 1.0, -1.0, 8.0, -8.0, 1.0],
];

/// A small constant matrix as a tensor on `like`'s device, of its kind (held in f64, so that 1/6 and
/// 1/24 are as exact in double precision as in float).
fn matrix<const C: usize>(m: &[[f64; C]], like: &Tensor) -> Tensor {
    Tensor::from_slice(m.as_flattened()).view([m.len() as i64, C as i64]).to(like.device()).to_kind(like.kind())
}

/// Whether the F(4x4, 3x3) tile form fits a padded input `xp` that `suits` the forms: output H and W
/// multiples of 4.
pub fn fits_4x4(xp: &Tensor) -> bool {
    let s = xp.size();
    (s[2] - 2) % 4 == 0 && (s[3] - 2) % 4 == 0
}

/// U = G g G^T of F(4x4, 3x3) for kernels `w` [Co, Ci, 3, 3], as the grouped convolution's kernels
/// [36 Co, Ci, 1, 1] of `tiles_4x4_with` (position (i, j) of the 6x6 transform at group 6i + j).
pub fn kernels_4x4(w: &Tensor) -> Tensor {
    let s = w.size();
    let (co, ci) = (s[0], s[1]);
    if kernels_serve(w) {
        return crate::autograd::wino4_kernels(w, false).view([36 * co, ci, 1, 1]);
    }
    kernels_4x4_ops(w)
}

/// `kernels_4x4` in libtorch operations (where `kernels_serve` does not hold, and to compare).
pub fn kernels_4x4_ops(w: &Tensor) -> Tensor {
    let s = w.size();
    let (co, ci) = (s[0], s[1]);
    // One product: (G (x) G) [36, 9] with every kernel flattened row by row, [9, Co Ci].
    let g = matrix(&G4, w);
    g.kron(&g).mm(&w.reshape([co * ci, 9]).tr()).view([36 * co, ci, 1, 1])
}

/// F(4x4, 3x3): `tiles_4x4_with` of the kernels' transform.
pub fn tiles_4x4(xp: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    tiles_4x4_with(xp, &kernels_4x4(w), b)
}

/// F(4x4, 3x3) of the padded input `xp` with transformed kernels `u` (`kernels_4x4`), for passes that
/// record no graph: 36 multiplications per 4x4 outputs instead of 144 (a quarter), and its transformed
/// input and products take 2.25x the input's and output's size (F(2x2)'s take 4x). Laid out for
/// oneDNN: the input goes channels-last, each 6x6 tile (stride 4) is gathered as [tile, 36, C],
/// B^T d B of all of them is one product with the 36x36 matrix B^T (x) B^T, the products over
/// channels are one grouped 1x1 convolution (36 groups, channels-last, the batch folded into the
/// rows), and A^T m A is one product with A^T (x) A^T. Output H and W multiples of 4 (`conv3x3_kept` checks).
/// Float error about 1e-5 of the output's scale (F(2x2)'s: 5e-7).
pub fn tiles_4x4_with(xp: &Tensor, u: &Tensor, b: Option<&Tensor>) -> Tensor {
    if kernels_serve(xp) {
        return crate::autograd::wino4_conv(xp, u, b);
    }
    tiles_4x4_ops(xp, u, b)
}

/// Whether `src/winograd4x4.cpp`'s kernels serve F(4x4) for the padded input `xp`: a float CPU tensor
/// on a CPU with AVX-512 (`autograd::wino4_available`).
pub fn kernels_serve(xp: &Tensor) -> bool {
    xp.device() == Device::Cpu && xp.kind() == Kind::Float && crate::autograd::wino4_available()
}

/// Whether F(4x4) in the kernels suits a pass without a graph on the padded input `xp` where `suits`
/// does not: the kernels serve, and `suits`'s rule holds from 32 input channels
/// (`KERNELS_MIN_CHANNELS`) rather than 128 (cpu-small's residual blocks at inference and in the
/// translations made without a graph in training).
pub fn kernels_suit(xp: &Tensor) -> bool {
    kernels_serve(xp) && suits_channels(xp, 2, KERNELS_MIN_CHANNELS)
}

/// `tiles_4x4_with` in libtorch operations (where `kernels_serve` does not hold, and to compare).
pub fn tiles_4x4_ops(xp: &Tensor, u: &Tensor, b: Option<&Tensor>) -> Tensor {
    let s = xp.size();
    let (n, ci, hp, wp) = (s[0], s[1], s[2], s[3]);
    let (h, wd) = (hp - 2, wp - 2);
    let (th, tw) = (h / 4, wd / 4);
    let co = u.size()[0] / 36;
    let p = n * th * tw;
    let v = input_tiles_4x4(xp);
    let m =
        v.view([1, n * th, tw, 36 * ci]).permute([0, 3, 1, 2]).conv2d(u, None::<&Tensor>, [1, 1], [0, 0], [1, 1], 36);
    let at = matrix(&AT4, xp);
    let mut y = at.kron(&at).matmul(&m.permute([0, 2, 3, 1]).reshape([p, 36, co]));
    if let Some(b) = b {
        y += b;
    }
    y.view([n, th, tw, 4, 4, co]).permute([0, 5, 1, 3, 2, 4]).reshape([n, co, h, wd])
}

/// The gradients of the 3x3 convolution of the padded input `xp` (F(4x4)'s shapes: output sides
/// multiples of 4) with respect to its kernels and bias, given the output's gradient `g` [N, Co, H, W],
/// by F(4x4, 3x3) (Lavin & Gray, section 4's weight gradient): the tiles' transforms V = B^T d B
/// ([P, 36, Ci], as `tiles_4x4_with`) and A g A^T of each 4x4 block of `g` ([P, 36, Co]), one product
/// over the tiles for each of the 36 positions ([36, Co, Ci]), and G^T back to the 3x3 taps: 36
/// multiplications per 4x4 outputs and channel pair instead of 144. No graph. Float error about 1e-5
/// of the gradient's scale.
pub fn weight_grad_4x4(g: &Tensor, xp: &Tensor) -> (Tensor, Tensor) {
    let co = g.size()[1];
    if kernels_serve(xp) && g.kind() == Kind::Float && crate::autograd::wino4_grad_fits(co) {
        let dw = crate::autograd::wino4_kernel_grad(g, xp);
        return (dw, g.sum_dim_intlist([0i64, 2, 3].as_slice(), false, g.kind()));
    }
    weight_grad_4x4_ops(g, xp)
}

/// `weight_grad_4x4` in libtorch operations (where `kernels_serve` does not hold, and to compare).
pub fn weight_grad_4x4_ops(g: &Tensor, xp: &Tensor) -> (Tensor, Tensor) {
    let s = xp.size();
    let (n, ci, hp, wp) = (s[0], s[1], s[2], s[3]);
    let (th, tw) = ((hp - 2) / 4, (wp - 2) / 4);
    let co = g.size()[1];
    let p = n * th * tw;
    let v = input_tiles_4x4(xp);
    let at = matrix(&AT4, xp);
    let blocks = g.view([n, co, th, 4, tw, 4]).permute([0, 2, 4, 3, 5, 1]).reshape([p, 16, co]);
    let m = at.kron(&at).tr().matmul(&blocks);
    // [36, Co, P] x [36, P, Ci]: strided views, each matrix with unit stride along one side.
    let du = m.permute([1, 2, 0]).bmm(&v.permute([1, 0, 2]));
    let gm = matrix(&G4, xp);
    let dw = gm.kron(&gm).tr().mm(&du.reshape([36, co * ci])).tr().reshape([co, ci, 3, 3]);
    (dw, g.sum_dim_intlist([0i64, 2, 3].as_slice(), false, g.kind()))
}

/// Whether `weight_grad_4x4` serves the convolution of `xp` on this machine: where the forms are used
/// without a graph (`forms` not `Off`), the input `suits` them and F(4x4) fits.
pub fn weight_grad_4x4_fits(xp: &Tensor) -> bool {
    forms() != Forms::Off && suits(xp) && fits_4x4(xp)
}

/// `weight_grad_4x4_fits` for the padded input of a 3x3 convolution that keeps the size of `x`
/// (padding 1), without padding it.
pub fn serves_same_conv(x: &Tensor) -> bool {
    let s = x.size();
    forms() != Forms::Off && suits_size(x, 0) && s.len() == 4 && s[2] % 4 == 0 && s[3] % 4 == 0
}

/// One convolution's F(4x4) kernels (`kernels_4x4`), kept once the same weights have convolved twice
/// without a graph: inference and evaluation reuse them, while training, whose weights change between
/// its few passes without a graph, computes them each time and keeps nothing (the transform costs
/// about a quarter of the convolution it serves; kept, they take 36/9 = 4x the weights' memory). The
/// weights are known by their storage and libtorch's version counter, which every in-place update
/// (the optimiser's, a checkpoint's load) advances.
#[derive(Debug, Default)]
pub struct KernelCache(std::sync::Mutex<CacheState>);

#[derive(Debug, Default)]
struct CacheState {
    /// The weights last transformed: storage address, version, kind.
    seen: Option<(usize, i64, Kind)>,
    /// Their transform, once they were seen twice.
    u: Option<Tensor>,
}

impl KernelCache {
    /// Whether a transform is kept now.
    pub fn holds(&self) -> bool {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).u.is_some()
    }

    /// `kernels_4x4(w)`, from the cache where `w` is the tensor it was made from.
    pub fn kernels(&self, w: &Tensor) -> Tensor {
        let key = (w.data_ptr() as usize, w.internal_version(), w.kind());
        let mut st = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if st.seen == Some(key) {
            if let Some(u) = &st.u {
                return u.shallow_clone();
            }
            let u = kernels_4x4(w);
            st.u = Some(u.shallow_clone());
            return u;
        }
        *st = CacheState { seen: Some(key), u: None };
        kernels_4x4(w)
    }
}
