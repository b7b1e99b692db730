//! The CUDA-relevant checks, on the device $XSTEREO_TEST_DEVICE names (default auto: CUDA where there is
//! one, else the CPU, where the same logic runs): training steps with the host read-back once per flush,
//! checkpoints that travel between the device and the CPU both ways with the same predictions, and bf16
//! training steps (`train.precision`).
//! `scripts/gpu_check.sh` runs this file on a GPU machine.

mod common;

use common::tiny_with;
use tch::{Device, Kind, Tensor};
use xstereo::checkpoint;
use xstereo::models::Networks;
use xstereo::train::Trainer;

fn test_device() -> Device {
    let name = std::env::var("XSTEREO_TEST_DEVICE").unwrap_or_else(|_| "auto".into());
    xstereo::device::parse_device(&name).unwrap()
}

fn batch(device: Device) -> (Tensor, Tensor) {
    let src = xstereo::data::procedural::ProceduralSource::new(4, 9, 64, 64);
    let prep = xstereo::data::Prepare { size: (64, 64), crop: None, truth: false, left_nir: false };
    let hb = xstereo::data::loader::load_batch(&src, &prep, 2, 9, 0, false, &Default::default()).unwrap();
    hb.to_tensors(device)
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a.to_device(Device::Cpu) - b.to_device(Device::Cpu)).abs().max().double_value(&[])
}

#[test]
fn training_on_the_test_device_then_its_checkpoint_predicts_the_same_on_the_cpu_and_back() {
    let dev = test_device();
    let cfg = tiny_with(&[]);
    let mut t = Trainer::new(&cfg, dev, 4);
    let (a, b) = batch(dev);
    t.train_step(&a, &b, true).unwrap();
    for _ in 0..2 {
        t.train_step(&a, &b, false).unwrap();
    }
    assert!(t.pending.iter().all(|p| p.2.device() == dev), "loss terms stay on the device until flushed");
    let last = t.flush().unwrap();
    assert!(last.iter().all(|(_, v)| v.is_finite()), "{last:?}");
    let dir = tempfile::tempdir().unwrap();
    let ckpt = t.save(dir.path(), 0).unwrap();
    let on_dev = t.predict(&a, &b).left(0);
    // Device -> CPU.
    let cpu = Networks::new(&cfg, Device::Cpu);
    checkpoint::load_networks(&cpu, &ckpt).unwrap();
    let (ac, bc) = (a.to_device(Device::Cpu), b.to_device(Device::Cpu));
    let on_cpu = cpu.predict(cfg.model.smn_input, &ac, &bc).left(0);
    let tol = if dev == Device::Cpu { 0.0 } else { 1e-3 };
    assert!(max_abs_diff(&on_dev, &on_cpu) <= tol, "device vs CPU: {}", max_abs_diff(&on_dev, &on_cpu));
    // CPU -> device: a checkpoint written from CPU networks loads on the device.
    let dir2 = tempfile::tempdir().unwrap();
    let mut t_cpu = Trainer::new(&cfg, Device::Cpu, 4);
    checkpoint::load_networks(&t_cpu.nets, &ckpt).unwrap();
    let ckpt2 = t_cpu.save(dir2.path(), 0).unwrap();
    let back = Networks::new(&cfg, dev);
    checkpoint::load_networks(&back, &ckpt2).unwrap();
    let again = back.predict(cfg.model.smn_input, &a, &b).left(0);
    assert!(max_abs_diff(&again, &on_cpu) <= tol, "CPU -> device: {}", max_abs_diff(&again, &on_cpu));
    assert_eq!(again.kind(), Kind::Float, "checkpoints stay fp32");
}

#[test]
fn bf16_training_steps_on_the_test_device_stay_finite_and_fp32_weighted() {
    let dev = test_device();
    let cfg = tiny_with(&["train.precision=\"bf16\""]);
    let mut t = Trainer::new(&cfg, dev, 4);
    let (a, b) = batch(dev);
    t.train_step(&a, &b, true).unwrap();
    for _ in 0..2 {
        t.train_step(&a, &b, false).unwrap();
    }
    let last = t.flush().unwrap();
    assert!(last.iter().all(|(_, v)| v.is_finite()), "{last:?}");
    for (_, vs) in t.nets.groups() {
        assert!(vs.variables().values().all(|v| v.kind() == Kind::Float), "weights stay fp32 under bf16");
    }
    assert_eq!(t.predict(&a, &b).left(0).kind(), Kind::Float, "disparities come out in fp32");
}
