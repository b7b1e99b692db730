//! The networks: output shapes at tiny sizes, the paper preset's parameter counts against the layer
//! tables (arithmetic written out), and a safetensors round trip by variable name.

mod common;
use common::{max_abs_diff, tiny_with};
use tch::nn::Module;
use tch::{Device, Kind, Tensor};
use xstereo::config::Config;
use xstereo::models::{count_params, DispNet, Networks};

fn conv(cin: i64, cout: i64, k: i64) -> i64 {
    cin * cout * k * k + cout
}

#[test]
fn shapes_of_every_network_at_tiny_sizes() {
    // (translator, SMN input, STN upsampling, correlation displacements, correlation scale)
    for (translator, input, up, corr, scale) in [
        ("fcyclegan", "concat", "transpose", 0, 4),
        ("cyclegan", "concat", "transpose", 0, 4),
        ("fcyclegan", "ori", "transpose", 0, 4),
        ("fcyclegan", "concat", "resize", 0, 4),
        ("fcyclegan", "concat", "transpose", 4, 4),
        ("fcyclegan", "ori", "transpose", 3, 4),
        ("fcyclegan", "concat", "transpose", 6, 2),
    ] {
        let cfg = tiny_with(&[
            &format!("model.translator=\"{translator}\""),
            &format!("model.smn_input=\"{input}\""),
            &format!("model.stn_upsample=\"{up}\""),
            &format!("model.smn_correlation={corr}"),
            &format!("model.smn_correlation_scale={scale}"),
        ]);
        let nets = Networks::new(&cfg, Device::Cpu);
        let x = Tensor::rand([2, 3, 64, 128], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let stn = nets.stn().unwrap();
        let fb = stn.to_b(&x);
        assert_eq!(fb.size(), vec![2, 3, 64, 128]);
        assert!(fb.abs().max().double_value(&[]) <= 1.0, "generators end in tanh");
        assert_eq!(stn.to_a(&x).size(), vec![2, 3, 64, 128]);
        let g = stn.gan_forward(&x, &x);
        assert_eq!(g.cyc_a.size(), vec![2, 3, 64, 128]);
        assert_eq!(g.rec.is_some(), translator == "fcyclegan", "only F-cycleGAN has reconstructions");
        // 70x70 PatchGAN: three stride-2 4x4 convs, two stride-1 4x4 convs (padding 1).
        let s = nets.gan.as_ref().unwrap().d_a.forward(&x).size();
        assert_eq!(s, vec![2, 1, 64 / 8 - 2, 128 / 8 - 2]);
        let half = Tensor::rand([2, if input == "concat" { 6 } else { 3 }, 64, 128], (Kind::Float, Device::Cpu));
        let d = nets.smn.forward(&DispNet::prepare_input(&half, &half));
        assert_eq!(d.scales.len(), 4);
        for (i, t) in d.scales.iter().enumerate() {
            assert_eq!(t.size(), vec![2, 2, 64 >> (i + 1), 128 >> (i + 1)], "scale {i}");
            let (lo, hi) = (t.min().double_value(&[]), t.max().double_value(&[]));
            assert!(lo >= 0.0 && hi <= 1.0, "disparity fraction clamped to [0, 1]: {lo}..{hi}");
        }
    }
}

/// DispNetC's correlation against the definition written as loops, and on a right view that is the
/// left shifted by a known number of pixels, where the cost peaks at that displacement.
#[test]
fn the_correlation_is_the_channel_mean_of_products_at_each_displacement() {
    use xstereo::models::dispnet::correlation;
    tch::manual_seed(3);
    let (n, c, h, w, dmax) = (2i64, 5i64, 3i64, 9i64, 4i64);
    let l = Tensor::randn([n, c, h, w], (Kind::Double, Device::Cpu));
    let r = Tensor::randn([n, c, h, w], (Kind::Double, Device::Cpu));
    let got = correlation(&l, &r, dmax);
    assert_eq!(got.size(), vec![n, dmax + 1, h, w]);
    for b in 0..n {
        for d in 0..=dmax {
            for y in 0..h {
                for x in 0..w {
                    let want = if x - d < 0 {
                        0.0
                    } else {
                        (0..c).map(|k| l.double_value(&[b, k, y, x]) * r.double_value(&[b, k, y, x - d])).sum::<f64>()
                            / c as f64
                    };
                    let v = got.double_value(&[b, d, y, x]);
                    assert!((v - want).abs() < 1e-12, "b {b} d {d} y {y} x {x}: {v} against {want}");
                }
            }
        }
    }
    // right(x) = left(x + 3): the match of left x is right x - 3, so the cost peaks at d = 3. Each
    // position's features have unit norm, so by Cauchy-Schwarz the product with itself is the largest
    // whatever the random draw (other tests draw from the same global generator in parallel).
    let wide = Tensor::randn([1, 16, 4, 20], (Kind::Double, Device::Cpu));
    let wide = &wide / wide.square().sum_dim_intlist(1, true, Kind::Double).sqrt();
    let (left, right) = (wide.narrow(3, 0, 16), wide.narrow(3, 3, 16));
    let best = correlation(&left, &right, 6).narrow(3, 6, 10).argmax(1, false);
    assert_eq!(best.eq(3).all().int64_value(&[]), 1, "argmax over displacements: {best}");
}

/// DispNetC at the paper's widths: conv1 sees one view (6 channels), conv3a the 1x1 redir (64) and the
/// D + 1 costs instead of conv2's 128 channels; everything else is DispNetS's table.
#[test]
fn dispnet_c_differs_from_dispnet_s_by_its_front_end_alone() {
    let count = |corr: i64| {
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let _net = DispNet::new(&vs.root() / "smn", 12, 1.0, 0.008, corr, 4);
        count_params(&vs, "")
    };
    let d = 40;
    let want = conv(6, 64, 7) - conv(12, 64, 7) + conv(128, 64, 1) + conv(64 + d + 1, 256, 5) - conv(128, 256, 5);
    assert_eq!(count(d) - count(0), want);
}

#[test]
fn the_colour_path_adds_a_per_pixel_map_to_translations_but_not_to_reconstructions() {
    for translator in ["fcyclegan", "cyclegan"] {
        let t = format!("model.translator=\"{translator}\"");
        let plain = Networks::new(&tiny_with(&[&t, "model.grey_nir=true"]), Device::Cpu);
        let with = Networks::new(&tiny_with(&[&t, "model.grey_nir=true", "model.stn_colour_path=true"]), Device::Cpu);
        let names: Vec<String> =
            with.stn_vs.variables().into_keys().filter(|k| k.contains("p_ab") || k.contains("p_ba")).collect();
        assert_eq!(names.len(), 12, "two paths of three 1x1 convolutions (weight, bias): {names:?}");
        // The same deep weights in both: then the outputs differ only by the colour path.
        tch::no_grad(|| {
            let src = plain.stn_vs.variables();
            for (k, v) in with.stn_vs.variables() {
                if let Some(s) = src.get(&k) {
                    let mut v = v;
                    v.copy_(s);
                }
            }
        });
        let x = Tensor::rand([2, 3, 32, 32], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let (sp, sw) = (plain.stn().unwrap(), with.stn().unwrap());
        let d = |a: &Tensor, b: &Tensor| (a - b).abs().max().double_value(&[]);
        let (fb_p, fb_w) = (sp.to_b(&x), sw.to_b(&x));
        assert!(d(&fb_p, &fb_w) < 1e-6, "{translator}: the path starts adding nothing (zero output layer)");
        // Give its output layer weights: now the fake NIR differs.
        tch::no_grad(|| {
            for (k, mut v) in with.stn_vs.variables() {
                if k.contains("c3") && (k.contains("p_ab") || k.contains("p_ba")) {
                    let _ = v.fill_(0.05);
                }
            }
        });
        let fb_w = sw.to_b(&x);
        assert!(d(&fb_p, &fb_w) > 1e-3, "{translator}: the path changes the fake NIR");
        let both = sw.translate_both(&x, &x);
        assert!(d(&both.0, &fb_w) < 1e-5 && d(&both.1, &sw.to_a(&x)) < 1e-5, "{translator}: batched = single");
        let (gp, gw) = (sp.gan_forward(&x, &x), sw.gan_forward(&x, &x));
        assert!(d(&gw.fake_b, &fb_w) < 1e-5, "{translator}: the GAN pass's fake is the same translation");
        assert!(d(&gp.cyc_a, &gw.cyc_a) > 0.0, "{translator}: cycles go through the path");
        if let (Some(rp), Some(rw)) = (&gp.rec, &gw.rec) {
            assert!(d(&rp.0, &rw.0) < 1e-6 && d(&rp.1, &rw.1) < 1e-6, "reconstructions do not use the path");
        }
    }
}

#[test]
fn paper_preset_parameter_counts_match_the_layer_tables() {
    let nets = Networks::new(&Config::default(), Device::Cpu);
    // F: c7s1-64 (3->64, 7x7), d128 (3x3), d256 (3x3), 4 residual blocks of two 3x3 256->256 convs.
    let res = 2 * conv(256, 256, 3);
    let f = conv(3, 64, 7) + conv(64, 128, 3) + conv(128, 256, 3) + 4 * res;
    assert_eq!(f, 5_099_136);
    // G: 4 residual blocks, ConvT 3x3 256->128, ConvT 3x3 128->64, c7s1 64->3.
    let g = 4 * res + conv(256, 128, 3) + conv(128, 64, 3) + conv(64, 3, 7);
    assert_eq!(g, 5_098_883);
    // PatchGAN: 4x4 convs 3->64->128->256->512->1.
    let d = conv(3, 64, 4) + conv(64, 128, 4) + conv(128, 256, 4) + conv(256, 512, 4) + conv(512, 1, 4);
    assert_eq!(d, 2_764_737);
    // DispNetS with 12 input channels: encoder, pr6, and per level upconv 4x4, iconv 3x3 over
    // (upconv + 2 prediction + skip) channels, pr 3x3 -> 2.
    let enc = conv(12, 64, 7)
        + conv(64, 128, 5)
        + conv(128, 256, 5)
        + conv(256, 256, 3)
        + conv(256, 512, 3)
        + conv(512, 512, 3)
        + conv(512, 512, 3)
        + conv(512, 512, 3)
        + conv(512, 1024, 3)
        + conv(1024, 1024, 3);
    let level = |prev: i64, up: i64, skip: i64| conv(prev, up, 4) + conv(up + 2 + skip, up, 3) + conv(up, 2, 3);
    let smn = enc
        + conv(1024, 2, 3)
        + level(1024, 512, 512)
        + level(512, 256, 512)
        + level(256, 128, 256)
        + level(128, 64, 128)
        + level(64, 32, 64);
    assert_eq!(smn, 42_368_268);
    assert_eq!(count_params(&nets.stn_vs, "f"), f);
    assert_eq!(count_params(&nets.stn_vs, "g_a"), g);
    assert_eq!(count_params(&nets.stn_vs, "g_b"), g);
    assert_eq!(count_params(&nets.disc_vs, "d_a"), d);
    assert_eq!(count_params(&nets.disc_vs, "d_b"), d);
    assert_eq!(count_params(&nets.smn_vs, "smn"), smn);
    // Plain CycleGAN generator: c7s1-64, d128, d256, 9 residual blocks, u128, u64, c7s1-3.
    let cyc = Networks::new(
        &Config::load(None, &[] as &[&std::path::Path], &["model.translator=\"cyclegan\"".into()]).unwrap(),
        Device::Cpu,
    );
    let full = conv(3, 64, 7)
        + conv(64, 128, 3)
        + conv(128, 256, 3)
        + 9 * res
        + conv(256, 128, 3)
        + conv(128, 64, 3)
        + conv(64, 3, 7);
    assert_eq!(count_params(&cyc.stn_vs, "g_ab"), full);
    assert_eq!(count_params(&cyc.stn_vs, "g_ba"), full);
    // The `ori` SMN differs only in conv1's input channels (6 instead of 12).
    let ori = Networks::new(
        &Config::load(None, &[] as &[&std::path::Path], &["model.smn_input=\"ori\"".into()]).unwrap(),
        Device::Cpu,
    );
    assert_eq!(count_params(&ori.smn_vs, "smn"), smn - 6 * 64 * 49);
}

#[test]
fn initialisation_follows_the_paper() {
    let nets = Networks::new(&Config::default(), Device::Cpu);
    let vars = nets.stn_vs.variables();
    let w = &vars["f.res0.conv1.weight"];
    let std = w.std(true).double_value(&[]);
    assert!((std - 0.02).abs() < 0.001, "STN weights ~ N(0, 0.02): std {std}");
    assert_eq!(vars["f.res0.conv1.bias"].abs().sum(Kind::Float).double_value(&[]), 0.0);
    let dv = nets.disc_vs.variables();
    let std = dv["d_a.c256.weight"].std(true).double_value(&[]);
    assert!((std - 0.02).abs() < 0.001, "D weights ~ N(0, 0.02): std {std}");
    // Kaiming normal (fan-in, ReLU gain): std = sqrt(2 / fan_in); conv4b has fan-in 512 * 9.
    let sv = nets.smn_vs.variables();
    let std = sv["smn.conv4b.weight"].std(true).double_value(&[]);
    let want = (2.0f64 / (512.0 * 9.0)).sqrt();
    assert!((std - want).abs() / want < 0.02, "SMN Kaiming init: std {std}, want {want}");
}

#[test]
fn save_build_again_load_gives_the_same_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_with(&[]);
    tch::manual_seed(1);
    let a = Networks::new(&cfg, Device::Cpu);
    for (g, vs) in a.groups() {
        vs.save(dir.path().join(format!("{g}.safetensors"))).unwrap();
    }
    tch::manual_seed(2);
    let b = Networks::new(&cfg, Device::Cpu);
    let x = Tensor::rand([1, 3, 64, 64], (Kind::Float, Device::Cpu));
    let before = max_abs_diff(&a.stn().unwrap().to_b(&x), &b.stn().unwrap().to_b(&x));
    assert!(before > 1e-4, "differently seeded networks differ");
    xstereo::checkpoint::load_networks(&b, dir.path()).unwrap();
    let xin = DispNet::prepare_input(&Tensor::cat(&[&x, &x], 1), &Tensor::cat(&[&x, &x], 1));
    tch::no_grad(|| {
        assert_eq!(max_abs_diff(&a.stn().unwrap().to_b(&x), &b.stn().unwrap().to_b(&x)), 0.0);
        assert_eq!(
            max_abs_diff(&a.gan.as_ref().unwrap().d_b.forward(&x), &b.gan.as_ref().unwrap().d_b.forward(&x)),
            0.0
        );
        assert_eq!(max_abs_diff(&a.smn.forward(&xin).scales[0], &b.smn.forward(&xin).scales[0]), 0.0);
    });
}

#[test]
fn layer_rewrites_compute_the_same_functions_and_gradients() {
    use xstereo::models::layers::{instance_norm, lrelu, relu_keeping_mask, space_to_depth_conv, NarrowConv};
    let x = Tensor::randn([2, 8, 12, 10], (Kind::Double, Device::Cpu)).set_requires_grad(true);
    let xf = x.detach().to_kind(Kind::Float).set_requires_grad(true);
    // Leaky ReLU in place on a fresh tensor against max(x, slope x); gradient slope where x <= 0, 1
    // elsewhere. In floats the same values and gradient, bit for bit, as the x * factor it replaced.
    let y = lrelu(&x * 1.0, 0.1);
    assert!(max_abs_diff(&y, &x.maximum(&(&x * 0.1))) < 1e-12);
    let g = Tensor::run_backward(&[y.sum(Kind::Double)], &[&x], false, false).remove(0);
    let want = x.detach().gt(0.0).to_kind(Kind::Double) * 0.9 + 0.1;
    assert!(max_abs_diff(&g, &want) < 1e-12);
    for slope in [0.1, 0.2] {
        let factor = xf.detach().gt(0.0).to_kind(Kind::Float) * (1.0 - slope) + slope;
        let (y, before) = (lrelu(&xf * 1.0, slope), &xf * &factor);
        assert_eq!(max_abs_diff(&y, &before), 0.0, "slope {slope}");
        let weight = Tensor::randn_like(&y);
        assert_eq!(max_abs_diff(&grads(&y, &weight, &[&xf])[0], &grads(&before, &weight, &[&xf])[0]), 0.0);
    }
    // ReLU keeping a mask: the same values and gradient as ReLU.
    let (r, want) = (relu_keeping_mask(&x), x.relu());
    assert_eq!(max_abs_diff(&r, &want), 0.0);
    let (gr, gw) = (
        &Tensor::run_backward(&[r.sum(Kind::Double)], &[&x], false, false)[0],
        &Tensor::run_backward(&[want.sum(Kind::Double)], &[&x], false, false)[0],
    );
    assert_eq!(max_abs_diff(gr, gw), 0.0);
    // Instance norm (group norm with a group per channel): zero mean, unit variance per image and channel.
    let n = instance_norm(&x);
    let mean = n.mean_dim(&[2i64, 3][..], false, Kind::Double);
    let var = n.var_dim(&[2i64, 3][..], false, false);
    assert!(mean.abs().max().double_value(&[]) < 1e-9);
    assert!((var - 1.0).abs().max().double_value(&[]) < 1e-3);
    // The head (on the CPU with a graph the `NarrowHead` node: the convolution forward, the transposed
    // form's kernels backward; without one the convolution) equals the plain convolution, forward and
    // backward (the input's gradient where it has one, the kernels' and the bias's), at the shapes of
    // DispNet-like, decoder and discriminator heads, in double precision to 1e-10 and in floats.
    // (Weights at DispNet's prediction-layer scale, Kaiming with bias 1, so the outputs are O(1).)
    let lean = std::env::var("XSTEREO_CONVNORM").map_or(true, |v| v != "autograd");
    for kind in [Kind::Double, Kind::Float] {
        let tol = if kind == Kind::Double { 1e-10 } else { 1e-4 };
        for (i, (cin, cout, k, pad)) in [(8, 2, 3, 1), (8, 3, 7, 0), (8, 1, 4, 1)].into_iter().enumerate() {
            let mut vs = tch::nn::VarStore::new(Device::Cpu);
            let mut head = NarrowConv::new(vs.root() / format!("head{i}"), cin, cout, k, pad);
            if kind == Kind::Double {
                vs.double();
            }
            tch::no_grad(|| {
                let stdev = (2.0 / (cin * k * k) as f64).sqrt();
                head.conv.ws.copy_(&(Tensor::randn_like(&head.conv.ws) * stdev));
                let _ = head.conv.bs.as_mut().unwrap().fill_(1.0);
            });
            let conv = &head.conv;
            let name = format!("{kind:?} head {cin}->{cout} {k}x{k} padding {pad}");
            for needs in [true, false] {
                let x = x.detach().to_kind(kind).set_requires_grad(needs);
                let (a, b) = (head.forward(&x), conv.forward(&x));
                assert_eq!(a.size(), b.size(), "{name}");
                // The node's forward pass is the convolution itself, or in floats for the 7x7 head
                // the 4x4 convolution of its space-to-depth input, to rounding.
                let s2d = lean && kind == Kind::Float && k == 7;
                let forward_tol = if s2d {
                    1e-5 * b.abs().max().double_value(&[])
                } else if lean {
                    0.0
                } else {
                    1e-5
                };
                assert!(max_abs_diff(&a, &b) <= forward_tol, "{name}: forward differs by {}", max_abs_diff(&a, &b));
                let mut inputs = vec![&conv.ws, conv.bs.as_ref().unwrap()];
                if needs {
                    inputs.insert(0, &x);
                }
                let weight = Tensor::randn_like(&b);
                let (ga, gb) = (grads(&a, &weight, &inputs), grads(&b, &weight, &inputs));
                for (j, (p, q)) in ga.iter().zip(gb.iter()).enumerate() {
                    let scale = q.abs().max().double_value(&[]);
                    assert!(
                        max_abs_diff(p, q) < tol * scale,
                        "{name}: gradient {j} (input gradient {needs}) differs by {} (scale {scale})",
                        max_abs_diff(p, q)
                    );
                }
            }
            // Without a graph, the convolution bit for bit, or in floats the 7x7 head as the 4x4
            // convolution of its space-to-depth input to rounding (the transposed form under
            // XSTEREO_CONVNORM=autograd).
            let xf = x.detach().to_kind(kind);
            tch::no_grad(|| {
                let want = conv.forward(&xf);
                let d = max_abs_diff(&head.forward(&xf), &want);
                let s2d = lean && kind == Kind::Float && k == 7;
                let tol = if s2d {
                    1e-5 * want.abs().max().double_value(&[])
                } else if lean {
                    0.0
                } else {
                    1e-5
                };
                assert!(d <= tol, "{name}: no graph, differs by {d}");
                // The space-to-depth form itself, in double precision too.
                if k == 7 && pad == 0 {
                    let d = max_abs_diff(&space_to_depth_conv(&xf, &conv.ws, conv.bs.as_ref()), &want);
                    let tol = if kind == Kind::Double { 1e-10 } else { 1e-5 };
                    assert!(d < tol * want.abs().max().double_value(&[]), "{name}: space to depth differs by {d}");
                }
            });
        }
    }
}

#[test]
fn the_upsampling_convolution_on_the_small_image_is_the_convolution_of_the_upsampled_one() {
    use xstereo::models::layers::{gauss_conv, nearest_up_conv};
    // The decoders' resize layers (u128, u64 at cpu-small's widths, and an odd-sized input), against
    // nearest x2 then the 3x3 convolution with zero padding 1: forward and every gradient, in double
    // precision to 1e-10 and in floats to 1e-5 of scale. (Weights at unit scale, so that a tap summed
    // into the wrong phase moves the result by its own size.)
    for kind in [Kind::Double, Kind::Float] {
        let tol = if kind == Kind::Double { 1e-10 } else { 1e-5 };
        for (n, cin, cout, h, w) in [(2, 32, 16, 8, 8), (1, 16, 8, 16, 16), (1, 3, 2, 5, 7)] {
            let mut vs = tch::nn::VarStore::new(Device::Cpu);
            let c = gauss_conv(vs.root() / "u", cin, cout, 3, 1, 1);
            if kind == Kind::Double {
                vs.double();
            }
            tch::no_grad(|| {
                c.ws.shallow_clone().copy_(&Tensor::randn_like(&c.ws));
                c.bs.as_ref().unwrap().shallow_clone().copy_(&Tensor::randn_like(c.bs.as_ref().unwrap()));
            });
            let x = Tensor::randn([n, cin, h, w], (kind, Device::Cpu)).set_requires_grad(true);
            let (got, want) = (nearest_up_conv(&x, &c), c.forward(&x.upsample_nearest2d([2 * h, 2 * w], None, None)));
            let name = format!("{kind:?} {cin}->{cout} at {h}x{w}");
            assert_eq!(got.size(), want.size(), "{name}");
            let scale = want.abs().max().double_value(&[]);
            assert!(
                max_abs_diff(&got, &want) < tol * scale,
                "{name}: forward differs by {}",
                max_abs_diff(&got, &want)
            );
            let weight = Tensor::randn_like(&want);
            let inputs = [&x, &c.ws, c.bs.as_ref().unwrap()];
            for (j, (p, q)) in grads(&got, &weight, &inputs).iter().zip(grads(&want, &weight, &inputs)).enumerate() {
                let s = q.abs().max().double_value(&[]);
                assert!(
                    max_abs_diff(p, &q) < tol * s,
                    "{name}: gradient {j} differs by {} (scale {s})",
                    max_abs_diff(p, &q)
                );
            }
        }
    }
}

/// Gradients of `sum(y * weight)` with respect to `inputs`.
fn grads(y: &Tensor, weight: &Tensor, inputs: &[&Tensor]) -> Vec<Tensor> {
    Tensor::run_backward(&[(y * weight).sum(y.kind())], inputs, false, false)
}

#[test]
fn an_unknown_winograd_setting_is_named_and_the_default_taken() {
    use xstereo::models::winograd::{forms_from, Forms};
    assert_eq!(forms_from(Some("frozen"), true), (Forms::Frozen, None));
    assert_eq!(forms_from(Some("on"), true), (Forms::On, None));
    assert_eq!(forms_from(Some("off"), false), (Forms::Off, None));
    assert_eq!(forms_from(None, true), (Forms::Frozen, None));
    assert_eq!(forms_from(None, false), (Forms::On, None));
    let (f, w) = forms_from(Some("yes"), false);
    assert_eq!(f, Forms::On);
    assert!(w.is_some_and(|w| w.contains("\"yes\"") && w.contains("frozen")));
}

#[test]
fn winograd_forms_compute_the_same_convolution_and_gradients() {
    use xstereo::models::winograd::{
        conv3x3_with, kernel_rows, kernel_rows_4, rows, rows_4, tiles, tiles_4x4, weight_grad_4x4, Forms,
    };
    let conv3x3 = |xp: &Tensor, w: &Tensor, b: Option<&Tensor>| conv3x3_with(xp, w, b, Forms::On);
    let d = (Kind::Double, Device::Cpu);
    // Both forms against libtorch's convolution in double precision: forward and the gradients of the
    // input, the kernels and the bias, at batch 1 and 2, non-square, channels in != out.
    // F(4, 3) down the rows (`rows_4`) where the output's height is a multiple of 4, F(4x4, 3x3)
    // (`tiles_4x4`) where both sides are.
    for (n, ci, co, h, w) in [(1, 3, 5, 4, 6), (2, 6, 4, 8, 10), (1, 3, 5, 4, 8), (2, 6, 4, 8, 12), (1, 3, 4, 6, 8)] {
        let xp = Tensor::randn([n, ci, h + 2, w + 2], d).set_requires_grad(true);
        let wt = Tensor::randn([co, ci, 3, 3], d).set_requires_grad(true);
        let b = Tensor::randn([co], d).set_requires_grad(true);
        let want = xp.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1);
        let weight = Tensor::randn_like(&want);
        let want_g = grads(&want, &weight, &[&xp, &wt, &b]);
        let mut forms =
            vec![("rows", rows(&xp, &kernel_rows(&wt), Some(&b))), ("tiles", tiles(&xp, &kernel_rows(&wt), Some(&b)))];
        if h % 4 == 0 {
            forms.push(("rows_4", rows_4(&xp, &kernel_rows_4(&wt), Some(&b))));
        }
        if h % 4 == 0 && w % 4 == 0 {
            forms.push(("tiles_4x4", tiles_4x4(&xp, &wt, Some(&b))));
        }
        if h % 4 == 0 && w % 4 == 0 {
            // F(4x4)'s kernel and bias gradients (no graph) against autograd's of the plain convolution.
            let (gw, gb) = tch::no_grad(|| weight_grad_4x4(&weight, &xp.detach()));
            assert!(
                max_abs_diff(&gw, &want_g[1]) < 1e-10,
                "weight_grad_4x4 differs by {}",
                max_abs_diff(&gw, &want_g[1])
            );
            assert!(
                max_abs_diff(&gb, &want_g[2]) < 1e-10,
                "its bias gradient differs by {}",
                max_abs_diff(&gb, &want_g[2])
            );
        }
        for (name, y) in forms {
            assert_eq!(y.size(), want.size(), "{name}");
            assert!(max_abs_diff(&y, &want) < 1e-10, "{name} forward differs by {}", max_abs_diff(&y, &want));
            for (g, wg) in grads(&y, &weight, &[&xp, &wt, &b]).iter().zip(&want_g) {
                assert!(max_abs_diff(g, wg) < 1e-10, "{name} gradient differs by {}", max_abs_diff(g, wg));
            }
        }
    }
    // conv3x3 (where the machine uses the forms) picks: the plain convolution for few channels or an odd
    // size (bit for bit), the tile form where no graph is recorded and a row form where one is (F(4, 3)
    // where the output's height is a multiple of 4, F(2, 3) where it is only even; each bit for bit, and
    // equal to the plain convolution up to float rounding).
    let f = (Kind::Float, Device::Cpu);
    let wt = (Tensor::randn([128, 128, 3, 3], f) * 0.03).set_requires_grad(true);
    let b = Tensor::randn([128], f).set_requires_grad(true);
    for (c, h, w) in [(16, 32, 32), (128, 31, 32)] {
        let xp = Tensor::randn([1, c, h + 2, w + 2], f);
        let wc = wt.narrow(1, 0, c);
        let plain = xp.conv2d(&wc, Some(&b), [1, 1], [0, 0], [1, 1], 1);
        assert_eq!(max_abs_diff(&conv3x3(&xp, &wc, Some(&b)), &plain), 0.0, "{c} channels, {h}x{w}");
    }
    let xp = Tensor::randn([1, 128, 34, 34], f);
    let plain = xp.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1);
    let scale = plain.abs().max().double_value(&[]);
    let with_graph = conv3x3(&xp, &wt, Some(&b));
    assert!(with_graph.requires_grad());
    assert_eq!(max_abs_diff(&with_graph, &rows_4(&xp, &kernel_rows_4(&wt), Some(&b))), 0.0);
    let frozen = tch::no_grad(|| conv3x3(&xp, &wt, Some(&b)));
    assert!(!frozen.requires_grad());
    let t44 = tch::no_grad(|| tiles_4x4(&xp, &wt, Some(&b)));
    assert_eq!(max_abs_diff(&frozen, &t44), 0.0);
    // F(4, 3)'s points (up to +-2, in one direction) cost a few times F(2, 3)'s rounding.
    assert!(max_abs_diff(&with_graph, &plain) < 2e-5 * scale, "rows_4 differ by {}", max_abs_diff(&with_graph, &plain));
    // F(4x4)'s interpolation points (up to +-2) cost about 20x F(2x2)'s rounding, still ~1e-5 of the scale.
    assert!(max_abs_diff(&frozen, &plain) < 5e-5 * scale, "tiles_4x4 differ by {}", max_abs_diff(&frozen, &plain));
    // Output sides even but not multiples of 4: the F(2x2) tile form where no graph is recorded.
    let xp2 = Tensor::randn([1, 128, 36, 36], f);
    let plain2 = xp2.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1);
    let frozen2 = tch::no_grad(|| conv3x3(&xp2, &wt, Some(&b)));
    assert_eq!(max_abs_diff(&frozen2, &tch::no_grad(|| tiles(&xp2, &kernel_rows(&wt), Some(&b)))), 0.0);
    let scale2 = plain2.abs().max().double_value(&[]);
    assert!(max_abs_diff(&frozen2, &plain2) < 1e-5 * scale2, "tiles differ by {}", max_abs_diff(&frozen2, &plain2));
    // ... and the F(2, 3) row form where a graph is recorded.
    let with_graph2 = conv3x3(&xp2, &wt, Some(&b));
    assert_eq!(max_abs_diff(&with_graph2, &rows(&xp2, &kernel_rows(&wt), Some(&b))), 0.0);
    assert!(
        max_abs_diff(&with_graph2, &plain2) < 1e-5 * scale2,
        "rows differ by {}",
        max_abs_diff(&with_graph2, &plain2)
    );
    // `XSTEREO_WINOGRAD=frozen`: the tile form where no graph is recorded, the plain convolution (bit for
    // bit, keeping what it keeps) where one is.
    let recorded = conv3x3_with(&xp, &wt, Some(&b), Forms::Frozen);
    assert!(recorded.requires_grad());
    assert_eq!(max_abs_diff(&recorded, &plain), 0.0);
    let unrecorded = tch::no_grad(|| conv3x3_with(&xp, &wt, Some(&b), Forms::Frozen));
    assert_eq!(max_abs_diff(&unrecorded, &frozen), 0.0);
}

/// From 32 input channels (cpu-small's residual blocks) a 3x3 convolution without a graph takes F(4x4)
/// in src/winograd4x4.cpp's kernels where they serve (`kernels_suit`), with the cached kernels too, and
/// computes the convolution to float rounding; below 32 channels, and wherever a graph is recorded, it
/// stays libtorch's, bit for bit.
#[test]
fn from_32_channels_a_pass_without_a_graph_takes_the_kernels() {
    use xstereo::models::winograd::{conv3x3_kept, kernels_serve, kernels_suit, Forms, KernelCache};
    let f = (Kind::Float, Device::Cpu);
    if !kernels_serve(&Tensor::zeros([1], f)) {
        eprintln!("skipped: this CPU has no AVX-512, src/winograd4x4.cpp's kernels do not run here");
        return;
    }
    tch::manual_seed(5);
    // cpu-small's blocks at inference: two views, 32 channels, 32x32 maps (padded to 34x34).
    assert!(kernels_suit(&Tensor::zeros([2, 32, 34, 34], f)));
    assert!(!kernels_suit(&Tensor::zeros([2, 16, 34, 34], f)));
    assert!(!kernels_suit(&Tensor::zeros([2, 32, 34, 34], (Kind::Double, Device::Cpu))));
    for ci in [16i64, 32, 64] {
        let xp = Tensor::randn([2, ci, 34, 34], f);
        let wt = Tensor::randn([32, ci, 3, 3], f) * 0.1;
        let b = Tensor::randn([32], f);
        let plain = xp.conv2d(&wt, Some(&b), [1, 1], [0, 0], [1, 1], 1);
        let cache = KernelCache::default();
        for _ in 0..3 {
            let y = tch::no_grad(|| conv3x3_kept(&xp, &wt, Some(&b), Forms::Frozen, Some(&cache)));
            let d = max_abs_diff(&y, &plain);
            if ci < 32 {
                assert_eq!(d, 0.0, "{ci} channels: not libtorch's convolution");
            } else {
                let scale = plain.abs().max().double_value(&[]);
                assert!(d > 0.0 && d < 1e-5 * scale.max(1.0), "{ci} channels: F(4x4) differs by {d} (scale {scale})");
            }
        }
        assert_eq!(cache.holds(), ci >= 32, "{ci} channels: the kernels kept after three passes");
        let wg = wt.set_requires_grad(true);
        let recorded = conv3x3_kept(&xp, &wg, Some(&b), Forms::Frozen, None);
        assert!(recorded.requires_grad());
        assert_eq!(max_abs_diff(&recorded, &plain), 0.0, "{ci} channels: a graph takes libtorch's");
    }
}

#[test]
fn the_avx512_f4x4_kernels_compute_the_convolution_and_its_kernel_gradient() {
    use xstereo::models::winograd::{
        kernels_4x4, kernels_4x4_ops, kernels_serve, tiles_4x4_ops, tiles_4x4_with, weight_grad_4x4,
        weight_grad_4x4_ops,
    };
    let f = (Kind::Float, Device::Cpu);
    if !kernels_serve(&Tensor::zeros([1], f)) {
        eprintln!("skipped: this CPU has no AVX-512, src/winograd4x4.cpp's kernels do not run here");
        return;
    }
    tch::manual_seed(4);
    // Batch 1 and 2, rows (Co) a multiple of 8 and not, tiles a multiple of 32 and not (the padded
    // tiles), non-square, one tile; floats against libtorch's convolution (double precision) and the
    // same algorithm in libtorch operations. The kernel gradient needs Co a multiple of 32.
    for (n, ci, co, h, w) in [(1, 16, 32, 32, 16), (2, 5, 13, 8, 12), (1, 32, 64, 4, 4), (2, 24, 32, 12, 20)] {
        let xp = Tensor::randn([n, ci, h + 2, w + 2], f);
        let wt = Tensor::randn([co, ci, 3, 3], f) * 0.1;
        let b = Tensor::randn([co], f);
        let want = xp.to_kind(Kind::Double).conv2d(
            &wt.to_kind(Kind::Double),
            Some(&b.to_kind(Kind::Double)),
            [1, 1],
            [0, 0],
            [1, 1],
            1,
        );
        let scale = want.abs().max().double_value(&[]);
        let u = kernels_4x4(&wt);
        let su = u.abs().max().double_value(&[]);
        assert!(max_abs_diff(&u, &kernels_4x4_ops(&wt)) < 1e-6 * su, "the kernels' transforms differ");
        // Turned by 180 degrees and transposed (the input gradient's), in one pass.
        let flipped = xstereo::autograd::wino4_kernels(&wt, true);
        let want_flipped = kernels_4x4_ops(&wt.flip([2, 3]).transpose(0, 1).contiguous()).view([36, ci, co]);
        assert!(max_abs_diff(&flipped, &want_flipped) < 1e-6 * su, "the turned kernels' transforms differ");
        let got = tiles_4x4_with(&xp, &u, Some(&b));
        assert_eq!(got.size(), want.size());
        let err = max_abs_diff(&got.to_kind(Kind::Double), &want);
        assert!(err < 2e-5 * scale, "{n}x{ci}->{co} {h}x{w}: forward differs by {err} (scale {scale})");
        let ops = tiles_4x4_ops(&xp, &u, Some(&b));
        assert!(max_abs_diff(&got, &ops) < 2e-5 * scale, "the kernels and the operations differ");
        assert!(max_abs_diff(&tiles_4x4_with(&xp, &u, None), &(&got - b.view([1, co, 1, 1]))) < 1e-5 * scale);
        // The kernels transformed in scratch memory (the form training's passes take).
        let once = xstereo::autograd::wino4_conv_kernels(&xp, &wt, false, Some(&b));
        assert!(max_abs_diff(&once, &got) < 1e-6 * scale, "the kernels transformed in scratch differ");
        if co % 32 == 0 {
            let g = Tensor::randn([n, co, h, w], f);
            let x64 = xp.to_kind(Kind::Double).set_requires_grad(true);
            let w64 = wt.to_kind(Kind::Double).set_requires_grad(true);
            let y = x64.conv2d(&w64, None::<&Tensor>, [1, 1], [0, 0], [1, 1], 1);
            let want_w =
                Tensor::run_backward(&[(&y * g.to_kind(Kind::Double)).sum(Kind::Double)], &[&w64], false, false)
                    .remove(0);
            let (gw, gb) = weight_grad_4x4(&g, &xp);
            let (ow, _) = weight_grad_4x4_ops(&g, &xp);
            let sw = want_w.abs().max().double_value(&[]);
            let err = max_abs_diff(&gw.to_kind(Kind::Double), &want_w);
            assert!(err < 2e-5 * sw, "{n}x{ci}->{co} {h}x{w}: kernel gradient differs by {err} (scale {sw})");
            assert!(max_abs_diff(&gw, &ow) < 2e-5 * sw, "the kernels' and the operations' gradients differ");
            let want_b = g.sum_dim_intlist([0i64, 2, 3].as_slice(), false, Kind::Float);
            assert_eq!(max_abs_diff(&gb, &want_b), 0.0);
        }
    }
}

#[test]
fn the_residual_blocks_kernel_transform_is_kept_only_for_weights_used_twice_without_a_graph() {
    use xstereo::models::winograd::{conv3x3_kept, tiles_4x4, Forms, KernelCache};
    let f = (Kind::Float, Device::Cpu);
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let wt = vs.root().var("w", &[128, 128, 3, 3], tch::nn::Init::Randn { mean: 0.0, stdev: 0.03 });
    let b = Tensor::randn([128], f);
    let xp = Tensor::randn([1, 128, 34, 34], f);
    let cache = KernelCache::default();
    let run = || tch::no_grad(|| conv3x3_kept(&xp, &wt, Some(&b), Forms::Frozen, Some(&cache)));
    let first = run();
    assert!(!cache.holds(), "kept after one pass");
    let second = run();
    assert!(cache.holds(), "not kept after two passes with the same weights");
    assert_eq!(max_abs_diff(&first, &second), 0.0);
    assert_eq!(max_abs_diff(&run(), &first), 0.0);
    // A graph recorded: the cache is not read (the row form, with gradients to the weights).
    let recorded = conv3x3_kept(&xp, &wt, Some(&b), Forms::Frozen, Some(&cache));
    assert!(recorded.requires_grad());
    assert!(cache.holds());
    // An in-place update of the weights (as the optimiser's) is seen: the next pass transforms the new
    // weights and keeps nothing until they are used again.
    tch::no_grad(|| {
        let _ = wt.shallow_clone().g_mul_scalar_(0.5);
    });
    let updated = run();
    assert!(!cache.holds(), "the old transform is still kept");
    let want = tch::no_grad(|| tiles_4x4(&xp, &wt, Some(&b)));
    assert_eq!(max_abs_diff(&updated, &want), 0.0);
    assert!(max_abs_diff(&updated, &first) > 1e-3, "the update was not seen");
}

#[test]
fn the_lean_residual_block_has_the_layers_function_and_gradients() {
    use xstereo::models::layers::{node_takes_4x4, ResBlock};
    use xstereo::models::winograd::{forms, serves_same_conv, weight_grad_4x4_fits, Forms};
    // Double precision (the plain convolutions: the Winograd forms take floats), to 1e-10; floats at
    // 128 channels (F(4x4) in the node for the convolutions and the kernels' gradients, where the
    // machine takes the forms; the row form in the layers' graph), to F(4x4)'s rounding. Seeded; and
    // the floats' bound (below) is 1e-2 of the gradient's norm: in one unseeded draw of about fifteen
    // enough activations fell within F(4x4)'s rounding of the ReLU's kink that the input gradient's
    // norm moved by 2-5e-3 of itself (3 of 40 runs at 1e-3 failed). A wrong or missing term moves it
    // by its own size, and double precision is held to 1e-10.
    tch::manual_seed(15);
    for (kind, n, c, h, w, tol) in [(Kind::Double, 2, 6, 8, 10, 1e-10), (Kind::Float, 1, 128, 32, 32, 5e-5)] {
        let mut vs = tch::nn::VarStore::new(Device::Cpu);
        let block = ResBlock::new(vs.root(), c);
        if kind == Kind::Double {
            vs.double();
        }
        let x = Tensor::randn([n, c, h, w], (kind, Device::Cpu)).set_requires_grad(true);
        if kind == Kind::Float && forms() != Forms::Off {
            assert!(weight_grad_4x4_fits(&x.reflection_pad2d([1, 1, 1, 1])), "the float case misses F(4x4)");
            assert!(serves_same_conv(&x));
        }
        let want = block.layers(&x);
        let scale = want.abs().max().double_value(&[]);
        let weight = Tensor::randn_like(&want);
        let mut inputs = vec![x.shallow_clone()];
        inputs.extend(vs.trainable_variables());
        let refs: Vec<&Tensor> = inputs.iter().collect();
        let want_g = grads(&want, &weight, &refs);
        // The node with F(4x4) convolutions and with libtorch's, whichever the machine takes.
        for f4 in [true, false] {
            let got = block.lean_with(&x, f4);
            assert!(
                max_abs_diff(&got, &want) < tol * scale,
                "{kind:?} f4 {f4}: forward differs by {}",
                max_abs_diff(&got, &want)
            );
            // Each gradient at its own scale, and at least the input gradient's (the biases' are zero in
            // truth). In floats an activation within rounding of zero can fall on the other side of the
            // ReLU in one of the two forms, which moves the gradient of that element by its own size: there
            // the difference is measured as a whole (its norm against the gradient's), not element by element.
            let floor = want_g[0].abs().max().double_value(&[]);
            let norm = |t: &Tensor| t.square().sum(Kind::Double).sqrt().double_value(&[]);
            for (i, (g, wg)) in grads(&got, &weight, &refs).iter().zip(&want_g).enumerate() {
                if kind == Kind::Double {
                    let s = wg.abs().max().double_value(&[]).max(floor);
                    assert!(
                        max_abs_diff(g, wg) < tol * s,
                        "f4 {f4}: gradient {i} differs by {} (scale {s})",
                        max_abs_diff(g, wg)
                    );
                } else {
                    let (d, s) = (norm(&(g - wg)), norm(wg).max(floor));
                    assert!(d < 1e-2 * s, "f4 {f4}: float gradient {i} differs by {d} in norm (of {s})");
                }
            }
        }
        // The block takes the node where it records a graph and F(4x4) would serve it (unless
        // XSTEREO_RESBLOCK=autograd), its convolutions F(4x4) where the machine takes the forms
        // everywhere, libtorch's otherwise; its layers elsewhere.
        if std::env::var("XSTEREO_RESBLOCK").is_err() {
            let lean = kind == Kind::Float && forms() != Forms::Off;
            let node = block.lean_with(&x, node_takes_4x4(&x));
            assert_eq!(max_abs_diff(&block.forward(&x), if lean { &node } else { &want }), 0.0);
        }
    }
    // Under `frozen` (AVX-512) the node's convolutions are F(4x4) wherever src/winograd4x4.cpp's
    // kernels serve (float, at least 128 channels), and from twice as many 4x4 tiles as channels on
    // (512x384 at the paper's widths, batch 1), libtorch's below (256x192, without the kernels; 32
    // channels at 16x16 with them); under `on` always F(4x4).
    let at = |h: i64, w: i64| node_takes_4x4(&Tensor::zeros([1, 256, h, w], (Kind::Float, Device::Cpu)));
    match forms() {
        Forms::Frozen if xstereo::autograd::wino4_available() => {
            assert!(at(48, 64) && at(96, 128));
            assert!(!node_takes_4x4(&Tensor::zeros([1, 32, 16, 16], (Kind::Float, Device::Cpu))));
        }
        Forms::Frozen => assert!(!at(48, 64) && at(96, 128)),
        Forms::On => assert!(at(48, 64) && at(96, 128)),
        Forms::Off => assert!(!at(48, 64) && !at(96, 128)),
    }
    // A failure inside the node's pass comes back as a panic with the message, not an abort.
    let vs = tch::nn::VarStore::new(Device::Cpu);
    let block = ResBlock::new(vs.root(), 4);
    let wrong = Tensor::randn([1, 3, 8, 8], (Kind::Float, Device::Cpu)).set_requires_grad(true);
    let e = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| block.lean(&wrong))).unwrap_err();
    let m = e.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(m.contains("autograd node failed"), "{m}");
}

#[test]
fn the_translators_layer_nodes_have_the_layers_function_and_gradients() {
    use xstereo::models::layers::{conv_norm_node, gauss_conv, gauss_upconv, instance_norm, Conv, NarrowConv};
    let lean = std::env::var("XSTEREO_CONVNORM").map_or(true, |v| v != "autograd");
    // The encoders' c7s1 (on the padded image), d128 / d256 (after the ReLU), the decoders' u128 (on
    // the residual blocks' output) and u64 (after the ReLU), as nodes against their layers; in
    // double precision to 1e-10, in floats the same forward bit for bit and the gradients to rounding.
    let layer = |c: &Conv, x: &Tensor, relu: bool| {
        use tch::nn::Module;
        instance_norm(&c.forward(&if relu { x.relu() } else { x.shallow_clone() }))
    };
    for kind in [Kind::Double, Kind::Float] {
        let mut vs = tch::nn::VarStore::new(Device::Cpu);
        let root = vs.root();
        let cases: Vec<(Conv, [i64; 4], bool)> = vec![
            (gauss_conv(&root / "c7s1", 3, 64, 7, 1, 0), [2, 3, 14, 16], false),
            (gauss_conv(&root / "d", 64, 72, 3, 2, 1), [2, 64, 12, 10], true),
            (gauss_upconv(&root / "u1", 72, 64), [2, 72, 5, 6], false),
            (gauss_upconv(&root / "u2", 64, 64), [1, 64, 6, 5], true),
        ];
        let head = NarrowConv::new(&root / "head", 64, 3, 7, 0);
        // cpu-small's widths (under 64 channels) take the layers.
        let narrow = gauss_conv(&root / "narrow", 16, 32, 3, 2, 1);
        if kind == Kind::Double {
            vs.double();
        }
        let tol = if kind == Kind::Double { 1e-10 } else { 1e-4 };
        let check = |name: &str, got: &Tensor, want: &Tensor, inputs: &[&Tensor]| {
            if kind == Kind::Float {
                assert_eq!(max_abs_diff(got, want), 0.0, "{name}: float forward differs");
            } else {
                assert!(max_abs_diff(got, want) < tol, "{name}: forward differs by {}", max_abs_diff(got, want));
            }
            let weight = Tensor::randn_like(want);
            let (g, wg) = (grads(got, &weight, inputs), grads(want, &weight, inputs));
            // Each gradient at its own scale and at least the first one's (the biases' before a
            // normalisation are zero in truth).
            let floor = wg[0].abs().max().double_value(&[]);
            for (i, (g, wg)) in g.iter().zip(&wg).enumerate() {
                let s = wg.abs().max().double_value(&[]).max(floor);
                assert!(
                    max_abs_diff(g, wg) < tol * s,
                    "{name}: gradient {i} differs by {} (scale {s})",
                    max_abs_diff(g, wg)
                );
            }
        };
        for (i, (c, shape, relu)) in cases.iter().enumerate() {
            // With and without the input's gradient (the encoder's input is an image or a translation).
            for needs in [true, false] {
                let x = Tensor::randn(*shape, (kind, Device::Cpu)).set_requires_grad(needs);
                let Some(got) = conv_norm_node(c, &x, *relu) else {
                    assert!(!lean, "layer {i}: no node taken");
                    continue;
                };
                let mut inputs = vec![&c.ws, c.bs.as_ref().unwrap()];
                if needs {
                    inputs.insert(0, &x);
                }
                check(&format!("{kind:?} layer {i} (input gradient {needs})"), &got, &layer(c, &x, *relu), &inputs);
            }
        }
        let x = Tensor::randn([1, 16, 8, 8], (kind, Device::Cpu)).set_requires_grad(true);
        assert!(conv_norm_node(&narrow, &x, true).is_none(), "32 channels took the node");
        let x = Tensor::randn([2, 64, 9, 8], (kind, Device::Cpu)).set_requires_grad(true);
        match head.relu_padded_node(&x, 3) {
            Some(got) => {
                use tch::nn::Module;
                let want = head.forward(&x.reflection_pad2d([3, 3, 3, 3]).relu());
                check(&format!("{kind:?} head"), &got, &want, &[&x, &head.conv.ws, head.conv.bs.as_ref().unwrap()]);
            }
            None => assert!(!lean, "the head took no node"),
        }
        // Without a graph the layers themselves run (no node).
        tch::no_grad(|| {
            let x = Tensor::randn([1, 3, 14, 16], (kind, Device::Cpu));
            assert!(conv_norm_node(&cases[0].0, &x, false).is_none());
        });
    }
}
