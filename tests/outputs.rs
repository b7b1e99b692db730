//! The outputs stereo users feed disparity into: depth against its formula, Middlebury calibration,
//! the left-right confidence and occlusion filling, KITTI's PNG both ways and as ground truth with the D1 metric, the PLY
//! point cloud, and the curves' smoothing; then `infer` writing them all from a tiny checkpoint.

mod common;
use common::{tiny_run, tiny_with};
use std::path::Path;
use xstereo::eval::dense_metrics;
use xstereo::io::{read_pfm, write_png, Image, Pfm};
use xstereo::outputs::{
    depth, depth_png_values, kitti_values, lr_confidence, lr_fill, mask_below, read_kitti_png, write_kitti_png,
    write_ply, Calib,
};

fn calib(focal: f64, baseline: f64, doffs: f64) -> Calib {
    Calib { focal, baseline, doffs, cx: None, cy: None }
}

#[test]
fn depth_is_focal_times_baseline_over_disparity_plus_doffs() {
    let d = Pfm::grey(4, 1, vec![10.0, 2.5, 0.0, f32::INFINITY]);
    let z = depth(&d, &calib(700.0, 0.2, 0.0));
    assert!((z.data[0] - 14.0).abs() < 1e-5 && (z.data[1] - 56.0).abs() < 1e-4, "{:?}", z.data);
    assert!(z.data[2].is_infinite() && z.data[3].is_infinite(), "d + doffs <= 0 and non-finite d are invalid");
    // doffs shifts the disparity: d = 0 is valid with a positive doffs, and d = -doffs is not.
    let z = depth(&Pfm::grey(2, 1, vec![0.0, -5.0]), &calib(100.0, 3.0, 5.0));
    assert!((z.data[0] - 60.0).abs() < 1e-4 && z.data[1].is_infinite());
    // Millimetres in a 16-bit PNG: 0 for invalid and for depths beyond 65.535 m.
    assert_eq!(depth_png_values(&Pfm::grey(3, 1, vec![1.2345, f32::INFINITY, 70.0])), vec![1235, 0, 0]);
}

#[test]
fn a_middlebury_calib_file_is_parsed_and_a_bad_one_named() {
    let text = "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\ncam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\ndoffs=131.111\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=280\n";
    let c = Calib::parse_middlebury(text, "calib.txt").unwrap();
    assert_eq!(
        (c.focal, c.baseline, c.doffs, c.cx, c.cy),
        (3997.684, 193.001, 131.111, Some(1176.728), Some(1011.728))
    );
    let e = format!("{:#}", Calib::parse_middlebury("cam0=[1 0 2; 0 1]\nbaseline=3\n", "bad.txt").unwrap_err());
    assert!(e.contains("bad.txt") && e.contains("3x3"), "{e}");
    let e = format!("{:#}", Calib::parse_middlebury("cam0=[1 0 2; 0 1 3; 0 0 1]\n", "nob.txt").unwrap_err());
    assert!(e.contains("baseline"), "{e}");
}

#[test]
fn confidence_is_one_where_left_and_right_agree_and_low_where_they_do_not() {
    // A fronto-parallel plane at 3 px seen from both views: d_r at x_r = x_l - 3 is 3 as well.
    let (w, h) = (16usize, 4usize);
    let d_l = Pfm::grey(w, h, vec![3.0; w * h]);
    let mut d_r = Pfm::grey(w, h, vec![3.0; w * h]);
    let c = lr_confidence(&d_l, &d_r, 1.0);
    for y in 0..h {
        for x in 0..w {
            let v = c.data[y * w + x];
            if x >= 3 {
                assert!((v - 1.0).abs() < 1e-6, "consistent pixel ({x},{y}) has confidence {v}");
            } else {
                assert_eq!(v, 0.0, "pixel ({x},{y}) matches outside the right image");
            }
        }
    }
    // The right disparity disagrees by 4 px over columns 4..8 of the right view: left pixels 7..11 that
    // land there lose their confidence, the others keep it.
    for y in 0..h {
        for x in 4..8 {
            d_r.data[y * w + x] = 7.0;
        }
    }
    let c = lr_confidence(&d_l, &d_r, 1.0);
    assert!(c.data[w + 9] < 0.05, "{}", c.data[w + 9]);
    assert!((c.data[w + 13] - 1.0).abs() < 1e-6);
    let masked = mask_below(&d_l, &c, 0.5);
    assert!(masked.data[w + 9].is_nan() && masked.data[w + 13] == 3.0 && masked.data[w].is_nan());
}

/// One row of a scene with known geometry: background at 2 px, a foreground object at 6 px over left
/// columns 20..30. The right view sees the object at 14..24; the background left of it in the left view,
/// columns 16..20, is hidden behind the object in the right view (occluded), and columns 0..2 match
/// left of the right image (out of view).
fn occlusion_row(w: usize) -> (Vec<f32>, Vec<f32>) {
    let d_l: Vec<f32> = (0..w).map(|x| if (20..30).contains(&x) { 6.0 } else { 2.0 }).collect();
    let d_r: Vec<f32> = (0..w).map(|x| if (14..24).contains(&x) { 6.0 } else { 2.0 }).collect();
    (d_l, d_r)
}

#[test]
fn lr_fill_gives_occluded_and_out_of_view_pixels_the_background_and_keeps_consistent_ones() {
    let (w, h) = (40usize, 3usize);
    let (true_l, row_r) = occlusion_row(w);
    // A matcher's typical errors: the object fattened over the occluded background (16..20 at 6 px) and
    // the out-of-view columns at a wrong 0.5 px.
    let mut row_l = true_l.clone();
    row_l[16..20].fill(6.0);
    row_l[0] = 0.5;
    row_l[1] = 0.5;
    let d_l = Pfm::grey(w, h, row_l.repeat(h));
    let d_r = Pfm::grey(w, h, row_r.repeat(h));
    let f = lr_fill(&d_l, &d_r, 1.0);
    for y in 0..h {
        for x in 0..w {
            let (got, want) = (f.data[y * w + x], true_l[x]);
            assert_eq!(got, want, "pixel ({x},{y}): {got} against the truth {want} (input {})", row_l[x]);
        }
    }
    // A consistent map is its own fill, and a looser threshold leaves more pixels alone: at 5 px the
    // fattened pixels (4 px off) and column 1 (1.5 px off) stay; column 0, out of view whatever the
    // threshold, takes its nearest consistent neighbour, column 1.
    let ok = Pfm::grey(w, h, true_l.repeat(h));
    let kept = lr_fill(&ok, &d_r, 1.0);
    assert_eq!(kept.data[2..w].to_vec(), true_l[2..w].to_vec());
    let loose = lr_fill(&d_l, &d_r, 5.0);
    assert_eq!(loose.data[17], 6.0);
    assert_eq!((loose.data[0], loose.data[1]), (0.5, 0.5));
    // A row with no consistent pixel is left as it is (here the right view disagrees everywhere).
    let none = lr_fill(&d_l, &Pfm::grey(w, h, vec![40.0; w * h]), 1.0);
    assert_eq!(none.data, d_l.data);
}

#[test]
fn kitti_png_round_trips_and_serves_as_ground_truth_with_d1() {
    let dir = tempfile::tempdir().unwrap();
    let d = Pfm::grey(3, 2, vec![12.25, 0.0, 100.5, f32::INFINITY, 1.0 / 256.0, 3.3]);
    assert_eq!(kitti_values(&d), vec![3136, 0, 25728, 0, 1, 845]);
    let p = dir.path().join("d.png");
    write_kitti_png(&p, &d).unwrap();
    let back = read_kitti_png(&p).unwrap();
    assert_eq!(back.data[0], 12.25);
    assert_eq!(back.data[2], 100.5);
    assert!(back.data[1].is_infinite() && back.data[3].is_infinite(), "0 reads back as no ground truth");
    assert!((back.data[5] - 3.3).abs() <= 0.5 / 256.0);
    // An 8-bit PNG is not a KITTI disparity.
    write_png(&dir.path().join("rgb.png"), &Image::new(3, 2, 3)).unwrap();
    let e = format!("{:#}", read_kitti_png(&dir.path().join("rgb.png")).unwrap_err());
    assert!(e.contains("16-bit"), "{e}");
    // D1: error > 3 px and > 5 % of the truth. At gt 100, an error of 4 px is not D1 (under 5 px); 6 is.
    let m = dense_metrics(&[104.0, 106.0, 13.5, 10.0], &[100.0, 100.0, 10.0, f32::INFINITY]);
    assert_eq!(m.valid, 3);
    assert!((m.d1 - 200.0 / 3.0).abs() < 1e-9 && (m.bad3 - 100.0).abs() < 1e-9, "{m:?}");
}

#[test]
fn folder_ground_truth_may_be_a_kitti_png() {
    let dir = tempfile::tempdir().unwrap();
    let s = dir.path().join("scene");
    let img = Image::new(3, 4, 8);
    write_png(&s.join("left.png"), &img).unwrap();
    write_png(&s.join("right.png"), &img).unwrap();
    write_kitti_png(&s.join("disp.png"), &Pfm::grey(8, 4, vec![2.0; 32])).unwrap();
    let src = xstereo::data::folder::FolderSource::open(dir.path()).unwrap();
    use xstereo::data::PairSource;
    assert_eq!(src.load(0).unwrap().disp.unwrap().data, vec![2.0; 32]);
}

#[test]
fn the_point_cloud_has_a_ply_header_and_one_point_per_valid_pixel() {
    let dir = tempfile::tempdir().unwrap();
    let (w, h) = (5usize, 3usize);
    let mut z = Pfm::grey(w, h, vec![2.0; w * h]);
    z.data[7] = f32::INFINITY;
    let mut colour = Image::new(3, h, w);
    colour.data.fill(1.0);
    let p = dir.path().join("c.ply");
    let n = write_ply(&p, &z, &colour, &calib(10.0, 1.0, 0.0)).unwrap();
    assert_eq!(n, w * h - 1);
    let bytes = std::fs::read(&p).unwrap();
    let end = b"end_header\n";
    let at = bytes.windows(end.len()).position(|x| x == end).unwrap() + end.len();
    let header = String::from_utf8_lossy(&bytes[..at]);
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"), "{header}");
    assert!(header.contains(&format!("element vertex {}\n", w * h - 1)));
    assert_eq!(bytes.len() - at, n * 15, "3 floats and 3 bytes a point");
    // The first point is pixel (0, 0): x = (0 - 2) * 2 / 10 = -0.4, y = (0 - 1) * 2 / 10 = -0.2, z = 2.
    let f = |k: usize| f32::from_le_bytes(bytes[at + 4 * k..at + 4 * k + 4].try_into().unwrap());
    assert_eq!((f(0), f(1), f(2)), (-0.4, -0.2, 2.0));
    assert_eq!(&bytes[at + 12..at + 15], &[255, 255, 255]);
    let e = format!("{:#}", write_ply(&p, &z, &Image::new(3, 2, 2), &calib(1.0, 1.0, 0.0)).unwrap_err());
    assert!(e.contains("2x2"), "{e}");
}

#[test]
fn smoothing_averages_a_centred_window() {
    let s = xstereo::draw::smooth(&[0.0, 3.0, 0.0, 3.0, 0.0], 3);
    assert_eq!(s, vec![1.5, 1.0, 2.0, 1.0, 1.5]);
    assert_eq!(xstereo::draw::smooth(&[1.0, 2.0], 1), vec![1.0, 2.0]);
}

#[test]
fn infer_writes_depth_confidence_kitti_a_point_cloud_and_the_fake_nir() {
    let dir = tempfile::tempdir().unwrap();
    let run = tiny_run(dir.path(), tiny_with(&[]));
    let pair = xstereo::data::procedural::scene(1, 0, 96, 64);
    let (l, r) = (dir.path().join("l.png"), dir.path().join("r.png"));
    write_png(&l, &pair.left).unwrap();
    write_png(&r, &pair.right).unwrap();
    let o = |f: &str| dir.path().join(f);
    let bin = env!("CARGO_BIN_EXE_xstereo");
    let out = std::process::Command::new(bin)
        .args(["infer", l.to_str().unwrap(), r.to_str().unwrap(), "-o", o("d.pfm").to_str().unwrap()])
        .args(["--checkpoint", run.to_str().unwrap(), "--focal", "100", "--baseline", "0.5"])
        .args(["--depth", o("z.pfm").to_str().unwrap(), "--depth-png", o("z.png").to_str().unwrap()])
        .args(["--confidence", o("c.pfm").to_str().unwrap(), "--kitti", o("k.png").to_str().unwrap()])
        .args(["--ply", o("p.ply").to_str().unwrap(), "--fake-nir", o("f.png").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d = read_pfm(&o("d.pfm")).unwrap();
    let z = read_pfm(&o("z.pfm")).unwrap();
    for (dv, zv) in d.data.iter().zip(&z.data) {
        if *dv > 0.0 {
            assert!((zv * dv - 50.0).abs() < 1e-3 * 50.0, "z * d = f B: {zv} * {dv}");
        }
    }
    let c = read_pfm(&o("c.pfm")).unwrap();
    assert!(c.data.iter().all(|v| (0.0..=1.0).contains(v)));
    let fake = xstereo::io::read_image(&o("f.png")).unwrap();
    assert_eq!((fake.c, fake.w, fake.h), (1, 96, 64), "the fake NIR is one channel at the input's size");
    for f in ["c.png", "k.png", "z.png", "p.ply"] {
        assert!(Path::new(&o(f)).exists(), "{f} missing");
    }
    let k = read_kitti_png(&o("k.png")).unwrap();
    assert!(k.data.iter().zip(&d.data).all(|(a, b)| !a.is_finite() || (a - b).abs() <= 1.0 / 256.0 + 1e-6));
    // Occlusion filling keeps every consistent pixel and gives the others a consistent pixel's value of
    // their row (or leaves them, in a row with none).
    let out = std::process::Command::new(bin)
        .args(["infer", l.to_str().unwrap(), r.to_str().unwrap(), "-o", o("f.pfm").to_str().unwrap()])
        .args(["--checkpoint", run.to_str().unwrap(), "--lr-fill", "1"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let filled = read_pfm(&o("f.pfm")).unwrap();
    let (w, edge) = (d.w, (-1.0f32).exp());
    for y in 0..d.h {
        let row = y * w..(y + 1) * w;
        let consistent: Vec<f32> = row.clone().filter(|&i| c.data[i] >= edge * 0.999).map(|i| d.data[i]).collect();
        for i in row {
            let (raw, got) = (d.data[i], filled.data[i]);
            if c.data[i] > edge * 1.001 {
                assert_eq!(got, raw, "consistent pixel {i} changed");
            } else if c.data[i] < edge * 0.999 {
                assert!(got == raw || consistent.contains(&got), "pixel {i}: {got} is no consistent value of its row");
            }
        }
    }
    // Depth without calibration is refused with a clear message.
    let out = std::process::Command::new(bin)
        .args(["infer", l.to_str().unwrap(), r.to_str().unwrap(), "-o", o("d2.pfm").to_str().unwrap()])
        .args(["--checkpoint", run.to_str().unwrap(), "--depth", o("z2.pfm").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--focal"), "{}", String::from_utf8_lossy(&out.stderr));
}
