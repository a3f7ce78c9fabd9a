//! Read access to a built dataset: the manifest, the mapped index and the mapped shards.
//! Every lookup is O(1), reads only the bytes it returns, and checks them: each index record
//! against its own checksum, each frame and record against the checksum the index holds for it.
//! Nothing is returned that has not been checked.

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{CorruptProblem, Corruption, FnavError, IoContext, Result};
use crate::store::checksum;
use crate::store::index::{self, EpisodeEntry, FrameEntry, IndexFile, SampleEntry};
use crate::store::manifest::Manifest;
use crate::store::mapped;
use crate::store::shard;

pub struct Dataset {
    root: PathBuf,
    manifest: Manifest,
    frames: IndexFile<FrameEntry>,
    episodes: IndexFile<EpisodeEntry>,
    samples: IndexFile<SampleEntry>,
    history: IndexFile<u32>,
    shards: Vec<memmap2::Mmap>,
}

/// A sample's index record with its history frame ids (the current frame last), verified
/// together.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Sample {
    pub entry: SampleEntry,
    pub history: Vec<u32>,
}

impl Dataset {
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let manifest = Manifest::read(&root)?;
        let dir = root.join("index");
        let frames = IndexFile::open(&dir.join(index::FRAMES_FILE))?;
        let episodes = IndexFile::open(&dir.join(index::EPISODES_FILE))?;
        let samples = IndexFile::open(&dir.join(index::SAMPLES_FILE))?;
        let history = IndexFile::open(&dir.join(index::HISTORY_FILE))?;
        let counts = &manifest.counts;
        for (what, have, want) in [
            (index::FRAMES_FILE, frames.len(), counts.frames),
            (index::EPISODES_FILE, episodes.len(), counts.episodes),
            (index::SAMPLES_FILE, samples.len(), counts.samples),
        ] {
            if have != want {
                return Err(FnavError::corrupt(
                    CorruptProblem::Mismatch,
                    dir.join(what),
                    format!("{have} records but the manifest says {want}"),
                ));
            }
        }
        let mut shards = Vec::with_capacity(manifest.shards.len());
        for record in &manifest.shards {
            let path = shard::shards_dir(&root).join(&record.file);
            let file = File::open(&path).at(&path)?;
            shards.push(mapped::map_immutable(&file, &path)?);
        }
        Ok(Dataset { root, manifest, frames, episodes, samples, history, shards })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    pub fn num_samples(&self) -> u64 {
        self.samples.len()
    }

    pub fn num_episodes(&self) -> u64 {
        self.episodes.len()
    }

    pub fn num_frames(&self) -> u64 {
        self.frames.len()
    }

    pub fn shard_path(&self, shard: u32) -> PathBuf {
        let file = self.manifest.shards.get(shard as usize).map_or("?", |s| s.file.as_str());
        shard::shards_dir(&self.root).join(file)
    }

    /// Sample `i`'s index record and history, verified against the record's checksum (which
    /// covers the history entries too).
    pub fn sample(&self, i: u64) -> Result<Sample> {
        let mut history = Vec::new();
        let entry = self
            .samples
            .get_checked(i, |entry, h| {
                let bytes = self.history.bytes(entry.history_start, entry.history_len as u64).ok_or_else(|| {
                    Corruption::new(
                        CorruptProblem::Truncated,
                        self.history.path(),
                        format!(
                            "history entries {}..{} lie past the end of the file",
                            entry.history_start,
                            entry.history_start + entry.history_len as u64
                        ),
                    )
                    .sample(i)
                })?;
                h.update(bytes);
                history = bytes.chunks_exact(4).map_while(|b| b.try_into().ok().map(u32::from_le_bytes)).collect();
                Ok(())
            })?
            .ok_or(FnavError::OutOfRange { what: "samples", index: i, len: self.samples.len() })?;
        Ok(Sample { entry, history })
    }

    pub fn episode(&self, i: u64) -> Result<EpisodeEntry> {
        self.episodes.get_checked(i, |_, _| Ok(()))?.ok_or(FnavError::OutOfRange {
            what: "episodes",
            index: i,
            len: self.episodes.len(),
        })
    }

    pub fn frame_entry(&self, id: u64) -> Result<FrameEntry> {
        self.frames.get_checked(id, |_, _| Ok(()))?.ok_or(FnavError::OutOfRange {
            what: "frames",
            index: id,
            len: self.frames.len(),
        })
    }

    /// The encoded bytes of a frame, straight from the mapped shard, checked.
    pub fn frame(&self, id: u64) -> Result<&[u8]> {
        let entry = self.frame_entry(id)?;
        let tag = |c: Corruption| c.frame(id);
        self.span(entry.shard, entry.offset, entry.len, entry.crc, "frame", tag)
    }

    /// The frames of sample `i` in history order; a failure names the sample as well as the frame.
    pub fn sample_frames(&self, i: u64, history: &[u32]) -> Result<Vec<&[u8]>> {
        history
            .iter()
            .map(|&id| {
                self.frame(id as u64).map_err(|e| match e {
                    FnavError::Corrupt(c) => c.sample(i).into(),
                    // A history entry past the frame index: the index disagrees with itself.
                    FnavError::OutOfRange { len, .. } => Corruption::new(
                        CorruptProblem::Mismatch,
                        self.history.path(),
                        format!("a history entry names frame {id}; the dataset has {len} frames"),
                    )
                    .sample(i)
                    .into(),
                    other => other,
                })
            })
            .collect()
    }

    /// The JSON of sample `i` as stored on the samples channel, checked.
    pub fn sample_json(&self, i: u64, entry: &SampleEntry) -> Result<&[u8]> {
        self.span(entry.shard, entry.msg_offset, entry.msg_len, entry.msg_crc, "sample record", |c| c.sample(i))
    }

    /// The JSON of episode `i` as stored on the episodes channel, checked.
    pub fn episode_json(&self, i: u64) -> Result<&[u8]> {
        let entry = self.episode(i)?;
        let what = format!("record of episode {i}");
        self.span(entry.shard, entry.msg_offset, entry.msg_len, entry.msg_crc, &what, |c| c)
    }

    fn span(
        &self,
        shard: u32,
        offset: u64,
        len: u32,
        crc: u32,
        what: &str,
        tag: impl Fn(Corruption) -> Corruption,
    ) -> Result<&[u8]> {
        let Some(map) = self.shards.get(shard as usize) else {
            let c = Corruption::new(
                CorruptProblem::Mismatch,
                self.root.join("index"),
                format!("the {what} points at shard {shard}, which does not exist"),
            );
            return Err(tag(c).into());
        };
        let end = offset.checked_add(len as u64).filter(|&end| end <= map.len() as u64);
        let Some(end) = end else {
            let c = Corruption::new(
                CorruptProblem::Truncated,
                self.shard_path(shard),
                format!("the {what} ({len} bytes) lies past the end of the shard ({} bytes)", map.len()),
            )
            .offset(offset);
            return Err(tag(c).into());
        };
        let bytes = &map[offset as usize..end as usize];
        let have = checksum::of(bytes);
        if have != crc {
            let c = Corruption::new(
                CorruptProblem::Checksum,
                self.shard_path(shard),
                format!("the {what} ({len} bytes) has checksum {have:08x}, the index recorded {crc:08x}"),
            )
            .offset(offset);
            return Err(tag(c).into());
        }
        Ok(bytes)
    }
}
