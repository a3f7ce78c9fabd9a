//! Second-order statistics of a feature cache, for whitening the targets: the per-dimension
//! covariance over the valid rows, its eigendecomposition and the ZCA whitening matrix, written
//! beside `stats.npy`:
//!
//! - `covariance.npy`: float32 `[dim, dim]`, the population covariance (`ddof` 0, as `stats.npy`'s
//!   std: its diagonal is std²);
//! - `eigenvalues.npy`: float64 `[dim]`, descending;
//! - `eigenvectors.npy`: float32 `[dim, dim]`, one unit eigenvector per row, in the order of the
//!   eigenvalues, each signed so that its entry of largest magnitude is positive;
//! - `whitening.npy`: float32 `[dim, dim]`, `W = V diag(1 / sqrt(max(λ, 0) + eps)) Vᵀ` (symmetric),
//!   so `W (x - mean)` has identity covariance in every direction whose variance is well above
//!   `eps`. PCA-k whitening is the first k eigenvector rows scaled the same way
//!   ([`FeatureStore::pca`]).
//!
//! Their checksums, `eps`, the row count and the `dataset_id` go into `meta.json` (`covariance`),
//! written after the files, so a reader never pairs a checksum with other bytes; every read checks
//! them.
//!
//! Method: the valid rows are read in frame order, [`BLOCK_ROWS`] at a time, each through the
//! store's checked read (a row that fails its checksum is the error, naming file and frame). A
//! block becomes a float64 matrix of the rows minus a shift (the mean of the first block), and
//! `Σ (x - shift)(x - shift)ᵀ` and `Σ (x - shift)` are accumulated in float64 (the shifted-data
//! algorithm: with a shift near the mean, `S - s sᵀ / n` does not cancel catastrophically). The
//! product is split into fixed [`TILE`]-square tiles of the lower triangle; each tile is a
//! sequential faer matrix product accumulated into its own float64 tile, the tiles spread over a
//! local thread pool. No step depends on the thread count (fixed blocks, fixed tiles, a fixed
//! order of accumulation within each), so the files are byte-identical at any count. The
//! eigendecomposition (faer's self-adjoint EVD) and the whitening product run sequentially in
//! float64.
//!
//! Why one module of ~660 lines (a sixth of it tests): the streamed product, the decomposition and
//! the files they become are one computation whose determinism rules above hold across all of it.

use std::path::Path;

use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::evd::{self_adjoint_evd, self_adjoint_evd_scratch, ComputeEigenvectors};
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatRef, Par};
use half::f16;
use rayon::prelude::*;

use crate::error::{CorruptProblem, FnavError, IoContext, Result};
use crate::features::cache::{self, npy_header, CovarianceMeta, FeatureMeta, FeatureStore};
use crate::progress::Progress;
use crate::store::checksum;
use crate::store::manifest;

pub const COVARIANCE_FILE: &str = "covariance.npy";
pub const WHITENING_FILE: &str = "whitening.npy";
pub const EIGENVALUES_FILE: &str = "eigenvalues.npy";
pub const EIGENVECTORS_FILE: &str = "eigenvectors.npy";
/// Added to every eigenvalue before the inverse square root (the variance below which a
/// direction is damped rather than amplified to unit variance).
pub const DEFAULT_EPS: f64 = 1e-5;
/// Threads for the covariance: 0 means one per core. The result does not depend on it.
pub const DEFAULT_THREADS: usize = 0;
/// Rows per block of the streamed product.
pub const BLOCK_ROWS: usize = 4096;
/// Side of the square tiles of the covariance that are computed (and accumulated) independently.
pub const TILE: usize = 256;
/// Delta degrees of freedom of the covariance (population covariance, like `stats.npy`'s std).
pub const DDOF: u64 = 0;
/// Rows a thread reads and converts at a time.
const READ_CHUNK: usize = 64;
const METHOD: &str = "shifted blocked X^T X in float64 (faer), lower-triangle tiles; faer self-adjoint EVD";

/// Options of [`feature_stats`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StatsOptions {
    pub eps: f64,
    pub threads: usize,
}

impl Default for StatsOptions {
    fn default() -> Self {
        StatsOptions { eps: DEFAULT_EPS, threads: DEFAULT_THREADS }
    }
}

/// The statistics in float64, before they are stored. Matrices are row-major `[dim, dim]`.
#[derive(Debug, Clone)]
pub struct SecondOrder {
    pub dim: usize,
    pub rows: u64,
    pub mean: Vec<f64>,
    pub covariance: Vec<f64>,
    /// Descending.
    pub eigenvalues: Vec<f64>,
    /// Row `i` is the unit eigenvector of `eigenvalues[i]`.
    pub eigenvectors: Vec<f64>,
    pub whitening: Vec<f64>,
}

/// Sums of the shifted rows, accumulated block by block.
struct Accumulator {
    dim: usize,
    shift: Vec<f64>,
    rows: u64,
    /// `Σ (x - shift)` per dimension.
    sum: Vec<f64>,
    /// The lower-triangle tiles `(i, j)`, `j <= i`, of `Σ (x - shift)(x - shift)ᵀ`; each
    /// column-major `[rows of tile i, rows of tile j]`.
    tiles: Vec<(usize, usize, Mat<f64>)>,
}

fn tile_range(t: usize, dim: usize) -> std::ops::Range<usize> {
    t * TILE..((t + 1) * TILE).min(dim)
}

impl Accumulator {
    fn new(dim: usize, shift: Vec<f64>) -> Self {
        let n = dim.div_ceil(TILE);
        let mut tiles = Vec::with_capacity(n * (n + 1) / 2);
        for i in 0..n {
            for j in 0..=i {
                tiles.push((i, j, Mat::zeros(tile_range(i, dim).len(), tile_range(j, dim).len())));
            }
        }
        Accumulator { dim, sum: vec![0.0; dim], shift, rows: 0, tiles }
    }

    /// Adds a block of `n` shifted rows, `x` column-major `[n, dim]` (each dimension's values
    /// contiguous: `Xᵀ X` then reads both operands along their contiguous axis, which faer's
    /// kernels run at twice the speed of the other layout, measured).
    fn add(&mut self, xs: &[f64], n: usize) {
        let dim = self.dim;
        debug_assert_eq!(xs.len(), dim * n);
        let x = MatRef::from_column_major_slice(xs, n, dim);
        self.tiles.par_iter_mut().for_each(|(i, j, acc)| {
            let (ri, rj) = (tile_range(*i, dim), tile_range(*j, dim));
            let lhs = x.subcols(ri.start, ri.len()).transpose();
            let rhs = x.subcols(rj.start, rj.len());
            if i == j {
                // Only the lower half of a diagonal tile is used: half the work.
                triangular::matmul(
                    acc.as_mut(),
                    BlockStructure::TriangularLower,
                    Accum::Add,
                    lhs,
                    BlockStructure::Rectangular,
                    rhs,
                    BlockStructure::Rectangular,
                    1.0,
                    Par::Seq,
                );
            } else {
                faer::linalg::matmul::matmul(acc.as_mut(), Accum::Add, lhs, rhs, 1.0, Par::Seq);
            }
        });
        self.sum.par_iter_mut().zip(xs.par_chunks(n)).with_min_len(64).for_each(|(s, col)| {
            *s += col.iter().sum::<f64>();
        });
        self.rows += n as u64;
    }

    /// Mean and covariance (row-major `[dim, dim]`, symmetric).
    fn finish(&self) -> (Vec<f64>, Vec<f64>) {
        let dim = self.dim;
        let n = self.rows as f64;
        let mean: Vec<f64> = self.shift.iter().zip(&self.sum).map(|(s, c)| s + c / n).collect();
        let denom = (self.rows - DDOF) as f64;
        let mut cov = vec![0f64; dim * dim];
        for (i, j, tile) in &self.tiles {
            let (ri, rj) = (tile_range(*i, dim), tile_range(*j, dim));
            for (a, r) in ri.clone().enumerate() {
                for (b, c) in rj.clone().enumerate() {
                    if c > r {
                        continue;
                    }
                    let v = (tile[(a, b)] - self.sum[r] * self.sum[c] / n) / denom;
                    cov[r * dim + c] = v;
                    cov[c * dim + r] = v;
                }
            }
        }
        (mean, cov)
    }
}

/// The local pool for `threads` (0: one per core).
fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("fnav-feature-stats-{i}"))
        .build()
        .map_err(|e| FnavError::Resource {
            message: format!("cannot start {threads} feature-statistics threads"),
            source: std::io::Error::other(e),
        })
}

/// Reads the rows of `frames` (each checked) into `rows`, float32 row-major `[n, dim]`; the
/// error of the first bad frame, whatever the thread count.
fn read_rows(store: &FeatureStore, frames: &[u64], rows: &mut [f32]) -> Result<()> {
    let dim = store.dim();
    let results: Vec<Result<()>> = rows[..frames.len() * dim]
        .par_chunks_mut(READ_CHUNK * dim)
        .zip(frames.par_chunks(READ_CHUNK))
        .map(|(out, frames)| {
            let mut bytes = vec![0u8; dim * 2];
            let mut halfs = vec![f16::ZERO; dim];
            for (row, &frame) in out.chunks_exact_mut(dim).zip(frames) {
                store.read_row(frame, &mut bytes, None)?;
                for (h, pair) in halfs.iter_mut().zip(bytes.chunks_exact(2)) {
                    *h = f16::from_le_bytes([pair[0], pair[1]]);
                }
                half::slice::HalfFloatSliceExt::convert_to_f32_slice(&halfs[..], row);
            }
            Ok(())
        })
        .collect();
    results.into_iter().collect()
}

/// `x` (column-major `[n, dim]`) = `rows` (row-major `[n, dim]`) minus `shift`, in float64. A
/// blocked transpose: 16 dimensions (a cache line of floats) by 64 rows at a time.
fn shifted_columns(rows: &[f32], n: usize, dim: usize, shift: &[f64], x: &mut [f64]) {
    const DIMS: usize = 16;
    const ROWS: usize = 64;
    x[..n * dim].par_chunks_mut(DIMS * n).enumerate().for_each(|(c, cols)| {
        let d0 = c * DIMS;
        for r0 in (0..n).step_by(ROWS) {
            let r1 = (r0 + ROWS).min(n);
            for (k, col) in cols.chunks_exact_mut(n).enumerate() {
                let (d, s) = (d0 + k, shift[d0 + k]);
                for (r, v) in col[r0..r1].iter_mut().enumerate() {
                    *v = rows[(r0 + r) * dim + d] as f64 - s;
                }
            }
        }
    });
}

/// The valid frames of the store in order, `BLOCK_ROWS` at a time.
fn next_frames(store: &FeatureStore, cursor: &mut u64, out: &mut Vec<u64>) {
    out.clear();
    let frames = store.meta().frames;
    while *cursor < frames && out.len() < BLOCK_ROWS {
        if store.is_valid(*cursor) {
            out.push(*cursor);
        }
        *cursor += 1;
    }
}

/// Computes the statistics of every valid row of `store` on `threads` threads (0: one per core).
pub fn compute(store: &FeatureStore, eps: f64, threads: usize, progress: &dyn Progress) -> Result<SecondOrder> {
    if !(eps.is_finite() && eps >= 0.0) {
        return Err(FnavError::option("eps", format!("must be finite and non-negative, not {eps}")));
    }
    let dim = store.dim();
    let rows = store.valid_count();
    if rows < DDOF + 1 {
        return Err(FnavError::Misuse(format!(
            "feature cache `{}` has {rows} valid rows; its covariance needs at least {}",
            store.meta().name,
            DDOF + 1
        )));
    }
    let pool = thread_pool(threads)?;
    progress.stage("covariance over frames", rows);
    let mut raw = vec![0f32; dim * BLOCK_ROWS];
    let mut x = vec![0f64; dim * BLOCK_ROWS];
    let mut frames = Vec::with_capacity(BLOCK_ROWS);
    let mut cursor = 0;
    let mut acc: Option<Accumulator> = None;
    loop {
        next_frames(store, &mut cursor, &mut frames);
        if frames.is_empty() {
            break;
        }
        let n = frames.len();
        pool.install(|| read_rows(store, &frames, &mut raw))?;
        let acc = acc.get_or_insert_with(|| {
            // The shift: the mean of the first block.
            let mut shift = vec![0f64; dim];
            for row in raw[..n * dim].chunks_exact(dim) {
                shift.iter_mut().zip(row).for_each(|(s, v)| *s += *v as f64);
            }
            shift.iter_mut().for_each(|s| *s /= n as f64);
            Accumulator::new(dim, shift)
        });
        pool.install(|| {
            shifted_columns(&raw, n, dim, &acc.shift, &mut x);
            acc.add(&x[..n * dim], n)
        });
        progress.advance(n as u64);
    }
    let Some(acc) = acc else {
        return Err(FnavError::Misuse(format!("feature cache `{}` yielded no valid rows", store.meta().name)));
    };
    let (mean, covariance) = acc.finish();
    drop((raw, x));
    progress.stage("eigendecomposition", 1);
    let (eigenvalues, eigenvectors) = eigen(&covariance, dim)?;
    let whitening = whitening_matrix(&eigenvalues, &eigenvectors, dim, eps);
    progress.advance(1);
    Ok(SecondOrder { dim, rows: acc.rows, mean, covariance, eigenvalues, eigenvectors, whitening })
}

/// Eigenvalues (descending) and eigenvectors (one per row, signed so that the entry of largest
/// magnitude is positive) of the symmetric row-major `[dim, dim]` matrix `a`.
pub fn eigen(a: &[f64], dim: usize) -> Result<(Vec<f64>, Vec<f64>)> {
    // Symmetric, so the row-major slice read column-major is the same matrix.
    let a = MatRef::from_column_major_slice(a, dim, dim);
    let mut u = Mat::<f64>::zeros(dim, dim);
    let mut s = Diag::<f64>::zeros(dim);
    let par = Par::Seq;
    let scratch = self_adjoint_evd_scratch::<f64>(dim, ComputeEigenvectors::Yes, par, Default::default());
    let mut mem = MemBuffer::new(scratch);
    self_adjoint_evd(a, s.as_mut(), Some(u.as_mut()), par, MemStack::new(&mut mem), Default::default())
        .map_err(|e| FnavError::Misuse(format!("the eigendecomposition of the covariance did not converge: {e:?}")))?;
    let mut values = Vec::with_capacity(dim);
    let mut vectors = Vec::with_capacity(dim * dim);
    // faer gives ascending eigenvalues: take them from the top.
    for k in (0..dim).rev() {
        values.push(s[k]);
        let col = u.col(k);
        let mut big = 0;
        for r in 0..dim {
            if col[r].abs() > col[big].abs() {
                big = r;
            }
        }
        let sign = if col[big] < 0.0 { -1.0 } else { 1.0 };
        vectors.extend((0..dim).map(|r| sign * col[r]));
    }
    Ok((values, vectors))
}

/// The scale of eigen-direction `k`: `1 / sqrt(max(λ, 0) + eps)` (infinite directions are
/// impossible: a zero scale where `λ + eps` is zero).
fn inverse_sqrt(lambda: f64, eps: f64) -> f64 {
    let v = lambda.max(0.0) + eps;
    if v > 0.0 {
        1.0 / v.sqrt()
    } else {
        0.0
    }
}

/// `W = V diag(1 / sqrt(max(λ, 0) + eps)) Vᵀ`, row-major and exactly symmetric: `Hᵀ H` with
/// `H = diag(1 / (max(λ, 0) + eps)^¼) Vᵀ`, its lower half computed and mirrored.
pub fn whitening_matrix(values: &[f64], vectors: &[f64], dim: usize, eps: f64) -> Vec<f64> {
    // Row k of `vectors` is eigenvector k, so read column-major it is H's layout: H[k, r] at r * dim + k.
    let h = Mat::<f64>::from_fn(dim, dim, |k, r| vectors[k * dim + r] * inverse_sqrt(values[k], eps).sqrt());
    let mut w = Mat::<f64>::zeros(dim, dim);
    triangular::matmul(
        w.as_mut(),
        BlockStructure::TriangularLower,
        Accum::Replace,
        h.transpose(),
        BlockStructure::Rectangular,
        h.as_ref(),
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    let mut out = vec![0f64; dim * dim];
    for r in 0..dim {
        for c in 0..=r {
            out[r * dim + c] = w[(r, c)];
            out[c * dim + r] = w[(r, c)];
        }
    }
    out
}

fn npy_f32(values: &[f64], shape: &[u64]) -> Vec<u8> {
    let mut bytes = npy_header("<f4", shape);
    bytes.reserve(values.len() * 4);
    for v in values {
        bytes.extend((*v as f32).to_le_bytes());
    }
    bytes
}

fn npy_f64(values: &[f64], shape: &[u64]) -> Vec<u8> {
    let mut bytes = npy_header("<f8", shape);
    bytes.reserve(values.len() * 8);
    for v in values {
        bytes.extend(v.to_le_bytes());
    }
    bytes
}

/// Writes `bytes` to `dir/name` through a temporary file and a rename; returns their checksum.
fn write_atomic(dir: &Path, name: &str, bytes: &[u8]) -> Result<String> {
    crate::store::atomic::write_file(&dir.join(name), bytes)?;
    Ok(manifest::crc_hex(checksum::of(bytes)))
}

/// Computes the statistics of the complete cache `features/<name>` of the dataset at `root` and
/// stores them (see the module documentation); returns the updated metadata.
pub fn feature_stats(root: &Path, name: &str, opts: StatsOptions, progress: &dyn Progress) -> Result<FeatureMeta> {
    let store = FeatureStore::open(root, name)?;
    let meta = store.meta();
    if !meta.complete {
        let valid = store.valid_count();
        return Err(FnavError::Misuse(format!(
            "feature cache `{name}` is not complete ({valid} of {} frames encoded); its covariance is \
             computed once every frame is encoded",
            meta.frames
        )));
    }
    let stats = compute(&store, opts.eps, opts.threads, progress)?;
    let dir = store.dir().to_path_buf();
    let dim = stats.dim as u64;
    // Forget the old statistics first: a crash below leaves none, never a checksum of other bytes.
    let mut meta = cache::read_meta(&dir)?;
    if meta.dataset_id != store.meta().dataset_id {
        return Err(FnavError::corrupt(
            CorruptProblem::Stale,
            &dir,
            "the cache was replaced while its statistics were computed; run again",
        ));
    }
    if meta.covariance.take().is_some() {
        cache::write_meta(&dir, &meta)?;
    }
    let covariance_checksum = write_atomic(&dir, COVARIANCE_FILE, &npy_f32(&stats.covariance, &[dim, dim]))?;
    let whitening_checksum = write_atomic(&dir, WHITENING_FILE, &npy_f32(&stats.whitening, &[dim, dim]))?;
    let eigenvalues_checksum = write_atomic(&dir, EIGENVALUES_FILE, &npy_f64(&stats.eigenvalues, &[dim]))?;
    let eigenvectors_checksum = write_atomic(&dir, EIGENVECTORS_FILE, &npy_f32(&stats.eigenvectors, &[dim, dim]))?;
    meta.covariance = Some(CovarianceMeta {
        rows: stats.rows,
        ddof: DDOF,
        eps: opts.eps,
        dataset_id: meta.dataset_id.clone(),
        method: METHOD.to_string(),
        covariance_checksum,
        whitening_checksum,
        eigenvalues_checksum,
        eigenvectors_checksum,
    });
    cache::write_meta(&dir, &meta)?;
    Ok(meta)
}

impl FeatureStore {
    /// The recorded second-order statistics, read from `meta.json` now (so statistics computed
    /// after the store was opened are seen); refused when absent or made for another dataset.
    pub fn covariance_meta(&self) -> Result<CovarianceMeta> {
        let meta = cache::read_meta(self.dir())?;
        let name = &self.meta().name;
        let Some(cov) = meta.covariance else {
            return Err(FnavError::NotFound {
                what: "feature statistics",
                name: name.clone(),
                message: format!("feature cache `{name}` has no covariance statistics yet (compute them first)"),
            });
        };
        if cov.dataset_id != self.meta().dataset_id || meta.dataset_id != self.meta().dataset_id {
            return Err(FnavError::corrupt(
                CorruptProblem::Stale,
                self.dir().join(cache::META_FILE),
                format!(
                    "the covariance statistics were computed for dataset {}, not {}; compute them again",
                    cov.dataset_id,
                    self.meta().dataset_id
                ),
            ));
        }
        Ok(cov)
    }

    /// The body of a stored matrix file, checked against the checksum `meta.json` records and
    /// against its expected header.
    fn checked_file(&self, name: &str, want: &str, descr: &str, shape: &[u64]) -> Result<Vec<u8>> {
        let path = self.dir().join(name);
        let bytes = std::fs::read(&path).at(&path)?;
        let have = manifest::crc_hex(checksum::of(&bytes));
        if have != want {
            return Err(FnavError::corrupt(
                CorruptProblem::Checksum,
                &path,
                format!("checksum {have}, meta.json recorded {want}"),
            ));
        }
        let header = npy_header(descr, shape);
        let elems: u64 = shape.iter().product();
        let item = if descr == "<f8" { 8 } else { 4 };
        if !bytes.starts_with(&header) || bytes.len() as u64 != header.len() as u64 + elems * item {
            return Err(FnavError::corrupt(
                CorruptProblem::Format,
                &path,
                format!("not a {descr} {shape:?} array for this cache"),
            ));
        }
        Ok(bytes[header.len()..].to_vec())
    }

    fn matrix_f32(&self, name: &str, want: &str) -> Result<Vec<f32>> {
        let dim = self.dim() as u64;
        let body = self.checked_file(name, want, "<f4", &[dim, dim])?;
        Ok(body.chunks_exact(4).map_while(|b| b.try_into().ok().map(f32::from_le_bytes)).collect())
    }

    /// The stored covariance, float32 row-major `[dim, dim]`, checked.
    pub fn covariance(&self) -> Result<Vec<f32>> {
        let cov = self.covariance_meta()?;
        self.matrix_f32(COVARIANCE_FILE, &cov.covariance_checksum)
    }

    /// The stored ZCA whitening matrix, float32 row-major `[dim, dim]`, checked.
    pub fn whitening(&self) -> Result<Vec<f32>> {
        let cov = self.covariance_meta()?;
        self.matrix_f32(WHITENING_FILE, &cov.whitening_checksum)
    }

    /// The stored eigenvalues (descending, float64 `[dim]`), checked.
    pub fn eigenvalues(&self) -> Result<Vec<f64>> {
        let cov = self.covariance_meta()?;
        let body = self.checked_file(EIGENVALUES_FILE, &cov.eigenvalues_checksum, "<f8", &[self.dim() as u64])?;
        Ok(body.chunks_exact(8).map_while(|b| b.try_into().ok().map(f64::from_le_bytes)).collect())
    }

    /// The stored eigenvectors, one per row (float32 `[dim, dim]`), checked.
    pub fn eigenvectors(&self) -> Result<Vec<f32>> {
        let cov = self.covariance_meta()?;
        self.matrix_f32(EIGENVECTORS_FILE, &cov.eigenvectors_checksum)
    }

    /// The PCA-k whitening matrix, float32 row-major `[k, dim]`: the top `k` eigenvectors, each
    /// scaled by `1 / sqrt(max(λ, 0) + eps)` with the stored `eps`; `P (x - mean)` has `k` unit-
    /// variance, uncorrelated components.
    pub fn pca(&self, k: usize) -> Result<Vec<f32>> {
        let dim = self.dim();
        if k == 0 || k > dim {
            return Err(FnavError::option("k", format!("must be in 1..={dim}, not {k}")));
        }
        let eps = self.covariance_meta()?.eps;
        let values = self.eigenvalues()?;
        let mut vectors = self.eigenvectors()?;
        vectors.truncate(k * dim);
        for (row, lambda) in vectors.chunks_exact_mut(dim).zip(&values) {
            let scale = inverse_sqrt(*lambda, eps);
            row.iter_mut().for_each(|v| *v = (*v as f64 * scale) as f32);
        }
        Ok(vectors)
    }

    /// When statistics are recorded: every file against its checksum (for `verify`).
    pub(crate) fn check_second_order(&self) -> Result<()> {
        if self.meta().covariance.is_none() {
            return Ok(());
        }
        self.covariance()?;
        self.whitening()?;
        self.eigenvalues()?;
        self.eigenvectors()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `[n, dim]` rows that are exactly representable in float16.
    fn rows(n: usize, dim: usize, seed: u64) -> Vec<f64> {
        let mut state = seed;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) as f64 / (1u64 << 31) as f64) - 0.5
        };
        (0..n * dim).map(|_| f16::from_f64(next() * 4.0 + 1.5).to_f64()).collect()
    }

    fn naive(x: &[f64], n: usize, dim: usize) -> (Vec<f64>, Vec<f64>) {
        let mean: Vec<f64> = (0..dim).map(|d| (0..n).map(|r| x[r * dim + d]).sum::<f64>() / n as f64).collect();
        let mut cov = vec![0f64; dim * dim];
        for a in 0..dim {
            for b in 0..dim {
                cov[a * dim + b] =
                    (0..n).map(|r| (x[r * dim + a] - mean[a]) * (x[r * dim + b] - mean[b])).sum::<f64>() / n as f64;
            }
        }
        (mean, cov)
    }

    fn accumulate(x: &[f64], dim: usize, block: usize, threads: usize) -> (Vec<f64>, Vec<f64>) {
        let pool = thread_pool(threads).unwrap();
        let shift: Vec<f64> = (0..dim).map(|d| x[d] * 0.5).collect();
        let mut acc = Accumulator::new(dim, shift.clone());
        for chunk in x.chunks(block * dim) {
            let m = chunk.len() / dim;
            let mut cols = vec![0f64; chunk.len()];
            for r in 0..m {
                for d in 0..dim {
                    cols[d * m + r] = chunk[r * dim + d] - shift[d];
                }
            }
            pool.install(|| acc.add(&cols, m));
        }
        acc.finish()
    }

    #[test]
    fn blocked_tiled_covariance_equals_the_naive_one() {
        // dim 300: two tiles per side, the second one partial.
        let (n, dim) = (37, 300);
        let x = rows(n, dim, 1);
        let (mean, cov) = naive(&x, n, dim);
        let (m2, c2) = accumulate(&x, dim, 8, 2);
        for (a, b) in mean.iter().zip(&m2) {
            assert!((a - b).abs() < 1e-12, "{a} {b}");
        }
        for (a, b) in cov.iter().zip(&c2) {
            assert!((a - b).abs() < 1e-10, "{a} {b}");
        }
        let (_, c1) = accumulate(&x, dim, 8, 1);
        assert_eq!(c1, c2, "same bytes at 1 and 2 threads");
    }

    #[test]
    fn eigen_and_whitening_of_a_tiny_matrix() {
        // [[2, 1], [1, 2]]: eigenvalues 3 and 1, eigenvectors (1, 1)/√2 and (1, -1)/√2 (signed so
        // that the largest entry is positive: the first, on a tie).
        let a = [2.0, 1.0, 1.0, 2.0];
        let (values, vectors) = eigen(&a, 2).unwrap();
        assert!((values[0] - 3.0).abs() < 1e-12 && (values[1] - 1.0).abs() < 1e-12, "{values:?}");
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for (v, want) in vectors.iter().zip([h, h, h, -h]) {
            assert!((v - want).abs() < 1e-12, "{vectors:?}");
        }
        let w = whitening_matrix(&values, &vectors, 2, 0.0);
        // W = A^{-1/2}; W A W = I.
        let wa = |r: usize, c: usize| (0..2).map(|k| w[r * 2 + k] * a[k * 2 + c]).sum::<f64>();
        for r in 0..2 {
            for c in 0..2 {
                let v: f64 = (0..2).map(|k| wa(r, k) * w[k * 2 + c]).sum();
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-12, "{r} {c} {v}");
            }
        }
        assert_eq!(w[1], w[2], "symmetric");
        // eps damps: the unit-variance direction gets 1/sqrt(1 + eps).
        let damped = whitening_matrix(&values, &vectors, 2, 1.0);
        let lam1 = damped[0] - damped[1]; // W's eigenvalue along (1, -1)
        assert!((lam1 - 1.0 / 2f64.sqrt()).abs() < 1e-12, "{damped:?}");
    }

    #[test]
    fn whitening_of_a_random_covariance_gives_the_identity() {
        let (n, dim) = (400, 40);
        let x = rows(n, dim, 7);
        let (_, cov) = naive(&x, n, dim);
        let (values, vectors) = eigen(&cov, dim).unwrap();
        assert!(values.windows(2).all(|w| w[0] >= w[1]), "descending");
        let w = whitening_matrix(&values, &vectors, dim, 0.0);
        let at = |m: &[f64], r: usize, c: usize| m[r * dim + c];
        for r in 0..dim {
            for c in 0..dim {
                let v: f64 =
                    (0..dim).map(|k| (0..dim).map(|l| at(&w, r, l) * at(&cov, l, k)).sum::<f64>() * at(&w, c, k)).sum();
                assert!((v - if r == c { 1.0 } else { 0.0 }).abs() < 1e-9, "{r} {c} {v}");
            }
        }
    }
}
