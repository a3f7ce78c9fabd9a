//! The output directory while a build or a merge writes it: refused if it holds a dataset (unless
//! overwriting), and complete or absent once the call ends.

use std::path::Path;

use crate::error::{FnavError, IoContext, Result};
use crate::store::{manifest, shard};

/// What a stop once the output is being written says: see [`Output`].
pub(crate) const REMOVED: &str = "the output is removed";

/// Refuses an existing dataset unless `overwrite`; nothing is written yet.
pub(crate) fn check_output(out: &Path, overwrite: bool) -> Result<()> {
    if out.join(manifest::MANIFEST_FILE).exists() && !overwrite {
        return Err(FnavError::DatasetExists { path: out.to_path_buf() });
    }
    if out.exists() && !out.is_dir() {
        return Err(FnavError::option("out", format!("{} exists and is not a directory", out.display())));
    }
    Ok(())
}

/// The output directory while a build or merge writes it: once prepared ([`prepare_output`]),
/// dropped before [`Output::finished`] (an error, a full disk, a stop) it removes the shards and
/// index written (and the directory, if this made it and it is empty): the output is complete or
/// absent, and a failed write does not keep the space it took.
pub(crate) struct Output<'a> {
    out: &'a Path,
    existed: bool,
    finished: bool,
}

impl<'a> Output<'a> {
    pub(crate) fn prepare(out: &'a Path) -> Result<Self> {
        let output = Output { out, existed: out.exists(), finished: false };
        prepare_output(out)?;
        Ok(output)
    }

    /// Called once the manifest is in place: the output is the dataset.
    pub(crate) fn finished(mut self) {
        self.finished = true;
    }
}

impl Drop for Output<'_> {
    fn drop(&mut self) {
        if self.finished {
            return;
        }
        for dir in [shard::shards_dir(self.out), self.out.join("index")] {
            let _ = std::fs::remove_dir_all(&dir);
        }
        if !self.existed {
            let _ = std::fs::remove_dir(self.out);
        }
    }
}

/// Removes the old manifest first (so a failed rebuild is never mistaken for a dataset), then
/// the old shards and index. Anything else in the directory is left alone.
fn prepare_output(out: &Path) -> Result<()> {
    let manifest_path = out.join(manifest::MANIFEST_FILE);
    if manifest_path.exists() {
        std::fs::remove_file(&manifest_path).at(&manifest_path)?;
    }
    for dir in [shard::shards_dir(out), out.join("index")] {
        if dir.exists() {
            std::fs::remove_dir_all(&dir).at(&dir)?;
        }
        std::fs::create_dir_all(&dir).at(&dir)?;
    }
    Ok(())
}
