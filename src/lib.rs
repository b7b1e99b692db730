//! xstereo: unsupervised cross-spectral stereo matching by learning to synthesize (Liang, Guo, Li,
//! Wang, Song, AAAI 2019) on libtorch through tch. A spectral translation network (F-cycleGAN) turns
//! each view into the other's spectrum, a stereo network (DispNet) learns disparity from
//! same-spectrum view synthesis, and the disparity in turn supervises the translation.
//!
//! Layers, top to bottom: `commands/` (ablate, bench, simulate, summary: front-ends over the rest);
//! `run` (the training loop), `validate`, `infer`, `eval`, `outputs`; `train` (the four optimisation
//! steps), `adam`, `pool`, `autograd` (nodes with Rust passes); `models/` (one file per network), `warp`, `losses` and `colour_fit` (pure
//! tensor functions); `data/` (datasets, loader, procedural scenes), `checkpoint` (run folders and
//! checkpoints), `io`, `draw`, `config`, `device`, `rng`.

pub mod adam;
pub mod autograd;
pub mod checkpoint;
pub mod colour_fit;
pub mod commands;
pub mod config;
pub mod data;
pub mod device;
pub mod draw;
pub mod eval;
pub mod infer;
pub mod io;
pub mod losses;
pub mod models;
pub mod outputs;
pub mod pool;
pub mod rng;
pub mod run;
pub mod train;
pub mod validate;
pub mod warp;

pub use commands::{ablate, bench, simulate, summary};
