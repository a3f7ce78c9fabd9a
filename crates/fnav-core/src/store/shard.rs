//! The MCAP shard writer. A shard holds whole trajectories: each trajectory's frames (the
//! original encoded bytes), then for each episode over it one episode record and its per-step
//! chat samples. Chunks are uncompressed, so a frame's bytes sit verbatim at a known file offset
//! and one frame is read without touching anything else; every chunk carries its CRC.
//!
//! Messages name frames by their place in the trajectory, never by dataset-wide ids, so a shard
//! means the same wherever it sits: `merge` joins separately built parts by linking their shards
//! and renumbering only the index.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read};
use std::path::{Path, PathBuf};

use mcap::records::MessageHeader;
use serde::Serialize;

use crate::episode::FrameData;
use crate::error::{CorruptProblem, FnavError, IoContext, Result};
use crate::store::atomic::TempFile;
use crate::store::checksum;

pub const EPISODE_TOPIC: &str = "/fnav/episodes";
pub const SAMPLE_TOPIC: &str = "/fnav/samples";
pub const FRAME_TOPIC: &str = "/fnav/frames";
pub const FRAME_ENCODING: &str = "fnav.encoded-image";
pub const PROFILE: &str = "fnav";
pub const LIBRARY: &str = concat!("fnav-core ", env!("CARGO_PKG_VERSION"));
/// Target uncompressed chunk size. Chunks are not compressed, so this only sets the CRC
/// granularity that `verify` and MCAP readers check.
pub const CHUNK_BYTES: u64 = 4 << 20;

const EPISODE_SCHEMA: &str = r#"{"type":"object","title":"fnav.Episode","properties":{"episode_id":{"type":"string"},"source":{"type":"string"},"instruction":{"type":"string"},"actions":{"type":"array","items":{"type":"integer"}},"frames":{"type":"array","items":{"type":"string"},"description":"the trajectory's frame files, in the order of the /fnav/frames messages written just before this record"},"num_samples":{"type":"integer"},"scene_id":{"type":["string","null"]},"trajectory_id":{"type":["string","null"]},"extra":{"type":"object"}}}"#;
const SAMPLE_SCHEMA: &str = r#"{"type":"object","title":"fnav.ChatSample","properties":{"id":{"type":"string"},"images":{"type":"array","items":{"type":"string"}},"conversations":{"type":"array","items":{"type":"object","properties":{"from":{"type":"string"},"value":{"type":"string"}}}},"episode_id":{"type":"string"},"step":{"type":"integer"},"action":{"type":"integer"},"prev_action":{"type":"integer"},"history":{"type":"array","items":{"type":"integer"},"description":"indexes into the episode's frames, the current frame last"},"next_frame":{"type":["integer","null"],"description":"index into the episode's frames of the frame after this step"}}}"#;

#[derive(Debug, Serialize)]
pub struct Turn<'a> {
    pub from: &'a str,
    pub value: &'a str,
}

/// A per-step chat sample, with the released field names first.
#[derive(Debug, Serialize)]
pub struct SampleMessage<'a> {
    pub id: &'a str,
    pub images: Vec<&'a str>,
    pub conversations: [Turn<'a>; 2],
    pub episode_id: &'a str,
    pub step: u32,
    pub action: u8,
    pub prev_action: i8,
    /// Indexes into the episode's trajectory frames, the current frame last.
    pub history: &'a [u32],
    pub next_frame: Option<u32>,
}

#[derive(Debug, Serialize)]
pub struct EpisodeMessage<'a> {
    pub episode_id: &'a str,
    pub source: &'a str,
    pub instruction: &'a str,
    pub actions: &'a [u8],
    pub frames: Vec<&'a str>,
    pub num_samples: u32,
    pub scene_id: Option<&'a str>,
    pub trajectory_id: Option<&'a str>,
    pub extra: &'a crate::episode::Extra,
}

/// Where a message's payload sits in a shard file, and its checksum.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Span {
    pub offset: u64,
    pub len: u32,
    pub crc: u32,
}

/// One message to write, in order, with its MCAP sequence number: a frame's index in its
/// trajectory, an episode's index among the trajectory's episodes, a sample's step. Frames name
/// their file; text is already serialised.
pub enum ShardItem {
    Frame { index: u32, data: FrameData },
    Episode { index: u32, json: Vec<u8> },
    Sample { step: u32, json: Vec<u8> },
}

/// The channel a message was written to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Frame,
    Episode,
    Sample,
}

/// What a written shard holds, with every message's span in write order (17 bytes a message:
/// a shard of tiny frames holds about a million).
#[derive(Debug, Default)]
pub struct WrittenShard {
    pub file: String,
    pub bytes: u64,
    pub crc32: u32,
    spans: Vec<Span>,
    kinds: Vec<Kind>,
    pub frame_bytes: u64,
    pub text_bytes: u64,
    pub chunks: u64,
}

impl WrittenShard {
    /// The spans of one channel's messages, in write order.
    pub fn spans(&self, kind: Kind) -> impl Iterator<Item = &Span> {
        self.spans.iter().zip(&self.kinds).filter(move |(_, k)| **k == kind).map(|(s, _)| s)
    }

    pub fn count(&self, kind: Kind) -> u64 {
        self.kinds.iter().filter(|k| **k == kind).count() as u64
    }
}

struct Channels {
    episodes: u16,
    samples: u16,
    frames: u16,
}

fn mcap_error(path: &Path, e: mcap::McapError) -> FnavError {
    match e {
        mcap::McapError::Io(source) => FnavError::io(path, source),
        other => FnavError::corrupt(CorruptProblem::Format, path, format!("MCAP: {other}")),
    }
}

/// Writes `items` to `dir/file` through a temporary file and a rename. `messages` is how many
/// items there are (to size the span list once; a shard of tiny frames holds a million). An item
/// that is an error (a failed read upstream, a stop) ends the shard: the error is returned and the
/// temporary file removed, as on a failed write.
pub fn write_shard(
    dir: &Path,
    file: &str,
    messages: usize,
    items: impl IntoIterator<Item = Result<ShardItem>>,
) -> Result<WrittenShard> {
    let temp = TempFile::for_path(dir.join(file));
    let tmp_path = temp.tmp().to_path_buf();
    let handle = temp.create()?;
    let mut writer = mcap::WriteOptions::new()
        .compression(None)
        .chunk_size(Some(CHUNK_BYTES))
        // The manifest's whole-file CRC covers the data section; chunk CRCs stay on.
        .calculate_data_section_crc(false)
        .profile(PROFILE)
        .library(LIBRARY)
        .create(BufWriter::with_capacity(1 << 20, handle))
        .map_err(|e| mcap_error(&tmp_path, e))?;
    let channels = add_channels(&mut writer).map_err(|e| mcap_error(&tmp_path, e))?;

    let mut frame_buf = Vec::new();
    let mut shard = WrittenShard {
        file: file.to_string(),
        spans: Vec::with_capacity(messages),
        kinds: Vec::with_capacity(messages),
        ..Default::default()
    };
    // log_time counts messages in write order, so log-time order is file order.
    for (log_time, item) in (0u64..).zip(items) {
        let item = item?;
        let (kind, channel_id, sequence, data): (Kind, u16, u32, &[u8]) = match &item {
            ShardItem::Frame { index, data: FrameData::File(path) } => {
                frame_buf.clear();
                File::open(path).and_then(|mut f| f.read_to_end(&mut frame_buf)).at(path)?;
                shard.frame_bytes += frame_buf.len() as u64;
                (Kind::Frame, channels.frames, *index, &frame_buf[..])
            }
            ShardItem::Frame { index, data: FrameData::Bytes(bytes) } => {
                shard.frame_bytes += bytes.len() as u64;
                (Kind::Frame, channels.frames, *index, &bytes[..])
            }
            ShardItem::Episode { index, json } => {
                shard.text_bytes += json.len() as u64;
                (Kind::Episode, channels.episodes, *index, json)
            }
            ShardItem::Sample { step, json } => {
                shard.text_bytes += json.len() as u64;
                (Kind::Sample, channels.samples, *step, json)
            }
        };
        let header = MessageHeader { channel_id, sequence, log_time, publish_time: log_time };
        writer.write_to_known_channel(&header, data).map_err(|e| mcap_error(&tmp_path, e))?;
        // The offset is filled in from the file's message indexes once it is finished.
        shard.spans.push(Span { offset: u64::MAX, len: data.len() as u32, crc: checksum::of(data) });
        shard.kinds.push(kind);
    }
    let summary = writer.finish().map_err(|e| mcap_error(&tmp_path, e))?;
    let mut inner = writer.into_inner();
    std::io::Write::flush(&mut inner).at(&tmp_path)?;
    let handle = inner.into_inner().map_err(|e| FnavError::io(&tmp_path, e.into_error()))?;
    handle.sync_all().at(&tmp_path)?;
    drop(handle);

    fill_payload_offsets(&tmp_path, &summary, &mut shard.spans)?;
    shard.chunks = summary.chunk_indexes.len() as u64;
    let (bytes, crc32) = file_crc32(&tmp_path)?;
    shard.bytes = bytes;
    shard.crc32 = crc32;
    temp.commit()?;
    Ok(shard)
}

fn add_channels<W: std::io::Write + std::io::Seek>(writer: &mut mcap::Writer<W>) -> mcap::McapResult<Channels> {
    let episode_schema = writer.add_schema("fnav.Episode", "jsonschema", EPISODE_SCHEMA.as_bytes())?;
    let sample_schema = writer.add_schema("fnav.ChatSample", "jsonschema", SAMPLE_SCHEMA.as_bytes())?;
    let episodes = writer.add_channel(episode_schema, EPISODE_TOPIC, "json", &BTreeMap::new())?;
    let samples = writer.add_channel(sample_schema, SAMPLE_TOPIC, "json", &BTreeMap::new())?;
    let frame_meta = BTreeMap::from([(
        "content".to_string(),
        "the frame file's original bytes (JPEG or PNG); sequence = the frame's index in its trajectory".to_string(),
    )]);
    let frames = writer.add_channel(0, FRAME_TOPIC, FRAME_ENCODING, &frame_meta)?;
    Ok(Channels { episodes, samples, frames })
}

/// Fills in the file offset of every message payload (`spans` is indexed by log time = write
/// order). Read from the file's own message indexes, one small region after each chunk, with
/// positioned reads (a mapping would keep what it touched resident); valid because chunks are
/// uncompressed.
fn fill_payload_offsets(path: &Path, summary: &mcap::Summary, offsets: &mut [Span]) -> Result<()> {
    use std::os::unix::fs::FileExt;
    let file = File::open(path).at(path)?;
    let mut region = Vec::new();
    for chunk in &summary.chunk_indexes {
        if !chunk.compression.is_empty() {
            return Err(FnavError::corrupt(CorruptProblem::Format, path, "unexpected compressed chunk"));
        }
        let records_start = chunk.chunk_start_offset + CHUNK_HEADER_BYTES;
        let base = chunk.chunk_start_offset + chunk.chunk_length;
        region.resize(chunk.message_index_length as usize, 0);
        file.read_exact_at(&mut region, base).at(path)?;
        for &at in chunk.message_index_offsets.values() {
            let start = at.checked_sub(base).filter(|&o| o < region.len() as u64);
            let bad_index =
                || FnavError::corrupt(CorruptProblem::Format, path, "a message index lies outside its region");
            let mut reader = mcap::read::LinearReader::sans_magic(&region[start.ok_or_else(bad_index)? as usize..]);
            let index = match reader.next() {
                Some(Ok(mcap::records::Record::MessageIndex(index))) => index,
                Some(Err(e)) => return Err(mcap_error(path, e)),
                _ => return Err(bad_index()),
            };
            for entry in index.records {
                let slot = offsets.get_mut(entry.log_time as usize).ok_or_else(|| {
                    FnavError::corrupt(
                        CorruptProblem::Format,
                        path,
                        format!("message index names log time {}", entry.log_time),
                    )
                })?;
                slot.offset = records_start + entry.offset + RECORD_PREFIX + MESSAGE_HEADER_BYTES;
            }
        }
    }
    if let Some(missing) = offsets.iter().position(|s| s.offset == u64::MAX) {
        return Err(FnavError::corrupt(
            CorruptProblem::Format,
            path,
            format!("message {missing} is missing from the message indexes"),
        ));
    }
    Ok(())
}

/// Opcode + record length.
const RECORD_PREFIX: u64 = 1 + 8;
/// Channel id, sequence, log time, publish time.
const MESSAGE_HEADER_BYTES: u64 = 2 + 4 + 8 + 8;
/// Record prefix, start/end time, uncompressed size, CRC, empty compression string, records length.
const CHUNK_HEADER_BYTES: u64 = RECORD_PREFIX + 8 + 8 + 8 + 4 + 4 + 8;

/// The size and CRC-32 (IEEE) of a whole file.
pub fn file_crc32(path: &Path) -> Result<(u64, u32)> {
    let mut file = File::open(path).at(path)?;
    let mut hasher = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut total = 0u64;
    loop {
        let n = file.read(&mut buf).at(path)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        total += n as u64;
    }
    Ok((total, hasher.finalize()))
}

pub fn shard_file_name(index: usize) -> String {
    format!("shard-{index:05}.mcap")
}

pub fn shards_dir(root: &Path) -> PathBuf {
    root.join("shards")
}
