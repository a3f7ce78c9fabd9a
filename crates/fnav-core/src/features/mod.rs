//! The spatial-feature targets of a dataset, cached beside it under `features/<name>/`.
//!
//! - `cache`: the cache's format, its resumable block writer and its checked reader (and the
//!   patch pooling the writer applies);
//! - `stats`: second-order statistics over a cache (covariance, eigenvectors, whitening).

pub mod cache;
pub mod stats;
