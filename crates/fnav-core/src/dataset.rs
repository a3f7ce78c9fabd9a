//! Read access to a built dataset: the manifest, the mapped index and the mapped shards.
//! Every lookup is O(1) and reads only the bytes it returns.

use std::fs::File;
use std::path::{Path, PathBuf};

use crate::error::{FnavError, IoContext, Result};
use crate::index::{self, EpisodeEntry, FrameEntry, IndexFile, SampleEntry};
use crate::manifest::Manifest;
use crate::shard;

pub struct Dataset {
    root: PathBuf,
    manifest: Manifest,
    frames: IndexFile<FrameEntry>,
    episodes: IndexFile<EpisodeEntry>,
    samples: IndexFile<SampleEntry>,
    history: IndexFile<u32>,
    shards: Vec<memmap2::Mmap>,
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
                return Err(FnavError::corrupt(dir.join(what), format!("{have} records but the manifest says {want}")));
            }
        }
        let mut shards = Vec::with_capacity(manifest.shards.len());
        for record in &manifest.shards {
            let path = shard::shards_dir(&root).join(&record.file);
            let file = File::open(&path).at(&path)?;
            // SAFETY: dataset files are immutable once the manifest exists; the map is read-only.
            let map = unsafe { memmap2::Mmap::map(&file) }.at(&path)?;
            shards.push(map);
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

    pub fn sample(&self, i: u64) -> Result<SampleEntry> {
        self.samples.get(i).ok_or(FnavError::OutOfRange { what: "samples", index: i, len: self.samples.len() })
    }

    pub fn episode(&self, i: u64) -> Result<EpisodeEntry> {
        self.episodes.get(i).ok_or(FnavError::OutOfRange { what: "episodes", index: i, len: self.episodes.len() })
    }

    pub fn frame_entry(&self, id: u64) -> Result<FrameEntry> {
        self.frames.get(id).ok_or(FnavError::OutOfRange { what: "frames", index: id, len: self.frames.len() })
    }

    /// The history frame ids of a sample, the current frame last.
    pub fn history(&self, entry: &SampleEntry) -> Result<Vec<u32>> {
        (0..entry.history_len as u64)
            .map(|k| {
                self.history.get(entry.history_start + k).ok_or_else(|| {
                    FnavError::corrupt(
                        self.history.path(),
                        format!("history entry {} is missing", entry.history_start + k),
                    )
                })
            })
            .collect()
    }

    /// The encoded bytes of a frame, straight from the mapped shard.
    pub fn frame(&self, id: u64) -> Result<&[u8]> {
        let entry = self.frame_entry(id)?;
        self.span(entry.shard, entry.offset, entry.len, || format!("frame {id}"))
    }

    /// The JSON of sample `i` as stored on the samples channel.
    pub fn sample_json(&self, i: u64) -> Result<&[u8]> {
        let entry = self.sample(i)?;
        self.span(entry.shard, entry.msg_offset, entry.msg_len, || format!("sample {i}"))
    }

    /// The JSON of episode `i` as stored on the episodes channel.
    pub fn episode_json(&self, i: u64) -> Result<&[u8]> {
        let entry = self.episode(i)?;
        self.span(entry.shard, entry.msg_offset, entry.msg_len, || format!("episode {i}"))
    }

    fn span(&self, shard: u32, offset: u64, len: u32, what: impl Fn() -> String) -> Result<&[u8]> {
        let map = self.shards.get(shard as usize).ok_or_else(|| {
            FnavError::corrupt(
                self.root.join("index"),
                format!("{} points at shard {shard}, which does not exist", what()),
            )
        })?;
        let end = offset.checked_add(len as u64).filter(|&end| end <= map.len() as u64).ok_or_else(|| {
            FnavError::corrupt(
                self.shard_path(shard),
                format!(
                    "{} lies at bytes {offset}..{} past the end of the shard ({} bytes)",
                    what(),
                    offset + len as u64,
                    map.len()
                ),
            )
        })?;
        Ok(&map[offset as usize..end as usize])
    }
}
