//! The config layer: presets and overlays parse, unknown keys and bad values are rejected by name,
//! overlays and --set merge in order.

mod common;
use common::repo;
use std::path::Path;
use xstereo::config::{Config, SmnInput, Supervision, Translator};

const NONE: &[&Path] = &[];

#[test]
fn defaults_are_the_papers_values() {
    let c = Config::default();
    c.validate().unwrap();
    assert_eq!(c.model.translator, Translator::Fcyclegan);
    assert_eq!((c.data.width, c.data.height), (512, 384));
    assert_eq!(c.train.batch, 16);
    assert_eq!(c.train.lr, 2e-4);
    assert_eq!((c.loss.lambda_c, c.loss.lambda_r, c.loss.lambda_a, c.loss.lambda_d), (10.0, 5.0, 1.0, 1.0));
    assert_eq!((c.loss.alpha_ap, c.loss.alpha_ds, c.loss.alpha_lr, c.loss.alpha_aux), (1.0, 0.2, 0.1, 20.0));
    assert_eq!(c.model.eta, 0.008);
    assert_eq!((c.train.warmup_epochs, c.train.epochs), (15, 10));
    assert_eq!((c.loss.aux_disparity, c.loss.aux_lowpass), (xstereo::config::AuxDisparity::Smn, 1));
}

#[test]
fn every_preset_parses_and_paper_toml_equals_the_defaults_but_data() {
    for name in ["paper", "cpu-small", "tiny"] {
        let c = Config::load(Some(&repo().join(format!("configs/{name}.toml"))), NONE, &[])
            .unwrap_or_else(|e| panic!("{name}: {e:#}"));
        c.validate().unwrap();
    }
    let paper = Config::load(Some(&repo().join("configs/paper.toml")), NONE, &[]).unwrap();
    let mut d = Config::default();
    d.data.format = paper.data.format;
    d.data.root = paper.data.root.clone();
    assert_eq!(paper, d, "configs/paper.toml and the built-in defaults disagree");
}

#[test]
fn every_ablation_overlay_parses_over_every_preset() {
    let dir = repo().join("configs/ablations");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        for preset in ["paper", "cpu-small", "tiny"] {
            Config::load(Some(&repo().join(format!("configs/{preset}.toml"))), &[&p], &[])
                .unwrap_or_else(|e| panic!("{}: {e:#}", p.display()));
        }
        n += 1;
    }
    assert_eq!(n, 5, "one overlay per row of the ablation table");
    let only = Config::load(Some(&repo().join("configs/tiny.toml")), &[&dir.join("only_smn.toml")], &[]).unwrap();
    assert_eq!(only.model.translator, Translator::None);
    assert_eq!(only.model.smn_input, SmnInput::Ori);
    assert_eq!(only.loss.supervision, Supervision::Cross);
    assert!(!only.loss.aux);
}

#[test]
fn unknown_key_is_rejected_with_its_name_and_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[train]\nlearning_rate = 0.1\n").unwrap();
    let e = format!("{:#}", Config::load(Some(&p), NONE, &[]).unwrap_err());
    assert!(e.contains("learning_rate"), "{e}");
    assert!(e.contains("bad.toml"), "{e}");
    let e = format!("{:#}", Config::load(None, NONE, &["model.widht=2".to_string()]).unwrap_err());
    assert!(e.contains("widht"), "{e}");
    let p2 = dir.path().join("bad2.toml");
    std::fs::write(&p2, "[modle]\ntranslator = \"none\"\n").unwrap();
    let e = format!("{:#}", Config::load(Some(&p2), NONE, &[]).unwrap_err());
    assert!(e.contains("modle"), "{e}");
}

#[test]
fn bad_values_are_rejected_with_the_key() {
    let cases = [
        ("data.width=500", "data.width"),
        ("model.translator=\"pix2pix\"", "pix2pix"),
        ("train.batch=0", "train.batch"),
        ("loss.ssim_window=4", "loss.ssim_window"),
        ("train.flip_prob=2.0", "train.flip_prob"),
        ("model.stn_width=-1", "model.stn_width"),
        ("loss.aux_lowpass=0", "loss.aux_lowpass"),
        ("loss.aux_disparity=\"gt\"", "aux_disparity"),
        ("train.smn_lr_schedule=\"step\"", "smn_lr_schedule"),
        ("train.stn_every=0", "train.stn_every"),
        ("model.smn_correlation=-1", "model.smn_correlation"),
        ("model.smn_correlation_scale=3", "model.smn_correlation_scale"),
        ("train.rollback_clamped=0.05", "train.rollback_clamped"),
        ("train.rollback_clamped=1.5", "train.rollback_clamped"),
        ("loss.smooth_gamma=-1", "loss.smooth_gamma"),
        ("loss.smooth_gamma=nan", "loss.smooth_gamma"),
    ];
    for (set, needle) in cases {
        let e = format!("{:#}", Config::load(None, NONE, &[set.to_string()]).unwrap_err());
        assert!(e.contains(needle), "--set {set}: {e}");
    }
    // The per-image NIR colour fit needs a NIR appearance term.
    let sets = ["loss.nir_fit=true".to_string(), "loss.supervision=\"vis\"".to_string()];
    let e = format!("{:#}", Config::load(None, NONE, &sets).unwrap_err());
    assert!(e.contains("loss.nir_fit"), "{e}");
    // The NIR oracle needs procedural data with a NIR right view, a NIR term, and no fit beside it.
    for (sets, needle) in [
        (&["data.format=\"folder\""][..], "procedural training data"),
        (&["data.procedural_right=\"vis\""][..], "NIR right view"),
        (&["loss.supervision=\"vis\""][..], "NIR appearance term"),
        (&["loss.nir_fit=true"][..], "set one"),
    ] {
        let mut s: Vec<String> = sets.iter().map(|x| x.to_string()).collect();
        s.push("loss.nir_oracle=true".to_string());
        let e = format!("{:#}", Config::load(None, NONE, &s).unwrap_err());
        assert!(e.contains("loss.nir_oracle") && e.contains(needle), "{s:?}: {e}");
    }
    // A translator-free config must not ask for translated inputs.
    let e = format!("{:#}", Config::load(None, NONE, &["model.translator=\"none\"".to_string()]).unwrap_err());
    assert!(e.contains("model.smn_input"), "{e}");
}

#[test]
fn overlays_and_sets_merge_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let o1 = dir.path().join("o1.toml");
    let o2 = dir.path().join("o2.toml");
    std::fs::write(&o1, "[train]\nlr = 0.001\nbatch = 3\n[model]\nsmn_width = 0.5\n").unwrap();
    std::fs::write(&o2, "[train]\nlr = 0.002\n").unwrap();
    let c = Config::load(Some(&repo().join("configs/tiny.toml")), &[&o1, &o2], &["train.batch=5".to_string()]).unwrap();
    assert_eq!(c.train.lr, 0.002, "later overlay wins");
    assert_eq!(c.train.batch, 5, "--set wins over overlays");
    assert_eq!(c.model.smn_width, 0.5, "keys an overlay does not name are kept");
    assert_eq!(c.model.stn_width, 0.0625, "the preset's other keys are kept");
    assert_eq!(c.data.width, 64);
    // The resolved config round-trips through TOML.
    let back = Config::from_toml_str(&c.to_toml(), "resolved").unwrap();
    assert_eq!(back, c);
}

#[test]
fn set_values_parse_as_toml_or_bare_strings() {
    let c = Config::load(None, NONE, &["data.root=/x/y".into(), "loss.aux=false".into(), "data.format=folder".into()])
        .unwrap();
    assert_eq!(c.data.root, "/x/y");
    assert!(!c.loss.aux);
    let e = format!("{:#}", Config::load(None, NONE, &["novalue".into()]).unwrap_err());
    assert!(e.contains("key=value"), "{e}");
}

#[test]
fn auto_translations_keep_their_graphs_at_small_inputs_and_recompute_at_large_ones() {
    use xstereo::config::{GanTranslations, Reuse};
    let paper = Config::load(Some(&repo().join("configs/paper.toml")), NONE, &[]).unwrap();
    assert_eq!((paper.train.gan_translations, paper.train.aux_translations), (GanTranslations::Auto, Reuse::Auto));
    let at = |w: i64, h: i64, batch: usize, stn_width: f64| {
        let mut c = paper.clone();
        (c.data.width, c.data.height, c.train.batch, c.model.stn_width) = (w, h, batch, stn_width);
        let r = c.resolved();
        (r.train.gan_translations, r.train.aux_translations)
    };
    let (keep, lean) = ((GanTranslations::Keep, Reuse::Keep), (GanTranslations::RecomputeBoth, Reuse::Recompute));
    // The paper's widths: 256x192 batch 1 and 2 keep (2 is the bound), 384x320 batch 1, 512x384
    // batch 1 (the paper's size) and 256x192 batch 4 recompute; the batch's pixels times the
    // translator's width decide.
    assert_eq!(at(256, 192, 1, 1.0), keep);
    assert_eq!(at(256, 192, 2, 1.0), keep);
    assert_eq!(at(256, 192, 4, 1.0), lean);
    assert_eq!(at(384, 320, 1, 1.0), lean);
    assert_eq!(at(512, 384, 1, 1.0), lean);
    assert_eq!(at(256, 192, 8, 0.125), keep);
    assert_eq!(at(256, 192, 8, 0.5), lean);
    // A crop is what trains: its size counts, not the images'.
    let mut c = paper.clone();
    (c.data.crop_width, c.data.crop_height, c.train.batch) = (256, 192, 1);
    assert_eq!((c.resolved().train.gan_translations, c.resolved().train.aux_translations), keep);
    // Explicit choices are left alone, and `auto` parses from TOML and --set.
    let c = Config::load(
        Some(&repo().join("configs/paper.toml")),
        NONE,
        &["train.gan_translations=recompute".into(), "train.aux_translations=keep".into()],
    )
    .unwrap()
    .resolved();
    assert_eq!((c.train.gan_translations, c.train.aux_translations), (GanTranslations::Recompute, Reuse::Keep));
    let c = Config::load(None, NONE, &["train.aux_translations=auto".into()]).unwrap();
    assert_eq!(c.train.aux_translations, Reuse::Auto);
    let e = format!("{:#}", Config::load(None, NONE, &["train.gan_translations=sometimes".into()]).unwrap_err());
    assert!(e.contains("train.gan_translations") && e.contains("sometimes") && e.contains("auto"), "{e}");
}
