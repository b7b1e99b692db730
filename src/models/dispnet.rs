//! The stereo matching network (SMN): DispNetS (Mayer et al. 2016, the variant without correlation),
//! paper section "Cross-spectral Stereo Matching Network". Encoder conv1..conv6b, decoder upconv5..1 with
//! skip connections and a prediction pr_k at every level; the four finest predictions (1/2 .. 1/16 of
//! the input, multi-scale as monodepth) are returned, each with 2 channels (left and right disparity).
//! Disparity head: a fraction of the input width, clamp(eta * raw, 0, 1), so in pixels it lies in
//! [0, width] (METHOD.md "(choice)": the fraction, as DMC on the same data with the same eta).
//!
//! With `model.smn_correlation = D > 0` (ours, off in the paper's config) it is DispNetC's front end
//! instead (Mayer et al. 2016): conv1 and conv2 run on each view alone with shared weights, the left
//! view's conv2 features are correlated with the right's at displacements 0..D (pixels at 1/4 of the
//! input), and conv3a takes that cost volume beside a 1x1 "redir" of the left features. Everything
//! from conv3a on, the skips (the left view's features) and the heads are as DispNetS. With
//! `model.smn_correlation_scale = 2` the correlation comes after conv1 instead (1/2 of the input), and
//! conv2 takes the costs and the redir.

use super::layers::{ch, instance_norm, kaiming_conv, kaiming_upconv, lrelu, prediction_conv, Conv};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

const SLOPE: f64 = 0.1;

#[derive(Debug)]
pub struct DispNet {
    enc: Vec<Conv>,
    /// DispNetC's 1x1 convolution of the left view's conv2 features (None: DispNetS).
    redir: Option<Conv>,
    /// Largest displacement of the correlation, in pixels at its scale (0: DispNetS).
    max_disp: i64,
    /// How many encoder layers run on each view alone before the correlation: 2 (at 1/4) or 1 (at 1/2).
    siamese: usize,
    pr6: Conv,
    upconv: Vec<Conv>,
    iconv: Vec<Conv>,
    pr: Vec<Conv>,
    eta: f64,
    /// The kind the layers compute in (`train.precision`); disparities come out in fp32.
    pub compute: Kind,
}

/// The SMN's output: disparities as a fraction of the width, finest first ([N,2,H/2,W/2], ... H/16).
pub struct Disparities {
    pub scales: Vec<Tensor>,
}

impl Disparities {
    /// Left (channel 0) disparity at scale s, [N,1,h,w].
    pub fn left(&self, s: usize) -> Tensor {
        self.scales[s].narrow(1, 0, 1)
    }
    /// Right (channel 1) disparity at scale s, [N,1,h,w].
    pub fn right(&self, s: usize) -> Tensor {
        self.scales[s].narrow(1, 1, 1)
    }
    /// The share of the finest left and right disparities at the head's bounds (0 or the full width),
    /// where its clamp passes no gradient: near 1 the SMN has stopped learning (README, "The procedural
    /// protocol").
    pub fn clamped_share(&self) -> Tensor {
        let d = self.scales[0].detach();
        d.le(0.0).logical_or(&d.ge(1.0)).to_kind(Kind::Float).mean(Kind::Float)
    }
}

impl DispNet {
    /// `in_ch`: 12 for the `concat` input, 6 for `ori` (half of them each view's). `max_disp`: DispNetC's
    /// correlation over displacements 0..=max_disp at 1/`corr_scale` of the input (2 or 4); 0 for
    /// DispNetS.
    pub fn new(p: nn::Path, in_ch: i64, width: f64, eta: f64, max_disp: i64, corr_scale: i64) -> Self {
        assert!(corr_scale == 2 || corr_scale == 4, "the correlation is at 1/2 or 1/4 of the input");
        let siamese = if corr_scale == 2 { 1 } else { 2 };
        let c = |n| ch(n, width);
        // (name, out channels, kernel, stride) of the encoder, as the DispNetS table.
        let table: [(&str, i64, i64, i64); 10] = [
            ("conv1", 64, 7, 2),
            ("conv2", 128, 5, 2),
            ("conv3a", 256, 5, 2),
            ("conv3b", 256, 3, 1),
            ("conv4a", 512, 3, 2),
            ("conv4b", 512, 3, 1),
            ("conv5a", 512, 3, 2),
            ("conv5b", 512, 3, 1),
            ("conv6a", 1024, 3, 2),
            ("conv6b", 1024, 3, 1),
        ];
        let mut enc = Vec::new();
        let mut redir = None;
        // DispNetC: conv1 (and conv2) see one view (half the channels); the next the redir and the costs.
        let mut cin = if max_disp > 0 { in_ch / 2 } else { in_ch };
        for (i, (name, cout, k, s)) in table.into_iter().enumerate() {
            if max_disp > 0 && i == siamese {
                redir = Some(kaiming_conv(&p / "redir", cin, c(64), 1, 1));
                cin = c(64) + max_disp + 1;
            }
            enc.push(kaiming_conv(&p / name, cin, c(cout), k, s));
            cin = c(cout);
        }
        let pr6 = prediction_conv(&p / "pr6", c(1024));
        // Decoder levels k = 5..1: upconv channels, skip channels (conv5b, conv4b, conv3b, conv2, conv1).
        let up_ch = [512, 256, 128, 64, 32];
        let skip_ch = [512, 512, 256, 128, 64];
        let (mut upconv, mut iconv, mut pr) = (Vec::new(), Vec::new(), Vec::new());
        let mut prev = c(1024);
        for (i, k) in (1..=5).rev().enumerate() {
            let u = c(up_ch[i]);
            upconv.push(kaiming_upconv(&p / format!("upconv{k}"), prev, u));
            iconv.push(kaiming_conv(&p / format!("iconv{k}"), u + 2 + c(skip_ch[i]), u, 3, 1));
            pr.push(prediction_conv(&p / format!("pr{k}"), u));
            prev = u;
        }
        DispNet { enc, redir, max_disp, siamese, pr6, upconv, iconv, pr, eta, compute: Kind::Float }
    }

    /// The SMN input: instance-normalised left and right images concatenated on channels.
    pub fn prepare_input(left: &Tensor, right: &Tensor) -> Tensor {
        Tensor::cat(&[instance_norm(left), instance_norm(right)], 1)
    }

    /// Forward pass on a prepared input [N, in_ch, H, W] (H, W divisible by 64).
    pub fn forward(&self, x: &Tensor) -> Disparities {
        let mut feats = Vec::with_capacity(10);
        let mut y = x.to_kind(self.compute);
        let mut enc = self.enc.iter();
        if let Some(redir) = &self.redir {
            // Both views through the shared layers in one batch, [left; right]; the left's are the skips.
            let (n, c) = (y.size()[0], y.size()[1] / 2);
            let mut views = Tensor::cat(&[y.narrow(1, 0, c), y.narrow(1, c, c)], 0);
            for conv in enc.by_ref().take(self.siamese) {
                views = lrelu(conv.forward(&views), SLOPE);
                feats.push(views.narrow(0, 0, n));
            }
            let (l, r) = (views.narrow(0, 0, n), views.narrow(0, n, n));
            let costs = lrelu(correlation(&l, &r, self.max_disp), SLOPE);
            y = Tensor::cat(&[lrelu(redir.forward(&l), SLOPE), costs], 1);
        }
        for conv in enc {
            y = lrelu(conv.forward(&y), SLOPE);
            feats.push(y.shallow_clone());
        }
        // Skips for levels 5..1: conv5b, conv4b, conv3b, conv2, conv1.
        let skips = [&feats[7], &feats[5], &feats[3], &feats[1], &feats[0]];
        let mut raw = self.pr6.forward(&y);
        let mut outs = Vec::with_capacity(5);
        for (i, skip) in skips.into_iter().enumerate() {
            let up = lrelu(self.upconv[i].forward(&y), SLOPE);
            let (h, w) = (up.size()[2], up.size()[3]);
            let raw_up = raw.upsample_bilinear2d([h, w], false, None, None);
            y = lrelu(self.iconv[i].forward(&Tensor::cat(&[&up, &raw_up, skip], 1)), SLOPE);
            raw = self.pr[i].forward(&y);
            outs.push(raw.shallow_clone());
        }
        // outs: pr5, pr4, pr3, pr2, pr1; return pr1..pr4 (finest first) through the disparity head.
        let scales = outs[1..].iter().rev().map(|r| (r.to_kind(Kind::Float) * self.eta).clamp(0.0, 1.0)).collect();
        Disparities { scales }
    }
}

/// DispNetC's correlation (FlowNet's, along the rows only, kernel 1): the channel mean of
/// `left(x) * right(x - d)` for d = 0..=max_disp, [N, max_disp + 1, H, W] for features [N, C, H, W].
/// Where x - d falls off the right view the cost is 0.
pub fn correlation(left: &Tensor, right: &Tensor, max_disp: i64) -> Tensor {
    let w = left.size()[3];
    let padded = right.constant_pad_nd([max_disp, 0, 0, 0]);
    let costs: Vec<Tensor> =
        (0..=max_disp).map(|d| (left * padded.narrow(3, max_disp - d, w)).mean_dim(1, true, left.kind())).collect();
    Tensor::cat(&costs, 1)
}
