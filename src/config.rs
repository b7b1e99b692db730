//! Configuration: every hyper-parameter of the paper (Liang et al., AAAI 2019, "Implementation
//! Details") as strict serde structs. Presets are TOML files in `configs/`; ablation overlays name only
//! what changes. Files merge key by key (`--config base --overlay o.toml --set train.lr=1e-4`), and the
//! merged tree is then parsed with `deny_unknown_fields`, so a misspelt key is an error naming it.
//! The defaults below are the paper's values (see `configs/paper.toml` for where each comes from).

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Translator {
    /// No spectral translation network (the "Only SMN" row).
    None,
    /// Plain CycleGAN: two full ResNet generators G_AB, G_BA ("STN + SMN").
    Cyclegan,
    /// F-cycleGAN: shared encoder F with decoders G_A, G_B (the paper's contribution).
    Fcyclegan,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Upsample {
    /// ConvTranspose 3x3, stride 2 (CycleGAN's, the paper's).
    Transpose,
    /// Nearest-neighbour x2, then a 3x3 convolution: no checkerboard (Odena et al. 2016).
    Resize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SmnInput {
    /// left = [I_l, G_B(F(I_l))], right = [G_A(F(I_r)), I_r]: 12 channels in all.
    Concat,
    /// left = I_l, right = I_r: 6 channels.
    Ori,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Supervision {
    /// Fake NIR of the left view against the real NIR right view (the paper's best, "NIR only").
    Nir,
    /// Real VIS left against the fake VIS of the right view.
    Vis,
    /// Both spectra: the 6-channel concatenations against each other.
    Both,
    /// Raw VIS left against raw NIR right (Only SMN: no translation at all).
    Cross,
}

/// The largest batch x height x width x `model.stn_width` at which `auto` translations keep their
/// graphs (`Config::keeps_graphs`): 256x192 at batch 2 and the paper's widths (where keeping took
/// two thirds of the time for +23 % in peak; at 384x320 batch 1 0.87-0.96 of it for +23 %).
pub const KEEP_GRAPHS_PIXELS: f64 = 98304.0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Reuse {
    /// Keep the pass's graph for the later step that trains through it.
    Keep,
    /// Make the pass without a graph, and again with one where a step trains through it.
    Recompute,
    /// `keep` where the batch is small (`Config::keeps_graphs`), `recompute` elsewhere; resolved by
    /// `Config::resolved` before training.
    Auto,
}

/// Which of step 2's translations the GAN forward before step 1 makes with a graph
/// (`train.gan_translations`); the others are made there without one (step 1 sees them detached
/// anyway) and made again with one in step 2, each after its direction's downstream terms (the
/// discriminator's score and the cycle, built on the translation as a leaf) are differentiated, so
/// that the translation's graph and the cycle's are never alive at once. The same function every way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GanTranslations {
    /// Both with their graphs, from before step 1 until their direction of step 2.
    Keep,
    /// The NIR view's (direction B) made again: one more STN forward (the one without a graph) an
    /// iteration than `keep`.
    Recompute,
    /// Both made again: two more than `keep`, and in each direction of step 2 only the cycle's
    /// graph or only the translation's and the reconstruction's alive at a time.
    RecomputeBoth,
    /// `keep` where the batch is small (`Config::keeps_graphs`), `recompute_both` elsewhere;
    /// resolved by `Config::resolved` before training.
    Auto,
}

impl GanTranslations {
    /// Whether the GAN forward makes the NIR view's translation (`nir_view`, direction B) or the VIS
    /// view's (direction A) with its graph.
    pub fn keeps(self, nir_view: bool) -> bool {
        match self {
            GanTranslations::Keep => true,
            GanTranslations::Recompute => !nir_view,
            GanTranslations::RecomputeBoth => false,
            GanTranslations::Auto => {
                panic!("train.gan_translations = \"auto\" is resolved (Config::resolved) before training")
            }
        }
    }
}

/// How the SMN's learning rate moves over its steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `smn_lr` throughout (the paper).
    Constant,
    /// Half a cosine from `smn_lr` at the first SMN step to 0 after the last one of the budget.
    Cosine,
}

/// The disparity step 4 warps the other view with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AuxDisparity {
    /// The SMN's own prediction of step 3, detached (the paper).
    Smn,
    /// The training data's ground truth (an oracle control: the loop with a perfect SMN; needs
    /// training pairs with disparities, such as procedural scenes or folders with `disp.pfm`).
    Truth,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in fp32.
    Fp32,
    /// Forward passes in bfloat16 (inputs and weights cast at each network's entry, as autocast), with
    /// fp32 weights, gradients, Adam moments and loss terms.
    Bf16,
}

impl Precision {
    /// The kind the networks' layers compute in.
    pub fn kind(self) -> tch::Kind {
        match self {
            Precision::Fp32 => tch::Kind::Float,
            Precision::Bf16 => tch::Kind::BFloat16,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DataFormat {
    /// Procedural cross-spectral scenes made on the fly from a seed (the embedded default).
    Procedural,
    /// `<root>/<scene>/left.png`, `right.png`, optional `disp.pfm`.
    Folder,
    /// A list file of `left right [disp]` lines, paths relative to the list's folder.
    List,
    /// PittsStereo-RGBNIR: `lists/`, `data/<collection>/RGBResize`, `NIRResize`, `Keypoint`.
    #[value(alias = "pitts")]
    Pittsstereo,
}

/// Where validation pairs come from (`data.val`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ValFormat {
    /// No validation.
    None,
    /// `data.val_count` procedural scenes of seed `data.val_seed` (unseen when it differs from the training seed).
    Procedural,
    /// A folder layout with `disp.pfm` at `data.val_root`.
    Folder,
    /// A list file with ground truth at `data.val_root`.
    List,
    /// A PittsStereo-RGBNIR tree with Keypoint files at `data.val_root` (its test collections).
    Pittsstereo,
}

/// The spectrum of the right view of procedural scenes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Spectrum {
    Nir,
    Vis,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    pub translator: Translator,
    /// Channel multiplier of the STN and discriminators (1.0 = paper).
    pub stn_width: f64,
    /// Channel multiplier of the SMN (1.0 = paper).
    pub smn_width: f64,
    /// Residual blocks in the shared encoder F.
    pub encoder_res_blocks: usize,
    /// Residual blocks at the start of each decoder G_A, G_B.
    pub decoder_res_blocks: usize,
    /// Residual blocks of each plain CycleGAN generator.
    pub cyclegan_res_blocks: usize,
    /// Scaling of the SMN's raw predictions (eta).
    pub eta: f64,
    pub smn_input: SmnInput,
    /// DispNetC's correlation in the SMN over displacements 0..=D pixels at 1/`smn_correlation_scale`
    /// of the input (ours; 0: DispNetS, the paper's).
    pub smn_correlation: i64,
    /// Where the correlation is: 4 (after conv2, at 1/4 of the input: DispNetC's) or 2 (after conv1).
    pub smn_correlation_scale: i64,
    /// G_B (and G_AB) output one NIR channel, replicated to 3, as real NIR has R = G = B (the paper's
    /// generators output 3 free channels).
    pub grey_nir: bool,
    /// The STN decoders' x2 upsampling: `transpose` (the paper's) or `resize`.
    pub stn_upsample: Upsample,
    /// A per-pixel colour path (1x1 MLP of the input) beside each cross-spectral translation (ours).
    pub stn_colour_path: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            translator: Translator::Fcyclegan,
            stn_width: 1.0,
            smn_width: 1.0,
            encoder_res_blocks: 4,
            decoder_res_blocks: 4,
            cyclegan_res_blocks: 9,
            eta: 0.008,
            smn_input: SmnInput::Concat,
            smn_correlation: 0,
            smn_correlation_scale: 4,
            grey_nir: false,
            stn_upsample: Upsample::Transpose,
            stn_colour_path: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossConfig {
    pub lambda_c: f64,
    pub lambda_r: f64,
    pub lambda_a: f64,
    pub lambda_d: f64,
    pub alpha_ap: f64,
    pub alpha_ds: f64,
    /// gamma of the smoothness's edge weight exp(-gamma |dI|) (1: monodepth's, the paper's).
    pub smooth_gamma: f64,
    pub alpha_lr: f64,
    pub alpha_aux: f64,
    /// Weight of SSIM against L1 in the appearance term (alpha).
    pub ssim_alpha: f64,
    pub ssim_window: i64,
    /// Number of SMN output scales the SMN loss sums over.
    pub scales: usize,
    /// The auxiliary STN loss (step 4) on or off.
    pub aux: bool,
    pub supervision: Supervision,
    /// History pool of fakes for the discriminators.
    pub pool_size: usize,
    /// Iterations after the warm-up over which the auxiliary weight rises linearly from 0 to alpha_aux
    /// (0: the full weight from the first full iteration, as the paper).
    pub aux_ramp: u64,
    /// The SMN's appearance term at full resolution (every scale's disparity upsampled before warping,
    /// monodepth2) instead of at each scale (monodepth, the paper's reference).
    pub full_res: bool,
    /// The disparity of the auxiliary loss: `smn` (the paper) or `truth` (an oracle control).
    pub aux_disparity: AuxDisparity,
    /// The auxiliary loss on images area-averaged over `aux_lowpass` x `aux_lowpass` blocks (1: at
    /// full resolution, the paper): a disparity a few pixels off still aligns the low frequencies.
    pub aux_lowpass: i64,
    /// The SMN's NIR appearance term compares the right NIR with a colour map of the left view fitted
    /// per image through the SMN's current disparity (`colour_fit`), not with the fake NIR alone.
    pub nir_fit: bool,
    /// With `nir_fit`: fit in overlapping tiles of about this many pixels a side, blended (0: one map
    /// for the whole image).
    pub nir_fit_tile: i64,
    /// With `nir_fit` and a translator: the fake NIR's cubic among the fit's features (false: the
    /// left VIS's cubic alone).
    pub nir_fit_fake: bool,
    /// An oracle control: the SMN's NIR appearance term compares the right NIR with the left view's own
    /// NIR rendering (a perfect translator), in place of the fake NIR or the raw VIS. Procedural
    /// training data only (the one source that renders it); the SMN's inputs are unchanged.
    pub nir_oracle: bool,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            lambda_c: 10.0,
            lambda_r: 5.0,
            lambda_a: 1.0,
            lambda_d: 1.0,
            alpha_ap: 1.0,
            alpha_ds: 0.2,
            smooth_gamma: 1.0,
            alpha_lr: 0.1,
            alpha_aux: 20.0,
            ssim_alpha: 0.9,
            ssim_window: 5,
            scales: 4,
            aux: true,
            supervision: Supervision::Nir,
            pool_size: 50,
            aux_ramp: 0,
            full_res: false,
            aux_disparity: AuxDisparity::Smn,
            aux_lowpass: 1,
            nir_fit: false,
            nir_fit_tile: 0,
            nir_fit_fake: true,
            nir_oracle: false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub batch: usize,
    pub lr: f64,
    /// The SMN's learning rate where it differs from `lr` (0: `lr`, as the paper).
    pub smn_lr: f64,
    /// The SMN's learning-rate schedule over the budget's SMN steps (`constant`, the paper, or
    /// `cosine`). The schedule follows the budget, so extending a run with more iterations stretches it.
    pub smn_lr_schedule: LrSchedule,
    pub gan_beta1: f64,
    pub gan_beta2: f64,
    pub smn_beta1: f64,
    pub smn_beta2: f64,
    pub adam_eps: f64,
    /// Epochs with steps 1-2 only.
    pub warmup_epochs: usize,
    /// Epochs with all four steps, after the warm-up.
    pub epochs: usize,
    /// When above 0, the budget in iterations instead of epochs (warm-up included).
    pub iterations: u64,
    /// When `iterations` is used: how many of them are warm-up.
    pub warmup_iterations: u64,
    /// Probability of a horizontal flip of each STN input.
    pub flip_prob: f64,
    pub log_every: u64,
    pub sample_every: u64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Validate every this many iterations (and at the end) when `data.val` is set; 0: at the end only.
    pub val_every: u64,
    /// The networks' compute precision (`fp32`, or `bf16` forward passes with fp32 master weights).
    pub precision: Precision,
    /// Step 4's translations: `keep` the graph of step 3's translation pass (one STN forward; step 4
    /// then runs before step 3's backward pass) or `recompute` them in step 4 after step 3, one view
    /// at a time, each view's graph freed before the other's is built (one more STN forward, without
    /// a graph), or `auto` (the paper preset's): `keep` where `Config::keeps_graphs`, else
    /// `recompute`. The same function every way.
    pub aux_translations: Reuse,
    /// Step 2's translations: `keep` both graphs from before step 1 until their direction of step 2
    /// (both alive while step 2's A direction trains), `recompute` the NIR view's (step 1's fake VIS
    /// made without a graph, step 2's B direction translating again with one: one direction's graph
    /// alive at a time) or `recompute_both` (each direction translating again after its cycle's
    /// graph is freed: one more STN forward still), or `auto` (the paper preset's): `keep` where
    /// `Config::keeps_graphs`, else `recompute_both`. See `GanTranslations`.
    pub gan_translations: GanTranslations,
    /// The translator's steps (1, 2 and 4) run on every this many full iterations (those where the
    /// SMN's step count is a multiple of it); the SMN's step 3 runs on every one. 1: all four steps
    /// every iteration, as the paper. Warm-up iterations always run steps 1-2.
    pub stn_every: u64,
    /// A dead SMN (its finest disparities at the head's bounds on over 99 % of pixels, where the clamp
    /// passes no gradient, so it cannot learn again) is rolled back: training goes back to the newest
    /// checkpoint from before (the last log with under 10 % at the bounds) and goes on from there with
    /// the SMN's learning rate halved, at most this many times in a run (0: only warn).
    pub dead_smn_rollbacks: u32,
    /// The share of the SMN's finest disparities at the head's bounds, in one log, above which the run
    /// rolls back as from a dead SMN (0.99: only a dead one). Lower catches a blow-up that the SMN
    /// survives but needs many steps to recover from (E74: 0.4); a scene whose true disparities sit at
    /// the bounds (sky at 0) would trip a low one. Between 0.1 (the healthy share) and 1.
    pub rollback_clamped: f64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch: 16,
            lr: 2e-4,
            smn_lr: 0.0,
            smn_lr_schedule: LrSchedule::Constant,
            gan_beta1: 0.5,
            gan_beta2: 0.999,
            smn_beta1: 0.9,
            smn_beta2: 0.999,
            adam_eps: 1e-8,
            warmup_epochs: 15,
            epochs: 10,
            iterations: 0,
            warmup_iterations: 0,
            flip_prob: 0.5,
            log_every: 10,
            sample_every: 500,
            checkpoint_every: 1000,
            keep_checkpoints: 3,
            val_every: 0,
            precision: Precision::Fp32,
            aux_translations: Reuse::Auto,
            gan_translations: GanTranslations::Auto,
            stn_every: 1,
            dead_smn_rollbacks: 3,
            rollback_clamped: 0.99,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    pub format: DataFormat,
    /// Dataset root (or list file for `list`); empty for `procedural`.
    pub root: String,
    /// PittsStereo collections to train on (empty: the 8 training collections).
    pub collections: Vec<String>,
    /// Network input size: every image is resized to width x height (paper: 512x384).
    pub width: i64,
    pub height: i64,
    /// When above 0: resize to width x height first, then take a random crop of this size.
    pub crop_width: i64,
    pub crop_height: i64,
    pub workers: usize,
    /// Batches decoded ahead of the trainer.
    pub prefetch: usize,
    /// Skip unreadable samples (and report how many) instead of stopping.
    pub skip_bad: bool,
    /// Procedural data: number of scenes and their seed.
    pub procedural_count: usize,
    pub procedural_seed: u64,
    /// Procedural data: the right view's spectrum (`vis` gives the same-spectrum control).
    pub procedural_right: Spectrum,
    /// Validation pairs with ground truth, evaluated during training with `eval`'s code.
    pub val: ValFormat,
    /// Root (folder, list file or PittsStereo tree) of the validation pairs.
    pub val_root: String,
    /// Procedural validation: scene count and seed. The scenes are rendered once and kept in memory
    /// (about 44 bytes a pixel: 0.7 MB a scene at 128x128, 8.7 MB at 512x384).
    pub val_count: usize,
    pub val_seed: u64,
    /// Pixel-aligned RGB/NIR pairs (`<key>_rgb.*`, `<key>_nir.*`) that score the translator during
    /// validation (L1 and SSIM of fake NIR against real NIR); empty: none.
    pub translation_root: String,
    /// At most this many of those pairs are scored.
    pub translation_count: usize,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            format: DataFormat::Procedural,
            root: String::new(),
            collections: Vec::new(),
            width: 512,
            height: 384,
            crop_width: 0,
            crop_height: 0,
            workers: 2,
            prefetch: 4,
            skip_bad: false,
            procedural_count: 256,
            procedural_seed: 1,
            procedural_right: Spectrum::Nir,
            val: ValFormat::None,
            val_root: String::new(),
            val_count: 50,
            val_seed: 1000,
            translation_root: String::new(),
            translation_count: 16,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub model: ModelConfig,
    pub loss: LossConfig,
    pub train: TrainConfig,
    pub data: DataConfig,
}

impl Config {
    /// Size of the tensors the networks see (the crop where one is set).
    pub fn input_size(&self) -> (i64, i64) {
        if self.data.crop_width > 0 && self.data.crop_height > 0 {
            (self.data.crop_width, self.data.crop_height)
        } else {
            (self.data.width, self.data.height)
        }
    }

    /// Whether `auto` translations keep their graphs (`train.gan_translations` and
    /// `train.aux_translations`): where batch x height x width x `model.stn_width` of the training
    /// input is at most `KEEP_GRAPHS_PIXELS`. The kept graphs grow with the batch's pixels and the
    /// translator's channels, while the networks and Adam's moments (1.25 GB resident before any step
    /// at the paper's widths, `bench`'s `base_rss_mb`) do not, so at small inputs keeping costs a small
    /// share of the peak and saves up to four translator passes an iteration. Measured at the paper's widths, batch 1
    /// (README, "Speed and memory", 2026-12-24): at 256x192 keeping takes about three quarters of
    /// the time for +9 % in peak; at 512x384 about nine tenths of the time for +38 %.
    pub fn keeps_graphs(&self) -> bool {
        let (w, h) = self.input_size();
        (self.train.batch as f64) * (w * h) as f64 * self.model.stn_width <= KEEP_GRAPHS_PIXELS
    }

    /// The config with `auto` translations resolved by `keeps_graphs` (the others unchanged): what
    /// training runs, records in its run folder and `bench` reports.
    pub fn resolved(&self) -> Config {
        let mut c = self.clone();
        let keep = self.keeps_graphs();
        if c.train.gan_translations == GanTranslations::Auto {
            c.train.gan_translations = if keep { GanTranslations::Keep } else { GanTranslations::RecomputeBoth };
        }
        if c.train.aux_translations == Reuse::Auto {
            c.train.aux_translations = if keep { Reuse::Keep } else { Reuse::Recompute };
        }
        c
    }

    /// Checks values that parse but make no sense, naming the key.
    pub fn validate(&self) -> Result<()> {
        let (w, h) = self.input_size();
        for (key, v) in [("data.width", self.data.width), ("data.height", self.data.height)] {
            if v < 64 {
                bail!("config: {key} = {v}: must be at least 64");
            }
        }
        if (self.data.crop_width > 0) != (self.data.crop_height > 0) {
            bail!("config: data.crop_width and data.crop_height must be set together");
        }
        if self.data.crop_width > self.data.width || self.data.crop_height > self.data.height {
            bail!("config: the crop (data.crop_width x data.crop_height) is larger than data.width x data.height");
        }
        for (what, (w, h)) in [
            ("data.width x data.height", (self.data.width, self.data.height)),
            ("data.crop_width x data.crop_height", (w, h)),
        ] {
            if w % 64 != 0 || h % 64 != 0 {
                bail!("config: {what} = {w}x{h} must be divisible by 64 (DispNet has 6 stride-2 levels)");
            }
        }
        for (key, v) in [("model.stn_width", self.model.stn_width), ("model.smn_width", self.model.smn_width)] {
            if !(v > 0.0 && v <= 4.0) {
                bail!("config: {key} = {v}: must be in (0, 4]");
            }
        }
        if self.train.batch == 0 {
            bail!("config: train.batch must be at least 1");
        }
        if self.train.lr.is_nan() || self.train.lr <= 0.0 {
            bail!("config: train.lr = {}: must be positive", self.train.lr);
        }
        if self.train.smn_lr.is_nan() || self.train.smn_lr < 0.0 {
            bail!("config: train.smn_lr = {}: must be 0 (use train.lr) or positive", self.train.smn_lr);
        }
        if !(0.0..=1.0).contains(&self.train.flip_prob) {
            bail!("config: train.flip_prob = {}: must be in [0, 1]", self.train.flip_prob);
        }
        if self.loss.scales == 0 || self.loss.scales > 4 {
            bail!("config: loss.scales = {}: must be 1..4 (the SMN returns 4 scales)", self.loss.scales);
        }
        if self.loss.ssim_window < 1 || self.loss.ssim_window % 2 == 0 {
            bail!("config: loss.ssim_window = {}: must be odd and positive", self.loss.ssim_window);
        }
        if !(self.loss.smooth_gamma >= 0.0 && self.loss.smooth_gamma <= 100.0) {
            bail!("config: loss.smooth_gamma = {}: must be in [0, 100] (1: monodepth's)", self.loss.smooth_gamma);
        }
        if self.loss.aux_lowpass < 1 {
            bail!("config: loss.aux_lowpass = {}: must be at least 1 (1: full resolution)", self.loss.aux_lowpass);
        }
        if self.loss.nir_fit && self.loss.supervision == Supervision::Vis {
            bail!("config: loss.nir_fit needs a NIR appearance term (loss.supervision is \"vis\")");
        }
        if self.loss.nir_oracle {
            if self.loss.supervision == Supervision::Vis {
                bail!("config: loss.nir_oracle needs a NIR appearance term (loss.supervision is \"vis\")");
            }
            if self.loss.nir_fit {
                bail!("config: loss.nir_oracle and loss.nir_fit both replace the NIR term's left image: set one");
            }
            if self.data.format != DataFormat::Procedural {
                bail!(
                    "config: loss.nir_oracle needs procedural training data (data.format), which renders the left NIR"
                );
            }
            if self.data.procedural_right != Spectrum::Nir {
                bail!("config: loss.nir_oracle compares against a NIR right view (data.procedural_right is \"vis\")");
            }
        }
        if self.loss.nir_fit_tile < 0 || (self.loss.nir_fit_tile > 0 && self.loss.nir_fit_tile < 8) {
            bail!("config: loss.nir_fit_tile = {}: 0 (one fit per image) or at least 8 pixels", self.loss.nir_fit_tile);
        }
        if self.train.iterations == 0 && self.train.epochs + self.train.warmup_epochs == 0 {
            bail!("config: no budget: set train.iterations or train.epochs");
        }
        if self.train.iterations > 0 && self.train.warmup_iterations > self.train.iterations {
            bail!("config: train.warmup_iterations exceeds train.iterations");
        }
        for (key, v) in [
            ("train.log_every", self.train.log_every),
            ("train.checkpoint_every", self.train.checkpoint_every),
            ("train.stn_every", self.train.stn_every),
        ] {
            if v == 0 {
                bail!("config: {key} must be at least 1");
            }
        }
        if self.model.smn_correlation < 0 {
            bail!("config: model.smn_correlation must be 0 (DispNetS) or a number of displacements");
        }
        if !matches!(self.model.smn_correlation_scale, 2 | 4) {
            bail!("config: model.smn_correlation_scale must be 2 or 4 (1/2 or 1/4 of the input)");
        }
        if !(self.train.rollback_clamped > 0.1 && self.train.rollback_clamped <= 1.0) {
            bail!(
                "config: train.rollback_clamped = {} must be above 0.1 (the share under which the SMN counts as \
                 healthy) and at most 1",
                self.train.rollback_clamped
            );
        }
        if self.train.keep_checkpoints == 0 {
            bail!("config: train.keep_checkpoints must be at least 1");
        }
        if self.model.translator == Translator::None {
            if self.model.smn_input == SmnInput::Concat {
                bail!("config: model.smn_input = \"concat\" needs a translator (model.translator is \"none\")");
            }
            if self.loss.supervision != Supervision::Cross {
                bail!("config: loss.supervision must be \"cross\" when model.translator is \"none\"");
            }
            if self.loss.aux {
                bail!("config: loss.aux needs a translator (model.translator is \"none\")");
            }
        }
        if self.data.format != DataFormat::Procedural && self.data.root.is_empty() {
            bail!("config: data.root must be set for data.format = {:?}", self.data.format);
        }
        if matches!(self.data.val, ValFormat::Folder | ValFormat::List | ValFormat::Pittsstereo)
            && self.data.val_root.is_empty()
        {
            bail!("config: data.val_root must be set for data.val = {:?}", self.data.val);
        }
        if self.data.val == ValFormat::Procedural && self.data.val_count == 0 {
            bail!("config: data.val_count must be at least 1 for procedural validation");
        }
        if self.data.workers == 0 || self.data.prefetch == 0 {
            bail!("config: data.workers and data.prefetch must be at least 1");
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let cfg: Config = toml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {}", e.message().trim()))?;
        cfg.validate().with_context(|| format!("in {origin}"))?;
        Ok(cfg)
    }

    /// Loads a preset, merges overlays and `key=value` settings in order, and validates.
    pub fn load(base: Option<&Path>, overlays: &[impl AsRef<Path>], sets: &[String]) -> Result<Self> {
        let mut tree = toml::Table::new();
        let mut origin = String::from("built-in defaults");
        if let Some(base) = base {
            merge(&mut tree, read_table(base)?);
            origin = base.display().to_string();
        }
        for o in overlays {
            merge(&mut tree, read_table(o.as_ref())?);
            origin.push_str(&format!(" + {}", o.as_ref().display()));
        }
        for s in sets {
            merge(&mut tree, parse_set(s)?);
            origin.push_str(&format!(" + --set {s}"));
        }
        let text = toml::to_string(&tree)?;
        Self::from_toml_str(&text, &origin)
    }
}

fn read_table(path: &Path) -> Result<toml::Table> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read config file {}", path.display()))?;
    let table: toml::Table = toml::from_str(&text)
        .map_err(|e| anyhow::anyhow!("{}: not valid TOML: {}", path.display(), e.message().trim()))?;
    // Parse the file on its own too, so that an unknown key is reported against the file it is in.
    let _: Config = toml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {}", path.display(), e.message().trim()))?;
    Ok(table)
}

/// `section.key=value`; the value is read as TOML (numbers, booleans, "strings") or else as a bare string.
pub fn parse_set(s: &str) -> Result<toml::Table> {
    let (key, value) = s.split_once('=').with_context(|| format!("--set {s}: expected key=value"))?;
    let key = key.trim();
    let value = value.trim();
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        bail!("--set {s}: malformed key {key:?}");
    }
    let mut leaf = toml::Table::new();
    leaf.insert(parts[parts.len() - 1].to_string(), parsed);
    for p in parts[..parts.len() - 1].iter().rev() {
        let mut t = toml::Table::new();
        t.insert(p.to_string(), toml::Value::Table(leaf));
        leaf = t;
    }
    Ok(leaf)
}

/// Deep merge: tables merge key by key, anything else is replaced.
pub fn merge(dst: &mut toml::Table, src: toml::Table) {
    for (k, v) in src {
        match (dst.get_mut(&k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => merge(d, s),
            (_, v) => {
                dst.insert(k, v);
            }
        }
    }
}
