//! fnav-core: turns VLN trajectories (VLN-CE, StreamVLN, per-step chat files) into MCAP shards
//! with a memory-mapped sample index. Knows nothing of Python.
//!
//! No input can make it panic: `unwrap` and `expect` are denied outside tests; the few left hold
//! an invariant of the core's own making, each allowed where it stands with the reason.
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod atomic;
pub mod build;
pub mod checksum;
pub mod dataset;
pub mod episode;
pub mod error;
pub mod export;
pub mod feature_stats;
pub mod features;
pub mod image;
pub mod index;
pub mod inspect;
pub mod manifest;
pub mod mapped;
pub mod merge;
pub mod page_buffer;
pub mod part;
pub mod permutation;
pub mod pixels;
pub mod planner;
pub mod readers;
pub mod shard;
pub mod shared_slots;
pub mod source;
pub mod spill;
pub mod verify;

pub use error::{CorruptProblem, Corruption, FnavError, InputProblem, Location, Result};
