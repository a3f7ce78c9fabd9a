//! The checksum of every stored record: frames, sample and episode records, index records and
//! feature-cache rows are checked against it on every read. One function, so that the choice
//! (measured in `bench/checksum`) lives in one place.

/// The checksum of `bytes`.
#[inline]
pub fn of(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// The checksum of several parts as if they were one byte string.
#[derive(Default)]
pub struct Hasher(crc32fast::Hasher);

impl Hasher {
    pub fn new() -> Self {
        Hasher::default()
    }

    #[inline]
    pub fn update(&mut self, bytes: &[u8]) {
        self.0.update(bytes);
    }

    pub fn finish(self) -> u32 {
        self.0.finalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_hash_like_the_whole() {
        let data: Vec<u8> = (0..10_000u32).map(|i| (i * 7 % 251) as u8).collect();
        let mut h = Hasher::new();
        h.update(&data[..1234]);
        h.update(&data[1234..]);
        assert_eq!(h.finish(), of(&data));
        assert_ne!(of(&data), of(&data[1..]));
    }
}
