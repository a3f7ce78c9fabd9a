//! The sample index: fixed-size little-endian records in memory-mapped files, so that
//! sample number → (shard, episode, step, history, action, previous action, next frame) is
//! O(1) and nothing is ever loaded whole.
//!
//! Each file starts with a 16-byte header: `FNAVIDX\0`, format version (u32), record size (u32).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{FnavError, IoContext, Result};

pub const MAGIC: &[u8; 8] = b"FNAVIDX\0";
pub const VERSION: u32 = 1;
pub const HEADER_BYTES: usize = 16;
/// `next_frame` when a step has no next frame.
pub const NO_FRAME: u32 = u32::MAX;

pub const FRAMES_FILE: &str = "frames.bin";
pub const EPISODES_FILE: &str = "episodes.bin";
pub const SAMPLES_FILE: &str = "samples.bin";
pub const HISTORY_FILE: &str = "history.bin";
pub const INDEX_FILES: [&str; 4] = [FRAMES_FILE, EPISODES_FILE, SAMPLES_FILE, HISTORY_FILE];

/// Where a frame's encoded bytes are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameEntry {
    pub shard: u32,
    pub len: u32,
    pub offset: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeEntry {
    pub shard: u32,
    pub source: u32,
    pub first_frame: u32,
    pub num_frames: u32,
    pub first_sample: u32,
    pub num_samples: u32,
    pub msg_len: u32,
    pub msg_offset: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleEntry {
    pub episode: u32,
    pub step: u32,
    pub next_frame: u32,
    pub action: u8,
    pub prev_action: i8,
    pub history_len: u8,
    pub shard: u32,
    pub msg_len: u32,
    pub history_start: u64,
    pub msg_offset: u64,
}

/// A fixed-size record of an index file.
pub trait IndexRecord: Sized {
    const SIZE: usize;
    fn encode(&self, out: &mut Vec<u8>);
    fn decode(bytes: &[u8]) -> Self;
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

impl IndexRecord for FrameEntry {
    const SIZE: usize = 16;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.shard.to_le_bytes());
        out.extend(self.len.to_le_bytes());
        out.extend(self.offset.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        FrameEntry { shard: u32_at(b, 0), len: u32_at(b, 4), offset: u64_at(b, 8) }
    }
}

impl IndexRecord for EpisodeEntry {
    const SIZE: usize = 40;
    fn encode(&self, out: &mut Vec<u8>) {
        for v in [
            self.shard,
            self.source,
            self.first_frame,
            self.num_frames,
            self.first_sample,
            self.num_samples,
            self.msg_len,
            0,
        ] {
            out.extend(v.to_le_bytes());
        }
        out.extend(self.msg_offset.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        EpisodeEntry {
            shard: u32_at(b, 0),
            source: u32_at(b, 4),
            first_frame: u32_at(b, 8),
            num_frames: u32_at(b, 12),
            first_sample: u32_at(b, 16),
            num_samples: u32_at(b, 20),
            msg_len: u32_at(b, 24),
            msg_offset: u64_at(b, 32),
        }
    }
}

impl IndexRecord for SampleEntry {
    const SIZE: usize = 40;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.episode.to_le_bytes());
        out.extend(self.step.to_le_bytes());
        out.extend(self.next_frame.to_le_bytes());
        out.extend([self.action, self.prev_action as u8, self.history_len, 0]);
        out.extend(self.shard.to_le_bytes());
        out.extend(self.msg_len.to_le_bytes());
        out.extend(self.history_start.to_le_bytes());
        out.extend(self.msg_offset.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        SampleEntry {
            episode: u32_at(b, 0),
            step: u32_at(b, 4),
            next_frame: u32_at(b, 8),
            action: b[12],
            prev_action: b[13] as i8,
            history_len: b[14],
            shard: u32_at(b, 16),
            msg_len: u32_at(b, 20),
            history_start: u64_at(b, 24),
            msg_offset: u64_at(b, 32),
        }
    }
}

impl IndexRecord for u32 {
    const SIZE: usize = 4;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        u32_at(b, 0)
    }
}

/// Streams records to `dir/name` through a temporary file; `finish` renames it into place.
pub struct IndexWriter {
    tmp: PathBuf,
    path: PathBuf,
    out: BufWriter<File>,
    buf: Vec<u8>,
    count: u64,
}

impl IndexWriter {
    pub fn create<R: IndexRecord>(dir: &Path, name: &str) -> Result<Self> {
        let path = dir.join(name);
        let tmp = dir.join(format!(".{name}.tmp"));
        let mut out = BufWriter::with_capacity(1 << 20, File::create(&tmp).at(&tmp)?);
        let mut header = Vec::with_capacity(HEADER_BYTES);
        header.extend(MAGIC);
        header.extend(VERSION.to_le_bytes());
        header.extend((R::SIZE as u32).to_le_bytes());
        out.write_all(&header).at(&tmp)?;
        Ok(IndexWriter { tmp, path, out, buf: Vec::with_capacity(64), count: 0 })
    }

    pub fn push<R: IndexRecord>(&mut self, record: &R) -> Result<()> {
        self.buf.clear();
        record.encode(&mut self.buf);
        self.count += 1;
        self.out.write_all(&self.buf).at(&self.tmp)
    }

    /// Returns the record count.
    pub fn finish(self) -> Result<u64> {
        let file = self.out.into_inner().map_err(|e| FnavError::io(&self.tmp, e.into_error()))?;
        file.sync_all().at(&self.tmp)?;
        std::fs::rename(&self.tmp, &self.path).at(&self.path)?;
        Ok(self.count)
    }
}

/// A read-only memory map of one index file.
pub struct IndexFile<R> {
    path: PathBuf,
    map: memmap2::Mmap,
    len: u64,
    _record: std::marker::PhantomData<R>,
}

impl<R: IndexRecord> IndexFile<R> {
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).at(path)?;
        // SAFETY: dataset files are immutable once the manifest exists; we never write through it.
        let map = unsafe { memmap2::Mmap::map(&file) }.at(path)?;
        if map.len() < HEADER_BYTES || &map[..8] != MAGIC {
            return Err(FnavError::corrupt(path, "not an fnav index file (bad magic)"));
        }
        let version = u32_at(&map, 8);
        let size = u32_at(&map, 12) as usize;
        if version != VERSION || size != R::SIZE {
            return Err(FnavError::corrupt(
                path,
                format!("index version {version} / record size {size}, expected {VERSION} / {}", R::SIZE),
            ));
        }
        let body = map.len() - HEADER_BYTES;
        if body % R::SIZE != 0 {
            return Err(FnavError::corrupt(path, format!("{body} bytes is not a whole number of records")));
        }
        Ok(IndexFile { path: path.to_path_buf(), len: (body / R::SIZE) as u64, map, _record: Default::default() })
    }

    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn get(&self, i: u64) -> Option<R> {
        (i < self.len).then(|| {
            let at = HEADER_BYTES + i as usize * R::SIZE;
            R::decode(&self.map[at..at + R::SIZE])
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_round_trip_through_a_mapped_file() {
        let dir = tempfile::tempdir().unwrap();
        let sample = SampleEntry {
            episode: 3,
            step: 7,
            next_frame: NO_FRAME,
            action: 2,
            prev_action: -1,
            history_len: 9,
            shard: 1,
            msg_len: 512,
            history_start: 1 << 40,
            msg_offset: 123_456_789_000,
        };
        let mut writer = IndexWriter::create::<SampleEntry>(dir.path(), SAMPLES_FILE).unwrap();
        writer.push(&sample).unwrap();
        writer.push(&SampleEntry { step: 8, ..sample }).unwrap();
        assert_eq!(writer.finish().unwrap(), 2);
        let index = IndexFile::<SampleEntry>::open(&dir.path().join(SAMPLES_FILE)).unwrap();
        assert_eq!(index.len(), 2);
        assert_eq!(index.get(0), Some(sample));
        assert_eq!(index.get(1).unwrap().step, 8);
        assert_eq!(index.get(2), None);
    }

    #[test]
    fn a_record_size_mismatch_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let writer = IndexWriter::create::<FrameEntry>(dir.path(), FRAMES_FILE).unwrap();
        writer.finish().unwrap();
        let err = IndexFile::<SampleEntry>::open(&dir.path().join(FRAMES_FILE)).err().unwrap();
        assert!(err.to_string().contains("record size"), "{err}");
    }
}
