//! Building blocks shared by the networks: convolutions with the paper's initialisations (run in the
//! kind of their input, for `train.precision`), instance normalisation without affine parameters (as
//! CycleGAN), the CycleGAN residual block (as its layers, or as one autograd node with its backward
//! pass written out, `LeanBlock`, which keeps one activation of its own where autograd keeps four to
//! six), the translators' convolution + instance norm layers and image heads (as their layers, or as
//! one autograd node each, `ConvNorm` and `ReluPadHead`, which keep one activation a layer where
//! autograd keeps two), the narrow heads (`NarrowConv`: the convolution forward and, as one
//! `NarrowHead` node where a graph is recorded, the transposed form's kernels backward), leaky ReLU
//! (in place).

use super::winograd;
use tch::nn::{self, Init, Module};
use tch::Tensor;

/// A convolution or transposed convolution (square kernel, the same stride and padding on both axes)
/// whose fp32 weights live in a VarStore and are used in the kind of the input: a bf16 input
/// (`train.precision = "bf16"`) multiplies bf16 copies of the weights, and the copy is differentiable,
/// so the gradients reach the fp32 weights. That is autocast's rule for convolutions, written out
/// because tch's `autocast` covers only CUDA fp16. With an fp32 input it is `tch`'s `Conv2D` /
/// `ConvTranspose2D` (the same libtorch call). The VarStore names ("weight", "bias") are tch's.
#[derive(Debug)]
pub struct Conv {
    pub ws: Tensor,
    pub bs: Option<Tensor>,
    stride: i64,
    padding: i64,
    output_padding: i64,
    transposed: bool,
}

impl Conv {
    /// The weights and bias in the kind of `x` (the variables themselves where the kinds agree).
    pub fn weights_for(&self, x: &Tensor) -> (Tensor, Option<Tensor>) {
        let k = x.kind();
        if self.ws.kind() == k {
            return (self.ws.shallow_clone(), self.bs.as_ref().map(|b| b.shallow_clone()));
        }
        (self.ws.to_kind(k), self.bs.as_ref().map(|b| b.to_kind(k)))
    }
}

impl Module for Conv {
    fn forward(&self, x: &Tensor) -> Tensor {
        let (w, b) = self.weights_for(x);
        let (s, p) = ([self.stride; 2], [self.padding; 2]);
        if self.transposed {
            x.conv_transpose2d(&w, b.as_ref(), s, p, [self.output_padding; 2], 1, [1, 1])
        } else {
            x.conv2d(&w, b.as_ref(), s, p, [1, 1], 1)
        }
    }
}

fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, cfg: nn::ConvConfig) -> Conv {
    let (stride, padding) = (cfg.stride, cfg.padding);
    let c = nn::conv2d(p, cin, cout, k, cfg);
    Conv { ws: c.ws, bs: c.bs, stride, padding, output_padding: 0, transposed: false }
}

fn upconv(p: nn::Path, cin: i64, cout: i64, k: i64, cfg: nn::ConvTransposeConfig) -> Conv {
    let (stride, padding, output_padding) = (cfg.stride, cfg.padding, cfg.output_padding);
    let c = nn::conv_transpose2d(p, cin, cout, k, cfg);
    Conv { ws: c.ws, bs: c.bs, stride, padding, output_padding, transposed: true }
}

/// N(0, 0.02) weights and zero biases: the STN and discriminator initialisation (CycleGAN).
pub fn gauss_conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, padding: i64) -> Conv {
    let cfg = nn::ConvConfig {
        stride,
        padding,
        ws_init: Init::Randn { mean: 0.0, stdev: 0.02 },
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    conv(p, cin, cout, k, cfg)
}

/// The 3x3 convolution `c` (stride 1, zero padding 1) of `x` upsampled x2 by nearest neighbours,
/// computed on `x` itself (`model.stn_upsample = "resize"`). Each output pixel of a 2x2 block (row
/// phase a, column phase b) sees the upsampled copies of a 2x2 neighbourhood of `x`: on each axis,
/// phase 0 takes the kernel's first tap at the pixel before and the sum of the other two at the pixel
/// itself, phase 1 the sum of the first two at the pixel and the last tap at the pixel after. So the
/// four phases are one 3x3 convolution of `x` (zero padding 1) with the taps summed by phase
/// (`phase_kernels`, 4 Cout outputs), interleaved by `pixel_shuffle(2)`: the same function (tested),
/// without the upsampled input and with four times the output channels, where oneDNN's kernels for
/// few output channels are slow (`bench --what convs`, cpu-small's 16 -> 8 at 128x128: batch 4
/// forward + backward 3.0-3.3 against 5.8-6.7 ms, batch 1 without a graph 0.33-0.43 against
/// 0.39-0.48 ms).
pub fn nearest_up_conv(x: &Tensor, c: &Conv) -> Tensor {
    assert!(
        !c.transposed && c.stride == 1 && c.padding == 1 && c.ws.size()[2..] == [3, 3],
        "a 3x3 convolution, padding 1"
    );
    let (w, b) = c.weights_for(x);
    x.conv2d(&phase_kernels(&w), phase_bias(b.as_ref()).as_ref(), [1, 1], [1, 1], [1, 1], 1).pixel_shuffle(2)
}

/// Each output channel's bias repeated for its four phases (`pixel_shuffle`'s order, 4 o + phase).
fn phase_bias(b: Option<&Tensor>) -> Option<Tensor> {
    b.map(|b| b.unsqueeze(1).expand([b.size()[0], 4], false).reshape([-1]))
}

/// The kernels of `nearest_up_conv`'s four phases, [4 Co, Ci, 3, 3] from `w` [Co, Ci, 3, 3]: output
/// channel 4 o + 2 a + b (`pixel_shuffle`'s order) is M_a w M_b^T, where M_0 and M_1 map the kernel's
/// three taps on the upsampled axis to the pixels before, at and after on `x`'s.
fn phase_kernels(w: &Tensor) -> Tensor {
    let m: [f64; 18] = [1., 0., 0., 0., 1., 1., 0., 0., 0., 0., 0., 0., 1., 1., 0., 0., 0., 1.];
    let m = Tensor::from_slice(&m).reshape([2, 3, 3]).to_kind(w.kind()).to_device(w.device());
    let s = w.size();
    Tensor::einsum("atk,oikl,bsl->oabits", &[&m, w, &m], None::<&[i64]>).reshape([4 * s[0], s[1], 3, 3])
}

/// ConvTranspose 3x3, stride 2, padding 1, output_padding 1 (exact x2 upsampling), N(0, 0.02).
pub fn gauss_upconv(p: nn::Path, cin: i64, cout: i64) -> Conv {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        output_padding: 1,
        ws_init: Init::Randn { mean: 0.0, stdev: 0.02 },
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    upconv(p, cin, cout, 3, cfg)
}

/// Kaiming-normal weights (fan-in, leaky-ReLU gain as for ReLU) and zero biases: the SMN initialisation.
pub fn kaiming_conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> Conv {
    let cfg = nn::ConvConfig {
        stride,
        padding: (k - 1) / 2,
        ws_init: nn::init::DEFAULT_KAIMING_NORMAL,
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    conv(p, cin, cout, k, cfg)
}

/// A 1x1 convolution with zero weights and biases: the output layer of the translator's colour path.
pub fn zero_conv(p: nn::Path, cin: i64, cout: i64) -> Conv {
    let cfg = nn::ConvConfig { ws_init: Init::Const(0.0), bs_init: Init::Const(0.0), ..Default::default() };
    conv(p, cin, cout, 1, cfg)
}

/// DispNet's prediction layers pr_k (3x3 -> 2 channels): Kaiming-normal weights (unscaled) and biases
/// of 1, so that raw predictions start around 1 (disparity eta * 1 of the width) instead of half of
/// them starting below the clamp at 0, where they get no gradient. (Our choice: the paper gives no
/// bias initialisation; METHOD.md notes the fraction-of-width head keeps raw outputs near 1.)
pub fn prediction_conv(p: nn::Path, cin: i64) -> Conv {
    let stdev = (2.0 / (cin * 9) as f64).sqrt();
    let cfg = nn::ConvConfig {
        stride: 1,
        padding: 1,
        ws_init: Init::Randn { mean: 0.0, stdev },
        bs_init: Init::Const(1.0),
        ..Default::default()
    };
    conv(p, cin, 2, 3, cfg)
}

/// ConvTranspose 4x4, stride 2, padding 1 (exact x2), Kaiming-normal: DispNet's upconvolutions.
pub fn kaiming_upconv(p: nn::Path, cin: i64, cout: i64) -> Conv {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        ws_init: nn::init::DEFAULT_KAIMING_NORMAL,
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    upconv(p, cin, cout, 4, cfg)
}

/// Instance normalisation over each channel of each image, no affine parameters, no running stats.
/// Computed as group normalisation with one group per channel (the same function; libtorch's group-norm
/// kernels are 15-40 % faster on the CPU than instance norm's batch-norm path, forward and backward).
pub fn instance_norm(x: &Tensor) -> Tensor {
    let c = x.size()[1];
    x.group_norm(c, None::<&Tensor>, None::<&Tensor>, 1e-5, true)
}

/// Leaky ReLU with a chosen slope, in place on `x`, which the caller gives up (a layer's fresh output
/// that nothing else keeps): libtorch's `leaky_relu_` (`autograd::leaky_relu_`; tch's has the fixed
/// slope 0.01), one pass, whose backward pass keeps the output, the tensor the next layer keeps anyway
/// as its input. (Before: x times a factor of 1 or `slope` built without a graph, five passes and the
/// factor kept; the same values and gradients.)
pub fn lrelu(mut x: Tensor, slope: f64) -> Tensor {
    crate::autograd::leaky_relu_(&mut x, slope);
    x
}

/// A stride-1 convolution with few output channels, N(0, 0.02) weights: the decoders' 7x7 -> 3 image
/// heads and the discriminators' 1-channel score maps. oneDNN's kernels for the convolution's backward
/// pass pad the output channels to a block, and those of the transposed convolution with the flipped
/// kernel (conv2d(x, w, padding p) = conv_transpose2d(x, flip(w)^T, padding k - 1 - p)) do not, so on
/// the CPU, where a graph is recorded, it is one `NarrowHead` node: the convolution forward, the
/// transposed form's kernels backward. Forward + backward of the 7x7 -> 3 head at 512x384 took 0.27 s
/// in the transposed form against 0.48 s plain (2026-12 hosts; `bench --what convs`); on the
/// 2026-12-24 Zen 5 the plain forward pass is 2-2.5x faster than the transposed one at cpu-small's 8
/// channels (128x128) and level at 64, so the node's forward pass and every pass without a graph take
/// it (`head_forward`: the 7x7 heads as `space_to_depth_conv`). Under `XSTEREO_CONVNORM=autograd` the
/// transposed form throughout (the layer before 2026-12-24). The same function as `conv.forward`
/// (tested).
#[derive(Debug)]
pub struct NarrowConv {
    pub conv: Conv,
}

impl NarrowConv {
    /// `k` x `k` kernels, stride 1, `padding` zeros on each side (at most k - 1).
    pub fn new(p: nn::Path, cin: i64, cout: i64, k: i64, padding: i64) -> Self {
        assert!(padding < k, "NarrowConv: padding below the kernel size");
        NarrowConv { conv: gauss_conv(p, cin, cout, k, 1, padding) }
    }

    /// The transposed form: conv_transpose2d(x, flip(w)^T, padding k - 1 - p).
    pub fn transposed(&self, x: &Tensor) -> Tensor {
        let (ws, bs) = self.conv.weights_for(x);
        let q = ws.size()[2] - 1 - self.conv.padding;
        let flipped = ws.flip([2, 3]).transpose(0, 1);
        x.conv_transpose2d(&flipped, bs.as_ref(), [1, 1], [q, q], [0, 0], 1, [1, 1])
    }
}

impl Module for NarrowConv {
    fn forward(&self, x: &Tensor) -> Tensor {
        let c = &self.conv;
        if x.device() != tch::Device::Cpu {
            return c.forward(x);
        }
        if !lean_layers() {
            return self.transposed(x);
        }
        if !winograd::records_graph(x, &c.ws) {
            return match c.weights_for(x) {
                (w, Some(b)) => head_forward(x, &w, &b, c.padding),
                _ => c.forward(x),
            };
        }
        if !node_fits(x, c) {
            return self.transposed(x);
        }
        let inputs = [x, &c.ws, c.bs.as_ref().expect("bias")];
        match c.padding {
            0 => crate::autograd::apply::<NarrowHead<0>>(&inputs).remove(0),
            1 => crate::autograd::apply::<NarrowHead<1>>(&inputs).remove(0),
            _ => self.transposed(x),
        }
    }
}

/// A narrow head's forward pass, the stride-1 convolution of `x` with `w`, `b` (zero padding
/// `padding`): `space_to_depth_conv` for a 7x7 kernel without padding on an fp32 input of even sides
/// (the decoders' image heads), libtorch's convolution otherwise. `NarrowConv` without a graph and the
/// head nodes' forward passes all take it, so a translation rounds the same with a graph and without.
fn head_forward(x: &Tensor, w: &Tensor, b: &Tensor, padding: i64) -> Tensor {
    let s = x.size();
    let s2d = x.kind() == tch::Kind::Float && padding == 0 && w.size()[2..] == [7, 7] && s.len() == 4;
    if s2d && s[2] % 2 == 0 && s[3] % 2 == 0 {
        space_to_depth_conv(x, w, Some(b))
    } else {
        x.conv2d(w, Some(b), [1, 1], [padding, padding], [1, 1], 1)
    }
}

/// The 7x7 convolution of `x` with `w`, `b` (stride 1, no padding) as a 4x4 convolution of
/// `pixel_unshuffle(x, 2)` (each 2x2 block's pixels as 4 Ci channels, half the sides) with the
/// kernel's taps arranged by output phase (`space_to_depth_kernels`, 4 Co outputs), interleaved by
/// `pixel_shuffle(2)`: the same function (tested), with four times the channels on both sides, where
/// oneDNN's kernels for 1-3 output channels are slow. It multiplies 64/49 as many taps (the kernel
/// zero-padded to 8x8). `bench --what convs` without a graph (the Zen 5, 2 threads): 8 -> 3 at
/// 128x128 batch 1, 0.49-0.60 against 0.63-0.69 ms, batch 4 1.51-1.60 against 2.38-2.55; 64 -> 3 at
/// 256x192 10.8 against 15.2 ms, at 512x384 41-49 against 60-68.
pub fn space_to_depth_conv(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Tensor {
    let k = space_to_depth_kernels(w);
    x.pixel_unshuffle(2).conv2d(&k, phase_bias(b).as_ref(), [1, 1], [0, 0], [1, 1], 1).pixel_shuffle(2)
}

/// `space_to_depth_conv`'s kernels, [4 Co, 4 Ci, 4, 4] from `w` [Co, Ci, 7, 7]: output channel
/// 4 o + 2 a + b (`pixel_shuffle`'s order; a, b the output pixel's row and column phase), input channel
/// 4 c + 2 p + q (`pixel_unshuffle`'s), tap (ty, tx) is w's tap (2 ty + p - a, 2 tx + q - b), zero
/// where that falls outside 0..7.
fn space_to_depth_kernels(w: &Tensor) -> Tensor {
    let mut sel = [0f64; 2 * 2 * 4 * 7];
    for a in 0..2 {
        for p in 0..2 {
            for t in 0..4 {
                let d = 2 * t + p - a;
                if (0..7).contains(&d) {
                    sel[((a * 2 + p) * 4 + t) as usize * 7 + d as usize] = 1.0;
                }
            }
        }
    }
    let sel = Tensor::from_slice(&sel).reshape([2, 2, 4, 7]).to_kind(w.kind()).to_device(w.device());
    let s = w.size();
    Tensor::einsum("apyd,bqxe,ocde->oabcpqyx", &[&sel, &sel, w], None::<&[i64]>).reshape([4 * s[0], 4 * s[1], 4, 4])
}

/// A `NarrowConv` where it records a graph, as one autograd node, inputs x, the kernels and the bias:
/// the convolution (zero padding `P`) forward (`head_forward`); backward, libtorch's convolution
/// backward pass of the transposed form (`autograd::conv_backward`, the flipped kernels, padding
/// k - 1 - P), whose gradients are those of the convolution. It keeps what autograd would (x and the
/// weights).
pub struct NarrowHead<const P: i64>;

impl<const P: i64> NarrowHead<P> {
    /// The convolution's gradients given the output's, `g`: the input's where `need_input`, the
    /// kernels' and the bias's, through libtorch's backward pass of the transposed form (the flipped
    /// kernels, padding k - 1 - P).
    fn gradients(g: &Tensor, x: &Tensor, w: &Tensor, need_input: bool) -> (Option<Tensor>, Tensor, Tensor) {
        let q = w.size()[2] - 1 - P;
        let geometry = crate::autograd::ConvGeometry { stride: 1, padding: q, output_padding: 0, transposed: true };
        let flipped = w.flip([2, 3]).transpose(0, 1);
        let (dx, dflipped, db) = crate::autograd::conv_backward(g, x, &flipped, geometry, need_input);
        (dx, dflipped.transpose(0, 1).flip([2, 3]), db)
    }
}

impl<const P: i64> crate::autograd::Node for NarrowHead<P> {
    const OUTPUTS: usize = 1;

    fn forward(inputs: &[Tensor]) -> (Vec<Tensor>, Vec<Tensor>) {
        let [x, w, b] = inputs else { panic!("NarrowHead takes 3 inputs") };
        (vec![head_forward(x, w, b, P)], vec![])
    }

    fn backward(kept: &[Tensor], grads: &[Tensor]) -> Vec<Option<Tensor>> {
        let [x, w, _b, _y] = kept else { panic!("NarrowHead keeps 4 tensors") };
        let (dx, dw, db) = Self::gradients(&grads[0], x, w, x.requires_grad());
        vec![dx, Some(dw), Some(db)]
    }
}

impl NarrowConv {
    /// The decoders' image head on their last normalised features x: this convolution of
    /// relu(reflection_pad(x, `pad`)), as one `ReluPadHead` node where `relu_padded_node` takes it,
    /// else the layers.
    pub fn relu_padded(&self, x: &Tensor, pad: i64) -> Tensor {
        self.relu_padded_node(x, pad).unwrap_or_else(|| self.forward(&x.reflection_pad2d([pad; 4]).relu()))
    }

    /// `relu_padded` as one `ReluPadHead` node where it records a graph (`takes_node`), the
    /// convolution is unpadded and `pad` is 3 (the decoders' heads); None elsewhere.
    pub fn relu_padded_node(&self, x: &Tensor, pad: i64) -> Option<Tensor> {
        if pad != 3 || self.conv.padding != 0 || !takes_node(x, &self.conv) {
            return None;
        }
        let inputs = [x, &self.conv.ws, self.conv.bs.as_ref().expect("bias")];
        Some(crate::autograd::apply::<ReluPadHead<3>>(&inputs).remove(0))
    }
}

/// The decoders' image head as one autograd node, inputs x, the kernels and the bias: a `NarrowConv`
/// (unpadded; forward the convolution as `head_forward`, backward the transposed form's kernels, as
/// `NarrowHead`) of relu(reflection_pad(x, `PAD`)). Autograd keeps the padded ReLU output, the
/// convolution's input; the node keeps only x, which the node before keeps as its output, and
/// recomputes the padding and the ReLU in its backward pass. The same function and gradients as the
/// layers (tested).
pub struct ReluPadHead<const PAD: i64>;

impl<const PAD: i64> ReluPadHead<PAD> {
    /// The convolution's input, relu(reflection_pad(x, `PAD`)).
    fn padded(x: &Tensor) -> Tensor {
        let mut xp = x.reflection_pad2d([PAD; 4]);
        let _ = xp.relu_();
        xp
    }
}

impl<const PAD: i64> crate::autograd::Node for ReluPadHead<PAD> {
    const OUTPUTS: usize = 1;

    fn forward(inputs: &[Tensor]) -> (Vec<Tensor>, Vec<Tensor>) {
        let [x, w, b] = inputs else { panic!("ReluPadHead takes 3 inputs") };
        (vec![head_forward(&Self::padded(x), w, b, 0)], vec![])
    }

    fn backward(kept: &[Tensor], grads: &[Tensor]) -> Vec<Option<Tensor>> {
        let [x, w, _b, _y] = kept else { panic!("ReluPadHead keeps 4 tensors") };
        let xp = Self::padded(x);
        let (dxp, dw, db) = NarrowHead::<0>::gradients(&grads[0], &xp, w, true);
        let dxp = xp.threshold_backward(&dxp.expect("input gradient"), 0.0);
        drop(xp);
        let dx = x.reflection_pad2d_backward(&dxp, [PAD; 4]);
        vec![Some(dx), Some(dw), Some(db)]
    }
}

/// ReLU whose backward pass keeps a one-byte mask of the positive inputs instead of its four-byte
/// output (the same function and gradient). For a tensor that nothing else keeps, such as the input of
/// a Winograd convolution, which keeps its transformed input instead.
pub fn relu_keeping_mask(x: &Tensor) -> Tensor {
    x.masked_fill(&x.le(0.0), 0.0)
}

/// Whether the residual blocks take `LeanBlock` where they record a graph: `XSTEREO_RESBLOCK=lean`
/// (or unset) or `autograd` (the layers' own graph; for comparison), read once.
pub fn lean_blocks() -> bool {
    static LEAN: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *LEAN.get_or_init(|| lean_setting("XSTEREO_RESBLOCK"))
}

/// A `lean` / `autograd` switch from the environment variable `var` (unset: lean; any other value is
/// named in a warning and taken as lean).
fn lean_setting(var: &str) -> bool {
    match std::env::var(var).as_deref() {
        Err(_) | Ok("lean") => true,
        Ok("autograd") => false,
        Ok(other) => {
            tracing::warn!("{var}={other:?} is neither lean nor autograd: using lean");
            true
        }
    }
}

/// Whether `LeanBlock`'s convolutions take F(4x4) for the block's input `x` [N, C, H, W]: where the
/// machine takes the forms everywhere (`Forms::On`), and under `Frozen` (AVX-512) wherever
/// `src/winograd4x4.cpp`'s kernels serve the block (`winograd::kernels_serve`, and at least 128
/// channels: `winograd::suits_size`), and where the block has at least twice as many 4x4 tiles as
/// channels, N (H/4) (W/4) >= 2 C (the rule before the kernels, which cpu-small's narrow blocks
/// keep). Measured on a Zen 5 (AVX-512), the block forward + backward (`bench --what convs`): with
/// the kernels 60 against libtorch's 84 ms at 256x192 (192 tiles for 256 channels), 175 against 327
/// ms at 512x384. F(4x4) in libtorch
/// operations, before the kernels: at 256x192 libtorch's convolutions gave the iteration 0.96 of its
/// time and 0.93 of its peak; at 512x384 (768 tiles) F(4x4) kept the time it had (libtorch's there
/// 1.12x on the pairs' median, for a peak 0.84x).
pub fn node_takes_4x4(x: &Tensor) -> bool {
    let s = x.size();
    match winograd::forms() {
        winograd::Forms::On => true,
        winograd::Forms::Frozen => {
            (winograd::kernels_serve(x) && winograd::suits_size(x, 0))
                || s.len() == 4 && s[0] * (s[2] / 4) * (s[3] / 4) >= 2 * s[1]
        }
        winograd::Forms::Off => false,
    }
}

/// The residual block (`ResBlock`) as one autograd node, inputs x, conv1's weight and bias, conv2's
/// weight and bias: out = x + IN(conv2(relu(pad(IN(conv1(pad(x))))))). Autograd would keep both padded
/// convolution inputs (or a Winograd form's transformed inputs, 1.5-2x each), both normalisations'
/// inputs and a ReLU mask, four to six of the block's activations; the node keeps one, the first
/// normalisation's output h1, with the two normalisations' inverse deviations (one number per channel)
/// beside x and the output, which the blocks before and after keep anyway. Its backward pass
/// recomputes the rest: the second normalisation's output as out - x, the ReLU and the paddings.
/// With `F4` (`node_takes_4x4`) the convolutions, forward and for the input's gradient, take
/// `winograd::conv3x3_kept` without a graph (F(4x4)), the weights' gradients F(4x4) too where it
/// serves (`conv_grads`); without, libtorch's convolution, forward and backward
/// (`autograd::conv_backward`, the input's and the weights' gradients in one call), for blocks too
/// small for F(4x4) to beat oneDNN's own kernels on an AVX-512 CPU, where its transforms' buffers
/// also raise the peak. The same function and gradients as the layers either way (tested).
pub struct LeanBlock<const F4: bool>;

const PAD: [i64; 4] = [1, 1, 1, 1];

/// Instance normalisation's output and inverse deviation per image and channel ([N, C]).
fn norm_with_rstd(x: &Tensor) -> (Tensor, Tensor) {
    let s = x.size();
    let (y, _, rstd) = x.native_group_norm(None::<&Tensor>, None::<&Tensor>, s[0], s[1], s[2] * s[3], s[1], 1e-5);
    (y, rstd)
}

/// The input gradient of instance normalisation from its output `y` and inverse deviation `rstd`:
/// rstd (g - mean(g) - y mean(g y)), the means over each image's channel (libtorch's fused kernel).
fn norm_backward(g: &Tensor, y: &Tensor, rstd: &Tensor) -> Tensor {
    crate::autograd::instance_norm_backward(g, y, rstd)
}

/// The 3x3 convolution of the padded input without a graph: F(4x4) under the machine's forms where
/// `f4`, libtorch's otherwise.
fn conv_no_graph(xp: &Tensor, w: &Tensor, b: Option<&Tensor>, f4: bool) -> Tensor {
    if f4 && winograd::kernels_serve(xp) && winograd::suits(xp) && winograd::fits_4x4(xp) {
        return crate::autograd::wino4_conv_kernels(xp, w, false, b);
    }
    if f4 {
        winograd::conv3x3_kept(xp, w, b, winograd::forms(), None)
    } else {
        xp.conv2d(w, b, [1, 1], [0, 0], [1, 1], 1)
    }
}

/// The gradient of `conv_no_graph(xp, w, ..)` with respect to `xp`, given the output's gradient `g`:
/// the full correlation of `g` with the kernels turned by 180 degrees and transposed. `g` is padded by
/// 2 on each side, and on the bottom and right by up to 3 more so that F(4x4) fits (cut off after).
fn conv_input_grad_4x4(g: &Tensor, w: &Tensor) -> Tensor {
    let s = g.size();
    let (h, wd) = (s[2] + 2, s[3] + 2);
    let (eh, ew) = ((4 - h % 4) % 4, (4 - wd % 4) % 4);
    let gp = g.constant_pad_nd([2, 2 + ew, 2, 2 + eh]);
    if winograd::kernels_serve(&gp) && winograd::suits(&gp) {
        // The turned, transposed kernels transformed in one pass (`autograd::wino4_conv_kernels`).
        return crate::autograd::wino4_conv_kernels(&gp, w, true, None).narrow(2, 0, h).narrow(3, 0, wd);
    }
    let wt = w.flip([2, 3]).transpose(0, 1);
    conv_no_graph(&gp, &wt, None, true).narrow(2, 0, h).narrow(3, 0, wd)
}

/// The gradients of `conv_no_graph(xp, w, .., f4)` given the output's gradient `g`: the padded
/// input's, the kernels' and the bias's. Where `f4`, the input's as F(4x4)'s correlation
/// (`conv_input_grad_4x4`) and the kernels' F(4x4) too where it serves (`winograd::weight_grad_4x4`);
/// libtorch's convolution backward for the rest.
fn conv_grads(g: &Tensor, xp: &Tensor, w: &Tensor, f4: bool) -> (Tensor, Tensor, Tensor) {
    let conv = crate::autograd::ConvGeometry::conv(1, 0);
    if !f4 {
        let (gi, gw, gb) = crate::autograd::conv_backward(g, xp, w, conv, true);
        return (gi.expect("the input's gradient was asked for"), gw, gb);
    }
    let (gw, gb) = if winograd::weight_grad_4x4_fits(xp) {
        winograd::weight_grad_4x4(g, xp)
    } else {
        let (_, gw, gb) = crate::autograd::conv_backward(g, xp, w, conv, false);
        (gw, gb)
    };
    (conv_input_grad_4x4(g, w), gw, gb)
}

impl<const F4: bool> crate::autograd::Node for LeanBlock<F4> {
    const OUTPUTS: usize = 1;

    fn forward(inputs: &[Tensor]) -> (Vec<Tensor>, Vec<Tensor>) {
        let [x, w1, b1, w2, b2] = inputs else { panic!("LeanBlock takes 5 inputs") };
        let (h1, rstd1) = norm_with_rstd(&conv_no_graph(&x.reflection_pad2d(PAD), w1, Some(b1), F4));
        let z = h1.reflection_pad2d(PAD).relu();
        let (h2, rstd2) = norm_with_rstd(&conv_no_graph(&z, w2, Some(b2), F4));
        (vec![x + h2], vec![h1, rstd1, rstd2])
    }

    fn backward(kept: &[Tensor], grads: &[Tensor]) -> Vec<Option<Tensor>> {
        let [x, w1, _b1, w2, _b2, out, h1, rstd1, rstd2] = kept else { panic!("LeanBlock keeps 9 tensors") };
        let g = &grads[0];
        let dc2 = norm_backward(g, &(out - x), rstd2);
        let z = h1.reflection_pad2d(PAD).relu();
        let (dzp, dw2, db2) = conv_grads(&dc2, &z, w2, F4);
        let dz = z.threshold_backward(&dzp, 0.0);
        drop((z, dzp));
        let dc1 = norm_backward(&h1.reflection_pad2d_backward(&dz, PAD), h1, rstd1);
        drop(dz);
        let xp = x.reflection_pad2d(PAD);
        let (dxp, dw1, db1) = conv_grads(&dc1, &xp, w1, F4);
        drop(xp);
        let dx = g + x.reflection_pad2d_backward(&dxp, PAD);
        vec![Some(dx), Some(dw1), Some(db1), Some(dw2), Some(db2)]
    }
}

/// Whether the translators' convolution + normalisation layers take `ConvNorm`, their image heads
/// `ReluPadHead` and the narrow heads `NarrowHead` where they record a graph: `XSTEREO_CONVNORM=lean` (or unset) or `autograd` (the
/// layers' own graph; for comparison), read once.
pub fn lean_layers() -> bool {
    static LEAN: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *LEAN.get_or_init(|| lean_setting("XSTEREO_CONVNORM"))
}

/// The fewest channels (the larger of a convolution's inputs and outputs) at which the translators'
/// layers take their nodes: the paper's widths (64 to 256). At cpu-small's 8 to 32 channels the nodes
/// made the iteration about 5 % slower (128x128 batch 4, four alternating pairs) for the same peak.
const NODE_CHANNELS: i64 = 64;

/// Whether a layer of the convolution `c` on `x` can take an autograd node at any width: it records a
/// graph, on the CPU (the nodes' passes are device-agnostic, but only tested there), in fp32 or fp64
/// with weights of that kind and a bias, and `lean_layers()` (`NarrowHead` takes it so).
fn node_fits(x: &Tensor, c: &Conv) -> bool {
    lean_layers()
        && x.device() == tch::Device::Cpu
        && matches!(x.kind(), tch::Kind::Float | tch::Kind::Double)
        && c.ws.kind() == x.kind()
        && c.bs.is_some()
        && winograd::records_graph(x, &c.ws)
}

/// Whether a translator layer of the convolution `c` on `x` takes its node (`ConvNorm`,
/// `ReluPadHead`): `node_fits`, with `NODE_CHANNELS` or more.
fn takes_node(x: &Tensor, c: &Conv) -> bool {
    let s = c.ws.size();
    s[0].max(s[1]) >= NODE_CHANNELS && node_fits(x, c)
}

/// A convolution and instance normalisation as one autograd node, inputs x, the kernels and the bias:
/// IN(conv(relu(x))) where `RELU`, IN(conv(x)) otherwise. `TRANSPOSED`: a transposed convolution with
/// output padding `STRIDE - 1` (the decoders' exact x2), else a convolution; stride `STRIDE`, zero
/// padding `PADDING`. Autograd keeps two activations a layer, the convolution's input (the ReLU's
/// output) and the normalisation's input (the convolution's output); the node keeps its input x, which
/// the node before keeps anyway as its output, and its own output with the inverse deviations, so a
/// chain of them keeps one activation a layer. Its backward pass recomputes the ReLU. The same function
/// and gradients as the layers (tested).
pub struct ConvNorm<const RELU: bool, const TRANSPOSED: bool, const STRIDE: i64, const PADDING: i64>;

impl<const RELU: bool, const TRANSPOSED: bool, const STRIDE: i64, const PADDING: i64>
    ConvNorm<RELU, TRANSPOSED, STRIDE, PADDING>
{
    const GEOMETRY: crate::autograd::ConvGeometry = crate::autograd::ConvGeometry {
        stride: STRIDE,
        padding: PADDING,
        output_padding: if TRANSPOSED { STRIDE - 1 } else { 0 },
        transposed: TRANSPOSED,
    };

    fn conv_input(x: &Tensor) -> Tensor {
        if RELU {
            x.relu()
        } else {
            x.shallow_clone()
        }
    }
}

impl<const RELU: bool, const TRANSPOSED: bool, const STRIDE: i64, const PADDING: i64> crate::autograd::Node
    for ConvNorm<RELU, TRANSPOSED, STRIDE, PADDING>
{
    const OUTPUTS: usize = 1;

    fn forward(inputs: &[Tensor]) -> (Vec<Tensor>, Vec<Tensor>) {
        let [x, w, b] = inputs else { panic!("ConvNorm takes 3 inputs") };
        let xr = Self::conv_input(x);
        let (s, p) = ([STRIDE; 2], [PADDING; 2]);
        let c = if TRANSPOSED {
            xr.conv_transpose2d(w, Some(b), s, p, [STRIDE - 1; 2], 1, [1, 1])
        } else {
            xr.conv2d(w, Some(b), s, p, [1, 1], 1)
        };
        drop(xr);
        let (y, rstd) = norm_with_rstd(&c);
        (vec![y], vec![rstd])
    }

    fn backward(kept: &[Tensor], grads: &[Tensor]) -> Vec<Option<Tensor>> {
        let [x, w, _b, y, rstd] = kept else { panic!("ConvNorm keeps 5 tensors") };
        let dc = norm_backward(&grads[0], y, rstd);
        let xr = Self::conv_input(x);
        let (dxr, dw, db) = crate::autograd::conv_backward(&dc, &xr, w, Self::GEOMETRY, x.requires_grad());
        drop(xr);
        let dx = dxr.map(|d| if RELU { x.threshold_backward(&d, 0.0) } else { d });
        vec![dx, Some(dw), Some(db)]
    }
}

/// The translators' layers IN(conv(relu(x))) (`relu`) or IN(conv(x)): one `ConvNorm` node where
/// `conv_norm_node` takes it, else the layers.
pub fn conv_norm(c: &Conv, x: &Tensor, relu: bool) -> Tensor {
    conv_norm_node(c, x, relu)
        .unwrap_or_else(|| instance_norm(&c.forward(&if relu { x.relu() } else { x.shallow_clone() })))
}

/// `conv_norm` as one `ConvNorm` node where it records a graph (`takes_node`) and the convolution has
/// one of the translators' geometries (7x7 stride 1 unpadded, 3x3 stride 2 padded 1, the x2
/// transposed 3x3); None elsewhere.
pub fn conv_norm_node(c: &Conv, x: &Tensor, relu: bool) -> Option<Tensor> {
    use crate::autograd::apply;
    if !takes_node(x, c) {
        return None;
    }
    let inputs = [x, &c.ws, c.bs.as_ref().expect("bias")];
    let mut out = match (relu, c.transposed, c.stride, c.padding, c.output_padding) {
        (false, false, 1, 0, 0) => apply::<ConvNorm<false, false, 1, 0>>(&inputs),
        (true, false, 2, 1, 0) => apply::<ConvNorm<true, false, 2, 1>>(&inputs),
        (false, true, 2, 1, 1) => apply::<ConvNorm<false, true, 2, 1>>(&inputs),
        (true, true, 2, 1, 1) => apply::<ConvNorm<true, true, 2, 1>>(&inputs),
        _ => return None,
    };
    Some(out.remove(0))
}

/// Channels at a width multiplier: round(c * width), at least 1.
pub fn ch(c: i64, width: f64) -> i64 {
    ((c as f64 * width).round() as i64).max(1)
}

/// CycleGAN residual block: ReflectionPad(1), Conv 3x3, IN, ReLU, ReflectionPad(1), Conv 3x3, IN, + x.
#[derive(Debug)]
pub struct ResBlock {
    pub conv1: Conv,
    pub conv2: Conv,
    /// Each convolution's F(4x4) kernels, kept for inference (`winograd::KernelCache`).
    kept: [winograd::KernelCache; 2],
}

impl ResBlock {
    pub fn new(p: nn::Path, c: i64) -> Self {
        ResBlock {
            conv1: gauss_conv(&p / "conv1", c, c, 3, 1, 0),
            conv2: gauss_conv(&p / "conv2", c, c, 3, 1, 0),
            kept: Default::default(),
        }
    }
}

impl Module for ResBlock {
    /// Where a graph is recorded at the sizes where F(4x4) would serve the block's convolutions (the
    /// CPU, fp32, 128 channels or more, sides multiples of 4, the forms not `off`: the paper's widths;
    /// and `XSTEREO_RESBLOCK` is not `autograd`), one autograd node (`LeanBlock`, its convolutions
    /// F(4x4) or libtorch's as `lean` chooses) that keeps one activation of its own for the backward
    /// pass where the layers keep four to six. At cpu-small's 32 channels,
    /// where the plain convolution serves, its written-out backward pass was 12 % slower than
    /// autograd's (step g) for a peak 7 % lower that the preset does not need. Otherwise the layers
    /// themselves: the convolutions go through `winograd::conv3x3` (Winograd's form where it is the
    /// faster one, libtorch's otherwise; the same function). The padding comes before the ReLU (the same values: both act element by element):
    /// on libtorch's path the ReLU and the second convolution then keep one tensor for the backward
    /// pass instead of two; before a Winograd convolution, which keeps its transformed input, the ReLU
    /// of a recorded graph keeps only a mask.
    fn forward(&self, x: &Tensor) -> Tensor {
        if lean_blocks() && winograd::records_graph(x, &self.conv1.ws) && winograd::serves_same_conv(x) {
            return self.lean(x);
        }
        self.layers(x)
    }
}

impl ResBlock {
    /// The block as one `LeanBlock` node (fp32 or fp64 weights and input of one kind), its
    /// convolutions as `node_takes_4x4` chooses.
    pub fn lean(&self, x: &Tensor) -> Tensor {
        self.lean_with(x, node_takes_4x4(x))
    }

    /// `lean` with the node's convolutions F(4x4) (`f4`) or libtorch's, whatever the machine's forms.
    pub fn lean_with(&self, x: &Tensor, f4: bool) -> Tensor {
        let (b1, b2) = (self.conv1.bs.as_ref().expect("bias"), self.conv2.bs.as_ref().expect("bias"));
        let inputs = [x, &self.conv1.ws, b1, &self.conv2.ws, b2];
        if f4 {
            crate::autograd::apply::<LeanBlock<true>>(&inputs).remove(0)
        } else {
            crate::autograd::apply::<LeanBlock<false>>(&inputs).remove(0)
        }
    }

    /// The block as its layers, for autograd to differentiate.
    pub fn layers(&self, x: &Tensor) -> Tensor {
        let pad = |t: &Tensor| t.reflection_pad2d([1, 1, 1, 1]);
        let conv = |c: &Conv, xp: &Tensor, kept: &winograd::KernelCache| {
            let (w, b) = c.weights_for(xp);
            winograd::conv3x3_cached(xp, &w, b.as_ref(), kept)
        };
        let y = pad(&instance_norm(&conv(&self.conv1, &pad(x), &self.kept[0])));
        let y = if y.requires_grad() && winograd::used(&y) { relu_keeping_mask(&y) } else { y.relu() };
        let y = instance_norm(&conv(&self.conv2, &y, &self.kept[1]));
        x + y
    }
}
