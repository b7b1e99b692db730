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

use crate::config::{Config, SmnInput, Translator};
use tch::{nn, Tensor};

/// The three groups of networks that learn together, each in its own VarStore (one optimiser family
/// per store): the STN (F, G_A, G_B or G_AB, G_BA), the discriminators (D_A, D_B) and the SMN.
pub struct Networks {
    pub stn_vs: nn::VarStore,
    pub disc_vs: nn::VarStore,
    pub smn_vs: nn::VarStore,
    pub stn: Option<SpectralTranslator>,
    pub d_a: Option<PatchGan>,
    pub d_b: Option<PatchGan>,
    pub smn: DispNet,
}

impl Networks {
    /// Builds every network the config asks for on `device`. Seed libtorch first for reproducible init.
    pub fn new(cfg: &Config, device: tch::Device) -> Self {
        let stn_vs = nn::VarStore::new(device);
        let disc_vs = nn::VarStore::new(device);
        let smn_vs = nn::VarStore::new(device);
        let m = &cfg.model;
        let stn = match m.translator {
            Translator::None => None,
            t => Some(SpectralTranslator::new(&stn_vs.root(), t, m)),
        };
        let (d_a, d_b) = if stn.is_some() {
            (
                Some(PatchGan::new(&disc_vs.root() / "d_a", m.stn_width)),
                Some(PatchGan::new(&disc_vs.root() / "d_b", m.stn_width)),
            )
        } else {
            (None, None)
        };
        let in_ch = match m.smn_input {
            SmnInput::Concat => 12,
            SmnInput::Ori => 6,
        };
        let smn = DispNet::new(&smn_vs.root() / "smn", in_ch, m.smn_width, m.eta);
        Networks { stn_vs, disc_vs, smn_vs, stn, d_a, d_b, smn }
    }

    /// The SMN's disparities for left VIS `a` and right NIR `b` ([N,3,H,W] in [-1, 1]), without gradients:
    /// the prediction path that inference, validation, `bench` and the sample grids share.
    pub fn predict(&self, smn_input: SmnInput, a: &Tensor, b: &Tensor) -> Disparities {
        tch::no_grad(|| {
            let x = match (smn_input, self.stn.as_ref()) {
                (SmnInput::Concat, Some(stn)) => {
                    let (fake_nir_l, fake_vis_r) = stn.translate_both(a, b);
                    DispNet::prepare_input(&Tensor::cat(&[a, &fake_nir_l], 1), &Tensor::cat(&[&fake_vis_r, b], 1))
                }
                _ => DispNet::prepare_input(a, b),
            };
            self.smn.forward(&x)
        })
    }

    /// (group name, store) for every group that has variables.
    pub fn groups(&self) -> Vec<(&'static str, &nn::VarStore)> {
        let mut g = vec![];
        if self.stn.is_some() {
            g.push(("stn", &self.stn_vs));
            g.push(("disc", &self.disc_vs));
        }
        g.push(("smn", &self.smn_vs));
        g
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
