//! Building blocks shared by the networks: convolutions with the paper's initialisations, instance
//! normalisation without affine parameters (as CycleGAN), the CycleGAN residual block, leaky ReLU.

use tch::nn::{self, Init, Module};
use tch::Tensor;

/// N(0, 0.02) weights and zero biases: the STN and discriminator initialisation (CycleGAN).
pub fn gauss_conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, padding: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        padding,
        ws_init: Init::Randn { mean: 0.0, stdev: 0.02 },
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, k, cfg)
}

/// ConvTranspose 3x3, stride 2, padding 1, output_padding 1 (exact x2 upsampling), N(0, 0.02).
pub fn gauss_upconv(p: nn::Path, cin: i64, cout: i64) -> nn::ConvTranspose2D {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        output_padding: 1,
        ws_init: Init::Randn { mean: 0.0, stdev: 0.02 },
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    nn::conv_transpose2d(p, cin, cout, 3, cfg)
}

/// Kaiming-normal weights (fan-in, leaky-ReLU gain as for ReLU) and zero biases: the SMN initialisation.
pub fn kaiming_conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        stride,
        padding: (k - 1) / 2,
        ws_init: nn::init::DEFAULT_KAIMING_NORMAL,
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    nn::conv2d(p, cin, cout, k, cfg)
}

/// DispNet's prediction layers pr_k (3x3 -> 2 channels): Kaiming-normal weights scaled by 0.1 and biases
/// of 1, so that every raw prediction starts near 1 (disparity eta * 1 of the width) instead of half of
/// them starting below the clamp at 0, where they get no gradient. (Our choice: the paper gives no
/// bias initialisation; METHOD.md notes the fraction-of-width head keeps raw outputs near 1.)
pub fn prediction_conv(p: nn::Path, cin: i64) -> nn::Conv2D {
    let stdev = (2.0 / (cin * 9) as f64).sqrt();
    let cfg = nn::ConvConfig {
        stride: 1,
        padding: 1,
        ws_init: Init::Randn { mean: 0.0, stdev },
        bs_init: Init::Const(1.0),
        ..Default::default()
    };
    nn::conv2d(p, cin, 2, 3, cfg)
}

/// ConvTranspose 4x4, stride 2, padding 1 (exact x2), Kaiming-normal: DispNet's upconvolutions.
pub fn kaiming_upconv(p: nn::Path, cin: i64, cout: i64) -> nn::ConvTranspose2D {
    let cfg = nn::ConvTransposeConfig {
        stride: 2,
        padding: 1,
        ws_init: nn::init::DEFAULT_KAIMING_NORMAL,
        bs_init: Init::Const(0.0),
        ..Default::default()
    };
    nn::conv_transpose2d(p, cin, cout, 4, cfg)
}

/// Instance normalisation over each channel of each image, no affine parameters, no running stats.
pub fn instance_norm(x: &Tensor) -> Tensor {
    Tensor::instance_norm(x, None::<&Tensor>, None::<&Tensor>, None::<&Tensor>, None::<&Tensor>, true, 0.1, 1e-5, true)
}

/// Leaky ReLU with a chosen slope (tch's `leaky_relu` has the fixed slope 0.01).
pub fn lrelu(x: &Tensor, slope: f64) -> Tensor {
    x.maximum(&(x * slope))
}

/// Channels at a width multiplier: round(c * width), at least 1.
pub fn ch(c: i64, width: f64) -> i64 {
    ((c as f64 * width).round() as i64).max(1)
}

/// CycleGAN residual block: ReflectionPad(1), Conv 3x3, IN, ReLU, ReflectionPad(1), Conv 3x3, IN, + x.
#[derive(Debug)]
pub struct ResBlock {
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
}

impl ResBlock {
    pub fn new(p: nn::Path, c: i64) -> Self {
        ResBlock { conv1: gauss_conv(&p / "conv1", c, c, 3, 1, 0), conv2: gauss_conv(&p / "conv2", c, c, 3, 1, 0) }
    }
}

impl Module for ResBlock {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = instance_norm(&self.conv1.forward(&x.reflection_pad2d([1, 1, 1, 1]))).relu();
        let y = instance_norm(&self.conv2.forward(&y.reflection_pad2d([1, 1, 1, 1])));
        x + y
    }
}
