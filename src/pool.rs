//! The image history pool of CycleGAN (Shrivastava et al. 2017; `util/image_pool.py`): the
//! discriminators see fakes drawn half from the current batch and half from up to 50 earlier ones.

use crate::rng::Rng;
use tch::Tensor;

pub struct ImagePool {
    pub size: usize,
    pub images: Vec<Tensor>,
}

impl ImagePool {
    pub fn new(size: usize) -> Self {
        ImagePool { size, images: Vec::new() }
    }

    /// Fakes [N,C,H,W] (detached) in; the batch the discriminator sees out.
    pub fn query(&mut self, fakes: &Tensor, rng: &mut Rng) -> Tensor {
        if self.size == 0 {
            return fakes.shallow_clone();
        }
        let n = fakes.size()[0];
        let mut out = Vec::with_capacity(n as usize);
        for i in 0..n {
            let img = fakes.narrow(0, i, 1).detach();
            if self.images.len() < self.size {
                self.images.push(img.copy());
                out.push(img);
            } else if rng.uniform() > 0.5 {
                let j = rng.below(self.size);
                out.push(std::mem::replace(&mut self.images[j], img.copy()));
            } else {
                out.push(img);
            }
        }
        Tensor::cat(&out, 0)
    }
}
