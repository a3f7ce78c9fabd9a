//! Readers: each turns one input format into the episode model.

pub mod chat;
pub mod common;
pub mod lerobot;
pub mod ros2;
pub mod streamvln;
pub mod vlnce;

use crate::episode::{Episode, SourceEpisodes, Trajectory, STOP};
use crate::error::{FnavError, InputProblem, Location, Result};
use crate::source::{OnError, SourceKind, SourceSpec};
use crate::spill::{EpisodeSummary, SourceSummary, SpillWriter, TrajectorySummary};

/// Reads one source into episodes. File-level problems (unreadable or malformed files) always
/// fail; episode-level problems fail or are skipped and listed, as `on_error` says.
pub fn read_source(spec: &SourceSpec, on_error: OnError) -> Result<SourceEpisodes> {
    let mut collector = Collector::new(spec, on_error, None);
    read_into(spec, &mut collector)?;
    Ok(collector.out)
}

/// Reads one source for a build: each trajectory goes to `spill` as it is made, and only its
/// summary is kept (`out.trajectories` and `out.episodes` stay empty).
pub fn read_source_spilled(spec: &SourceSpec, on_error: OnError, spill: &mut SpillWriter) -> Result<SourceSummary> {
    let mut collector = Collector::new(spec, on_error, Some(spill));
    read_into(spec, &mut collector)?;
    let Collector { out, summary, .. } = collector;
    Ok(SourceSummary { skipped: out.skipped, filtered: out.filtered, ..summary })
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

/// Collects episodes as a reader makes them, applying the source's id prefix and the error
/// policy in one place; in a build, it spills each trajectory and keeps its summary.
pub struct Collector<'a> {
    source: &'a SourceSpec,
    on_error: OnError,
    spill: Option<&'a mut SpillWriter>,
    pub out: SourceEpisodes,
    summary: SourceSummary,
}

impl<'a> Collector<'a> {
    pub fn new(source: &'a SourceSpec, on_error: OnError, spill: Option<&'a mut SpillWriter>) -> Self {
        Collector { source, on_error, spill, out: SourceEpisodes::default(), summary: SourceSummary::default() }
    }

    /// Adds a trajectory and the episodes over it, or records why they were skipped.
    pub fn add(&mut self, label: &str, made: Result<(Trajectory, Vec<Episode>)>) -> Result<()> {
        match made {
            Ok((trajectory, mut episodes)) => {
                for episode in &mut episodes {
                    episode.id.insert_str(0, &self.source.prefix);
                }
                match self.spill.as_deref_mut() {
                    Some(spill) => {
                        let index = self.summary.trajectories.len() as u32;
                        let at = spill.push(&trajectory, &episodes)?;
                        self.summary.trajectories.push(TrajectorySummary {
                            at,
                            frames: trajectory.frames.len() as u32,
                            first_episode: self.summary.episodes.len() as u32,
                            name_bytes: trajectory.frames.iter().map(|f| f.name.len() as u64).sum(),
                        });
                        self.summary.episodes.extend(episodes.iter().map(|e| EpisodeSummary::of(e, index)));
                    }
                    None => {
                        let index = self.out.trajectories.len();
                        self.out.trajectories.push(trajectory);
                        for episode in &mut episodes {
                            episode.trajectory = index;
                        }
                        self.out.episodes.extend(episodes);
                    }
                }
                Ok(())
            }
            Err(err) => self.skip(Some(label), err),
        }
    }

    pub fn skip(&mut self, label: Option<&str>, err: FnavError) -> Result<()> {
        match (self.on_error, err.problem()) {
            (OnError::Skip, Some(problem)) => {
                self.out.skipped.push(crate::episode::Skipped {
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
