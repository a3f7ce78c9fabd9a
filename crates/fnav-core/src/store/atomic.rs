//! Files that appear whole or not at all: written under a temporary name beside the final one
//! (`.NAME.tmp`) and renamed into place once complete. Dropped before that (an error such as a
//! full disk, a stop), the temporary file is removed, so a failed write leaves neither half a
//! file nor the space it took. A process killed outright leaves the temporary file; nothing reads
//! `.tmp` files, and the next write of the same file replaces it.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::error::{IoContext, Result};

pub struct TempFile {
    tmp: PathBuf,
    path: PathBuf,
    committed: bool,
}

impl TempFile {
    /// The temporary name of `path`, nothing created yet.
    pub fn for_path(path: impl Into<PathBuf>) -> Self {
        let path = path.into();
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        TempFile { tmp: path.with_file_name(format!(".{name}.tmp")), path, committed: false }
    }

    /// Creates (or truncates) the temporary file for writing.
    pub fn create(&self) -> Result<File> {
        File::create(&self.tmp).at(&self.tmp)
    }

    /// The temporary file's path: what errors while writing name.
    pub fn tmp(&self) -> &Path {
        &self.tmp
    }

    /// Renames the written file into place. The caller syncs it first if it must be durable.
    pub fn commit(mut self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.path).at(&self.path)?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for TempFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Writes `bytes` to `path` durably, through a temporary file and a rename.
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let temp = TempFile::for_path(path);
    let mut file = temp.create()?;
    file.write_all(bytes).and_then(|_| file.sync_all()).at(temp.tmp())?;
    drop(file);
    temp.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_committed_file_replaces_the_old_one_and_leaves_no_temporary() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join("meta.json");
        std::fs::write(&path, b"old").unwrap();
        write_file(&path, b"new").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"new");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn a_write_abandoned_before_the_rename_leaves_the_old_file_and_no_temporary() {
        let dir = crate::readers::spill::ScratchDir::create().unwrap();
        let path = dir.path().join("shard.mcap");
        std::fs::write(&path, b"complete").unwrap();
        {
            let temp = TempFile::for_path(&path);
            temp.create().unwrap().write_all(b"half").unwrap();
            assert!(temp.tmp().exists());
        }
        assert_eq!(std::fs::read(&path).unwrap(), b"complete");
        assert!(!dir.path().join(".shard.mcap.tmp").exists());
    }
}
