//! The spatial-feature target cache: one directory per encoder under `features/<name>/` with
//! `targets.npy` (float16 `[n_frames, dim]`, opens with `np.load(mmap_mode="r")`), `valid.npy`
//! (uint8 per frame), `checks.npy` (uint32 per frame: the checksum of the row, checked on every
//! read), `stats.npy` (float32 `[2, dim]`: per-dimension mean and std) and `meta.json`. Written
//! in blocks of frames; a block is marked valid only after its rows and checksums are on disk, so
//! a killed or failed run never leaves a valid block that is not, and a rerun resumes. A valid
//! row is never written again, so readers may read valid rows while a resumed encode writes the
//! others (see [`crate::store::mapped`]).
//!
//! Why one module of ~830 lines: the cache's format, writer and reader must agree byte for byte
//! (headers, validity and checksums), so they live together; the statistics over it are
//! `stats`.

use std::fs::{File, OpenOptions};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU8, Ordering};

use half::f16;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{CorruptProblem, Corruption, FnavError, IoContext, Result};
use crate::progress::{check_stop, Progress};
use crate::store::checksum;
use crate::store::manifest::{self, Manifest};

pub const FEATURES_DIR: &str = "features";
pub const META_FILE: &str = "meta.json";
pub const TARGETS_FILE: &str = "targets.npy";
pub const VALID_FILE: &str = "valid.npy";
pub const CHECKS_FILE: &str = "checks.npy";
pub const STATS_FILE: &str = "stats.npy";
pub const FORMAT: &str = "fnav-features";
/// 2: every row has a checksum in `checks.npy`. Version 1 caches are refused (re-encode them).
pub const FORMAT_VERSION: u32 = 2;
pub const DEFAULT_BLOCK_FRAMES: u64 = 4096;
/// Pooling threads: 0 means one per core.
pub const DEFAULT_THREADS: usize = 0;
pub const POOLINGS: [&str; 2] = ["mean", "mean+rms"];

/// What an encoder declares about the features it makes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpec {
    pub encoder: String,
    pub layer: String,
    /// Input geometry and preprocessing, as the encoder declares it.
    pub input: serde_json::Value,
    /// `mean` or `mean+rms` (mean over patches, then RMS normalisation).
    pub pooling: String,
    pub dim: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMeta {
    pub format: String,
    pub version: u32,
    pub name: String,
    #[serde(flatten)]
    pub spec: FeatureSpec,
    pub dtype: String,
    pub frames: u64,
    pub block_frames: u64,
    /// The `dataset_id` of the dataset the frames belong to.
    pub dataset_id: String,
    pub complete: bool,
    /// The checksum of `stats.npy`, written once the cache is complete.
    pub stats_checksum: Option<String>,
    /// The covariance, its eigendecomposition and whitening matrix, once `stats::feature_stats` has
    /// computed them (absent before, and in caches written by older versions).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub covariance: Option<CovarianceMeta>,
}

/// What `meta.json` records about the second-order statistics (its `covariance` field), which
/// [`crate::features::stats`] computes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CovarianceMeta {
    /// Valid rows the statistics are over.
    pub rows: u64,
    pub ddof: u64,
    /// The regulariser of the whitening matrix (and of [`FeatureStore::pca`]).
    pub eps: f64,
    /// The `dataset_id` of the dataset whose cache they were computed from.
    pub dataset_id: String,
    pub method: String,
    pub covariance_checksum: String,
    pub whitening_checksum: String,
    pub eigenvalues_checksum: String,
    pub eigenvectors_checksum: String,
}

pub fn cache_dir(dataset: &Path, name: &str) -> PathBuf {
    dataset.join(FEATURES_DIR).join(name)
}

/// Names of the feature caches of a dataset, sorted.
pub fn list_caches(dataset: &Path) -> Result<Vec<String>> {
    let dir = dataset.join(FEATURES_DIR);
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    let mut names = Vec::new();
    for entry in std::fs::read_dir(&dir).at(&dir)? {
        let entry = entry.at(&dir)?;
        if entry.path().join(META_FILE).is_file() {
            names.push(entry.file_name().to_string_lossy().into_owned());
        }
    }
    names.sort();
    Ok(names)
}

pub(crate) fn read_meta(dir: &Path) -> Result<FeatureMeta> {
    let path = dir.join(META_FILE);
    let bytes = std::fs::read(&path).at(&path)?;
    let value: serde_json::Value = serde_json::from_slice(&bytes)
        .map_err(|e| FnavError::corrupt(CorruptProblem::Format, &path, format!("unreadable feature metadata: {e}")))?;
    let version = value.get("version").and_then(|v| v.as_u64()).unwrap_or(0);
    if version < FORMAT_VERSION as u64 {
        return Err(FnavError::corrupt(
            CorruptProblem::Unverifiable,
            dir,
            format!(
                "feature cache format v{version} was written by an older fnav without row checksums, so its \
                 rows cannot be verified; encode it again"
            ),
        ));
    }
    serde_json::from_value(value)
        .map_err(|e| FnavError::corrupt(CorruptProblem::Format, &path, format!("unreadable feature metadata: {e}")))
}

pub(crate) fn write_meta(dir: &Path, meta: &FeatureMeta) -> Result<()> {
    #[allow(clippy::expect_used)] // a struct of strings and numbers: serialising cannot fail
    let mut bytes = serde_json::to_vec_pretty(meta).expect("feature metadata serialises");
    bytes.push(b'\n');
    crate::store::atomic::write_file(&dir.join(META_FILE), &bytes)
}

/// The `.npy` v1.0 header for a C-ordered array, padded so the data starts 64-byte aligned.
pub fn npy_header(descr: &str, shape: &[u64]) -> Vec<u8> {
    npy_header_aligned(descr, shape, 64)
}

/// Targets start on a page boundary, so a 4 KiB row (2048 float16) is one page, not two.
const TARGETS_ALIGN: usize = 4096;

fn targets_header(meta: &FeatureMeta) -> Vec<u8> {
    npy_header_aligned("<f2", &[meta.frames, meta.spec.dim as u64], TARGETS_ALIGN)
}

/// The `.npy` v1.0 header, padded with spaces so the data starts at a multiple of `align`.
pub fn npy_header_aligned(descr: &str, shape: &[u64], align: usize) -> Vec<u8> {
    let dims = match shape {
        [n] => format!("({n},)"),
        _ => format!("({})", shape.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")),
    };
    let dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    let unpadded = 10 + dict.len() + 1;
    let total = unpadded.div_ceil(align) * align;
    let mut header = Vec::with_capacity(total);
    header.extend(b"\x93NUMPY\x01\x00");
    header.extend(((total - 10) as u16).to_le_bytes());
    header.extend(dict.as_bytes());
    header.resize(total - 1, b' ');
    header.push(b'\n');
    header
}

/// Mean over patches (`patches` is `[n, n_patches, dim]`), optionally RMS-normalised, for each
/// of the `n` frames, on `pool`'s threads.
pub fn pool_patches(
    pool: &rayon::ThreadPool,
    patches: &[f32],
    n: usize,
    n_patches: usize,
    dim: usize,
    rms_norm: bool,
) -> Vec<f32> {
    assert_eq!(patches.len(), n * n_patches * dim, "patches must be [n, n_patches, dim]");
    let mut out = vec![0f32; n * dim];
    pool.install(|| {
        out.par_chunks_mut(dim).zip(patches.par_chunks(n_patches * dim)).for_each(|(row, frame)| {
            for patch in frame.chunks_exact(dim) {
                for (acc, x) in row.iter_mut().zip(patch) {
                    *acc += *x;
                }
            }
            let scale = 1.0 / n_patches as f32;
            row.iter_mut().for_each(|v| *v *= scale);
            if rms_norm {
                let rms = (row.iter().map(|v| v * v).sum::<f32>() / dim as f32 + 1e-6).sqrt();
                row.iter_mut().for_each(|v| *v /= rms);
            }
        });
    });
    out
}

/// Writes a cache block by block; resumes an unfinished cache with the same spec.
pub struct FeatureWriter {
    dir: PathBuf,
    meta: FeatureMeta,
    targets: File,
    valid: File,
    checks: File,
    header_len: u64,
    valid_header_len: u64,
    checks_header_len: u64,
    /// Rows written in this run (or found valid), per frame.
    written: Vec<bool>,
    /// Rows marked valid on disk: readers may be reading them, so they are never written again.
    committed: Vec<bool>,
    pool: rayon::ThreadPool,
}

fn valid_header(frames: u64) -> Vec<u8> {
    npy_header("|u1", &[frames])
}

fn checks_header(frames: u64) -> Vec<u8> {
    npy_header("<u4", &[frames])
}

impl FeatureWriter {
    /// Opens `features/<name>` of the dataset at `root` for writing: creates it, or resumes it
    /// when it exists with the same spec and dataset (unless `overwrite`, which starts afresh).
    pub fn open(
        root: &Path,
        name: &str,
        spec: FeatureSpec,
        block_frames: u64,
        threads: usize,
        overwrite: bool,
    ) -> Result<Self> {
        check_name(name)?;
        if spec.dim == 0 {
            return Err(FnavError::option("feature_dim", "must be positive"));
        }
        if block_frames == 0 {
            return Err(FnavError::option("block_frames", "must be positive"));
        }
        if !POOLINGS.contains(&spec.pooling.as_str()) {
            return Err(FnavError::option("pooling", format!("`{}` is not one of {POOLINGS:?}", spec.pooling)));
        }
        let manifest = Manifest::read(root)?;
        let dir = cache_dir(root, name);
        let mut meta = FeatureMeta {
            format: FORMAT.to_string(),
            version: FORMAT_VERSION,
            name: name.to_string(),
            spec,
            dtype: "float16".to_string(),
            frames: manifest.counts.frames,
            block_frames,
            dataset_id: manifest.dataset_id.clone(),
            complete: false,
            stats_checksum: None,
            covariance: None,
        };
        if overwrite && dir.exists() {
            // Unlinked files stay intact for readers that still map them.
            std::fs::remove_dir_all(&dir).at(&dir)?;
        }
        let resume = dir.join(META_FILE).exists();
        if resume {
            let old = read_meta(&dir)?;
            if old.dataset_id != meta.dataset_id {
                return Err(FnavError::corrupt(
                    CorruptProblem::Stale,
                    &dir,
                    format!(
                        "this cache was made for dataset {}, not {} (the dataset was rebuilt); start it afresh",
                        old.dataset_id, meta.dataset_id
                    ),
                ));
            }
            if old.spec != meta.spec || old.block_frames != meta.block_frames || old.frames != meta.frames {
                return Err(FnavError::option(
                    "name",
                    format!(
                        "feature cache `{name}` exists with other settings ({} / {} / dim {} / block {})",
                        old.spec.encoder, old.spec.pooling, old.spec.dim, old.block_frames
                    ),
                ));
            }
            // Valid rows are never written again, so statistics of a complete cache stay true.
            meta.covariance = old.covariance;
        } else {
            std::fs::create_dir_all(&dir).at(&dir)?;
        }
        let targets_header = targets_header(&meta);
        let valid_header = valid_header(meta.frames);
        let checks_header = checks_header(meta.frames);
        // A new cache starts from empty files: one left by a creation that failed before its
        // meta.json (a full disk) is never taken for rows.
        let open_rw = |name: &str| {
            let path = dir.join(name);
            OpenOptions::new().read(true).write(true).create(true).truncate(!resume).open(&path).at(&path)
        };
        let targets = open_rw(TARGETS_FILE)?;
        let valid = open_rw(VALID_FILE)?;
        let checks = open_rw(CHECKS_FILE)?;
        let mut committed = vec![false; meta.frames as usize];
        if resume {
            let mut flags = vec![0u8; meta.frames as usize];
            valid.read_exact_at(&mut flags, valid_header.len() as u64).at(dir.join(VALID_FILE))?;
            for (c, f) in committed.iter_mut().zip(&flags) {
                *c = *f == 1;
            }
        } else {
            // Full size up front, so readers always map [frames, dim]; rows fill in. The targets
            // stay sparse (a row is read once valid, so once written); the mask and checksums are
            // written out, as readers map them whole: on tmpfs a read of a hole takes a page, which
            // a full disk cannot give (SIGBUS).
            let sized = [
                (&targets, TARGETS_FILE, &targets_header, meta.frames * meta.spec.dim as u64 * 2, false),
                (&valid, VALID_FILE, &valid_header, meta.frames, true),
                (&checks, CHECKS_FILE, &checks_header, meta.frames * 4, true),
            ];
            for (file, name, header, body, written) in sized {
                let path = dir.join(name);
                file.write_all_at(header, 0).at(&path)?;
                if written {
                    file.write_all_at(&vec![0u8; body as usize], header.len() as u64).at(&path)?;
                } else {
                    file.set_len(header.len() as u64 + body).at(&path)?;
                }
                file.sync_all().at(&path)?;
            }
            write_meta(&dir, &meta)?;
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("fnav-features-{i}"))
            .build()
            .map_err(|e| FnavError::Resource {
                message: format!("cannot start {threads} pooling threads"),
                source: std::io::Error::other(e),
            })?;
        Ok(FeatureWriter {
            dir,
            header_len: targets_header.len() as u64,
            valid_header_len: valid_header.len() as u64,
            checks_header_len: checks_header.len() as u64,
            meta,
            targets,
            valid,
            checks,
            written: committed.clone(),
            committed,
            pool,
        })
    }

    pub fn meta(&self) -> &FeatureMeta {
        &self.meta
    }

    pub fn num_blocks(&self) -> u64 {
        self.meta.frames.div_ceil(self.meta.block_frames)
    }

    /// Frames `[start, end)` of block `b`.
    pub fn block_range(&self, b: u64) -> (u64, u64) {
        let start = b * self.meta.block_frames;
        (start, (start + self.meta.block_frames).min(self.meta.frames))
    }

    /// Blocks not yet valid on disk.
    pub fn pending_blocks(&self) -> Vec<u64> {
        (0..self.num_blocks())
            .filter(|&b| {
                let (start, end) = self.block_range(b);
                !self.committed[start as usize..end as usize].iter().all(|c| *c)
            })
            .collect()
    }

    /// Pools `[n, n_patches, dim]` patch features and writes them as frames `first..first+n`.
    pub fn write_patches(&mut self, first: u64, patches: &[f32], n: usize, n_patches: usize) -> Result<()> {
        let dim = self.meta.spec.dim as usize;
        if n_patches == 0 || patches.len() != n * n_patches * dim {
            return Err(FnavError::EncoderOutput(format!(
                "encoder output for frames {first}..{}: {} values, expected [{n}, {n_patches}, {dim}]",
                first + n as u64,
                patches.len()
            )));
        }
        let rms = self.meta.spec.pooling == "mean+rms";
        let pooled = pool_patches(&self.pool, patches, n, n_patches, dim, rms);
        self.write_pooled(first, &pooled)
    }

    /// Writes already pooled `[n, dim]` rows as frames `first..first+n`, with their checksums.
    pub fn write_pooled(&mut self, first: u64, rows: &[f32]) -> Result<()> {
        let dim = self.meta.spec.dim as usize;
        if !rows.len().is_multiple_of(dim) {
            return Err(FnavError::EncoderOutput(format!(
                "{} values is not a whole number of {dim}-d rows",
                rows.len()
            )));
        }
        let n = rows.len() / dim;
        let end = first + n as u64;
        if end > self.meta.frames {
            return Err(FnavError::OutOfRange { what: "frames", index: end - 1, len: self.meta.frames });
        }
        if let Some(k) = self.committed[first as usize..end as usize].iter().position(|c| *c) {
            return Err(FnavError::Misuse(format!(
                "frame {} of feature cache `{}` is already valid; a valid row is never written again \
                 (readers may be reading it)",
                first + k as u64,
                self.meta.name
            )));
        }
        if let Some(bad) = rows.iter().position(|v| !v.is_finite()) {
            let frame = first + (bad / dim) as u64;
            return Err(FnavError::EncoderOutput(format!(
                "encoder `{}` gave {} for frame {frame} (dimension {}); refusing to store non-finite targets",
                self.meta.spec.encoder,
                rows[bad],
                bad % dim
            )));
        }
        let mut bytes = Vec::with_capacity(rows.len() * 2);
        for v in rows {
            bytes.extend(f16::from_f32(*v).to_le_bytes());
        }
        let checks: Vec<u8> = bytes.chunks_exact(dim * 2).flat_map(|row| checksum::of(row).to_le_bytes()).collect();
        let path = self.dir.join(TARGETS_FILE);
        self.targets.write_all_at(&bytes, self.header_len + first * dim as u64 * 2).at(&path)?;
        let path = self.dir.join(CHECKS_FILE);
        self.checks.write_all_at(&checks, self.checks_header_len + first * 4).at(&path)?;
        self.written[first as usize..end as usize].iter_mut().for_each(|w| *w = true);
        Ok(())
    }

    /// Makes block `b`'s rows and checksums durable, then marks it valid. Refuses a block with
    /// unwritten rows.
    pub fn commit_block(&mut self, b: u64) -> Result<()> {
        let (start, end) = self.block_range(b);
        if let Some(missing) = self.written[start as usize..end as usize].iter().position(|w| !*w) {
            return Err(FnavError::Misuse(format!("block {b}: frame {} was never written", start + missing as u64)));
        }
        self.targets.sync_data().at(self.dir.join(TARGETS_FILE))?;
        self.checks.sync_data().at(self.dir.join(CHECKS_FILE))?;
        let flags = vec![1u8; (end - start) as usize];
        let path = self.dir.join(VALID_FILE);
        self.valid.write_all_at(&flags, self.valid_header_len + start).at(&path)?;
        self.valid.sync_data().at(&path)?;
        self.committed[start as usize..end as usize].iter_mut().for_each(|c| *c = true);
        Ok(())
    }

    /// When every block is valid: per-dimension statistics (their checksum in `meta.json`) and
    /// `complete`. Returns the metadata either way. A stop asked of `progress` leaves the cache
    /// incomplete, its blocks valid; finishing again computes the statistics.
    pub fn finish(mut self, progress: &dyn Progress) -> Result<FeatureMeta> {
        if !self.pending_blocks().is_empty() {
            return Ok(self.meta);
        }
        let dim = self.meta.spec.dim as u64;
        let store = FeatureStore::open_dir(&self.dir, &self.meta)?;
        let (mean, std) = store.statistics(progress)?;
        let mut stats = npy_header("<f4", &[2, dim]);
        for v in mean.iter().chain(&std) {
            stats.extend(v.to_le_bytes());
        }
        crate::store::atomic::write_file(&self.dir.join(STATS_FILE), &stats)?;
        self.meta.complete = true;
        self.meta.stats_checksum = Some(manifest::crc_hex(checksum::of(&stats)));
        write_meta(&self.dir, &self.meta)?;
        Ok(self.meta)
    }
}

fn check_name(name: &str) -> Result<()> {
    let ok = !name.is_empty()
        && name.bytes().all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
        && !name.starts_with('.');
    if ok {
        Ok(())
    } else {
        Err(FnavError::option("name", format!("feature cache name `{name}` must be letters, digits, '-', '_' or '.'")))
    }
}

/// A file of the cache mapped raw, with the length of its `.npy` header.
struct RawFile {
    map: memmap2::MmapRaw,
    header: usize,
    path: PathBuf,
}

impl RawFile {
    fn open(dir: &Path, name: &str, header: usize, body: usize, populate: bool) -> Result<Self> {
        let path = dir.join(name);
        let file = File::open(&path).at(&path)?;
        let map = crate::store::mapped::map_raw(&file, &path, populate)?;
        if map.len() != header + body {
            return Err(FnavError::corrupt(
                CorruptProblem::Truncated,
                &path,
                format!("{} bytes, expected {} for this cache's frame count", map.len(), header + body),
            ));
        }
        Ok(RawFile { map, header, path })
    }

    /// Copies `out.len()` bytes at `offset` past the header. The caller guarantees the range is
    /// inside the file and is not being written (see [`crate::store::mapped`]).
    fn copy_out(&self, offset: usize, out: &mut [u8]) {
        assert!(self.header + offset + out.len() <= self.map.len(), "read past the mapped file");
        // SAFETY: the range is inside the mapping (asserted), `out` is our own memory, so they do
        // not overlap; the bytes are not written while we copy (the caller's guarantee: rows and
        // checksums of valid frames are never written again).
        unsafe {
            std::ptr::copy_nonoverlapping(self.map.as_ptr().add(self.header + offset), out.as_mut_ptr(), out.len())
        }
    }

    /// [`RawFile::copy_out`] that also returns the checksum of the bytes copied, reading them once.
    fn copy_checked(&self, offset: usize, out: &mut [u8], ahead: Option<*const u8>) -> u32 {
        assert!(self.header + offset + out.len() <= self.map.len(), "read past the mapped file");
        // SAFETY: as in `copy_out`: inside the mapping (asserted), apart from `out`, not written
        // while we copy (the caller's guarantee).
        unsafe { checksum::copy_of(self.map.as_ptr().add(self.header + offset), out, ahead) }
    }
}

/// Read access to a cache: checked rows from the mapped `targets.npy`, the validity mask, and
/// batch gathers by frame id.
pub struct FeatureStore {
    meta: FeatureMeta,
    dir: PathBuf,
    targets: RawFile,
    valid: RawFile,
    checks: RawFile,
}

impl FeatureStore {
    /// Opens `features/<name>` of the dataset at `root`; refuses a cache made for another dataset.
    pub fn open(root: &Path, name: &str) -> Result<Self> {
        check_name(name)?;
        let manifest = Manifest::read(root)?;
        let dir = cache_dir(root, name);
        if !dir.join(META_FILE).exists() {
            let known = list_caches(root)?;
            return Err(FnavError::NotFound {
                what: "feature cache",
                name: name.to_string(),
                message: format!(
                    "{} has no feature cache `{name}` (it has: {})",
                    root.display(),
                    if known.is_empty() { "none".to_string() } else { known.join(", ") }
                ),
            });
        }
        let meta = read_meta(&dir)?;
        if meta.dataset_id != manifest.dataset_id || meta.frames != manifest.counts.frames {
            return Err(FnavError::corrupt(
                CorruptProblem::Stale,
                &dir,
                format!(
                    "feature cache `{name}` was made for dataset {} ({} frames), not this one ({}, {} frames); \
                     encode it again",
                    meta.dataset_id, meta.frames, manifest.dataset_id, manifest.counts.frames
                ),
            ));
        }
        Self::open_dir(&dir, &meta)
    }

    fn open_dir(dir: &Path, meta: &FeatureMeta) -> Result<Self> {
        let frames = meta.frames as usize;
        let row = meta.spec.dim as usize * 2;
        // The checksums (4 bytes a frame: 9.7 MB for 2.43M frames) are mapped in whole at open: a
        // random batch would otherwise take one more page fault per row than an unchecked read
        // (measured, paired gather on first touch: +19% over unchecked without, +16% with).
        Ok(FeatureStore {
            meta: meta.clone(),
            dir: dir.to_path_buf(),
            targets: RawFile::open(dir, TARGETS_FILE, targets_header(meta).len(), frames * row, false)?,
            valid: RawFile::open(dir, VALID_FILE, valid_header(meta.frames).len(), frames, false)?,
            checks: RawFile::open(dir, CHECKS_FILE, checks_header(meta.frames).len(), frames * 4, true)?,
        })
    }

    pub fn meta(&self) -> &FeatureMeta {
        &self.meta
    }

    pub fn dim(&self) -> usize {
        self.meta.spec.dim as usize
    }

    fn row_bytes(&self) -> usize {
        self.dim() * 2
    }

    pub fn is_valid(&self, frame: u64) -> bool {
        if frame >= self.meta.frames {
            return false;
        }
        let at = self.valid.header + frame as usize;
        // SAFETY: `at` is inside the mapping (its length was checked at open and frame < frames);
        // AtomicU8 has the alignment of u8, and an atomic load is sound while a writer changes
        // the flag through the file.
        let flag = unsafe { &*(self.valid.map.as_ptr().add(at) as *const AtomicU8) };
        // Acquire: a flag seen set is followed by reads of the row it publishes.
        flag.load(Ordering::Acquire) == 1
    }

    pub fn valid_count(&self) -> u64 {
        (0..self.meta.frames).filter(|&f| self.is_valid(f)).count() as u64
    }

    /// The cache's directory (`features/<name>`).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Copies valid frame `frame`'s row into `out` and checks it against its checksum. `ahead`:
    /// the frame read next, whose row is prefetched a line per line copied (a hint only).
    pub(crate) fn read_row(&self, frame: u64, out: &mut [u8], ahead: Option<u64>) -> Result<()> {
        let row = self.row_bytes();
        let offset = frame as usize * row;
        let ahead = ahead.filter(|&f| f < self.meta.frames).map(|f| self.row_ptr(f));
        let have = self.targets.copy_checked(offset, out, ahead);
        let mut check = [0u8; 4];
        self.checks.copy_out(frame as usize * 4, &mut check);
        let want = u32::from_le_bytes(check);
        if have != want {
            let c = Corruption::new(
                CorruptProblem::Checksum,
                &self.targets.path,
                format!("the row has checksum {have:08x}, {} recorded {want:08x}", CHECKS_FILE),
            );
            return Err(c.offset((self.targets.header + offset) as u64).frame(frame).into());
        }
        Ok(())
    }

    /// Where frame `frame`'s row is mapped (for prefetching; not dereferenced as is).
    fn row_ptr(&self, frame: u64) -> *const u8 {
        self.targets.map.as_ptr().wrapping_add(self.targets.header + frame as usize * self.row_bytes())
    }

    /// Asks the CPU to start loading the first lines of a row and its checksum into cache; a
    /// hint only. The rest of the row is requested while the row before it is copied (see
    /// [`FeatureStore::read_row`]): spread out like that, the requests do not pile up in the
    /// line-fill buffers, and the next row is in cache when its turn comes. Measured on batches
    /// of 64 random 4 KiB rows of a mapped file: 3-4% slower than an unchecked copy that
    /// prefetches the first lines of the next row, 13% faster than one that does not
    /// (bench/README.md, `bench_verified_reads.py`).
    fn prefetch_row(&self, frame: u64) {
        const LINES: usize = 4;
        #[cfg(target_arch = "x86_64")]
        if frame < self.meta.frames {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            let base = self.row_ptr(frame);
            let check = self.checks.map.as_ptr().wrapping_add(self.checks.header + frame as usize * 4);
            // SAFETY: SSE is part of x86_64; a prefetch reads nothing the program sees and never
            // faults, whatever the address (these lie inside the mapping anyway).
            unsafe {
                for line in (0..self.row_bytes().min(LINES * 64)).step_by(64) {
                    _mm_prefetch::<_MM_HINT_T0>(base.wrapping_add(line) as *const i8);
                }
                _mm_prefetch::<_MM_HINT_T0>(check as *const i8);
            }
        }
    }

    /// The whole `[frames, dim]` float16 array (rows of invalid frames are zero or being written:
    /// consult the mask), as a pointer and a byte length, for a read-only zero-copy export.
    /// Unchecked: call [`FeatureStore::check_rows`] first.
    pub fn data_ptr(&self) -> (*const u8, usize) {
        // SAFETY: the header is inside the mapping (its length was checked at open).
        (unsafe { self.targets.map.as_ptr().add(self.targets.header) }, self.meta.frames as usize * self.row_bytes())
    }

    /// Checks every valid row against its checksum; the first bad one is the error.
    pub fn check_rows(&self) -> Result<()> {
        let mut buf = vec![0u8; self.row_bytes()];
        (0..self.meta.frames).filter(|&f| self.is_valid(f)).try_for_each(|f| self.read_row(f, &mut buf, None))
    }

    /// Copies the rows of `frames` into `out` (`frames.len() * dim` float16 values as bytes),
    /// each checked, zeroing invalid ones, and returns the mask.
    pub fn gather(&self, frames: &[u64], out: &mut [u8]) -> Result<Vec<bool>> {
        let row = self.row_bytes();
        if out.len() != frames.len() * row {
            return Err(FnavError::Misuse(format!(
                "gather output holds {} bytes, expected {}",
                out.len(),
                frames.len() * row
            )));
        }
        let mut mask = Vec::with_capacity(frames.len());
        if let Some(&first) = frames.first() {
            self.prefetch_row(first);
        }
        for (k, (dst, &frame)) in out.chunks_exact_mut(row).zip(frames).enumerate() {
            let next = frames.get(k + 1).copied();
            if let Some(next) = next {
                self.prefetch_row(next);
            }
            if frame >= self.meta.frames {
                return Err(FnavError::OutOfRange { what: "frames", index: frame, len: self.meta.frames });
            }
            if self.is_valid(frame) {
                // The next row streams in from memory while this one is copied and checked.
                self.read_row(frame, dst, next)?;
                mask.push(true);
            } else {
                dst.fill(0);
                mask.push(false);
            }
        }
        Ok(mask)
    }

    /// Per-dimension mean and standard deviation over the valid rows (each checked), reported as
    /// a stage of `progress`, which may stop it.
    pub fn statistics(&self, progress: &dyn Progress) -> Result<(Vec<f32>, Vec<f32>)> {
        const STEP: u64 = 4096;
        let dim = self.dim();
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        let mut n = 0u64;
        let mut row = vec![0u8; self.row_bytes()];
        let mut reported = 0;
        progress.stage("computing statistics", self.meta.frames);
        for frame in 0..self.meta.frames {
            if frame % STEP == 0 {
                progress.advance(frame - reported);
                reported = frame;
                check_stop(progress, || {
                    format!(
                        "while computing the statistics of feature cache `{}`; every block is encoded, only the \
                         statistics are left",
                        self.meta.name
                    )
                })?;
            }
            if !self.is_valid(frame) {
                continue;
            }
            self.read_row(frame, &mut row, None)?;
            for (k, pair) in row.chunks_exact(2).enumerate() {
                let v = f16::from_le_bytes([pair[0], pair[1]]).to_f64();
                sum[k] += v;
                sq[k] += v * v;
            }
            n += 1;
        }
        progress.advance(self.meta.frames - reported);
        let n = n.max(1) as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sq.iter().zip(&sum).map(|(q, s)| ((q / n - (s / n).powi(2)).max(0.0)).sqrt() as f32).collect();
        Ok((mean, std))
    }

    /// The stored `stats.npy` of a complete cache as (mean, std), checked against `meta.json`.
    pub fn stats(&self) -> Result<(Vec<f32>, Vec<f32>)> {
        if !self.meta.complete {
            return Err(FnavError::Misuse(format!(
                "feature cache `{}` is not complete; its statistics exist once every frame is encoded",
                self.meta.name
            )));
        }
        let path = self.dir.join(STATS_FILE);
        let bytes = std::fs::read(&path).at(&path)?;
        let have = manifest::crc_hex(checksum::of(&bytes));
        if self.meta.stats_checksum.as_deref() != Some(have.as_str()) {
            return Err(FnavError::corrupt(
                CorruptProblem::Checksum,
                &path,
                format!(
                    "checksum {have}, meta.json recorded {}",
                    self.meta.stats_checksum.as_deref().unwrap_or("none")
                ),
            ));
        }
        let dim = self.dim();
        let header = npy_header("<f4", &[2, dim as u64]).len();
        if bytes.len() != header + 2 * dim * 4 {
            return Err(FnavError::corrupt(CorruptProblem::Format, &path, "not a float32 [2, dim] array"));
        }
        let values: Vec<f32> =
            bytes[header..].chunks_exact(4).map_while(|b| b.try_into().ok().map(f32::from_le_bytes)).collect();
        Ok((values[..dim].to_vec(), values[dim..].to_vec()))
    }

    /// Problems with the cache, each naming the file and frame: every valid row's checksum, and
    /// for a complete cache its mask and statistics; empty when sound.
    pub fn check(&self) -> Vec<String> {
        let mut problems = Vec::new();
        let mut buf = vec![0u8; self.row_bytes()];
        let mut valid = 0;
        for frame in 0..self.meta.frames {
            if self.is_valid(frame) {
                valid += 1;
                if let Err(e) = self.read_row(frame, &mut buf, None) {
                    problems.push(e.to_string());
                }
            }
        }
        if self.meta.complete {
            if valid != self.meta.frames {
                problems.push(format!(
                    "{}: marked complete but {valid} of {} frames are valid",
                    self.dir.display(),
                    self.meta.frames
                ));
            }
            if let Err(e) = self.stats() {
                problems.push(e.to_string());
            }
        }
        if let Err(e) = self.check_second_order() {
            problems.push(e.to_string());
        }
        problems
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_headers_are_aligned_and_parseable() {
        let h = npy_header("<f2", &[2430000, 2048]);
        assert_eq!(h.len() % 64, 0);
        assert!(h.starts_with(b"\x93NUMPY\x01\x00"));
        let text = std::str::from_utf8(&h[10..]).unwrap();
        assert!(text.contains("'shape': (2430000, 2048)"), "{text}");
        assert!(npy_header("|u1", &[7]).windows(4).any(|w| w == b"(7,)"));
        assert_eq!(npy_header_aligned("<f2", &[10, 2048], 4096).len(), 4096);
    }

    #[test]
    fn mean_pooling_and_rms_normalisation() {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        // two frames, two patches, dim 2
        let patches = [1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 2.0, -2.0];
        assert_eq!(pool_patches(&pool, &patches, 2, 2, 2, false), vec![2.0, 3.0, 1.0, -1.0]);
        let rms = pool_patches(&pool, &patches, 2, 2, 2, true);
        assert!((rms[2] - 1.0).abs() < 1e-3 && (rms[3] + 1.0).abs() < 1e-3, "{rms:?}");
    }
}
