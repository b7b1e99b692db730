//! Tests whose outcome depends on libtorch's global random generator (network initialisation): they
//! live in a test binary of their own and hold one lock, so that no other test draws from the generator
//! between a seed and the initialisation it seeds.

mod common;
use common::{max_abs_diff, tiny_run, tiny_with};
use std::collections::HashMap;
use std::sync::Mutex;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};
use xstereo::checkpoint;
use xstereo::train::Trainer;

static RNG: Mutex<()> = Mutex::new(());

/// The Only-SMN row (no translator, raw inputs, VIS compared with the right view directly).
const ONLY_SMN: &[&str] =
    &["model.translator=\"none\"", "model.smn_input=\"ori\"", "loss.aux=false", "loss.supervision=\"cross\""];

/// A same-spectrum pair with a constant disparity `d` px: right(x) = left(x + d).
fn constant_disparity_pair(n: i64, w: i64, h: i64, d: f64, phase: f64) -> (Tensor, Tensor) {
    let opts = (Kind::Float, Device::Cpu);
    let xs = Tensor::arange(w, opts).view([1, 1, 1, w]).expand([n, 3, h, w], false);
    let ys = Tensor::arange(h, opts).view([1, 1, h, 1]).expand([n, 3, h, w], false);
    let c = Tensor::from_slice(&[0.31f32, 0.53, 0.77]).view([1, 3, 1, 1]);
    let tex = |x: &Tensor| (x * &c + phase).sin() * ((&ys * 0.21 + phase).cos() + (x * 0.11 + &ys * 0.17).sin()) * 0.3;
    (tex(&xs.shallow_clone()), tex(&(xs + d)))
}

#[test]
fn the_smn_alone_learns_a_known_constant_disparity() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Only SMN (no translator), same-spectrum input: a 64x64 textured pair shifted by 4 px.
    let cfg = tiny_with(&[ONLY_SMN, &["model.smn_width=0.125", "train.lr=0.001"]].concat());
    let d_true = 4.0;
    let err = |t: &Trainer| {
        let (a, b) = constant_disparity_pair(1, 64, 64, d_true, 0.9);
        let d = xstereo::train::finest_pixels(&t.predict(&a, &b), 64, 64);
        // Interior columns (the left border has no match in the right view).
        (d.narrow(3, 8, 48).narrow(2, 4, 56) - d_true).abs().mean(Kind::Float).double_value(&[])
    };
    // One run of 250 steps ends anywhere from 0.3 to 2 px depending on the seed and on float rounding
    // (measured over 6 seeds), so two seeded runs are trained and the better one must be within 1 px.
    let mut best = f64::INFINITY;
    for seed in [4, 5] {
        let mut t = Trainer::new(&cfg, Device::Cpu, seed);
        let before = err(&t);
        for i in 0..250 {
            let (a, b) = constant_disparity_pair(2, 64, 64, d_true, i as f64 * 0.37);
            t.train_step(&a, &b, false).unwrap();
        }
        let after = err(&t);
        eprintln!("seed {seed}: mean |d - 4 px| before {before:.3}, after {after:.3}");
        assert!(before > 2.0, "the untrained SMN is far off ({before})");
        assert!(after < before, "seed {seed}: training made the disparity worse ({before:.3} -> {after:.3} px)");
        best = best.min(after);
    }
    assert!(best < 1.0, "the SMN did not learn the 4 px disparity: best mean error {best:.3} px (bound 1.0)");
}

#[test]
fn n_steps_equal_half_plus_resume_plus_half() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    // The SMN's cosine schedule on: its rate depends on the SMN steps done, which resume must restore.
    let cfg = tiny_with(&[
        "train.iterations=6",
        "train.warmup_iterations=2",
        "train.checkpoint_every=100",
        "train.smn_lr_schedule=cosine",
    ]);
    let one = tiny_run(&dir.path().join("one"), cfg.clone());
    let two = dir.path().join("two").join("run");
    let opts = |resume: bool, max: Option<u64>| xstereo::run::TrainOptions {
        cfg: cfg.clone(),
        run_dir: two.clone(),
        resume,
        overwrite: false,
        device: Device::Cpu,
        seed: 7,
        quiet: true,
        max_steps: max,
        init: None,
    };
    let half = xstereo::run::train(opts(false, Some(3))).unwrap();
    assert!(half.ends_with("step-00000003"), "{}", half.display());
    let end = xstereo::run::train(opts(true, None)).unwrap();
    assert!(end.ends_with("step-00000006"));
    let a = checkpoint::resolve(&one).unwrap();
    for g in ["stn", "disc", "smn", "optim"] {
        let ta: HashMap<String, Tensor> =
            Tensor::read_safetensors(a.join(format!("{g}.safetensors"))).unwrap().into_iter().collect();
        let tb: HashMap<String, Tensor> =
            Tensor::read_safetensors(end.join(format!("{g}.safetensors"))).unwrap().into_iter().collect();
        assert_eq!(ta.len(), tb.len());
        for (k, v) in &ta {
            let d = max_abs_diff(v, &tb[k]);
            assert!(d < 1e-5, "{g}/{k} differs by {d} after resume");
        }
    }
    assert_eq!(checkpoint::read_state(&a).unwrap().rng_state, checkpoint::read_state(&end).unwrap().rng_state);
    // A finished run resumes to nothing.
    let again = xstereo::run::train(opts(true, None)).unwrap();
    assert_eq!(again, end);
    // Starting over in a folder with checkpoints needs --overwrite.
    let e = format!("{:#}", xstereo::run::train(opts(false, None)).unwrap_err());
    assert!(e.contains("--resume") && e.contains("--overwrite"), "{e}");
    // The run folder has what a person looks at.
    for f in ["config.toml", "metrics.jsonl", "loss_curves.png", "samples/step-00000002.png"] {
        assert!(two.join(f).exists(), "{f} missing from the run folder");
    }
    let metrics = std::fs::read_to_string(two.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 6, "one line per logged step across both processes");
    assert!(metrics.lines().last().unwrap().contains("\"aux\""));
}

#[test]
fn the_translator_learns_a_fake_nir_closer_to_the_true_nir_than_grey() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Procedural scenes know the NIR rendering of the left view exactly; the translation score compares
    // G_B(F(left VIS)) with it. Steps 1-2 only (warm-up), tiny widths, 64x64.
    let cfg = tiny_with(&["data.val=\"procedural\"", "data.val_count=4", "data.val_seed=55", "model.stn_width=0.125"]);
    let v = xstereo::validate::Validator::open(&cfg).unwrap().unwrap();
    let grey = v.references.iter().find(|r| r.0 == "trans_proc_l1_grey").unwrap().1;
    let score = |t: &Trainer| {
        let vals = v.run(&t.nets, &cfg, Device::Cpu).unwrap();
        vals.iter().find(|r| r.0 == "trans_proc_l1").unwrap().1
    };
    let src = xstereo::data::procedural::ProceduralSource::new(16, 8, 64, 64);
    let mut t = Trainer::new(&cfg, Device::Cpu, 3);
    let before = score(&t);
    let mut rng = xstereo::rng::Rng::derive(1, &[2]);
    let prep = xstereo::data::Prepare::from_config(&cfg);
    for i in 0..40 {
        let (mut ls, mut rs) = (vec![], vec![]);
        for k in 0..2 {
            use xstereo::data::PairSource;
            let p = src.load((i * 2 + k) % 16).unwrap();
            let (l, r) = prep.apply(&p, &mut rng);
            ls.push(l.to_tensor() * 2.0 - 1.0);
            rs.push(r.to_tensor() * 2.0 - 1.0);
        }
        t.train_step(&Tensor::cat(&ls, 0), &Tensor::cat(&rs, 0), true).unwrap();
    }
    let after = score(&t);
    eprintln!("fake NIR L1 to the true NIR: untrained {before:.3}, after 40 GAN steps {after:.3}, grey {grey:.3}");
    assert!(after < before, "the GAN steps did not bring the fake NIR closer ({before:.3} -> {after:.3})");
    assert!(after < grey, "the fake NIR ({after:.3}) is not closer to the true NIR than grey ({grey:.3})");
}

/// Only SMN on same-spectrum procedural scenes (several objects in front of a slanted plane), 64x64,
/// trained 300 steps under the tiny preset plus `extra`: (validation EPE untrained, after, the oracle
/// constant's) on 8 unseen scenes.
fn varying_field_epe(extra: &[&str]) -> (f64, f64, f64) {
    let cfg = tiny_with(
        &[
            ONLY_SMN,
            &[
                "model.smn_width=0.125",
                "train.lr=0.001",
                "data.procedural_right=\"vis\"",
                "data.val=\"procedural\"",
                "data.val_count=8",
                "data.val_seed=321",
            ],
            extra,
        ]
        .concat(),
    );
    let v = xstereo::validate::Validator::open(&cfg).unwrap().unwrap();
    let oracle = v.references.iter().find(|r| r.0 == "const_oracle_epe").unwrap().1;
    let epe = |t: &Trainer| {
        let vals = v.run(&t.nets, &cfg, Device::Cpu).unwrap();
        vals.iter().find(|r| r.0 == "val_epe").unwrap().1
    };
    // 64 training scenes of another seed, rendered once.
    let scenes: Vec<(Tensor, Tensor)> = (0..64)
        .map(|i| {
            let p = xstereo::data::procedural::scene_with(17, i, 64, 64, xstereo::config::Spectrum::Vis);
            (p.left.to_tensor() * 2.0 - 1.0, p.right.to_tensor() * 2.0 - 1.0)
        })
        .collect();
    let mut t = Trainer::new(&cfg, Device::Cpu, 11);
    let before = epe(&t);
    for i in 0..300 {
        let pick: Vec<&(Tensor, Tensor)> = (0..4).map(|k| &scenes[(i * 4 + k) % 64]).collect();
        let a = Tensor::cat(&pick.iter().map(|p| p.0.shallow_clone()).collect::<Vec<_>>(), 0);
        let b = Tensor::cat(&pick.iter().map(|p| p.1.shallow_clone()).collect::<Vec<_>>(), 0);
        t.train_step(&a, &b, false).unwrap();
    }
    (before, epe(&t), oracle)
}

/// Trains `varying_field_epe` under `extra` and asserts that it matches: the EPE on unseen scenes below
/// that of each scene's mean true disparity (the best a model that does not match can do) and well below
/// the untrained network's.
fn assert_learns_the_varying_field(label: &str, extra: &[&str]) {
    let (before, after, oracle) = varying_field_epe(extra);
    eprintln!("{label} validation EPE: untrained {before:.3}, after 300 steps {after:.3}, oracle constant {oracle:.3}");
    assert!(
        after < oracle,
        "{label}: EPE {after:.3} px is not below the oracle constant's {oracle:.3} px: not matching"
    );
    assert!(after < 0.8 * before, "{label}: EPE {before:.3} -> {after:.3} px: not well below the untrained network's");
}

#[test]
fn the_smn_learns_a_varying_disparity_field_better_than_the_oracle_constant() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    // Measured: 2.12 -> 1.58 px against the oracle's 1.84 px.
    assert_learns_the_varying_field("fp32", &[]);
}

#[test]
fn bf16_training_learns_the_varying_field_as_fp32_does() {
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    // The same run in bf16 (forward passes in bfloat16, fp32 weights and Adam moments). Measured: 2.12
    // -> 1.60 px, against fp32's 1.58 px.
    assert_learns_the_varying_field("bf16", &["train.precision=\"bf16\""]);
}

#[test]
fn recomputing_step_4_translations_trains_the_same_networks_as_keeping_their_graph() {
    // The same seed, batch and two full iterations with train.aux_translations = keep / recompute
    // (one more forward pass, and step 4 one view at a time): the discriminators' and the SMN's
    // weights equal up to float rounding, and what the STN and the discriminators compute too. Those
    // two are compared through their outputs: the biases of their convolutions before an instance
    // norm have a true gradient of zero, so Adam turns the rounding noise of a reordered sum into
    // steps of the learning rate's size there (5e-4 after two iterations), which the instance norm
    // then removes.
    let _g = RNG.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b) = constant_disparity_pair(2, 64, 64, 3.0, 0.5);
    let run = |how: &str| {
        let cfg = tiny_with(&[&format!("train.aux_translations=\"{how}\"")]);
        let mut t = Trainer::new(&cfg, Device::Cpu, 3);
        for _ in 0..2 {
            t.train_step(&a, &b, false).unwrap();
        }
        t.nets
    };
    let (keep, again) = (run("keep"), run("recompute"));
    for ((name, vs), (_, vs2)) in keep.groups().into_iter().zip(again.groups()) {
        if name != "smn" {
            continue;
        }
        let (v1, v2) = (vs.variables(), vs2.variables());
        let worst = v1.iter().map(|(k, t)| max_abs_diff(t, &v2[k])).fold(0.0, f64::max);
        assert!(worst < 1e-5, "{name}: weights differ by {worst} between keep and recompute");
    }
    let translate = |n: &xstereo::models::Networks| tch::no_grad(|| n.stn().unwrap().translate_both(&a, &b));
    let ((fb1, fa1), (fb2, fa2)) = (translate(&keep), translate(&again));
    let worst = max_abs_diff(&fb1, &fb2).max(max_abs_diff(&fa1, &fa2));
    assert!(worst < 1e-5, "stn: translations differ by {worst} between keep and recompute");
    let scores = |n: &xstereo::models::Networks| {
        let g = n.gan.as_ref().unwrap();
        tch::no_grad(|| (g.d_a.forward(&a), g.d_b.forward(&b)))
    };
    let ((sa1, sb1), (sa2, sb2)) = (scores(&keep), scores(&again));
    let worst = max_abs_diff(&sa1, &sa2).max(max_abs_diff(&sb1, &sb2));
    assert!(worst < 1e-5, "disc: scores differ by {worst} between keep and recompute");
}
