//! The command front-ends that only the command line uses, one file each, thin over the library:
//! `ablate` (the paper's ablation table), `bench` (timings and memory), `simulate` (data with exact
//! ground truth) and `summary` (parameter counts and shapes). `infer` and `eval` stay in the library's
//! core: validation during training runs through them.

pub mod ablate;
pub mod bench;
pub mod simulate;
pub mod summary;
