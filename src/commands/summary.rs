//! `xstereo summary`: parameter counts of every network and output shapes at the configured size.

use crate::config::Config;
use crate::models::{count_params, DispNet, Networks};
use std::fmt::Write;
use tch::nn::Module;
use tch::{Device, Kind, Tensor};

pub struct Counts {
    pub rows: Vec<(String, i64)>,
    pub total: i64,
}

pub fn counts(nets: &Networks) -> Counts {
    let mut rows = vec![];
    if let Some(stn) = nets.stn() {
        let names: &[&str] = if stn.is_fcycle() { &["f", "g_a", "g_b"] } else { &["g_ab", "g_ba"] };
        for n in names {
            rows.push((n.to_string(), count_params(&nets.stn_vs, n)));
        }
        rows.push(("d_a".into(), count_params(&nets.disc_vs, "d_a")));
        rows.push(("d_b".into(), count_params(&nets.disc_vs, "d_b")));
    }
    rows.push(("smn".into(), count_params(&nets.smn_vs, "smn")));
    let total = rows.iter().map(|r| r.1).sum();
    Counts { rows, total }
}

/// A readable table of counts and (with `shapes`) of output shapes for one input pair.
pub fn report(cfg: &Config, shapes: bool) -> String {
    let nets = Networks::new(cfg, Device::Cpu);
    let c = counts(&nets);
    let mut s = String::new();
    let (w, h) = cfg.input_size();
    let m = &cfg.model;
    let smn = match m.smn_correlation {
        0 => "DispNetS".to_string(),
        d => format!("DispNetC, correlation 0..{d} at 1/{}", m.smn_correlation_scale),
    };
    let _ = writeln!(s, "translator {:?}, SMN {smn}, SMN input {:?}, input {w}x{h}", m.translator, m.smn_input);
    let _ = writeln!(s, "{:<8} {:>14}", "network", "parameters");
    for (n, p) in &c.rows {
        let _ = writeln!(s, "{n:<8} {p:>14}");
    }
    let stn: i64 =
        c.rows.iter().filter(|r| ["f", "g_a", "g_b", "g_ab", "g_ba"].contains(&r.0.as_str())).map(|r| r.1).sum();
    let disc: i64 = c.rows.iter().filter(|r| r.0.starts_with("d_")).map(|r| r.1).sum();
    let _ = writeln!(s, "{:<8} {:>14}", "STN", stn);
    let _ = writeln!(s, "{:<8} {:>14}", "D", disc);
    let _ = writeln!(s, "{:<8} {:>14}", "total", c.total);
    if shapes {
        tch::no_grad(|| {
            let x = Tensor::zeros([1, 3, h, w], (Kind::Float, Device::Cpu));
            if let Some(stn) = nets.stn() {
                let _ = writeln!(s, "STN A->B output {:?}", stn.to_b(&x).size());
                if let Some(g) = &nets.gan {
                    let _ = writeln!(s, "D output (patch scores) {:?}", g.d_a.forward(&x).size());
                }
            }
            let half = Tensor::zeros(
                [1, crate::models::smn_channels(cfg.model.smn_input) / 2, h, w],
                (Kind::Float, Device::Cpu),
            );
            let d = nets.smn.forward(&DispNet::prepare_input(&half, &half));
            for (i, t) in d.scales.iter().enumerate() {
                let _ = writeln!(s, "SMN scale {i} (1/{}) {:?}", 2 << i, t.size());
            }
        });
    }
    s
}
