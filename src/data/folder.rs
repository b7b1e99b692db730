//! Users' own rigs: the folder layout `<root>/<scene>/left.png`, `right.png`, optional `disp.pfm`
//! (a root that itself holds `left.png` is one scene), and list files of `left right [disp]` lines with
//! paths relative to the list's folder (`#` starts a comment).

use super::{check_pair, PairSource, RawPair};
use crate::io::{read_image, read_pfm};
use crate::outputs::read_kitti_png;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone)]
pub struct Entry {
    pub name: String,
    pub left: PathBuf,
    pub right: PathBuf,
    pub disp: Option<PathBuf>,
}

fn load_entry(e: &Entry) -> Result<RawPair> {
    let left = read_image(&e.left)?;
    let right = read_image(&e.right)?;
    let disp = match &e.disp {
        Some(p) if p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")) => Some(read_kitti_png(p)?),
        Some(p) => Some(read_pfm(p)?),
        None => None,
    };
    let pair = RawPair {
        name: e.name.clone(),
        left_path: e.left.clone(),
        right_path: e.right.clone(),
        left,
        right,
        disp,
        left_nir: None,
    };
    check_pair(&pair)?;
    Ok(pair)
}

/// Pairs of the folder layout or of a list file.
pub struct FolderSource {
    pub entries: Vec<Entry>,
}

impl FolderSource {
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            bail!("data folder {} does not exist", root.display());
        }
        // Ground truth: disp.pfm (Middlebury, ETH3D: +inf = none) or disp.png (KITTI: d * 256, 0 = none).
        let scene = |dir: &Path, name: String| {
            let disp = [dir.join("disp.pfm"), dir.join("disp.png")].into_iter().find(|p| p.exists());
            Entry { name, left: dir.join("left.png"), right: dir.join("right.png"), disp }
        };
        if root.join("left.png").exists() {
            let name = root.file_name().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "scene".into());
            return Ok(FolderSource { entries: vec![scene(root, name)] });
        }
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(root)
            .with_context(|| format!("cannot list {}", root.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_dir() && p.join("left.png").exists())
            .collect();
        dirs.sort();
        let entries: Vec<Entry> =
            dirs.iter().map(|d| scene(d, d.file_name().unwrap().to_string_lossy().to_string())).collect();
        if entries.is_empty() {
            bail!("{}: no scene folders with left.png and right.png", root.display());
        }
        for e in &entries {
            if !e.right.exists() {
                bail!("{}: has left.png but no right.png", e.left.parent().unwrap().display());
            }
        }
        Ok(FolderSource { entries })
    }

    /// A list file: lines `left right [disp]`, paths relative to the list's folder, `#` comments.
    pub fn open_list(list: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(list).with_context(|| format!("cannot read list file {}", list.display()))?;
        let base = list.parent().unwrap_or(Path::new("."));
        let mut entries = Vec::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.split('#').next().unwrap_or("").trim();
            if line.is_empty() {
                continue;
            }
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() < 2 || f.len() > 3 {
                bail!("{}:{}: expected `left right [disp]`, found {} fields", list.display(), n + 1, f.len());
            }
            let p = |s: &str| base.join(s);
            let e = Entry { name: format!("{}", n + 1), left: p(f[0]), right: p(f[1]), disp: f.get(2).map(|s| p(s)) };
            for path in [Some(&e.left), Some(&e.right), e.disp.as_ref()].into_iter().flatten() {
                if !path.exists() {
                    bail!("{}:{}: file {} does not exist", list.display(), n + 1, path.display());
                }
            }
            // Named by the left path without its extension, so that outputs of many pairs do not collide.
            let stem = Path::new(f[0]).with_extension("");
            entries.push(Entry { name: stem.to_string_lossy().replace(['/', '\\'], "_"), ..e });
        }
        if entries.is_empty() {
            bail!("{}: the list is empty", list.display());
        }
        Ok(FolderSource { entries })
    }
}

impl PairSource for FolderSource {
    fn len(&self) -> usize {
        self.entries.len()
    }
    fn name(&self, i: usize) -> String {
        self.entries[i].name.clone()
    }
    fn load(&self, i: usize) -> Result<RawPair> {
        load_entry(&self.entries[i])
    }
}
