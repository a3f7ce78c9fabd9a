//! The episode model every reader produces and every later stage consumes.

use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Discrete VLN-CE actions, as the released agent numbers and names them.
pub const ACTION_NAMES: [&str; 4] = ["STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT"];
pub const STOP: u8 = 0;
pub const MOVE_FORWARD: u8 = 1;
pub const TURN_LEFT: u8 = 2;
pub const TURN_RIGHT: u8 = 3;
/// The previous action of an episode's first step (there is none).
pub const NO_PREVIOUS_ACTION: i8 = -1;
/// VLN-CE's step sizes: metres per MOVE_FORWARD and degrees per TURN_LEFT / TURN_RIGHT (the
/// ros2 reader's defaults, the built-in world's moves).
pub const FORWARD_STEP_M: f64 = 0.25;
pub const TURN_ANGLE_DEG: f64 = 15.0;

/// The action id for a name (`MOVE_FORWARD`), if it is one.
pub fn action_from_name(name: &str) -> Option<u8> {
    ACTION_NAMES.iter().position(|n| *n == name).map(|i| i as u8)
}

pub fn action_name(action: u8) -> &'static str {
    ACTION_NAMES[action as usize]
}

/// Extra episode fields, verbatim JSON by name (raw text: exact, and far smaller in memory
/// than parsed values).
pub type Extra = std::collections::BTreeMap<String, Box<serde_json::value::RawValue>>;

/// One encoded frame: a file on disk, or bytes a reader took out of a container (a ROS 2 bag).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameFile {
    /// The path as the dataset refers to it, relative to its trajectory's root, kept verbatim
    /// so that exports reproduce the input's image paths.
    pub name: String,
    /// The encoded bytes, when they are not in a file of their own.
    pub bytes: Option<Arc<[u8]>>,
}

impl FrameFile {
    pub fn on_disk(name: String) -> Self {
        FrameFile { name, bytes: None }
    }

    pub fn in_memory(name: String, bytes: Arc<[u8]>) -> Self {
        FrameFile { name, bytes: Some(bytes) }
    }
}

/// Where a frame's encoded bytes are.
#[derive(Debug, Clone)]
pub enum FrameData {
    File(PathBuf),
    Bytes(Arc<[u8]>),
}

/// A sequence of frames stored once in a shard. StreamVLN entries with several instructions
/// are several episodes over one trajectory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Trajectory {
    /// The folder frame names are relative to (shared by a source's trajectories, so that a
    /// build holds one path per source rather than one per frame).
    pub root: Arc<Path>,
    pub frames: Vec<FrameFile>,
}

impl Trajectory {
    /// Where frame `k`'s bytes are read from.
    pub fn frame_data(&self, k: usize) -> FrameData {
        let frame = &self.frames[k];
        match &frame.bytes {
            Some(bytes) => FrameData::Bytes(bytes.clone()),
            None => FrameData::File(self.root.join(&frame.name)),
        }
    }
}

/// Per-step chat text kept verbatim from a chat source, so that an export reproduces it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChatStep {
    /// The human turn's text.
    pub prompt: String,
    /// Indexes into the trajectory's frames, the current frame last.
    pub history: Vec<u32>,
    /// The image paths exactly as the record wrote them.
    pub images: Vec<String>,
    /// The record's id exactly as written.
    pub id: String,
}

#[derive(Debug, Clone)]
pub struct Episode {
    /// Unique across the dataset (the source's `prefix=` is already applied).
    pub id: String,
    /// Index of the trajectory (within the reader's output) whose frames this episode uses.
    pub trajectory: usize,
    pub instruction: String,
    /// `actions[k]` is the action taken after frame `k`; one per frame; the last is STOP.
    pub actions: Vec<u8>,
    /// For data a policy collected and an expert labelled (DAgger): `taken[k]` is the action the
    /// agent took after frame `k`, where `actions[k]` is the expert's label. Previous-action
    /// labels and next-frame links follow what was taken. None: the labels are what was taken.
    pub taken: Option<Vec<u8>>,
    pub scene_id: Option<String>,
    pub trajectory_id: Option<String>,
    /// Source fields kept for users (start pose, goals, reference path, language, ...), as
    /// their original JSON text.
    pub extra: Extra,
    /// Only for chat sources: the per-step records as written.
    pub chat: Option<Vec<ChatStep>>,
}

/// An episode that a reader skipped under `--on-error skip`, with why.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Skipped {
    pub source: String,
    pub episode: Option<String>,
    pub problem: String,
    pub reason: String,
}
