//! `build-shards`: read every source, check every frame, plan samples, write MCAP shards in
//! parallel on a local thread pool, then the index, then the manifest. Ids, shard boundaries
//! and file contents depend only on the inputs and options, never on the thread count.
//!
//! [`build`] is the list of its stages, in order; the reading and checking stages and the
//! manifest are here, the rest in modules of their own:
//!
//! - `samples`: the samples an episode makes (the released history rule, the prompt);
//! - `part`: which trajectories one part of a partitioned build writes (`--part i/N`);
//! - `placement`: frame ids, episode and sample numbers, history spans, shard boundaries;
//! - `write`: the shards and their index segments in parallel, then the dataset's index;
//! - `output`: the output directory, refused while it holds a dataset, complete or removed;
//! - `merge`: joins the parts of a partitioned build into the dataset one build would make.

pub mod merge;
mod output;
pub mod part;
mod placement;
pub mod samples;
mod write;

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use rayon::prelude::*;
use rayon::ThreadPool;

use crate::episode::{FrameData, Skipped, Trajectory};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::pixels::frame_check::{self, FrameInfo};
use crate::progress::{check_stop, Progress, NOTHING_WRITTEN};
use crate::readers;
use crate::readers::source::{OnError, SourceSpec};
use crate::readers::spill::{ScratchDir, SourceSummary, SpillWriter, Spilled};
use crate::store::manifest::{self, BuildRecord, Counts, FileRecord, Manifest, PartRecord, ShardRecord, SourceRecord};
use crate::store::shard;
use output::{check_output, Output};
use part::Part;
use placement::Placement;
use write::ShardDone;

pub const DEFAULT_SHARD_BYTES: u64 = 1 << 30;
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

/// The kept episodes over each trajectory, by source then trajectory: `users[s][t]` are the
/// positions in `read[s].episodes` of the episodes that use trajectory `t` of source `s`.
type Users = Vec<Vec<Vec<u32>>>;

/// A source and one of its trajectories, by position: what the later stages walk.
type TrajectoryAt = (usize, usize);

/// Builds the dataset `opts` describes (or its part) and returns its manifest: each stage is a
/// function of its own, called in this order.
pub fn build(opts: &BuildOptions, progress: &dyn Progress) -> Result<Manifest> {
    check_options(opts)?;
    let pool = start_pool(opts.workers)?;
    let scratch = ScratchDir::create()?;
    let (read, spilled) = read_sources(opts, &pool, &scratch, progress)?;
    let mut skips = Skips::from_readers(&read);
    let users = keep_unique_episodes(opts, &read, &mut skips)?;
    let (live, part_record) = select_trajectories(opts, &read, &users, &mut skips)?;
    let checked = check_frames(&pool, &live, &read, &spilled, progress);
    let placement = placement::place(opts, &live, checked, &read, &users, &mut skips)?;
    let sources = source_records(opts, &read, &placement, &skips.per_source);
    // From here the placement is all that writing needs: what reading found is let go.
    drop(users);
    drop(read);

    // The output: complete, or (an error, a full disk, a stop) removed.
    let output = Output::prepare(&opts.out)?;
    let written = write::write_shards(opts, &pool, &placement, &spilled, &scratch, progress)?;
    let index_files = write::join_index(&opts.out, &scratch, written.len(), progress)?;
    drop(scratch);
    let manifest = manifest_of(opts, sources, &placement, &written, index_files, skips.list, part_record);
    manifest.write(&opts.out)?;
    output.finished();
    Ok(manifest)
}

/// Refuses what no build could use, before any work: an existing dataset (unless overwriting),
/// no source, a history longer than a record holds, two sources of one name.
fn check_options(opts: &BuildOptions) -> Result<()> {
    check_output(&opts.out, opts.overwrite)?;
    if opts.sources.is_empty() {
        return Err(FnavError::option("sources", "no source given"));
    }
    if opts.max_history > 255 {
        return Err(FnavError::option("max_history", format!("must be at most 255, not {}", opts.max_history)));
    }
    check_source_names(&opts.sources)
}

/// The build's own thread pool, so that `--workers` bounds every parallel stage (and the global
/// pool is never touched).
fn start_pool(workers: usize) -> Result<ThreadPool> {
    rayon::ThreadPoolBuilder::new().num_threads(workers).thread_name(|i| format!("fnav-build-{i}")).build().map_err(
        |e| FnavError::Resource {
            message: format!("cannot start {workers} build threads"),
            source: std::io::Error::other(e),
        },
    )
}

/// Reads every source in order, spilling each trajectory as it is read, so that memory holds
/// only their summaries.
fn read_sources(
    opts: &BuildOptions,
    pool: &ThreadPool,
    scratch: &ScratchDir,
    progress: &dyn Progress,
) -> Result<(Vec<SourceSummary>, Spilled)> {
    progress.stage("reading sources", opts.sources.len() as u64);
    let mut spill = SpillWriter::create(scratch)?;
    let mut read = Vec::with_capacity(opts.sources.len());
    for spec in &opts.sources {
        // In the build's pool: a reader that works in parallel (ros2) keeps to --workers.
        read.push(pool.install(|| readers::read_source_spilled(spec, opts.on_error, &mut spill, progress))?);
        progress.advance(1);
    }
    Ok((read, spill.finish()?))
}

/// What the build skipped (with `on_error=skip`): the list the manifest keeps and the count per
/// source.
struct Skips {
    list: Vec<Skipped>,
    per_source: Vec<u64>,
}

impl Skips {
    /// What the readers skipped.
    fn from_readers(read: &[SourceSummary]) -> Self {
        Skips {
            list: read.iter().flat_map(|r| r.skipped.iter().cloned()).collect(),
            per_source: read.iter().map(|r| r.skipped.len() as u64).collect(),
        }
    }

    /// Every part found what reading found alike; part 0 alone reports it, so that merged counts
    /// are sums.
    fn clear(&mut self) {
        self.list.clear();
        self.per_source.iter_mut().for_each(|n| *n = 0);
    }

    /// Fails the build with `err`, or (with `on_error=skip`) lists episode `episode` of `source`
    /// as skipped for it.
    fn skip_or_fail(&mut self, opts: &BuildOptions, source: usize, episode: &str, err: FnavError) -> Result<()> {
        if opts.on_error == OnError::Fail {
            return Err(err);
        }
        self.list.push(Skipped {
            source: opts.sources[source].name.clone(),
            episode: Some(episode.to_string()),
            problem: err.problem().map_or("error", |p| p.as_str()).to_string(),
            reason: err.to_string(),
        });
        self.per_source[source] += 1;
        Ok(())
    }
}

/// Keeps the first episode of each id across the whole dataset (ids are unique in it) and
/// returns the kept episodes over each trajectory.
fn keep_unique_episodes(opts: &BuildOptions, read: &[SourceSummary], skips: &mut Skips) -> Result<Users> {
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
                skips.skip_or_fail(opts, s, &episode.id, err)?;
                keep[s][e] = false;
            } else {
                seen.insert(&episode.id, s);
            }
        }
    }
    drop(seen);
    let mut users: Users = read.iter().map(|r| vec![Vec::new(); r.trajectories.len()]).collect();
    for (s, source) in read.iter().enumerate() {
        for (e, episode) in source.episodes.iter().enumerate() {
            if keep[s][e] {
                users[s][episode.trajectory as usize].push(e as u32);
            }
        }
    }
    Ok(users)
}

/// The trajectories a kept episode uses, in input order; for a part, only its own run of them,
/// and the record of which part it is.
fn select_trajectories(
    opts: &BuildOptions,
    read: &[SourceSummary],
    users: &Users,
    skips: &mut Skips,
) -> Result<(Vec<TrajectoryAt>, Option<PartRecord>)> {
    let mut live: Vec<TrajectoryAt> = (0..read.len())
        .flat_map(|s| (0..read[s].trajectories.len()).map(move |t| (s, t)))
        .filter(|&(s, t)| !users[s][t].is_empty())
        .collect();
    let part_record = match opts.part {
        Some(part) => {
            let record = select_part(part, &mut live, read, users, opts)?;
            if part.index != 0 {
                skips.clear();
            }
            Some(record)
        }
        None => None,
    };
    Ok((live, part_record))
}

/// Keeps in `live` only the part's own trajectories, and records which they are and a digest of
/// the whole input as this part read it.
fn select_part(
    part: Part,
    live: &mut Vec<TrajectoryAt>,
    read: &[SourceSummary],
    users: &Users,
    opts: &BuildOptions,
) -> Result<PartRecord> {
    let frames = |&(s, t): &TrajectoryAt| read[s].trajectories[t].frames as u64;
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

/// Checks every frame of the live trajectories, in parallel, one trajectory at a time, before
/// anything is written: per trajectory, the outer result is the scratch file or a stop (fatal),
/// the inner one its frames' bytes or what is wrong with one (an input problem).
fn check_frames(
    pool: &ThreadPool,
    live: &[TrajectoryAt],
    read: &[SourceSummary],
    spilled: &Spilled,
    progress: &dyn Progress,
) -> Vec<Result<Result<u64>>> {
    let total_frames: u64 = live.iter().map(|&(s, t)| read[s].trajectories[t].frames as u64).sum();
    progress.stage("checking frames", total_frames);
    pool.install(|| {
        live.par_iter()
            .map(|&(s, t)| {
                let summary = &read[s].trajectories[t];
                let loaded = check_stop(progress, || format!("while checking frames; {NOTHING_WRITTEN}"))
                    .and_then(|()| spilled.load_trajectory(summary.at));
                let bytes = loaded.map(|trajectory| {
                    (0..trajectory.frames.len()).map(|k| check_frame(&trajectory, k).map(|info| info.bytes)).sum()
                });
                progress.advance(summary.frames as u64);
                bytes
            })
            .collect()
    })
}

fn check_frame(trajectory: &Trajectory, k: usize) -> Result<FrameInfo> {
    match trajectory.frame_data(k) {
        FrameData::File(path) => frame_check::check_file(&path),
        FrameData::Bytes(bytes) => frame_check::check_bytes(&bytes).map_err(|message| {
            FnavError::input(InputProblem::UnreadableImage, Location::file(&trajectory.frames[k].name), message)
        }),
    }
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

/// The manifest's record of each source: what it is and what the build took from it (a part
/// other than 0 reports no filtered episodes, as it reports no skips).
fn source_records(
    opts: &BuildOptions,
    read: &[SourceSummary],
    placement: &Placement,
    skipped_per_source: &[u64],
) -> Vec<SourceRecord> {
    let episodes_per_source = placement.episodes_per_source(opts.sources.len());
    opts.sources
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
            filtered: if opts.part.is_some_and(|p| p.index != 0) { 0 } else { read[s].filtered as u64 },
        })
        .collect()
}

/// The manifest of the written dataset, what it holds and how it was made; written last.
fn manifest_of(
    opts: &BuildOptions,
    sources: Vec<SourceRecord>,
    placement: &Placement,
    written: &[ShardDone],
    index_files: BTreeMap<String, FileRecord>,
    skipped: Vec<Skipped>,
    part: Option<PartRecord>,
) -> Manifest {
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
    Manifest {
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
            episodes: placement.episodes,
            trajectories: placement.shards.iter().map(|s| s.trajectories.len() as u64).sum(),
            samples: placement.samples,
            frames: placement.frames,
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
        part,
    }
}
