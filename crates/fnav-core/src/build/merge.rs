//! `merge`: joins the parts of a partitioned build (`build-shards --part i/N`) into the dataset
//! one build of all the inputs would have made: the same samples in the same order with the same
//! frames and records. Shards are hard-linked (or copied) under their new names, never rewritten:
//! their messages name frames within trajectories, so only the index is renumbered.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::output::{check_output, Output, REMOVED};
use crate::error::{FnavError, IoContext, Result};
use crate::progress::{check_stop, Progress, NOTHING_WRITTEN};
use crate::store::atomic::TempFile;
use crate::store::dataset::Dataset;
use crate::store::index::{self, EpisodeEntry, FrameEntry, IndexWriter, SampleEntry, NO_FRAME};
use crate::store::manifest::PartRecord;
use crate::store::manifest::{self, Counts, FileRecord, Manifest, ShardRecord};
use crate::store::shard;

/// How a part's shard files reach the merged dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ShardTransfer {
    /// A hard link: no bytes copied; the parts can be deleted afterwards. Same file system only.
    #[default]
    Link,
    /// A full copy, for a merged dataset on another file system.
    Copy,
}

impl ShardTransfer {
    pub const CHOICES: [&str; 2] = ["link", "copy"];

    pub fn parse(text: &str) -> Result<Self> {
        match text {
            "link" => Ok(ShardTransfer::Link),
            "copy" => Ok(ShardTransfer::Copy),
            other => Err(FnavError::option("shards", format!("takes `link` or `copy`, not `{other}`"))),
        }
    }
}

#[derive(Debug, Clone)]
pub struct MergeOptions {
    /// The part datasets, in any order (they are joined in part order).
    pub parts: Vec<PathBuf>,
    pub out: PathBuf,
    pub transfer: ShardTransfer,
    pub overwrite: bool,
}

struct Part {
    path: PathBuf,
    record: PartRecord,
    dataset: Dataset,
}

/// A stop asked of `progress` ([`FnavError::Interrupted`]) removes what the merge had written.
pub fn merge(opts: &MergeOptions, progress: &dyn Progress) -> Result<Manifest> {
    refuse_overlap(&opts.out, &opts.parts)?;
    check_output(&opts.out, opts.overwrite)?;
    let parts = open_parts(&opts.parts)?;
    let first = parts[0].dataset.manifest();
    let (mut frames, mut samples) = (0u64, 0u64);
    for part in &parts {
        frames += part.dataset.num_frames();
        samples += part.dataset.num_samples();
    }
    if frames > u32::MAX as u64 || samples > u32::MAX as u64 {
        return Err(FnavError::option("parts", "more than 2^32 frames or samples in one dataset"));
    }

    let total_shards: u64 = parts.iter().map(|p| p.dataset.manifest().shards.len() as u64).sum();
    // Every part's shards are read once against their checksums before the output is touched:
    // a link carries damage along silently, and a refusal half-way would leave a broken output.
    progress.stage("checking the parts' shards", total_shards);
    for part in &parts {
        for record in &part.dataset.manifest().shards {
            check_stop(progress, || format!("while checking the parts' shards; {NOTHING_WRITTEN}"))?;
            check_part_shard(part, record)?;
            progress.advance(1);
        }
    }

    // The output: complete, or (an error, a full disk, a stop) removed; the parts are only read.
    let output = Output::prepare(&opts.out)?;
    progress.stage("linking shards", total_shards);
    let shard_dir = shard::shards_dir(&opts.out);
    let mut shard_records = Vec::with_capacity(total_shards as usize);
    for part in &parts {
        for record in &part.dataset.manifest().shards {
            check_stop(progress, || {
                format!("while linking shards ({} of {total_shards} done; {REMOVED})", shard_records.len())
            })?;
            let file = shard::shard_file_name(shard_records.len());
            transfer(&shard::shards_dir(&part.path).join(&record.file), &shard_dir.join(&file), opts.transfer)?;
            shard_records.push(ShardRecord { file, ..record.clone() });
            progress.advance(1);
        }
    }

    progress.stage("writing index", samples);
    let index_files = write_index(&opts.out.join("index"), &parts, progress)?;

    // Every part reports what it wrote and skipped; what reading found, part 0 alone.
    let mut sources = first.sources.clone();
    for total in &mut sources {
        (total.episodes, total.skipped, total.filtered) = (0, 0, 0);
    }
    let mut counts = Counts::default();
    let mut skipped = Vec::new();
    for part in &parts {
        let m = part.dataset.manifest();
        for (total, s) in sources.iter_mut().zip(&m.sources) {
            total.episodes += s.episodes;
            total.skipped += s.skipped;
            total.filtered += s.filtered;
        }
        let c = &m.counts;
        counts.episodes += c.episodes;
        counts.trajectories += c.trajectories;
        counts.samples += c.samples;
        counts.frames += c.frames;
        counts.frame_bytes += c.frame_bytes;
        counts.text_bytes += c.text_bytes;
        counts.skipped += c.skipped;
        skipped.extend(m.skipped.iter().cloned());
    }
    counts.shards = shard_records.len() as u64;
    let manifest = Manifest {
        format: manifest::FORMAT.to_string(),
        version: manifest::FORMAT_VERSION,
        dataset_id: manifest::dataset_id(&shard_records, &index_files),
        options: first.options.clone(),
        sources,
        counts,
        channels: first.channels.clone(),
        shards: shard_records,
        index: index_files,
        skipped,
        part: None,
    };
    manifest.write(&opts.out)?;
    output.finished();
    Ok(manifest)
}

/// Opens every part and checks that together they are all the parts of one build, once each;
/// returns them in part order.
fn open_parts(paths: &[PathBuf]) -> Result<Vec<Part>> {
    if paths.is_empty() {
        return Err(FnavError::option("parts", "no part given"));
    }
    let mut parts = Vec::with_capacity(paths.len());
    for path in paths {
        let dataset = Dataset::open(path)?;
        let Some(record) = dataset.manifest().part.clone() else {
            return Err(FnavError::option(
                "parts",
                format!("{} is a whole dataset, not a part (it was built without --part)", path.display()),
            ));
        };
        parts.push(Part { path: path.clone(), record, dataset });
    }
    parts.sort_by_key(|p| p.record.index);
    let count = parts[0].record.count;
    let mismatch = |part: &Part, what: &str| {
        FnavError::option(
            "parts",
            format!(
                "{} (part {}/{}) {what} than {} (part {}/{}); merge the parts of one build",
                part.path.display(),
                part.record.index,
                part.record.count,
                parts[0].path.display(),
                parts[0].record.index,
                count
            ),
        )
    };
    let reference = parts[0].dataset.manifest();
    for part in &parts {
        let m = part.dataset.manifest();
        if part.record.count != count {
            return Err(mismatch(part, "counts a different number of parts"));
        }
        if part.record.plan != parts[0].record.plan {
            return Err(mismatch(part, "was built from other inputs"));
        }
        if m.options != reference.options {
            return Err(mismatch(part, "was built with other options"));
        }
        let same_sources = m.sources.len() == reference.sources.len()
            && m.sources.iter().zip(&reference.sources).all(|(a, b)| {
                (&a.name, &a.kind, &a.path, &a.prefix, &a.options) == (&b.name, &b.kind, &b.path, &b.prefix, &b.options)
            });
        if !same_sources {
            return Err(mismatch(part, "was built from other sources"));
        }
    }
    for pair in parts.windows(2) {
        if pair[0].record.index == pair[1].record.index {
            return Err(FnavError::option(
                "parts",
                format!(
                    "part {}/{count} is given twice ({} and {})",
                    pair[0].record.index,
                    pair[0].path.display(),
                    pair[1].path.display()
                ),
            ));
        }
    }
    let present: Vec<u32> = parts.iter().map(|p| p.record.index).collect();
    let missing: Vec<String> = (0..count).filter(|i| !present.contains(i)).map(|i| format!("{i}/{count}")).collect();
    if !missing.is_empty() {
        return Err(FnavError::option(
            "parts",
            format!("part {} missing: {} of {count} parts given", missing.join(", "), parts.len()),
        ));
    }
    // Same inputs, same count: the runs join unless a part's manifest was edited.
    for pair in parts.windows(2) {
        let [start, len] = pair[0].record.trajectories;
        if pair[1].record.trajectories[0] != start + len {
            return Err(FnavError::option(
                "parts",
                format!(
                    "{} holds trajectories from {}, but {} ends at {}",
                    pair[1].path.display(),
                    pair[1].record.trajectories[0],
                    pair[0].path.display(),
                    start + len
                ),
            ));
        }
    }
    Ok(parts)
}

/// Refuses an output that is a part, lies inside one or holds one: clearing it for the merged
/// dataset would delete a part before (or while) it is read.
fn refuse_overlap(out: &Path, parts: &[PathBuf]) -> Result<()> {
    let out_resolved = resolved(out);
    for part in parts {
        let part_resolved = resolved(part);
        let relation = if out_resolved == part_resolved {
            "is the part"
        } else if out_resolved.starts_with(&part_resolved) {
            "lies inside the part"
        } else if part_resolved.starts_with(&out_resolved) {
            "holds the part"
        } else {
            continue;
        };
        return Err(FnavError::option(
            "out",
            format!(
                "{} {relation} {}: merging there would delete the part; choose an output apart from every part",
                out.display(),
                part.display()
            ),
        ));
    }
    Ok(())
}

/// `path` with its longest existing ancestor resolved (symbolic links, `..`) and the rest
/// normalised as written (it holds no links yet): comparable whether or not the path exists.
fn resolved(path: &Path) -> PathBuf {
    use std::path::Component;

    let absolute = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let components: Vec<Component> = absolute.components().collect();
    for split in (1..=components.len()).rev() {
        let head: PathBuf = components[..split].iter().collect();
        if let Ok(mut real) = head.canonicalize() {
            for component in &components[split..] {
                match component {
                    Component::ParentDir => {
                        real.pop();
                    }
                    Component::Normal(name) => real.push(name),
                    _ => {}
                }
            }
            return real;
        }
    }
    absolute
}

/// A part's shard as its manifest recorded it: size and CRC-32, naming the part when not.
fn check_part_shard(part: &Part, record: &ShardRecord) -> Result<()> {
    use crate::error::CorruptProblem;

    let path = shard::shards_dir(&part.path).join(&record.file);
    let (bytes, crc) = shard::file_crc32(&path)?;
    let whose = format!("part {}/{} ({})", part.record.index, part.record.count, part.path.display());
    if bytes != record.bytes {
        let problem = if bytes < record.bytes { CorruptProblem::Truncated } else { CorruptProblem::Mismatch };
        return Err(FnavError::corrupt(
            problem,
            &path,
            format!("{bytes} bytes, the manifest of {whose} says {}; rebuild that part", record.bytes),
        ));
    }
    if manifest::crc_hex(crc) != record.crc32 {
        return Err(FnavError::corrupt(
            CorruptProblem::Checksum,
            &path,
            format!("CRC-32 {crc:08x}, the manifest of {whose} says {}; rebuild that part", record.crc32),
        ));
    }
    Ok(())
}

fn transfer(from: &Path, to: &Path, how: ShardTransfer) -> Result<()> {
    match how {
        ShardTransfer::Link => std::fs::hard_link(from, to).map_err(|e| {
            if e.kind() == std::io::ErrorKind::CrossesDevices {
                FnavError::option(
                    "shards",
                    format!(
                        "cannot hard-link {} into {}: another file system; merge there, or copy (--shards copy)",
                        from.display(),
                        to.display()
                    ),
                )
            } else {
                FnavError::io(to, e)
            }
        }),
        ShardTransfer::Copy => {
            let temp = TempFile::for_path(to);
            std::fs::copy(from, temp.tmp()).and_then(|_| std::fs::File::open(temp.tmp())?.sync_all()).at(temp.tmp())?;
            temp.commit()
        }
    }
}

/// The parts' index files one after another, each record renumbered by what the parts before it
/// hold and checked against its own checksum as it is read.
fn write_index(dir: &Path, parts: &[Part], progress: &dyn Progress) -> Result<BTreeMap<String, FileRecord>> {
    let mut frames = IndexWriter::create::<FrameEntry>(dir, index::FRAMES_FILE)?;
    let mut episodes = IndexWriter::create::<EpisodeEntry>(dir, index::EPISODES_FILE)?;
    let mut samples = IndexWriter::create::<SampleEntry>(dir, index::SAMPLES_FILE)?;
    let mut history = IndexWriter::create::<u32>(dir, index::HISTORY_FILE)?;
    let (mut shard_base, mut frame_base, mut episode_base, mut sample_base) = (0u32, 0u32, 0u32, 0u32);
    let mut history_len = 0u64;
    let mut ids_bytes = Vec::new();
    for part in parts {
        check_stop(progress, || format!("while writing the index ({REMOVED})"))?;
        let ds = &part.dataset;
        for id in 0..ds.num_frames() {
            let mut entry = ds.frame_entry(id)?;
            entry.shard += shard_base;
            frames.push(&entry, &[])?;
        }
        for e in 0..ds.num_episodes() {
            let mut entry = ds.episode(e)?;
            entry.shard += shard_base;
            entry.first_frame += frame_base;
            entry.first_sample += sample_base;
            episodes.push(&entry, &[])?;
        }
        for i in 0..ds.num_samples() {
            let sample = ds.sample(i)?;
            let mut entry = sample.entry;
            entry.episode += episode_base;
            entry.shard += shard_base;
            if entry.next_frame != NO_FRAME {
                entry.next_frame += frame_base;
            }
            entry.history_start = history_len;
            history_len += sample.history.len() as u64;
            ids_bytes.clear();
            for id in &sample.history {
                let id = id + frame_base;
                ids_bytes.extend(id.to_le_bytes());
                history.push(&id, &[])?;
            }
            samples.push(&entry, &ids_bytes)?;
            progress.advance(1);
        }
        shard_base += ds.manifest().shards.len() as u32;
        frame_base += ds.num_frames() as u32;
        episode_base += ds.num_episodes() as u32;
        sample_base += ds.num_samples() as u32;
    }
    index::finish_files(dir, [frames, episodes, samples, history])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_output_that_is_holds_or_lies_in_a_part_is_refused_however_spelled() {
        let root = crate::readers::spill::ScratchDir::create().unwrap();
        let part = root.path().join("parts/0");
        std::fs::create_dir_all(&part).unwrap();
        let other = root.path().join("parts/1");
        for out in [
            part.clone(),
            part.join("merged"),
            root.path().join("parts"),
            root.path().join("parts/missing/../0"),
            root.path().join("parts/./0/new/deeper"),
        ] {
            let refused = refuse_overlap(&out, &[other.clone(), part.clone()]).unwrap_err();
            assert!(refused.to_string().contains("would delete the part"), "{out:?}: {refused}");
        }
        #[cfg(unix)]
        {
            let link = root.path().join("link");
            std::os::unix::fs::symlink(&part, &link).unwrap();
            assert!(refuse_overlap(&link.join("merged"), std::slice::from_ref(&part)).is_err());
        }
        for out in [root.path().join("merged"), root.path().join("parts/00"), root.path().join("parts/1/../2")] {
            assert!(refuse_overlap(&out, std::slice::from_ref(&part)).is_ok(), "{out:?}");
        }
    }
}
