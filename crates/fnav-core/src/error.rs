//! One error type for the core. Every variant that comes from bad input names the file, the
//! record and the field, so a user can find the problem without reading our code.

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
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FnavError {
    /// Bad input data: the build refuses it (or skips it with `--on-error skip`).
    #[error("{location}: {message}")]
    Input { problem: InputProblem, location: Location, message: String },

    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },

    #[error("{path} already holds a dataset (manifest.json); pass --overwrite to replace it")]
    DatasetExists { path: PathBuf },

    #[error("{path} is not an fnav dataset: {reason}")]
    NotADataset { path: PathBuf, reason: String },

    /// A dataset on disk that does not match its manifest or index.
    #[error("{path}: {message}")]
    Corrupt { path: PathBuf, message: String },

    #[error("invalid option: {0}")]
    InvalidOption(String),

    #[error("{index} is out of range (the dataset has {len} {what})")]
    OutOfRange { what: &'static str, index: u64, len: u64 },
}

pub type Result<T, E = FnavError> = std::result::Result<T, E>;

impl FnavError {
    pub fn input(problem: InputProblem, location: Location, message: impl Into<String>) -> Self {
        FnavError::Input { problem, location, message: message.into() }
    }

    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        FnavError::Io { path: path.as_ref().to_path_buf(), source }
    }

    pub fn corrupt(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        FnavError::Corrupt { path: path.as_ref().to_path_buf(), message: message.into() }
    }

    /// The input problem, if this error is about bad input.
    pub fn problem(&self) -> Option<InputProblem> {
        match self {
            FnavError::Input { problem, .. } => Some(*problem),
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
