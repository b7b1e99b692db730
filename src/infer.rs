//! Inference (paper, "Training and Testing"): reload a checkpoint folder (its resolved config says
//! which networks and sizes), resize a pair to the network size, run the translator where the variant
//! needs it and the SMN without gradients, upsample the finest left disparity bilinearly to the input
//! image's size and convert it to pixels of that image.

use crate::checkpoint;
use crate::config::{Config, Precision};
use crate::data::RawPair;
use crate::io::{Image, Pfm};
use crate::models::Networks;
use anyhow::{bail, Result};
use std::path::{Path, PathBuf};
use tch::{Device, Tensor};

pub struct Model {
    pub cfg: Config,
    pub nets: Networks,
    pub device: Device,
    pub checkpoint: PathBuf,
}

impl Model {
    /// Loads `dir`: a checkpoint folder, or a run folder (its newest checkpoint). The model computes in
    /// fp32 whatever precision trained it (`set_precision` asks for another).
    pub fn load(dir: &Path, device: Device) -> Result<Model> {
        let ckpt = checkpoint::resolve(dir)?;
        let mut cfg = checkpoint::read_config(&ckpt)?;
        cfg.train.precision = Precision::Fp32;
        crate::device::tune_for(device);
        let nets = Networks::new(&cfg, device);
        checkpoint::load_networks(&nets, &ckpt)?;
        Ok(Model { cfg, nets, device, checkpoint: ckpt })
    }

    /// The kind the networks compute in (`infer --precision`); the weights stay as loaded.
    pub fn set_precision(&mut self, p: Precision) {
        self.cfg.train.precision = p;
        self.nets.set_precision(p);
    }

    /// Size the networks run at (data.width x data.height; the SMN is fully convolutional).
    pub fn run_size(&self) -> (usize, usize) {
        (self.cfg.data.width as usize, self.cfg.data.height as usize)
    }

    /// Left disparity in pixels of the input image, at the input's size.
    pub fn disparity(&self, left: &Image, right: &Image) -> Result<Pfm> {
        disparity(&self.nets, &self.cfg, self.device, left, right)
    }

    /// Left and right disparities in pixels of the input image (the right one for the confidence).
    pub fn disparity_lr(&self, left: &Image, right: &Image) -> Result<(Pfm, Pfm)> {
        disparity_lr(&self.nets, &self.cfg, self.device, left, right)
    }

    pub fn disparity_pair(&self, p: &RawPair) -> Result<Pfm> {
        self.disparity_pair_filled(p, None)
    }

    /// The left disparity of a pair, with occlusion filling at `lr_fill` px where it is given
    /// (`outputs::lr_fill`).
    pub fn disparity_pair_filled(&self, p: &RawPair, lr_fill: Option<f64>) -> Result<Pfm> {
        let (d_l, d_r) = self
            .disparity_lr(&p.left, &p.right)
            .map_err(|e| e.context(format!("pair {} / {}", p.left_path.display(), p.right_path.display())))?;
        Ok(match lr_fill {
            Some(px) => crate::outputs::lr_fill(&d_l, &d_r, px),
            None => d_l,
        })
    }
}

/// The smallest image side `infer` accepts: below it a pair carries too little to match (a 1x1 pair would
/// be resampled to the networks' size and give a map of one value).
pub const MIN_SIDE: usize = 16;

/// Left disparity of a pair in pixels of the input image, at the input's size, from networks `nets`
/// trained under `cfg` (the model of a checkpoint, or the trainer's during validation).
pub fn disparity(nets: &Networks, cfg: &Config, device: Device, left: &Image, right: &Image) -> Result<Pfm> {
    Ok(disparity_lr(nets, cfg, device, left, right)?.0)
}

/// The left and the right disparity (channel 1 of the SMN's finest prediction), both in pixels of the
/// input image and at its size.
pub fn disparity_lr(nets: &Networks, cfg: &Config, device: Device, left: &Image, right: &Image) -> Result<(Pfm, Pfm)> {
    if (left.w, left.h) != (right.w, right.h) {
        bail!("left is {}x{} but right is {}x{}", left.w, left.h, right.w, right.h);
    }
    for (name, img) in [("left", left), ("right", right)] {
        if img.c != 1 && img.c != 3 {
            bail!("{name} image has {} channels (expected 1 or 3)", img.c);
        }
        if img.w.min(img.h) < MIN_SIDE {
            bail!(
                "{name} image is {}x{}: too small to match (at least {MIN_SIDE} pixels a side; the networks see it \
                 resampled to {}x{})",
                img.w,
                img.h,
                cfg.data.width,
                cfg.data.height
            );
        }
    }
    let (a, b) = (network_input(left, cfg, device), network_input(right, cfg, device));
    let w = cfg.data.width as usize;
    let disp = nets.predict(cfg.model.smn_input, &a, &b);
    // The SMN predicts a fraction of the width of the tensors it was trained on (the crop, if any).
    let train_w = cfg.input_size().0 as f64;
    let px = |d: Tensor| -> Result<Pfm> {
        let t = tch::no_grad(|| {
            d.upsample_bilinear2d([left.h as i64, left.w as i64], false, None, None)
                * (train_w * left.w as f64 / w as f64)
        });
        Ok(Pfm::grey(left.w, left.h, Image::from_tensor(&t.squeeze_dim(0))?.data))
    };
    Ok((px(disp.left(0))?, px(disp.right(0))?))
}

/// An image as the networks see it: 3 channels, resized to `data.width` x `data.height`, in [-1, 1],
/// [1, 3, H, W] on `device`.
fn network_input(img: &Image, cfg: &Config, device: Device) -> Tensor {
    img.to_rgb().resize(cfg.data.width as usize, cfg.data.height as usize).to_tensor().to_device(device) * 2.0 - 1.0
}

/// The fake NIR G_B(F(I)) of a VIS image, at the image's size, in [0, 1] (one channel), run at the
/// networks' input size: what the translation score compares against the real NIR.
pub fn fake_nir(nets: &Networks, cfg: &Config, device: Device, vis: &Image) -> Result<Option<Image>> {
    let Some(stn) = nets.stn() else {
        return Ok(None);
    };
    let a = network_input(vis, cfg, device);
    let fb = tch::no_grad(|| ((stn.to_b(&a) + 1.0) * 0.5).mean_dim(1, false, tch::Kind::Float));
    let img = Image::from_tensor(&fb)?;
    Ok(Some(img.resize(vis.w, vis.h)))
}
