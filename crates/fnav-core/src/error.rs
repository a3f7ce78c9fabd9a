//! One error type for the core, split into kinds a user can act on. Every variant that comes from
//! bad input names the file, the record and the field; every variant about a dataset on disk
//! names the file and, where there is one, the byte offset and the sample or frame. Messages say
//! what is wrong in the library's own terms; hints that name command-line flags belong to the CLI.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in the input a problem sits: the file, the record inside it (an episode id, an
/// annotation index, a line number) and the field.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Location {
    pub file: PathBuf,
    pub record: Option<String>,
    pub field: Option<String>,
}

impl Location {
    pub fn file(file: impl Into<PathBuf>) -> Self {
        Location { file: file.into(), record: None, field: None }
    }

    pub fn record(mut self, record: impl fmt::Display) -> Self {
        self.record = Some(record.to_string());
        self
    }

    pub fn field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(record) = &self.record {
            write!(f, ", record {record}")?;
        }
        if let Some(field) = &self.field {
            write!(f, ", field `{field}`")?;
        }
        Ok(())
    }
}

/// What kind of bad input it is; lets callers (and tests) tell problems apart without parsing
/// messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InputProblem {
    Gzip,
    Json,
    MissingField,
    WrongType,
    MissingFrame,
    FrameCountMismatch,
    BadAction,
    EmptyInstruction,
    DuplicateEpisode,
    UnreadableImage,
    PathEscapesRoot,
    InconsistentRecords,
    BadSourceSpec,
    /// A recording (ROS 2 bag) that cannot be read: a corrupt chunk, an undecodable message.
    BadRecording,
    /// A recording without a topic it needs (camera, pose), or with several to choose from.
    MissingTopic,
    /// A recording with a gap in time longer than allowed (pose, or camera at a step).
    TimeGap,
    /// A pose that is not finite, or that jumps farther than allowed from the one before it.
    PoseJump,
    /// A table file (parquet) that cannot be read, or lacks a column it needs.
    BadTable,
    /// A file the layout requires is not there.
    MissingFile,
}

impl InputProblem {
    pub fn as_str(self) -> &'static str {
        match self {
            InputProblem::Gzip => "gzip",
            InputProblem::Json => "json",
            InputProblem::MissingField => "missing_field",
            InputProblem::WrongType => "wrong_type",
            InputProblem::MissingFrame => "missing_frame",
            InputProblem::FrameCountMismatch => "frame_count_mismatch",
            InputProblem::BadAction => "bad_action",
            InputProblem::EmptyInstruction => "empty_instruction",
            InputProblem::DuplicateEpisode => "duplicate_episode",
            InputProblem::UnreadableImage => "unreadable_image",
            InputProblem::PathEscapesRoot => "path_escapes_root",
            InputProblem::InconsistentRecords => "inconsistent_records",
            InputProblem::BadSourceSpec => "bad_source_spec",
            InputProblem::BadRecording => "bad_recording",
            InputProblem::MissingTopic => "missing_topic",
            InputProblem::TimeGap => "time_gap",
            InputProblem::PoseJump => "pose_jump",
            InputProblem::BadTable => "bad_table",
            InputProblem::MissingFile => "missing_file",
        }
    }
}

/// What is wrong with a dataset (or feature cache) on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CorruptProblem {
    /// Stored bytes do not match the checksum recorded for them.
    Checksum,
    /// A record points past the end of its file, or a file is shorter than recorded.
    Truncated,
    /// A file that is not what it should be (bad magic, version, JSON, shape).
    Format,
    /// Two parts of the dataset disagree (counts, ids, sizes).
    Mismatch,
    /// A feature cache made for another dataset (or another build of this one).
    Stale,
    /// Written by an older fnav that did not record checksums: rebuild to read it verified.
    Unverifiable,
}

impl CorruptProblem {
    pub fn as_str(self) -> &'static str {
        match self {
            CorruptProblem::Checksum => "checksum",
            CorruptProblem::Truncated => "truncated",
            CorruptProblem::Format => "format",
            CorruptProblem::Mismatch => "mismatch",
            CorruptProblem::Stale => "stale",
            CorruptProblem::Unverifiable => "unverifiable",
        }
    }
}

/// A dataset file that does not match what the dataset recorded about it, with where: the file,
/// the byte offset, and the sample or frame being read.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Corruption {
    pub problem: CorruptProblem,
    pub file: PathBuf,
    pub offset: Option<u64>,
    pub sample: Option<u64>,
    pub frame: Option<u64>,
    pub message: String,
}

impl Corruption {
    pub fn new(problem: CorruptProblem, file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Corruption {
            problem,
            file: file.as_ref().to_path_buf(),
            offset: None,
            sample: None,
            frame: None,
            message: message.into(),
        }
    }

    pub fn offset(mut self, offset: u64) -> Self {
        self.offset = Some(offset);
        self
    }

    pub fn sample(mut self, sample: u64) -> Self {
        self.sample = Some(sample);
        self
    }

    pub fn frame(mut self, frame: u64) -> Self {
        self.frame = Some(frame);
        self
    }
}

impl fmt::Display for Corruption {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(offset) = self.offset {
            write!(f, " at byte {offset}")?;
        }
        if let Some(sample) = self.sample {
            write!(f, ", sample {sample}")?;
        }
        if let Some(frame) = self.frame {
            write!(f, ", frame {frame}")?;
        }
        write!(f, ": {}", self.message)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FnavError {
    /// Bad input data: the build refuses it (or skips it with on_error = skip).
    #[error("{location}: {message}")]
    Input { problem: InputProblem, location: Location, message: String },

    /// One image of a batch does not decode; `index` is its position in the batch, so the
    /// caller (which knows what the batch holds) can name the sample and frame.
    #[error("image {index} of the batch: {message}")]
    BadImage { index: usize, message: String },

    /// A file operation failed; the kind (not found, permission, ...) is in `source`.
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },

    #[error("{path} already holds a dataset (manifest.json)")]
    DatasetExists { path: PathBuf },

    #[error("{path} is not an fnav dataset: {reason}")]
    NotADataset { path: PathBuf, reason: String },

    /// A dataset on disk that does not match its manifest, index or checksums.
    #[error("{0}")]
    Corrupt(Box<Corruption>),

    /// An option (argument) with a value the library cannot use; `option` is its API name.
    #[error("{option}: {message}")]
    InvalidOption { option: &'static str, message: String },

    /// Something asked for by name that does not exist (a feature cache).
    #[error("{message}")]
    NotFound { what: &'static str, name: String, message: String },

    /// The operating system refused a resource: memory maps, thread pools, shared memory.
    #[error("{message}: {source}")]
    Resource { message: String, source: std::io::Error },

    /// A feature encoder's output that cannot be stored (wrong shape, non-finite values).
    #[error("{0}")]
    EncoderOutput(String),

    /// A shared-memory batch whose slot changed hands before it was read: the batch is lost.
    #[error("shared slot {slot}: {message}")]
    LostSlot { slot: usize, message: String },

    /// An API called in a way it cannot be (overlapping outputs, memory something else can
    /// see, an object used after it was finished).
    #[error("{0}")]
    Misuse(String),

    #[error("{index} is out of range (the dataset has {len} {what})")]
    OutOfRange { what: &'static str, index: u64, len: u64 },

    /// A long call stopped at a safe point because its caller asked it to (a signal); `at` says
    /// where, and what became of the work done so far.
    #[error("stopped {at}")]
    Interrupted { at: String },
}

pub type Result<T, E = FnavError> = std::result::Result<T, E>;

impl From<Corruption> for FnavError {
    fn from(c: Corruption) -> Self {
        FnavError::Corrupt(Box::new(c))
    }
}

impl FnavError {
    pub fn input(problem: InputProblem, location: Location, message: impl Into<String>) -> Self {
        FnavError::Input { problem, location, message: message.into() }
    }

    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        FnavError::Io { path: path.as_ref().to_path_buf(), source }
    }

    pub fn corrupt(problem: CorruptProblem, path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Corruption::new(problem, path, message).into()
    }

    pub fn option(option: &'static str, message: impl Into<String>) -> Self {
        FnavError::InvalidOption { option, message: message.into() }
    }

    /// The OS error behind a failed system call (errno), with what was being done.
    pub fn resource(message: impl Into<String>) -> Self {
        FnavError::Resource { message: message.into(), source: std::io::Error::last_os_error() }
    }

    /// The input problem, if this error is about bad input.
    pub fn problem(&self) -> Option<InputProblem> {
        match self {
            FnavError::Input { problem, .. } => Some(*problem),
            FnavError::BadImage { .. } => Some(InputProblem::UnreadableImage),
            _ => None,
        }
    }
}

/// Attaches the path to an I/O error.
pub trait IoContext<T> {
    fn at(self, path: impl AsRef<Path>) -> Result<T>;
}

impl<T> IoContext<T> for std::result::Result<T, std::io::Error> {
    fn at(self, path: impl AsRef<Path>) -> Result<T> {
        self.map_err(|e| FnavError::io(path, e))
    }
}
