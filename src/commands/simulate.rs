//! `xstereo simulate`: cross-spectral stereo data with exact ground truth, in the folder layout.
//! `render` replaces the right view of any RGB stereo set with its NIR rendering under the cubic
//! RGB->NIR model (geometry and ground truth untouched); `procedural` writes procedural scenes;
//! `aligned` makes stereo pairs with real NIR appearance from pixel-aligned RGB/NIR pairs
//! (`data::aligned`).

use crate::config::Spectrum;
use crate::data::folder::FolderSource;
use crate::data::nir::NirModel;
use crate::data::{aligned, procedural, PairSource};
use crate::io::{write_pfm, write_png};
use anyhow::{Context, Result};
use std::path::Path;

/// Renders every scene of the folder layout under `input` into `out`; returns the scene count.
pub fn render(input: &Path, out: &Path, model: &NirModel, mut progress: impl FnMut(&str)) -> Result<usize> {
    let src = FolderSource::open(input)?;
    for i in 0..src.len() {
        let p = src.load(i)?;
        let dir = out.join(&p.name);
        std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
        write_png(&dir.join("left.png"), &p.left.to_rgb())?;
        write_png(&dir.join("right.png"), &model.render(&p.right))?;
        if let Some(d) = &p.disp {
            write_pfm(&dir.join("disp.pfm"), d)?;
        }
        let meta_in = src.entries[i].left.with_file_name("meta.json");
        let mut meta = serde_json::json!({
            "rendered_by": "xstereo simulate render",
            "right": "NIR rendering of the original right view under the cubic RGB->NIR model fitted on EPFL RGB-NIR 'country' (held-out R^2 0.585)",
            "left": "original left view (VIS)",
        });
        if let Ok(text) = std::fs::read_to_string(&meta_in) {
            if let Ok(orig) = serde_json::from_str::<serde_json::Value>(&text) {
                meta["original"] = orig;
            }
        }
        std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
        progress(&p.name);
    }
    Ok(src.len())
}

/// Writes `count` procedural scenes of `w` x `h` from `seed` into `out/<name>/`, the right view in `right`.
pub fn procedural(
    count: usize,
    w: usize,
    h: usize,
    seed: u64,
    right: Spectrum,
    out: &Path,
    mut progress: impl FnMut(&str),
) -> Result<()> {
    for i in 0..count {
        let views = procedural::scene_views(seed, i as u64, w, h);
        // The left view's true NIR: what a perfect translator would give (the translation's ceiling).
        let left_nir = views.left_nir.clone();
        let p = procedural::pair_of(views, seed, i as u64, right);
        let dir = out.join(&p.name);
        write_png(&dir.join("left.png"), &p.left)?;
        write_png(&dir.join("left_nir.png"), &left_nir)?;
        write_png(&dir.join("right.png"), &p.right)?;
        write_pfm(&dir.join("disp.pfm"), p.disp.as_ref().unwrap())?;
        let meta = serde_json::json!({
            "source": "xstereo simulate procedural",
            "seed": seed, "index": i, "width": w, "height": h,
            "ground_truth": "dense, exact (left view, pixels, d = x_left - x_right)",
            "left": "VIS", "left_nir": "the left view in NIR (not an input)", "right": match right { Spectrum::Nir => "NIR (1 channel)", Spectrum::Vis => "VIS (same-spectrum control)" },
        });
        std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
        progress(&p.name);
    }
    Ok(())
}

/// Writes `fields` stereo pairs of `w` x `h` per pixel-aligned RGB/NIR pair under `root` into
/// `out/<prefix><key>/` (`<prefix><key>_f<j>/` where `fields` > 1), each with its own known field: left
/// VIS warped by it, the real right view in `right`, the left view's NIR under the same warp,
/// `disp.pfm`. Returns the pair count.
#[allow(clippy::too_many_arguments)]
pub fn aligned(
    root: &Path,
    w: usize,
    h: usize,
    seed: u64,
    fields: usize,
    right: Spectrum,
    out: &Path,
    mut progress: impl FnMut(&str),
) -> Result<usize> {
    let pairs = aligned::list_pairs(root)?;
    let prefix = root.file_name().map(|n| format!("{}_", n.to_string_lossy())).unwrap_or_default();
    let fields = fields.max(1);
    for (i, (key, rgb_path, nir_path)) in pairs.iter().enumerate() {
        let (rgb, nir) = aligned::read_pair(key, rgb_path, nir_path)?;
        for j in 0..fields {
            let index = i * fields + j;
            let v = aligned::aligned_views(&rgb, &nir, seed, index as u64, w, h);
            let name = if fields > 1 { format!("{prefix}{key}_f{j:03}") } else { format!("{prefix}{key}") };
            let dir = out.join(&name);
            write_png(&dir.join("left.png"), &v.left_vis)?;
            write_png(&dir.join("left_nir.png"), &v.left_nir)?;
            write_png(&dir.join("right.png"), v.right(right))?;
            write_pfm(&dir.join("disp.pfm"), &v.disp)?;
            let meta = serde_json::json!({
                "source": "xstereo simulate aligned",
                "aligned_pair": key, "aligned_root": root.display().to_string(),
                "seed": seed, "index": index, "width": w, "height": h,
                "ground_truth": "dense, exact by construction (left view, pixels, d = x_left - x_right): the left view is the RGB image warped by it",
                "left": "VIS (the real RGB image, warped)", "left_nir": "the real NIR image under the same warp (not an input)",
                "right": match right { Spectrum::Nir => "the real NIR image (1 channel)", Spectrum::Vis => "the real RGB image (same-spectrum control)" },
            });
            std::fs::write(dir.join("meta.json"), serde_json::to_string_pretty(&meta)?)?;
            progress(&name);
        }
    }
    Ok(pairs.len() * fields)
}
