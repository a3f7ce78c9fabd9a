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

/// Copies `out.len()` bytes from `src` into `out` and returns their checksum (equal to [`of`] of
/// the copy), reading the source once: on x86_64 with AVX2, records longer than 240 bytes go
/// through one loop that stores each 32-byte load and folds it into xxh3's accumulators, so the
/// hashing overlaps the wait for memory instead of following it (a gathered feature row comes
/// from DRAM or a page fault; `bench/bench_verified_reads.py` measures the difference). `ahead`:
/// the start of the record to be read next, prefetched a cache line per line copied, so that
/// it is in cache when its turn comes without a burst of requests (a hint: any address will do;
/// ignored on the plain path).
///
/// # Safety
///
/// `src` must be valid for reads of `out.len()` bytes that nobody writes during the call, and
/// must not overlap `out`.
#[inline]
pub unsafe fn copy_of(src: *const u8, out: &mut [u8], ahead: Option<*const u8>) -> u32 {
    #[cfg(target_arch = "x86_64")]
    if out.len() > xxh3_long::MIN_LEN && std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present (checked above); the caller's contract covers `src`; `out` is
        // valid for writes of its length and longer than MIN_LEN.
        return unsafe { xxh3_long::copy_hash_avx2(src, out.as_mut_ptr(), out.len(), ahead) } as u32;
    }
    // SAFETY: the caller guarantees `src` is readable for `out.len()` bytes and apart from `out`.
    unsafe { std::ptr::copy_nonoverlapping(src, out.as_mut_ptr(), out.len()) };
    of(out)
}

/// xxh3-64 with the default secret and seed 0 for inputs longer than 240 bytes (the "long"
/// variant: 64-byte stripes into eight 64-bit accumulators, scrambled every 1024 bytes), fused
/// with a copy. Written from the XXH3 specification; tested equal to `twox-hash`.
#[cfg(target_arch = "x86_64")]
mod xxh3_long {
    use std::arch::x86_64::*;

    /// Shorter inputs use other xxh3 variants.
    pub const MIN_LEN: usize = 240;

    const SECRET: [u8; 192] = [
        0xb8, 0xfe, 0x6c, 0x39, 0x23, 0xa4, 0x4b, 0xbe, 0x7c, 0x01, 0x81, 0x2c, 0xf7, 0x21, 0xad, 0x1c, 0xde, 0xd4,
        0x6d, 0xe9, 0x83, 0x90, 0x97, 0xdb, 0x72, 0x40, 0xa4, 0xa4, 0xb7, 0xb3, 0x67, 0x1f, 0xcb, 0x79, 0xe6, 0x4e,
        0xcc, 0xc0, 0xe5, 0x78, 0x82, 0x5a, 0xd0, 0x7d, 0xcc, 0xff, 0x72, 0x21, 0xb8, 0x08, 0x46, 0x74, 0xf7, 0x43,
        0x24, 0x8e, 0xe0, 0x35, 0x90, 0xe6, 0x81, 0x3a, 0x26, 0x4c, 0x3c, 0x28, 0x52, 0xbb, 0x91, 0xc3, 0x00, 0xcb,
        0x88, 0xd0, 0x65, 0x8b, 0x1b, 0x53, 0x2e, 0xa3, 0x71, 0x64, 0x48, 0x97, 0xa2, 0x0d, 0xf9, 0x4e, 0x38, 0x19,
        0xef, 0x46, 0xa9, 0xde, 0xac, 0xd8, 0xa8, 0xfa, 0x76, 0x3f, 0xe3, 0x9c, 0x34, 0x3f, 0xf9, 0xdc, 0xbb, 0xc7,
        0xc7, 0x0b, 0x4f, 0x1d, 0x8a, 0x51, 0xe0, 0x4b, 0xcd, 0xb4, 0x59, 0x31, 0xc8, 0x9f, 0x7e, 0xc9, 0xd9, 0x78,
        0x73, 0x64, 0xea, 0xc5, 0xac, 0x83, 0x34, 0xd3, 0xeb, 0xc3, 0xc5, 0x81, 0xa0, 0xff, 0xfa, 0x13, 0x63, 0xeb,
        0x17, 0x0d, 0xdd, 0x51, 0xb7, 0xf0, 0xda, 0x49, 0xd3, 0x16, 0x55, 0x26, 0x29, 0xd4, 0x68, 0x9e, 0x2b, 0x16,
        0xbe, 0x58, 0x7d, 0x47, 0xa1, 0xfc, 0x8f, 0xf8, 0xb8, 0xd1, 0x7a, 0xd0, 0x31, 0xce, 0x45, 0xcb, 0x3a, 0x8f,
        0x95, 0x16, 0x04, 0x28, 0xaf, 0xd7, 0xfb, 0xca, 0xbb, 0x4b, 0x40, 0x7e,
    ];
    const PRIME32_1: u64 = 0x9E37_79B1;
    const PRIME32_2: u64 = 0x85EB_CA77;
    const PRIME32_3: u64 = 0xC2B2_AE3D;
    const PRIME64_1: u64 = 0x9E37_79B1_85EB_CA87;
    const PRIME64_2: u64 = 0xC2B2_AE3D_27D4_EB4F;
    const PRIME64_3: u64 = 0x1656_67B1_9E37_79F9;
    const PRIME64_4: u64 = 0x85EB_CA77_C2B2_AE63;
    const PRIME64_5: u64 = 0x27D4_EB2F_1656_67C5;
    const PRIME_MX1: u64 = 0x1656_6791_9E37_79F9;
    const STRIPE: usize = 64;
    /// Each stripe of a block moves 8 bytes further into the secret.
    const STRIPES_PER_BLOCK: usize = (SECRET.len() - STRIPE) / 8;
    const BLOCK: usize = STRIPE * STRIPES_PER_BLOCK;
    const SCRAMBLE_AT: usize = SECRET.len() - STRIPE;
    const LAST_STRIPE_AT: usize = SECRET.len() - STRIPE - 7;
    const MERGE_AT: usize = 11;

    /// Folds the 64-byte stripe at `src` into `acc` and stores it at `dst`; asks for the line at
    /// `ahead` (unless null).
    #[inline(always)]
    unsafe fn stripe(acc: &mut [__m256i; 2], src: *const u8, dst: *mut u8, secret: *const u8, ahead: *const u8) {
        if !ahead.is_null() {
            // SAFETY: a prefetch reads nothing the program sees and never faults.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8) };
        }
        for (half, lane) in acc.iter_mut().enumerate() {
            // SAFETY: the callers keep `src`/`dst` + 64 inside the record and
            // `secret` + 64 inside SECRET; unaligned loads and stores have no alignment rule.
            unsafe {
                let data = _mm256_loadu_si256(src.add(32 * half) as *const __m256i);
                _mm256_storeu_si256(dst.add(32 * half) as *mut __m256i, data);
                let keyed = _mm256_xor_si256(data, _mm256_loadu_si256(secret.add(32 * half) as *const __m256i));
                // lo32 * hi32 of every 64-bit lane, plus the neighbouring lane's input.
                let product = _mm256_mul_epu32(keyed, _mm256_shuffle_epi32::<0b00_11_00_01>(keyed));
                let swapped = _mm256_shuffle_epi32::<0b01_00_11_10>(data);
                *lane = _mm256_add_epi64(product, _mm256_add_epi64(*lane, swapped));
            }
        }
    }

    #[inline(always)]
    unsafe fn scramble(acc: &mut [__m256i; 2]) {
        // SAFETY: SCRAMBLE_AT + 64 is the secret's length; the caller has AVX2.
        unsafe {
            let prime = _mm256_set1_epi32(PRIME32_1 as i32);
            for (half, lane) in acc.iter_mut().enumerate() {
                let key = _mm256_loadu_si256(SECRET.as_ptr().add(SCRAMBLE_AT + 32 * half) as *const __m256i);
                let mixed = _mm256_xor_si256(_mm256_xor_si256(*lane, _mm256_srli_epi64::<47>(*lane)), key);
                let low = _mm256_mul_epu32(mixed, prime);
                let high = _mm256_mul_epu32(_mm256_shuffle_epi32::<0b00_11_00_01>(mixed), prime);
                *lane = _mm256_add_epi64(low, _mm256_slli_epi64::<32>(high));
            }
        }
    }

    #[allow(clippy::expect_used)] // 8 bytes of a constant table, at offsets of the code's own
    fn secret_u64(at: usize) -> u64 {
        u64::from_le_bytes(SECRET[at..at + 8].try_into().expect("8 bytes"))
    }

    fn fold_mul(a: u64, b: u64) -> u64 {
        let product = a as u128 * b as u128;
        product as u64 ^ (product >> 64) as u64
    }

    /// The xxh3-64 of the `len` bytes at `src`, copied to `dst` on the way.
    ///
    /// # Safety
    ///
    /// AVX2 is present; `len > MIN_LEN`; `src` is readable and `dst` writable for `len` bytes,
    /// apart, and nobody writes `src` meanwhile.
    #[target_feature(enable = "avx2")]
    pub unsafe fn copy_hash_avx2(src: *const u8, dst: *mut u8, len: usize, ahead: Option<*const u8>) -> u64 {
        let ahead_at = |at: usize| ahead.map_or(std::ptr::null(), |p| p.wrapping_add(at));
        let init = [PRIME32_3, PRIME64_1, PRIME64_2, PRIME64_3, PRIME64_4, PRIME32_2, PRIME64_5, PRIME32_1];
        // SAFETY: every offset below stays inside the `len` bytes (blocks and stripes end at
        // or before len - 1; the last stripe is len - 64 .. len) and inside SECRET; the caller
        // guarantees the rest.
        unsafe {
            let mut acc = [
                _mm256_loadu_si256(init.as_ptr() as *const __m256i),
                _mm256_loadu_si256(init.as_ptr().add(4) as *const __m256i),
            ];
            let blocks = (len - 1) / BLOCK;
            for b in 0..blocks {
                for s in 0..STRIPES_PER_BLOCK {
                    let at = b * BLOCK + s * STRIPE;
                    stripe(&mut acc, src.add(at), dst.add(at), SECRET.as_ptr().add(8 * s), ahead_at(at));
                }
                scramble(&mut acc);
            }
            let stripes = (len - 1 - blocks * BLOCK) / STRIPE;
            for s in 0..stripes {
                let at = blocks * BLOCK + s * STRIPE;
                stripe(&mut acc, src.add(at), dst.add(at), SECRET.as_ptr().add(8 * s), ahead_at(at));
            }
            // The last 64 bytes, overlapping stripes already done: storing them again copies
            // the tail the stripes did not reach.
            let at = len - STRIPE;
            stripe(&mut acc, src.add(at), dst.add(at), SECRET.as_ptr().add(LAST_STRIPE_AT), ahead_at(at));
            let mut lanes = [0u64; 8];
            _mm256_storeu_si256(lanes.as_mut_ptr() as *mut __m256i, acc[0]);
            _mm256_storeu_si256(lanes.as_mut_ptr().add(4) as *mut __m256i, acc[1]);
            let mut h = (len as u64).wrapping_mul(PRIME64_1);
            for pair in 0..4 {
                let at = MERGE_AT + 16 * pair;
                h = h
                    .wrapping_add(fold_mul(lanes[2 * pair] ^ secret_u64(at), lanes[2 * pair + 1] ^ secret_u64(at + 8)));
            }
            h ^= h >> 37;
            h = h.wrapping_mul(PRIME_MX1);
            h ^ (h >> 32)
        }
    }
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

    #[test]
    fn a_copy_hashes_like_its_bytes_at_every_length_and_alignment() {
        let data: Vec<u8> = (0..9_000u64).map(|i| (i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 56) as u8).collect();
        let lengths = (0..=300).chain([1023, 1024, 1025, 1088, 2047, 2048, 4095, 4096, 4097, 4160, 8191, 8192]);
        for len in lengths {
            for shift in [0, 1, 3, 31] {
                let src = &data[shift..shift + len];
                let mut out = vec![0u8; len + shift];
                // SAFETY: `src` is a live slice of `len` bytes, apart from `out`.
                let got = unsafe { copy_of(src.as_ptr(), &mut out[shift..], Some(data.as_ptr())) };
                assert_eq!(&out[shift..], src, "copy, len {len} shift {shift}");
                assert_eq!(got, of(src), "checksum, len {len} shift {shift}");
            }
        }
    }
}
