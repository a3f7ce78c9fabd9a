//! The spatial-feature target cache: one directory per encoder under `features/<name>/` with
//! `targets.npy` (float16 `[n_frames, dim]`, opens with `np.load(mmap_mode="r")`), `valid.npy`
//! (uint8 per frame), `stats.npy` (float32 `[2, dim]`: per-dimension mean and std) and
//! `meta.json`. Written in blocks of frames; a block is marked valid only after its rows are on
//! disk, so a killed or failed run never leaves a valid block that is not, and a rerun resumes.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use half::f16;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{FnavError, IoContext, Result};
use crate::manifest::{self, Manifest};

pub const FEATURES_DIR: &str = "features";
pub const META_FILE: &str = "meta.json";
pub const TARGETS_FILE: &str = "targets.npy";
pub const VALID_FILE: &str = "valid.npy";
pub const STATS_FILE: &str = "stats.npy";
pub const FORMAT: &str = "fnav-features";
pub const DEFAULT_BLOCK_FRAMES: u64 = 4096;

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
    /// CRC-32 of `targets.npy`, once complete.
    pub checksum: Option<String>,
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

fn read_meta(dir: &Path) -> Result<FeatureMeta> {
    let path = dir.join(META_FILE);
    let bytes = std::fs::read(&path).at(&path)?;
    serde_json::from_slice(&bytes).map_err(|e| FnavError::corrupt(&path, format!("unreadable feature metadata: {e}")))
}

fn write_meta(dir: &Path, meta: &FeatureMeta) -> Result<()> {
    let path = dir.join(META_FILE);
    let tmp = dir.join(format!(".{META_FILE}.tmp"));
    let mut bytes = serde_json::to_vec_pretty(meta).expect("feature metadata serialises");
    bytes.push(b'\n');
    std::fs::write(&tmp, &bytes).at(&tmp)?;
    File::open(&tmp).and_then(|f| f.sync_all()).at(&tmp)?;
    std::fs::rename(&tmp, &path).at(&path)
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
    header_len: u64,
    valid_header_len: u64,
    /// Rows written in this run (or found valid), per frame.
    written: Vec<bool>,
    pool: rayon::ThreadPool,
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
        if spec.dim == 0 || block_frames == 0 {
            return Err(FnavError::InvalidOption("feature dim and block size must be positive".into()));
        }
        if spec.pooling != "mean" && spec.pooling != "mean+rms" {
            return Err(FnavError::InvalidOption(format!("pooling `{}` is not mean or mean+rms", spec.pooling)));
        }
        let manifest = Manifest::read(root)?;
        let dir = cache_dir(root, name);
        let meta = FeatureMeta {
            format: FORMAT.to_string(),
            version: 1,
            name: name.to_string(),
            spec,
            dtype: "float16".to_string(),
            frames: manifest.counts.frames,
            block_frames,
            dataset_id: manifest.dataset_id.clone(),
            complete: false,
            checksum: None,
        };
        if overwrite && dir.exists() {
            std::fs::remove_dir_all(&dir).at(&dir)?;
        }
        let resume = dir.join(META_FILE).exists();
        if resume {
            let old = read_meta(&dir)?;
            if old.dataset_id != meta.dataset_id {
                return Err(FnavError::corrupt(
                    &dir,
                    format!(
                        "this cache was made for dataset {}, not {} (the dataset was rebuilt); pass --overwrite to start it afresh",
                        old.dataset_id, meta.dataset_id
                    ),
                ));
            }
            if old.spec != meta.spec || old.block_frames != meta.block_frames || old.frames != meta.frames {
                return Err(FnavError::InvalidOption(format!(
                    "feature cache `{name}` exists with other settings ({} / {} / dim {} / block {}); choose another --name or pass --overwrite",
                    old.spec.encoder, old.spec.pooling, old.spec.dim, old.block_frames
                )));
            }
        } else {
            std::fs::create_dir_all(&dir).at(&dir)?;
        }
        let targets_path = dir.join(TARGETS_FILE);
        let valid_path = dir.join(VALID_FILE);
        let targets_header = targets_header(&meta);
        let valid_header = npy_header("|u1", &[meta.frames]);
        let open_rw =
            |path: &Path| OpenOptions::new().read(true).write(true).create(true).truncate(false).open(path).at(path);
        let targets = open_rw(&targets_path)?;
        let valid = open_rw(&valid_path)?;
        let mut written = vec![false; meta.frames as usize];
        if resume {
            let mut flags = vec![0u8; meta.frames as usize];
            valid.read_exact_at(&mut flags, valid_header.len() as u64).at(&valid_path)?;
            for (w, f) in written.iter_mut().zip(&flags) {
                *w = *f == 1;
            }
        } else {
            targets.write_all_at(&targets_header, 0).at(&targets_path)?;
            // Full size up front (sparse), so readers always map [frames, dim]; rows fill in.
            targets.set_len(targets_header.len() as u64 + meta.frames * meta.spec.dim as u64 * 2).at(&targets_path)?;
            valid.write_all_at(&valid_header, 0).at(&valid_path)?;
            valid.set_len(valid_header.len() as u64 + meta.frames).at(&valid_path)?;
            targets.sync_all().at(&targets_path)?;
            valid.sync_all().at(&valid_path)?;
            write_meta(&dir, &meta)?;
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("fnav-features-{i}"))
            .build()
            .map_err(|e| FnavError::InvalidOption(format!("cannot start {threads} threads: {e}")))?;
        Ok(FeatureWriter {
            dir,
            header_len: targets_header.len() as u64,
            valid_header_len: valid_header.len() as u64,
            meta,
            targets,
            valid,
            written,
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
                !self.written[start as usize..end as usize].iter().all(|w| *w)
            })
            .collect()
    }

    /// Pools `[n, n_patches, dim]` patch features and writes them as frames `first..first+n`.
    pub fn write_patches(&mut self, first: u64, patches: &[f32], n: usize, n_patches: usize) -> Result<()> {
        let dim = self.meta.spec.dim as usize;
        if n_patches == 0 || patches.len() != n * n_patches * dim {
            return Err(FnavError::InvalidOption(format!(
                "encoder output for frames {first}..{}: {} values, expected [{n}, {n_patches}, {dim}]",
                first + n as u64,
                patches.len()
            )));
        }
        let rms = self.meta.spec.pooling == "mean+rms";
        let pooled = pool_patches(&self.pool, patches, n, n_patches, dim, rms);
        self.write_pooled(first, &pooled)
    }

    /// Writes already pooled `[n, dim]` rows as frames `first..first+n`.
    pub fn write_pooled(&mut self, first: u64, rows: &[f32]) -> Result<()> {
        let dim = self.meta.spec.dim as usize;
        if rows.len() % dim != 0 {
            return Err(FnavError::InvalidOption(format!(
                "{} values is not a whole number of {dim}-d rows",
                rows.len()
            )));
        }
        let n = rows.len() / dim;
        let end = first + n as u64;
        if end > self.meta.frames {
            return Err(FnavError::OutOfRange { what: "frames", index: end - 1, len: self.meta.frames });
        }
        if let Some(bad) = rows.iter().position(|v| !v.is_finite()) {
            let frame = first + (bad / dim) as u64;
            return Err(FnavError::InvalidOption(format!(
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
        let offset = self.header_len + first * dim as u64 * 2;
        let path = self.dir.join(TARGETS_FILE);
        self.targets.write_all_at(&bytes, offset).at(&path)?;
        self.written[first as usize..end as usize].iter_mut().for_each(|w| *w = true);
        Ok(())
    }

    /// Makes block `b` durable, then marks it valid. Refuses a block with unwritten rows.
    pub fn commit_block(&mut self, b: u64) -> Result<()> {
        let (start, end) = self.block_range(b);
        if let Some(missing) = self.written[start as usize..end as usize].iter().position(|w| !*w) {
            return Err(FnavError::InvalidOption(format!(
                "block {b}: frame {} was never written",
                start + missing as u64
            )));
        }
        self.targets.sync_data().at(self.dir.join(TARGETS_FILE))?;
        let flags = vec![1u8; (end - start) as usize];
        let path = self.dir.join(VALID_FILE);
        self.valid.write_all_at(&flags, self.valid_header_len + start).at(&path)?;
        self.valid.sync_data().at(&path)
    }

    /// When every block is valid: per-dimension statistics, the checksum, and `complete` in
    /// `meta.json`. Returns the metadata either way.
    pub fn finish(mut self) -> Result<FeatureMeta> {
        if !self.pending_blocks().is_empty() {
            return Ok(self.meta);
        }
        let dim = self.meta.spec.dim as u64;
        let path = self.dir.join(TARGETS_FILE);
        self.targets.sync_all().at(&path)?;
        let store = FeatureStore::open_dir(&self.dir, &self.meta)?;
        let (mean, std) = store.statistics();
        let mut stats = npy_header("<f4", &[2, dim]);
        for v in mean.iter().chain(&std) {
            stats.extend(v.to_le_bytes());
        }
        let stats_path = self.dir.join(STATS_FILE);
        let tmp = self.dir.join(format!(".{STATS_FILE}.tmp"));
        File::create(&tmp).and_then(|mut f| f.write_all(&stats).and_then(|_| f.sync_all())).at(&tmp)?;
        std::fs::rename(&tmp, &stats_path).at(&stats_path)?;
        let (_, crc) = crate::shard::file_crc32(&path)?;
        self.meta.complete = true;
        self.meta.checksum = Some(manifest::crc_hex(crc));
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
        Err(FnavError::InvalidOption(format!("feature cache name `{name}` must be letters, digits, '-', '_' or '.'")))
    }
}

/// Read access to a cache: zero-copy rows from the mapped `targets.npy`, the validity mask,
/// and batch gathers by frame id.
pub struct FeatureStore {
    meta: FeatureMeta,
    targets: memmap2::Mmap,
    valid: memmap2::Mmap,
    header_len: usize,
    valid_header_len: usize,
}

impl FeatureStore {
    /// Opens `features/<name>` of the dataset at `root`; refuses a cache made for another dataset.
    pub fn open(root: &Path, name: &str) -> Result<Self> {
        check_name(name)?;
        let manifest = Manifest::read(root)?;
        let dir = cache_dir(root, name);
        if !dir.join(META_FILE).exists() {
            let known = list_caches(root)?;
            return Err(FnavError::InvalidOption(format!(
                "{} has no feature cache `{name}` (it has: {}); make one with `fnav-data encode-features`",
                root.display(),
                if known.is_empty() { "none".to_string() } else { known.join(", ") }
            )));
        }
        let meta = read_meta(&dir)?;
        if meta.dataset_id != manifest.dataset_id || meta.frames != manifest.counts.frames {
            return Err(FnavError::corrupt(
                &dir,
                format!(
                    "feature cache `{name}` was made for dataset {} ({} frames), not this one ({}, {} frames); re-encode it",
                    meta.dataset_id, meta.frames, manifest.dataset_id, manifest.counts.frames
                ),
            ));
        }
        Self::open_dir(&dir, &meta)
    }

    fn open_dir(dir: &Path, meta: &FeatureMeta) -> Result<Self> {
        let map = |name: &str| -> Result<memmap2::Mmap> {
            let path = dir.join(name);
            let file = File::open(&path).at(&path)?;
            // SAFETY: read-only map; writers only append rows and flip validity flags, which
            // readers consult before reading a row.
            unsafe { memmap2::Mmap::map(&file) }.at(&path)
        };
        let header_len = targets_header(meta).len();
        let valid_header_len = npy_header("|u1", &[meta.frames]).len();
        let targets = map(TARGETS_FILE)?;
        let valid = map(VALID_FILE)?;
        if valid.len() != valid_header_len + meta.frames as usize {
            return Err(FnavError::corrupt(dir.join(VALID_FILE), "validity mask has the wrong size"));
        }
        Ok(FeatureStore { meta: meta.clone(), targets, valid, header_len, valid_header_len })
    }

    pub fn meta(&self) -> &FeatureMeta {
        &self.meta
    }

    pub fn dim(&self) -> usize {
        self.meta.spec.dim as usize
    }

    pub fn is_valid(&self, frame: u64) -> bool {
        frame < self.meta.frames
            && self.valid[self.valid_header_len + frame as usize] == 1
            && self.row_bytes(frame).is_some()
    }

    pub fn valid_count(&self) -> u64 {
        self.valid[self.valid_header_len..].iter().filter(|f| **f == 1).count() as u64
    }

    fn row_bytes(&self, frame: u64) -> Option<&[u8]> {
        let row = self.dim() * 2;
        let start = self.header_len + frame as usize * row;
        self.targets.get(start..start + row)
    }

    /// The whole `[frames, dim]` float16 array as little-endian bytes (rows of invalid frames
    /// are zero or stale: consult the mask).
    pub fn data(&self) -> &[u8] {
        let len = self.meta.frames as usize * self.dim() * 2;
        let end = (self.header_len + len).min(self.targets.len());
        &self.targets[self.header_len.min(end)..end]
    }

    /// Copies the rows of `frames` into `out` (`frames.len() * dim` float16 values as bytes),
    /// zeroing invalid ones, and returns the mask.
    pub fn gather(&self, frames: &[u64], out: &mut [u8]) -> Result<Vec<bool>> {
        let row = self.dim() * 2;
        if out.len() != frames.len() * row {
            return Err(FnavError::InvalidOption(format!(
                "output holds {} bytes, expected {}",
                out.len(),
                frames.len() * row
            )));
        }
        let mut mask = Vec::with_capacity(frames.len());
        for (dst, &frame) in out.chunks_exact_mut(row).zip(frames) {
            if frame >= self.meta.frames {
                return Err(FnavError::OutOfRange { what: "frames", index: frame, len: self.meta.frames });
            }
            if self.is_valid(frame) {
                dst.copy_from_slice(self.row_bytes(frame).unwrap());
                mask.push(true);
            } else {
                dst.fill(0);
                mask.push(false);
            }
        }
        Ok(mask)
    }

    /// Per-dimension mean and standard deviation over the valid rows.
    pub fn statistics(&self) -> (Vec<f32>, Vec<f32>) {
        let dim = self.dim();
        let mut sum = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        let mut n = 0u64;
        for frame in 0..self.meta.frames {
            if !self.is_valid(frame) {
                continue;
            }
            let row = self.row_bytes(frame).unwrap();
            for (k, pair) in row.chunks_exact(2).enumerate() {
                let v = f16::from_le_bytes([pair[0], pair[1]]).to_f64();
                sum[k] += v;
                sq[k] += v * v;
            }
            n += 1;
        }
        let n = n.max(1) as f64;
        let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
        let std = sq.iter().zip(&sum).map(|(q, s)| ((q / n - (s / n).powi(2)).max(0.0)).sqrt() as f32).collect();
        (mean, std)
    }

    /// Problems with a complete cache: its checksum and mask; empty when sound.
    pub fn check(&self, dir: &Path) -> Result<Vec<String>> {
        let mut problems = Vec::new();
        let valid = self.valid_count();
        if self.meta.complete {
            if valid != self.meta.frames {
                problems.push(format!(
                    "{}: marked complete but {valid} of {} frames are valid",
                    dir.display(),
                    self.meta.frames
                ));
            }
            let (_, crc) = crate::shard::file_crc32(&dir.join(TARGETS_FILE))?;
            if self.meta.checksum.as_deref() != Some(manifest::crc_hex(crc).as_str()) {
                problems.push(format!(
                    "{}: CRC-32 {:08x}, meta.json says {}",
                    dir.join(TARGETS_FILE).display(),
                    crc,
                    self.meta.checksum.as_deref().unwrap_or("none")
                ));
            }
            if !dir.join(STATS_FILE).exists() {
                problems.push(format!("{}: missing", dir.join(STATS_FILE).display()));
            }
        }
        Ok(problems)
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
