//! The spectral translation network (STN), paper section "Spectral Translation Network".
//!
//! F-cycleGAN: a shared encoder `F: image -> X` for both spectra and two decoders `G_A: X -> A`,
//! `G_B: X -> B`, built from the CycleGAN ResNet generator (Zhu et al. 2017) cut in two:
//! F = c7s1-64, d128, d256, 4 residual blocks; G = 4 residual blocks, u128, u64, c7s1-3, tanh.
//! The plain CycleGAN of the "STN + SMN" ablation has two full generators G_AB, G_BA (9 residual
//! blocks, no shared encoder) behind the same interface.
//!
//! `model.stn_colour_path` (ours, off in the paper preset) adds to each cross-spectral translation a
//! per-pixel path: a 1x1-convolution MLP of the input image (3 -> 16 -> 16 -> out), summed with the
//! decoder's logits before the tanh. It can represent any smooth colour map from the first iterations,
//! which the instance-normalised ResNet path (it normalises away each image's absolute levels) learns
//! slowly; reconstructions (same spectrum) do not use it.

use super::layers::{
    ch, conv_norm, gauss_conv, gauss_upconv, instance_norm, kaiming_conv, nearest_up_conv, zero_conv, Conv, NarrowConv,
    ResBlock,
};
use crate::config::{ModelConfig, Translator, Upsample};
use tch::nn::{self, Module};
use tch::Tensor;

/// c7s1-64, d128, d256, then residual blocks: the encoder half of a CycleGAN generator.
#[derive(Debug)]
pub struct Encoder {
    c1: Conv,
    d1: Conv,
    d2: Conv,
    res: Vec<ResBlock>,
}

impl Encoder {
    pub fn new(p: nn::Path, width: f64, blocks: usize) -> Self {
        let (c64, c128, c256) = (ch(64, width), ch(128, width), ch(256, width));
        Encoder {
            c1: gauss_conv(&p / "c7s1", 3, c64, 7, 1, 0),
            d1: gauss_conv(&p / "d128", c64, c128, 3, 2, 1),
            d2: gauss_conv(&p / "d256", c128, c256, 3, 2, 1),
            res: (0..blocks).map(|i| ResBlock::new(&p / format!("res{i}"), c256)).collect(),
        }
    }
}

impl Module for Encoder {
    fn forward(&self, x: &Tensor) -> Tensor {
        // Each ReLU taken by the layer after it (the same function), so that each layer's node keeps
        // one activation for the backward pass (`conv_norm`).
        let mut y = conv_norm(&self.c1, &x.reflection_pad2d([3, 3, 3, 3]), false);
        y = conv_norm(&self.d1, &y, true);
        y = conv_norm(&self.d2, &y, true).relu();
        for r in &self.res {
            y = r.forward(&y);
        }
        y
    }
}

/// A decoder's x2 upsampling layer (`model.stn_upsample`).
#[derive(Debug)]
enum Up {
    Transpose(Conv),
    /// Nearest x2, then conv 3x3 (padding 1).
    Resize(Conv),
}

impl Up {
    fn new(p: nn::Path, cin: i64, cout: i64, how: Upsample) -> Up {
        match how {
            Upsample::Transpose => Up::Transpose(gauss_upconv(p, cin, cout)),
            Upsample::Resize => Up::Resize(gauss_conv(p, cin, cout, 3, 1, 1)),
        }
    }
}

impl Up {
    /// IN(up(relu(x))) where `relu`, IN(up(x)) otherwise.
    fn normed(&self, x: &Tensor, relu: bool) -> Tensor {
        match self {
            Up::Transpose(c) => conv_norm(c, x, relu),
            Up::Resize(c) => {
                let x = if relu { x.relu() } else { x.shallow_clone() };
                instance_norm(&nearest_up_conv(&x, c))
            }
        }
    }
}

/// Residual blocks, u128, u64, c7s1-3, tanh: the decoder half of a CycleGAN generator. With one output
/// channel (`model.grey_nir`, NIR decoders only) the image is that channel replicated to 3.
#[derive(Debug)]
pub struct Decoder {
    res: Vec<ResBlock>,
    u1: Up,
    u2: Up,
    out: NarrowConv,
}

impl Decoder {
    pub fn new(p: nn::Path, width: f64, blocks: usize, out_ch: i64, up: Upsample) -> Self {
        let (c64, c128, c256) = (ch(64, width), ch(128, width), ch(256, width));
        Decoder {
            res: (0..blocks).map(|i| ResBlock::new(&p / format!("res{i}"), c256)).collect(),
            u1: Up::new(&p / "u128", c256, c128, up),
            u2: Up::new(&p / "u64", c128, c64, up),
            out: NarrowConv::new(&p / "c7s1", c64, out_ch, 7, 0),
        }
    }
}

impl Decoder {
    /// The output before the tanh.
    pub fn logits(&self, x: &Tensor) -> Tensor {
        let mut y = x.shallow_clone();
        for r in &self.res {
            y = r.forward(&y);
        }
        // Each ReLU taken by the layer after it (the same function), so that each layer's node keeps
        // one activation for the backward pass (`conv_norm`, `NarrowConv::relu_padded`).
        y = self.u1.normed(&y, false);
        y = self.u2.normed(&y, true);
        self.out.relu_padded(&y, 3)
    }
}

/// tanh of the logits, one channel replicated to three.
fn image(logits: &Tensor) -> Tensor {
    let img = logits.tanh();
    if img.size()[1] == 1 {
        img.repeat([1, 3, 1, 1])
    } else {
        img
    }
}

impl Module for Decoder {
    fn forward(&self, x: &Tensor) -> Tensor {
        image(&self.logits(x))
    }
}

/// The per-pixel colour path of `model.stn_colour_path`: 1x1 convolutions 3 -> 16 -> 16 -> out, ReLU
/// between; Kaiming-normal hidden layers and a zero output layer, so that it starts adding exactly
/// nothing while its features are already of unit scale (with N(0, 0.02) weights throughout, Adam's
/// steps of 2e-4 would take thousands of iterations to give it any weight).
#[derive(Debug)]
pub struct ColourPath {
    c1: Conv,
    c2: Conv,
    c3: Conv,
}

impl ColourPath {
    pub fn new(p: nn::Path, out_ch: i64) -> Self {
        ColourPath {
            c1: kaiming_conv(&p / "c1", 3, 16, 1, 1),
            c2: kaiming_conv(&p / "c2", 16, 16, 1, 1),
            c3: zero_conv(&p / "c3", 16, out_ch),
        }
    }
}

impl Module for ColourPath {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.c3.forward(&self.c2.forward(&self.c1.forward(x).relu()).relu())
    }
}

#[derive(Debug)]
#[allow(clippy::large_enum_variant)] // one value per translator; never moved in a hot path
enum Kind {
    /// Shared encoder F, decoders G_A, G_B.
    FCycle { f: Encoder, g_a: Decoder, g_b: Decoder },
    /// Two full generators, each an encoder and a decoder of its own.
    Cycle { g_ab: (Encoder, Decoder), g_ba: (Encoder, Decoder) },
}

/// A direction of the cycle: `A` starts from the VIS view (A -> B -> A), `B` from the NIR view.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dir {
    A,
    B,
}

/// One direction's translation for the GAN steps (`Dir::A`: A -> B of the VIS view, `Dir::B`: B -> A of
/// the NIR view; images in [-1, 1]), with a graph or without one as the caller runs it
/// (`SpectralTranslator::gan_fake`).
pub struct GanFake {
    /// The translation in fp32, which the discriminators and losses see.
    pub fake: Tensor,
    /// The same in the layers' compute kind, which the cycle translates back.
    pub fake_c: Tensor,
    /// F-cycleGAN: F's encoding of the input, which the reconstruction decodes.
    enc: Option<Tensor>,
}

/// Everything the GAN step needs from one forward pass (images in [-1, 1]).
pub struct GanOutputs {
    pub fake_a: Tensor,
    pub fake_b: Tensor,
    pub cyc_a: Tensor,
    pub cyc_b: Tensor,
    /// Auto-encoder reconstructions G_A(F(I_A)), G_B(F(I_B)); F-cycleGAN only.
    pub rec: Option<(Tensor, Tensor)>,
}

#[derive(Debug)]
pub struct SpectralTranslator {
    kind: Kind,
    /// The colour paths A -> B and B -> A (`model.stn_colour_path`).
    paths: Option<(ColourPath, ColourPath)>,
    /// The kind the layers compute in (`train.precision`): inputs are cast to it on the way in and
    /// every image comes out in fp32.
    pub compute: tch::Kind,
}

impl SpectralTranslator {
    /// The translator `translator` names (None for `none`).
    pub fn new(p: &nn::Path, translator: Translator, m: &ModelConfig) -> Option<Self> {
        let w = m.stn_width;
        let nir_ch = if m.grey_nir { 1 } else { 3 };
        let up = m.stn_upsample;
        let kind = match translator {
            Translator::Fcyclegan => Kind::FCycle {
                f: Encoder::new(p / "f", w, m.encoder_res_blocks),
                g_a: Decoder::new(p / "g_a", w, m.decoder_res_blocks, 3, up),
                g_b: Decoder::new(p / "g_b", w, m.decoder_res_blocks, nir_ch, up),
            },
            Translator::Cyclegan => Kind::Cycle {
                g_ab: (
                    Encoder::new(p / "g_ab" / "enc", w, m.cyclegan_res_blocks),
                    Decoder::new(p / "g_ab" / "dec", w, 0, nir_ch, up),
                ),
                g_ba: (
                    Encoder::new(p / "g_ba" / "enc", w, m.cyclegan_res_blocks),
                    Decoder::new(p / "g_ba" / "dec", w, 0, 3, up),
                ),
            },
            Translator::None => return None,
        };
        let paths = m.stn_colour_path.then(|| (ColourPath::new(p / "p_ab", nir_ch), ColourPath::new(p / "p_ba", 3)));
        Some(SpectralTranslator { kind, paths, compute: tch::Kind::Float })
    }

    pub fn is_fcycle(&self) -> bool {
        matches!(self.kind, Kind::FCycle { .. })
    }

    /// `x` in the compute kind.
    fn input(&self, x: &Tensor) -> Tensor {
        x.to_kind(self.compute)
    }

    /// A -> B (VIS to fake NIR): G_B(F(x)) or G_AB(x).
    pub fn to_b(&self, x: &Tensor) -> Tensor {
        fp32(&self.b_of(&self.input(x)))
    }

    /// B -> A (NIR to fake VIS): G_A(F(x)) or G_BA(x).
    pub fn to_a(&self, x: &Tensor) -> Tensor {
        fp32(&self.a_of(&self.input(x)))
    }

    /// A translation's image from its decoder's logits and the input image `x` it translates.
    fn translated(&self, logits: Tensor, x: &Tensor, to_b: bool) -> Tensor {
        match &self.paths {
            Some((ab, ba)) => image(&(logits + if to_b { ab.forward(x) } else { ba.forward(x) })),
            None => image(&logits),
        }
    }

    /// `to_b` in the compute kind.
    fn b_of(&self, x: &Tensor) -> Tensor {
        let logits = match &self.kind {
            Kind::FCycle { f, g_b, .. } => g_b.logits(&f.forward(x)),
            Kind::Cycle { g_ab, .. } => g_ab.1.logits(&g_ab.0.forward(x)),
        };
        self.translated(logits, x, true)
    }

    /// `to_a` in the compute kind.
    fn a_of(&self, x: &Tensor) -> Tensor {
        let logits = match &self.kind {
            Kind::FCycle { f, g_a, .. } => g_a.logits(&f.forward(x)),
            Kind::Cycle { g_ba, .. } => g_ba.1.logits(&g_ba.0.forward(x)),
        };
        self.translated(logits, x, false)
    }

    /// Both translations at once, (A -> B of `a`, B -> A of `b`). F-cycleGAN encodes both views in one
    /// batched pass of the shared F (instance norm is per image, so this equals two passes).
    pub fn translate_both(&self, a: &Tensor, b: &Tensor) -> (Tensor, Tensor) {
        let (a, b) = (self.input(a), self.input(b));
        let (fake_b, fake_a) = match &self.kind {
            Kind::FCycle { f, g_a, g_b } => {
                let n = a.size()[0];
                let x = f.forward(&Tensor::cat(&[&a, &b], 0));
                (
                    self.translated(g_b.logits(&x.narrow(0, 0, n)), &a, true),
                    self.translated(g_a.logits(&x.narrow(0, n, n)), &b, false),
                )
            }
            Kind::Cycle { .. } => (self.b_of(&a), self.a_of(&b)),
        };
        (fp32(&fake_b), fp32(&fake_a))
    }

    /// One direction's translation of `x` for the GAN steps: for `Dir::A` the A -> B of the VIS view,
    /// for `Dir::B` the B -> A of the NIR view (F-cycleGAN keeps F's encoding for the reconstruction).
    pub fn gan_fake(&self, x: &Tensor, dir: Dir) -> GanFake {
        let x = self.input(x);
        let to_b = dir == Dir::A;
        let (fake_c, enc) = match &self.kind {
            Kind::FCycle { f, g_a, g_b } => {
                let e = f.forward(&x);
                let g = if to_b { g_b } else { g_a };
                (self.translated(g.logits(&e), &x, to_b), Some(e))
            }
            Kind::Cycle { .. } => (if to_b { self.b_of(&x) } else { self.a_of(&x) }, None),
        };
        GanFake { fake: fp32(&fake_c), fake_c, enc }
    }

    /// The cycle of one direction: `fake_c` (that direction's translation, in the compute kind)
    /// translated back to the spectrum it came from, in fp32.
    pub fn cycle_back(&self, fake_c: &Tensor, dir: Dir) -> Tensor {
        fp32(&if dir == Dir::A { self.a_of(fake_c) } else { self.b_of(fake_c) })
    }

    /// F-cycleGAN's reconstruction of a direction's input, G_A(F(I_A)) for `Dir::A` and G_B(F(I_B))
    /// for `Dir::B`, decoded from the encoding `fake` kept (no colour path: the same spectrum); None for
    /// the plain CycleGAN.
    pub fn reconstruction(&self, fake: &GanFake, dir: Dir) -> Option<Tensor> {
        match (&self.kind, &fake.enc) {
            (Kind::FCycle { g_a, g_b, .. }, Some(e)) => {
                let g = if dir == Dir::A { g_a } else { g_b };
                Some(fp32(&image(&g.logits(e))))
            }
            _ => None,
        }
    }

    /// The whole forward pass of the GAN step at once (both halves, both directions).
    pub fn gan_forward(&self, a: &Tensor, b: &Tensor) -> GanOutputs {
        let (fb, fa) = (self.gan_fake(a, Dir::A), self.gan_fake(b, Dir::B));
        let (cyc_a, cyc_b) = (self.cycle_back(&fb.fake_c, Dir::A), self.cycle_back(&fa.fake_c, Dir::B));
        let rec = self.reconstruction(&fb, Dir::A).zip(self.reconstruction(&fa, Dir::B));
        GanOutputs { fake_a: fa.fake, fake_b: fb.fake, cyc_a, cyc_b, rec }
    }
}

/// An output image in fp32, whatever kind the layers computed in (the losses are taken in fp32).
fn fp32(x: &Tensor) -> Tensor {
    x.to_kind(tch::Kind::Float)
}
