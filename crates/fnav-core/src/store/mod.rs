//! The dataset on disk: how its files are written (whole or not at all, every record
//! checksummed), what they hold, and reading them back checked.
//!
//! - `atomic`: files that appear whole or not at all (written under a temporary name, renamed);
//! - `checksum`: the one checksum of every stored record, and the checked copy of a row;
//! - `mapped`: memory maps of dataset files, with the rule they rely on;
//! - `shard`: the MCAP shard writer and the shards' file names and topics;
//! - `index`: the sample index's fixed-size records and their writer and reader;
//! - `manifest`: `manifest.json`, what a dataset holds and how it was made;
//! - `dataset`: read access to a built dataset, every lookup O(1) and checked;
//! - `futurenav_json`: the dataset written out as the released FutureNav/JanusVLN JSON list.

pub mod atomic;
pub mod checksum;
pub mod dataset;
pub mod futurenav_json;
pub mod index;
pub mod manifest;
pub mod mapped;
pub mod shard;
