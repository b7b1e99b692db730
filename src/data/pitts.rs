//! PittsStereo-RGBNIR (Zhi et al., CVPR 2018), the paper's data, in the layout of the DMC authors'
//! evaluation code (METHOD.md): `lists/<collection>.txt` lines `collection key rgb_exp nir_exp red_gain
//! blue_gain`; `data/<collection>/RGBResize/<key>_RGBResize.png` (VIS left, 582x429),
//! `NIRResize/<key>_NIRResize.png` (NIR right) and, for test collections, `Keypoint/<key>_Keypoint.txt`
//! with lines `x y d c`: x, y normalised by width and height, d disparity as a fraction of the width,
//! c the material class 0..7.

use super::{check_pair, PairSource, RawPair};
use crate::io::read_image;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

pub const TEST_COLLECTIONS: [&str; 4] = ["20170222_0951", "20170222_1423", "20170223_1639", "20170224_0742"];
pub const CLASSES: [&str; 8] = ["Common", "Light", "Glass", "Glossy", "Vegetation", "Skin", "Clothing", "Bag"];

#[derive(Debug, Clone, PartialEq)]
pub struct Keypoint {
    /// Normalised coordinates as stored.
    pub x: f64,
    pub y: f64,
    /// Disparity as a fraction of the width.
    pub d: f64,
    pub class: usize,
}

impl Keypoint {
    /// Pixel index in an image of `w` x `h`: round(x * w) - 1, clamped (as the DMC evaluation code).
    pub fn pixel(&self, w: usize, h: usize) -> (usize, usize) {
        let px = ((self.x * w as f64).round() as i64 - 1).clamp(0, w as i64 - 1) as usize;
        let py = ((self.y * h as f64).round() as i64 - 1).clamp(0, h as i64 - 1) as usize;
        (px, py)
    }
}

pub fn read_keypoints(path: &Path) -> Result<Vec<Keypoint>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read keypoint file {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let bad = || anyhow::anyhow!("{}:{}: expected `x y d c`, found {line:?}", path.display(), n + 1);
        if f.len() != 4 {
            return Err(bad());
        }
        let x: f64 = f[0].parse().map_err(|_| bad())?;
        let y: f64 = f[1].parse().map_err(|_| bad())?;
        let d: f64 = f[2].parse().map_err(|_| bad())?;
        let c: f64 = f[3].parse().map_err(|_| bad())?;
        if c.fract() != 0.0 || !(0.0..8.0).contains(&c) {
            bail!("{}:{}: class {c} is not one of 0..7", path.display(), n + 1);
        }
        out.push(Keypoint { x, y, d, class: c as usize });
    }
    Ok(out)
}

#[derive(Debug, Clone)]
pub struct PittsEntry {
    pub collection: String,
    pub key: String,
    pub rgb: PathBuf,
    pub nir: PathBuf,
    pub keypoints: PathBuf,
}

pub struct PittsSource {
    pub entries: Vec<PittsEntry>,
}

impl PittsSource {
    /// Opens the given collections, or by default the training collections (all listed ones but the
    /// four test collections), or with `test` the test collections.
    pub fn open(root: &Path, collections: Option<&[String]>, test: bool) -> Result<Self> {
        let lists = root.join("lists");
        if !lists.is_dir() {
            bail!("{}: not a PittsStereo-RGBNIR root (no lists/ folder)", root.display());
        }
        let chosen: Vec<String> = match collections {
            Some(c) => c.to_vec(),
            None => {
                let mut all: Vec<String> = std::fs::read_dir(&lists)
                    .with_context(|| format!("cannot list {}", lists.display()))?
                    .filter_map(|e| e.ok())
                    .filter_map(|e| e.file_name().to_str().and_then(|n| n.strip_suffix(".txt")).map(String::from))
                    .collect();
                all.sort();
                all.into_iter().filter(|c| TEST_COLLECTIONS.contains(&c.as_str()) == test).collect()
            }
        };
        let mut entries = Vec::new();
        for col in &chosen {
            let list = lists.join(format!("{col}.txt"));
            let text =
                std::fs::read_to_string(&list).with_context(|| format!("cannot read list file {}", list.display()))?;
            for (n, line) in text.lines().enumerate() {
                let line = line.trim();
                if line.is_empty() {
                    continue;
                }
                let f: Vec<&str> = line.split_whitespace().collect();
                if f.len() < 2 {
                    bail!(
                        "{}:{}: expected `collection key rgb_exposure nir_exposure red_gain blue_gain`",
                        list.display(),
                        n + 1
                    );
                }
                let (c, key) = (f[0], f[1]);
                let dir = root.join("data").join(c);
                entries.push(PittsEntry {
                    collection: c.to_string(),
                    key: key.to_string(),
                    rgb: dir.join("RGBResize").join(format!("{key}_RGBResize.png")),
                    nir: dir.join("NIRResize").join(format!("{key}_NIRResize.png")),
                    keypoints: dir.join("Keypoint").join(format!("{key}_Keypoint.txt")),
                });
            }
        }
        if entries.is_empty() {
            bail!("{}: no samples in collections {:?}", root.display(), chosen);
        }
        Ok(PittsSource { entries })
    }
}

impl PairSource for PittsSource {
    fn len(&self) -> usize {
        self.entries.len()
    }
    fn name(&self, i: usize) -> String {
        format!("{}/{}", self.entries[i].collection, self.entries[i].key)
    }
    fn load(&self, i: usize) -> Result<RawPair> {
        let e = &self.entries[i];
        let pair = RawPair {
            name: self.name(i),
            left_path: e.rgb.clone(),
            right_path: e.nir.clone(),
            left: read_image(&e.rgb)?,
            right: read_image(&e.nir)?,
            disp: None,
            left_nir: None,
        };
        check_pair(&pair)?;
        Ok(pair)
    }
}
