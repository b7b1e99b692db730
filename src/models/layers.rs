//! Building blocks shared by the networks: convolutions with the paper's initialisations (run in the
//! kind of their input, for `train.precision`), instance normalisation without affine parameters (as
//! CycleGAN), the CycleGAN residual block, leaky ReLU.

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

/// Leaky ReLU with a chosen slope (tch's `leaky_relu` has the fixed slope 0.01): x times a factor of 1
/// where x > 0 and `slope` elsewhere, the factor built without a graph. Its backward is one product,
/// 4-5x cheaper on the CPU than that of `max(x, slope x)`.
pub fn lrelu(x: &Tensor, slope: f64) -> Tensor {
    let mut factor = x.gt(0.0).to_kind(x.kind());
    let _ = factor.g_mul_scalar_(1.0 - slope);
    let _ = factor.g_add_scalar_(slope);
    x * factor
}

/// A stride-1 convolution with few output channels, N(0, 0.02) weights: the decoders' 7x7 -> 3 image
/// heads and the discriminators' 1-channel score maps. On the CPU it runs as the transposed
/// convolution with the flipped kernel (conv2d(x, w, padding p) = conv_transpose2d(x, flip(w)^T,
/// padding k - 1 - p)): oneDNN's direct kernels pad the output channels to a block of 8, and its
/// transposed ones do not, so forward + backward of the 7x7 -> 3 head at 512x384 take 0.27 s instead
/// of 0.48 s (plain; `bench --what convs`) or 0.39 s (channels-last, which we used before). The same
/// function as `conv.forward` (tested).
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
}

impl Module for NarrowConv {
    fn forward(&self, x: &Tensor) -> Tensor {
        if x.device() != tch::Device::Cpu {
            return self.conv.forward(x);
        }
        let (ws, bs) = self.conv.weights_for(x);
        let q = ws.size()[2] - 1 - self.conv.padding;
        let flipped = ws.flip([2, 3]).transpose(0, 1);
        x.conv_transpose2d(&flipped, bs.as_ref(), [1, 1], [q, q], [0, 0], 1, [1, 1])
    }
}

/// ReLU whose backward pass keeps a one-byte mask of the positive inputs instead of its four-byte
/// output (the same function and gradient). For a tensor that nothing else keeps, such as the input of
/// a Winograd convolution, which keeps its transformed input instead.
pub fn relu_keeping_mask(x: &Tensor) -> Tensor {
    x.masked_fill(&x.le(0.0), 0.0)
}

/// Channels at a width multiplier: round(c * width), at least 1.
pub fn ch(c: i64, width: f64) -> i64 {
    ((c as f64 * width).round() as i64).max(1)
}

/// CycleGAN residual block: ReflectionPad(1), Conv 3x3, IN, ReLU, ReflectionPad(1), Conv 3x3, IN, + x.
#[derive(Debug)]
pub struct ResBlock {
    conv1: Conv,
    conv2: Conv,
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
    /// The convolutions go through `winograd::conv3x3` (Winograd's form where it is the faster one,
    /// libtorch's otherwise; the same function). The padding comes before the ReLU (the same values:
    /// both act element by element): on libtorch's path the ReLU and the second convolution then keep one
    /// tensor for the backward pass instead of two; before a Winograd convolution, which keeps its
    /// transformed input, the ReLU of a recorded graph keeps only a mask.
    fn forward(&self, x: &Tensor) -> Tensor {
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
