//! Memory maps of dataset files, in one place with the rule they rely on.
//!
//! The rule: while a shared reference (`&[u8]`) lives, the bytes behind it must not change; a
//! mapped file that someone writes in place breaks it, which in Rust is undefined behaviour, not
//! just stale data. So a file is mapped as a slice only when fnav never writes it in place once
//! readers can see it: shards and index files are written under temporary names, synced and
//! renamed into place, and a rebuild unlinks them (an open map keeps the old inode, unchanged).
//!
//! The feature cache's `targets.npy` and row checksums are the exception (a resumed encode writes
//! rows of unfinished blocks in place while a training run may read the finished ones), so they
//! are mapped raw ([`map_raw`]): no slice over the whole file ever exists, only copies of rows
//! whose valid flag is set, and a valid row is never written again (the writer refuses to).

use std::fs::File;
use std::path::Path;

use crate::error::{FnavError, Result};

fn map_failed(path: &Path, source: std::io::Error) -> FnavError {
    FnavError::Resource { message: format!("cannot memory-map {}", path.display()), source }
}

/// A read-only map of a dataset file that is never written in place while visible (see the
/// module doc).
pub fn map_immutable(file: &File, path: &Path) -> Result<memmap2::Mmap> {
    // SAFETY: memmap2 requires that the mapped file is not modified while the map lives (the
    // bytes behind the `&[u8]` it derefs to must not change). Callers map only shards, index
    // files and files fnav has finished writing: they are replaced by rename and removed by
    // unlink, never written in place (module doc).
    unsafe { memmap2::Mmap::map(file) }.map_err(|e| map_failed(path, e))
}

/// A read-only map as a raw pointer, for files whose unfinished parts are written in place.
/// `populate` maps every page up front (`MAP_POPULATE`): for the small per-frame side tables
/// (validity, checksums), which random reads would otherwise fault in one page per row.
pub fn map_raw(file: &File, path: &Path, populate: bool) -> Result<memmap2::MmapRaw> {
    let mut options = memmap2::MmapOptions::new();
    if populate {
        options.populate();
    }
    options.map_raw_read_only(file).map_err(|e| map_failed(path, e))
}
