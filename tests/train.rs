//! Training: each of the four steps changes only the weights it owns, warm-up leaves the SMN alone,
//! the SMN learns a known disparity, resume reproduces an uninterrupted run, checkpoints are atomic and
//! refuse another architecture by tensor name, and a dead SMN is rolled back.

mod common;
use common::{max_abs_diff, tiny_run, tiny_with};
use std::collections::HashMap;
use std::path::Path;
use tch::nn::Module;
use tch::{nn, Device, Tensor};
use xstereo::checkpoint;
use xstereo::losses::{l1, lsgan_g};
use xstereo::models::Networks;
use xstereo::run::TrainOptions;
use xstereo::train::{StepReport, Trainer};

fn snapshot(vs: &nn::VarStore) -> HashMap<String, Tensor> {
    vs.variables().into_iter().map(|(k, v)| (k, v.detach().copy())).collect()
}

/// The largest change of any tensor of `vs` since `snap`.
fn changed(vs: &nn::VarStore, snap: &HashMap<String, Tensor>) -> f64 {
    vs.variables().iter().map(|(k, v)| max_abs_diff(v, &snap[k])).fold(0.0, f64::max)
}

struct Snap {
    stn: HashMap<String, Tensor>,
    disc: HashMap<String, Tensor>,
    smn: HashMap<String, Tensor>,
}

fn snap(n: &Networks) -> Snap {
    Snap { stn: snapshot(&n.stn_vs), disc: snapshot(&n.disc_vs), smn: snapshot(&n.smn_vs) }
}

fn deltas(n: &Networks, s: &Snap) -> (f64, f64, f64) {
    (changed(&n.stn_vs, &s.stn), changed(&n.disc_vs, &s.disc), changed(&n.smn_vs, &s.smn))
}

fn batch() -> (Tensor, Tensor) {
    let src = xstereo::data::procedural::ProceduralSource::new(4, 9, 64, 64);
    let prep = xstereo::data::Prepare { size: (64, 64), crop: None, truth: false, left_nir: false };
    let hb = xstereo::data::loader::load_batch(&src, &prep, 2, 9, 0, false, &Default::default()).unwrap();
    hb.to_tensors(Device::Cpu)
}

#[test]
fn each_step_changes_only_the_weights_it_owns() {
    let cfg = tiny_with(&[]);
    let mut t = Trainer::new(&cfg, Device::Cpu, 1);
    let (a, b) = batch();
    let mut rep = StepReport::default();
    let pass = t.gan_forward(&a, &b).unwrap();

    let s = snap(&t.nets);
    t.step_discriminators(&pass, &mut rep).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(disc > 0.0 && stn == 0.0 && smn == 0.0, "step 1 (D): stn {stn} disc {disc} smn {smn}");

    let s = snap(&t.nets);
    t.step_translators(&pass, &mut rep).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(stn > 0.0 && disc == 0.0 && smn == 0.0, "step 2 (G): stn {stn} disc {disc} smn {smn}");
    assert!(t.nets.disc_vs.trainable_variables().iter().all(|v| v.requires_grad()), "D is unfrozen again after step 2");

    let s = snap(&t.nets);
    let smn_pass = t.step_smn(&a, &b, &mut rep).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(smn > 0.0 && stn == 0.0 && disc == 0.0, "step 3 (SMN): stn {stn} disc {disc} smn {smn}");

    let s = snap(&t.nets);
    t.step_aux(&a, &b, &smn_pass, &mut rep).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(stn > 0.0 && disc == 0.0 && smn == 0.0, "step 4 (aux): stn {stn} disc {disc} smn {smn}");

    let names: Vec<&str> = rep.losses.iter().map(|l| l.0).collect();
    for n in ["d", "g", "g_adv", "g_cyc", "g_rec", "smn", "smn_ap", "smn_ds", "smn_lr", "aux"] {
        assert!(names.contains(&n), "loss {n} reported: {names:?}");
    }
}

/// Two trainers (of two configs of the same networks) with the same starting weights (initialisation
/// draws from libtorch's global generator, which tests running in parallel share, so two trainers of
/// one seed may differ).
fn twins(cx: &xstereo::config::Config, cy: &xstereo::config::Config) -> (Trainer, Trainer) {
    let (x, mut y) = (Trainer::new(cx, Device::Cpu, 1), Trainer::new(cy, Device::Cpu, 1));
    y.nets.stn_vs.copy(&x.nets.stn_vs).unwrap();
    y.nets.disc_vs.copy(&x.nets.disc_vs).unwrap();
    y.nets.smn_vs.copy(&x.nets.smn_vs).unwrap();
    (x, y)
}

#[test]
fn step_2_in_two_directions_takes_the_same_step_as_the_joint_generator_loss() {
    // Step 2 differentiates each direction's terms on its own (freeing that graph) and updates once
    // on the sum: the same update as one Adam step on L_G whole, to float rounding.
    // Within a direction the graph is cut at the fake (downstream terms first, then the fake's own
    // graph with the gradient at it carried in), and under `train.gan_translations = "recompute"` the
    // B direction translates again (under `recompute_both` both, each after its downstream terms):
    // each the same update.
    for (translator, fakes) in [
        ("fcyclegan", "keep"),
        ("cyclegan", "keep"),
        ("fcyclegan", "recompute"),
        ("fcyclegan", "recompute_both"),
        ("cyclegan", "recompute_both"),
    ] {
        let cfg = tiny_with(&[
            &format!("model.translator=\"{translator}\""),
            "model.stn_colour_path=true",
            &format!("train.gan_translations=\"{fakes}\""),
        ]);
        let (mut split, mut joint) = twins(&cfg, &cfg);
        let (a, b) = batch();
        let pass = split.gan_forward(&a, &b).unwrap();
        let before = snapshot(&split.nets.stn_vs);
        split.step_translators(&pass, &mut StepReport::default()).unwrap();

        let g = joint.nets.gan.as_ref().unwrap();
        let out = g.stn.gan_forward(&pass.a_in, &pass.b_in);
        let l = &cfg.loss;
        let adv = lsgan_g(&g.d_a.forward(&out.fake_a)) + lsgan_g(&g.d_b.forward(&out.fake_b));
        let cyc = l1(&out.cyc_a, &pass.a_in) + l1(&out.cyc_b, &pass.b_in);
        let mut loss = adv * l.lambda_a + cyc * l.lambda_c;
        if let Some((ra, rb)) = &out.rec {
            loss += (l1(ra, &pass.a_in) + l1(rb, &pass.b_in)) * l.lambda_r;
        }
        joint.gan.as_mut().unwrap().opt_g.minimise(&loss);

        let moved = changed(&split.nets.stn_vs, &before);
        let apart = changed(&split.nets.stn_vs, &snapshot(&joint.nets.stn_vs));
        assert!(moved > 1e-4, "{translator}, {fakes}: step 2 moves the STN ({moved})");
        assert!(apart < 1e-6, "{translator}, {fakes}: split and joint steps differ by {apart} (moved {moved})");
    }
}

/// The largest difference between the two trainers' weights, over every network.
fn weights_apart(x: &Trainer, y: &Trainer) -> f64 {
    let stores = |t: &Trainer| [snapshot(&t.nets.stn_vs), snapshot(&t.nets.disc_vs), snapshot(&t.nets.smn_vs)];
    let (sx, sy) = (stores(x), stores(y));
    sx.iter().zip(&sy).flat_map(|(a, b)| a.iter().map(|(k, v)| max_abs_diff(v, &b[k]))).fold(0.0, f64::max)
}

#[test]
fn an_iteration_with_step_4_before_step_3s_backward_takes_the_papers_updates() {
    // `train_step` runs step 4 before the SMN's backward pass where step 4 trains through step 3's
    // translations (the SMN's disparities made without a graph first): the same four updates, and
    // the same ramp of the auxiliary loss, as the steps one after the other in the paper's order.
    let cfg = tiny_with(&["loss.aux_ramp=10", "train.smn_lr_schedule=\"cosine\"", "train.aux_translations=\"keep\""]);
    let (mut x, mut y) = twins(&cfg, &cfg);
    x.smn_steps = 10;
    y.smn_steps = 10;
    let (a, b) = batch();
    for _ in 0..2 {
        let before = snapshot(&x.nets.stn_vs);
        let rx = x.train_step(&a, &b, false).unwrap();
        let mut ry = StepReport::default();
        let pass = y.gan_forward(&a, &b).unwrap();
        y.step_discriminators(&pass, &mut ry).unwrap();
        y.step_translators(&pass, &mut ry).unwrap();
        let smn = y.step_smn(&a, &b, &mut ry).unwrap();
        y.step_aux(&a, &b, &smn, &mut ry).unwrap();
        assert!(changed(&x.nets.stn_vs, &before) > 1e-4, "the iteration moves the STN");
        let apart = weights_apart(&x, &y);
        assert!(apart < 1e-7, "step 4 first and the paper's order differ by {apart}");
        let names = |r: &StepReport| r.losses.iter().map(|l| l.0).collect::<Vec<_>>();
        assert_eq!(names(&rx), names(&ry), "the same terms in the same order");
        let aux = |r: &StepReport| r.losses.iter().find(|l| l.0 == "aux").unwrap().1.double_value(&[]);
        assert!((aux(&rx) - aux(&ry)).abs() <= 1e-6 * aux(&ry).abs(), "aux {} against {}", aux(&rx), aux(&ry));
        assert!(rx.step_s[2] > 0.0 && rx.step_s[3] > 0.0, "both steps timed: {:?}", rx.step_s);
    }
}

#[test]
fn recomputing_step_2s_translations_takes_the_same_steps() {
    // `train.gan_translations = "recompute"`: step 1's fake VIS without a graph, step 2's B direction
    // translating again with one; `recompute_both`: both fakes without a graph, each direction of
    // step 2 translating again after its downstream terms. Steps 1 and 2 update as with the graphs
    // kept, to float rounding (without a graph the residual blocks may take another Winograd form).
    let keep = tiny_with(&["train.gan_translations=\"keep\""]);
    for other in ["recompute", "recompute_both"] {
        let cfg = tiny_with(&[&format!("train.gan_translations=\"{other}\"")]);
        let (mut x, mut y) = twins(&keep, &cfg);
        let (a, b) = batch();
        let before = snapshot(&x.nets.stn_vs);
        for t in [&mut x, &mut y] {
            let mut rep = StepReport::default();
            let pass = t.gan_forward(&a, &b).unwrap();
            let reuse = t.cfg.train.gan_translations;
            assert_eq!(pass.fake_a.fake_c.requires_grad(), reuse.keeps(true), "{reuse:?}: the fake VIS's graph");
            assert_eq!(pass.fake_b.fake_c.requires_grad(), reuse.keeps(false), "{reuse:?}: the fake NIR's graph");
            t.step_discriminators(&pass, &mut rep).unwrap();
            t.step_translators(&pass, &mut rep).unwrap();
        }
        let moved = changed(&x.nets.stn_vs, &before);
        let apart = weights_apart(&x, &y);
        assert!(moved > 1e-4 && apart < 1e-5 * moved.max(1.0), "keep and {other} differ by {apart} (moved {moved})");
    }
}

#[test]
fn aux_with_the_true_disparity_trains_the_stn_and_needs_the_batch_truth() {
    let cfg = tiny_with(&["loss.aux_disparity=truth", "loss.aux_lowpass=4"]);
    let mut t = Trainer::new(&cfg, Device::Cpu, 1);
    let src = xstereo::data::procedural::ProceduralSource::new(4, 9, 64, 64);
    let prep = xstereo::data::Prepare::from_config(&cfg);
    assert!(prep.truth, "the config asks the loader for the truth");
    let hb = xstereo::data::loader::load_batch(&src, &prep, 2, 9, 0, false, &Default::default()).unwrap();
    let (a, b) = hb.to_tensors(Device::Cpu);
    let mut rep = StepReport::default();
    let smn_pass = t.step_smn(&a, &b, &mut rep).unwrap();
    let e = format!("{:#}", t.step_aux(&a, &b, &smn_pass, &mut rep).unwrap_err());
    assert!(e.contains("aux_disparity") && e.contains("no true disparities"), "{e}");
    t.truth = hb.disp_tensor(Device::Cpu);
    let s = snap(&t.nets);
    t.step_aux(&a, &b, &smn_pass, &mut rep).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(stn > 0.0 && disc == 0.0 && smn == 0.0, "step 4 (aux, truth): stn {stn} disc {disc} smn {smn}");
    let aux = rep.losses.iter().find(|l| l.0 == "aux").expect("aux reported").1.double_value(&[]);
    assert!(aux.is_finite() && aux > 0.0, "aux loss {aux}");
}

#[test]
fn the_nir_oracle_supervises_the_smn_with_the_left_nir_and_needs_the_batch_to_have_it() {
    // Only SMN (VIS left, NIR right as inputs): its appearance term compares the right NIR with the
    // left view's NIR rendering under the oracle, and with the raw VIS without it.
    let sets = ["model.translator=\"none\"", "model.smn_input=\"ori\"", "loss.supervision=\"cross\"", "loss.aux=false"];
    let plain = tiny_with(&sets);
    let mut with: Vec<&str> = sets.to_vec();
    with.push("loss.nir_oracle=true");
    let cfg = tiny_with(&with);
    let src = xstereo::data::procedural::ProceduralSource::new(4, 9, 64, 64);
    let prep = xstereo::data::Prepare::from_config(&cfg);
    assert!(prep.left_nir, "the config asks the loader for the left NIR");
    let hb = xstereo::data::loader::load_batch(&src, &prep, 2, 9, 0, false, &Default::default()).unwrap();
    let (a, b) = hb.to_tensors(Device::Cpu);
    let mut rep = StepReport::default();
    let mut t = Trainer::new(&cfg, Device::Cpu, 1);
    let e = format!("{:#}", t.step_smn(&a, &b, &mut rep).err().expect("no left NIR in the trainer"));
    assert!(e.contains("nir_oracle"), "{e}");
    t.left_nir = hb.left_nir_tensor(Device::Cpu);
    let ap = |t: &mut Trainer| {
        let mut rep = StepReport::default();
        t.step_smn(&a, &b, &mut rep).unwrap();
        rep.losses.iter().find(|l| l.0 == "smn_ap").expect("smn_ap reported").1.double_value(&[])
    };
    let oracle = ap(&mut t);
    let cross = ap(&mut Trainer::new(&plain, Device::Cpu, 1));
    // Same seed, same untrained SMN: only the left image of the appearance term differs, and the
    // NIR rendering of the left view is far closer to the right NIR than the VIS image is.
    assert!(oracle < 0.8 * cross, "appearance under the oracle {oracle}, against the raw VIS {cross}");
}

#[test]
fn warmup_leaves_the_smn_untouched_and_a_full_step_trains_it() {
    let cfg = tiny_with(&[]);
    let mut t = Trainer::new(&cfg, Device::Cpu, 2);
    let (a, b) = batch();
    let s = snap(&t.nets);
    let rep = t.train_step(&a, &b, true).unwrap();
    let (stn, disc, smn) = deltas(&t.nets, &s);
    assert!(stn > 0.0 && disc > 0.0);
    assert_eq!(smn, 0.0, "warm-up must not train the SMN");
    assert_eq!(rep.step_s[2], 0.0);
    assert_eq!(t.opt_s.t, 0);
    let s = snap(&t.nets);
    t.train_step(&a, &b, false).unwrap();
    assert!(deltas(&t.nets, &s).2 > 0.0);
    assert_eq!(t.step, 2);
}

#[test]
fn every_ablation_row_trains() {
    let dir = common::repo().join("configs/ablations");
    let (a, b) = batch();
    let rows = ["only_smn", "stn_smn", "stnf_smn", "stnf_smn_aux_ori", "stnf_smn_aux"];
    // Every row as the paper has it, and with the SMN's NIR term against the per-image colour fit.
    for (row, fit) in rows.iter().flat_map(|r| [(*r, false), (*r, true)]) {
        let cfg = xstereo::config::Config::load(
            Some(&common::repo().join("configs/tiny.toml")),
            &[dir.join(format!("{row}.toml"))],
            &[format!("loss.nir_fit={fit}")],
        )
        .unwrap();
        let mut t = Trainer::new(&cfg, Device::Cpu, 3);
        let s = snap(&t.nets);
        let rep = t.train_step(&a, &b, false).unwrap();
        let (stn, disc, smn) = deltas(&t.nets, &s);
        assert!(smn > 0.0, "{row} (nir_fit {fit}): SMN trains");
        let v = rep.losses.iter().find(|l| l.0 == "smn").expect("smn reported").1.double_value(&[]);
        assert!(v.is_finite(), "{row} (nir_fit {fit}): SMN loss {v}");
        let has_aux = rep.losses.iter().any(|l| l.0 == "aux");
        assert_eq!(has_aux, cfg.loss.aux, "{row}: the aux step runs iff configured");
        if row == "only_smn" {
            assert!(t.nets.gan.is_none() && stn == 0.0 && disc == 0.0);
        } else {
            assert!(stn > 0.0 && disc > 0.0, "{row}: STN and D train");
        }
    }
}

#[test]
fn a_cut_off_checkpoint_write_does_not_replace_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let good = checkpoint::resolve(&run).unwrap();
    assert!(good.ends_with("step-00000004"));
    // A process killed mid-write leaves a temporary folder, and a folder without its state file.
    let ck = run.join("checkpoints");
    std::fs::create_dir_all(ck.join(".tmp-step-00000006-999")).unwrap();
    std::fs::copy(good.join("smn.safetensors"), ck.join(".tmp-step-00000006-999/smn.safetensors")).unwrap();
    std::fs::create_dir_all(ck.join("step-00000008")).unwrap();
    std::fs::write(ck.join("step-00000008/smn.safetensors"), b"truncated").unwrap();
    assert_eq!(checkpoint::resolve(&run).unwrap(), good, "only finished checkpoints count");
    assert_eq!(checkpoint::list(&run).last().unwrap().0, 4);
    // Resume continues from the last good one.
    let cfg = tiny_with(&["train.iterations=5"]);
    let end = xstereo::run::train(xstereo::run::TrainOptions {
        cfg,
        run_dir: run.clone(),
        resume: true,
        overwrite: false,
        device: Device::Cpu,
        seed: 7,
        quiet: true,
        max_steps: None,
        init: None,
    })
    .unwrap();
    assert!(end.ends_with("step-00000005"));
    // keep_checkpoints = 2 in the tiny preset.
    let kept: Vec<u64> = checkpoint::list(&run).iter().map(|c| c.0).collect();
    assert_eq!(kept, vec![4, 5]);
}

#[test]
fn a_checkpoint_from_another_architecture_is_refused_with_tensor_names() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let ck = checkpoint::resolve(&run).unwrap();
    let wider = Networks::new(&tiny_with(&["model.smn_width=0.125"]), Device::Cpu);
    let e = format!("{:#}", checkpoint::load_networks(&wider, &ck).unwrap_err());
    assert!(e.contains("shape mismatch") && e.contains("smn.conv1.weight"), "{e}");
    let cyc = Networks::new(&tiny_with(&["model.translator=\"cyclegan\""]), Device::Cpu);
    let e = format!("{:#}", checkpoint::load_networks(&cyc, &ck).unwrap_err());
    assert!(
        e.contains("missing from the file")
            && e.contains("g_ab.")
            && e.contains("not in the network")
            && e.contains("f."),
        "{e}"
    );
    // An incomplete folder names the missing file.
    std::fs::remove_file(ck.join("disc.safetensors")).unwrap();
    let same = Networks::new(&tiny_with(&[]), Device::Cpu);
    let e = format!("{:#}", checkpoint::load_networks(&same, &ck).unwrap_err());
    assert!(e.contains("disc.safetensors") && e.contains("missing"), "{e}");
}

#[test]
fn a_non_finite_loss_stops_with_the_step_and_term() {
    let cfg = tiny_with(&[]);
    let mut t = Trainer::new(&cfg, Device::Cpu, 5);
    let (a, b) = batch();
    // Two good iterations: their terms wait on the device, and one flush reads them all back.
    t.train_step(&a, &b, false).unwrap();
    t.train_step(&a, &b, false).unwrap();
    let per_step = t.pending.len() / 2;
    assert!(per_step >= 10 && t.pending.iter().filter(|p| p.0 == 1).count() == per_step, "{}", t.pending.len());
    let last = t.flush().unwrap();
    assert!(t.pending.is_empty());
    assert_eq!(last.len(), per_step, "flush returns the last iteration's terms");
    assert!(last.iter().any(|(k, v)| *k == "smn" && v.is_finite()));
    // A non-finite iteration: the guard at the next flush names its step and term, and no checkpoint
    // is written after it.
    let bad = &a * f64::NAN;
    t.train_step(&bad, &b, false).unwrap();
    t.train_step(&a, &b, false).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let e = format!("{:#}", t.save(dir.path(), 0).unwrap_err());
    assert!(e.contains("non-finite loss at step 2") && e.contains("d ="), "{e}");
    assert!(!dir.path().join("checkpoints").exists(), "no checkpoint after a non-finite loss");
    let e = format!("{:#}", t.flush().unwrap_err());
    assert!(e.contains("non-finite loss at step 2") && e.contains("d ="), "{e}");
    assert!(t.nets.disc_vs.trainable_variables().iter().all(|v| v.requires_grad()));
}

/// Adam by the formula of Kingma & Ba, one scalar at a time, in f64 (the VarStore holds f32: 1e-6):
/// the parameter and its first moment after `grads`, the first of them at optimiser step `first_step`.
fn adam_reference(grads: &[f64], p0: f64, first_step: i32, lr: f64, b1: f64, b2: f64, eps: f64) -> (f64, f64) {
    let (mut p, mut m, mut v) = (p0, 0.0, 0.0);
    for (k, g) in grads.iter().enumerate() {
        let t = first_step + k as i32;
        m = b1 * m + (1.0 - b1) * g;
        v = b2 * v + (1.0 - b2) * g * g;
        p -= lr * (m / (1.0 - b1.powi(t))) / ((v / (1.0 - b2.powi(t))).sqrt() + eps);
    }
    (p, m)
}

#[test]
fn adam_follows_the_formula_with_flat_moments_and_skips_parameters_without_gradients() {
    use xstereo::adam::Adam;
    let vs = nn::VarStore::new(Device::Cpu);
    let a = vs.root().var_copy("a", &Tensor::from_slice(&[0.5f64, -1.0, 2.0]));
    let b = vs.root().var_copy("b", &Tensor::from_slice(&[3.0f64]).view([1, 1]));
    let (lr, b1, b2, eps) = (0.1, 0.5, 0.999, 1e-8);
    let mut opt = Adam::new("t", &vs, lr, (b1, b2), eps);
    // Step 1 reaches only `a` (b has no gradient yet and must not move); steps 2-3 reach both.
    let ga = [[1.0, -2.0, 0.5], [0.3, 0.3, -4.0], [-1.0, 0.0, 2.0]];
    let gb = [0.7, -0.2];
    for (s, g) in ga.iter().enumerate() {
        let mut loss = (&a * Tensor::from_slice(g)).sum(tch::Kind::Double);
        if s > 0 {
            loss += (&b * gb[s - 1]).sum(tch::Kind::Double);
        }
        opt.minimise(&loss);
        if s == 0 {
            assert_eq!(b.double_value(&[0, 0]), 3.0, "a parameter without a gradient moved");
        }
    }
    for i in 0..3 {
        let (want, _) = adam_reference(&[ga[0][i], ga[1][i], ga[2][i]], [0.5, -1.0, 2.0][i], 1, lr, b1, b2, eps);
        assert!((a.double_value(&[i as i64]) - want).abs() < 1e-6, "a[{i}]: {} vs {want}", a.double_value(&[i as i64]));
    }
    // b's moments start at its first gradient (step 2); the bias correction uses the optimiser's step
    // count (torch.optim.Adam counts per parameter; in training every parameter of a step has a
    // gradient from the first step on, so the two agree there).
    let (p, m) = adam_reference(&gb, 3.0, 2, lr, b1, b2, eps);
    assert!((b.double_value(&[0, 0]) - p).abs() < 1e-6, "b: {} vs {p}", b.double_value(&[0, 0]));
    // The saved moments are the flat vectors' slices, in each parameter's shape.
    let state: HashMap<String, Tensor> = opt.state().into_iter().collect();
    assert_eq!(state["t.m.b"].size(), vec![1, 1]);
    assert!((state["t.m.b"].double_value(&[0, 0]) - m).abs() < 1e-6);
}

/// Every prediction layer pr_k outputs -1000 (zero weights, bias -1000): eta * raw < 0 at every pixel
/// of every scale, so every disparity sits at the head's lower bound (the collapse the protocol's full
/// method met at step 2,200, README E30).
fn kill_the_head(n: &Networks) {
    tch::no_grad(|| {
        for (name, mut v) in n.smn_vs.variables() {
            if name.starts_with("smn.pr") {
                let _ = v.fill_(if name.ends_with("bias") { -1000.0 } else { 0.0 });
            }
        }
    });
}

#[test]
fn a_head_pushed_out_of_range_is_reported_and_gets_no_gradient() {
    let cfg = tiny_with(&[]);
    let (a, b) = batch();
    let read =
        |rep: &StepReport| rep.losses.iter().find(|l| l.0 == "smn_clamped").map(|l| l.1.double_value(&[])).unwrap();
    let mut rep = StepReport::default();
    Trainer::new(&cfg, Device::Cpu, 1).step_smn(&a, &b, &mut rep).unwrap();
    let alive = read(&rep);
    // A fresh trainer (Adam without moments, so a zero gradient moves nothing), its head killed.
    let mut t = Trainer::new(&cfg, Device::Cpu, 1);
    kill_the_head(&t.nets);
    let s = snap(&t.nets);
    let mut rep = StepReport::default();
    t.step_smn(&a, &b, &mut rep).unwrap();
    let (_, _, smn) = deltas(&t.nets, &s);
    assert!(alive < 0.5, "a fresh head is mostly in range: clamped share {alive}");
    assert_eq!(read(&rep), 1.0, "every disparity at the bound, and reported so");
    assert_eq!(smn, 0.0, "the clamp passes no gradient: the dead SMN's weights stay");
}

#[test]
fn stn_every_runs_the_translator_steps_on_every_kth_full_iteration_and_the_smn_on_each() {
    let cfg = tiny_with(&["train.stn_every=3"]);
    let mut t = Trainer::new(&cfg, Device::Cpu, 2);
    let (a, b) = batch();
    t.train_step(&a, &b, true).unwrap();
    let mut stn_ran = vec![];
    for _ in 0..6 {
        let s = snap(&t.nets);
        let rep = t.train_step(&a, &b, false).unwrap();
        let (stn, disc, smn) = deltas(&t.nets, &s);
        assert!(smn > 0.0, "the SMN steps on every full iteration");
        assert_eq!(stn > 0.0, disc > 0.0, "steps 1-2 run together (stn {stn}, disc {disc})");
        assert_eq!(rep.step_s[0] > 0.0, stn > 0.0, "step 1's time is reported exactly when it ran");
        stn_ran.push(stn > 0.0);
    }
    assert_eq!(stn_ran, [true, false, false, true, false, false], "full iterations 0 and 3 of 0..6");
    // The last iteration had no translator step: the log still carries the translator's latest terms.
    let logged: Vec<&str> = t.flush().unwrap().into_iter().map(|(k, _)| k).collect();
    for k in ["d", "g", "smn", "aux"] {
        assert!(logged.contains(&k), "{k} logged: {logged:?}");
    }
    let g = t.gan.as_ref().unwrap();
    assert_eq!((t.opt_s.t, g.opt_d.t, g.opt_g.t, g.opt_aux.as_ref().unwrap().t), (6, 3, 3, 2));
}

#[test]
fn the_cosine_schedule_lowers_the_smn_rate_by_its_formula_and_leaves_the_gan_rates() {
    use xstereo::adam::cosine_lr;
    assert_eq!(cosine_lr(1e-3, 0, 4), 1e-3);
    assert!((cosine_lr(1.0, 2, 4) - 0.5).abs() < 1e-12, "half-way is half the rate");
    let last = cosine_lr(1.0, 3, 4);
    assert!(last > 0.0 && last < 0.2, "the last step of the budget: {last}");
    assert_eq!(cosine_lr(1.0, 9, 4), last, "beyond the budget the rate stays at the last step's");

    let (a, b) = batch();
    let rates = |sets: &[&str]| {
        let cfg = tiny_with(sets);
        let mut t = Trainer::new(&cfg, Device::Cpu, 3);
        t.smn_steps = 4;
        let mut out = vec![];
        for _ in 0..3 {
            t.train_step(&a, &b, false).unwrap();
            let g = t.gan.as_ref().unwrap();
            assert_eq!((g.opt_d.lr, g.opt_g.lr), (cfg.train.lr, cfg.train.lr), "the GAN steps keep train.lr");
            out.push(t.opt_s.lr);
        }
        out
    };
    let base = 4e-4;
    let cosine = rates(&["train.smn_lr=4e-4", "train.smn_lr_schedule=cosine"]);
    for (k, lr) in cosine.iter().enumerate() {
        let want = cosine_lr(base, k as u64, 4);
        assert!((lr - want).abs() < 1e-15, "SMN step {k}: rate {lr}, the schedule says {want}");
    }
    assert!(cosine[0] > cosine[1] && cosine[1] > cosine[2], "{cosine:?}");
    assert_eq!(rates(&["train.smn_lr=4e-4"]), vec![base; 3], "the constant schedule keeps smn_lr");
}

/// `run::train`'s options for the rollback tests: `cfg` on the CPU, seed 7, quiet.
fn rollback_opts(cfg: &xstereo::config::Config, run: &Path, resume: bool, max_steps: Option<u64>) -> TrainOptions {
    TrainOptions {
        cfg: cfg.clone(),
        run_dir: run.to_path_buf(),
        resume,
        overwrite: false,
        device: Device::Cpu,
        seed: 7,
        quiet: true,
        max_steps,
        init: None,
    }
}

/// The records of a run's `metrics.jsonl`.
fn metrics_records(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// Trains `cfg` for four steps into `run` (checkpoints every 2), damages the step-4 checkpoint's head
/// with `damage`, and rewrites the logged shares at the head's bounds (a fresh tiny head has about half
/// of its disparities there, so its own shares are rewritten): healthy (0.02) at steps 1-2, `later` at
/// 3-4. Returns the trainer restored from step 4 (its optimisers as there).
fn damaged_after_step_4(cfg: &xstereo::config::Config, run: &Path, damage: impl Fn(&Networks), later: f64) -> Trainer {
    xstereo::run::train(rollback_opts(cfg, run, false, Some(4))).unwrap();
    let mut t = Trainer::new(cfg, Device::Cpu, 7);
    t.restore(&checkpoint::step_dir(run, 4)).unwrap();
    damage(&t.nets);
    t.save(run, 0).unwrap();
    let rewritten: Vec<String> = metrics_records(run)
        .into_iter()
        .map(|mut r| {
            if r.get("smn_clamped").is_some() {
                r["smn_clamped"] = serde_json::json!(if r["step"].as_u64().unwrap() <= 2 { 0.02 } else { later });
            }
            r.to_string()
        })
        .collect();
    std::fs::write(run.join("metrics.jsonl"), rewritten.join("\n") + "\n").unwrap();
    t
}

#[test]
fn a_dead_smn_is_rolled_back_to_its_last_healthy_checkpoint_with_half_the_learning_rate() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = tiny_with(&[
        "train.iterations=8",
        "train.warmup_iterations=0",
        "train.checkpoint_every=2",
        "train.keep_checkpoints=3",
        "train.log_every=1",
    ]);
    let records = || metrics_records(&run);
    // The SMN dies between the checkpoints of steps 2 and 4: the step-4 checkpoint holds a dead head,
    // and the log is that of such a run: healthy at steps 1-2, dying at 3-4 (neither healthy nor dead
    // yet).
    let t = damaged_after_step_4(&cfg, &run, kill_the_head, 0.5);
    assert_eq!(records().iter().filter(|r| r.get("smn_clamped").is_some()).count(), 4);
    // Resumed, the first iteration finds the SMN dead and goes back to step 2 with half the rate.
    xstereo::run::train(rollback_opts(&cfg, &run, true, None)).unwrap();
    let all = records();
    let rollbacks: Vec<&serde_json::Value> = all.iter().filter(|r| r["kind"] == "rollback").collect();
    assert_eq!(rollbacks.len(), 1, "{all:?}");
    assert_eq!(rollbacks[0]["step"], 2);
    assert_eq!(rollbacks[0]["from_step"], 5.0);
    assert_eq!(rollbacks[0]["smn_lr_scale"], 0.5);
    let state = checkpoint::read_state(&checkpoint::step_dir(&run, 8)).unwrap();
    assert_eq!((state.step, state.rollbacks, state.smn_lr_scale), (8, 1, 0.5));
    // From the rollback on: the SMN alive again, at half the config's learning rate.
    let after: Vec<&serde_json::Value> =
        all.iter().skip_while(|r| r["kind"] != "rollback").skip(1).filter(|r| r.get("smn_clamped").is_some()).collect();
    assert_eq!(after.iter().map(|r| r["step"].as_u64().unwrap()).collect::<Vec<_>>(), [3, 4, 5, 6, 7, 8]);
    let base = t.opt_s.lr;
    for r in after {
        assert!(r["smn_clamped"].as_f64().unwrap() < 0.99, "{r}");
        assert!((r["lr_smn"].as_f64().unwrap() - 0.5 * base).abs() < 1e-12, "{r}");
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// The finest prediction layer's channel `ch` (0: the left view's disparity, 1: the right's) outputs
/// `raw` everywhere (zero weights, bias `raw`), so the disparity there is clamp(eta * raw, 0, 1).
fn set_finest_channel(n: &Networks, ch: i64, raw: f64) {
    tch::no_grad(|| {
        for (name, v) in n.smn_vs.variables() {
            if name == "smn.pr1.bias" || name == "smn.pr1.weight" {
                let _ = v.narrow(0, ch, 1).fill_(if name.ends_with("bias") { raw } else { 0.0 });
            }
        }
    });
}

#[test]
fn a_blow_up_short_of_death_rolls_back_only_over_train_rollback_clamped() {
    let dir = tempfile::tempdir().unwrap();
    let sets = ["train.iterations=6", "train.warmup_iterations=0", "train.checkpoint_every=2", "train.log_every=1"];
    let cfg_at = |extra: &[&str]| tiny_with(&[&sets[..], extra].concat());
    // A tiny head's own share at the bounds varies with the threads (0.2 to 0.96 seen), so the head is
    // set by hand: at step 2 healthy (both disparities at half the width, none at the bounds), at step
    // 4 blown up short of death (the left's in range, all of the right's at the lower bound: half of
    // the finest disparities), and the log rewritten as healthy at steps 1-2.
    let run = dir.path().join("run");
    let cfg = cfg_at(&[]);
    let mid = 0.5 / cfg.model.eta;
    let blown_up = |n: &Networks| {
        set_finest_channel(n, 0, mid);
        set_finest_channel(n, 1, -1000.0);
    };
    damaged_after_step_4(&cfg, &run, blown_up, 0.3);
    let mut t = Trainer::new(&cfg, Device::Cpu, 7);
    t.restore(&checkpoint::step_dir(&run, 2)).unwrap();
    set_finest_channel(&t.nets, 0, mid);
    set_finest_channel(&t.nets, 1, mid);
    t.save(&run, 0).unwrap();
    let (kept, rolled) = (dir.path().join("kept"), dir.path().join("rolled"));
    copy_dir(&run, &kept);
    copy_dir(&run, &rolled);
    // With the default (0.99, a dead SMN only) the run goes on through the blow-up.
    xstereo::run::train(rollback_opts(&cfg, &kept, true, None)).unwrap();
    let all = metrics_records(&kept);
    assert!(all.iter().all(|r| r["kind"] != "rollback"), "{all:?}");
    let share =
        all.iter().find(|r| r["step"] == 5 && r.get("smn_clamped").is_some()).unwrap()["smn_clamped"].as_f64().unwrap();
    assert!((0.5..0.6).contains(&share), "half of the disparities at the bounds, the left's in range: {share}");
    // At 0.4 the same run goes back to step 2 (healthy), once, with half the SMN's rate.
    xstereo::run::train(rollback_opts(&cfg_at(&["train.rollback_clamped=0.4"]), &rolled, true, None)).unwrap();
    let all = metrics_records(&rolled);
    let rollbacks: Vec<&serde_json::Value> = all.iter().filter(|r| r["kind"] == "rollback").collect();
    assert_eq!(rollbacks.len(), 1, "{all:?}");
    assert_eq!((rollbacks[0]["step"].as_u64(), rollbacks[0]["from_step"].as_f64()), (Some(2), Some(5.0)));
    assert_eq!(rollbacks[0]["smn_lr_scale"], 0.5);
    let state = checkpoint::read_state(&checkpoint::step_dir(&rolled, 6)).unwrap();
    assert_eq!((state.step, state.rollbacks, state.smn_lr_scale), (6, 1, 0.5));
}

#[test]
fn the_curves_leave_out_what_a_rollback_superseded_and_mark_its_step() {
    let text = [
        r#"{"step":10,"phase":"full","smn":1.0}"#,
        r#"{"step":20,"phase":"full","smn":0.9}"#,
        r#"{"step":30,"phase":"full","smn":5.0}"#,
        r#"{"step":20,"kind":"val","val_epe":2.0}"#,
        r#"{"step":20,"kind":"rollback","from_step":30.0,"smn_clamped":1.0,"smn_lr_scale":0.5}"#,
        r#"{"step":30,"phase":"full","smn":0.8}"#,
    ]
    .join("\n");
    let c = xstereo::run::curves_of(&text);
    let smn = &c.series.iter().find(|s| s.0 == "smn").unwrap().1;
    assert_eq!(smn, &[(10.0, 1.0), (20.0, 0.9), (30.0, 0.8)], "the dead step-30 point is gone, the rerun's is there");
    assert!(
        c.series.iter().all(|s| !["from_step", "smn_lr_scale"].contains(&s.0.as_str())),
        "no rollback fields as terms"
    );
    assert_eq!(c.markers, [(20.0, "ROLLBACK".to_string())]);
}

#[test]
fn the_trainer_resolves_auto_translations_by_the_input_size() {
    // tiny's 64x64 batch 2 at 1/16 width keeps both graphs; an explicit choice is kept as it is.
    let t = Trainer::new(&tiny_with(&[]), Device::Cpu, 1);
    assert_eq!(t.cfg.train.gan_translations, xstereo::config::GanTranslations::Keep);
    assert_eq!(t.cfg.train.aux_translations, xstereo::config::Reuse::Keep);
    let t = Trainer::new(&tiny_with(&["train.aux_translations=\"recompute\""]), Device::Cpu, 1);
    assert_eq!(t.cfg.train.aux_translations, xstereo::config::Reuse::Recompute);
}
