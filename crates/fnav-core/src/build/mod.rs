//! `build-shards`: read every source, check every frame, plan samples, write MCAP shards in
//! parallel on a local thread pool, then the index, then the manifest. Ids, shard boundaries
//! and file contents depend only on the inputs and options, never on the thread count.
//!
//! Why one module of ~700 lines: the stages share the build's options, scratch spill and error
//! policy, and run in this order; the readers, planner, shard writer, index and manifest they call
//! are modules of their own.

pub mod merge;
mod output;
pub mod part;
pub mod samples;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use rayon::prelude::*;

use crate::episode::{action_name, Episode, FrameData, Skipped, Trajectory};
use crate::error::{FnavError, InputProblem, IoContext, Location, Result};
use crate::pixels::frame_check::{self, FrameInfo};
use crate::progress::{check_stop, Progress, NOTHING_WRITTEN};
use crate::readers;
use crate::readers::source::{OnError, SourceSpec};
use crate::readers::spill::{ScratchDir, SourceSummary, SpillRef, SpillWriter, Spilled};
use crate::store::index::{self, EpisodeEntry, FrameEntry, IndexWriter, SampleEntry, NO_FRAME};
use crate::store::manifest::{self, BuildRecord, Counts, Manifest, PartRecord, ShardRecord, SourceRecord};
use crate::store::shard::{self, EpisodeMessage, Kind, SampleMessage, ShardItem, Turn, WrittenShard};
use output::{check_output, Output, REMOVED};
use part::Part;
use samples::PlannedStep;

pub const DEFAULT_SHARD_BYTES: u64 = 1 << 30;
/// A sample record's fixed JSON (field names, action, step numbers), for sizing shards.
const RECORD_BYTES: u64 = 200;
/// A history entry's bytes in a record besides its frame name (quotes, comma, index).
const HISTORY_ENTRY_BYTES: u64 = 6;
/// Build threads: 0 means one per core.
pub const DEFAULT_WORKERS: usize = 0;

#[derive(Debug, Clone)]
pub struct BuildOptions {
    pub sources: Vec<SourceSpec>,
    pub out: PathBuf,
    /// Threads for checking frames and writing shards; 0 means one per core.
    pub workers: usize,
    /// Target shard size, frames and records (estimated before writing) together; a shard closes
    /// after the trajectory that reaches it.
    pub shard_bytes: u64,
    pub max_history: usize,
    pub on_error: OnError,
    pub overwrite: bool,
    pub prompt: String,
    /// Write only this part of the inputs (`merge` joins the parts); `None` writes them all.
    pub part: Option<Part>,
}

impl BuildOptions {
    pub fn new(sources: Vec<SourceSpec>, out: impl Into<PathBuf>) -> Self {
        BuildOptions {
            sources,
            out: out.into(),
            workers: DEFAULT_WORKERS,
            shard_bytes: DEFAULT_SHARD_BYTES,
            max_history: samples::DEFAULT_MAX_HISTORY,
            on_error: OnError::Fail,
            overwrite: false,
            prompt: samples::DEFAULT_PROMPT.to_string(),
            part: None,
        }
    }
}

/// An episode placed in the dataset: where it sits among its trajectory's spilled episodes and
/// the numbers it takes. Its steps are planned again where they are needed (writing the shard,
/// then its index) rather than held, so memory does not grow with the sample count.
struct Placed {
    source: u32,
    /// Its position among the episodes spilled with its trajectory.
    slot: u32,
    index: u32,
    first_sample: u32,
    num_samples: u32,
    /// Where its samples' history entries start in `history.bin`.
    history_start: u64,
}

/// A trajectory placed in a shard, with its first frame id.
struct PlacedTrajectory {
    at: SpillRef,
    first_frame: u32,
    num_frames: u32,
    episodes: Vec<Placed>,
}

struct ShardPlan {
    trajectories: Vec<PlacedTrajectory>,
}

/// What a written shard reports once its index segment is written and its spans dropped.
struct ShardDone {
    file: String,
    bytes: u64,
    crc32: u32,
    chunks: u64,
    frame_bytes: u64,
    text_bytes: u64,
    frames: u64,
    episodes: u64,
    samples: u64,
}

pub fn build(opts: &BuildOptions, progress: &dyn Progress) -> Result<Manifest> {
    check_output(&opts.out, opts.overwrite)?;
    if opts.sources.is_empty() {
        return Err(FnavError::option("sources", "no source given"));
    }
    if opts.max_history > 255 {
        return Err(FnavError::option("max_history", format!("must be at most 255, not {}", opts.max_history)));
    }
    check_source_names(&opts.sources)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(opts.workers)
        .thread_name(|i| format!("fnav-build-{i}"))
        .build()
        .map_err(|e| FnavError::Resource {
            message: format!("cannot start {} build threads", opts.workers),
            source: std::io::Error::other(e),
        })?;
    let scratch = ScratchDir::create()?;

    // 1. Read every source, spilling each trajectory as it is read.
    progress.stage("reading sources", opts.sources.len() as u64);
    let mut spill = SpillWriter::create(&scratch)?;
    let mut read = Vec::with_capacity(opts.sources.len());
    for spec in &opts.sources {
        // In the build's pool: a reader that works in parallel (ros2) keeps to --workers.
        read.push(pool.install(|| readers::read_source_spilled(spec, opts.on_error, &mut spill, progress))?);
        progress.advance(1);
    }
    let spilled = spill.finish()?;
    let mut skipped: Vec<Skipped> = read.iter().flat_map(|r| r.skipped.iter().cloned()).collect();
    let mut skipped_per_source: Vec<u64> = read.iter().map(|r| r.skipped.len() as u64).collect();

    // 2. Episode ids are unique across the whole dataset.
    let mut keep: Vec<Vec<bool>> = read.iter().map(|r| vec![true; r.episodes.len()]).collect();
    let mut seen: HashMap<&str, usize> = HashMap::new();
    for (s, source) in read.iter().enumerate() {
        for (e, episode) in source.episodes.iter().enumerate() {
            if let Some(&first) = seen.get(&*episode.id) {
                let err = FnavError::input(
                    InputProblem::DuplicateEpisode,
                    Location::file(&opts.sources[s].path).record(&*episode.id),
                    format!(
                        "episode id `{}` also comes from source `{}`; give one of them a prefix= (e.g. prefix={}/)",
                        episode.id, opts.sources[first].name, opts.sources[s].name
                    ),
                );
                skip_or_fail(opts, &mut skipped, &mut skipped_per_source, s, &episode.id, err)?;
                keep[s][e] = false;
            } else {
                seen.insert(&episode.id, s);
            }
        }
    }
    drop(seen);

    // 3. Check every frame that a kept episode uses, in parallel, one trajectory at a time.
    let mut users: Vec<Vec<Vec<u32>>> = read.iter().map(|r| vec![Vec::new(); r.trajectories.len()]).collect();
    for (s, source) in read.iter().enumerate() {
        for (e, episode) in source.episodes.iter().enumerate() {
            if keep[s][e] {
                users[s][episode.trajectory as usize].push(e as u32);
            }
        }
    }
    drop(keep);
    let mut live: Vec<(usize, usize)> = (0..read.len())
        .flat_map(|s| (0..read[s].trajectories.len()).map(move |t| (s, t)))
        .filter(|&(s, t)| !users[s][t].is_empty())
        .collect();
    let part_record = match opts.part {
        Some(part) => {
            let record = select_part(part, &mut live, &read, &users, opts)?;
            // What reading found (reader skips, duplicate ids, filtered episodes) every part
            // found alike; part 0 reports it, so that merged counts are sums.
            if part.index != 0 {
                skipped.clear();
                skipped_per_source.iter_mut().for_each(|n| *n = 0);
            }
            Some(record)
        }
        None => None,
    };
    let total_frames: u64 = live.iter().map(|&(s, t)| read[s].trajectories[t].frames as u64).sum();
    progress.stage("checking frames", total_frames);
    let checked: Vec<Result<Result<u64>>> = pool.install(|| {
        live.par_iter()
            .map(|&(s, t)| {
                let summary = &read[s].trajectories[t];
                // Outer: the scratch file or a stop (fatal); inner: the frames (an input problem).
                let loaded = check_stop(progress, || format!("while checking frames; {NOTHING_WRITTEN}"))
                    .and_then(|()| spilled.load_trajectory(summary.at));
                let bytes = loaded.map(|trajectory| {
                    (0..trajectory.frames.len()).map(|k| check_frame(&trajectory, k).map(|info| info.bytes)).sum()
                });
                progress.advance(summary.frames as u64);
                bytes
            })
            .collect()
    });

    // 4. Place: frame ids, episode indexes, sample numbers and history spans in input order;
    // shards by size.
    let mut shards: Vec<ShardPlan> = Vec::new();
    let mut current = ShardPlan { trajectories: Vec::new() };
    let mut current_bytes = 0u64;
    let (mut next_frame, mut next_episode, mut next_sample, mut next_history) = (0u64, 0u64, 0u64, 0u64);
    for (&(s, t), result) in live.iter().zip(checked) {
        let summary = &read[s].trajectories[t];
        let bytes = match result? {
            Ok(bytes) => bytes,
            Err(err) => {
                for &e in &users[s][t] {
                    let id = &read[s].episodes[e as usize].id;
                    let err = FnavError::input(
                        err.problem().unwrap_or(InputProblem::UnreadableImage),
                        Location::file(&opts.sources[s].path).record(&**id).field("frames"),
                        err.to_string(),
                    );
                    skip_or_fail(opts, &mut skipped, &mut skipped_per_source, s, id, err)?;
                }
                continue;
            }
        };
        // The shard's size counts the records too (on sets of small frames they are most of it):
        // each sample repeats its text and the prompt, and names its history frames.
        let name_len = summary.name_bytes / summary.frames.max(1) as u64;
        let mut text_bytes = 0u64;
        let mut placed = PlacedTrajectory {
            at: summary.at,
            first_frame: next_frame as u32,
            num_frames: summary.frames,
            episodes: Vec::new(),
        };
        for &e in &users[s][t] {
            let episode = &read[s].episodes[e as usize];
            let history = episode
                .chat_history
                .unwrap_or_else(|| samples::history_entries(episode.samples as usize, opts.max_history));
            placed.episodes.push(Placed {
                source: s as u32,
                slot: e - summary.first_episode,
                index: next_episode as u32,
                first_sample: next_sample as u32,
                num_samples: episode.samples,
                history_start: next_history,
            });
            next_episode += 1;
            next_sample += episode.samples as u64;
            next_history += history;
            text_bytes += episode.samples as u64
                * (RECORD_BYTES + opts.prompt.len() as u64 + episode.text_per_sample as u64)
                + history * (name_len + HISTORY_ENTRY_BYTES);
        }
        next_frame += summary.frames as u64;
        if next_frame > u32::MAX as u64 || next_sample > u32::MAX as u64 {
            return Err(FnavError::option(
                "sources",
                "more than 2^32 frames or samples in one dataset; split the build",
            ));
        }
        current_bytes += bytes + text_bytes;
        current.trajectories.push(placed);
        if current_bytes >= opts.shard_bytes {
            shards.push(std::mem::replace(&mut current, ShardPlan { trajectories: Vec::new() }));
            current_bytes = 0;
        }
    }
    if !current.trajectories.is_empty() {
        shards.push(current);
    }
    if next_episode == 0 && opts.part.is_none() {
        return Err(FnavError::option(
            "sources",
            format!(
                "no episodes left to write ({} skipped); nothing to build from {}",
                skipped.len(),
                opts.sources.iter().map(|s| s.path.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        ));
    }
    let mut episodes_per_source = vec![0u64; opts.sources.len()];
    for plan in &shards {
        for t in &plan.trajectories {
            for p in &t.episodes {
                episodes_per_source[p.source as usize] += 1;
            }
        }
    }
    let filtered: Vec<u64> = read.iter().map(|r| r.filtered as u64).collect();
    drop(users);
    drop(read);

    // 5-7. The output: complete, or (an error, a full disk, a stop) removed.
    let output = Output::prepare(&opts.out)?;
    // 5. Write shards in parallel, each with its part of the index (in the scratch directory).
    let shard_dir = shard::shards_dir(&opts.out);
    progress.stage("writing shards", next_frame);
    let names: Vec<&str> = opts.sources.iter().map(|s| s.name.as_str()).collect();
    let done = AtomicUsize::new(0);
    let stopped_at =
        || format!("while writing shards ({} of {} written; {REMOVED})", done.load(Ordering::Relaxed), shards.len());
    let written: Vec<ShardDone> = pool.install(|| {
        shards
            .par_iter()
            .enumerate()
            .map(|(i, plan)| {
                let shard = write_planned_shard(&shard_dir, i, plan, &spilled, &names, opts, progress, &stopped_at)?;
                write_index_segment(&segment_dir(&scratch, i), i as u32, plan, &shard, &spilled, opts.max_history)?;
                done.fetch_add(1, Ordering::Relaxed);
                Ok(ShardDone {
                    frames: shard.count(Kind::Frame),
                    episodes: shard.count(Kind::Episode),
                    samples: shard.count(Kind::Sample),
                    file: shard.file,
                    bytes: shard.bytes,
                    crc32: shard.crc32,
                    chunks: shard.chunks,
                    frame_bytes: shard.frame_bytes,
                    text_bytes: shard.text_bytes,
                })
            })
            .collect::<Result<Vec<_>>>()
    })?;

    // 6. The index: the shards' segments, in dataset order.
    progress.stage("writing index", written.len() as u64);
    let index_dir = opts.out.join("index");
    let mut writers = Vec::with_capacity(index::INDEX_FILES.len());
    for name in index::INDEX_FILES {
        check_stop(progress, || format!("while writing the index ({REMOVED})"))?;
        let mut writer = IndexWriter::create_named(&index_dir, name)?;
        for i in 0..written.len() {
            writer.append_segment(&segment_dir(&scratch, i).join(name))?;
        }
        writers.push(writer);
    }
    progress.advance(written.len() as u64);
    let index_files = index::finish_files(&index_dir, writers)?;
    drop(scratch);

    // 7. The manifest, last.
    let sources = opts
        .sources
        .iter()
        .enumerate()
        .map(|(s, spec)| SourceRecord {
            name: spec.name.clone(),
            kind: spec.kind.as_str().to_string(),
            path: spec.path.to_string_lossy().into_owned(),
            prefix: spec.prefix.clone(),
            options: spec.options.clone(),
            episodes: episodes_per_source[s],
            skipped: skipped_per_source[s],
            filtered: if opts.part.is_some_and(|p| p.index != 0) { 0 } else { filtered[s] },
        })
        .collect();
    let shard_records: Vec<ShardRecord> = written
        .iter()
        .map(|w| ShardRecord {
            file: w.file.clone(),
            bytes: w.bytes,
            crc32: manifest::crc_hex(w.crc32),
            chunks: w.chunks,
            episodes: w.episodes,
            frames: w.frames,
            samples: w.samples,
        })
        .collect();
    let manifest = Manifest {
        format: manifest::FORMAT.to_string(),
        version: manifest::FORMAT_VERSION,
        dataset_id: manifest::dataset_id(&shard_records, &index_files),
        options: BuildRecord {
            max_history: opts.max_history as u32,
            shard_bytes: opts.shard_bytes,
            on_error: opts.on_error.as_str().to_string(),
            prompt: opts.prompt.clone(),
            writer: shard::LIBRARY.to_string(),
        },
        sources,
        counts: Counts {
            episodes: next_episode,
            trajectories: shards.iter().map(|s| s.trajectories.len() as u64).sum(),
            samples: next_sample,
            frames: next_frame,
            frame_bytes: written.iter().map(|w| w.frame_bytes).sum(),
            text_bytes: written.iter().map(|w| w.text_bytes).sum(),
            shards: written.len() as u64,
            skipped: skipped.len() as u64,
        },
        channels: BTreeMap::from([
            ("episodes".to_string(), shard::EPISODE_TOPIC.to_string()),
            ("samples".to_string(), shard::SAMPLE_TOPIC.to_string()),
            ("frames".to_string(), shard::FRAME_TOPIC.to_string()),
        ]),
        shards: shard_records,
        index: index_files,
        skipped,
        part: part_record,
    };
    manifest.write(&opts.out)?;
    output.finished();
    Ok(manifest)
}

fn segment_dir(scratch: &ScratchDir, shard: usize) -> PathBuf {
    scratch.path().join(format!("index-{shard:05}"))
}

/// Keeps in `live` only the part's own trajectories, and records which they are and a digest of
/// the whole input as this part read it.
fn select_part(
    part: Part,
    live: &mut Vec<(usize, usize)>,
    read: &[SourceSummary],
    users: &[Vec<Vec<u32>>],
    opts: &BuildOptions,
) -> Result<PartRecord> {
    let frames = |&(s, t): &(usize, usize)| read[s].trajectories[t].frames as u64;
    let mut plan: Vec<Vec<u8>> = vec![format!("parts {}", part.count).into_bytes()];
    for &(s, t) in live.iter() {
        plan.push(format!("{} {}", opts.sources[s].name, frames(&(s, t))).into_bytes());
        for &e in &users[s][t] {
            let episode = &read[s].episodes[e as usize];
            plan.push(format!("{} {}", episode.id, episode.samples).into_bytes());
        }
    }
    // A part may hold nothing (more parts than the frames balance over): it is an empty dataset,
    // so that every task of a scheduler's array succeeds and the merge needs no special case.
    let run = part.select(live.iter().map(frames));
    let record = PartRecord {
        index: part.index,
        count: part.count,
        plan: manifest::digest(plan.iter().map(Vec::as_slice)),
        trajectories: [run.start as u64, run.len() as u64],
        total_trajectories: live.len() as u64,
    };
    *live = live[run].to_vec();
    Ok(record)
}

fn check_frame(trajectory: &Trajectory, k: usize) -> Result<FrameInfo> {
    match trajectory.frame_data(k) {
        FrameData::File(path) => frame_check::check_file(&path),
        FrameData::Bytes(bytes) => frame_check::check_bytes(&bytes).map_err(|message| {
            FnavError::input(InputProblem::UnreadableImage, Location::file(&trajectory.frames[k].name), message)
        }),
    }
}

fn skip_or_fail(
    opts: &BuildOptions,
    skipped: &mut Vec<Skipped>,
    per_source: &mut [u64],
    source: usize,
    episode: &str,
    err: FnavError,
) -> Result<()> {
    if opts.on_error == OnError::Fail {
        return Err(err);
    }
    skipped.push(Skipped {
        source: opts.sources[source].name.clone(),
        episode: Some(episode.to_string()),
        problem: err.problem().map_or("error", |p| p.as_str()).to_string(),
        reason: err.to_string(),
    });
    per_source[source] += 1;
    Ok(())
}

fn check_source_names(sources: &[SourceSpec]) -> Result<()> {
    let mut names = HashMap::new();
    for spec in sources {
        if let Some(other) = names.insert(spec.name.as_str(), spec) {
            return Err(FnavError::option(
                "sources",
                format!(
                    "two sources are named `{}` ({} and {}); give each a distinct name=",
                    spec.name,
                    other.path.display(),
                    spec.path.display()
                ),
            ));
        }
    }
    Ok(())
}

/// The trajectory of `t` and the episodes over it, as spilled, with `t`'s placed episodes.
type Loaded = Arc<(Trajectory, Vec<Episode>)>;

#[allow(clippy::too_many_arguments)]
fn write_planned_shard(
    dir: &Path,
    index: usize,
    plan: &ShardPlan,
    spilled: &Spilled,
    source_names: &[&str],
    opts: &BuildOptions,
    progress: &dyn Progress,
    stopped_at: &dyn Fn() -> String,
) -> Result<WrittenShard> {
    // One trajectory loaded at a time (a stop is checked before each); its items are made as the
    // writer takes them. A failed load or a stop is the writer's last item: it abandons the shard.
    let items = plan.trajectories.iter().flat_map(|t| {
        let loaded = check_stop(progress, stopped_at).and_then(|()| spilled.load(t.at));
        let (loaded, failed) = match loaded {
            Ok(loaded) => (Some(Arc::new(loaded)), None),
            Err(err) => (None, Some(Err(err))),
        };
        let items =
            loaded.into_iter().flat_map(move |loaded| trajectory_items(t, loaded, source_names, opts, progress));
        failed.into_iter().chain(items.map(Ok))
    });
    let messages: usize = plan
        .trajectories
        .iter()
        .map(|t| t.num_frames as usize + t.episodes.iter().map(|p| 1 + p.num_samples as usize).sum::<usize>())
        .sum();
    shard::write_shard(dir, &shard::shard_file_name(index), messages, items)
}

/// The shard messages of one placed trajectory: its frames, then each episode and its samples.
fn trajectory_items<'a>(
    t: &'a PlacedTrajectory,
    loaded: Loaded,
    source_names: &'a [&str],
    opts: &'a BuildOptions,
    progress: &'a dyn Progress,
) -> impl Iterator<Item = ShardItem> + 'a {
    let prompt = opts.prompt.as_str();
    let frames = {
        let loaded = loaded.clone();
        (0..t.num_frames).map(move |k| {
            progress.advance(1);
            ShardItem::Frame { index: k, data: loaded.0.frame_data(k as usize) }
        })
    };
    let text = t.episodes.iter().enumerate().flat_map(move |(e, p)| {
        let loaded = loaded.clone();
        let episode = &loaded.1[p.slot as usize];
        let json = episode_json(&loaded.0, episode, p, source_names);
        let steps = samples::plan_episode(episode, loaded.0.frames.len(), opts.max_history);
        let samples = steps.into_iter().map(move |step| {
            let episode = &loaded.1[p.slot as usize];
            ShardItem::Sample { step: step.step, json: sample_json(&loaded.0, episode, &step, prompt) }
        });
        std::iter::once(ShardItem::Episode { index: e as u32, json }).chain(samples)
    });
    frames.chain(text)
}

fn episode_json(trajectory: &Trajectory, e: &Episode, p: &Placed, source_names: &[&str]) -> Vec<u8> {
    let message = EpisodeMessage {
        episode_id: &e.id,
        source: source_names[p.source as usize],
        instruction: &e.instruction,
        actions: &e.actions,
        frames: trajectory.frames.iter().map(|f| f.name.as_str()).collect(),
        num_samples: p.num_samples,
        scene_id: e.scene_id.as_deref(),
        trajectory_id: e.trajectory_id.as_deref(),
        extra: &e.extra,
    };
    #[allow(clippy::expect_used)] // a struct of strings, numbers and kept JSON: serialising cannot fail
    serde_json::to_vec(&message).expect("episode serialises")
}

fn sample_json(trajectory: &Trajectory, e: &Episode, step: &PlannedStep, prompt: &str) -> Vec<u8> {
    let frames = &trajectory.frames;
    let rendered;
    let (id, images, human): (std::borrow::Cow<str>, Vec<&str>, &str) = match &e.chat {
        Some(chat) => {
            let c = &chat[step.step as usize];
            (c.id.as_str().into(), c.images.iter().map(String::as_str).collect(), &c.prompt)
        }
        None => {
            let current = &frames[step.step as usize].name;
            let file = current.rsplit_once('/').map_or(current.as_str(), |(_, f)| f);
            rendered = samples::render_prompt(prompt, &e.instruction, step.history.len());
            (
                format!("{}/{}", e.id, file).into(),
                step.history.iter().map(|&k| frames[k as usize].name.as_str()).collect(),
                &rendered,
            )
        }
    };
    let message = SampleMessage {
        id: &id,
        images,
        conversations: [Turn { from: "human", value: human }, Turn { from: "gpt", value: action_name(step.action) }],
        episode_id: &e.id,
        step: step.step,
        action: step.action,
        prev_action: step.prev_action,
        history: &step.history,
        next_frame: step.next_frame,
    };
    #[allow(clippy::expect_used)] // a struct of strings, numbers and kept JSON: serialising cannot fail
    serde_json::to_vec(&message).expect("sample serialises")
}

/// Writes shard `shard`'s index records (dataset-wide ids, checksums included) to `dir`, to be
/// joined in shard order into the dataset's index files.
fn write_index_segment(
    dir: &Path,
    shard: u32,
    plan: &ShardPlan,
    written: &WrittenShard,
    spilled: &Spilled,
    max_history: usize,
) -> Result<()> {
    std::fs::create_dir_all(dir).at(dir)?;
    let mut frames = IndexWriter::create::<FrameEntry>(dir, index::FRAMES_FILE)?;
    let mut episodes = IndexWriter::create::<EpisodeEntry>(dir, index::EPISODES_FILE)?;
    let mut samples = IndexWriter::create::<SampleEntry>(dir, index::SAMPLES_FILE)?;
    let mut history = IndexWriter::create::<u32>(dir, index::HISTORY_FILE)?;
    for span in written.spans(Kind::Frame) {
        frames.push(&FrameEntry { shard, len: span.len, offset: span.offset, crc: span.crc }, &[])?;
    }
    let mut episode_spans = written.spans(Kind::Episode);
    let mut sample_spans = written.spans(Kind::Sample);
    let mut ids_bytes = Vec::new();
    for t in &plan.trajectories {
        let (trajectory, spilled_episodes) = spilled.load(t.at)?;
        for p in &t.episodes {
            #[allow(clippy::expect_used)] // the shard writer wrote one message per planned episode
            let span = episode_spans.next().expect("one span per episode");
            let episode = EpisodeEntry {
                shard,
                source: p.source,
                first_frame: t.first_frame,
                num_frames: t.num_frames,
                first_sample: p.first_sample,
                num_samples: p.num_samples,
                msg_len: span.len,
                msg_crc: span.crc,
                msg_offset: span.offset,
            };
            episodes.push(&episode, &[])?;
            let mut history_start = p.history_start;
            let steps = samples::plan_episode(&spilled_episodes[p.slot as usize], trajectory.frames.len(), max_history);
            for step in &steps {
                #[allow(clippy::expect_used)] // ... and one per planned sample
                let span = sample_spans.next().expect("one span per sample");
                ids_bytes.clear();
                for &k in &step.history {
                    let id = t.first_frame + k;
                    ids_bytes.extend(id.to_le_bytes());
                    history.push(&id, &[])?;
                }
                let sample = SampleEntry {
                    episode: p.index,
                    step: step.step,
                    next_frame: step.next_frame.map_or(NO_FRAME, |k| t.first_frame + k),
                    action: step.action,
                    prev_action: step.prev_action,
                    history_len: step.history.len() as u8,
                    shard,
                    msg_len: span.len,
                    history_start,
                    msg_offset: span.offset,
                    msg_crc: span.crc,
                };
                // The sample's checksum covers its history entries too.
                samples.push(&sample, &ids_bytes)?;
                history_start += step.history.len() as u64;
            }
        }
    }
    for writer in [frames, episodes, samples, history] {
        writer.finish()?;
    }
    Ok(())
}
