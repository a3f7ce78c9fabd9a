//! fnav-core: turns VLN trajectories (VLN-CE, StreamVLN, per-step chat files) into MCAP shards
//! with a memory-mapped sample index. Knows nothing of Python.
//!
//! No input can make it panic: `unwrap` and `expect` are denied outside tests; the few left hold
//! an invariant of the core's own making, each allowed where it stands with the reason.
//!
//! Layout: three shared leaves, `error` (the one error type), `episode` (the episode model and the
//! VLN-CE actions) and `progress` (a long call's progress and stop), and one folder per job, each
//! of which names its modules in its `mod.rs`. In import order, a folder using only the leaves and
//! the folders before it (tests may take a temporary directory from `readers::spill`):
//!
//! - `loader`: native memory and order for the training data loader;
//! - `pixels`: encoded frames: the structural check, and the image batch path to model tensors;
//! - `store`: the dataset on disk: shards, index, manifest, checksums, reading it back;
//! - `readers`: source specifications and one reader per input format, spilling what they read;
//! - `features`: the spatial-feature target cache and its statistics;
//! - `build`: making a dataset: the build's stages, the samples of an episode, parts and merge;
//! - `audit`: reading a built dataset whole: `verify` and `inspect`.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod audit;
pub mod build;
pub mod episode;
pub mod error;
pub mod features;
pub mod loader;
pub mod pixels;
pub mod progress;
pub mod readers;
pub mod store;

pub use error::{CorruptProblem, Corruption, FnavError, InputProblem, Location, Result};
