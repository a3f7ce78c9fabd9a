//! What the training data loader needs from native code: output memory and sample order.
//!
//! - `page_buffer`: large private output buffers, cheap to fault in (huge pages);
//! - `shared_slots`: shared memory that forked loader workers write batches into, reused;
//! - `permutation`: a keyed O(1)-memory permutation for the elastic sampler.

pub mod page_buffer;
pub mod permutation;
pub mod shared_slots;
