//! `xstereo bench`: what a training iteration and an inference cost on this machine. The median
//! seconds of each of the four steps and of a whole iteration of all four (`train.stn_every` is set to
//! 1 here; after warm-up iterations), the latency of one inference pair (translator + SMN +
//! upsampling, as `infer` runs it), the seconds one batch took to make (before the iteration's
//! clock, with no loader thread beside the timed steps), the peak resident memory
//! (of the whole run, of each step and of inference, so that the step that sets the peak is known)
//! and, on CUDA, the peak GPU memory of this process (sampled with `nvidia-smi` every 20 ms; tch
//! exposes no allocator statistics), as one JSON line.
//! `--what losses` times the warper and the SMN loss alone, forward and backward.

use crate::config::{Config, TrainConfig};
use crate::data::{loader::load_batch, procedural::ProceduralSource, Prepare};
use crate::device::device_name;
use crate::losses::{smn_loss, SmnWeights};
use crate::models::Disparities;
use crate::train::{finest_pixels, predict, Trainer};
use crate::warp::warp;
use anyhow::Result;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;
use std::time::Instant;
use tch::{Device, Kind, Tensor};

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

use crate::device::peak_rss_mb;

/// GPU memory (MiB) used by process `pid` as `nvidia-smi` reports it, or None without one.
fn gpu_used_mib(pid: u32) -> Option<u64> {
    let out = std::process::Command::new("nvidia-smi")
        .args(["--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"])
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    text.lines()
        .filter_map(|l| l.split_once(','))
        .filter(|(p, _)| p.trim().parse::<u32>().ok() == Some(pid))
        .filter_map(|(_, m)| m.trim().parse::<u64>().ok())
        .max()
}

/// Samples this process's GPU memory in a thread until `finish`: the peak in MiB (None off CUDA or
/// where `nvidia-smi` is missing).
struct GpuMemoryWatch {
    stop: Arc<std::sync::atomic::AtomicBool>,
    handle: Option<std::thread::JoinHandle<Option<u64>>>,
}

impl GpuMemoryWatch {
    fn start(device: Device) -> GpuMemoryWatch {
        let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let handle = matches!(device, Device::Cuda(_)).then(|| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let pid = std::process::id();
                let mut peak = gpu_used_mib(pid);
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    peak = peak.max(gpu_used_mib(pid));
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
                peak.max(gpu_used_mib(pid))
            })
        });
        GpuMemoryWatch { stop, handle }
    }

    fn finish(mut self) -> Option<u64> {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        self.handle.take().and_then(|h| h.join().ok().flatten())
    }
}

fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// Times `iters` full iterations (all four steps) after `warm` untimed ones, and `infer_passes`
/// inference passes (0: `iters`, at least 3).
#[allow(clippy::too_many_arguments)]
pub fn bench_train(
    cfg: &Config,
    device: Device,
    seed: u64,
    warm: usize,
    iters: usize,
    infer_passes: usize,
    threads: usize,
) -> Result<serde_json::Value> {
    let (w, h) = cfg.input_size();
    let src = Arc::new(ProceduralSource::new(
        cfg.data.procedural_count.max(cfg.train.batch),
        seed,
        cfg.data.width as usize,
        cfg.data.height as usize,
    ));
    let prep = Prepare::from_config(cfg);
    let skipped = AtomicUsize::new(0);
    let gpu = GpuMemoryWatch::start(device);
    crate::device::tune_for(device);
    // Every timed iteration runs all four steps (the paper's iteration, and the reference's), whatever
    // `train.stn_every` the config trains with.
    let cfg = &Config { train: TrainConfig { stn_every: 1, ..cfg.train.clone() }, ..cfg.clone() };
    let mut trainer = Trainer::new(cfg, device, seed);
    trainer.sync_timing = true;
    // The networks, optimisers and pools built, nothing run: the static memory.
    let base_rss = crate::device::rss_mb();
    let (mut it_s, mut steps): (Vec<f64>, [Vec<f64>; 4]) = (vec![], Default::default());
    let mut data_s = vec![];
    // The peak resident memory of each step over all iterations (warm-up included: the peak is what
    // the machine must have); the trainer restarts the peak at each step boundary.
    let mut step_peak = [0.0f64; 4];
    for i in 0..warm + iters {
        // Each batch is made here, before the iteration's clock starts and with no loader thread
        // running beside the steps (as the reference draws its batch before its clock): the figure
        // is the four steps' cost on the machine's cores, not theirs shared with the data's.
        let t_data = Instant::now();
        let hb = load_batch(src.as_ref(), &prep, cfg.train.batch, seed, i as u64, false, &skipped)?;
        let (a, b) = hb.to_tensors(device);
        trainer.truth = hb.disp_tensor(device);
        trainer.left_nir = hb.left_nir_tensor(device);
        sync(device);
        let batch_s = t_data.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let rep = trainer.train_step(&a, &b, false)?;
        sync(device);
        trainer.flush()?;
        for (k, p) in rep.step_peak_mb.iter().enumerate() {
            step_peak[k] = step_peak[k].max(*p);
        }
        if i >= warm {
            it_s.push(t0.elapsed().as_secs_f64());
            data_s.push(batch_s);
            for (k, s) in steps.iter_mut().enumerate() {
                s.push(rep.step_s[k]);
            }
        }
    }
    let (a, b) = inference_pair(cfg, device);
    let mut inf = vec![];
    crate::device::reset_peak_rss();
    // At least one untimed pass: the first call at a new shape pays oneDNN's kernel generation.
    let inf_warm = warm.max(1);
    let passes = if infer_passes > 0 { infer_passes } else { iters.max(3) };
    for i in 0..inf_warm + passes {
        let t = time_inference(&trainer, cfg, &a, &b);
        if i >= inf_warm {
            inf.push(t);
        }
    }
    let infer_peak = peak_rss_mb();
    let names = ["d", "g", "smn", "aux"];
    let (mut steps_obj, mut peaks_obj) = (serde_json::Map::new(), serde_json::Map::new());
    for k in 0..4 {
        steps_obj.insert(names[k].into(), serde_json::json!(median(&mut steps[k])));
        peaks_obj.insert(names[k].into(), serde_json::json!(step_peak[k]));
    }
    let peak = step_peak.iter().fold(infer_peak, |m, p| m.max(*p));
    Ok(serde_json::json!({
        "iteration_s": median(&mut it_s),
        "steps_s": steps_obj,
        "infer_s": median(&mut inf),
        "data_s": median(&mut data_s),
        "peak_rss_mb": peak,
        "steps_peak_rss_mb": peaks_obj,
        "infer_peak_rss_mb": infer_peak,
        "base_rss_mb": base_rss,
        "peak_gpu_mib": gpu.finish(),
        "size": format!("{w}x{h}"),
        "batch": cfg.train.batch,
        "threads": threads,
        "device": device_name(device),
        "iters": iters,
        "infer_passes": passes,
        "translator": cfg.model.translator,
        "gan_translations": trainer.cfg.train.gan_translations,
        "aux_translations": trainer.cfg.train.aux_translations,
        "precision": cfg.train.precision,
        "malloc": format!("{:?}", crate::device::malloc_policy()).to_lowercase(),
        "winograd": format!("{:?}", crate::models::winograd::forms()).to_lowercase(),
        "resblock": if crate::models::layers::lean_blocks() { "lean" } else { "autograd" },
        "convnorm": if crate::models::layers::lean_layers() { "lean" } else { "autograd" },
    }))
}

/// A random VIS/NIR pair in [-1, 1] at the run size, batch 1: what the inference timings translate.
fn inference_pair(cfg: &Config, device: Device) -> (Tensor, Tensor) {
    let (w, h) = (cfg.data.width, cfg.data.height);
    let pair = || Tensor::rand([1, 3, h, w], (Kind::Float, device)) * 2.0 - 1.0;
    (pair(), pair())
}

/// Seconds of one inference pass as `infer` runs it (translator where needed, SMN, upsampling to the
/// full size), the disparity read back to the host.
fn time_inference(trainer: &Trainer, cfg: &Config, a: &Tensor, b: &Tensor) -> f64 {
    let t0 = Instant::now();
    let d = predict(&trainer.nets, cfg, a, b);
    let px = tch::no_grad(|| finest_pixels(&d, cfg.data.height, cfg.data.width));
    let _ = px.to_device(Device::Cpu);
    t0.elapsed().as_secs_f64()
}

/// Inference as `bench` times it (one pair at the run size, translator, SMN, upsampling) with the
/// Winograd forms off and on (`models::winograd`; without a graph `on` takes F(4x4) tiles, or F(2x2)
/// where the sides are not multiples of 4), the passes alternating in one process, so that a host
/// whose speed drifts (as shared machines' do, by 2x within an hour) moves both alike: each setting's
/// median and fastest pass.
pub fn bench_infer_forms(
    cfg: &Config,
    device: Device,
    seed: u64,
    passes: usize,
    threads: usize,
) -> Result<serde_json::Value> {
    use crate::models::winograd::{set_forms, Forms};
    crate::device::tune_for(device);
    let trainer = Trainer::new(cfg, device, seed);
    let (a, b) = inference_pair(cfg, device);
    let settings = [("off", Forms::Off), ("on", Forms::On)];
    let mut times: Vec<Vec<f64>> = vec![vec![]; settings.len()];
    // One untimed pass of each first: the first call at a new shape pays oneDNN's kernel generation.
    for i in 0..passes.max(1) + 1 {
        for (k, (_, f)) in settings.iter().enumerate() {
            set_forms(Some(*f));
            let t = time_inference(&trainer, cfg, &a, &b);
            if i > 0 {
                times[k].push(t);
            }
        }
    }
    set_forms(None);
    let mut out = serde_json::Map::new();
    for (k, (name, _)) in settings.iter().enumerate() {
        let fastest = times[k].iter().cloned().fold(f64::INFINITY, f64::min);
        out.insert(format!("infer_{name}_s"), serde_json::json!(median(&mut times[k])));
        out.insert(format!("infer_{name}_fastest_s"), serde_json::json!(fastest));
    }
    out.insert("size".into(), serde_json::json!(format!("{}x{}", cfg.data.width, cfg.data.height)));
    out.insert("passes".into(), serde_json::json!(passes.max(1)));
    out.insert("threads".into(), serde_json::json!(threads));
    out.insert("device".into(), serde_json::json!(device_name(device)));
    Ok(serde_json::Value::Object(out))
}

/// The warper and the SMN loss at `w` x `h`, batch `n`, forward and backward: median seconds.
pub fn bench_losses(device: Device, n: i64, w: i64, h: i64, iters: usize, threads: usize) -> serde_json::Value {
    let opts = (Kind::Float, device);
    let img = Tensor::rand([n, 3, h, w], opts).set_requires_grad(true);
    let disp_px = (Tensor::rand([n, 1, h, w], opts) * 20.0).set_requires_grad(true);
    let mut warp_f = vec![];
    let mut warp_fb = vec![];
    for i in 0..iters + 2 {
        let t0 = Instant::now();
        let (out, _) = tch::no_grad(|| warp(&img, &disp_px, -1.0));
        let _ = out.sum(Kind::Float).double_value(&[]);
        let tf = t0.elapsed().as_secs_f64();
        let t0 = Instant::now();
        let (out, _) = warp(&img, &disp_px, -1.0);
        out.sum(Kind::Float).backward();
        sync(device);
        if i >= 2 {
            warp_f.push(tf);
            warp_fb.push(t0.elapsed().as_secs_f64());
        }
    }
    // SMN loss on 4 scales of a 2-channel disparity pyramid (1/2 .. 1/16), images at full size.
    let scales: Vec<Tensor> =
        (1..=4).map(|s| (Tensor::rand([n, 2, h >> s, w >> s], opts) * 0.05).set_requires_grad(true)).collect();
    let disp = Disparities { scales: scales.iter().map(|t| t.shallow_clone()).collect() };
    let (l, r) = (Tensor::rand([n, 3, h, w], opts), Tensor::rand([n, 3, h, w], opts));
    // The paper's weights, four scales.
    let wt = SmnWeights::from(&crate::config::LossConfig::default());
    let mut smn_f = vec![];
    let mut smn_fb = vec![];
    for i in 0..iters + 2 {
        let t0 = Instant::now();
        let v = tch::no_grad(|| smn_loss(&disp, &l, &r, &wt).total.double_value(&[]));
        let tf = t0.elapsed().as_secs_f64();
        let _ = v;
        let t0 = Instant::now();
        smn_loss(&disp, &l, &r, &wt).total.backward();
        sync(device);
        if i >= 2 {
            smn_f.push(tf);
            smn_fb.push(t0.elapsed().as_secs_f64());
        }
    }
    serde_json::json!({
        "warp_forward_s": median(&mut warp_f),
        "warp_forward_backward_s": median(&mut warp_fb),
        "smn_loss_forward_s": median(&mut smn_f),
        "smn_loss_forward_backward_s": median(&mut smn_fb),
        "size": format!("{w}x{h}"),
        "batch": n,
        "threads": threads,
        "device": device_name(device),
    })
}

/// Median seconds of `f` run under `no_grad` (no graph recorded), over `iters` runs after 2 untimed
/// ones.
fn time_no_graph(device: Device, iters: usize, f: &dyn Fn() -> Tensor) -> f64 {
    let mut t = vec![];
    for i in 0..iters + 2 {
        let t0 = Instant::now();
        let _ = tch::no_grad(f);
        sync(device);
        if i >= 2 {
            t.push(t0.elapsed().as_secs_f64());
        }
    }
    median(&mut t)
}

/// Median seconds of `f`'s forward pass and of its forward + backward (the gradients of `inputs`, of
/// `sum(y * r)` for a fixed random `r`), over `iters` runs after 2 untimed ones.
fn time_forward_backward(device: Device, iters: usize, inputs: &[&Tensor], f: &dyn Fn() -> Tensor) -> (f64, f64) {
    let (mut fwd, mut fb) = (vec![], vec![]);
    let mut r: Option<Tensor> = None;
    for i in 0..iters + 2 {
        let t0 = Instant::now();
        let y = f();
        sync(device);
        let tf = t0.elapsed().as_secs_f64();
        let r = r.get_or_insert_with(|| tch::no_grad(|| Tensor::randn_like(&y)));
        let _ = Tensor::run_backward(&[(&y * &*r).sum(Kind::Float)], inputs, false, false);
        sync(device);
        if i >= 2 {
            fwd.push(tf);
            fb.push(t0.elapsed().as_secs_f64());
        }
    }
    (median(&mut fwd), median(&mut fb))
}

/// The residual blocks' 3x3 convolution (at H/4 x W/4 with the STN's 256-channel width) and the
/// decoders' 7x7 -> 3 image head (at H x W with its 64-channel width) at `width` and batch `n`, in each
/// of their forms: libtorch's convolution, Winograd's row forms (F(2, 3) and F(4, 3)) and tile forms
/// (`models::winograd`), and the head as `layers::NarrowConv` runs it; the whole residual block as its
/// layers and as one `layers::LeanBlock` node. Median seconds forward and forward + backward.
pub fn bench_convs(
    device: Device,
    n: i64,
    width: f64,
    w: i64,
    h: i64,
    iters: usize,
    threads: usize,
) -> serde_json::Value {
    use crate::models::layers::{ch, NarrowConv};
    use crate::models::winograd::{
        kernel_rows, kernel_rows_4, kernels_4x4, rows, rows_4, tiles, tiles_4x4, tiles_4x4_ops, tiles_4x4_with,
        weight_grad_4x4, weight_grad_4x4_ops,
    };
    use tch::nn::Module;
    let opts = (Kind::Float, device);
    let c = ch(256, width);
    let xp = Tensor::randn([n, c, h / 4 + 2, w / 4 + 2], opts).set_requires_grad(true);
    let wt = (Tensor::randn([c, c, 3, 3], opts) * 0.02).set_requires_grad(true);
    let b = Tensor::zeros([c], opts).set_requires_grad(true);
    let ins = [&xp, &wt];
    let mut out = serde_json::Map::new();
    let mut put = |name: &str, (f, fb): (f64, f64)| {
        out.insert(format!("{name}_forward_s"), serde_json::json!(f));
        out.insert(format!("{name}_forward_backward_s"), serde_json::json!(fb));
    };
    put(
        "res_conv_libtorch",
        time_forward_backward(device, iters, &ins, &|| xp.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1)),
    );
    if h % 8 == 0 && w % 8 == 0 {
        put(
            "res_conv_winograd_rows",
            time_forward_backward(device, iters, &ins, &|| rows(&xp, &kernel_rows(&wt), Some(&b))),
        );
        put(
            "res_conv_winograd_rows_4",
            time_forward_backward(device, iters, &ins, &|| rows_4(&xp, &kernel_rows_4(&wt), Some(&b))),
        );
        put(
            "res_conv_winograd_tiles",
            time_forward_backward(device, iters, &ins, &|| tiles(&xp, &kernel_rows(&wt), Some(&b))),
        );
    }
    // Where no graph is recorded (inference, frozen passes): the forward alone.
    let no_graph = |f: &dyn Fn() -> Tensor| time_no_graph(device, iters, f);
    let mut unrecorded = vec![("libtorch", no_graph(&|| xp.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1)))];
    if h % 8 == 0 && w % 8 == 0 {
        unrecorded.push(("winograd_tiles", no_graph(&|| tiles(&xp, &kernel_rows(&wt), Some(&b)))));
    }
    if h % 16 == 0 && w % 16 == 0 {
        unrecorded.push(("winograd_tiles_4x4", no_graph(&|| tiles_4x4(&xp, &wt, Some(&b)))));
        let u = tch::no_grad(|| kernels_4x4(&wt));
        unrecorded.push(("winograd_tiles_4x4_kept_kernels", no_graph(&|| tiles_4x4_with(&xp, &u, Some(&b)))));
        // The same in libtorch operations (what runs without AVX-512), and the kernels' gradient both ways.
        unrecorded.push(("winograd_tiles_4x4_ops_kept_kernels", no_graph(&|| tiles_4x4_ops(&xp, &u, Some(&b)))));
        let g = Tensor::randn([n, c, h / 4, w / 4], opts);
        let xd = xp.detach();
        unrecorded.push(("winograd_weight_grad_4x4", no_graph(&|| weight_grad_4x4(&g, &xd).0)));
        unrecorded.push(("winograd_weight_grad_4x4_ops", no_graph(&|| weight_grad_4x4_ops(&g, &xd).0)));
        let conv = crate::autograd::ConvGeometry::conv(1, 0);
        unrecorded
            .push(("libtorch_weight_grad", no_graph(&|| crate::autograd::conv_backward(&g, &xd, &wt, conv, false).1)));
    }
    // The whole residual block, as its layers for autograd and as one `LeanBlock` node.
    let vs = tch::nn::VarStore::new(device);
    let block = crate::models::layers::ResBlock::new(vs.root() / "block", c);
    let x = Tensor::randn([n, c, h / 4, w / 4], opts).set_requires_grad(true);
    let ins = [&x, &block.conv1.ws, &block.conv2.ws];
    put("res_block_autograd", time_forward_backward(device, iters, &ins, &|| block.layers(&x)));
    if device == Device::Cpu {
        put("res_block_lean", time_forward_backward(device, iters, &ins, &|| block.lean(&x)));
        put("res_block_lean_4x4", time_forward_backward(device, iters, &ins, &|| block.lean_with(&x, true)));
        put("res_block_lean_libtorch", time_forward_backward(device, iters, &ins, &|| block.lean_with(&x, false)));
    }
    // The decoders' u64 layer under `stn_upsample = "resize"`: nearest x2 then the convolution, and
    // the same on the small image (`nearest_up_conv`).
    let (c128, c64) = (ch(128, width), ch(64, width));
    let up = crate::models::layers::gauss_conv(vs.root() / "up", c128, c64, 3, 1, 1);
    let x = Tensor::randn([n, c128, h / 2, w / 2], opts).set_requires_grad(true);
    let ins = [&x, &up.ws];
    let upsampled = || up.forward(&x.upsample_nearest2d([h, w], None, None));
    let small = || crate::models::layers::nearest_up_conv(&x, &up);
    put("up_resize_libtorch", time_forward_backward(device, iters, &ins, &upsampled));
    put("up_resize_small_image", time_forward_backward(device, iters, &ins, &small));
    let up_no_graph = [("libtorch", no_graph(&upsampled)), ("small_image", no_graph(&small))];
    let head = NarrowConv::new(vs.root() / "head", c64, 3, 7, 0);
    let x = Tensor::randn([n, c64, h + 6, w + 6], opts).set_requires_grad(true);
    let ins = [&x, &head.conv.ws];
    put("head_libtorch", time_forward_backward(device, iters, &ins, &|| head.conv.forward(&x)));
    put("head_narrow_conv", time_forward_backward(device, iters, &ins, &|| head.forward(&x)));
    put("head_transposed", time_forward_backward(device, iters, &ins, &|| head.transposed(&x)));
    out.insert("head_libtorch_no_graph_s".into(), serde_json::json!(no_graph(&|| head.conv.forward(&x))));
    out.insert("head_transposed_no_graph_s".into(), serde_json::json!(no_graph(&|| head.transposed(&x))));
    // (An input that needs no gradient, as at inference: `NarrowConv` tells a graph by its inputs.)
    let xd = x.detach();
    out.insert("head_narrow_conv_no_graph_s".into(), serde_json::json!(no_graph(&|| head.forward(&xd))));
    for (name, t) in up_no_graph {
        out.insert(format!("up_resize_{name}_no_graph_s"), serde_json::json!(t));
    }
    let s2d = || crate::models::layers::space_to_depth_conv(&xd, &head.conv.ws, head.conv.bs.as_ref());
    out.insert("head_space_to_depth_no_graph_s".into(), serde_json::json!(no_graph(&s2d)));
    for (name, t) in unrecorded {
        out.insert(format!("res_conv_{name}_no_graph_s"), serde_json::json!(t));
    }
    out.insert("res_conv_channels".into(), serde_json::json!(c));
    out.insert("size".into(), serde_json::json!(format!("{w}x{h}")));
    out.insert("batch".into(), serde_json::json!(n));
    out.insert("threads".into(), serde_json::json!(threads));
    out.insert("device".into(), serde_json::json!(device_name(device)));
    serde_json::Value::Object(out)
}
