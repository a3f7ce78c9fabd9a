//! Writing the placed shards: each shard and its segment of the index in parallel (the segments
//! in the scratch directory), then the segments joined in shard order into the dataset's index.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use rayon::prelude::*;
use rayon::ThreadPool;

use super::output::REMOVED;
use super::placement::{Placed, PlacedTrajectory, Placement, ShardPlan};
use super::samples::{self, PlannedStep};
use super::BuildOptions;
use crate::episode::{action_name, Episode, Trajectory};
use crate::error::{IoContext, Result};
use crate::progress::{check_stop, Progress};
use crate::readers::spill::{ScratchDir, Spilled};
use crate::store::index::{self, EpisodeEntry, FrameEntry, IndexWriter, SampleEntry, NO_FRAME};
use crate::store::manifest::FileRecord;
use crate::store::shard::{self, EpisodeMessage, Kind, SampleMessage, ShardItem, Turn, WrittenShard};

/// What a written shard reports once its index segment is written and its spans dropped.
pub(super) struct ShardDone {
    pub(super) file: String,
    pub(super) bytes: u64,
    pub(super) crc32: u32,
    pub(super) chunks: u64,
    pub(super) frame_bytes: u64,
    pub(super) text_bytes: u64,
    pub(super) frames: u64,
    pub(super) episodes: u64,
    pub(super) samples: u64,
}

/// Writes the shards in parallel, each with its segment of the index (in the scratch directory),
/// into the prepared output.
pub(super) fn write_shards(
    opts: &BuildOptions,
    pool: &ThreadPool,
    placement: &Placement,
    spilled: &Spilled,
    scratch: &ScratchDir,
    progress: &dyn Progress,
) -> Result<Vec<ShardDone>> {
    let shards = &placement.shards;
    let shard_dir = shard::shards_dir(&opts.out);
    progress.stage("writing shards", placement.frames);
    let names: Vec<&str> = opts.sources.iter().map(|s| s.name.as_str()).collect();
    let done = AtomicUsize::new(0);
    let stopped_at =
        || format!("while writing shards ({} of {} written; {REMOVED})", done.load(Ordering::Relaxed), shards.len());
    pool.install(|| {
        shards
            .par_iter()
            .enumerate()
            .map(|(i, plan)| {
                let shard = write_planned_shard(&shard_dir, i, plan, spilled, &names, opts, progress, &stopped_at)?;
                write_index_segment(&segment_dir(scratch, i), i as u32, plan, &shard, spilled, opts.max_history)?;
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
    })
}

/// Joins the `shards` written segments of each index file, in dataset order, into the dataset's
/// index under `out`.
pub(super) fn join_index(
    out: &Path,
    scratch: &ScratchDir,
    shards: usize,
    progress: &dyn Progress,
) -> Result<BTreeMap<String, FileRecord>> {
    progress.stage("writing index", shards as u64);
    let index_dir = out.join("index");
    let mut writers = Vec::with_capacity(index::INDEX_FILES.len());
    for name in index::INDEX_FILES {
        check_stop(progress, || format!("while writing the index ({REMOVED})"))?;
        let mut writer = IndexWriter::create_named(&index_dir, name)?;
        for i in 0..shards {
            writer.append_segment(&segment_dir(scratch, i).join(name))?;
        }
        writers.push(writer);
    }
    progress.advance(shards as u64);
    index::finish_files(&index_dir, writers)
}

fn segment_dir(scratch: &ScratchDir, shard: usize) -> PathBuf {
    scratch.path().join(format!("index-{shard:05}"))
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
