//! `inspect`: what a dataset holds, from its manifest and index.

use std::path::Path;

use serde::Serialize;

use crate::episode::Skipped;
use crate::error::Result;
use crate::features::cache;
use crate::store::dataset::Dataset;
use crate::store::manifest::{Counts, ShardRecord, SourceRecord};

#[derive(Debug, Serialize)]
pub struct Inspection {
    pub path: String,
    pub dataset_id: String,
    pub sources: Vec<SourceRecord>,
    pub counts: Counts,
    pub total_bytes: u64,
    pub actions: ActionCounts,
    /// Steps per episode.
    pub episode_length: LengthStats,
    pub max_history: u32,
    pub shards: Vec<ShardRecord>,
    pub skipped: Vec<Skipped>,
    pub features: Vec<FeatureCoverage>,
}

/// A feature cache and how much of the dataset it covers.
#[derive(Debug, Serialize)]
pub struct FeatureCoverage {
    pub name: String,
    pub encoder: String,
    pub dim: u32,
    pub pooling: String,
    pub complete: bool,
    pub valid_frames: u64,
    pub frames: u64,
    /// Why the cache cannot be used with this dataset, if it cannot.
    pub problem: Option<String>,
}

/// Samples per action, in action-id order.
#[derive(Debug, Default, Serialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub struct ActionCounts {
    pub stop: u64,
    pub move_forward: u64,
    pub turn_left: u64,
    pub turn_right: u64,
}

#[derive(Debug, Default, Serialize)]
pub struct LengthStats {
    pub min: u64,
    pub median: f64,
    pub mean: f64,
    pub max: u64,
}

pub fn inspect(root: &Path) -> Result<Inspection> {
    let dataset = Dataset::open(root)?;
    let manifest = dataset.manifest();
    let mut histogram = [0u64; 4];
    for i in 0..dataset.num_samples() {
        histogram[dataset.sample(i)?.entry.action as usize] += 1;
    }
    let mut lengths = Vec::with_capacity(dataset.num_episodes() as usize);
    for e in 0..dataset.num_episodes() {
        lengths.push(dataset.episode(e)?.num_samples as u64);
    }
    Ok(Inspection {
        path: root.display().to_string(),
        dataset_id: manifest.dataset_id.clone(),
        sources: manifest.sources.clone(),
        counts: manifest.counts.clone(),
        total_bytes: manifest.shards.iter().map(|s| s.bytes).sum::<u64>()
            + manifest.index.values().map(|f| f.bytes).sum::<u64>(),
        actions: ActionCounts {
            stop: histogram[0],
            move_forward: histogram[1],
            turn_left: histogram[2],
            turn_right: histogram[3],
        },
        episode_length: length_stats(&mut lengths),
        max_history: manifest.options.max_history,
        shards: manifest.shards.clone(),
        skipped: manifest.skipped.clone(),
        features: feature_coverage(root)?,
    })
}

fn feature_coverage(root: &Path) -> Result<Vec<FeatureCoverage>> {
    let mut out = Vec::new();
    for name in cache::list_caches(root)? {
        out.push(match cache::FeatureStore::open(root, &name) {
            Ok(store) => {
                let meta = store.meta();
                FeatureCoverage {
                    name,
                    encoder: meta.spec.encoder.clone(),
                    dim: meta.spec.dim,
                    pooling: meta.spec.pooling.clone(),
                    complete: meta.complete,
                    valid_frames: store.valid_count(),
                    frames: meta.frames,
                    problem: None,
                }
            }
            Err(e) => FeatureCoverage {
                name,
                encoder: String::new(),
                dim: 0,
                pooling: String::new(),
                complete: false,
                valid_frames: 0,
                frames: 0,
                problem: Some(e.to_string()),
            },
        });
    }
    Ok(out)
}

fn length_stats(lengths: &mut [u64]) -> LengthStats {
    if lengths.is_empty() {
        return LengthStats::default();
    }
    lengths.sort_unstable();
    let n = lengths.len();
    let median = if n % 2 == 1 { lengths[n / 2] as f64 } else { (lengths[n / 2 - 1] + lengths[n / 2]) as f64 / 2.0 };
    LengthStats { min: lengths[0], median, mean: lengths.iter().sum::<u64>() as f64 / n as f64, max: lengths[n - 1] }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn length_statistics() {
        let stats = length_stats(&mut [5, 1, 3, 7]);
        assert_eq!((stats.min, stats.max), (1, 7));
        assert_eq!(stats.median, 4.0);
        assert_eq!(stats.mean, 4.0);
    }
}
