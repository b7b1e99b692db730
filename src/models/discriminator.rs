//! D_A, D_B: the 70x70 PatchGAN discriminators of CycleGAN (paper "Implementation Details":
//! "The G network and D network followed [Zhu et al. 2017]"). C64 (no norm), C128, C256, C512 (stride 1),
//! then a 1-channel map of per-patch scores; 4x4 kernels, padding 1, LeakyReLU 0.2, N(0, 0.02) init.

use super::layers::{ch, gauss_conv, instance_norm, lrelu, Conv, NarrowConv};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

#[derive(Debug)]
pub struct PatchGan {
    c64: Conv,
    c128: Conv,
    c256: Conv,
    c512: Conv,
    out: NarrowConv,
    /// The kind the layers compute in (`train.precision`); scores come out in fp32.
    pub compute: Kind,
}

impl PatchGan {
    pub fn new(p: nn::Path, width: f64) -> Self {
        let (a, b, c, d) = (ch(64, width), ch(128, width), ch(256, width), ch(512, width));
        PatchGan {
            c64: gauss_conv(&p / "c64", 3, a, 4, 2, 1),
            c128: gauss_conv(&p / "c128", a, b, 4, 2, 1),
            c256: gauss_conv(&p / "c256", b, c, 4, 2, 1),
            c512: gauss_conv(&p / "c512", c, d, 4, 1, 1),
            out: NarrowConv::new(&p / "out", d, 1, 4, 1),
            compute: Kind::Float,
        }
    }
}

impl Module for PatchGan {
    fn forward(&self, x: &Tensor) -> Tensor {
        let y = lrelu(self.c64.forward(&x.to_kind(self.compute)), 0.2);
        let y = lrelu(instance_norm(&self.c128.forward(&y)), 0.2);
        let y = lrelu(instance_norm(&self.c256.forward(&y)), 0.2);
        let y = lrelu(instance_norm(&self.c512.forward(&y)), 0.2);
        self.out.forward(&y).to_kind(Kind::Float)
    }
}
