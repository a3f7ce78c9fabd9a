//! Reading a built dataset whole, to check it or to say what it holds.
//!
//! - `verify`: every file checksum, chunk CRC and index entry of a dataset (and its feature
//!   caches);
//! - `inspect`: what a dataset holds, from its manifest and index.

pub mod inspect;
pub mod verify;
