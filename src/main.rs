//! The `xstereo` command line: parses arguments and dispatches to the library.

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use xstereo::config::{Config, DataFormat, Precision, Spectrum};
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
    Train(TrainArgs),
    /// Disparity of VIS/NIR pairs from a trained checkpoint, written as PFM (and PNG).
    Infer(InferArgs),
    /// Evaluate a checkpoint: per-material RMSE (PittsStereo) or dense RMSE, EPE, bad-1/2/3.
    Eval(EvalArgs),
    /// Train and evaluate every row of the paper's ablation table; write one table (Markdown and CSV).
    Ablate(AblateArgs),
    /// Make cross-spectral data with exact ground truth.
    Simulate {
        #[command(subcommand)]
        what: SimCmd,
    },
    /// Parameter counts of every network and output shapes at the configured input size.
    Summary(SummaryArgs),
    /// Time training steps, inference, data waiting and peak memory (one JSON line).
    Bench(BenchArgs),
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// Training data root (sets data.root; a procedural config switches to the folder layout).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Layout of --data.
    #[arg(long, value_enum, ignore_case = true)]
    format: Option<DataFormat>,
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
}

#[derive(Args)]
struct InferArgs {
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
    /// Compute precision (fp32 whatever the model was trained in; bf16 casts each network's input and
    /// weights, as train.precision).
    #[arg(long, value_enum, ignore_case = true, default_value = "fp32")]
    precision: Precision,
    #[command(flatten)]
    extra: Box<OutputArgs>,
}

/// What `eval` scores.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum EvalFormat {
    /// Folder layout with disp.pfm / disp.png: dense RMSE, EPE, bad-1/2/3.
    Folder,
    /// PittsStereo-RGBNIR keypoints: per-material RMSE.
    #[value(alias = "pitts")]
    Pittsstereo,
    /// The translator's fake NIR on pixel-aligned RGB/NIR pairs (<key>_rgb.*, <key>_nir.*).
    Aligned,
}

#[derive(Args)]
struct EvalArgs {
    #[arg(long, default_value = "checkpoints/default")]
    checkpoint: PathBuf,
    #[arg(long)]
    data: PathBuf,
    #[arg(long, value_enum, ignore_case = true, default_value = "folder")]
    format: EvalFormat,
    /// PittsStereo collections to evaluate (default: the four test collections).
    #[arg(long)]
    collections: Vec<String>,
    /// Write the results as JSON.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Score a constant instead of the checkpoint's networks (dense ground truth only), as `ablate`'s
    /// reference rows: `untrained` (eta of the width everywhere, eta from the checkpoint's config) or
    /// `oracle` (each pair's mean true disparity: it reads the ground truth; no checkpoint needed).
    #[arg(long, value_enum, ignore_case = true)]
    constant: Option<ConstantKind>,
    /// Score the disparities after occlusion filling at this left-right threshold in pixels (as `infer
    /// --lr-fill`).
    #[arg(long, value_name = "PX", value_parser = positive_px, allow_negative_numbers = true)]
    lr_fill: Option<f64>,
}

/// A left-right threshold in pixels: a finite number above 0.
fn positive_px(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a threshold in pixels (a number above 0)")),
    }
}

/// The constants every learned row must beat (`eval --constant`).
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum ConstantKind {
    Untrained,
    Oracle,
}

#[derive(Args)]
struct AblateArgs {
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
    #[arg(long, value_enum, ignore_case = true, default_value = "folder")]
    eval_format: DataFormat,
    #[arg(long, default_value = "checkpoints/ablate")]
    out: PathBuf,
    #[arg(long)]
    quiet: bool,
}

#[derive(Args)]
struct SummaryArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// Counts only.
    #[arg(long)]
    no_shapes: bool,
}

/// What `bench` times.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum BenchWhat {
    /// The four steps and inference.
    Train,
    /// The warper and the SMN loss.
    Losses,
    /// The residual blocks' convolution in each of its forms, the whole block as its layers and as one
    /// autograd node (with either convolution inside), the decoders' resize upsampling both ways, and
    /// the image head.
    Convs,
    /// Inference with the Winograd forms off and on, alternating pass by pass (`--iters` passes each).
    InferForms,
}

#[derive(Args)]
struct BenchArgs {
    #[command(flatten)]
    cfg: ConfigArgs,
    /// Input size WxH (sets data.width/height, no crop).
    #[arg(long, value_parser = parse_size)]
    size: Option<(usize, usize)>,
    #[arg(long, value_enum, default_value = "train")]
    what: BenchWhat,
    /// Timed iterations.
    #[arg(long, default_value_t = 5)]
    iters: usize,
    /// Untimed iterations first.
    #[arg(long, default_value_t = 2)]
    warmup: usize,
    /// Timed inference passes (0: as many as --iters, at least 3); with --iters 0 a quiet check of
    /// inference alone.
    #[arg(long, default_value_t = 0)]
    infer_passes: usize,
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
        #[arg(long, default_value = "512x384", value_parser = parse_size)]
        size: (usize, usize),
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The right view's spectrum: nir (cross-spectral) or vis (the same-spectrum control).
        #[arg(long, value_enum, default_value = "nir")]
        right: Spectrum,
        #[arg(long)]
        out: PathBuf,
    },
    /// Stereo pairs with real VIS/NIR appearance and exact ground truth from pixel-aligned RGB/NIR
    /// pairs (<key>_rgb.*, <key>_nir.*): the real NIR is the right view, the RGB warped by a known
    /// disparity field the left.
    Aligned {
        /// The folder of aligned pairs, e.g. ../shared/data/aligned_rgbnir/epfl_country.
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "128x128", value_parser = parse_size)]
        size: (usize, usize),
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Pairs per aligned pair, each with its own field (more geometry from the same images).
        #[arg(long, default_value_t = 1)]
        fields: usize,
        /// The right view's spectrum: nir (the real NIR) or vis (the real RGB: the same-spectrum control).
        #[arg(long, value_enum, default_value = "nir")]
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
    /// Write NaN into the disparity (and +inf into the depth) where the confidence is below this (the
    /// confidence of the raw disparity: with --lr-fill the filled pixels are the ones masked).
    #[arg(long)]
    mask_below: Option<f32>,
    /// Occlusion filling: where the SMN's left and right disparities disagree by more than PX pixels
    /// (occluded and out-of-view pixels, mostly), the lower of the nearest consistent disparities in the
    /// row (README, E74: 1 px chosen on the validation scenes).
    #[arg(long, value_name = "PX", value_parser = positive_px, allow_negative_numbers = true)]
    lr_fill: Option<f64>,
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

/// `WxH`, for `--size`.
fn parse_size(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s.split_once(['x', 'X']).with_context(|| format!("size {s:?}: expected WxH"))?;
    Ok((
        w.trim().parse().with_context(|| format!("size {s:?}: bad width"))?,
        h.trim().parse().with_context(|| format!("size {s:?}: bad height"))?,
    ))
}

fn load_config(a: &ConfigArgs) -> Result<Config> {
    Config::load(a.config.as_deref(), &a.overlay, &a.set)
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
    let pair = data::RawPair {
        name: left.display().to_string(),
        left_path: left.to_path_buf(),
        right_path: right.to_path_buf(),
        left: io::read_image(left)?,
        right: io::read_image(right)?,
        disp: None,
        left_nir: None,
    };
    data::check_pair(&pair)?;
    let (l, r) = (&pair.left, &pair.right);
    let calib = extra.calib()?;
    if extra.needs_depth() && calib.is_none() {
        bail!("--depth, --depth-png and --ply need --focal F --baseline B (or --calib calib.txt)");
    }
    let pair = || format!("pair {} / {}", left.display(), right.display());
    let (raw, d_r) = model.disparity_lr(l, r).with_context(pair)?;
    let mut d = match extra.lr_fill {
        Some(px) => outputs::lr_fill(&raw, &d_r, px),
        None => raw.clone(),
    };
    if extra.confidence.is_some() || extra.mask_below.is_some() {
        let conf = outputs::lr_confidence(&raw, &d_r, 1.0);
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
            outputs::write_ply(p, &z, l, c)?;
        }
    }
    Ok(range)
}

fn main() {
    device::tune_cpu_allocator();
    let cli = Cli::parse();
    // infer prints only its result unless -v (its library calls log at info for the trainer's sake).
    let quiet = matches!(cli.cmd, Cmd::Infer(_));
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
    match cli.cmd {
        Cmd::Train(a) => train(&g, a),
        Cmd::Infer(a) => infer_cmd(&g, a),
        Cmd::Eval(a) => eval_cmd(&g, a),
        Cmd::Ablate(a) => ablate_cmd(&g, a),
        Cmd::Simulate { what } => simulate_cmd(what),
        Cmd::Summary(a) => {
            print!("{}", summary::report(&load_config(&a.cfg)?, !a.no_shapes));
            Ok(())
        }
        Cmd::Bench(a) => bench_cmd(&g, a, threads),
    }
}

fn device_of(g: &Global) -> Result<tch::Device> {
    device::parse_device(&g.device)
}

/// The run's config: the preset (a resumed run's own config.toml unless a preset is given), overlays
/// and --set, then the flags, which win.
fn train_config(a: &TrainArgs) -> Result<Config> {
    let mut config = match &a.resume {
        Some(r) => {
            let base = a.cfg.config.clone().unwrap_or_else(|| xstereo::checkpoint::RunDir::new(r).config());
            if !base.exists() {
                bail!("--resume {}: no config.toml in that folder (is it a run folder?)", r.display());
            }
            Config::load(Some(&base), &a.cfg.overlay, &a.cfg.set)?
        }
        None => load_config(&a.cfg)?,
    };
    if let Some(d) = &a.data {
        config.data.root = d.display().to_string();
        if a.format.is_none() && config.data.format == DataFormat::Procedural {
            config.data.format = DataFormat::Folder;
        }
    }
    if let Some(f) = a.format {
        config.data.format = f;
    }
    if a.skip_bad {
        config.data.skip_bad = true;
    }
    config.validate()?;
    Ok(config)
}

/// checkpoints/<preset>[-<overlay>...] (the paper's values: checkpoints/paper).
fn default_run_dir(cfg: &ConfigArgs) -> PathBuf {
    let stem = |p: &Path| p.file_stem().unwrap_or_default().to_string_lossy().to_string();
    let mut name = cfg.config.as_deref().map(stem).unwrap_or_else(|| "paper".into());
    for o in &cfg.overlay {
        name.push('-');
        name.push_str(&stem(o));
    }
    PathBuf::from("checkpoints").join(name)
}

fn train(g: &Global, a: TrainArgs) -> Result<()> {
    let config = train_config(&a)?;
    let run_dir = a.resume.clone().or(a.out.clone()).unwrap_or_else(|| default_run_dir(&a.cfg));
    let ckpt = run::train(run::TrainOptions {
        cfg: config,
        run_dir,
        resume: a.resume.is_some(),
        overwrite: a.overwrite,
        device: device_of(g)?,
        seed: g.seed,
        quiet: a.quiet,
        max_steps: a.max_steps,
        init: a.init,
    })?;
    println!("{}", ckpt.display());
    Ok(())
}

fn infer_cmd(g: &Global, a: InferArgs) -> Result<()> {
    let mut model = infer::Model::load(&a.checkpoint, device_of(g)?)?;
    model.set_precision(a.precision);
    tracing::info!("checkpoint {}", model.checkpoint.display());
    if let (Some(l), Some(r)) = (&a.left, &a.right) {
        let out = a.output.context("infer LEFT RIGHT needs -o OUT.pfm")?;
        let range = write_outputs(&model, l, r, &out, a.png.as_deref(), &a.extra)?;
        println!(
            "disparity written to {} (range {:.2} to {:.2} px){}",
            out.display(),
            range.0,
            range.1,
            a.png.map(|p| format!(", picture {}", p.display())).unwrap_or_default()
        );
        return Ok(());
    }
    if a.folder.is_none() && a.list.is_none() {
        bail!("infer needs LEFT RIGHT -o OUT.pfm, or --folder ROOT / --list FILE with --out-dir DIR");
    }
    let out_dir = a.out_dir.context("--folder / --list need --out-dir")?;
    let entries = match (&a.folder, &a.list) {
        (Some(f), _) => data::folder::FolderSource::open(f)?.entries,
        (_, Some(l)) => data::folder::FolderSource::open_list(l)?.entries,
        _ => unreachable!("checked above"),
    };
    let b = bar(entries.len() as u64);
    for e in &entries {
        write_outputs(
            &model,
            &e.left,
            &e.right,
            &out_dir.join(format!("{}.pfm", e.name)),
            Some(&out_dir.join(format!("{}.png", e.name))),
            &a.extra.in_folder(&out_dir, &e.name),
        )?;
        b.inc(1);
    }
    b.finish();
    println!("{} disparity maps written to {}", entries.len(), out_dir.display());
    Ok(())
}

fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(value)?)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn eval_cmd(g: &Global, a: EvalArgs) -> Result<()> {
    if let Some(kind) = a.constant {
        return eval_constant(kind, &a);
    }
    let model = infer::Model::load(&a.checkpoint, device_of(g)?)?;
    let root = &a.data;
    let mut value = match a.format {
        EvalFormat::Aligned => {
            // Translation quality on pixel-aligned RGB/NIR pairs (<key>_rgb.*, <key>_nir.*).
            let rows = xstereo::validate::aligned_report(&model.nets, &model.cfg, model.device, root, usize::MAX)?;
            println!("| NIR from VIS of {} | L1 to the real NIR | SSIM |\n|---|---|---|", root.display());
            for (m, l1, ssim) in &rows {
                println!("| {m} | {l1:.4} | {ssim:.4} |");
            }
            serde_json::Value::Array(
                rows.iter().map(|r| serde_json::json!({"method": r.0, "l1": r.1, "ssim": r.2})).collect(),
            )
        }
        EvalFormat::Pittsstereo | EvalFormat::Folder => {
            let format = if a.format == EvalFormat::Folder { DataFormat::Folder } else { DataFormat::Pittsstereo };
            let cols = (!a.collections.is_empty()).then_some(a.collections.as_slice());
            let src = eval::EvalSource::open(root, format, cols)?;
            let b = bar(src.len() as u64);
            let r = src.run(|p| model.disparity_pair_filled(p, a.lr_fill), || b.inc(1))?;
            b.finish_and_clear();
            match &r {
                eval::Report::Materials(m) => {
                    println!("{}", eval::material_markdown(&model.checkpoint.display().to_string(), m))
                }
                eval::Report::Dense(d) => println!("{}", eval::dense_markdown(d)),
            }
            serde_json::to_value(&r)?
        }
    };
    if let (Some(px), Some(obj)) = (a.lr_fill, value.as_object_mut()) {
        obj.insert("lr_fill_px".into(), serde_json::json!(px));
    }
    if let Some(j) = &a.json {
        write_json(j, &value)?;
    }
    Ok(())
}

/// `eval --constant`: a constant's dense scores through eval's own code, in the JSON of a model's.
fn eval_constant(kind: ConstantKind, a: &EvalArgs) -> Result<()> {
    if a.format != EvalFormat::Folder {
        bail!("eval --constant scores dense ground truth: it needs --format folder");
    }
    let eta = match kind {
        ConstantKind::Untrained => {
            let ckpt = xstereo::checkpoint::resolve(&a.checkpoint)?;
            Some(xstereo::checkpoint::read_config(&ckpt)?.model.eta)
        }
        ConstantKind::Oracle => None,
    };
    let src = eval::EvalSource::open(&a.data, DataFormat::Folder, None)?;
    let r = src.run(
        |p| match (eta, &p.disp) {
            (Some(eta), _) => Ok(eval::untrained_constant(p.left.w, p.left.h, eta)),
            (None, Some(gt)) => Ok(eval::oracle_constant(gt)),
            (None, None) => bail!("{}: no ground truth for the oracle constant", p.name),
        },
        || {},
    )?;
    if let eval::Report::Dense(d) = &r {
        println!("{}", eval::dense_markdown(d));
    }
    if let Some(j) = &a.json {
        write_json(j, &serde_json::to_value(&r)?)?;
    }
    Ok(())
}

fn ablate_cmd(g: &Global, a: AblateArgs) -> Result<()> {
    ablate::ablate(&ablate::AblateOptions {
        base: a.cfg.config.clone(),
        overlays_dir: a.overlays,
        sets: a.cfg.set.clone(),
        rows: a.rows,
        eval_data: a.eval_data,
        eval_format: a.eval_format,
        out: a.out.clone(),
        device: device_of(g)?,
        seed: g.seed,
        quiet: a.quiet,
    })?;
    println!("tables written to {} and {}", a.out.join("ablation.md").display(), a.out.join("ablation.csv").display());
    Ok(())
}

fn simulate_cmd(what: SimCmd) -> Result<()> {
    match what {
        SimCmd::Render { input, out, model } => {
            let m = match model {
                Some(p) => data::nir::NirModel::from_json(&p)?,
                None => data::nir::NirModel::default(),
            };
            let n = simulate::render(&input, &out, &m, |name| tracing::debug!("rendered {name}"))?;
            println!("{n} scenes rendered into {}", out.display());
        }
        SimCmd::Procedural { count, size: (w, h), seed, right, out } => {
            let b = bar(count as u64);
            simulate::procedural(count, w, h, seed, right, &out, |_| b.inc(1))?;
            b.finish();
            println!("{count} procedural scenes ({w}x{h}, seed {seed}) written to {}", out.display());
        }
        SimCmd::Aligned { data, size: (w, h), seed, fields, right, out } => {
            let n = simulate::aligned(&data, w, h, seed, fields, right, &out, |name| tracing::debug!("wrote {name}"))?;
            println!("{n} pairs ({w}x{h}, seed {seed}) from {} written to {}", data.display(), out.display());
        }
    }
    Ok(())
}

fn bench_cmd(g: &Global, a: BenchArgs, threads: usize) -> Result<()> {
    let mut c = load_config(&a.cfg)?;
    if let Some((w, h)) = a.size {
        (c.data.width, c.data.height, c.data.crop_width, c.data.crop_height) = (w as i64, h as i64, 0, 0);
        c.validate()?;
    }
    let d = device_of(g)?;
    // The layer benchmarks' size: --size, or the paper's 512x384.
    let (w, h) = a.size.unwrap_or((512, 384));
    let (w, h, n) = (w as i64, h as i64, c.train.batch as i64);
    let v = match a.what {
        BenchWhat::Train => bench::bench_train(&c, d, g.seed, a.warmup, a.iters, a.infer_passes, threads)?,
        BenchWhat::Losses => bench::bench_losses(d, n, w, h, a.iters, threads),
        BenchWhat::Convs => bench::bench_convs(d, n, c.model.stn_width, w, h, a.iters, threads),
        BenchWhat::InferForms => bench::bench_infer_forms(&c, d, g.seed, a.iters, threads)?,
    };
    println!("{v}");
    Ok(())
}
