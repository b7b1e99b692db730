//! File formats: PFM disparity maps (the standard format: `Pf`/`PF` header, negative scale =
//! little-endian, rows stored bottom to top), images to and from planar f32 buffers in [0, 1]
//! (8- and 16-bit PNG and JPEG, grey or colour), and tensors to PNG. Every error names the file.
//!
//! The resampler is ours on purpose: shrinking is the exact area average of each output pixel's
//! footprint (PIL's BOX), the one filter under which a disparity of d input pixels becomes exactly
//! d * W_out / W_in output pixels everywhere, tested against a brute-force area integral. `image`'s
//! filters and libtorch's antialiased bilinear are wider kernels that blur across depth edges;
//! `fast_image_resize`'s Box follows Pillow and should give the same weights, but works on interleaved
//! 8/16-bit or f32 pixel buffers, so it would cost a conversion of our planar f32 images both ways and a
//! dependency for about 40 tested lines.

use anyhow::{bail, Context, Result};
use std::io::Write;
use std::path::Path;
use tch::{Kind, Tensor};

/// A planar image: `c` channels of `h` x `w` f32 values (row-major per channel), in [0, 1] for pictures.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl Image {
    pub fn new(c: usize, h: usize, w: usize) -> Self {
        Image { c, h, w, data: vec![0.0; c * h * w] }
    }

    pub fn at(&self, ch: usize, y: usize, x: usize) -> f32 {
        self.data[(ch * self.h + y) * self.w + x]
    }

    pub fn set(&mut self, ch: usize, y: usize, x: usize, v: f32) {
        self.data[(ch * self.h + y) * self.w + x] = v;
    }

    /// Grey replicated to 3 channels (the networks see NIR as 3 channels, as the paper).
    pub fn to_rgb(&self) -> Image {
        match self.c {
            3 => self.clone(),
            1 => Image { c: 3, h: self.h, w: self.w, data: self.data.repeat(3) },
            c => panic!("to_rgb on a {c}-channel image"),
        }
    }

    /// Mean over channels.
    pub fn to_grey(&self) -> Image {
        if self.c == 1 {
            return self.clone();
        }
        let n = self.h * self.w;
        let mut out = Image::new(1, self.h, self.w);
        for i in 0..n {
            out.data[i] = (0..self.c).map(|k| self.data[k * n + i]).sum::<f32>() / self.c as f32;
        }
        out
    }

    /// Resize, each channel alike and each axis on its own: where an axis shrinks, every output pixel
    /// is the exact area average of its footprint in the source (fractional edge pixels weighted by their
    /// overlap, as PIL's BOX filter and OpenCV's INTER_AREA), so no texture aliases and no source column
    /// is dropped; where an axis grows, bilinear (half-pixel centres, as image libraries do). Pixel
    /// centres map as x_src = (x + 0.5) * src_w / w - 0.5 in both cases, so the geometry (and thus a
    /// disparity in pixels times the width ratio) is preserved to the right edge.
    pub fn resize(&self, w: usize, h: usize) -> Image {
        if w == self.w && h == self.h {
            return self.clone();
        }
        let wx = resample_weights(self.w, w);
        let wy = resample_weights(self.h, h);
        // Rows first (along x), then columns (along y).
        let mut tmp = Image::new(self.c, self.h, w);
        for c in 0..self.c {
            for y in 0..self.h {
                let row = &self.data[(c * self.h + y) * self.w..(c * self.h + y + 1) * self.w];
                for (x, taps) in wx.iter().enumerate() {
                    let v: f32 = taps.iter().map(|&(j, k)| row[j] * k).sum();
                    tmp.set(c, y, x, v);
                }
            }
        }
        let mut out = Image::new(self.c, h, w);
        for c in 0..self.c {
            for (y, taps) in wy.iter().enumerate() {
                for x in 0..w {
                    let v: f32 = taps.iter().map(|&(j, k)| tmp.at(c, j, x) * k).sum();
                    out.set(c, y, x, v);
                }
            }
        }
        out
    }

    /// The window [x0, x0 + w) x [y0, y0 + h).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Image {
        let mut out = Image::new(self.c, h, w);
        for c in 0..self.c {
            for y in 0..h {
                let src = (c * self.h + y0 + y) * self.w + x0;
                let dst = (c * h + y) * w;
                out.data[dst..dst + w].copy_from_slice(&self.data[src..src + w]);
            }
        }
        out
    }

    /// [1, C, H, W] float tensor.
    pub fn to_tensor(&self) -> Tensor {
        Tensor::from_slice(&self.data).view([1, self.c as i64, self.h as i64, self.w as i64])
    }

    /// From a [C, H, W] or [1, C, H, W] tensor.
    pub fn from_tensor(t: &Tensor) -> Result<Image> {
        let t = if t.dim() == 4 { t.squeeze_dim(0) } else { t.shallow_clone() };
        let s = t.size();
        if s.len() != 3 {
            bail!("expected a [C,H,W] tensor, got {s:?}");
        }
        let t = t.to_kind(Kind::Float).to_device(tch::Device::Cpu).contiguous();
        let data = Vec::<f32>::try_from(t.view([-1]))?;
        Ok(Image { c: s[0] as usize, h: s[1] as usize, w: s[2] as usize, data })
    }
}

/// The taps (source index, weight) of each of `n_out` output samples resampled from `n_in`: the area
/// footprint [i s, (i + 1) s) with s = n_in / n_out when shrinking, bilinear when growing. Weights sum to 1.
pub fn resample_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    let s = n_in as f64 / n_out as f64;
    (0..n_out)
        .map(|i| {
            if s > 1.0 {
                let (lo, hi) = (i as f64 * s, ((i + 1) as f64 * s).min(n_in as f64));
                let mut taps = vec![];
                let mut j = lo.floor() as usize;
                while (j as f64) < hi && j < n_in {
                    let overlap = (hi.min(j as f64 + 1.0) - lo.max(j as f64)).max(0.0);
                    if overlap > 0.0 {
                        taps.push((j, (overlap / (hi - lo)) as f32));
                    }
                    j += 1;
                }
                taps
            } else {
                let f = ((i as f64 + 0.5) * s - 0.5).clamp(0.0, (n_in - 1) as f64);
                let j0 = f.floor() as usize;
                let j1 = (j0 + 1).min(n_in - 1);
                let t = (f - j0 as f64) as f32;
                if j1 == j0 || t == 0.0 {
                    vec![(j0, 1.0)]
                } else {
                    vec![(j0, 1.0 - t), (j1, t)]
                }
            }
        })
        .collect()
}

/// Reads an image as planar f32 in [0, 1]: 1 channel for grey sources, 3 for colour (alpha dropped).
pub fn read_image(path: &Path) -> Result<Image> {
    if !path.exists() {
        bail!("image file {} does not exist", path.display());
    }
    let img = image::ImageReader::open(path)
        .with_context(|| format!("cannot open image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read image {}", path.display()))?
        .decode()
        .map_err(|e| anyhow::anyhow!("cannot decode image {}: {e}", path.display()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    if w == 0 || h == 0 {
        bail!("image {} is empty", path.display());
    }
    let grey = matches!(img.color().channel_count(), 1 | 2);
    if grey {
        let buf = img.to_luma32f();
        Ok(Image { c: 1, h, w, data: buf.into_raw() })
    } else {
        let buf = img.to_rgb32f();
        let raw = buf.into_raw();
        let n = w * h;
        let mut data = vec![0.0; 3 * n];
        for i in 0..n {
            for c in 0..3 {
                data[c * n + i] = raw[i * 3 + c];
            }
        }
        Ok(Image { c: 3, h, w, data })
    }
}

/// Writes a 1- or 3-channel image in [0, 1] as an 8-bit grey or colour PNG (atomically).
pub fn write_png(path: &Path, img: &Image) -> Result<()> {
    let n = img.w * img.h;
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    if img.c == 1 {
        let grey: Vec<u8> = img.data[..n].iter().map(|v| q(*v)).collect();
        return write_8bit(path, img.w, img.h, &grey, image::ExtendedColorType::L8);
    }
    let mut rgb = vec![0u8; n * 3];
    for i in 0..n {
        for c in 0..3 {
            rgb[i * 3 + c] = q(img.data[c * n + i]);
        }
    }
    write_rgb8(path, img.w, img.h, &rgb)
}

/// Writes interleaved 8-bit RGB as PNG, atomically.
pub fn write_rgb8(path: &Path, w: usize, h: usize, rgb: &[u8]) -> Result<()> {
    write_8bit(path, w, h, rgb, image::ExtendedColorType::Rgb8)
}

fn write_8bit(path: &Path, w: usize, h: usize, data: &[u8], color: image::ExtendedColorType) -> Result<()> {
    ensure_parent(path)?;
    let tmp = tmp_name(path);
    image::save_buffer_with_format(&tmp, data, w as u32, h as u32, color, image::ImageFormat::Png)
        .with_context(|| format!("cannot write PNG {}", path.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write PNG {}", path.display()))?;
    Ok(())
}

/// Writes a 16-bit grey PNG (for NIR renderings that keep precision).
pub fn write_png16_grey(path: &Path, img: &Image) -> Result<()> {
    let data: Vec<u16> = img.data[..img.w * img.h].iter().map(|v| (v.clamp(0.0, 1.0) * 65535.0 + 0.5) as u16).collect();
    write_png16(path, img.w, img.h, data)
}

/// Writes raw 16-bit grey values as a PNG, under a temporary name renamed into place.
pub fn write_png16(path: &Path, w: usize, h: usize, data: Vec<u16>) -> Result<()> {
    ensure_parent(path)?;
    let buf: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_raw(w as u32, h as u32, data).context("image buffer")?;
    let tmp = tmp_name(path);
    buf.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("cannot write PNG {}", path.display()))?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Creates the folder a file is about to be written into.
pub fn ensure_parent(path: &Path) -> Result<()> {
    if let Some(p) = path.parent() {
        if !p.as_os_str().is_empty() {
            std::fs::create_dir_all(p).with_context(|| format!("cannot create folder {}", p.display()))?;
        }
    }
    Ok(())
}

fn tmp_name(path: &Path) -> std::path::PathBuf {
    let mut name = path.file_name().map(|s| s.to_os_string()).unwrap_or_default();
    name.push(".tmp");
    let mut tmp = path.with_file_name(name);
    // Keep the real extension last so that format guessing by extension still works.
    if let Some(ext) = path.extension() {
        tmp.set_extension(format!("tmp.{}", ext.to_string_lossy()));
    }
    tmp
}

/// A single-channel float map (disparity), `w` x `h`, row-major from the top row.
#[derive(Debug, Clone, PartialEq)]
pub struct Pfm {
    pub w: usize,
    pub h: usize,
    /// 1 or 3 channels, interleaved per pixel as the format stores them.
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Pfm {
    pub fn grey(w: usize, h: usize, data: Vec<f32>) -> Self {
        Pfm { w, h, channels: 1, data }
    }
}

/// Reads a PFM file (`Pf` grey or `PF` colour; either endianness; rows bottom to top in the file).
pub fn read_pfm(path: &Path) -> Result<Pfm> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read PFM {}", path.display()))?;
    parse_pfm(&bytes).with_context(|| format!("malformed PFM {}", path.display()))
}

pub fn parse_pfm(bytes: &[u8]) -> Result<Pfm> {
    // Three whitespace-separated header tokens, then exactly one whitespace byte before the data.
    let mut pos = 0;
    let mut tokens = Vec::new();
    while tokens.len() < 4 {
        while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        let start = pos;
        while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
            pos += 1;
        }
        if start == pos {
            bail!("truncated header");
        }
        tokens.push(std::str::from_utf8(&bytes[start..pos])?.to_string());
    }
    pos += 1; // the single whitespace after the scale
    let channels = match tokens[0].as_str() {
        "Pf" => 1,
        "PF" => 3,
        t => bail!("bad magic {t:?} (expected Pf or PF)"),
    };
    let w: usize = tokens[1].parse().context("bad width")?;
    let h: usize = tokens[2].parse().context("bad height")?;
    let scale: f64 = tokens[3].parse().context("bad scale")?;
    if scale == 0.0 {
        bail!("scale 0");
    }
    let little = scale < 0.0;
    let n = w * h * channels;
    if bytes.len() < pos + 4 * n {
        bail!("expected {} bytes of data, found {}", 4 * n, bytes.len().saturating_sub(pos));
    }
    let mut data = vec![0f32; n];
    let row = w * channels;
    for fy in 0..h {
        let y = h - 1 - fy; // file rows run bottom to top
        for i in 0..row {
            let off = pos + 4 * (fy * row + i);
            let b = [bytes[off], bytes[off + 1], bytes[off + 2], bytes[off + 3]];
            data[y * row + i] = if little { f32::from_le_bytes(b) } else { f32::from_be_bytes(b) };
        }
    }
    Ok(Pfm { w, h, channels, data })
}

/// Encodes a PFM, little-endian (scale -1) unless `big_endian`.
pub fn encode_pfm(p: &Pfm, big_endian: bool) -> Vec<u8> {
    let magic = if p.channels == 3 { "PF" } else { "Pf" };
    let scale = if big_endian { "1.0" } else { "-1.0" };
    let mut out = format!("{magic}\n{} {}\n{scale}\n", p.w, p.h).into_bytes();
    let row = p.w * p.channels;
    for y in (0..p.h).rev() {
        for v in &p.data[y * row..(y + 1) * row] {
            out.extend_from_slice(&if big_endian { v.to_be_bytes() } else { v.to_le_bytes() });
        }
    }
    out
}

/// Writes a little-endian PFM atomically.
pub fn write_pfm(path: &Path, p: &Pfm) -> Result<()> {
    ensure_parent(path)?;
    let tmp = tmp_name(path);
    let mut f = std::fs::File::create(&tmp).with_context(|| format!("cannot write PFM {}", path.display()))?;
    f.write_all(&encode_pfm(p, false))?;
    f.sync_all().ok();
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write PFM {}", path.display()))?;
    Ok(())
}
