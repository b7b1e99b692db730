//! The paper's networks (Liang et al., AAAI 2019, "Method" and "Implementation Details"): the spectral
//! translation network (F-cycleGAN, or plain CycleGAN for the ablation), the PatchGAN discriminators
//! and the stereo matching network (DispNet). One file per network; shared layers in `layers`.

pub mod discriminator;
pub mod dispnet;
pub mod layers;
pub mod translator;
pub mod winograd;

pub use discriminator::PatchGan;
pub use dispnet::{DispNet, Disparities};
pub use translator::SpectralTranslator;

use crate::config::{Config, Precision, SmnInput};
use tch::{nn, Tensor};

/// The translator and its two discriminators: a config has all three or none (Only SMN).
pub struct Gan {
    pub stn: SpectralTranslator,
    pub d_a: PatchGan,
    pub d_b: PatchGan,
}

/// The three groups of networks that learn together, each in its own VarStore (one optimiser family
/// per store): the STN (F, G_A, G_B or G_AB, G_BA), the discriminators (D_A, D_B) and the SMN. The
/// first two stores are empty without a translator.
pub struct Networks {
    pub stn_vs: nn::VarStore,
    pub disc_vs: nn::VarStore,
    pub smn_vs: nn::VarStore,
    pub gan: Option<Gan>,
    pub smn: DispNet,
}

impl Networks {
    /// Builds every network the config asks for on `device`. Seed libtorch first for reproducible init.
    pub fn new(cfg: &Config, device: tch::Device) -> Self {
        let stn_vs = nn::VarStore::new(device);
        let disc_vs = nn::VarStore::new(device);
        let smn_vs = nn::VarStore::new(device);
        let m = &cfg.model;
        let gan = SpectralTranslator::new(&stn_vs.root(), m.translator, m).map(|stn| Gan {
            stn,
            d_a: PatchGan::new(&disc_vs.root() / "d_a", m.stn_width),
            d_b: PatchGan::new(&disc_vs.root() / "d_b", m.stn_width),
        });
        let smn = DispNet::new(
            &smn_vs.root() / "smn",
            smn_channels(m.smn_input),
            m.smn_width,
            m.eta,
            m.smn_correlation,
            m.smn_correlation_scale,
        );
        let mut nets = Networks { stn_vs, disc_vs, smn_vs, gan, smn };
        nets.set_precision(cfg.train.precision);
        nets
    }

    /// The kind every network computes in (`train.precision`); the weights stay fp32 either way.
    pub fn set_precision(&mut self, p: Precision) {
        let k = p.kind();
        if let Some(g) = &mut self.gan {
            (g.stn.compute, g.d_a.compute, g.d_b.compute) = (k, k, k);
        }
        self.smn.compute = k;
    }

    /// The translator, where the config has one.
    pub fn stn(&self) -> Option<&SpectralTranslator> {
        self.gan.as_ref().map(|g| &g.stn)
    }

    /// The SMN's disparities for left VIS `a` and right NIR `b` ([N,3,H,W] in [-1, 1]), without gradients:
    /// the prediction path that inference, validation, `bench` and the sample grids share.
    pub fn predict(&self, smn_input: SmnInput, a: &Tensor, b: &Tensor) -> Disparities {
        tch::no_grad(|| {
            let translations = match (smn_input, self.stn()) {
                (SmnInput::Concat, Some(stn)) => Some(stn.translate_both(a, b)),
                _ => None,
            };
            self.smn.forward(&smn_input_of(a, b, translations.as_ref().map(|(f, g)| (f, g))))
        })
    }

    /// (group name, store) for every group that has variables.
    pub fn groups(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut g = vec![];
        if self.gan.is_some() {
            g.push(("stn", &self.stn_vs));
            g.push(("disc", &self.disc_vs));
        }
        g.push(("smn", &self.smn_vs));
        g
    }
}

/// The SMN's input channels: 6 for the raw pair (`ori`), 12 with each view's translation (`concat`).
pub fn smn_channels(smn_input: SmnInput) -> i64 {
    match smn_input {
        SmnInput::Concat => 12,
        SmnInput::Ori => 6,
    }
}

/// The SMN's input for left VIS `a` and right NIR `b`, instance-normed: with `translations` (fake NIR
/// of the left view, fake VIS of the right, detached here) left = [I_l, G_B(F(I_l))] and right =
/// [G_A(F(I_r)), I_r] (`concat`); without, the raw pair (`ori`). Training and inference both build it here.
pub fn smn_input_of(a: &Tensor, b: &Tensor, translations: Option<(&Tensor, &Tensor)>) -> Tensor {
    match translations {
        Some((fake_nir_l, fake_vis_r)) => DispNet::prepare_input(
            &Tensor::cat(&[a, &fake_nir_l.detach()], 1),
            &Tensor::cat(&[&fake_vis_r.detach(), b], 1),
        ),
        None => DispNet::prepare_input(a, b),
    }
}

/// Number of scalar parameters in a store under the sub-path `prefix` ("" for all).
pub fn count_params(vs: &nn::VarStore, prefix: &str) -> i64 {
    let under = format!("{prefix}.");
    vs.variables()
        .iter()
        .filter(|(k, _)| prefix.is_empty() || k.starts_with(&under))
        .map(|(_, t)| t.numel() as i64)
        .sum()
}
