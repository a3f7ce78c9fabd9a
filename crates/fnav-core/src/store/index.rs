//! The sample index: fixed-size little-endian records in memory-mapped files, so that
//! sample number → (shard, episode, step, history, action, previous action, next frame) is
//! O(1) and nothing is ever loaded whole.
//!
//! Each file starts with a 16-byte header: `FNAVIDX\0`, format version (u32), record size (u32).
//! Frame, episode and sample records end in a checksum ([`crate::store::checksum`]) of their other
//! bytes, so a flipped bit in the index is caught when the record is read; a sample's checksum
//! also covers its history entries in `history.bin`. Frame, episode and sample records also
//! carry the checksum of the bytes they point at in the shard, checked on every read.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use crate::error::{CorruptProblem, Corruption, FnavError, IoContext, Result};
use crate::store::atomic::TempFile;
use crate::store::checksum;

pub const MAGIC: &[u8; 8] = b"FNAVIDX\0";
/// 2: records carry checksums. Version 1 (no checksums) is refused with a message to rebuild.
pub const VERSION: u32 = 2;
pub const HEADER_BYTES: usize = 16;
/// `next_frame` when a step has no next frame.
pub const NO_FRAME: u32 = u32::MAX;
/// Bytes of the trailing record checksum.
const CHECK_BYTES: usize = 4;

pub const FRAMES_FILE: &str = "frames.bin";
pub const EPISODES_FILE: &str = "episodes.bin";
pub const SAMPLES_FILE: &str = "samples.bin";
pub const HISTORY_FILE: &str = "history.bin";
pub const INDEX_FILES: [&str; 4] = [FRAMES_FILE, EPISODES_FILE, SAMPLES_FILE, HISTORY_FILE];

/// Where a frame's encoded bytes are, and their checksum.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameEntry {
    pub shard: u32,
    pub len: u32,
    pub offset: u64,
    pub crc: u32,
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
    pub msg_crc: u32,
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
    pub msg_crc: u32,
}

/// A fixed-size record of an index file. `encode` writes the record's body; records with
/// `CHECKED` get a trailing checksum of that body (and of what the writer adds) on top, so
/// `SIZE` is the body plus [`CHECK_BYTES`].
pub trait IndexRecord: Sized {
    const SIZE: usize;
    const CHECKED: bool;
    fn encode(&self, out: &mut Vec<u8>);
    fn decode(bytes: &[u8]) -> Self;
    /// Names the record in a corruption report (the frame or sample it describes).
    fn tag(c: Corruption, _index: u64) -> Corruption {
        c
    }
}

#[allow(clippy::unwrap_used)] // 4 bytes inside a record of the index's fixed size, checked on open
fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

#[allow(clippy::unwrap_used)] // 8 bytes inside a record of the index's fixed size, checked on open
fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

impl IndexRecord for FrameEntry {
    const SIZE: usize = 24;
    const CHECKED: bool = true;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.shard.to_le_bytes());
        out.extend(self.len.to_le_bytes());
        out.extend(self.offset.to_le_bytes());
        out.extend(self.crc.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        FrameEntry { shard: u32_at(b, 0), len: u32_at(b, 4), offset: u64_at(b, 8), crc: u32_at(b, 16) }
    }
    fn tag(c: Corruption, index: u64) -> Corruption {
        c.frame(index)
    }
}

impl IndexRecord for EpisodeEntry {
    const SIZE: usize = 48;
    const CHECKED: bool = true;
    fn encode(&self, out: &mut Vec<u8>) {
        for v in [
            self.shard,
            self.source,
            self.first_frame,
            self.num_frames,
            self.first_sample,
            self.num_samples,
            self.msg_len,
            self.msg_crc,
        ] {
            out.extend(v.to_le_bytes());
        }
        out.extend(self.msg_offset.to_le_bytes());
        out.extend(0u32.to_le_bytes());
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
            msg_crc: u32_at(b, 28),
            msg_offset: u64_at(b, 32),
        }
    }
}

impl IndexRecord for SampleEntry {
    const SIZE: usize = 48;
    const CHECKED: bool = true;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.episode.to_le_bytes());
        out.extend(self.step.to_le_bytes());
        out.extend(self.next_frame.to_le_bytes());
        out.extend([self.action, self.prev_action as u8, self.history_len, 0]);
        out.extend(self.shard.to_le_bytes());
        out.extend(self.msg_len.to_le_bytes());
        out.extend(self.history_start.to_le_bytes());
        out.extend(self.msg_offset.to_le_bytes());
        out.extend(self.msg_crc.to_le_bytes());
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
            msg_crc: u32_at(b, 40),
        }
    }
    fn tag(c: Corruption, index: u64) -> Corruption {
        c.sample(index)
    }
}

impl IndexRecord for u32 {
    const SIZE: usize = 4;
    const CHECKED: bool = false;
    fn encode(&self, out: &mut Vec<u8>) {
        out.extend(self.to_le_bytes());
    }
    fn decode(b: &[u8]) -> Self {
        u32_at(b, 0)
    }
}

/// Finishes the writers of one index and records each file's record count, size and CRC for
/// the manifest.
pub fn finish_files(
    dir: &Path,
    writers: impl IntoIterator<Item = IndexWriter>,
) -> Result<std::collections::BTreeMap<String, crate::store::manifest::FileRecord>> {
    let mut files = std::collections::BTreeMap::new();
    for writer in writers {
        let name = writer.name.clone();
        let records = writer.finish()?;
        let (bytes, crc) = crate::store::shard::file_crc32(&dir.join(&name))?;
        files.insert(
            name,
            crate::store::manifest::FileRecord { records, bytes, crc32: crate::store::manifest::crc_hex(crc) },
        );
    }
    Ok(files)
}

/// Streams records to `dir/name` through a temporary file; `finish` renames it into place (a
/// writer dropped unfinished removes it).
pub struct IndexWriter {
    name: String,
    record_size: usize,
    tmp: PathBuf,
    temp: TempFile,
    out: BufWriter<File>,
    buf: Vec<u8>,
    count: u64,
}

impl IndexWriter {
    pub fn create<R: IndexRecord>(dir: &Path, name: &str) -> Result<Self> {
        Self::with_record_size(dir, name, R::SIZE)
    }

    /// A writer for one of the dataset's index files, by its name.
    pub fn create_named(dir: &Path, name: &str) -> Result<Self> {
        let size = match name {
            FRAMES_FILE => FrameEntry::SIZE,
            EPISODES_FILE => EpisodeEntry::SIZE,
            SAMPLES_FILE => SampleEntry::SIZE,
            HISTORY_FILE => <u32 as IndexRecord>::SIZE,
            other => return Err(FnavError::option("index", format!("no index file is named {other}"))),
        };
        Self::with_record_size(dir, name, size)
    }

    fn with_record_size(dir: &Path, name: &str, record_size: usize) -> Result<Self> {
        let temp = TempFile::for_path(dir.join(name));
        let tmp = temp.tmp().to_path_buf();
        let mut out = BufWriter::with_capacity(1 << 20, temp.create()?);
        let mut header = Vec::with_capacity(HEADER_BYTES);
        header.extend(MAGIC);
        header.extend(VERSION.to_le_bytes());
        header.extend((record_size as u32).to_le_bytes());
        out.write_all(&header).at(&tmp)?;
        Ok(IndexWriter { name: name.to_string(), record_size, tmp, temp, out, buf: Vec::with_capacity(64), count: 0 })
    }

    /// Appends the records of a finished index file of the same kind, as they are (a segment
    /// written with dataset-wide ids).
    pub fn append_segment(&mut self, segment: &Path) -> Result<()> {
        let mut file = File::open(segment).at(segment)?;
        let mut header = [0u8; HEADER_BYTES];
        std::io::Read::read_exact(&mut file, &mut header).at(segment)?;
        let body = file.metadata().at(segment)?.len() - HEADER_BYTES as u64;
        if &header[..8] != MAGIC || u32_at(&header, 12) as usize != self.record_size {
            return Err(FnavError::corrupt(CorruptProblem::Format, segment, "not a segment of this index file"));
        }
        std::io::copy(&mut file, &mut self.out).at(&self.tmp)?;
        self.count += body / self.record_size as u64;
        Ok(())
    }

    /// Appends a record; a checked record gets its checksum over its body followed by `covered`
    /// (a sample's history entries), which a reader must present again to verify it.
    pub fn push<R: IndexRecord>(&mut self, record: &R, covered: &[u8]) -> Result<()> {
        self.buf.clear();
        record.encode(&mut self.buf);
        if R::CHECKED {
            let mut h = checksum::Hasher::new();
            h.update(&self.buf);
            h.update(covered);
            let check = h.finish();
            self.buf.extend(check.to_le_bytes());
        }
        debug_assert_eq!(self.buf.len(), R::SIZE);
        self.count += 1;
        self.out.write_all(&self.buf).at(&self.tmp)
    }

    /// Returns the record count.
    pub fn finish(self) -> Result<u64> {
        let file = self.out.into_inner().map_err(|e| FnavError::io(&self.tmp, e.into_error()))?;
        file.sync_all().at(&self.tmp)?;
        drop(file);
        self.temp.commit()?;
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
        let map = crate::store::mapped::map_immutable(&file, path)?;
        if map.len() < HEADER_BYTES || &map[..8] != MAGIC {
            return Err(FnavError::corrupt(CorruptProblem::Format, path, "not an fnav index file (bad magic)"));
        }
        let version = u32_at(&map, 8);
        let size = u32_at(&map, 12) as usize;
        if version < VERSION {
            return Err(FnavError::corrupt(
                CorruptProblem::Unverifiable,
                path,
                format!(
                    "index version {version} was written by an older fnav without record checksums, so its reads \
                     cannot be verified; rebuild the dataset (build-shards) to read it"
                ),
            ));
        }
        if version != VERSION || size != R::SIZE {
            return Err(FnavError::corrupt(
                CorruptProblem::Format,
                path,
                format!("index version {version} / record size {size}, expected {VERSION} / {}", R::SIZE),
            ));
        }
        let body = map.len() - HEADER_BYTES;
        if !body.is_multiple_of(R::SIZE) {
            return Err(FnavError::corrupt(
                CorruptProblem::Truncated,
                path,
                format!("{body} bytes is not a whole number of records"),
            ));
        }
        Ok(IndexFile { path: path.to_path_buf(), len: (body / R::SIZE) as u64, map, _record: Default::default() })
    }

    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    fn raw(&self, i: u64) -> Option<(u64, &[u8])> {
        (i < self.len).then(|| {
            let at = HEADER_BYTES + i as usize * R::SIZE;
            (at as u64, &self.map[at..at + R::SIZE])
        })
    }

    /// Record `i` of an unchecked record type.
    pub fn get(&self, i: u64) -> Option<R> {
        debug_assert!(!R::CHECKED, "checked records are read with get_checked");
        self.raw(i).map(|(_, b)| R::decode(b))
    }

    /// Record `i`, verified against its checksum. `covered` gives the bytes the writer covered
    /// beyond the record (a sample's history entries), from the decoded record. None when `i`
    /// is out of range.
    pub fn get_checked(
        &self,
        i: u64,
        covered: impl FnOnce(&R, &mut checksum::Hasher) -> Result<()>,
    ) -> Result<Option<R>> {
        let Some((at, bytes)) = self.raw(i) else { return Ok(None) };
        let (body, check) = bytes.split_at(R::SIZE - CHECK_BYTES);
        let record = R::decode(body);
        let mut h = checksum::Hasher::new();
        h.update(body);
        covered(&record, &mut h)?;
        #[allow(clippy::unwrap_used)] // split_at(R::SIZE - CHECK_BYTES) leaves CHECK_BYTES (4)
        let want = u32::from_le_bytes(check.try_into().unwrap());
        let have = h.finish();
        if have != want {
            let c = Corruption::new(
                CorruptProblem::Checksum,
                &self.path,
                format!("index record {i} has checksum {have:08x}, recorded {want:08x}"),
            )
            .offset(at);
            return Err(R::tag(c, i).into());
        }
        Ok(Some(record))
    }

    /// The raw bytes of entries `start..start + n` (for checksums that cover them).
    pub fn bytes(&self, start: u64, n: u64) -> Option<&[u8]> {
        let from = HEADER_BYTES as u64 + start.checked_mul(R::SIZE as u64)?;
        let to = from.checked_add(n.checked_mul(R::SIZE as u64)?)?;
        (to <= self.map.len() as u64).then(|| &self.map[from as usize..to as usize])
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
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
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
            msg_crc: 0xdead_beef,
        };
        let mut writer = IndexWriter::create::<SampleEntry>(dir.path(), SAMPLES_FILE).unwrap();
        writer.push(&sample, b"history").unwrap();
        writer.push(&SampleEntry { step: 8, ..sample }, b"").unwrap();
        assert_eq!(writer.finish().unwrap(), 2);
        let index = IndexFile::<SampleEntry>::open(&dir.path().join(SAMPLES_FILE)).unwrap();
        assert_eq!(index.len(), 2);
        let cover = |bytes: &'static [u8]| {
            move |_: &SampleEntry, h: &mut checksum::Hasher| {
                h.update(bytes);
                Ok(())
            }
        };
        assert_eq!(index.get_checked(0, cover(b"history")).unwrap(), Some(sample));
        assert_eq!(index.get_checked(1, cover(b"")).unwrap().unwrap().step, 8);
        assert_eq!(index.get_checked(2, cover(b"")).unwrap(), None);
        // The checksum covers what the writer covered: other history bytes do not verify.
        let err = index.get_checked(0, cover(b"histpry")).unwrap_err();
        let FnavError::Corrupt(c) = err else { panic!("{err}") };
        assert_eq!((c.problem, c.sample, c.offset), (CorruptProblem::Checksum, Some(0), Some(HEADER_BYTES as u64)));
    }

    #[test]
    fn a_flipped_bit_in_a_record_is_caught_when_it_is_read() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let mut writer = IndexWriter::create::<FrameEntry>(dir.path(), FRAMES_FILE).unwrap();
        for k in 0..3u32 {
            writer.push(&FrameEntry { shard: 0, len: 100 + k, offset: 1000 * k as u64, crc: k }, b"").unwrap();
        }
        writer.finish().unwrap();
        let path = dir.path().join(FRAMES_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[HEADER_BYTES + FrameEntry::SIZE + 9] ^= 0x10; // frame 1's offset
        std::fs::write(&path, &bytes).unwrap();
        let index = IndexFile::<FrameEntry>::open(&path).unwrap();
        let none = |_: &FrameEntry, _: &mut checksum::Hasher| Ok(());
        assert_eq!(index.get_checked(0, none).unwrap().unwrap().len, 100);
        let FnavError::Corrupt(c) = index.get_checked(1, none).unwrap_err() else { panic!() };
        assert_eq!((c.frame, c.offset), (Some(1), Some((HEADER_BYTES + FrameEntry::SIZE) as u64)));
        assert_eq!(c.file, path);
    }

    #[test]
    fn an_index_without_checksums_is_refused_with_a_rebuild_message() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join(HISTORY_FILE);
        let mut old = MAGIC.to_vec();
        old.extend(1u32.to_le_bytes());
        old.extend(4u32.to_le_bytes());
        std::fs::write(&path, &old).unwrap();
        let err = IndexFile::<u32>::open(&path).err().unwrap();
        assert!(err.to_string().contains("rebuild"), "{err}");
        assert!(matches!(err, FnavError::Corrupt(c) if c.problem == CorruptProblem::Unverifiable));
    }

    #[test]
    fn a_record_size_mismatch_is_refused() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let writer = IndexWriter::create::<FrameEntry>(dir.path(), FRAMES_FILE).unwrap();
        writer.finish().unwrap();
        let err = IndexFile::<SampleEntry>::open(&dir.path().join(FRAMES_FILE)).err().unwrap();
        assert!(err.to_string().contains("record size"), "{err}");
    }
}
