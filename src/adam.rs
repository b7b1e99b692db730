//! Adam (Kingma & Ba 2015) over the variables of one VarStore, with its moments as tensors that a
//! checkpoint saves and restores (tch's own optimisers cannot save their state, and the paper's
//! training needs four of them: steps 1-4 each own one).

use anyhow::{bail, Result};
use std::collections::HashMap;
use tch::{nn, Device, Kind, Tensor};

pub struct Adam {
    pub name: String,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken (for the bias corrections).
    pub t: u64,
    params: Vec<(String, Tensor)>,
    /// Offset of each parameter in the flat moment vectors.
    offsets: Vec<i64>,
    /// First and second moments of all parameters, each one flat vector: an update is a few
    /// whole-vector operations instead of a dozen small ones per parameter.
    m: Tensor,
    v: Tensor,
}

impl Adam {
    pub fn new(name: &str, vs: &nn::VarStore, lr: f64, betas: (f64, f64), eps: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let mut offsets = Vec::with_capacity(params.len());
        let mut total = 0;
        for (_, p) in &params {
            offsets.push(total);
            total += p.numel() as i64;
        }
        let (kind, device) = params.first().map(|(_, p)| (p.kind(), p.device())).unwrap_or((Kind::Float, Device::Cpu));
        let m = Tensor::zeros([total], (kind, device));
        let v = Tensor::zeros([total], (kind, device));
        Adam { name: name.to_string(), lr, beta1: betas.0, beta2: betas.1, eps, t: 0, params, offsets, m, v }
    }

    /// One descent step on `loss`: the gradients of this optimiser's parameters come straight from
    /// the autograd engine (nothing accumulates in the parameters' `.grad`, so there is nothing to
    /// zero before the next step), then one update.
    pub fn minimise(&mut self, loss: &Tensor) {
        let grads = self.gradients(loss, None);
        self.step(grads);
    }

    /// The gradients of `loss` for this optimiser's parameters (its graph freed), added to `acc`'s
    /// where given: a loss taken in parts, each part's graph freed by its own backward pass before the
    /// next part is built, then one `step` on the sum.
    pub fn gradients(&self, loss: &Tensor, acc: Option<Vec<Tensor>>) -> Vec<Tensor> {
        self.gradients_and_at(loss, None, acc).0
    }

    /// `gradients`, and where `at` is given the gradient of `loss` at that tensor too (a leaf made
    /// with `detach().set_requires_grad(true)`): a graph cut in two at `at`, whose downstream half is
    /// differentiated first and whose upstream half then takes that gradient in
    /// (`Trainer::step_translators`). The gradient at `at` is undefined where `loss` does not reach it.
    pub fn gradients_and_at(
        &self,
        loss: &Tensor,
        at: Option<&Tensor>,
        acc: Option<Vec<Tensor>>,
    ) -> (Vec<Tensor>, Option<Tensor>) {
        let mut inputs: Vec<&Tensor> = self.params.iter().map(|(_, p)| p).collect();
        inputs.extend(at);
        let mut grads = Tensor::run_backward(&[loss], &inputs, false, false);
        let g_at = at.map(|_| grads.pop().expect("one gradient per input"));
        (self.accumulate(grads, acc), g_at)
    }

    /// `grads` added to `acc`'s where given (an undefined gradient adds nothing).
    fn accumulate(&self, grads: Vec<Tensor>, acc: Option<Vec<Tensor>>) -> Vec<Tensor> {
        let Some(acc) = acc else { return grads };
        tch::no_grad(|| {
            acc.into_iter()
                .zip(grads)
                .map(|(a, g)| match (a.defined(), g.defined()) {
                    (true, true) => a + g,
                    (true, false) => a,
                    _ => g,
                })
                .collect()
        })
    }

    /// Parameter `i`'s slice of a flat vector, in the parameter's shape.
    fn slice(&self, flat: &Tensor, i: usize) -> Tensor {
        let p = &self.params[i].1;
        flat.narrow(0, self.offsets[i], p.numel() as i64).view(p.size().as_slice())
    }

    /// One update of every parameter from its gradient, `grads` in the order of the parameters (an
    /// undefined gradient, a parameter the loss does not reach, leaves that parameter alone). It owns
    /// the gradients so that their memory goes as soon as they are copied into one flat vector, which
    /// `update_in` then uses as its only work buffer: the update holds one gradient-sized tensor
    /// besides the moments, where the straightforward form held four or five at once (the gradients,
    /// their flat copy, its square, the denominator and the step: 0.7 GB for the paper-width SMN).
    pub fn step(&mut self, grads: Vec<Tensor>) {
        assert_eq!(grads.len(), self.params.len(), "one gradient per parameter");
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            if grads.iter().any(|g| !g.defined()) {
                // Some parameters have no gradient: update the others one by one, each in a copy of
                // its gradient (autograd may hand back an expanded tensor, which cannot be written).
                for (i, g) in grads.iter().enumerate() {
                    if g.defined() {
                        let (mut m, mut v) = (self.slice(&self.m, i), self.slice(&self.v, i));
                        let update = self.update_in(&mut m, &mut v, g.copy(), bc2_sqrt, step_size);
                        let _ = self.params[i].1.g_sub_(&update);
                    }
                }
                return;
            }
            let g = Tensor::cat(&grads.iter().map(|g| g.reshape([-1])).collect::<Vec<_>>(), 0);
            drop(grads);
            let (mut m, mut v) = (self.m.shallow_clone(), self.v.shallow_clone());
            let update = self.update_in(&mut m, &mut v, g, bc2_sqrt, step_size);
            for i in 0..self.params.len() {
                let u = self.slice(&update, i);
                let _ = self.params[i].1.g_sub_(&u);
            }
        });
    }

    /// m <- b1 m + (1 - b1) g, v <- b2 v + (1 - b2) g^2, in place; returns the step
    /// lr / bc1 * m / (sqrt(v) / sqrt(bc2) + eps), computed in `g`'s own memory (g, then g^2, then
    /// the denominator, then the step), so it allocates nothing.
    fn update_in(&self, m: &mut Tensor, v: &mut Tensor, mut g: Tensor, bc2_sqrt: f64, step_size: f64) -> Tensor {
        let _ = m.lerp_(&g, 1.0 - self.beta1);
        let _ = g.square_();
        let _ = v.lerp_(&g, 1.0 - self.beta2);
        let _ = v.sqrt_out(&g);
        let _ = g.g_div_scalar_(bc2_sqrt);
        let _ = g.g_add_scalar_(self.eps);
        let _ = m.div_out(&g, &g);
        let _ = g.g_mul_scalar_(step_size);
        g
    }

    /// The moments as named tensors: `<name>.m.<param>` and `<name>.v.<param>`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (i, (k, _)) in self.params.iter().enumerate() {
            out.push((format!("{}.m.{k}", self.name), self.slice(&self.m, i)));
            out.push((format!("{}.v.{k}", self.name), self.slice(&self.v, i)));
        }
        out
    }

    /// Restores the moments saved by `state` and the step count.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>, t: u64) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (i, (k, p)) in self.params.iter().enumerate() {
                for (which, flat) in [("m", &self.m), ("v", &self.v)] {
                    let mut dst = self.slice(flat, i);
                    let key = format!("{}.{which}.{k}", self.name);
                    let Some(src) = saved.get(&key) else { bail!("optimiser state has no tensor {key}") };
                    if src.size() != p.size() {
                        bail!("optimiser state {key} has shape {:?}, the parameter {:?}", src.size(), p.size());
                    }
                    dst.copy_(src);
                }
            }
            Ok(())
        })?;
        self.t = t;
        Ok(())
    }
}

/// The learning rate of step `t` (0-based) of `total` on half a cosine from `base` to 0: `base` at
/// t = 0, base / 2 half-way, and base (1 + cos(pi (total - 1) / total)) / 2 at the last step (never 0
/// inside the budget). Beyond the budget (a run extended without a new schedule) it stays at that last
/// value.
pub fn cosine_lr(base: f64, t: u64, total: u64) -> f64 {
    if total == 0 {
        return base;
    }
    let t = t.min(total - 1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * t / total as f64).cos())
}
