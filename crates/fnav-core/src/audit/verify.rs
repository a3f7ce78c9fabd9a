//! `verify`: every file checksum in the manifest, every chunk CRC, the message counts per
//! channel, and every index entry resolving to a well-formed message or frame.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{IoContext, Result};
use crate::features::cache;
use crate::pixels::frame_check;
use crate::progress::Progress;
use crate::store::dataset::Dataset;
use crate::store::index::NO_FRAME;
use crate::store::manifest::{self, Manifest};
use crate::store::shard;

/// What verify found: every problem, in the order found.
#[derive(Debug, Default, serde::Serialize)]
pub struct Report {
    pub problems: Vec<String>,
    pub shards: u64,
    pub chunks: u64,
    pub messages: u64,
    pub samples: u64,
    pub frames: u64,
    pub feature_caches: u64,
}

pub fn verify(root: &Path, progress: &dyn Progress) -> Result<Report> {
    let manifest = Manifest::read(root)?;
    let mut report = Report::default();
    let index_dir = root.join("index");
    let mut index_sound = true;
    for (name, record) in &manifest.index {
        index_sound &=
            check_file(&index_dir.join(name), record.bytes, &record.crc32, &mut report.problems)? == FileState::Sound;
    }
    progress.stage("checking shards", manifest.shards.len() as u64);
    let mut shards_present = true;
    for record in &manifest.shards {
        let path = shard::shards_dir(root).join(&record.file);
        match check_file(&path, record.bytes, &record.crc32, &mut report.problems)? {
            FileState::Sound => check_mcap(&path, record, &mut report)?,
            FileState::Missing => shards_present = false,
            FileState::Damaged => {}
        }
        report.shards += 1;
        progress.advance(1);
    }
    // With a sound index, every record's own checksum names the frame or sample a damaged
    // shard's bad bytes belong to.
    if !index_sound || !shards_present {
        return Ok(report);
    }
    let dataset = Dataset::open(root)?;
    check_index(&dataset, &mut report, progress);
    for name in cache::list_caches(root)? {
        match cache::FeatureStore::open(root, &name) {
            Ok(store) => report.problems.extend(store.check()),
            Err(e) => report.problems.push(e.to_string()),
        }
        report.feature_caches += 1;
    }
    Ok(report)
}

#[derive(PartialEq, Eq)]
enum FileState {
    Sound,
    Missing,
    /// Present, but not the recorded size or checksum.
    Damaged,
}

fn check_file(path: &Path, bytes: u64, crc: &str, problems: &mut Vec<String>) -> Result<FileState> {
    if !path.exists() {
        problems.push(format!("{}: missing", path.display()));
        return Ok(FileState::Missing);
    }
    let (have_bytes, have_crc) = shard::file_crc32(path)?;
    if have_bytes != bytes {
        problems.push(format!("{}: {have_bytes} bytes, the manifest says {bytes}", path.display()));
        return Ok(FileState::Damaged);
    }
    if manifest::crc_hex(have_crc) != crc {
        problems.push(format!("{}: CRC-32 {:08x}, the manifest says {crc}", path.display(), have_crc));
        return Ok(FileState::Damaged);
    }
    Ok(FileState::Sound)
}

fn check_mcap(path: &Path, record: &manifest::ShardRecord, report: &mut Report) -> Result<()> {
    let file = std::fs::File::open(path).at(path)?;
    let map = crate::store::mapped::map_immutable(&file, path)?;
    let summary = match mcap::Summary::read(&map) {
        Ok(Some(summary)) => summary,
        Ok(None) => {
            report.problems.push(format!("{}: no MCAP summary section", path.display()));
            return Ok(());
        }
        Err(e) => {
            report.problems.push(format!("{}: unreadable MCAP summary: {e}", path.display()));
            return Ok(());
        }
    };
    report.chunks += summary.chunk_indexes.len() as u64;
    let mut counts: BTreeMap<String, u64> = BTreeMap::new();
    let options = mcap::read::Options::ValidateChunkCrcs.into();
    let stream = match mcap::MessageStream::new_with_options(&map, options) {
        Ok(s) => s,
        Err(e) => {
            report.problems.push(format!("{}: {e}", path.display()));
            return Ok(());
        }
    };
    for message in stream {
        match message {
            Ok(m) => *counts.entry(m.channel.topic.clone()).or_default() += 1,
            Err(e) => {
                report.problems.push(format!("{}: {e}", path.display()));
                return Ok(());
            }
        }
    }
    report.messages += counts.values().sum::<u64>();
    for (topic, want) in [
        (shard::FRAME_TOPIC, record.frames),
        (shard::EPISODE_TOPIC, record.episodes),
        (shard::SAMPLE_TOPIC, record.samples),
    ] {
        let have = counts.get(topic).copied().unwrap_or(0);
        if have != want {
            report.problems.push(format!("{}: {have} messages on {topic}, the manifest says {want}", path.display()));
        }
    }
    Ok(())
}

fn check_index(dataset: &Dataset, report: &mut Report, progress: &dyn Progress) {
    let n_frames = dataset.num_frames();
    progress.stage("checking index", n_frames + dataset.num_samples());
    for id in 0..n_frames {
        match dataset.frame(id) {
            Ok(bytes) => {
                if let Err(e) = frame_check::check_bytes(bytes) {
                    report.problems.push(format!("frame {id} in {}: {e}", shard_of(dataset, id)));
                }
            }
            Err(e) => report.problems.push(e.to_string()),
        }
        report.frames += 1;
        progress.advance(1);
    }
    let mut episode_ids = Vec::with_capacity(dataset.num_episodes() as usize);
    for e in 0..dataset.num_episodes() {
        match check_episode(dataset, e) {
            Ok(id) => episode_ids.push(Some(id)),
            Err(problem) => {
                report.problems.push(problem);
                episode_ids.push(None);
            }
        }
    }
    for i in 0..dataset.num_samples() {
        if let Err(problem) = check_sample(dataset, i, n_frames, &episode_ids) {
            report.problems.push(problem);
        }
        report.samples += 1;
        progress.advance(1);
    }
}

fn shard_of(dataset: &Dataset, id: u64) -> String {
    dataset.frame_entry(id).map(|e| dataset.shard_path(e.shard).display().to_string()).unwrap_or_default()
}

#[derive(serde::Deserialize)]
struct StoredEpisode {
    episode_id: String,
    frames: Vec<serde::de::IgnoredAny>,
    num_samples: u32,
}

#[derive(serde::Deserialize)]
struct StoredSample {
    episode_id: String,
    step: u32,
    history: Vec<u32>,
    next_frame: Option<u32>,
}

/// Checks episode `e`'s index entry against its stored record; returns the record's episode id.
fn check_episode(dataset: &Dataset, e: u64) -> std::result::Result<String, String> {
    let entry = dataset.episode(e).map_err(|err| err.to_string())?;
    let json = dataset.episode_json(e).map_err(|err| err.to_string())?;
    let stored: StoredEpisode =
        serde_json::from_slice(json).map_err(|err| format!("episode {e}: its record is not valid: {err}"))?;
    if stored.frames.len() as u64 != entry.num_frames as u64 || stored.num_samples != entry.num_samples {
        return Err(format!(
            "episode {e}: the index points at the record of another episode ({} frames and {} samples, the record \
             has {} and {})",
            entry.num_frames,
            entry.num_samples,
            stored.frames.len(),
            stored.num_samples
        ));
    }
    if entry.first_frame as u64 + entry.num_frames as u64 > dataset.num_frames() {
        return Err(format!("episode {e}: frames past the end of the frame index"));
    }
    Ok(stored.episode_id)
}

fn check_sample(
    dataset: &Dataset,
    i: u64,
    n_frames: u64,
    episode_ids: &[Option<String>],
) -> std::result::Result<(), String> {
    let sample = dataset.sample(i).map_err(|e| e.to_string())?;
    let entry = sample.entry;
    if entry.episode as u64 >= dataset.num_episodes() {
        return Err(format!("sample {i}: episode {} does not exist", entry.episode));
    }
    if let Some(bad) = sample.history.iter().find(|&&f| f as u64 >= n_frames) {
        return Err(format!("sample {i}: history frame {bad} is past the last frame"));
    }
    if entry.next_frame != NO_FRAME && entry.next_frame as u64 >= n_frames {
        return Err(format!("sample {i}: next frame {} is past the last frame", entry.next_frame));
    }
    let json = dataset.sample_json(i, &entry).map_err(|e| e.to_string())?;
    let stored: StoredSample =
        serde_json::from_slice(json).map_err(|e| format!("sample {i}: its record is not valid: {e}"))?;
    // The record names frames within its episode; the index, dataset-wide.
    let first = dataset.episode(entry.episode as u64).map_err(|e| e.to_string())?.first_frame;
    let history: Vec<u32> = stored.history.iter().map(|k| first + k).collect();
    let next = stored.next_frame.map_or(NO_FRAME, |k| first + k);
    let same_episode = episode_ids[entry.episode as usize].as_ref().is_none_or(|id| *id == stored.episode_id);
    if stored.step != entry.step || !same_episode || history != sample.history || next != entry.next_frame {
        return Err(format!("sample {i}: the index points at the record of another sample"));
    }
    Ok(())
}
