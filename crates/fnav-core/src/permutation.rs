//! A keyed permutation of `0..n` with O(1) memory, for the elastic sampler.
