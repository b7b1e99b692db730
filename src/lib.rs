//! xstereo: unsupervised cross-spectral stereo matching by learning to synthesize (Liang, Guo, Li,
//! Wang, Song, AAAI 2019) on libtorch through tch. A spectral translation network (F-cycleGAN) turns
//! each view into the other's spectrum, a stereo network (DispNet) learns disparity from
//! same-spectrum view synthesis, and the disparity in turn supervises the translation.
//!
//! Layout: `config` (presets and overlays), `models` (one file per network), `warp` and `losses` (pure
//! tensor functions), `train` (the four optimisation steps), `run` (the training loop), `data`
//! (datasets, loader, simulators), `io` and `draw` (files and pictures), `checkpoint`, `infer`, `eval`,
//! `ablate`, `bench`, `summary`.

pub mod ablate;
pub mod adam;
pub mod bench;
pub mod checkpoint;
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
pub mod simulate;
pub mod summary;
pub mod train;
pub mod validate;
pub mod warp;
