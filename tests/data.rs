//! The data layer: the PittsStereo reader on a tree written here in the documented format, the
//! folder and list layouts (on the shared real data where present), the NIR rendering, procedural
//! ground truth, reproducible loader order, and errors that name the file and line.

mod common;
use std::path::Path;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;
use tch::{Kind, Tensor};
use xstereo::config::Spectrum;
use xstereo::data::folder::FolderSource;
use xstereo::data::loader::{batch_indices, load_batch, Loader, LoaderOptions};
use xstereo::data::nir::NirModel;
use xstereo::data::pitts::{read_keypoints, PittsSource};
use xstereo::data::procedural::{scene, scene_views, ProceduralSource};
use xstereo::data::{PairSource, Prepare};
use xstereo::io::{read_image, read_pfm, write_png, write_png16_grey, Image};
use xstereo::warp::warp;

fn solid(c: usize, w: usize, h: usize, v: f32) -> Image {
    Image { c, h, w, data: vec![v; c * w * h] }
}

/// Writes a small PittsStereo tree: two collections, one of them a test collection with keypoints.
pub fn write_pitts_tree(root: &Path) {
    std::fs::create_dir_all(root.join("lists")).unwrap();
    for (col, keys) in [("20170221_1357", vec!["0001", "0002"]), ("20170222_0951", vec!["0100"])] {
        let lines: Vec<String> = keys.iter().map(|k| format!("{col} {k} 1000 2000 1.5 1.7")).collect();
        std::fs::write(root.join("lists").join(format!("{col}.txt")), lines.join("\n") + "\n").unwrap();
        for k in keys {
            let d = root.join("data").join(col);
            write_png(&d.join("RGBResize").join(format!("{k}_RGBResize.png")), &solid(3, 58, 43, 0.5)).unwrap();
            write_png(&d.join("NIRResize").join(format!("{k}_NIRResize.png")), &solid(1, 58, 43, 0.3)).unwrap();
            if col == "20170222_0951" {
                std::fs::create_dir_all(d.join("Keypoint")).unwrap();
                std::fs::write(
                    d.join("Keypoint").join(format!("{k}_Keypoint.txt")),
                    "0.5 0.5 0.05 0\n0.1 0.9 0.02 4\n",
                )
                .unwrap();
            }
        }
    }
}

#[test]
fn pittsstereo_reader_on_a_tree_in_the_documented_format() {
    let dir = tempfile::tempdir().unwrap();
    write_pitts_tree(dir.path());
    let train = PittsSource::open(dir.path(), None, false).unwrap();
    assert_eq!(train.len(), 2, "the non-test collection trains");
    assert_eq!(train.name(0), "20170221_1357/0001");
    let p = train.load(1).unwrap();
    assert_eq!((p.left.c, p.right.c, p.left.w, p.left.h), (3, 1, 58, 43), "VIS colour, NIR grey");
    let test = PittsSource::open(dir.path(), None, true).unwrap();
    assert_eq!(test.len(), 1);
    let kps = read_keypoints(&test.entries[0].keypoints).unwrap();
    assert_eq!(kps.len(), 2);
    assert_eq!((kps[1].class, kps[1].d), (4, 0.02));
    // Pixel index = round(x * w) - 1 (clamped): 0.5 * 58 = 29 -> 28; 0.5 * 43 = 21.5 -> 22 -> 21.
    assert_eq!(kps[0].pixel(58, 43), (28, 21));
    assert_eq!(kps[1].pixel(58, 43), (5, 38));
    // Named collections.
    let one = PittsSource::open(dir.path(), Some(&["20170222_0951".to_string()]), false).unwrap();
    assert_eq!(one.len(), 1);
}

#[test]
fn malformed_keypoint_and_list_lines_name_the_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let k = dir.path().join("k.txt");
    std::fs::write(&k, "0.5 0.5 0.05 0\n0.5 oops 0.1 2\n").unwrap();
    let e = format!("{:#}", read_keypoints(&k).unwrap_err());
    assert!(e.contains("k.txt:2"), "{e}");
    std::fs::write(&k, "0.5 0.5 0.05 9\n").unwrap();
    let e = format!("{:#}", read_keypoints(&k).unwrap_err());
    assert!(e.contains("k.txt:1") && e.contains("class"), "{e}");
    let list = dir.path().join("pairs.txt");
    write_png(&dir.path().join("l.png"), &solid(3, 8, 8, 0.2)).unwrap();
    std::fs::write(&list, "# comment\nl.png l.png\nl.png\n").unwrap();
    let e = format!("{:#}", FolderSource::open_list(&list).err().unwrap());
    assert!(e.contains("pairs.txt:3"), "{e}");
    std::fs::write(&list, "l.png missing.png\n").unwrap();
    let e = format!("{:#}", FolderSource::open_list(&list).err().unwrap());
    assert!(e.contains("pairs.txt:1") && e.contains("missing.png"), "{e}");
}

#[test]
fn bad_images_give_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("s1");
    std::fs::create_dir_all(&s).unwrap();
    write_png(&s.join("left.png"), &solid(3, 16, 8, 0.2)).unwrap();
    write_png(&s.join("right.png"), &solid(1, 12, 8, 0.2)).unwrap();
    let src = FolderSource::open(dir.path()).unwrap();
    let e = format!("{:#}", src.load(0).unwrap_err());
    assert!(e.contains("size mismatch") && e.contains("right.png") && e.contains("12x8"), "{e}");
    std::fs::write(s.join("right.png"), b"not a png at all").unwrap();
    let e = format!("{:#}", src.load(0).unwrap_err());
    assert!(e.contains("right.png") && e.contains("decode"), "{e}");
    std::fs::remove_file(s.join("right.png")).unwrap();
    let e = format!("{:#}", FolderSource::open(dir.path()).err().unwrap());
    assert!(e.contains("no right.png"), "{e}");
    let e = format!("{:#}", read_image(&dir.path().join("nope.png")).unwrap_err());
    assert!(e.contains("nope.png") && e.contains("does not exist"), "{e}");
}

#[test]
fn skip_bad_skips_unreadable_samples_and_counts_them() {
    let dir = tempfile::tempdir().unwrap();
    for (i, good) in [true, false, true].iter().enumerate() {
        let s = dir.path().join(format!("s{i}"));
        write_png(&s.join("left.png"), &solid(3, 64, 64, 0.2)).unwrap();
        if *good {
            write_png(&s.join("right.png"), &solid(1, 64, 64, 0.2)).unwrap();
        } else {
            std::fs::write(s.join("right.png"), b"broken").unwrap();
        }
    }
    let src = FolderSource::open(dir.path()).unwrap();
    let prep = Prepare { size: (64, 64), crop: None, truth: false, left_nir: false };
    let skipped = AtomicUsize::new(0);
    let err = (0..6)
        .find_map(|b| load_batch(&src, &prep, 3, 1, b, false, &skipped).err())
        .expect("a batch holds the bad sample");
    assert!(format!("{err:#}").contains("s1"), "{err:#}");
    let b = load_batch(&src, &prep, 3, 1, 0, true, &skipped).unwrap();
    assert_eq!(b.n, 3);
    assert_eq!(skipped.load(std::sync::atomic::Ordering::Relaxed), 1);
}

#[test]
fn folder_layout_on_the_shared_data_with_16_bit_and_grey_images() {
    let Some(root) = common::shared_data("cross_spectral") else {
        return;
    };
    let src = FolderSource::open(&root).unwrap();
    assert!(src.len() >= 3);
    for i in 0..src.len() {
        let p = src.load(i).unwrap();
        assert_eq!(p.left.c, 3, "{}", p.name);
        assert_eq!(p.right.c, 1, "{}: NIR is grey", p.name);
        let prep = Prepare { size: (128, 64), crop: Some((64, 64)), truth: false, left_nir: false };
        let (l, r) = prep.apply(&p, &mut xstereo::rng::Rng::new(1));
        assert_eq!((l.c, l.w, l.h, r.c, r.w, r.h), (3, 64, 64, 3, 64, 64));
    }
    // 16-bit PNGs read to the same [0, 1] scale.
    let dir = tempfile::tempdir().unwrap();
    let g = Image { c: 1, h: 2, w: 2, data: vec![0.0, 0.25, 0.5, 1.0] };
    write_png16_grey(&dir.path().join("g16.png"), &g).unwrap();
    let back = read_image(&dir.path().join("g16.png")).unwrap();
    for (a, b) in back.data.iter().zip(&g.data) {
        assert!((a - b).abs() < 1e-4);
    }
}

#[test]
fn nir_model_matches_the_shared_json_and_known_pixels() {
    let m = NirModel::default();
    // Black: the constant term. White: the sum of all coefficients, clamped to [0, 1].
    assert!((m.apply(0.0, 0.0, 0.0) - 0.23776584156307698).abs() < 1e-12);
    let sum: f64 = m.coefficients.iter().sum();
    assert_eq!(m.apply(1.0, 1.0, 1.0), sum.clamp(0.0, 1.0));
    // Pure green (0, 1, 0): 1 + g + g^2 + g^3 terms.
    let c = &m.coefficients;
    assert!((m.apply(0.0, 1.0, 0.0) - (c[0] + c[2] + c[5] + c[11]).clamp(0.0, 1.0)).abs() < 1e-12);
    // Mid grey (0.5, 0.5, 0.5), written out term by term.
    let h = 0.5f64;
    let want = c[0]
        + (c[1] + c[2] + c[3]) * h
        + (c[4..10].iter().sum::<f64>()) * h * h
        + (c[10..20].iter().sum::<f64>()) * h * h * h;
    assert!((m.apply(0.5, 0.5, 0.5) - want.clamp(0.0, 1.0)).abs() < 1e-12);
    if let Some(p) = common::shared_data("nir_poly3.json") {
        assert_eq!(NirModel::from_json(&p).unwrap(), m, "the carried coefficients are the shared file's");
    }
}

#[test]
fn simulate_render_keeps_the_ground_truth_exact() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in");
    let s = input.join("scene");
    let mut left = Image::new(3, 4, 6);
    for (i, v) in left.data.iter_mut().enumerate() {
        *v = (i % 7) as f32 / 7.0;
    }
    write_png(&s.join("left.png"), &left).unwrap();
    write_png(&s.join("right.png"), &left).unwrap();
    let gt =
        xstereo::io::Pfm::grey(6, 4, (0..24).map(|i| if i == 5 { f32::INFINITY } else { i as f32 * 0.25 }).collect());
    xstereo::io::write_pfm(&s.join("disp.pfm"), &gt).unwrap();
    let out = dir.path().join("out");
    let n = xstereo::simulate::render(&input, &out, &NirModel::default(), |_| {}).unwrap();
    assert_eq!(n, 1);
    assert_eq!(
        read_pfm(&out.join("scene/disp.pfm")).unwrap().data.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
        gt.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
    let r = read_image(&out.join("scene/right.png")).unwrap();
    assert_eq!(r.c, 1, "the rendering is a 1-channel NIR image");
    let src = read_image(&s.join("right.png")).unwrap();
    let m = NirModel::default();
    for i in [0usize, 7, 13, 23] {
        let n = src.h * src.w;
        let want = m.apply(src.data[i] as f64, src.data[n + i] as f64, src.data[2 * n + i] as f64);
        assert!((r.data[i] as f64 - want).abs() <= 0.5 / 255.0 + 1e-6, "pixel {i}: {} vs {want}", r.data[i]);
    }
    assert_eq!(read_image(&out.join("scene/left.png")).unwrap().data, read_image(&s.join("left.png")).unwrap().data);
}

#[test]
fn procedural_ground_truth_passes_the_warp_check() {
    for i in 0..3 {
        let v = scene_views(11, i, 128, 96);
        let again = scene(11, i, 128, 96);
        assert_eq!(again.left.data, v.left_vis.data, "deterministic from the seed");
        assert_eq!(again.right.data, v.right_nir.data);
        assert!(v.disp.data.iter().all(|d| d.is_finite() && *d >= 0.0 && *d <= 0.1 * 128.0 + 1e-3));
        let d = Tensor::from_slice(&v.disp.data).view([1, 1, 96, 128]);
        // In each spectrum, warping the right view by the ground truth (at x - d) rebuilds the left
        // view far better than the flipped sign does.
        for (left, right, what) in [(&v.left_vis, &v.right_vis, "VIS"), (&v.left_nir, &v.right_nir, "NIR")] {
            let (l, r) = (left.to_tensor(), right.to_tensor());
            let (e_true, e_flip) = (warp_error(left, right, &v.disp, -1.0), warp_error(left, right, &v.disp, 1.0));
            assert!(e_true < 0.5 * e_flip, "scene {i} {what}: {e_true} vs flipped {e_flip}");
            // Apart from occlusions, the rebuilt view matches closely.
            let (rec, m) = warp(&r, &d, -1.0);
            let close = (rec - &l).abs().lt(0.08).to_kind(Kind::Float) * &m;
            let frac =
                close.sum(Kind::Float).double_value(&[]) / (m.sum(Kind::Float).double_value(&[]) * left.c as f64);
            assert!(frac > 0.75, "scene {i} {what}: only {frac} of in-view pixels rebuilt within 0.08");
        }
        // And the two spectra really differ: NIR is not a grey version of VIS.
        let grey = v.left_vis.to_grey();
        let diff: f32 =
            grey.data.iter().zip(&v.left_nir.data).map(|(a, b)| (a - b).abs()).sum::<f32>() / grey.data.len() as f32;
        assert!(diff > 0.05, "scene {i}: NIR too close to grey VIS ({diff})");
    }
}

/// Mean |rebuilt - left| over in-view pixels when `right` is warped by `disp` (sign -1: at x - d, the
/// convention; +1: the flipped sign).
fn warp_error(left: &Image, right: &Image, disp: &xstereo::io::Pfm, sign: f64) -> f64 {
    let d = Tensor::from_slice(&disp.data).view([1, 1, disp.h as i64, disp.w as i64]);
    let (rec, m) = warp(&right.to_tensor(), &d, sign);
    xstereo::losses::masked_mean(&(rec - left.to_tensor()).abs(), &m).double_value(&[])
}

#[test]
fn simulate_aligned_warps_the_vis_by_a_known_field_and_keeps_the_real_nir() {
    // A textured aligned pair at 4x the output size: RGB stripes and blobs, an NIR that is not a
    // per-pixel function of the RGB (its own pattern added).
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("pairs");
    std::fs::create_dir_all(&root).unwrap();
    let (w, h) = (256usize, 192usize);
    let mut rgb = Image::new(3, h, w);
    let mut nir = Image::new(1, h, w);
    for y in 0..h {
        for x in 0..w {
            let (xf, yf) = (x as f32, y as f32);
            let t = ((xf * 0.21).sin() * (yf * 0.13).cos() + (xf * 0.05 + yf * 0.07).sin()) * 0.25 + 0.5;
            for c in 0..3 {
                rgb.set(
                    c,
                    y,
                    x,
                    (t * (0.6 + 0.2 * c as f32) + 0.1 * ((xf + 7.0 * c as f32) * 0.37).sin()).clamp(0.0, 1.0),
                );
            }
            nir.set(0, y, x, (1.0 - t * 0.7 + 0.2 * ((xf * 0.11 + yf * 0.17).cos())).clamp(0.0, 1.0));
        }
    }
    write_png(&root.join("a_rgb.png"), &rgb).unwrap();
    write_png(&root.join("a_nir.png"), &nir).unwrap();
    // As stored (8-bit).
    let (rgb, nir) = (read_image(&root.join("a_rgb.png")).unwrap(), read_image(&root.join("a_nir.png")).unwrap());
    let (ow, oh) = (64usize, 48usize);
    for right in [Spectrum::Nir, Spectrum::Vis] {
        let out = dir.path().join(format!("{right:?}"));
        let n = xstereo::simulate::aligned(&root, ow, oh, 3, 1, right, &out, |_| {}).unwrap();
        assert_eq!(n, 1);
        let s = out.join("pairs_a");
        let (left, left_nir, r) = (
            read_image(&s.join("left.png")).unwrap(),
            read_image(&s.join("left_nir.png")).unwrap(),
            read_image(&s.join("right.png")).unwrap(),
        );
        let disp = read_pfm(&s.join("disp.pfm")).unwrap();
        assert_eq!((left.c, left.w, left.h, disp.w, disp.h), (3, ow, oh, ow, oh));
        assert!(disp.data.iter().all(|d| d.is_finite() && *d >= 0.0 && *d <= 0.1 * ow as f32 + 1e-3));
        assert!(disp.data.iter().any(|d| *d > 2.0), "the field has real disparities");
        // The right view is the real image of its spectrum, only shrunk.
        let want = if right == Spectrum::Nir { nir.resize(ow, oh) } else { rgb.resize(ow, oh) };
        assert_eq!(r.c, want.c);
        assert!(r.data.iter().zip(&want.data).all(|(a, b)| (a - b).abs() <= 0.5 / 255.0 + 1e-6));
        // Warping the right view by the ground truth (at x - d) rebuilds the left view of its spectrum,
        // far better than the flipped sign does.
        let same = if right == Spectrum::Nir { &left_nir } else { &left };
        let (e_true, e_flip) = (warp_error(same, &r, &disp, -1.0), warp_error(same, &r, &disp, 1.0));
        assert!(e_true < 0.02 && e_true < 0.3 * e_flip, "{right:?}: {e_true} vs flipped {e_flip}");
    }
    // The same seed gives the same pair; another seed another field.
    let a = read_pfm(&dir.path().join("Nir/pairs_a/disp.pfm")).unwrap();
    let b = read_pfm(&dir.path().join("Vis/pairs_a/disp.pfm")).unwrap();
    assert_eq!(a.data, b.data);
    xstereo::simulate::aligned(&root, ow, oh, 4, 1, Spectrum::Nir, &dir.path().join("s4"), |_| {}).unwrap();
    assert_ne!(read_pfm(&dir.path().join("s4/pairs_a/disp.pfm")).unwrap().data, a.data);
    // More fields: one pair each, the first the single field's, the others their own.
    let n = xstereo::simulate::aligned(&root, ow, oh, 3, 3, Spectrum::Nir, &dir.path().join("f3"), |_| {}).unwrap();
    assert_eq!(n, 3);
    let f: Vec<Vec<f32>> =
        (0..3).map(|j| read_pfm(&dir.path().join(format!("f3/pairs_a_f{j:03}/disp.pfm"))).unwrap().data).collect();
    assert_eq!(f[0], a.data);
    assert!(f[1] != f[0] && f[2] != f[1] && f[2] != f[0]);
    // Bad input names the file.
    std::fs::remove_file(root.join("a_nir.png")).unwrap();
    let e =
        xstereo::simulate::aligned(&root, ow, oh, 3, 1, Spectrum::Nir, &dir.path().join("bad"), |_| {}).unwrap_err();
    assert!(format!("{e:#}").contains("a_nir.png"), "{e:#}");
}

#[test]
fn simulate_aligned_on_the_real_epfl_pairs_keeps_their_nir_real() {
    let Some(root) = common::shared_data("aligned_rgbnir/epfl_country") else { return };
    let pairs = xstereo::data::aligned::read_pairs(&root, 2).unwrap();
    for (i, (key, rgb, nir)) in pairs.iter().enumerate() {
        let v = xstereo::data::aligned::aligned_views(rgb, nir, 7, i as u64, 128, 128);
        // In each spectrum the ground truth rebuilds the left view from the right one.
        for (left, right, what) in [(&v.left_vis, &v.right_vis, "VIS"), (&v.left_nir, &v.right_nir, "NIR")] {
            let (e_true, e_flip) = (warp_error(left, right, &v.disp, -1.0), warp_error(left, right, &v.disp, 1.0));
            assert!(e_true < 0.5 * e_flip, "pair {key} {what}: {e_true} vs flipped {e_flip}");
        }
        // And the NIR is the camera's: far from the grey VIS.
        let grey = v.left_vis.to_grey();
        let diff: f32 =
            grey.data.iter().zip(&v.left_nir.data).map(|(a, b)| (a - b).abs()).sum::<f32>() / grey.data.len() as f32;
        assert!(diff > 0.05, "pair {key}: NIR too close to grey VIS ({diff})");
    }
}

/// Pearson correlation of the band-passed (3x3 box minus 9x9 box) images: how much texture they share.
fn band_pass_correlation(a: &Image, b: &Image) -> f64 {
    let bp = |i: &Image| {
        let t = i.to_tensor();
        t.avg_pool2d([3, 3], [1, 1], [1, 1], false, false, None::<i64>)
            - t.avg_pool2d([9, 9], [1, 1], [4, 4], false, false, None::<i64>)
    };
    let (x, y) = (bp(a), bp(b));
    let (x, y) = (&x - x.mean(Kind::Float), &y - y.mean(Kind::Float));
    ((&x * &y).mean(Kind::Float) / ((&x * &x).mean(Kind::Float) * (&y * &y).mean(Kind::Float)).sqrt()).double_value(&[])
}

#[test]
fn procedural_spectra_share_shading_but_not_albedo() {
    // Shading (geometry) is the same at every wavelength, so the NIR texture follows the VIS texture
    // in part, as in the real aligned pairs (band-pass correlation of grey VIS and NIR, median 0.40
    // there); when vegetation's NIR texture was independent of VIS, this median was 0.00.
    let mut r: Vec<f64> = (0..15)
        .map(|i| {
            let v = scene_views(5, i, 128, 128);
            band_pass_correlation(&v.left_vis.to_grey(), &v.left_nir)
        })
        .collect();
    r.sort_by(|a, b| a.partial_cmp(b).unwrap());
    assert!(r[7] > 0.1, "median band-pass correlation of VIS and NIR {} (all: {r:?})", r[7]);
    assert!(r[7] < 0.6, "NIR texture should not be a copy of VIS ({})", r[7]);
}

#[test]
fn loader_order_is_reproducible_from_a_seed_and_resumes_mid_stream() {
    let a: Vec<Vec<usize>> = (0..6).map(|b| batch_indices(10, 3, 42, b)).collect();
    let b: Vec<Vec<usize>> = (0..6).map(|b| batch_indices(10, 3, 42, b)).collect();
    assert_eq!(a, b);
    let c: Vec<Vec<usize>> = (0..6).map(|b| batch_indices(10, 3, 43, b)).collect();
    assert_ne!(a, c, "another seed, another order");
    // Within an epoch (3 batches of 3 from 10) no sample repeats.
    let mut first: Vec<usize> = a[..3].concat();
    first.sort();
    first.dedup();
    assert_eq!(first.len(), 9);
    // The threaded loader yields the same batches, from any start.
    let src: Arc<dyn PairSource> = Arc::new(ProceduralSource::new(10, 1, 64, 64));
    let prep = Prepare { size: (64, 64), crop: None, truth: false, left_nir: false };
    let o = LoaderOptions { batch: 3, seed: 42, start: 0, workers: 2, prefetch: 2, skip_bad: false };
    let mut full = Loader::new(src.clone(), prep, o);
    let names: Vec<Vec<String>> = (0..5).map(|_| full.next_batch().unwrap().names).collect();
    let mut resumed = Loader::new(src.clone(), prep, LoaderOptions { start: 3, ..o });
    assert_eq!(resumed.next_batch().unwrap().names, names[3]);
    assert_eq!(resumed.next_batch().unwrap().names, names[4]);
    let expect: Vec<String> = a[0].iter().map(|i| src.name(*i)).collect();
    assert_eq!(names[0], expect);
}

/// The error of loading, under `prep`, a folder with one 16x16 scene `name` of only left.png and
/// right.png (no ground truth, no left NIR): a loader that needs either must refuse it.
fn bare_folder_scene_error(name: &str, prep: Prepare) -> String {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join(name);
    write_png(&s.join("left.png"), &solid(3, 16, 16, 0.2)).unwrap();
    write_png(&s.join("right.png"), &solid(1, 16, 16, 0.2)).unwrap();
    let src = FolderSource::open(dir.path()).unwrap();
    let r = load_batch(&src, &prep, 1, 1, 0, false, &AtomicUsize::new(0));
    format!("{:#}", r.err().expect("a scene without what the loader needs is refused"))
}

#[test]
fn the_left_nir_rendering_is_loaded_for_the_oracle_and_pairs_without_it_are_refused() {
    // Loaded at the scene's own size, the batch's left NIR is the scene's left NIR in three channels.
    let src = ProceduralSource::new(2, 5, 64, 64);
    let skipped = AtomicUsize::new(0);
    let prep = Prepare { size: (64, 64), crop: None, truth: false, left_nir: true };
    let hb = load_batch(&src, &prep, 2, 5, 0, false, &skipped).unwrap();
    let got = hb.left_nir_tensor(tch::Device::Cpu).expect("left NIR loaded");
    assert_eq!(got.size(), [2, 3, 64, 64]);
    for (t, name) in hb.names.iter().enumerate() {
        let i: u64 = name.rsplit('_').next().unwrap().parse().unwrap();
        let want = xstereo::data::procedural::scene(5, i, 64, 64).left_nir.expect("procedural renders it").to_rgb();
        let want = tch::Tensor::from_slice(&want.data).view([3, 64, 64]);
        let diff = (got.get(t as i64) - &want).abs().max().double_value(&[]);
        assert!(diff < 1e-6, "{name}: left NIR differs by {diff}");
    }
    // Under a crop it stays aligned with the left view: the same window of the same scene.
    let crop = Prepare { size: (64, 64), crop: Some((32, 32)), truth: true, left_nir: true };
    let hc = load_batch(&src, &crop, 2, 5, 0, false, &skipped).unwrap();
    assert_eq!(hc.left_nir_tensor(tch::Device::Cpu).unwrap().size(), [2, 3, 32, 32]);
    // Without the flag nothing is loaded.
    let none = load_batch(&src, &Prepare { left_nir: false, ..prep }, 2, 5, 0, false, &skipped).unwrap();
    assert!(none.left_nir.is_none());
    // A folder scene has no left NIR rendering: the error names the sample and the key.
    let e = bare_folder_scene_error("nonir", Prepare { size: (16, 16), crop: None, truth: false, left_nir: true });
    assert!(e.contains("nonir") && e.contains("nir_oracle"), "{e}");
}

#[test]
fn true_disparities_follow_the_resize_and_pairs_without_them_are_refused() {
    // Procedural scenes at 64x64 loaded at 32x32: the disparities are resized as the images and halved.
    let src = ProceduralSource::new(2, 5, 64, 64);
    let skipped = AtomicUsize::new(0);
    let full = load_batch(
        &src,
        &Prepare { size: (64, 64), crop: None, truth: true, left_nir: false },
        2,
        5,
        0,
        false,
        &skipped,
    )
    .unwrap();
    let half = load_batch(
        &src,
        &Prepare { size: (32, 32), crop: None, truth: true, left_nir: false },
        2,
        5,
        0,
        false,
        &skipped,
    )
    .unwrap();
    let mean = |v: &[f32]| v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64;
    let (df, dh) = (full.disp.as_ref().unwrap(), half.disp.as_ref().unwrap());
    assert_eq!((df.len(), dh.len()), (2 * 64 * 64, 2 * 32 * 32));
    assert!(df.iter().chain(dh).all(|v| v.is_finite() && *v > 0.0), "procedural truth is dense");
    let ratio = mean(dh) / mean(df);
    assert!((ratio - 0.5).abs() < 0.01, "disparity ratio {ratio}");
    assert_eq!(full.disp_tensor(tch::Device::Cpu).unwrap().size(), [2, 1, 64, 64]);
    // Without `truth` nothing is loaded.
    let none = load_batch(
        &src,
        &Prepare { size: (64, 64), crop: None, truth: false, left_nir: false },
        2,
        5,
        0,
        false,
        &skipped,
    )
    .unwrap();
    assert!(none.disp.is_none() && none.disp_tensor(tch::Device::Cpu).is_none());
    // A folder scene without disp.pfm cannot feed loss.aux_disparity = "truth": the error names it.
    let e = bare_folder_scene_error("nodisp", Prepare { size: (16, 16), crop: None, truth: true, left_nir: false });
    assert!(e.contains("nodisp") && e.contains("aux_disparity"), "{e}");
}
