//! Readers: each turns one input format into the episode model.
//!
//! - `source`: source specifications (`KIND:PATH[,key=value...]`) and the error policy;
//! - `spill`: the scratch space readers spill each trajectory to as they read it, and the
//!   summaries the build keeps instead;
//! - `common`: what the readers share: (gzipped) JSON with precise error positions, typed field
//!   access, paths that stay inside their root;
//! - one module per input format: `vlnce`, `streamvln`, `chat`, `lerobot` (InternData-N1 in
//!   LeRobot v2.1) and `ros2` (recorded ROS 2 bags);
//! - here: reading one source into the spill, the kind's reader picked by its `source` spec.

pub mod chat;
pub mod common;
pub mod lerobot;
pub mod ros2;
pub mod source;
pub mod spill;
pub mod streamvln;
pub mod vlnce;

use crate::episode::{Episode, Trajectory, STOP};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::progress::{check_stop, Progress, NOTHING_WRITTEN};
use crate::readers::source::{OnError, SourceKind, SourceSpec};
use crate::readers::spill::{EpisodeSummary, SourceSummary, SpillWriter, TrajectorySummary};

/// Reads one source for a build: each trajectory goes to `spill` as it is made, and only its
/// summary is kept. File-level problems (unreadable or malformed files) always fail;
/// episode-level problems fail or are skipped and listed, as `on_error` says. A stop asked of
/// `progress` is checked before each trajectory.
pub fn read_source_spilled(
    spec: &SourceSpec,
    on_error: OnError,
    spill: &mut SpillWriter,
    progress: &dyn Progress,
) -> Result<SourceSummary> {
    let mut collector = Collector::new(spec, on_error, spill, progress);
    read_into(spec, &mut collector)?;
    Ok(collector.summary)
}

fn read_into(spec: &SourceSpec, collector: &mut Collector) -> Result<()> {
    match spec.kind {
        SourceKind::Vlnce => vlnce::read(spec, collector),
        SourceKind::Streamvln => streamvln::read(spec, collector),
        SourceKind::Chat => chat::read(spec, collector),
        SourceKind::Ros2 => ros2::read(spec, collector),
        SourceKind::Lerobot => lerobot::read(spec, collector),
    }
}

/// Collects episodes as a reader makes them, applying the source's id prefix, the error policy
/// and the caller's stop request in one place; it spills each trajectory and keeps its summary.
pub struct Collector<'a> {
    source: &'a SourceSpec,
    on_error: OnError,
    spill: &'a mut SpillWriter,
    progress: &'a dyn Progress,
    summary: SourceSummary,
}

impl<'a> Collector<'a> {
    pub fn new(
        source: &'a SourceSpec,
        on_error: OnError,
        spill: &'a mut SpillWriter,
        progress: &'a dyn Progress,
    ) -> Self {
        Collector { source, on_error, spill, progress, summary: SourceSummary::default() }
    }

    /// Adds a trajectory and the episodes over it, or records why they were skipped.
    pub fn add(&mut self, label: &str, made: Result<(Trajectory, Vec<Episode>)>) -> Result<()> {
        check_stop(self.progress, || format!("while reading source `{}`; {NOTHING_WRITTEN}", self.source.name))?;
        match made {
            Ok((trajectory, mut episodes)) => {
                for episode in &mut episodes {
                    episode.id.insert_str(0, &self.source.prefix);
                }
                let index = self.summary.trajectories.len() as u32;
                let at = self.spill.push(&trajectory, &episodes)?;
                self.summary.trajectories.push(TrajectorySummary {
                    at,
                    frames: trajectory.frames.len() as u32,
                    first_episode: self.summary.episodes.len() as u32,
                    name_bytes: trajectory.frames.iter().map(|f| f.name.len() as u64).sum(),
                });
                self.summary.episodes.extend(episodes.iter().map(|e| EpisodeSummary::of(e, index)));
                Ok(())
            }
            Err(err) => self.skip(Some(label), err),
        }
    }

    /// Counts `count` episodes left out on purpose (an option's or a reader's rule, not an error).
    pub fn filter(&mut self, count: usize) {
        self.summary.filtered += count;
    }

    pub fn skip(&mut self, label: Option<&str>, err: FnavError) -> Result<()> {
        match (self.on_error, err.problem()) {
            (OnError::Skip, Some(problem)) => {
                self.summary.skipped.push(crate::episode::Skipped {
                    source: self.source.name.clone(),
                    episode: label.map(str::to_string),
                    problem: problem.as_str().to_string(),
                    reason: err.to_string(),
                });
                Ok(())
            }
            _ => Err(err),
        }
    }
}

/// Checks what every episode must satisfy whatever its format: a non-empty instruction, one
/// action per frame, and a single STOP at the end.
pub(crate) fn check_episode(
    instruction: &str,
    actions: &[u8],
    n_frames: usize,
    location: &Location,
    actions_field: &str,
) -> Result<()> {
    if instruction.trim().is_empty() {
        return Err(FnavError::input(
            InputProblem::EmptyInstruction,
            location.clone().field("instruction"),
            "the instruction is empty",
        ));
    }
    if actions.len() != n_frames {
        return Err(FnavError::input(
            InputProblem::FrameCountMismatch,
            location.clone().field(actions_field),
            format!("{} actions but {} frames (one action per frame expected)", actions.len(), n_frames),
        ));
    }
    if n_frames == 0 {
        return Err(FnavError::input(InputProblem::MissingFrame, location.clone(), "the episode has no frames"));
    }
    if let Some(k) = actions[..actions.len() - 1].iter().position(|a| *a == STOP) {
        return Err(FnavError::input(
            InputProblem::BadAction,
            location.clone().field(format!("{actions_field}[{k}]")),
            "STOP before the last step (an episode ends at its first STOP)",
        ));
    }
    if actions[actions.len() - 1] != STOP {
        return Err(FnavError::input(
            InputProblem::BadAction,
            location.clone().field(actions_field),
            "the last action is not STOP",
        ));
    }
    Ok(())
}

/// Trajectories with the episodes over each, as a reader made them.
#[cfg(test)]
pub(crate) type Read = Vec<(Trajectory, Vec<Episode>)>;

/// What tests of a reader look at: a source read through a scratch spill, loaded back.
#[cfg(test)]
pub(crate) fn read_back(spec: &SourceSpec, on_error: OnError) -> Result<(SourceSummary, Read)> {
    let scratch = crate::readers::spill::ScratchDir::create()?;
    let mut spill = SpillWriter::create(&scratch)?;
    let summary = read_source_spilled(spec, on_error, &mut spill, &crate::progress::NoProgress)?;
    let spilled = spill.finish()?;
    let loaded = summary.trajectories.iter().map(|t| spilled.load(t.at)).collect::<Result<Vec<_>>>()?;
    Ok((summary, loaded))
}
