//! One scan of a ROS 2 MCAP bag: its channels, the messages of the topics a navigation episode
//! needs, and where each camera frame sits, so a second pass fetches only the chosen frames.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use mcap::records::Record;

use crate::error::{FnavError, InputProblem, Location, Result};

/// A channel and the name of its schema (empty when it has none).
#[derive(Debug, Clone)]
pub struct Channel {
    pub topic: String,
    pub schema: String,
    pub encoding: String,
}

/// One message, as a scan keeps it: its log time, its place in the file, its bytes when kept.
#[derive(Debug, Clone)]
pub struct Message {
    pub log_time: u64,
    /// Its position among all the file's messages (the second pass finds it by this).
    pub ordinal: u64,
    pub data: Option<Vec<u8>>,
    /// The header stamp (ns), for the channels the scan was asked to stamp.
    pub stamp: Option<std::result::Result<i64, String>>,
}

/// A bag as the first pass saw it.
#[derive(Debug, Default)]
pub struct Scan {
    pub channels: BTreeMap<u16, Channel>,
    /// Per channel, in file order. Bytes are kept for the channels `keep` asked for.
    pub messages: HashMap<u16, Vec<Message>>,
    /// `Metadata` records: name → key → value.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// The number of messages in each chunk, in file order.
    chunk_messages: Vec<u64>,
}

/// Reads every record of `bytes` (the mapped file), chunks decompressed and their CRCs checked,
/// and returns how many messages each chunk held. `skip_chunk(k)` gives the message count of a
/// chunk (0-based) to leave closed, so the ordinals after it stay right.
/// The largest chunk (uncompressed) a recording may hold: 1 GiB.
const MAX_CHUNK_BYTES: u64 = 1 << 30;

fn walk(
    file: &Path,
    bytes: &[u8],
    mut skip_chunk: impl FnMut(usize) -> Option<u64>,
    mut visit: impl FnMut(Record, u64) -> Result<()>,
) -> Result<Vec<u64>> {
    let bad = |message: String| FnavError::input(InputProblem::BadRecording, Location::file(file), message);
    let mut ordinal = 0u64;
    let mut chunk_messages = Vec::new();
    let reader = mcap::read::LinearReader::new(bytes).map_err(|e| bad(format!("not an MCAP file: {e}")))?;
    for record in reader {
        let record = record.map_err(|e| bad(format!("unreadable record after {ordinal} messages: {e}")))?;
        match record {
            Record::Chunk { header, data } => {
                let k = chunk_messages.len();
                if let Some(count) = skip_chunk(k) {
                    ordinal += count;
                    chunk_messages.push(count);
                    continue;
                }
                let start = ordinal;
                let where_ = || chunk_label(bytes, k, &header);
                // The reader allocates what the header declares before decompressing: a damaged
                // size would abort the process (writers make chunks of ~1-64 MiB).
                if header.uncompressed_size > MAX_CHUNK_BYTES {
                    return Err(bad(format!(
                        "{}: declares {} bytes uncompressed, more than the {MAX_CHUNK_BYTES} a chunk may hold; the \
                         chunk header is corrupt",
                        where_(),
                        header.uncompressed_size
                    )));
                }
                // Decompressed and checked against its CRC before any record in it is parsed: a
                // record length inside a damaged chunk would otherwise be allocated as read.
                let decompressed = decompress_chunk(&header, &data).map_err(|e| bad(format!("{}: {e}", where_())))?;
                for record in mcap::read::LinearReader::sans_magic(&decompressed) {
                    let record = record.map_err(|e| bad(format!("{}: {e}", where_())))?;
                    let is_message = matches!(record, Record::Message { .. });
                    visit(record, ordinal)?;
                    ordinal += is_message as u64;
                }
                chunk_messages.push(ordinal - start);
            }
            record => {
                let is_message = matches!(record, Record::Message { .. });
                visit(record, ordinal)?;
                ordinal += is_message as u64;
            }
        }
    }
    Ok(chunk_messages)
}

/// A chunk's records, decompressed (zstd, lz4 or none) to exactly the size its header declares
/// and checked against its CRC (when the writer recorded one).
fn decompress_chunk(header: &mcap::records::ChunkHeader, data: &[u8]) -> std::result::Result<Vec<u8>, String> {
    use std::io::Read;

    let size = header.uncompressed_size; // bounded by MAX_CHUNK_BYTES before this
    let mut out = Vec::with_capacity(size as usize);
    let read = |reader: &mut dyn Read, out: &mut Vec<u8>| reader.take(size + 1).read_to_end(out).map(|_| ());
    match header.compression.as_str() {
        "" => out.extend_from_slice(data),
        "zstd" => zstd::stream::read::Decoder::new(data)
            .and_then(|mut decoder| read(&mut decoder, &mut out))
            .map_err(|e| format!("zstd: {e}"))?,
        "lz4" => lz4::Decoder::new(data)
            .and_then(|mut decoder| read(&mut decoder, &mut out))
            .map_err(|e| format!("lz4: {e}"))?,
        other => return Err(format!("compression `{other}` is not zstd, lz4 or none")),
    }
    if out.len() as u64 != size {
        return Err(format!("decompresses to {} bytes, but its header says {size}; the chunk is corrupt", out.len()));
    }
    let computed = crc32fast::hash(&out);
    if header.uncompressed_crc != 0 && computed != header.uncompressed_crc {
        return Err(format!(
            "CRC mismatch (recorded {:08x}, computed {computed:08x}); the chunk is corrupt",
            header.uncompressed_crc
        ));
    }
    Ok(out)
}

/// "chunk 3 (bytes 1234..5678, messages 1.200-2.400 s)": the chunk's place, from the summary's
/// chunk index when the file has one.
fn chunk_label(bytes: &[u8], k: usize, header: &mcap::records::ChunkHeader) -> String {
    let offset = mcap::read::Summary::read(bytes)
        .ok()
        .flatten()
        .and_then(|s| s.chunk_indexes.get(k).map(|c| (c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)));
    let span = |ns: u64| ns as f64 / 1e9;
    let place = offset.map(|(a, b)| format!(" at bytes {a}..{b}")).unwrap_or_default();
    format!(
        "chunk {k}{place} (log times {:.3}-{:.3} s, {} compression)",
        span(header.message_start_time),
        span(header.message_end_time),
        if header.compression.is_empty() { "no" } else { &header.compression }
    )
}

impl Scan {
    /// Reads the whole bag; keeps the bytes of messages on channels whose schema `keep` accepts,
    /// and only the header stamp of those `stamp` accepts (camera frames: large, fetched later).
    pub fn read(file: &Path, bytes: &[u8], keep: impl Fn(&str) -> bool, stamp: impl Fn(&str) -> bool) -> Result<Scan> {
        let mut scan = Scan::default();
        let mut schemas: HashMap<u16, String> = HashMap::new();
        let mut kept: HashMap<u16, (bool, bool)> = HashMap::new();
        let chunk_messages = walk(
            file,
            bytes,
            |_| None,
            |record, ordinal| {
                match record {
                    Record::Schema { header, .. } => {
                        schemas.insert(header.id, header.name.clone());
                    }
                    Record::Channel(channel) => {
                        let schema = schemas.get(&channel.schema_id).cloned().unwrap_or_default();
                        kept.insert(channel.id, (keep(&schema), stamp(&schema)));
                        scan.channels.insert(
                            channel.id,
                            Channel { topic: channel.topic, schema, encoding: channel.message_encoding },
                        );
                    }
                    Record::Message { header, data } => {
                        let (keep_bytes, stamped) = kept.get(&header.channel_id).copied().unwrap_or_default();
                        scan.messages.entry(header.channel_id).or_default().push(Message {
                            log_time: header.log_time,
                            ordinal,
                            stamp: stamped.then(|| super::cdr::header_stamp_of(&data)),
                            data: keep_bytes.then(|| data.into_owned()),
                        });
                    }
                    Record::Metadata(metadata) => {
                        scan.metadata.insert(metadata.name, metadata.metadata.into_iter().collect());
                    }
                    _ => {}
                }
                Ok(())
            },
        )?;
        // A record whose opcode was damaged is skipped (MCAP readers must skip unknown records),
        // and with it a whole chunk's messages: the summary's count, when the writer left one, tells.
        let read: u64 = scan.messages.values().map(|m| m.len() as u64).sum();
        if let Some(stats) = mcap::read::Summary::read(bytes).ok().flatten().and_then(|s| s.stats) {
            if stats.message_count != read {
                return Err(FnavError::input(
                    InputProblem::BadRecording,
                    Location::file(file),
                    format!(
                        "the recording's statistics count {} messages but {read} were read: records are damaged \
                         or missing",
                        stats.message_count
                    ),
                ));
            }
        }
        scan.chunk_messages = chunk_messages;
        Ok(scan)
    }

    /// The bytes of the messages at `ordinals`, opening only the chunks that hold them.
    pub fn fetch(&self, file: &Path, bytes: &[u8], ordinals: &[u64]) -> Result<HashMap<u64, Vec<u8>>> {
        let mut wanted: Vec<u64> = ordinals.to_vec();
        wanted.sort_unstable();
        wanted.dedup();
        let mut starts = Vec::with_capacity(self.chunk_messages.len());
        let mut first = 0u64;
        for &count in &self.chunk_messages {
            starts.push(first);
            first += count;
        }
        let holds_wanted = |k: usize| {
            let (a, b) = (starts[k], starts[k] + self.chunk_messages[k]);
            let at = wanted.partition_point(|&o| o < a);
            at < wanted.len() && wanted[at] < b
        };
        let mut out = HashMap::new();
        walk(
            file,
            bytes,
            |k| (!holds_wanted(k)).then(|| self.chunk_messages[k]),
            |record, ordinal| {
                if let Record::Message { data, .. } = record {
                    if wanted.binary_search(&ordinal).is_ok() {
                        out.insert(ordinal, data.into_owned());
                    }
                }
                Ok(())
            },
        )?;
        Ok(out)
    }

    /// The topics of channels whose schema is one of `schemas`, sorted and without repeats.
    pub fn topics_with(&self, schemas: &[&str]) -> Vec<&str> {
        let mut topics: Vec<&str> =
            self.channels.values().filter(|c| schemas.contains(&c.schema.as_str())).map(|c| c.topic.as_str()).collect();
        topics.sort_unstable();
        topics.dedup();
        topics
    }

    /// Every topic with its schema, for error messages.
    pub fn describe_topics(&self) -> String {
        let mut all: Vec<String> = self.channels.values().map(|c| format!("{} ({})", c.topic, c.schema)).collect();
        all.sort();
        all.dedup();
        if all.is_empty() {
            "the file has no channels".into()
        } else {
            format!("its topics: {}", all.join(", "))
        }
    }

    /// The channels of `topic` with their messages, in file order.
    pub fn channels_of(&self, topic: &str) -> Vec<(&Channel, &[Message])> {
        self.channels
            .iter()
            .filter(|(_, c)| c.topic == topic)
            .map(|(id, c)| (c, self.messages.get(id).map(Vec::as_slice).unwrap_or(&[])))
            .collect()
    }
}
