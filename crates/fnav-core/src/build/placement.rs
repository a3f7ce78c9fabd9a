//! Placing the checked trajectories in the dataset, in input order: their frame ids, their
//! episodes' indexes, sample numbers and history spans, and the shards they fall in by size
//! (frames and records, estimated before writing).

use super::samples;
use super::{BuildOptions, Skips, TrajectoryAt, Users};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::readers::spill::{SourceSummary, SpillRef};

/// A sample record's fixed JSON (field names, action, step numbers), for sizing shards.
const RECORD_BYTES: u64 = 200;
/// A history entry's bytes in a record besides its frame name (quotes, comma, index).
const HISTORY_ENTRY_BYTES: u64 = 6;

/// An episode placed in the dataset: where it sits among its trajectory's spilled episodes and
/// the numbers it takes. Its steps are planned again where they are needed (writing the shard,
/// then its index) rather than held, so memory does not grow with the sample count.
pub(super) struct Placed {
    pub(super) source: u32,
    /// Its position among the episodes spilled with its trajectory.
    pub(super) slot: u32,
    pub(super) index: u32,
    pub(super) first_sample: u32,
    pub(super) num_samples: u32,
    /// Where its samples' history entries start in `history.bin`.
    pub(super) history_start: u64,
}

/// A trajectory placed in a shard, with its first frame id.
pub(super) struct PlacedTrajectory {
    pub(super) at: SpillRef,
    pub(super) first_frame: u32,
    pub(super) num_frames: u32,
    pub(super) episodes: Vec<Placed>,
}

/// The trajectories of one shard, in dataset order.
pub(super) struct ShardPlan {
    pub(super) trajectories: Vec<PlacedTrajectory>,
}

/// Every placed trajectory by shard, and the dataset's totals.
pub(super) struct Placement {
    pub(super) shards: Vec<ShardPlan>,
    pub(super) frames: u64,
    pub(super) episodes: u64,
    pub(super) samples: u64,
}

impl Placement {
    /// How many of the placed episodes each source gave.
    pub(super) fn episodes_per_source(&self, sources: usize) -> Vec<u64> {
        let mut episodes_per_source = vec![0u64; sources];
        for plan in &self.shards {
            for t in &plan.trajectories {
                for p in &t.episodes {
                    episodes_per_source[p.source as usize] += 1;
                }
            }
        }
        episodes_per_source
    }
}

/// Places each live trajectory whose frames passed their check (the episodes over one that did
/// not are skipped or fail the build, as `on_error` says); a shard closes after the trajectory
/// that reaches `shard_bytes`. Fails when nothing is left to write (a part may be empty).
pub(super) fn place(
    opts: &BuildOptions,
    live: &[TrajectoryAt],
    checked: Vec<Result<Result<u64>>>,
    read: &[SourceSummary],
    users: &Users,
    skips: &mut Skips,
) -> Result<Placement> {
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
                    skips.skip_or_fail(opts, s, id, err)?;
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
                skips.list.len(),
                opts.sources.iter().map(|s| s.path.display().to_string()).collect::<Vec<_>>().join(", ")
            ),
        ));
    }
    Ok(Placement { shards, frames: next_frame, episodes: next_episode, samples: next_sample })
}
