//! The paper's iterative optimisation (section "Iterative Optimization", Fig. 3). Each iteration takes
//! one batch of cross-spectral pairs and runs four steps, each on its own Adam:
//!   1. D_A, D_B on L_D (LSGAN), fakes detached and drawn through a 50-image history pool;
//!   2. F, G_A, G_B on L_G = lambda_c L_cyc + lambda_r L_rec + lambda_a L_adv, discriminators frozen;
//!   3. the SMN on L_SMN, its inputs and supervision the STN's outputs, detached (STN frozen);
//!   4. F, G_A, G_B on the auxiliary loss, the SMN's disparity detached (SMN frozen).
//!
//! Warm-up iterations run steps 1-2 only. With `train.stn_every = k` above 1, steps 1, 2 and 4 run on
//! every k-th full iteration and step 3 on every one (the paper: k = 1). The STN's inputs are flipped
//! horizontally with probability flip_prob (each image on its own); the SMN's never (a flip breaks the
//! stereo geometry).
//! Where step 4 trains through step 3's translations (`train.aux_translations = "keep"`), it runs
//! before step 3's backward pass on the same values (the same two updates; see
//! `Trainer::steps_smn_aux_kept`), so that no translation graph is alive while the SMN trains.
//! This is the only module that freezes, detaches and steps optimisers.
//!
//! No step reads a value back to the host: loss terms stay on the device as detached scalars in the
//! trainer's pending list, and `Trainer::flush` reads them all back in one transfer (the loop calls it
//! every `train.log_every` iterations and before every checkpoint). The non-finite guard runs there
//! and names the step and the term; a checkpoint is written only after its values passed it.

use crate::adam::Adam;
use crate::checkpoint::{self, TrainState};
use crate::config::{AuxDisparity, Config, LrSchedule, Reuse, SmnInput, Supervision, Translator};
use crate::losses::{self, SmnWeights};
use crate::models::translator::{Dir, GanFake};
use crate::models::{Disparities, Networks};
use crate::pool::ImagePool;
use crate::rng::Rng;
use anyhow::{bail, Result};
use std::collections::HashMap;
use std::path::Path;
use std::time::Instant;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

/// Loss terms of one iteration, by name (detached scalars on the device: reading one back is a host
/// synchronisation, which `Trainer::flush` does once for many iterations), and seconds in each step.
#[derive(Debug, Default)]
pub struct StepReport {
    pub losses: Vec<(&'static str, Tensor)>,
    /// Seconds of steps 1..4 (0 for a step that did not run).
    pub step_s: [f64; 4],
    /// Peak resident memory (MB) during each of steps 1..4, where `sync_timing` asks for it (0 for a
    /// step that did not run or was not measured; step 1 includes the GAN forward pass).
    pub step_peak_mb: [f64; 4],
}

/// The STN's translations for steps 1-2 and the (flipped) inputs they came from: `fake_b` (direction
/// A, A -> B of the VIS view) and `fake_a` (direction B), each with its graph or without one as
/// `train.gan_translations` says (step 2 translates again where there is none).
pub struct GanPass {
    pub a_in: Tensor,
    pub b_in: Tensor,
    pub fake_b: GanFake,
    pub fake_a: GanFake,
}

/// What step 3 leaves for step 4: the disparities and the STN's translations (with their graph when
/// the auxiliary loss is on).
pub struct SmnPass {
    pub disp: Disparities,
    pub fake_nir_l: Option<Tensor>,
    pub fake_vis_r: Option<Tensor>,
}

/// A translator's share of training: the optimisers of steps 1 (D), 2 (G) and 4 (aux, where the
/// auxiliary loss is on) and the two history pools of fakes.
pub struct GanTraining {
    pub opt_d: Adam,
    pub opt_g: Adam,
    pub opt_aux: Option<Adam>,
    pub pool_a: ImagePool,
    pub pool_b: ImagePool,
}

pub struct Trainer {
    pub cfg: Config,
    pub device: Device,
    pub nets: Networks,
    /// Steps 1, 2 and 4's optimisers and the history pools (None without a translator).
    pub gan: Option<GanTraining>,
    pub opt_s: Adam,
    pub rng: Rng,
    pub seed: u64,
    /// Iterations done.
    pub step: u64,
    /// Synchronise CUDA at step boundaries so that step timings are true (for `bench`).
    pub sync_timing: bool,
    /// Loss terms not yet read back: (iteration, term, scalar on the device).
    pub pending: Vec<(u64, &'static str, Tensor)>,
    /// The current batch's true left disparities [N,1,H,W] in pixels (NaN: none), set by the training
    /// loop before each step where `loss.aux_disparity = "truth"`.
    pub truth: Option<Tensor>,
    /// The current batch's left views in NIR [N,3,H,W] in [0, 1], set by the training loop before each
    /// step where `loss.nir_oracle`.
    pub left_nir: Option<Tensor>,
    /// The SMN steps of the budget (iterations after the warm-up), which `train.smn_lr_schedule`
    /// spans; set by the training loop (0: the schedule is off and `smn_lr` stays as it is).
    pub smn_steps: u64,
    /// The factor on the SMN's learning rate (schedule included): halved at each rollback from a dead
    /// SMN (`train.dead_smn_rollbacks`), kept in checkpoints.
    pub smn_lr_scale: f64,
    /// Rollbacks from a dead SMN so far.
    pub rollbacks: u32,
}

/// A loss term as reported: detached, in fp32, still on the device.
fn value(t: &Tensor) -> Tensor {
    t.detach().to_kind(Kind::Float)
}

/// One descent step of `opt` on `loss`; returns the loss as reported (checked for finiteness later,
/// by `Trainer::flush`, before any checkpoint).
fn descend(opt: &mut Adam, loss: &Tensor) -> Tensor {
    opt.minimise(loss);
    value(loss)
}

/// The values of `pending` (step, term, scalar), read back in one transfer; an error naming the first
/// non-finite one.
pub fn read_back(pending: &[(u64, &'static str, Tensor)]) -> Result<Vec<(u64, &'static str, f64)>> {
    if pending.is_empty() {
        return Ok(vec![]);
    }
    let all = Tensor::stack(&pending.iter().map(|p| p.2.reshape([1])).collect::<Vec<_>>(), 0).to_kind(Kind::Double);
    let values = Vec::<f64>::try_from(all.view([-1]).to_device(Device::Cpu))?;
    let out: Vec<_> = pending.iter().zip(values).map(|((step, name, _), v)| (*step, *name, v)).collect();
    if let Some((step, name, v)) = out.iter().find(|p| !p.2.is_finite()) {
        bail!("non-finite loss at step {step}: {name} = {v}; stopping (the last good checkpoint is kept)");
    }
    Ok(out)
}

/// Flips each image of `x` [N,C,H,W] horizontally with probability p.
fn random_flip(x: &Tensor, p: f64, rng: &mut Rng) -> Tensor {
    if p <= 0.0 {
        return x.shallow_clone();
    }
    let n = x.size()[0];
    let flags: Vec<bool> = (0..n).map(|_| rng.uniform() < p).collect();
    if !flags.iter().any(|f| *f) {
        return x.shallow_clone();
    }
    let mask = Tensor::from_slice(&flags).to_device(x.device()).view([n, 1, 1, 1]);
    x.flip([3]).where_self(&mask, x)
}

/// `loss.nir_fit`: the left view's NIR fitted per image through the SMN's finest left disparity
/// (`colour_fit`), as many channels as `b`; images in [0, 1].
fn nir_fit(a: &Tensor, b: &Tensor, fb: Option<&Tensor>, disp: &Disparities, tile: i64) -> Tensor {
    let (h, w) = (a.size()[2], a.size()[3]);
    let d = disp.left(0).detach().upsample_bilinear2d([h, w], false, None, None) * w as f64;
    let fit = crate::colour_fit::nir_through_disparity(a, b, fb, &d, tile);
    fit.expand([-1, b.size()[1], -1, -1], false).contiguous()
}

/// [-1, 1] -> [0, 1].
pub fn to_unit(x: &Tensor) -> Tensor {
    (x + 1.0) * 0.5
}

impl Trainer {
    /// Builds the networks (seeded) and one Adam per step; `cfg`'s `auto` translations resolved
    /// (`Config::resolved`).
    pub fn new(cfg: &Config, device: Device, seed: u64) -> Self {
        tch::manual_seed(seed as i64);
        let nets = Networks::new(cfg, device);
        let t = &cfg.train;
        let gan = (t.gan_beta1, t.gan_beta2);
        let gan_training = nets.gan.as_ref().map(|_| GanTraining {
            opt_d: Adam::new("d", &nets.disc_vs, t.lr, gan, t.adam_eps),
            opt_g: Adam::new("g", &nets.stn_vs, t.lr, gan, t.adam_eps),
            opt_aux: cfg.loss.aux.then(|| Adam::new("aux", &nets.stn_vs, t.lr, gan, t.adam_eps)),
            pool_a: ImagePool::new(cfg.loss.pool_size),
            pool_b: ImagePool::new(cfg.loss.pool_size),
        });
        let smn_lr = Self::smn_lr_of(cfg);
        let opt_s = Adam::new("s", &nets.smn_vs, smn_lr, (t.smn_beta1, t.smn_beta2), t.adam_eps);
        Trainer {
            // `auto` translations resolved here, by the training input's size.
            cfg: cfg.resolved(),
            device,
            nets,
            gan: gan_training,
            opt_s,
            rng: Rng::derive(seed, &[0x7A1A]),
            seed,
            step: 0,
            sync_timing: false,
            pending: vec![],
            truth: None,
            left_nir: None,
            smn_steps: 0,
            smn_lr_scale: 1.0,
            rollbacks: 0,
        }
    }

    /// The SMN's learning rate before any schedule: `train.smn_lr`, or `train.lr` where that is 0.
    fn smn_lr_of(cfg: &Config) -> f64 {
        if cfg.train.smn_lr > 0.0 {
            cfg.train.smn_lr
        } else {
            cfg.train.lr
        }
    }

    /// The SMN's learning rate before the schedule, with the rollbacks' factor.
    fn base_smn_lr(&self) -> f64 {
        Self::smn_lr_of(&self.cfg) * self.smn_lr_scale
    }

    /// Sets the factor on the SMN's learning rate (the schedule applies it from the next SMN step; a
    /// constant rate takes it now).
    pub fn set_smn_lr_scale(&mut self, scale: f64) {
        self.smn_lr_scale = scale;
        if self.cfg.train.smn_lr_schedule != LrSchedule::Cosine || self.smn_steps == 0 {
            self.opt_s.lr = self.base_smn_lr();
        }
    }

    /// The optimisers this config has, in step order (d, g, s, aux).
    fn optimisers(&mut self) -> Vec<&mut Adam> {
        let (mut v, mut aux): (Vec<&mut Adam>, Vec<&mut Adam>) = (vec![], vec![]);
        if let Some(g) = self.gan.as_mut() {
            v.extend([&mut g.opt_d, &mut g.opt_g]);
            aux.extend(g.opt_aux.as_mut());
        }
        v.push(&mut self.opt_s);
        v.extend(aux);
        v
    }

    fn optimisers_ref(&self) -> Vec<&Adam> {
        let g = self.gan.as_ref();
        let (d, gen, aux) = (g.map(|g| &g.opt_d), g.map(|g| &g.opt_g), g.and_then(|g| g.opt_aux.as_ref()));
        [d, gen, Some(&self.opt_s), aux].into_iter().flatten().collect()
    }

    /// Whether step 4 runs.
    fn has_aux(&self) -> bool {
        self.gan.as_ref().is_some_and(|g| g.opt_aux.is_some())
    }

    /// The start of a step's timing (and, under `sync_timing`, of its peak memory).
    fn lap_start(&self) -> Instant {
        crate::device::trim_heap();
        if self.sync_timing {
            crate::device::reset_peak_rss();
        }
        Instant::now()
    }

    /// Seconds since `t0`, and under `sync_timing` (the device synchronised first) the peak resident
    /// memory since then in MB; restarts both.
    fn lap(&self, t0: &mut Instant) -> (f64, f64) {
        let mut peak = 0.0;
        if self.sync_timing {
            if let Device::Cuda(i) = self.device {
                tch::Cuda::synchronize(i as i64);
            }
            peak = crate::device::peak_rss_mb();
        }
        let s = t0.elapsed().as_secs_f64();
        *t0 = self.lap_start();
        (s, peak)
    }

    /// The SMN's input for left VIS `a` and right NIR `b` (both [-1, 1], 3 channels), given the
    /// STN's translations (detached there: no gradient flows from the SMN into the STN).
    pub fn smn_input(
        &self,
        a: &Tensor,
        b: &Tensor,
        fake_nir_l: Option<&Tensor>,
        fake_vis_r: Option<&Tensor>,
    ) -> Tensor {
        let translations = match self.cfg.model.smn_input {
            SmnInput::Ori => None,
            SmnInput::Concat => fake_nir_l.zip(fake_vis_r),
        };
        crate::models::smn_input_of(a, b, translations)
    }

    /// Whether this full iteration runs the translator's steps (`train.stn_every`): the SMN's steps
    /// so far are a multiple of it (so `--resume`, which restores the SMN's Adam, keeps the rhythm).
    fn stn_turn(&self) -> bool {
        self.opt_s.t.is_multiple_of(self.cfg.train.stn_every.max(1))
    }

    /// Whether the SMN part of this config needs the STN's translations.
    fn needs_translations(&self) -> bool {
        self.nets.gan.is_some()
            && (self.cfg.model.smn_input == SmnInput::Concat
                || self.cfg.loss.supervision != Supervision::Cross
                || self.cfg.loss.aux)
    }

    /// One iteration on a batch: left VIS, right NIR, [N,3,H,W] in [-1, 1], on the trainer's device.
    /// Warm-up iterations run steps 1-2 only (a config without a translator has no warm-up).
    /// Its loss terms join `pending` (read back by `flush`); the report keeps them too.
    pub fn train_step(&mut self, a: &Tensor, b: &Tensor, warmup: bool) -> Result<StepReport> {
        let mut rep = StepReport::default();
        let mut t0 = self.lap_start();
        let stn_turn = warmup || self.stn_turn();
        let gan = if stn_turn { self.gan_forward(a, b) } else { None };
        if let Some(pass) = &gan {
            self.step_discriminators(pass, &mut rep)?;
            (rep.step_s[0], rep.step_peak_mb[0]) = self.lap(&mut t0);
            self.step_translators(pass, &mut rep)?;
            (rep.step_s[1], rep.step_peak_mb[1]) = self.lap(&mut t0);
        }
        if self.gan.is_none() || !warmup {
            if self.has_aux() && stn_turn && self.cfg.train.aux_translations == Reuse::Keep {
                let [s3, s4] = self.steps_smn_aux_kept(a, b, &mut rep)?;
                ((rep.step_s[2], rep.step_peak_mb[2]), (rep.step_s[3], rep.step_peak_mb[3])) = (s3, s4);
            } else {
                let smn = self.step_smn(a, b, &mut rep)?;
                (rep.step_s[2], rep.step_peak_mb[2]) = self.lap(&mut t0);
                if self.has_aux() && stn_turn {
                    self.step_aux(a, b, &smn, &mut rep)?;
                    (rep.step_s[3], rep.step_peak_mb[3]) = self.lap(&mut t0);
                }
            }
        }
        let step = self.step;
        self.pending.extend(rep.losses.iter().map(|(k, v)| (step, *k, v.shallow_clone())));
        self.step += 1;
        Ok(rep)
    }

    /// Reads the pending loss terms back (one host synchronisation) and clears them: each term's value
    /// at the last iteration that had it (with `train.stn_every` above 1 the translator's terms are
    /// not in every iteration), in the order of their first appearance; or an error naming the
    /// iteration and term of the first non-finite one.
    pub fn flush(&mut self) -> Result<Vec<(&'static str, f64)>> {
        let values = read_back(&std::mem::take(&mut self.pending))?;
        let mut latest: Vec<(&'static str, f64)> = vec![];
        for (_, k, v) in values {
            match latest.iter_mut().find(|(name, _)| *name == k) {
                Some(slot) => slot.1 = v,
                None => latest.push((k, v)),
            }
        }
        Ok(latest)
    }

    /// The STN's translations for the GAN steps, on randomly flipped inputs (None without an STN);
    /// step 2 builds the cycles and reconstructions.
    pub fn gan_forward(&mut self, a: &Tensor, b: &Tensor) -> Option<GanPass> {
        let stn = self.nets.stn()?;
        let p = self.cfg.train.flip_prob;
        let a_in = random_flip(a, p, &mut self.rng);
        let b_in = random_flip(b, p, &mut self.rng);
        let reuse = self.cfg.train.gan_translations;
        let fake = |x: &Tensor, dir: Dir| {
            if reuse.keeps(dir == Dir::B) {
                stn.gan_fake(x, dir)
            } else {
                tch::no_grad(|| stn.gan_fake(x, dir))
            }
        };
        let (fake_b, fake_a) = (fake(&a_in, Dir::A), fake(&b_in, Dir::B));
        Some(GanPass { a_in, b_in, fake_b, fake_a })
    }

    /// Step 1: D_A, D_B on L_D, the fakes detached and drawn through the history pools.
    pub fn step_discriminators(&mut self, pass: &GanPass, rep: &mut StepReport) -> Result<()> {
        let (Some(nets), Some(t)) = (self.nets.gan.as_ref(), self.gan.as_mut()) else {
            bail!("step 1 needs a translator and its discriminators")
        };
        let (d_a, d_b) = (&nets.d_a, &nets.d_b);
        let pooled_a = t.pool_a.query(&pass.fake_a.fake.detach(), &mut self.rng);
        let pooled_b = t.pool_b.query(&pass.fake_b.fake.detach(), &mut self.rng);
        // Real and fake through each discriminator in one batch (instance norm is per image).
        let n = pass.a_in.size()[0];
        let scores = |d: &crate::models::PatchGan, real: &Tensor, fake: &Tensor| {
            let s = d.forward(&Tensor::cat(&[real, fake], 0));
            losses::lsgan_d(&s.narrow(0, 0, n), &s.narrow(0, n, fake.size()[0]))
        };
        let loss_d_a = scores(d_a, &pass.a_in, &pooled_a);
        let loss_d_b = scores(d_b, &pass.b_in, &pooled_b);
        let loss = (loss_d_a + loss_d_b) * self.cfg.loss.lambda_d;
        let v = descend(&mut t.opt_d, &loss);
        rep.losses.push(("d", v));
        Ok(())
    }

    /// Step 2: F, G_A, G_B on L_G = lambda_c L_cyc + lambda_r L_rec + lambda_a L_adv, D frozen. L_G
    /// is a sum over the two directions, which share no graph: each direction's terms are
    /// differentiated and its graph freed before the other's is built, and one update takes the sum
    /// of the two gradients (the same gradient as L_G's). Within a direction the graph is cut at the
    /// fake: the terms downstream of it (the adversarial term and the cycle) are built on the fake as
    /// a leaf and differentiated first, which frees their graph and gives the gradient at the fake;
    /// the fake's own graph then takes that gradient in (as the linear term <fake, gradient>) with the
    /// reconstruction's. So the cycle's graph and the reconstruction's are never alive at once; under
    /// `train.gan_translations = "recompute"` neither is the other direction's translation, and a
    /// translation the GAN forward made without a graph is made again with one after its direction's
    /// downstream graph is freed (under `recompute_both`, both: the translation's graph and the
    /// cycle's are never alive at once either).
    pub fn step_translators(&mut self, pass: &GanPass, rep: &mut StepReport) -> Result<()> {
        let l = &self.cfg.loss;
        let (Some(nets), Some(t)) = (self.nets.gan.as_ref(), self.gan.as_mut()) else {
            bail!("step 2 needs a translator and its discriminators")
        };
        let stn = &nets.stn;
        self.nets.disc_vs.freeze();
        let mut grads = None;
        let mut terms: Vec<Vec<(&'static str, Tensor)>> = vec![];
        for dir in [Dir::A, Dir::B] {
            // Direction A: fake NIR judged by D_B, the cycle A -> B -> A and A's reconstruction.
            let (d, real, fake) = match dir {
                Dir::A => (&nets.d_b, &pass.a_in, &pass.fake_b),
                Dir::B => (&nets.d_a, &pass.b_in, &pass.fake_a),
            };
            let leaf = fake.fake_c.detach().set_requires_grad(true);
            let adv = losses::lsgan_g(&d.forward(&leaf.to_kind(Kind::Float)));
            let cyc = losses::l1(&stn.cycle_back(&leaf, dir), real);
            let downstream = &adv * l.lambda_a + &cyc * l.lambda_c;
            let (g, at_fake) = t.opt_g.gradients_and_at(&downstream, Some(&leaf), grads);
            let at_fake = at_fake.expect("the adversarial term reaches the fake");
            // The translation's own graph: kept from the GAN forward, or made again now that the
            // downstream graph is freed (`train.gan_translations`).
            let recomputed;
            let fake = if fake.fake_c.requires_grad() {
                fake
            } else {
                recomputed = stn.gan_fake(real, dir);
                &recomputed
            };
            let mut upstream = (&fake.fake_c * &at_fake).sum(fake.fake_c.kind());
            let mut parts = vec![("g_adv", value(&adv)), ("g_cyc", value(&cyc))];
            let mut total = downstream.detach().copy(); // the terms as reported (written in place below)
            if let Some(rec) = stn.reconstruction(fake, dir) {
                let rec = losses::l1(&rec, real);
                upstream += &rec * l.lambda_r;
                total += rec.detach() * l.lambda_r;
                parts.push(("g_rec", value(&rec)));
            }
            parts.push(("g", value(&total)));
            grads = Some(t.opt_g.gradients(&upstream, Some(g)));
            terms.push(parts);
        }
        t.opt_g.step(grads.expect("two directions"));
        self.nets.disc_vs.unfreeze();
        // Both directions report the same terms in the same order: each term is their sum.
        let (a, b) = (terms.remove(0), terms.remove(0));
        rep.losses.extend(a.into_iter().zip(b).map(|((k, x), (_, y))| (k, x + y)));
        Ok(())
    }

    /// Step 3: the SMN on L_SMN, its inputs and supervision the STN's translations of the unflipped
    /// views, detached (no gradient reaches the STN). With the auxiliary loss on and
    /// `train.aux_translations = "keep"` the translations keep their graph for step 4 (`step_aux`),
    /// in the paper's order; `train_step` runs that case as `steps_smn_aux_kept`.
    pub fn step_smn(&mut self, a: &Tensor, b: &Tensor, rep: &mut StepReport) -> Result<SmnPass> {
        let keep = self.has_aux() && self.stn_turn() && self.cfg.train.aux_translations == Reuse::Keep;
        let (fake_nir_l, fake_vis_r) = self.smn_translations(a, b, keep);
        self.step_smn_on(a, b, fake_nir_l, fake_vis_r, rep)
    }

    /// The STN's translations of the unflipped views where the SMN part needs them (None, None
    /// otherwise), with a graph where `graph` (step 4 trains through them; the STN's weights do not
    /// change in step 3) and without one otherwise.
    fn smn_translations(&self, a: &Tensor, b: &Tensor, graph: bool) -> (Option<Tensor>, Option<Tensor>) {
        match self.nets.stn().filter(|_| self.needs_translations()) {
            Some(stn) => {
                let run = || stn.translate_both(a, b);
                let (fb, fa) = if graph { run() } else { tch::no_grad(run) };
                (Some(fb), Some(fa))
            }
            None => (None, None),
        }
    }

    /// Steps 3 and 4 where step 4 trains through step 3's translations (the auxiliary loss on,
    /// `train.aux_translations = "keep"`), step 4 first. Step 4 needs the translations with their
    /// graph and the disparities of step 3's forward pass, from before the SMN's update, so the SMN
    /// makes them here without a graph, step 4 updates the STN (freeing the translation graph), and
    /// step 3 then runs its forward pass again with a graph on the same (detached) translations: the
    /// same two updates as in the paper's order, for one more SMN forward pass without a graph, and
    /// no translation graph alive while the SMN trains. Returns the seconds and peak of (step 3, step
    /// 4); step 4's include the translation pass.
    fn steps_smn_aux_kept(&mut self, a: &Tensor, b: &Tensor, rep: &mut StepReport) -> Result<[(f64, f64); 2]> {
        let mut t0 = self.lap_start();
        let (fake_nir_l, fake_vis_r) = self.smn_translations(a, b, true);
        let x = self.smn_input(a, b, fake_nir_l.as_ref(), fake_vis_r.as_ref());
        let disp = tch::no_grad(|| self.nets.smn.forward(&x));
        let smn = SmnPass { disp, fake_nir_l, fake_vis_r };
        // Step 4's terms are reported after step 3's, as in the paper's order.
        let mut rep4 = StepReport::default();
        self.aux_step(a, b, &smn, self.opt_s.t + 1, &mut rep4)?;
        let aux = self.lap(&mut t0);
        let detached = |t: &Option<Tensor>| t.as_ref().map(|t| t.detach());
        let (fake_nir_l, fake_vis_r) = (detached(&smn.fake_nir_l), detached(&smn.fake_vis_r));
        drop(smn);
        self.step_smn_on(a, b, fake_nir_l, fake_vis_r, rep)?;
        rep.losses.append(&mut rep4.losses);
        Ok([self.lap(&mut t0), aux])
    }

    /// Step 3 on the given translations (see `step_smn`).
    fn step_smn_on(
        &mut self,
        a: &Tensor,
        b: &Tensor,
        fake_nir_l: Option<Tensor>,
        fake_vis_r: Option<Tensor>,
        rep: &mut StepReport,
    ) -> Result<SmnPass> {
        let x = self.smn_input(a, b, fake_nir_l.as_ref(), fake_vis_r.as_ref());
        let disp = self.nets.smn.forward(&x);
        let (sup_l, sup_r) = self.supervision(a, b, fake_nir_l.as_ref(), fake_vis_r.as_ref(), &disp)?;
        let sl = losses::smn_loss(&disp, &sup_l, &sup_r, &SmnWeights::from(&self.cfg.loss));
        if self.cfg.train.smn_lr_schedule == LrSchedule::Cosine && self.smn_steps > 0 {
            self.opt_s.lr = crate::adam::cosine_lr(self.base_smn_lr(), self.opt_s.t, self.smn_steps);
        }
        let v = descend(&mut self.opt_s, &sl.total);
        rep.losses.extend([
            ("smn", v),
            ("smn_ap", value(&sl.ap)),
            ("smn_ds", value(&sl.ds)),
            ("smn_lr", value(&sl.lr)),
            ("smn_clamped", disp.clamped_share()),
        ]);
        Ok(SmnPass { disp, fake_nir_l, fake_vis_r })
    }

    /// Step 4: F, G_A, G_B on the auxiliary loss, the SMN's finest disparity detached (SMN frozen).
    pub fn step_aux(&mut self, a: &Tensor, b: &Tensor, smn: &SmnPass, rep: &mut StepReport) -> Result<()> {
        self.aux_step(a, b, smn, self.opt_s.t, rep)
    }

    /// Step 4 with the auxiliary loss's ramp at the SMN's step count `smn_t` (the count after step 3's
    /// update, whichever of the two runs first).
    fn aux_step(&mut self, a: &Tensor, b: &Tensor, smn: &SmnPass, smn_t: u64, rep: &mut StepReport) -> Result<()> {
        let (h, w) = (a.size()[2], a.size()[3]);
        let px = |d: Tensor| d.detach().upsample_bilinear2d([h, w], false, None, None) * w as f64;
        let (d_l, d_r) = match (self.cfg.loss.aux_disparity, &self.truth) {
            (AuxDisparity::Smn, _) => (px(smn.disp.left(0)), px(smn.disp.right(0))),
            (AuxDisparity::Truth, Some(t)) => (t.shallow_clone(), right_of_left(t)),
            (AuxDisparity::Truth, None) => bail!("loss.aux_disparity = \"truth\": this batch has no true disparities"),
        };
        let (alpha, lowpass) =
            (self.cfg.loss.alpha_aux * aux_ramp(smn_t, self.cfg.loss.aux_ramp), self.cfg.loss.aux_lowpass);
        let Some(opt) = self.gan.as_mut().and_then(|g| g.opt_aux.as_mut()) else {
            bail!("step 4 needs the auxiliary loss's optimiser (loss.aux)")
        };
        let v = match (self.cfg.train.aux_translations, self.nets.stn(), &smn.fake_nir_l, &smn.fake_vis_r) {
            // `recompute`: the same translations again, this time with a graph (the weights are step
            // 3's), one view at a time: the loss is a sum of one term per view, so each view's
            // translation graph is made, differentiated and freed before the other's is built, and
            // one update takes the sum of the two gradients.
            (Reuse::Recompute, Some(stn), _, _) => {
                let left = losses::aux_term(&stn.to_b(a), b, &d_l, -1.0, lowpass) * alpha;
                let grads = opt.gradients(&left, None);
                let right = losses::aux_term(&stn.to_a(b), a, &d_r, 1.0, lowpass) * alpha;
                opt.step(opt.gradients(&right, Some(grads)));
                value(&(left.detach() + right.detach()))
            }
            // `keep`: step 3's translations and their graph.
            (Reuse::Keep, _, Some(fb), Some(fa)) => {
                descend(opt, &losses::aux_loss(fb, b, fa, a, &d_l, &d_r, alpha, lowpass))
            }
            _ => bail!("step 4 needs the STN's translations"),
        };
        rep.losses.push(("aux", v));
        Ok(())
    }

    /// The images the SMN's appearance term compares, in [0, 1] (config `loss.supervision`). With
    /// `loss.nir_fit` the left image of the NIR pair (the fake NIR, or the VIS itself for `cross`) is
    /// the per-image colour map fitted through `disp` (`colour_fit`).
    fn supervision(
        &self,
        a: &Tensor,
        b: &Tensor,
        fb: Option<&Tensor>,
        fa: Option<&Tensor>,
        disp: &Disparities,
    ) -> Result<(Tensor, Tensor)> {
        let sup = self.cfg.loss.supervision;
        let (a, b) = (to_unit(a), to_unit(b));
        let (fb, fa) = (fb.map(|t| to_unit(&t.detach())), fa.map(|t| to_unit(&t.detach())));
        let nir_l = |fb: Option<&Tensor>, default: &Tensor| -> Result<Tensor> {
            Ok(if self.cfg.loss.nir_oracle {
                match &self.left_nir {
                    Some(n) => n.shallow_clone(),
                    None => bail!("loss.nir_oracle: this batch has no left NIR renderings"),
                }
            } else if self.cfg.loss.nir_fit {
                nir_fit(&a, &b, fb.filter(|_| self.cfg.loss.nir_fit_fake), disp, self.cfg.loss.nir_fit_tile)
            } else {
                default.shallow_clone()
            })
        };
        Ok(match (sup, fb.as_ref().zip(fa.as_ref())) {
            (Supervision::Cross, _) => (nir_l(None, &a)?, b),
            (Supervision::Nir, Some((fb, _))) => (nir_l(Some(fb), fb)?, b),
            (Supervision::Vis, Some((_, fa))) => (a, fa.shallow_clone()),
            (Supervision::Both, Some((fb, fa))) => {
                (Tensor::cat(&[&a, &nir_l(Some(fb), fb)?], 1), Tensor::cat(&[fa, &b], 1))
            }
            (s, None) => bail!("loss.supervision = {s:?} needs the STN's translations (model.translator is none)"),
        })
    }

    /// Forward pass for inference: the SMN's disparities for a batch, no graph.
    pub fn predict(&self, a: &Tensor, b: &Tensor) -> Disparities {
        predict(&self.nets, &self.cfg, a, b)
    }

    pub fn state(&self, epoch: u64) -> TrainState {
        let mut steps = HashMap::new();
        for o in self.optimisers_ref() {
            steps.insert(o.name.clone(), o.t);
        }
        TrainState {
            step: self.step,
            epoch,
            seed: self.seed,
            data_position: self.step,
            rng_state: self.rng.state,
            optim_steps: steps,
            smn_lr_scale: self.smn_lr_scale,
            rollbacks: self.rollbacks,
            xstereo_version: env!("CARGO_PKG_VERSION").to_string(),
            libtorch: crate::device::LIBTORCH_VERSION.to_string(),
        }
    }

    /// Writes a checkpoint, after the pending loss terms passed the non-finite guard (a run that went
    /// non-finite keeps its last good checkpoint).
    pub fn save(&mut self, run: &Path, epoch: u64) -> Result<std::path::PathBuf> {
        read_back(&self.pending)?;
        let mut optim = vec![];
        for o in self.optimisers_ref() {
            optim.extend(o.state());
        }
        let mut pool = vec![];
        for (name, p) in self.gan.iter().flat_map(|g| [("a", &g.pool_a), ("b", &g.pool_b)]) {
            for (i, t) in p.images.iter().enumerate() {
                pool.push((format!("pool_{name}.{i:04}"), t.shallow_clone()));
            }
        }
        let state = self.state(epoch);
        let extra = checkpoint::Extra { state: &state, config: &self.cfg, optim, pool };
        checkpoint::save(run, &self.nets, &extra, self.cfg.train.keep_checkpoints)
    }

    /// Restores networks, optimisers, pools, RNG and step from a checkpoint folder.
    pub fn restore(&mut self, ckpt: &Path) -> Result<TrainState> {
        let state = checkpoint::read_state(ckpt)?;
        checkpoint::load_networks(&self.nets, ckpt)?;
        let optim = checkpoint::read_tensors(&ckpt.join(checkpoint::OPTIM_FILE))?;
        for o in self.optimisers() {
            let t = *state.optim_steps.get(&o.name).unwrap_or(&0);
            o.load_state(&optim, t).map_err(|e| e.context(format!("checkpoint {}", ckpt.display())))?;
        }
        let pools = checkpoint::read_tensors(&ckpt.join(checkpoint::POOL_FILE))?;
        let device = self.device;
        for (name, pool) in self.gan.iter_mut().flat_map(|g| [("a", &mut g.pool_a), ("b", &mut g.pool_b)]) {
            let mut keys: Vec<&String> = pools.keys().filter(|k| k.starts_with(&format!("pool_{name}."))).collect();
            keys.sort();
            pool.images = keys.into_iter().map(|k| pools[k].to_device(device)).collect();
        }
        self.rng.state = state.rng_state;
        self.step = state.step;
        self.rollbacks = state.rollbacks;
        self.set_smn_lr_scale(state.smn_lr_scale);
        Ok(state)
    }
}

/// The SMN's disparities for left VIS `a` and right NIR `b` ([N,3,H,W] in [-1, 1]), without gradients.
pub fn predict(nets: &Networks, cfg: &Config, a: &Tensor, b: &Tensor) -> Disparities {
    nets.predict(cfg.model.smn_input, a, b)
}

/// The right view's disparity from the left view's, d_r(x) = d_l(x + d_r(x)), by two fixed-point steps
/// from d_l (exact away from depth edges; NaN where the sample falls outside the left view).
pub fn right_of_left(d_l: &Tensor) -> Tensor {
    let (d1, in1) = crate::warp::warp(d_l, &d_l.nan_to_num(0.0, 0.0, 0.0), 1.0);
    let (d2, in2) = crate::warp::warp(d_l, &d1.nan_to_num(0.0, 0.0, 0.0), 1.0);
    let inside = (in1 * in2).ge(0.5).logical_and(&d1.isfinite());
    d2.where_self(&inside, &Tensor::full([], f64::NAN, (Kind::Float, d_l.device())))
}

/// The factor on alpha_aux after `full` full iterations (SMN steps, this one included): rising
/// linearly to 1 over `ramp` of them (`loss.aux_ramp`; 0: 1 from the start, as the paper).
pub fn aux_ramp(full: u64, ramp: u64) -> f64 {
    if ramp == 0 {
        1.0
    } else {
        (full as f64 / ramp as f64).min(1.0)
    }
}

/// Iterations in all and in warm-up, for a dataset of `len` pairs (config `train`).
pub fn budget(cfg: &Config, len: usize) -> (u64, u64) {
    let t = &cfg.train;
    if t.iterations > 0 {
        let warm = if cfg.model.translator == Translator::None { 0 } else { t.warmup_iterations };
        return (t.iterations, warm);
    }
    let per_epoch = crate::data::loader::batches_per_epoch(len, t.batch);
    let warm_epochs = if cfg.model.translator == Translator::None { 0 } else { t.warmup_epochs as u64 };
    ((warm_epochs + t.epochs as u64) * per_epoch, warm_epochs * per_epoch)
}

/// Disparity in pixels of a `w`-wide image from the finest prediction (fraction of width), [N,1,h,w].
pub fn finest_pixels(disp: &Disparities, h: i64, w: i64) -> Tensor {
    disp.left(0).upsample_bilinear2d([h, w], false, None, None).to_kind(Kind::Float) * w as f64
}
