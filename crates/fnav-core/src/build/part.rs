//! `build-shards --part i/N`: which whole trajectories one part of a partitioned build writes.
//! Every part reads all inputs (cheap: annotations and directory listings) and makes the same
//! dataset-wide decisions (unique episode ids, what a reader skips), then checks and writes
//! only its own contiguous run of trajectories. `merge` joins the parts in order into the
//! dataset one build of all inputs would make.

use crate::error::{FnavError, Result};

/// Part `index` of `count` (0-based, as a Slurm array task id or a Ray task index gives it).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Part {
    pub index: u32,
    pub count: u32,
}

impl Part {
    /// Parses `i/N`, e.g. `0/8` … `7/8`.
    pub fn parse(text: &str) -> Result<Self> {
        let bad =
            |why: &str| FnavError::option("part", format!("`{text}`: {why} (write i/N with 0 <= i < N, e.g. 0/8)"));
        let (i, n) = text.split_once('/').ok_or_else(|| bad("no `/`"))?;
        let index: u32 = i.trim().parse().map_err(|_| bad("the part index is not a whole number"))?;
        let count: u32 = n.trim().parse().map_err(|_| bad("the part count is not a whole number"))?;
        if count == 0 || index >= count {
            return Err(bad("the index must be below the count"));
        }
        Ok(Part { index, count })
    }

    /// The part holding a trajectory whose first frame is `first_frame` of `total_frames`: the
    /// frames are cut into `count` equal ranges, and a trajectory goes with the range its first
    /// frame falls in. Contiguous, in input order, balanced by frames.
    pub fn of_trajectory(count: u32, first_frame: u64, total_frames: u64) -> u32 {
        if total_frames == 0 {
            return 0;
        }
        (first_frame as u128 * count as u128 / total_frames as u128) as u32
    }

    /// The run `[start, end)` of trajectories (by their frame counts, in input order) that this
    /// part writes.
    pub fn select(&self, frame_counts: impl IntoIterator<Item = u64>) -> std::ops::Range<usize> {
        let counts: Vec<u64> = frame_counts.into_iter().collect();
        let total: u64 = counts.iter().sum();
        let (mut start, mut end, mut first_frame) = (counts.len(), counts.len(), 0u64);
        for (t, n) in counts.iter().enumerate() {
            let part = Self::of_trajectory(self.count, first_frame, total);
            if part == self.index && start == counts.len() {
                start = t;
            }
            if part > self.index {
                end = t;
                break;
            }
            first_frame += n;
        }
        start.min(end)..end
    }
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_i_of_n_and_names_what_is_wrong() {
        assert_eq!(Part::parse("3/8").unwrap(), Part { index: 3, count: 8 });
        for bad in ["8/8", "1", "a/2", "0/0", "-1/4"] {
            let e = Part::parse(bad).unwrap_err().to_string();
            assert!(e.contains("part") && e.contains(bad), "{e}");
        }
    }

    #[test]
    fn parts_are_contiguous_cover_everything_once_and_balance_frames() {
        let counts: Vec<u64> = (0..97).map(|t| 50 + (t * 37 % 200)).collect();
        let total: u64 = counts.iter().sum();
        for n in [1u32, 2, 3, 7, 16] {
            let runs: Vec<_> = (0..n).map(|i| Part { index: i, count: n }.select(counts.iter().copied())).collect();
            assert_eq!(runs[0].start, 0);
            assert_eq!(runs.last().unwrap().end, counts.len());
            for w in runs.windows(2) {
                assert_eq!(w[0].end, w[1].start, "{n} parts: {runs:?}");
            }
            let largest = counts.iter().max().unwrap();
            for r in &runs {
                let frames: u64 = counts[r.clone()].iter().sum();
                assert!(frames.abs_diff(total / n as u64) <= *largest, "{n} parts: {frames} of {total}");
            }
        }
    }

    #[test]
    fn a_part_with_no_trajectory_is_empty() {
        // One huge trajectory and one small one cannot fill four parts.
        let runs: Vec<_> = (0..4).map(|i| Part { index: i, count: 4 }.select([1000, 10])).collect();
        assert_eq!(runs.iter().map(|r| r.len()).sum::<usize>(), 2);
        assert!(runs.iter().any(|r| r.is_empty()));
    }
}
