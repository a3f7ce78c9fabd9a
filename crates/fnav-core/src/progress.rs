//! Progress of a long call (a build, a merge, a feature pass, a verify), reported per stage, and
//! the caller's way to stop it at the call's next safe point.

use crate::error::{FnavError, Result};

/// Progress of a long call, reported per stage, and the caller's way to stop it. Implementations
/// must be cheap: `advance` and `stop_requested` are called from worker threads once per frame
/// or trajectory.
pub trait Progress: Sync {
    fn stage(&self, name: &str, total: u64);
    fn advance(&self, done: u64);
    /// True once the caller wants the call to stop (a signal): the call then returns
    /// [`FnavError::Interrupted`] from its next safe point.
    fn stop_requested(&self) -> bool {
        false
    }
}

/// [`FnavError::Interrupted`] (stopped `at`) if the caller asked to stop; called at safe points.
pub fn check_stop(progress: &dyn Progress, at: impl FnOnce() -> String) -> Result<()> {
    if progress.stop_requested() {
        Err(FnavError::Interrupted { at: at() })
    } else {
        Ok(())
    }
}

pub struct NoProgress;

impl Progress for NoProgress {
    fn stage(&self, _: &str, _: u64) {}
    fn advance(&self, _: u64) {}
}

/// What a stop while reading or checking says: the output is not touched before the shards.
pub(crate) const NOTHING_WRITTEN: &str = "nothing was written";
