//! Background loading: worker threads decode, resize and crop samples ahead of the trainer through
//! bounded queues. The order is a pure function of (seed, batch number): batch b of epoch e takes
//! positions of a permutation of the dataset seeded by (seed, e), so a resumed run that starts at batch b
//! sees exactly the batches an uninterrupted run would have seen. The trainer measures the time it
//! waits on the queue.

use super::{PairSource, Prepare};
use crate::rng::Rng;
use anyhow::Result;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// One batch as planar f32 data in [0, 1]: left VIS and right NIR, each [N, 3, H, W].
pub struct HostBatch {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub left: Vec<f32>,
    pub right: Vec<f32>,
    /// The left views' true disparities in pixels, [N, 1, H, W] (NaN: none), where `Prepare::truth`.
    pub disp: Option<Vec<f32>>,
    /// The left views' NIR renderings, [N, 3, H, W] in [0, 1], where `Prepare::left_nir`.
    pub left_nir: Option<Vec<f32>>,
    pub names: Vec<String>,
}

impl HostBatch {
    /// Planar data `v` of `c` channels per sample as an [N, c, H, W] tensor on `device`.
    fn planar(&self, v: &[f32], c: i64, device: tch::Device) -> tch::Tensor {
        tch::Tensor::from_slice(v).view([self.n as i64, c, self.h as i64, self.w as i64]).to_device(device)
    }

    /// Tensors in [-1, 1] on `device`, [N, 3, H, W] each.
    pub fn to_tensors(&self, device: tch::Device) -> (tch::Tensor, tch::Tensor) {
        let t = |v: &[f32]| self.planar(v, 3, device) * 2.0 - 1.0;
        (t(&self.left), t(&self.right))
    }

    /// The true disparities [N, 1, H, W] in pixels on `device` (NaN where none), where loaded.
    pub fn disp_tensor(&self, device: tch::Device) -> Option<tch::Tensor> {
        self.disp.as_ref().map(|d| self.planar(d, 1, device))
    }

    /// The left views' NIR renderings [N, 3, H, W] in [0, 1] on `device`, where loaded.
    pub fn left_nir_tensor(&self, device: tch::Device) -> Option<tch::Tensor> {
        self.left_nir.as_ref().map(|d| self.planar(d, 3, device))
    }
}

/// The sample indices of batch `b`: the dataset is permuted once per epoch from (seed, epoch).
pub fn batch_indices(len: usize, batch: usize, seed: u64, b: u64) -> Vec<usize> {
    let per_epoch = batches_per_epoch(len, batch);
    let epoch = b / per_epoch;
    let j = (b % per_epoch) as usize;
    let mut perm: Vec<usize> = (0..len).collect();
    Rng::derive(seed, &[epoch, 0xE90C]).shuffle(&mut perm);
    (0..batch).map(|t| perm[(j * batch + t) % len]).collect()
}

/// Batches in an epoch: the dataset size over the batch size (at least 1; the last partial batch is dropped).
pub fn batches_per_epoch(len: usize, batch: usize) -> u64 {
    (len / batch).max(1) as u64
}

/// Loads batch `b` on the calling thread.
#[allow(clippy::too_many_arguments)]
pub fn load_batch(
    src: &dyn PairSource,
    prep: &Prepare,
    batch: usize,
    seed: u64,
    b: u64,
    skip_bad: bool,
    skipped: &AtomicUsize,
) -> Result<HostBatch> {
    let (w, h) = prep.out_size();
    let mut hb = HostBatch {
        n: batch,
        h,
        w,
        left: Vec::with_capacity(batch * 3 * h * w),
        right: Vec::with_capacity(batch * 3 * h * w),
        disp: prep.truth.then(|| Vec::with_capacity(batch * h * w)),
        left_nir: prep.left_nir.then(|| Vec::with_capacity(batch * 3 * h * w)),
        names: vec![],
    };
    let len = src.len();
    for (t, mut i) in batch_indices(len, batch, seed, b).into_iter().enumerate() {
        let mut tries = 0;
        let pair = loop {
            match src.load(i) {
                Ok(p) => break p,
                Err(e) if skip_bad && tries < len => {
                    skipped.fetch_add(1, Ordering::Relaxed);
                    tracing::warn!("skipping sample {} ({}): {e:#}", i, src.name(i));
                    i = (i + 1) % len;
                    tries += 1;
                }
                Err(e) => return Err(e.context(format!("loading sample {} ({})", i, src.name(i)))),
            }
        };
        if prep.truth && pair.disp.is_none() {
            anyhow::bail!(
                "loss.aux_disparity = \"truth\" needs ground truth, and sample {} ({}) has none",
                i,
                src.name(i)
            );
        }
        if prep.left_nir && pair.left_nir.is_none() {
            anyhow::bail!(
                "loss.nir_oracle needs the left view's NIR rendering (procedural data), and sample {} ({}) has none",
                i,
                src.name(i)
            );
        }
        let mut rng = Rng::derive(seed, &[b, t as u64, 0xC409]);
        let s = prep.prepare(&pair, &mut rng);
        hb.left.extend_from_slice(&s.left.data);
        hb.right.extend_from_slice(&s.right.data);
        if let (Some(all), Some(d)) = (hb.disp.as_mut(), s.disp) {
            all.extend_from_slice(&d.data);
        }
        if let (Some(all), Some(n)) = (hb.left_nir.as_mut(), s.left_nir) {
            all.extend_from_slice(&n.data);
        }
        hb.names.push(pair.name);
    }
    Ok(hb)
}

/// Worker threads that load batches `start, start+1, ...` ahead of the consumer.
pub struct Loader {
    receivers: Vec<Receiver<Result<HostBatch>>>,
    handles: Vec<JoinHandle<()>>,
    next: u64,
    start: u64,
    pub skipped: Arc<AtomicUsize>,
    pub waited: Duration,
}

/// What a loader loads and how: batch size, the order (seed, first batch number), its threads.
#[derive(Debug, Clone, Copy)]
pub struct LoaderOptions {
    pub batch: usize,
    pub seed: u64,
    /// The first batch number (a resumed run's iteration).
    pub start: u64,
    pub workers: usize,
    /// Batches loaded ahead, over all workers.
    pub prefetch: usize,
    /// Skip unreadable samples (counted) instead of failing.
    pub skip_bad: bool,
}

impl LoaderOptions {
    /// The config's batch size and data threads, for `seed` from batch `start`.
    pub fn from_config(cfg: &crate::config::Config, seed: u64, start: u64) -> Self {
        let d = &cfg.data;
        LoaderOptions {
            batch: cfg.train.batch,
            seed,
            start,
            workers: d.workers,
            prefetch: d.prefetch,
            skip_bad: d.skip_bad,
        }
    }
}

impl Loader {
    pub fn new(src: Arc<dyn PairSource>, prep: Prepare, o: LoaderOptions) -> Self {
        let LoaderOptions { batch, seed, start, workers, prefetch, skip_bad } = o;
        let skipped = Arc::new(AtomicUsize::new(0));
        let workers = workers.max(1);
        let mut receivers = Vec::new();
        let mut handles = Vec::new();
        for wi in 0..workers {
            // Each worker owns the batches b with b % workers == wi, so the consumer can read them in order.
            let (tx, rx) = sync_channel(prefetch.div_ceil(workers).max(1));
            let (src, skipped) = (src.clone(), skipped.clone());
            handles.push(std::thread::spawn(move || {
                let mut b = start + wi as u64;
                loop {
                    let r = load_batch(src.as_ref(), &prep, batch, seed, b, skip_bad, &skipped);
                    let failed = r.is_err();
                    if tx.send(r).is_err() || failed {
                        return;
                    }
                    b += workers as u64;
                }
            }));
            receivers.push(rx);
        }
        Loader { receivers, handles, next: start, start, skipped, waited: Duration::ZERO }
    }

    /// The next batch in order; the time spent blocked is added to `waited`.
    pub fn next_batch(&mut self) -> Result<HostBatch> {
        let k = ((self.next - self.start) % self.receivers.len() as u64) as usize;
        let t0 = Instant::now();
        let r = self.receivers[k].recv().map_err(|_| anyhow::anyhow!("data loader thread stopped"))?;
        self.waited += t0.elapsed();
        self.next += 1;
        r
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Dropping the receivers makes every worker's next send fail, and it exits.
        self.receivers.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}
