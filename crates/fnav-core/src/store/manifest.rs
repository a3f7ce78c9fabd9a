//! `manifest.json`: what a dataset holds and how it was made. Written last and atomically; a
//! directory without it is not a dataset.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::episode::Skipped;
use crate::error::{CorruptProblem, FnavError, IoContext, Result};

pub const MANIFEST_FILE: &str = "manifest.json";
pub const FORMAT: &str = "fnav-dataset";
/// 2: index records and stored messages carry checksums, checked on every read.
/// 3: messages name frames by their place in the trajectory, not by dataset-wide ids, so that
/// separately built parts merge by linking their shards.
pub const FORMAT_VERSION: u32 = 3;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    /// A digest of every shard and index file; feature caches record it to refuse a mismatch.
    pub dataset_id: String,
    pub options: BuildRecord,
    pub sources: Vec<SourceRecord>,
    pub counts: Counts,
    pub channels: BTreeMap<String, String>,
    pub shards: Vec<ShardRecord>,
    pub index: BTreeMap<String, FileRecord>,
    pub skipped: Vec<Skipped>,
    /// Set on one part of a partitioned build (`build-shards --part`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub part: Option<PartRecord>,
}

/// What a part's manifest records, so that `merge` can check it has every part of one build.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PartRecord {
    pub index: u32,
    pub count: u32,
    /// A digest of the inputs as every part read them (each trajectory's source and frame
    /// count, each episode's id and length) and of the part count: parts of one build agree.
    pub plan: String,
    /// `[first, count]` of the build's trajectories (in input order) this part holds.
    pub trajectories: [u64; 2],
    /// Of all the build's trajectories.
    pub total_trajectories: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BuildRecord {
    pub max_history: u32,
    pub shard_bytes: u64,
    pub on_error: String,
    pub prompt: String,
    pub writer: String,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SourceRecord {
    pub name: String,
    pub kind: String,
    pub path: String,
    pub prefix: String,
    pub options: BTreeMap<String, String>,
    pub episodes: u64,
    pub skipped: u64,
    /// Left out on purpose, not by error: by an option (RxR's language filter) or a reader's rule
    /// (LeRobot episodes with a look-down step).
    pub filtered: u64,
}

#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counts {
    pub episodes: u64,
    pub trajectories: u64,
    pub samples: u64,
    pub frames: u64,
    pub frame_bytes: u64,
    pub text_bytes: u64,
    pub shards: u64,
    pub skipped: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardRecord {
    pub file: String,
    pub bytes: u64,
    pub crc32: String,
    pub chunks: u64,
    pub episodes: u64,
    pub frames: u64,
    pub samples: u64,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileRecord {
    pub records: u64,
    pub bytes: u64,
    pub crc32: String,
}

pub fn crc_hex(crc: u32) -> String {
    format!("{crc:08x}")
}

impl Manifest {
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join(MANIFEST_FILE);
        if !path.exists() {
            let reason = if root.is_dir() {
                "no manifest.json (an interrupted build leaves none; rebuild it)".to_string()
            } else {
                "no such directory".to_string()
            };
            return Err(FnavError::NotADataset { path: root.to_path_buf(), reason });
        }
        let bytes = std::fs::read(&path).at(&path)?;
        let manifest: Manifest = serde_json::from_slice(&bytes)
            .map_err(|e| FnavError::corrupt(CorruptProblem::Format, &path, format!("unreadable manifest: {e}")))?;
        if manifest.format == FORMAT && manifest.version < FORMAT_VERSION {
            let why = match manifest.version {
                1 => "kept no checksums, so its reads cannot be verified",
                _ => "numbered frames dataset-wide inside its shards, which cannot be merged",
            };
            return Err(FnavError::NotADataset {
                path: root.to_path_buf(),
                reason: format!(
                    "format v{} was written by an older fnav that {why}; rebuild it (build-shards) with this \
                     fnav, which reads v{FORMAT_VERSION}",
                    manifest.version
                ),
            });
        }
        if manifest.format != FORMAT || manifest.version != FORMAT_VERSION {
            return Err(FnavError::NotADataset {
                path: root.to_path_buf(),
                reason: format!(
                    "format {} v{}, this fnav reads {FORMAT} v{FORMAT_VERSION}",
                    manifest.format, manifest.version
                ),
            });
        }
        Ok(manifest)
    }

    /// Writes through a temporary file and a rename, so a reader never sees half a manifest.
    pub fn write(&self, root: &Path) -> Result<()> {
        #[allow(clippy::expect_used)] // a struct of strings, numbers and string-keyed maps: cannot fail
        let mut bytes = serde_json::to_vec_pretty(self).expect("manifest serialises");
        bytes.push(b'\n');
        crate::store::atomic::write_file(&root.join(MANIFEST_FILE), &bytes)
    }
}

/// The dataset id: a digest of every shard's and index file's name, size and CRC.
pub fn dataset_id(shards: &[ShardRecord], index: &BTreeMap<String, FileRecord>) -> String {
    let parts: Vec<String> = shards
        .iter()
        .map(|s| format!("{}:{}:{}", s.file, s.bytes, s.crc32))
        .chain(index.iter().map(|(n, f)| format!("{n}:{}:{}", f.bytes, f.crc32)))
        .collect();
    digest(parts.iter().map(|p| p.as_bytes()))
}

/// FNV-1a over the given parts: a stable digest that needs no extra dependency.
pub fn digest<'a>(parts: impl IntoIterator<Item = &'a [u8]>) -> String {
    let mut hash: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for byte in part {
            hash ^= *byte as u64;
            hash = hash.wrapping_mul(0x0100_0000_01b3);
        }
        hash ^= 0xff;
        hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
    format!("{hash:016x}")
}
