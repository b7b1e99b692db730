//! The instruments of issue "learning to match": validation during training (metrics, references,
//! best checkpoint), the translation score, `--init`, the same-spectrum procedural control, the
//! auxiliary ramp, the one-channel NIR decoder, and the resampler's geometry.

mod common;
use common::{shared_data, tiny_run, tiny_with};
use std::path::Path;
use tch::{Device, Kind};
use xstereo::config::Spectrum;
use xstereo::data::procedural::{scene_views, scene_with};
use xstereo::infer::Model;
use xstereo::io::{resample_weights, write_png, Image};
use xstereo::models::Networks;
use xstereo::run::{train, TrainOptions, BEST_DIR, BEST_FILE, METRICS_FILE};
use xstereo::train::aux_ramp;
use xstereo::validate::{image_scores, read_aligned, supervision_ratio, Validator};

fn records(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join(METRICS_FILE)).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn resize_keeps_the_geometry_to_the_right_edge() {
    // A horizontal ramp f(x) = x, 434 -> 128 (factor 3.39) and 1241 -> 128: the area average of each
    // output pixel's footprint is its centre, (i + 0.5) * s - 0.5, to within the ramp's own steps
    // (under 0.1 px). The box shrink we had before rounded the factor down and dropped the leftover
    // columns: 1.9 px off at the right edge of 434 -> 128, 8 px at 1241 -> 128.
    for (w_in, w_out) in [(434usize, 128usize), (1241, 128), (100, 64), (64, 100)] {
        let mut img = Image::new(1, 3, w_in);
        for y in 0..3 {
            for x in 0..w_in {
                img.set(0, y, x, x as f32);
            }
        }
        let r = img.resize(w_out, 3);
        let s = w_in as f64 / w_out as f64;
        for i in 0..w_out {
            let expect = ((i as f64 + 0.5) * s - 0.5).clamp(0.0, (w_in - 1) as f64);
            let got = r.at(0, 1, i) as f64;
            assert!((got - expect).abs() < 0.1, "{w_in}->{w_out} x={i}: {got} vs {expect}");
        }
    }
    // Weights of every output sample sum to 1 and every source pixel is used when shrinking.
    for (a, b) in [(434, 128), (7, 3), (3, 7), (5, 5)] {
        let taps = resample_weights(a, b);
        for t in &taps {
            assert!((t.iter().map(|x| x.1).sum::<f32>() - 1.0).abs() < 1e-5);
        }
        if a > b {
            let mut used = vec![false; a];
            taps.iter().flatten().for_each(|(j, _)| used[*j] = true);
            assert!(used.iter().all(|u| *u), "{a}->{b}: a source pixel is dropped");
        }
    }
}

#[test]
fn area_shrink_equals_a_brute_force_area_integral() {
    // Reference: integrate the piecewise-constant source over each output footprint on a fine grid.
    let (w, h, ow, oh) = (23usize, 17usize, 7usize, 5usize);
    let mut img = Image::new(1, h, w);
    for (i, v) in img.data.iter_mut().enumerate() {
        *v = ((i * 7919) % 101) as f32 / 100.0;
    }
    let r = img.resize(ow, oh);
    let sub = 64usize;
    for oy in 0..oh {
        for ox in 0..ow {
            let (mut s, mut n) = (0f64, 0usize);
            for sy in 0..sub {
                for sx in 0..sub {
                    let fx = (ox as f64 + (sx as f64 + 0.5) / sub as f64) * w as f64 / ow as f64;
                    let fy = (oy as f64 + (sy as f64 + 0.5) / sub as f64) * h as f64 / oh as f64;
                    s += img.at(0, fy as usize, fx as usize) as f64;
                    n += 1;
                }
            }
            let expect = s / n as f64;
            assert!((r.at(0, oy, ox) as f64 - expect).abs() < 0.02, "({ox},{oy}): {} vs {expect}", r.at(0, oy, ox));
        }
    }
}

#[test]
fn procedural_right_view_can_be_vis_for_the_same_spectrum_control() {
    let v = scene_views(5, 2, 96, 64);
    let nir = scene_with(5, 2, 96, 64, Spectrum::Nir);
    let vis = scene_with(5, 2, 96, 64, Spectrum::Vis);
    assert_eq!(nir.right, v.right_nir);
    assert_eq!(vis.right, v.right_vis);
    assert_eq!(vis.right.c, 3);
    assert_eq!(vis.left, nir.left);
    assert_eq!(vis.disp, nir.disp);
}

#[test]
fn translation_scores_are_zero_and_one_for_the_same_image_and_worse_for_another() {
    let v = scene_views(3, 0, 64, 64);
    let (l1, ssim) = image_scores(&v.left_nir, &v.left_nir);
    assert!(l1 < 1e-7 && (ssim - 1.0).abs() < 1e-4, "{l1} {ssim}");
    let (l1g, ssimg) = image_scores(&v.left_vis.to_grey(), &v.left_nir);
    assert!(l1g > 0.01 && ssimg < 0.99, "grey is not the NIR: {l1g} {ssimg}");
}

#[test]
fn the_supervision_ratio_prefers_the_truth_only_for_an_image_that_matches() {
    // The true NIR of the left view against the right NIR: the appearance term at the true disparity
    // is far below the term at the mean disparity. A texture unrelated to the right view (another
    // scene's NIR) gives no preference: the ratio stays near 1.
    let wt = xstereo::losses::SmnWeights::from(&xstereo::config::LossConfig::default());
    let (mut good, mut unrelated) = (0.0, 0.0);
    for i in 0..4 {
        let v = scene_views(9, i, 96, 96);
        good += supervision_ratio(&v.left_nir, &v.right_nir, &v.disp, &wt) / 4.0;
        let other = scene_views(9, i + 10, 96, 96);
        unrelated += supervision_ratio(&other.left_nir, &v.right_nir, &v.disp, &wt) / 4.0;
    }
    assert!(good < 0.7, "true NIR: ratio {good}");
    assert!((unrelated - 1.0).abs() < 0.1, "an unrelated image: ratio {unrelated}");
}

#[test]
fn aligned_pairs_are_read_by_key_and_a_size_mismatch_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let v = scene_views(2, 0, 80, 60);
    write_png(&dir.path().join("0001_rgb.png"), &v.left_vis).unwrap();
    write_png(&dir.path().join("0001_nir.png"), &v.left_nir).unwrap();
    let pairs = read_aligned(dir.path(), 8, 64, 64).unwrap();
    assert_eq!(pairs.len(), 1);
    assert_eq!((pairs[0].vis.c, pairs[0].nir.c, pairs[0].nir.w), (3, 1, 64));
    write_png(&dir.path().join("0002_rgb.png"), &v.left_vis).unwrap();
    write_png(&dir.path().join("0002_nir.png"), &v.left_nir.resize(40, 30)).unwrap();
    let e = format!("{:#}", read_aligned(dir.path(), 8, 64, 64).err().expect("a mismatch"));
    assert!(e.contains("0002_nir.png") && e.contains("40x30"), "{e}");
    let empty = tempfile::tempdir().unwrap();
    assert!(read_aligned(empty.path(), 8, 64, 64).is_err());
}

#[test]
fn on_the_real_aligned_pairs_the_cubic_model_beats_grey() {
    let Some(root) = shared_data("aligned_rgbnir/epfl_country") else { return };
    let set = format!("data.translation_root=\"{}\"", root.display());
    let cfg = tiny_with(&[set.as_str(), "data.translation_count=6"]);
    let v = Validator::open(&cfg).unwrap().expect("a validator");
    let get = |k: &str| v.references.iter().find(|r| r.0 == k).unwrap().1;
    assert!(get("trans_real_l1_cubic") < get("trans_real_l1_grey"), "{:?}", v.references);
    assert!(get("trans_real_ssim_cubic") > 0.0);
}

#[test]
fn validation_during_training_logs_metrics_references_and_keeps_the_best_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_with(&["data.val=\"procedural\"", "data.val_count=2", "data.val_seed=99", "train.val_every=2"]);
    let run = tiny_run(dir.path(), cfg);
    let recs = records(&run);
    let refs: Vec<_> = recs.iter().filter(|r| r["kind"] == "reference").collect();
    assert_eq!(refs.len(), 1);
    for k in [
        "const_untrained_epe",
        "const_oracle_epe",
        "const_oracle_bad3",
        "trans_proc_l1_grey",
        "sup_nir_ratio_true",
        "sup_nir_ratio_grey",
        "sup_nir_ratio_colourmap",
        "trans_proc_l1_colourmap",
    ] {
        assert!(refs[0][k].as_f64().is_some_and(|v| v.is_finite()), "reference {k} missing: {}", refs[0]);
    }
    // The colour map is fitted to the scenes' own NIR, and grey is one of the maps it could have been.
    let r = |k: &str| refs[0][k].as_f64().unwrap();
    assert!(r("trans_proc_l1_colourmap") < r("trans_proc_l1_grey"), "{}", refs[0]);
    let vals: Vec<_> = recs.iter().filter(|r| r["kind"] == "val").collect();
    // tiny: 4 iterations, validation at 2 (warm-up end) and 4.
    assert_eq!(vals.iter().map(|r| r["step"].as_u64().unwrap()).collect::<Vec<_>>(), vec![2, 4]);
    // Loss records keep every term (the SMN's left-right term is smn_lr; its learning rate lr_smn).
    let last_loss = recs.iter().rev().find(|r| r["kind"].is_null()).unwrap();
    assert!(last_loss["smn_lr"].as_f64().unwrap() != last_loss["lr_smn"].as_f64().unwrap(), "{last_loss}");
    for k in
        ["val_epe", "val_rmse", "val_bad1", "val_bad2", "val_bad3", "trans_proc_l1", "trans_proc_ssim", "sup_nir_ratio"]
    {
        assert!(vals[1][k].as_f64().is_some_and(|v| v.is_finite()), "{k} missing: {}", vals[1]);
    }
    // The best checkpoint is a full checkpoint with its score, and loads for inference.
    let best = run.join(BEST_DIR);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(best.join(BEST_FILE)).unwrap()).unwrap();
    assert_eq!(meta["step"].as_u64(), Some(4), "only full iterations can be best");
    assert_eq!(meta["score"].as_f64(), vals[1]["val_epe"].as_f64());
    Model::load(&best, Device::Cpu).expect("the best checkpoint loads");
    assert!(run.join("loss_curves.png").exists());
}

#[test]
fn init_starts_from_a_checkpoints_weights_and_refuses_another_architecture() {
    let dir = tempfile::tempdir().unwrap();
    let src = tiny_run(dir.path(), tiny_with(&[]));
    let ckpt = xstereo::checkpoint::resolve(&src).unwrap();
    let run = |sets: &[&str], name: &str, init: bool| {
        train(TrainOptions {
            cfg: tiny_with(sets),
            run_dir: dir.path().join(name),
            resume: false,
            overwrite: false,
            device: Device::Cpu,
            seed: 123,
            quiet: true,
            max_steps: None,
            init: init.then(|| src.clone()),
        })
    };
    // With a learning rate of ~0, the fine-tuned weights stay the checkpoint's; without --init they are
    // a fresh initialisation of another seed.
    let tuned = run(&["train.lr=1e-20"], "tuned", true).unwrap();
    let fresh = run(&["train.lr=1e-20"], "fresh", false).unwrap();
    let load = |p: &Path| {
        let cfg = xstereo::checkpoint::read_config(p).unwrap();
        let n = Networks::new(&cfg, Device::Cpu);
        xstereo::checkpoint::load_networks(&n, p).unwrap();
        n
    };
    let (orig, t, f) = (load(&ckpt), load(&tuned), load(&fresh));
    let diff = |a: &Networks, b: &Networks| {
        let (va, vb) = (a.smn_vs.variables(), b.smn_vs.variables());
        va.iter().map(|(k, v)| (v - &vb[k]).abs().max().double_value(&[])).fold(0.0, f64::max)
    };
    assert!(diff(&orig, &t) < 1e-6, "--init did not start from the checkpoint");
    assert!(diff(&orig, &f) > 1e-3);
    // The fine-tuned run has its own schedule: it starts at step 0 and runs the whole budget.
    let st = xstereo::checkpoint::read_state(&tuned).unwrap();
    assert_eq!(st.step, 4);
    let e = format!("{:#}", run(&["model.smn_width=0.125"], "other", true).expect_err("refused"));
    assert!(e.contains("--init") && e.contains("shape mismatch"), "{e}");
}

#[test]
fn the_auxiliary_weight_ramps_in_linearly() {
    assert_eq!(aux_ramp(1, 0), 1.0);
    assert_eq!(aux_ramp(0, 10), 0.0);
    assert!((aux_ramp(5, 10) - 0.5).abs() < 1e-12);
    assert_eq!(aux_ramp(25, 10), 1.0);
}

#[test]
fn a_grey_nir_decoder_outputs_one_channel_replicated_and_trains() {
    let cfg = tiny_with(&["model.grey_nir=true"]);
    let nets = Networks::new(&cfg, Device::Cpu);
    let x = tch::Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let fb = tch::no_grad(|| nets.stn().unwrap().to_b(&x));
    assert_eq!(fb.size(), vec![1, 3, 64, 64]);
    let spread = (fb.narrow(1, 0, 1) - fb.narrow(1, 2, 1)).abs().max().double_value(&[]);
    assert_eq!(spread, 0.0);
    let fa = tch::no_grad(|| nets.stn().unwrap().to_a(&x));
    assert!((fa.narrow(1, 0, 1) - fa.narrow(1, 2, 1)).abs().max().double_value(&[]) > 0.0);
    let dir = tempfile::tempdir().unwrap();
    tiny_run(dir.path(), cfg);
}

#[test]
fn eval_scores_the_translator_on_aligned_pairs_beside_grey_and_the_cubic_model() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let aligned = dir.path().join("aligned");
    for i in 0..2 {
        let v = scene_views(4, i, 96, 64);
        write_png(&aligned.join(format!("{i:04}_rgb.png")), &v.left_vis).unwrap();
        write_png(&aligned.join(format!("{i:04}_nir.png")), &v.left_nir).unwrap();
    }
    let json = dir.path().join("t.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_xstereo"))
        .args(["eval", "--checkpoint", run.to_str().unwrap(), "--data", aligned.to_str().unwrap()])
        .args(["--format", "aligned", "--json", json.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("fake NIR") && text.contains("grey") && text.contains("cubic"), "{text}");
    let rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(rows.len(), 3);
    assert!(rows.iter().all(|r| r["l1"].as_f64().is_some_and(|v| (0.0..=1.0).contains(&v))));
}

#[test]
fn validation_renders_its_scenes_once_and_the_fit_reuses_the_matching_disparities_to_the_same_values() {
    let cfg = tiny_with(&[
        "data.val=\"procedural\"",
        "data.val_count=3",
        "data.val_seed=77",
        "loss.nir_fit=true",
        "loss.nir_fit_tile=8",
    ]);
    let mut v = Validator::open(&cfg).unwrap().expect("a validator");
    // The matching pairs are the procedural scenes as the training source renders them.
    let Some(xstereo::validate::Matching::Dense(src)) = &v.matching else { panic!("dense matching") };
    let (w, h) = (cfg.data.width as usize, cfg.data.height as usize);
    for i in 0..3 {
        let (p, q) = (src.load(i).unwrap(), scene_with(77, i as u64, w, h, Spectrum::Nir));
        assert_eq!((p.name.as_str(), &p.left, &p.right), (q.name.as_str(), &q.left, &q.right));
        assert_eq!(p.disp.as_ref().unwrap().data, q.disp.as_ref().unwrap().data);
    }
    assert!(v.shared_views && v.procedural.len() == 3);
    tch::manual_seed(5);
    let nets = Networks::new(&cfg, Device::Cpu);
    let reused = v.run(&nets, &cfg, Device::Cpu).unwrap();
    v.shared_views = false;
    let fresh = v.run(&nets, &cfg, Device::Cpu).unwrap();
    assert!(reused.iter().any(|(k, _)| k == "sup_nir_ratio_fit"), "{reused:?}");
    assert_eq!(reused, fresh);
    // The same-spectrum control's right views are VIS, not the scenes' NIR: nothing to share.
    let ctrl = tiny_with(&["data.val=\"procedural\"", "data.val_count=2", "data.procedural_right=\"vis\""]);
    assert!(!Validator::open(&ctrl).unwrap().unwrap().shared_views);
}
