//! The checksum of every stored record: frames, sample and episode records, index records and
//! feature-cache rows are checked against it on every read. One function, so that the choice
//! lives in one place: the low 32 bits of xxh3-64 (`twox-hash`, AVX2 picked at run time), the
//! fastest of CRC-32 (`crc32fast`), CRC-32C and xxh3 at every record size measured
//! (`bench/checksum`; on a gather of 4 KiB feature rows the hash is the cost that shows).

/// The checksum of `bytes`.
#[inline]
pub fn of(bytes: &[u8]) -> u32 {
    twox_hash::XxHash3_64::oneshot(bytes) as u32
}

/// The bytes an index record's checksum covers fit here: a record (at most 48 bytes) and a
/// sample's history (at most 255 frame ids of 4 bytes).
const INLINE: usize = 48 + 255 * 4;

/// The checksum of several parts as if they were one byte string, without allocating for the
/// sizes index records have.
pub struct Hasher {
    inline: [u8; INLINE],
    len: usize,
    spill: Vec<u8>,
}

impl Default for Hasher {
    fn default() -> Self {
        Hasher { inline: [0; INLINE], len: 0, spill: Vec::new() }
    }
}

impl Hasher {
    pub fn new() -> Self {
        Hasher::default()
    }

    #[inline]
    pub fn update(&mut self, bytes: &[u8]) {
        if self.spill.is_empty() && self.len + bytes.len() <= INLINE {
            self.inline[self.len..self.len + bytes.len()].copy_from_slice(bytes);
            self.len += bytes.len();
        } else {
            if self.spill.is_empty() {
                self.spill.extend_from_slice(&self.inline[..self.len]);
            }
            self.spill.extend_from_slice(bytes);
        }
    }

    pub fn finish(self) -> u32 {
        if self.spill.is_empty() {
            of(&self.inline[..self.len])
        } else {
            of(&self.spill)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_hash_like_the_whole_inline_or_not() {
        let data: Vec<u8> = (0..10_000u32).map(|i| (i * 7 % 251) as u8).collect();
        for cut in [0, 40, 1000, INLINE, 1234, 9_999] {
            let mut h = Hasher::new();
            h.update(&data[..cut]);
            h.update(&data[cut..cut.max(1068)]);
            assert_eq!(h.finish(), of(&data[..cut.max(1068)]), "cut {cut}");
        }
        let mut h = Hasher::new();
        h.update(&data[..100]);
        h.update(&data[100..]);
        assert_eq!(h.finish(), of(&data));
        assert_ne!(of(&data), of(&data[1..]));
    }
}
