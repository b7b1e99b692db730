//! The `xstereo` command line: parses arguments and dispatches to the library.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use xstereo::config::{Config, DataFormat, Spectrum};
use xstereo::{ablate, bench, data, device, draw, eval, infer, io, outputs, run, simulate, summary};

#[derive(Parser)]
#[command(
    name = "xstereo",
    version,
    about = "Unsupervised cross-spectral (VIS/NIR) stereo matching by learning to synthesize (AAAI 2019)"
)]
struct Cli {
    #[command(flatten)]
    global: Global,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct Global {
    /// Device: auto (CUDA where available), cpu, cuda or cuda:N.
    #[arg(long, global = true, default_value = "auto")]
    device: String,
    /// libtorch intra-op threads (0: libtorch's default).
    #[arg(long, global = true, default_value_t = 0)]
    threads: usize,
    /// Seed for initialisation, data order and augmentation.
    #[arg(long, global = true, default_value_t = 0)]
    seed: u64,
    /// More log output (-v debug, -vv trace).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
}

#[derive(Args, Clone, Default)]
struct ConfigArgs {
    /// Preset TOML file (default: the paper's values built in).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Overlay TOML files merged over the preset, in order.
    #[arg(long)]
    overlay: Vec<PathBuf>,
    /// Single settings merged last, e.g. --set train.lr=1e-4.
    #[arg(long)]
    set: Vec<String>,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train the STN and SMN with the paper's four-step iterative optimisation.
    Train {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Training data root (sets data.root; a procedural config switches to the folder layout).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Layout of --data: folder, list, pittsstereo or procedural.
        #[arg(long)]
        format: Option<String>,
        /// Run folder (default checkpoints/<config name>).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Continue the run in this folder from its newest checkpoint (optimisers and data order included).
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Start again in a run folder that already holds checkpoints.
        #[arg(long)]
        overwrite: bool,
        /// Skip unreadable samples instead of stopping (their count is reported).
        #[arg(long)]
        skip_bad: bool,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Stop after this many iterations in this process (resume later).
        #[arg(long)]
        max_steps: Option<u64>,
        /// Start from the weights of this checkpoint (or run folder), with fresh optimisers and schedule:
        /// fine-tune a trained model on a new rig's unlabeled pairs.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Disparity of VIS/NIR pairs from a trained checkpoint, written as PFM (and PNG).
    Infer {
        /// Left (VIS) image.
        left: Option<PathBuf>,
        /// Right (NIR) image.
        right: Option<PathBuf>,
        /// Output PFM for a single pair.
        #[arg(short, long)]
        output: Option<PathBuf>,
        /// Also write a colour-mapped PNG with its range.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Checkpoint folder, or run folder (its newest checkpoint).
        #[arg(long, default_value = "checkpoints/default")]
        checkpoint: PathBuf,
        /// Folder layout (<root>/<scene>/left.png, right.png): infer every scene.
        #[arg(long)]
        folder: Option<PathBuf>,
        /// List file of `left right` lines: infer every pair.
        #[arg(long)]
        list: Option<PathBuf>,
        /// Output folder for --folder / --list (one <name>.pfm and <name>.png each; every output option
        /// below then names a suffix: `--depth depth.pfm` writes <name>.depth.pfm).
        #[arg(long)]
        out_dir: Option<PathBuf>,
        #[command(flatten)]
        extra: Box<OutputArgs>,
    },
    /// Evaluate a checkpoint: per-material RMSE (PittsStereo) or dense RMSE, EPE, bad-1/2/3.
    Eval {
        #[arg(long, default_value = "checkpoints/default")]
        checkpoint: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// pittsstereo, folder, or aligned (the translator's fake NIR on pixel-aligned RGB/NIR pairs).
        #[arg(long, default_value = "folder")]
        format: String,
        /// PittsStereo collections to evaluate (default: the four test collections).
        #[arg(long)]
        collections: Vec<String>,
        /// Write the results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Train and evaluate every row of the paper's ablation table; write one table (Markdown and CSV).
    Ablate {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Folder of the row overlays.
        #[arg(long, default_value = "configs/ablations")]
        overlays: PathBuf,
        /// Rows to run (default: all five).
        #[arg(long)]
        rows: Vec<String>,
        /// Evaluation data (held out).
        #[arg(long)]
        eval_data: PathBuf,
        #[arg(long, default_value = "folder")]
        eval_format: String,
        #[arg(long, default_value = "checkpoints/ablate")]
        out: PathBuf,
        #[arg(long)]
        quiet: bool,
    },
    /// Make cross-spectral data with exact ground truth.
    Simulate {
        #[command(subcommand)]
        what: SimCmd,
    },
    /// Parameter counts of every network and output shapes at the configured input size.
    Summary {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Counts only.
        #[arg(long)]
        no_shapes: bool,
    },
    /// Time training steps, inference, data waiting and peak memory (one JSON line).
    Bench {
        #[command(flatten)]
        cfg: ConfigArgs,
        /// Input size WxH (sets data.width/height, no crop).
        #[arg(long)]
        size: Option<String>,
        /// train (the four steps and inference), losses (warper and SMN loss) or convs (the residual
        /// blocks' convolution and the image head in each of their forms).
        #[arg(long, default_value = "train")]
        what: String,
        /// Timed iterations.
        #[arg(long, default_value_t = 5)]
        iters: usize,
        /// Untimed iterations first.
        #[arg(long, default_value_t = 2)]
        warmup: usize,
    },
}

#[derive(Subcommand)]
enum SimCmd {
    /// Replace the right view of an RGB stereo set (folder layout) with its NIR rendering.
    Render {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// RGB->NIR model JSON (default: the built-in EPFL 'country' fit).
        #[arg(long)]
        model: Option<PathBuf>,
    },
    /// Procedural cross-spectral scenes with exact dense ground truth.
    Procedural {
        #[arg(long, default_value_t = 16)]
        count: usize,
        #[arg(long, default_value = "512x384")]
        size: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The right view's spectrum: nir (cross-spectral) or vis (the same-spectrum control).
        #[arg(long, default_value = "nir", value_parser = parse_spectrum)]
        right: Spectrum,
        #[arg(long)]
        out: PathBuf,
    },
}

/// The outputs stereo users feed disparity into (README "Using the output").
#[derive(Args, Debug, Clone, Default)]
struct OutputArgs {
    /// Depth f * B / (d + doffs) in the baseline's units as PFM (+inf where invalid).
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Depth as a 16-bit PNG in millimetres (the baseline in metres; 0 = invalid).
    #[arg(long)]
    depth_png: Option<PathBuf>,
    /// Focal length in pixels of the input images (for depth and point clouds).
    #[arg(long)]
    focal: Option<f64>,
    /// Baseline (its unit is the depth's).
    #[arg(long)]
    baseline: Option<f64>,
    /// Difference of the principal points' x (Middlebury's doffs).
    #[arg(long, default_value_t = 0.0)]
    doffs: f64,
    /// Middlebury calib.txt in place of --focal, --baseline, --doffs (baseline in mm, so depth in mm).
    #[arg(long)]
    calib: Option<PathBuf>,
    /// Principal point (default: the image centre) for --ply.
    #[arg(long)]
    cx: Option<f64>,
    #[arg(long)]
    cy: Option<f64>,
    /// Per-pixel confidence in [0, 1] from the left-right consistency of the SMN's two disparities, as
    /// PFM (and a picture beside it, .png).
    #[arg(long)]
    confidence: Option<PathBuf>,
    /// Write NaN into the disparity (and +inf into the depth) where the confidence is below this.
    #[arg(long)]
    mask_below: Option<f32>,
    /// KITTI's 16-bit PNG disparity (value = d * 256, 0 = invalid).
    #[arg(long)]
    kitti: Option<PathBuf>,
    /// A coloured binary PLY point cloud (needs the focal length and baseline).
    #[arg(long)]
    ply: Option<PathBuf>,
    /// The translator's fake NIR of the left view, G_B(F(left)), as a PNG at the input's size (to match
    /// it against the real NIR with a same-spectrum matcher).
    #[arg(long)]
    fake_nir: Option<PathBuf>,
}

impl OutputArgs {
    fn calib(&self) -> Result<Option<outputs::Calib>> {
        let mut c = match (&self.calib, self.focal, self.baseline) {
            (Some(p), _, _) => outputs::Calib::read_middlebury(p)?,
            (None, Some(focal), Some(baseline)) => {
                outputs::Calib { focal, baseline, doffs: self.doffs, cx: None, cy: None }
            }
            (None, None, None) => return Ok(None),
            _ => bail!("depth needs --focal and --baseline together (or --calib FILE)"),
        };
        c.cx = self.cx.or(c.cx);
        c.cy = self.cy.or(c.cy);
        Ok(Some(c))
    }

    fn needs_depth(&self) -> bool {
        self.depth.is_some() || self.depth_png.is_some() || self.ply.is_some()
    }

    /// In folder mode each option names a suffix: `<dir>/<name>.<suffix>`.
    fn in_folder(&self, dir: &Path, name: &str) -> OutputArgs {
        let at = |p: &Option<PathBuf>| {
            p.as_ref().map(|s| dir.join(format!("{name}.{}", s.file_name().unwrap_or_default().to_string_lossy())))
        };
        OutputArgs {
            depth: at(&self.depth),
            depth_png: at(&self.depth_png),
            confidence: at(&self.confidence),
            kitti: at(&self.kitti),
            ply: at(&self.ply),
            fake_nir: at(&self.fake_nir),
            ..self.clone()
        }
    }
}

fn parse_spectrum(s: &str) -> Result<Spectrum> {
    Ok(match s {
        "nir" => Spectrum::Nir,
        "vis" => Spectrum::Vis,
        _ => bail!("spectrum {s:?}: expected nir or vis"),
    })
}

fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s.split_once(['x', 'X']).with_context(|| format!("size {s:?}: expected WxH"))?;
    Ok((
        w.trim().parse().with_context(|| format!("size {s:?}: bad width"))?,
        h.trim().parse().with_context(|| format!("size {s:?}: bad height"))?,
    ))
}

fn parse_format(s: &str) -> Result<DataFormat> {
    Ok(match s.to_ascii_lowercase().as_str() {
        "folder" => DataFormat::Folder,
        "list" => DataFormat::List,
        "pittsstereo" | "pitts" => DataFormat::Pittsstereo,
        "procedural" => DataFormat::Procedural,
        _ => bail!("format {s:?}: expected folder, list, pittsstereo or procedural"),
    })
}

fn load_config(a: &ConfigArgs, extra: &[String]) -> Result<Config> {
    let mut sets = a.set.clone();
    sets.extend_from_slice(extra);
    Config::load(a.config.as_deref(), &a.overlay, &sets)
}

fn bar(n: u64) -> ProgressBar {
    let b = ProgressBar::new(n);
    b.set_style(
        ProgressStyle::with_template("[{elapsed_precise}] {bar:30} {pos}/{len} {per_sec} ETA {eta} {msg}").unwrap(),
    );
    b
}

fn write_outputs(
    model: &infer::Model,
    left: &Path,
    right: &Path,
    out: &Path,
    png: Option<&Path>,
    extra: &OutputArgs,
) -> Result<(f32, f32)> {
    let l = io::read_image(left)?;
    let r = io::read_image(right)?;
    if (l.w, l.h) != (r.w, r.h) {
        bail!(
            "left/right size mismatch: {} is {}x{} but {} is {}x{}",
            left.display(),
            l.w,
            l.h,
            right.display(),
            r.w,
            r.h
        );
    }
    let calib = extra.calib()?;
    if extra.needs_depth() && calib.is_none() {
        bail!("--depth, --depth-png and --ply need --focal F --baseline B (or --calib calib.txt)");
    }
    let pair = || format!("pair {} / {}", left.display(), right.display());
    let (mut d, d_r) = model.disparity_lr(&l, &r).with_context(pair)?;
    if extra.confidence.is_some() || extra.mask_below.is_some() {
        let conf = outputs::lr_confidence(&d, &d_r, 1.0);
        if let Some(p) = &extra.confidence {
            io::write_pfm(p, &conf)?;
            draw::disparity_picture(&conf.data, conf.w, conf.h, (0.0, 1.0)).save(&p.with_extension("png"))?;
        }
        if let Some(t) = extra.mask_below {
            d = outputs::mask_below(&d, &conf, t);
        }
    }
    io::write_pfm(out, &d)?;
    let range = draw::finite_range(&d.data);
    if let Some(p) = png {
        draw::disparity_picture(&d.data, d.w, d.h, range).save(p)?;
    }
    if let Some(p) = &extra.kitti {
        outputs::write_kitti_png(p, &d)?;
    }
    if let Some(p) = &extra.fake_nir {
        let f = infer::fake_nir(&model.nets, &model.cfg, model.device, &l.to_rgb())?
            .with_context(|| format!("--fake-nir: checkpoint {} has no translator", model.checkpoint.display()))?;
        io::write_png(p, &f)?;
    }
    if let Some(c) = &calib {
        let z = outputs::depth(&d, c);
        if let Some(p) = &extra.depth {
            io::write_pfm(p, &z)?;
        }
        if let Some(p) = &extra.depth_png {
            io::write_png16(p, z.w, z.h, outputs::depth_png_values(&z))?;
        }
        if let Some(p) = &extra.ply {
            outputs::write_ply(p, &z, &l, c)?;
        }
    }
    Ok(range)
}

fn main() {
    device::tune_cpu_allocator();
    let cli = Cli::parse();
    // infer prints only its result unless -v (its library calls log at info for the trainer's sake).
    let quiet = matches!(cli.cmd, Cmd::Infer { .. });
    let level = match cli.global.verbose {
        0 if quiet => "warn",
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level)),
        )
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
    if let Err(e) = run_cli(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run_cli(cli: Cli) -> Result<()> {
    let g = cli.global;
    let threads = device::set_threads(g.threads);
    let dev = || device::parse_device(&g.device);
    match cli.cmd {
        Cmd::Train { cfg, data, format, out, resume, overwrite, skip_bad, quiet, max_steps, init } => {
            let mut extra = vec![];
            if let Some(d) = &data {
                extra.push(format!("data.root={:?}", d.display().to_string()));
            }
            if let Some(f) = &format {
                let f = parse_format(f)?;
                extra.push(format!("data.format={:?}", format!("{f:?}").to_lowercase()));
            }
            if skip_bad {
                extra.push("data.skip_bad=true".into());
            }
            let mut config = if let Some(r) = &resume {
                // A resumed run keeps its resolved config unless a preset is given; overlays and --set apply on top.
                let base = match &cfg.config {
                    Some(c) => c.clone(),
                    None => r.join("config.toml"),
                };
                if !base.exists() {
                    bail!("--resume {}: no config.toml in that folder (is it a run folder?)", r.display());
                }
                let mut sets = cfg.set.clone();
                sets.extend(extra.clone());
                Config::load(Some(&base), &cfg.overlay, &sets)?
            } else {
                load_config(&cfg, &extra)?
            };
            if data.is_some() && format.is_none() && config.data.format == DataFormat::Procedural {
                config.data.format = DataFormat::Folder;
                config.validate()?;
            }
            let run_dir = match (&resume, &out) {
                (Some(r), _) => r.clone(),
                (None, Some(o)) => o.clone(),
                (None, None) => {
                    let mut name = cfg
                        .config
                        .as_ref()
                        .and_then(|c| c.file_stem())
                        .map(|s| s.to_string_lossy().to_string())
                        .unwrap_or_else(|| "paper".into());
                    for o in &cfg.overlay {
                        name.push('-');
                        name.push_str(&o.file_stem().unwrap_or_default().to_string_lossy());
                    }
                    PathBuf::from("checkpoints").join(name)
                }
            };
            let ckpt = run::train(run::TrainOptions {
                cfg: config,
                run_dir,
                resume: resume.is_some(),
                overwrite,
                device: dev()?,
                seed: g.seed,
                quiet,
                max_steps,
                init,
            })?;
            println!("{}", ckpt.display());
        }
        Cmd::Infer { left, right, output, png, checkpoint, folder, list, out_dir, extra } => {
            let model = infer::Model::load(&checkpoint, dev()?)?;
            tracing::info!("checkpoint {}", model.checkpoint.display());
            if let (Some(l), Some(r)) = (&left, &right) {
                let out = output.context("infer LEFT RIGHT needs -o OUT.pfm")?;
                let range = write_outputs(&model, l, r, &out, png.as_deref(), &extra)?;
                println!(
                    "disparity written to {} (range {:.2} to {:.2} px){}",
                    out.display(),
                    range.0,
                    range.1,
                    png.map(|p| format!(", picture {}", p.display())).unwrap_or_default()
                );
            } else if folder.is_some() || list.is_some() {
                let out_dir = out_dir.context("--folder / --list need --out-dir")?;
                let entries = match (&folder, &list) {
                    (Some(f), _) => data::folder::FolderSource::open(f)?.entries,
                    (_, Some(l)) => data::folder::FolderSource::open_list(l)?.entries,
                    _ => unreachable!(),
                };
                let b = bar(entries.len() as u64);
                for e in &entries {
                    write_outputs(
                        &model,
                        &e.left,
                        &e.right,
                        &out_dir.join(format!("{}.pfm", e.name)),
                        Some(&out_dir.join(format!("{}.png", e.name))),
                        &extra.in_folder(&out_dir, &e.name),
                    )?;
                    b.inc(1);
                }
                b.finish();
                println!("{} disparity maps written to {}", entries.len(), out_dir.display());
            } else {
                bail!("infer needs LEFT RIGHT -o OUT.pfm, or --folder ROOT / --list FILE with --out-dir DIR");
            }
        }
        Cmd::Eval { checkpoint, data: root, format, collections, json } => {
            let model = infer::Model::load(&checkpoint, dev()?)?;
            let name = model.checkpoint.display().to_string();
            if format == "aligned" {
                // Translation quality on pixel-aligned RGB/NIR pairs (<key>_rgb.*, <key>_nir.*).
                let rows = xstereo::validate::aligned_report(&model.nets, &model.cfg, model.device, &root, usize::MAX)?;
                println!("| NIR from VIS of {} | L1 to the real NIR | SSIM |\n|---|---|---|", root.display());
                for (m, l1, ssim) in &rows {
                    println!("| {m} | {l1:.4} | {ssim:.4} |");
                }
                if let Some(j) = json {
                    let v: Vec<_> =
                        rows.iter().map(|r| serde_json::json!({"method": r.0, "l1": r.1, "ssim": r.2})).collect();
                    std::fs::write(&j, serde_json::to_string_pretty(&v)?)
                        .with_context(|| format!("cannot write {}", j.display()))?;
                }
                return Ok(());
            }
            let value = match parse_format(&format)? {
                DataFormat::Pittsstereo => {
                    let cols = (!collections.is_empty()).then_some(collections.as_slice());
                    let src = data::pitts::PittsSource::open(&root, cols, true)?;
                    let b = bar(src.entries.len() as u64);
                    let r = eval::eval_pitts(&src, |p| model.disparity_pair(p), || b.inc(1))?;
                    b.finish_and_clear();
                    println!("{}", eval::material_markdown(&name, &r));
                    serde_json::to_value(&r)?
                }
                DataFormat::Folder => {
                    let src = data::folder::FolderSource::open(&root)?;
                    let b = bar(src.entries.len() as u64);
                    let r = eval::eval_dense(&src, |p| model.disparity_pair(p), || b.inc(1))?;
                    b.finish_and_clear();
                    println!("{}", eval::dense_markdown(&r));
                    serde_json::to_value(&r)?
                }
                f => bail!("eval: format {f:?} is not supported (pittsstereo, folder or aligned)"),
            };
            if let Some(j) = json {
                std::fs::write(&j, serde_json::to_string_pretty(&value)?)
                    .with_context(|| format!("cannot write {}", j.display()))?;
            }
        }
        Cmd::Ablate { cfg, overlays, rows, eval_data, eval_format, out, quiet } => {
            ablate::ablate(&ablate::AblateOptions {
                base: cfg.config.clone(),
                overlays_dir: overlays,
                sets: cfg.set.clone(),
                rows,
                eval_data,
                eval_format: parse_format(&eval_format)?,
                out: out.clone(),
                device: dev()?,
                seed: g.seed,
                quiet,
            })?;
            println!(
                "tables written to {} and {}",
                out.join("ablation.md").display(),
                out.join("ablation.csv").display()
            );
        }
        Cmd::Simulate { what } => match what {
            SimCmd::Render { input, out, model } => {
                let m = match model {
                    Some(p) => data::nir::NirModel::from_json(&p)?,
                    None => data::nir::NirModel::default(),
                };
                let n = simulate::render(&input, &out, &m, |name| tracing::info!("rendered {name}"))?;
                println!("{n} scenes rendered into {}", out.display());
            }
            SimCmd::Procedural { count, size, seed, right, out } => {
                let (w, h) = parse_size(&size)?;
                let b = bar(count as u64);
                simulate::procedural(count, w, h, seed, right, &out, |_| b.inc(1))?;
                b.finish();
                println!("{count} procedural scenes ({w}x{h}, seed {seed}) written to {}", out.display());
            }
        },
        Cmd::Summary { cfg, no_shapes } => {
            let c = load_config(&cfg, &[])?;
            print!("{}", summary::report(&c, !no_shapes));
        }
        Cmd::Bench { cfg, size, what, iters, warmup } => {
            let mut extra = vec![];
            if let Some(s) = &size {
                let (w, h) = parse_size(s)?;
                extra.extend([
                    format!("data.width={w}"),
                    format!("data.height={h}"),
                    "data.crop_width=0".into(),
                    "data.crop_height=0".into(),
                ]);
            }
            let c = load_config(&cfg, &extra)?;
            let d = dev()?;
            // The layer benchmarks' size: --size, or the paper's 512x384.
            let (w, h) = size.as_deref().map(parse_size).transpose()?.unwrap_or((512, 384));
            let (w, h, n) = (w as i64, h as i64, c.train.batch as i64);
            let v = match what.as_str() {
                "train" => bench::bench_train(&c, d, g.seed, warmup, iters, threads)?,
                "losses" => bench::bench_losses(d, n, w, h, iters, threads),
                "convs" => bench::bench_convs(d, n, c.model.stn_width, w, h, iters, threads),
                w => bail!("bench --what {w}: expected train, losses or convs"),
            };
            println!("{v}");
        }
    }
    Ok(())
}
