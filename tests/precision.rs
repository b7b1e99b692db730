//! `train.precision = "bf16"`: forward passes in bfloat16 with fp32 weights. On the CPU bf16 runs
//! (slowly), so its logic is tested here at tiny sizes: the networks return fp32 tensors close to the
//! fp32 pass, gradients reach the fp32 weights, training keeps finite losses and fp32 checkpoints, and
//! a model trained in bf16 infers in fp32.

mod common;
use common::{max_abs_diff, tiny_run, tiny_with};
use tch::{Device, Kind, Tensor};
use xstereo::config::Precision;
use xstereo::models::Networks;

fn pair() -> (Tensor, Tensor) {
    tch::manual_seed(3);
    let a = Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let b = Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    (a, b)
}

#[test]
fn bf16_passes_return_fp32_close_to_the_fp32_pass() {
    let cfg = tiny_with(&[]);
    let mut nets = Networks::new(&cfg, Device::Cpu);
    let (a, b) = pair();
    let smn_input = cfg.model.smn_input;
    let fp32 = nets.predict(smn_input, &a, &b);
    let stn = nets.stn().unwrap();
    let (nir32, vis32) = tch::no_grad(|| stn.translate_both(&a, &b));
    let score32 = tch::no_grad(|| tch::nn::Module::forward(&nets.gan.as_ref().unwrap().d_b, &nir32));
    nets.set_precision(Precision::Bf16);
    let bf16 = nets.predict(smn_input, &a, &b);
    let stn = nets.stn().unwrap();
    let (nir16, vis16) = tch::no_grad(|| stn.translate_both(&a, &b));
    let score16 = tch::no_grad(|| tch::nn::Module::forward(&nets.gan.as_ref().unwrap().d_b, &nir32));
    for (name, x32, x16) in [
        ("disparity", &fp32.scales[0], &bf16.scales[0]),
        ("fake NIR", &nir32, &nir16),
        ("fake VIS", &vis32, &vis16),
        ("D_B score", &score32, &score16),
    ] {
        assert_eq!(x16.kind(), Kind::Float, "{name}: bf16 pass returned {:?}", x16.kind());
        let scale = x32.abs().max().double_value(&[]).max(1e-3);
        let diff = max_abs_diff(x32, x16);
        // bf16 keeps 8 significant bits (relative rounding 2^-8 per operation); through a dozen layers
        // the difference stays a few per cent of the output's range, and a wrong cast would be far off.
        eprintln!("{name}: max difference {diff:.5}, scale {scale:.4}");
        assert!(diff < 0.05 * scale, "{name}: bf16 differs from fp32 by {diff:.4} (scale {scale:.4})");
        assert!(diff > 0.0, "{name}: bf16 pass identical to fp32: the precision switch did nothing");
    }
    // The weights stay fp32 variables.
    for (_, vs) in nets.groups() {
        assert!(vs.variables().values().all(|t| t.kind() == Kind::Float));
    }
}

#[test]
fn bf16_gradients_reach_the_fp32_weights() {
    let nets = Networks::new(&tiny_with(&["model.smn_input=\"ori\"", "train.precision=\"bf16\""]), Device::Cpu);
    let (a, b) = pair();
    let d = nets.smn.forward(&xstereo::models::smn_input_of(&a, &b, None));
    d.scales[0].sum(Kind::Float).backward();
    let vars = nets.smn_vs.trainable_variables();
    let with_grad =
        vars.iter().filter(|v| v.grad().defined() && v.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0);
    assert!(with_grad.count() > vars.len() / 2, "gradients did not reach the fp32 weights");
    assert!(vars.iter().all(|v| !v.grad().defined() || v.grad().kind() == Kind::Float));
}

#[test]
fn a_bf16_run_keeps_finite_losses_fp32_checkpoints_and_infers_in_fp32() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&["train.precision=\"bf16\""]));
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let mut seen = 0;
    for line in metrics.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        for key in ["smn", "g", "d"] {
            if let Some(x) = v.get(key).and_then(|x| x.as_f64()) {
                assert!(x.is_finite(), "{key} = {x} in {line}");
                seen += 1;
            }
        }
    }
    assert!(seen > 0, "no loss terms logged");
    let ckpt = xstereo::checkpoint::resolve(&run).unwrap();
    for f in std::fs::read_dir(&ckpt).unwrap() {
        let f = f.unwrap().path();
        if f.extension().is_some_and(|e| e == "safetensors") {
            for (name, t) in Tensor::read_safetensors(&f).unwrap() {
                assert_eq!(t.kind(), Kind::Float, "{}: {name} is {:?}", f.display(), t.kind());
            }
        }
    }
    let model = xstereo::infer::Model::load(&run, Device::Cpu).unwrap();
    assert_eq!(model.cfg.train.precision, Precision::Fp32, "inference defaults to fp32");
    let img =
        xstereo::io::Image { c: 3, h: 64, w: 64, data: (0..3 * 64 * 64).map(|i| (i % 97) as f32 / 97.0).collect() };
    let d = model.disparity(&img, &img).unwrap();
    assert!(d.data.iter().all(|v| v.is_finite()));
}
