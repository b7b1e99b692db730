//! Adam (Kingma & Ba 2015) over the variables of one VarStore, with its moments as tensors that a
//! checkpoint saves and restores (tch's own optimisers cannot save their state, and the paper's
//! training needs four of them: steps 1-4 each own one).

use anyhow::{bail, Result};
use std::collections::HashMap;
use tch::{nn, Tensor};

pub struct Adam {
    pub name: String,
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Steps taken (for the bias corrections).
    pub t: u64,
    params: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    pub fn new(name: &str, vs: &nn::VarStore, lr: f64, betas: (f64, f64), eps: f64) -> Self {
        let mut params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params.iter().map(|(_, p)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p)| p.zeros_like()).collect();
        Adam { name: name.to_string(), lr, beta1: betas.0, beta2: betas.1, eps, t: 0, params, m, v }
    }

    pub fn zero_grad(&mut self) {
        for (_, p) in self.params.iter_mut() {
            p.zero_grad();
        }
    }

    /// One update of every parameter that has a gradient.
    pub fn step(&mut self) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let step_size = self.lr / bc1;
        let bc2_sqrt = bc2.sqrt();
        tch::no_grad(|| {
            for ((_, p), (m, v)) in self.params.iter_mut().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(self.beta1).g_add_(&(&g * (1.0 - self.beta1)));
                let _ = v.g_mul_scalar_(self.beta2).g_add_(&(g.square() * (1.0 - self.beta2)));
                let denom = v.sqrt() / bc2_sqrt + self.eps;
                let _ = p.g_sub_(&(&*m / denom * step_size));
            }
        });
    }

    /// The moments as named tensors: `<name>.m.<param>` and `<name>.v.<param>`.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for (i, (k, _)) in self.params.iter().enumerate() {
            out.push((format!("{}.m.{k}", self.name), self.m[i].shallow_clone()));
            out.push((format!("{}.v.{k}", self.name), self.v[i].shallow_clone()));
        }
        out
    }

    /// Restores the moments saved by `state` and the step count.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>, t: u64) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (i, (k, p)) in self.params.iter().enumerate() {
                for (which, dst) in [("m", &mut self.m[i]), ("v", &mut self.v[i])] {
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
