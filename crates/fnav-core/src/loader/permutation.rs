//! A keyed permutation of `0..n` with O(1) memory, for the elastic sampler.
//!
//! [`Permutation`] is a format-preserving cipher: an unbalanced Feistel network over the
//! smallest power of two `2^k >= n` (at least 2^4), keyed by `(seed, epoch)`, with
//! cycle-walking to stay inside `0..n`. Its round function is the splitmix64 finaliser of the
//! half-block plus a round key; the round keys come from a splitmix64 stream seeded by a mix of
//! `seed` and `epoch`. Both directions cost O(rounds × walk) with an expected walk below 2
//! (the domain is less than twice `n`), and the object is 80 bytes whatever `n` is.
//!
//! [`BlockPermutation`] shuffles blocks of `block` consecutive indices instead of single ones
//! (the order inside a block is kept), for reads that stay close together on disk. The last
//! block may be short; its position among the shuffled blocks is found with the inverse
//! permutation, so lookups stay O(1).
//!
//! The order is a pure function of `(n, seed, epoch, block)`: no state, no randomness source.

use crate::{FnavError, Result};

/// Feistel rounds. Four rounds of a random function already give a strong pseudo-random
/// permutation (Luby–Rackoff); eight leave a margin for the cheap round function.
const ROUNDS: usize = 8;
/// The smallest domain is 2^MIN_BITS, so that tiny `n` still get varied orders.
const MIN_BITS: u32 = 4;
const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// The splitmix64 finaliser: a bijective 64-bit mixer with full avalanche.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[inline]
fn mask(bits: u32) -> u64 {
    if bits >= 64 {
        u64::MAX
    } else {
        (1u64 << bits) - 1
    }
}

/// A keyed bijection of `0..n`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Permutation {
    n: u64,
    bits: u32,
    keys: [u64; ROUNDS],
}

impl Permutation {
    /// The permutation of `0..n` for `(seed, epoch)`.
    pub fn new(n: u64, seed: u64, epoch: u64) -> Self {
        let needed = if n <= 1 { 0 } else { 64 - (n - 1).leading_zeros() };
        let bits = needed.max(MIN_BITS);
        // Distinct epochs of one seed give distinct streams (mix64 is a bijection).
        let mut state = mix64(mix64(seed ^ 0x666E_6176_5F73_6D70) ^ epoch.wrapping_mul(GOLDEN));
        let mut keys = [0u64; ROUNDS];
        for k in keys.iter_mut() {
            state = state.wrapping_add(GOLDEN);
            *k = mix64(state);
        }
        Permutation { n, bits, keys }
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    #[inline]
    fn round(&self, i: usize, half: u64) -> u64 {
        mix64(half.wrapping_add(self.keys[i]))
    }

    /// One pass of the cipher over `0..2^bits`. Each round maps (L: a bits, R: b bits) to
    /// (R, L ^ F(R)), so the widths swap every round.
    #[inline]
    fn encrypt(&self, x: u64) -> u64 {
        let (mut a, mut b) = (self.bits / 2, self.bits - self.bits / 2);
        let (mut l, mut r) = (x >> b, x & mask(b));
        for i in 0..ROUNDS {
            let nr = l ^ (self.round(i, r) & mask(a));
            l = r;
            r = nr;
            std::mem::swap(&mut a, &mut b);
        }
        (l << b) | r
    }

    #[inline]
    fn decrypt(&self, y: u64) -> u64 {
        // ROUNDS is even, so the widths after the last round are the initial ones.
        let (mut a, mut b) = (self.bits / 2, self.bits - self.bits / 2);
        let (mut l, mut r) = (y >> b, y & mask(b));
        for i in (0..ROUNDS).rev() {
            let pl = r ^ (self.round(i, l) & mask(b));
            r = l;
            l = pl;
            std::mem::swap(&mut a, &mut b);
        }
        (l << b) | r
    }

    /// The index at position `i` (`i < n`; debug-asserted, use [`Self::get`] for a checked
    /// lookup).
    #[inline]
    pub fn apply(&self, i: u64) -> u64 {
        debug_assert!(i < self.n);
        let mut x = self.encrypt(i);
        while x >= self.n {
            x = self.encrypt(x);
        }
        x
    }

    /// The position of index `x` (`x < n`): `apply(invert(x)) == x`.
    #[inline]
    pub fn invert(&self, x: u64) -> u64 {
        debug_assert!(x < self.n);
        let mut i = self.decrypt(x);
        while i >= self.n {
            i = self.decrypt(i);
        }
        i
    }

    pub fn get(&self, i: u64) -> Result<u64> {
        check(i, self.n)?;
        Ok(self.apply(i))
    }
}

fn check(i: u64, n: u64) -> Result<()> {
    if i < n {
        Ok(())
    } else {
        Err(FnavError::OutOfRange { what: "permutation position", index: i, len: n })
    }
}

/// A permutation of `0..n` that shuffles blocks of `block` consecutive indices and keeps the
/// order inside each block. `block == 1` is the plain [`Permutation`]; with `shuffle == false`
/// it is the identity.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BlockPermutation {
    n: u64,
    block: u64,
    shuffle: bool,
    /// Permutation of the `ceil(n / block)` blocks.
    blocks: Permutation,
    /// Size of the last (possibly short) block, `1..=block` (0 when `n == 0`).
    tail: u64,
    /// Where the last block lands among the shuffled blocks.
    tail_slot: u64,
}

impl BlockPermutation {
    pub fn new(n: u64, seed: u64, epoch: u64, block: u64, shuffle: bool) -> Result<Self> {
        if block == 0 {
            return Err(FnavError::option("block_size", "must be at least 1"));
        }
        let nblocks = n.div_ceil(block);
        let blocks = Permutation::new(nblocks, seed, epoch);
        let (tail, tail_slot) =
            if nblocks == 0 { (0, 0) } else { (n - (nblocks - 1) * block, blocks.invert(nblocks - 1)) };
        Ok(BlockPermutation { n, block, shuffle, blocks, tail, tail_slot })
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The index at position `p < n`.
    #[inline]
    pub fn apply(&self, p: u64) -> u64 {
        debug_assert!(p < self.n);
        if !self.shuffle {
            return p;
        }
        let b = self.block;
        if b == 1 {
            return self.blocks.apply(p);
        }
        let before = self.tail_slot * b;
        let (slot, off) = if p < before {
            (p / b, p % b)
        } else if p < before + self.tail {
            (self.tail_slot, p - before)
        } else {
            let rest = p - before - self.tail;
            (self.tail_slot + 1 + rest / b, rest % b)
        };
        self.blocks.apply(slot) * b + off
    }

    pub fn get(&self, p: u64) -> Result<u64> {
        check(p, self.n)?;
        Ok(self.apply(p))
    }

    /// Fills `out[j]` with the index at position `(start + j * step) mod n`: one rank's slice
    /// of an epoch whose positions wrap around (padding). Needs `n > 0` unless `out` is empty.
    pub fn fill_progression(&self, start: u64, step: u64, out: &mut [u64]) -> Result<()> {
        if out.is_empty() {
            return Ok(());
        }
        if self.n == 0 {
            return Err(FnavError::OutOfRange { what: "permutation position", index: start, len: 0 });
        }
        let n = self.n as u128;
        let step = (step as u128) % n;
        let mut p = (start as u128) % n;
        for o in out.iter_mut() {
            *o = self.apply(p as u64);
            p += step;
            if p >= n {
                p -= n;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sizes() -> Vec<u64> {
        let mut v: Vec<u64> = vec![0, 1, 2, 3, 5, 7, 13, 31, 97, 101, 257, 1009, 4099, 65_521, 100_003];
        for k in 1..=17u32 {
            let p = 1u64 << k;
            v.extend([p - 1, p, p + 1]);
        }
        v.sort();
        v.dedup();
        v
    }

    fn assert_bijection(n: u64, f: impl Fn(u64) -> u64) {
        let mut seen = vec![false; n as usize];
        for i in 0..n {
            let x = f(i);
            assert!(x < n, "n={n}: {i} -> {x} out of range");
            assert!(!seen[x as usize], "n={n}: {x} hit twice");
            seen[x as usize] = true;
        }
    }

    #[test]
    fn permutation_is_a_bijection_with_inverse() {
        for n in sizes() {
            for (seed, epoch) in [(0, 0), (1, 0), (0, 1), (u64::MAX, 12345)] {
                let p = Permutation::new(n, seed, epoch);
                assert_bijection(n, |i| p.apply(i));
                for i in (0..n).step_by(((n / 500) as usize).max(1)) {
                    assert_eq!(p.invert(p.apply(i)), i, "n={n}");
                }
            }
        }
    }

    #[test]
    fn permutation_huge_domains() {
        for n in [u64::MAX, (1 << 63) + 1, 2_430_000_000_000] {
            let p = Permutation::new(n, 7, 3);
            for i in [0, 1, 2, n / 2, n - 2, n - 1] {
                let x = p.apply(i);
                assert!(x < n);
                assert_eq!(p.invert(x), i);
            }
        }
    }

    #[test]
    fn permutation_depends_on_seed_and_epoch() {
        let n = 1000;
        let order = |seed, epoch| {
            let p = Permutation::new(n, seed, epoch);
            (0..n).map(|i| p.apply(i)).collect::<Vec<_>>()
        };
        let mut orders: Vec<Vec<u64>> = (0..20).map(|e| order(0, e)).collect();
        orders.extend((1..10).map(|s| order(s, 0)));
        let identity: Vec<u64> = (0..n).collect();
        for (a, oa) in orders.iter().enumerate() {
            assert_ne!(oa, &identity);
            for ob in &orders[a + 1..] {
                assert_ne!(oa, ob);
                // Unrelated orders agree on about one position in n.
                let same = oa.iter().zip(ob).filter(|(x, y)| x == y).count();
                assert!(same < 10, "{same} fixed positions in common");
            }
        }
        // Pure function of its key.
        assert_eq!(order(3, 4), order(3, 4));
    }

    #[test]
    fn small_n_orders_look_uniform() {
        // The first element of a 5-permutation over 5000 epochs: each value ~1000 times.
        let n = 5;
        let mut counts = [0u32; 5];
        for e in 0..5000 {
            counts[Permutation::new(n, 42, e).apply(0) as usize] += 1;
        }
        for c in counts {
            assert!((850..1150).contains(&c), "{counts:?}");
        }
        // Both orders of two elements occur.
        let firsts: std::collections::HashSet<u64> = (0..64).map(|e| Permutation::new(2, 0, e).apply(0)).collect();
        assert_eq!(firsts.len(), 2);
    }

    #[test]
    fn block_permutation_is_a_bijection_that_keeps_blocks() {
        for n in [0u64, 1, 2, 7, 8, 9, 63, 64, 65, 1000, 1001, 4097] {
            for block in [1u64, 2, 3, 8, 64, 5000] {
                for epoch in 0..3 {
                    let p = BlockPermutation::new(n, 9, epoch, block, true).unwrap();
                    assert_bijection(n, |i| p.apply(i));
                    // Consecutive positions inside a block are consecutive indices.
                    let mut runs = 0;
                    for i in 1..n {
                        if p.apply(i) != p.apply(i - 1) + 1 {
                            runs += 1;
                        }
                    }
                    assert!(runs <= n.div_ceil(block), "n={n} block={block}: {runs} breaks");
                }
            }
        }
    }

    #[test]
    fn block_one_is_the_plain_permutation_and_unshuffled_is_identity() {
        let n = 777;
        let plain = Permutation::new(n, 5, 6);
        let block = BlockPermutation::new(n, 5, 6, 1, true).unwrap();
        let ident = BlockPermutation::new(n, 5, 6, 16, false).unwrap();
        for i in 0..n {
            assert_eq!(block.apply(i), plain.apply(i));
            assert_eq!(ident.apply(i), i);
        }
        assert!(BlockPermutation::new(n, 0, 0, 0, true).is_err());
        assert!(block.get(n).is_err());
    }

    #[test]
    fn progression_wraps_around() {
        let n = 10;
        let p = BlockPermutation::new(n, 1, 2, 1, true).unwrap();
        let mut out = [0u64; 7];
        p.fill_progression(8, 3, &mut out).unwrap();
        let want: Vec<u64> = [8, 11, 14, 17, 20, 23, 26].iter().map(|q| p.apply(q % n)).collect();
        assert_eq!(out.to_vec(), want);
        let empty = BlockPermutation::new(0, 1, 2, 1, true).unwrap();
        assert!(empty.fill_progression(0, 1, &mut []).is_ok());
        assert!(empty.fill_progression(0, 1, &mut out).is_err());
    }
}
