//! Which checksum to verify on every read of a stored record? Times four candidates,
//! single-threaded, and prints markdown tables:
//!
//! - CRC-32C with the SSE4.2 `crc32` instruction (`crc32c`, chosen at run time),
//! - IEEE CRC-32 with PCLMULQDQ folding (`crc32fast`, already a dependency of fnav-core),
//! - xxh3-64 from `xxhash-rust` (SIMD path chosen at compile time),
//! - xxh3-64 from `twox-hash` (SIMD path chosen at run time).
//!
//! Tables: (1) ns per call and GB/s at record sizes with the data in cache, and for 4 KiB rows
//! picked at random from a 512 MiB buffer; (2) a feature-cache gather of 64 random 4 KiB rows
//! into a 256 KiB batch: copy only, copy then checksum the copy, checksum the source then copy;
//! (3) that gather as fnav reads it (`fnav_core::store::checksum::copy_of`) against unchecked copies.
//!
//! The host has 2 cores and may be busy, so every figure is the median over many samples, the
//! candidates are interleaved (each round runs every kernel once, starting from a different one
//! each round), and each cell gives the noise as ±half the interquartile range, in % of the median.

use std::hint::black_box;
use std::time::Instant;

/// A feature-cache row: 2048 float16.
const ROW: usize = 4096;
/// The big buffer the random rows come from (~14x the 35.8 MiB L3 of the dev VM).
const BIG: usize = 512 << 20;
const BIG_ROWS: usize = BIG / ROW;
/// Rows per feature-cache batch.
const BATCH: usize = 64;

// ---------------------------------------------------------------------------------------------
// Candidates

/// One checksum, widened to u64 so that all candidates share one signature.
trait Checksum {
    const NAME: &'static str;
    fn sum(data: &[u8]) -> u64;
}

struct Crc32c;
impl Checksum for Crc32c {
    const NAME: &'static str = "CRC-32C (`crc32c`)";
    #[inline]
    fn sum(data: &[u8]) -> u64 {
        crc32c::crc32c(data) as u64
    }
}

struct Crc32Fast;
impl Checksum for Crc32Fast {
    const NAME: &'static str = "CRC-32 (`crc32fast`)";
    #[inline]
    fn sum(data: &[u8]) -> u64 {
        crc32fast::hash(data) as u64
    }
}

struct Xxh3Rust;
impl Checksum for Xxh3Rust {
    const NAME: &'static str = "xxh3-64 (`xxhash-rust`)";
    #[inline]
    fn sum(data: &[u8]) -> u64 {
        xxhash_rust::xxh3::xxh3_64(data)
    }
}

struct Xxh3Twox;
impl Checksum for Xxh3Twox {
    const NAME: &'static str = "xxh3-64 (`twox-hash`)";
    #[inline]
    fn sum(data: &[u8]) -> u64 {
        twox_hash::XxHash3_64::oneshot(data)
    }
}

/// The candidates as plain function pointers, for building kernels by name. The kernels
/// themselves are generic over `Checksum`, so their inner loops call the checksum directly.
struct Candidate {
    name: &'static str,
    sum: fn(&[u8]) -> u64,
    repeat: fn(&[u8], usize),
    rows: fn(&[u8], &[u32], &[u64]) -> usize,
    copy_then_sum: GatherFn,
    sum_then_copy: GatherFn,
}

/// (big buffer, row numbers, output batch, stored checksums) -> mismatches.
type GatherFn = fn(&[u8], &[u32], &mut [u8], &[u64]) -> usize;

fn candidate<C: Checksum>() -> Candidate {
    Candidate {
        name: C::NAME,
        sum: C::sum,
        repeat: repeat::<C>,
        rows: rows::<C>,
        copy_then_sum: copy_then_sum::<C>,
        sum_then_copy: sum_then_copy::<C>,
    }
}

fn candidates() -> Vec<Candidate> {
    vec![candidate::<Crc32c>(), candidate::<Crc32Fast>(), candidate::<Xxh3Rust>(), candidate::<Xxh3Twox>()]
}

// ---------------------------------------------------------------------------------------------
// Kernels. The ones that read random rows compare each checksum with the stored one (`expected`,
// indexed by row) as a reader would, and return the number of mismatches (always 0 here).

/// `iters` checksums of the same buffer (data in cache).
fn repeat<C: Checksum>(buf: &[u8], iters: usize) {
    for _ in 0..iters {
        black_box(C::sum(black_box(buf)));
    }
}

/// Verifies the listed rows of `big` in place.
fn rows<C: Checksum>(big: &[u8], idx: &[u32], expected: &[u64]) -> usize {
    let mut bad = 0;
    for &r in idx {
        let r = r as usize;
        bad += (C::sum(&big[r * ROW..][..ROW]) != expected[r]) as usize;
    }
    bad
}

/// Gather (a): copies the listed rows of `big` into `out`, no checksum.
fn copy_only(big: &[u8], idx: &[u32], out: &mut [u8]) {
    for (dst, &r) in out.chunks_exact_mut(ROW).zip(idx) {
        dst.copy_from_slice(&big[r as usize * ROW..][..ROW]);
    }
    black_box(out);
}

/// Gather (b): copies each row, then verifies the copy (which is now in L1/L2).
fn copy_then_sum<C: Checksum>(big: &[u8], idx: &[u32], out: &mut [u8], expected: &[u64]) -> usize {
    let mut bad = 0;
    for (dst, &r) in out.chunks_exact_mut(ROW).zip(idx) {
        let r = r as usize;
        dst.copy_from_slice(&big[r * ROW..][..ROW]);
        bad += (C::sum(dst) != expected[r]) as usize;
    }
    black_box(out);
    bad
}

/// Gather (c): verifies each source row (pulling it into cache), then copies it.
fn sum_then_copy<C: Checksum>(big: &[u8], idx: &[u32], out: &mut [u8], expected: &[u64]) -> usize {
    let mut bad = 0;
    for (dst, &r) in out.chunks_exact_mut(ROW).zip(idx) {
        let r = r as usize;
        let src = &big[r * ROW..][..ROW];
        bad += (C::sum(src) != expected[r]) as usize;
        dst.copy_from_slice(src);
    }
    black_box(out);
    bad
}

// ---------------------------------------------------------------------------------------------
// Sampling and statistics

/// xorshift64*: the bench's only source of randomness (data bytes and row indices).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn fill(&mut self, buf: &mut [u8]) {
        for chunk in buf.chunks_mut(8) {
            let x = self.next().to_le_bytes();
            chunk.copy_from_slice(&x[..chunk.len()]);
        }
    }
    /// `n` distinct-enough random row numbers of the big buffer.
    fn rows(&mut self, idx: &mut Vec<u32>, n: usize) {
        idx.clear();
        idx.extend((0..n).map(|_| ((self.next() >> 32) % BIG_ROWS as u64) as u32));
    }
}

/// A sample: runs once and returns the seconds of its timed part (set-up, such as drawing
/// random row numbers, is left out).
type Kernel<'a> = Box<dyn FnMut() -> f64 + 'a>;

/// Runs every kernel once per round, `rounds` rounds, round `k` starting at kernel `k % n`, so a
/// slow spell of a busy host falls on every kernel alike. Returns each kernel's samples (seconds).
fn interleaved(kernels: &mut [Kernel], rounds: usize) -> Vec<Vec<f64>> {
    let n = kernels.len();
    for k in kernels.iter_mut() {
        k(); // warm-up: page faults, lazy CPU-feature detection, branch predictors
    }
    let mut out = vec![Vec::with_capacity(rounds); n];
    for round in 0..rounds {
        for j in 0..n {
            let i = (round + j) % n;
            out[i].push(kernels[i]());
        }
    }
    out
}

/// Median and noise (half the interquartile range, in % of the median).
#[derive(Clone, Copy)]
struct Stat {
    median: f64,
    noise_pct: f64,
}

fn stat(samples: &[f64]) -> Stat {
    let mut v = samples.to_vec();
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    let median = q(0.5);
    Stat { median, noise_pct: (q(0.75) - q(0.25)) / 2.0 / median * 100.0 }
}

/// How many back-to-back calls of `f(iters)` make a sample of at least `target` seconds.
fn calibrate(mut f: impl FnMut(usize), target: f64) -> usize {
    let mut iters = 1;
    loop {
        let t = Instant::now();
        f(iters);
        if t.elapsed().as_secs_f64() >= target || iters >= 1 << 26 {
            return iters;
        }
        iters *= 2;
    }
}

fn size_label(n: usize) -> String {
    match n {
        _ if n >= 1 << 20 && n.is_multiple_of(1 << 20) => format!("{} MiB", n >> 20),
        _ if n >= 1024 && n.is_multiple_of(1024) => format!("{} KiB", n >> 10),
        _ => format!("{n} B"),
    }
}

/// "12.3 ns · 2.60 GB/s ±0.4%" for one record of `bytes` taking `st.median` seconds.
fn cell(st: Stat, bytes: usize) -> String {
    let ns = st.median * 1e9;
    let ns = if ns < 100.0 { format!("{ns:.1}") } else { format!("{ns:.0}") };
    format!("{ns} ns · {:.2} GB/s ±{:.1}%", bytes as f64 / st.median / 1e9, st.noise_pct)
}

// ---------------------------------------------------------------------------------------------

fn main() {
    let cands = candidates();
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);

    // Sanity: the published check values, and the two xxh3 crates agree.
    assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
    assert_eq!(crc32fast::hash(b"123456789"), 0xCBF4_3926);
    assert_eq!(xxhash_rust::xxh3::xxh3_64(b""), 0x2D06_8005_38D3_94C2);
    let mut probe = vec![0u8; 70_000];
    rng.fill(&mut probe);
    for n in [0, 1, 3, 4, 8, 16, 17, 128, 129, 240, 241, 1024, 4096, 50_000, 70_000] {
        assert_eq!(Xxh3Rust::sum(&probe[..n]), Xxh3Twox::sum(&probe[..n]), "xxh3 mismatch at {n} B");
    }

    print_environment();

    // Half a second of busy work first, so the core is at its steady clock before any sample.
    let t = Instant::now();
    while t.elapsed().as_secs_f64() < 0.5 {
        black_box(Crc32c::sum(black_box(&probe)));
    }

    // -- Table 1a: same buffer again and again (in L1/L2; 1 MiB is the size of this VM's L2).
    // (size, offset into a 64-byte-aligned buffer): +3 is a record at an arbitrary file offset.
    let cases: &[(usize, usize)] =
        &[(24, 0), (32, 0), (32, 3), (48, 0), (48, 3), (1024, 0), (4096, 0), (50_000, 3), (65_536, 0), (1 << 20, 0)];
    let mut backing = vec![0u8; (1 << 20) + 128];
    rng.fill(&mut backing);
    let buf = &backing[backing.as_ptr().align_offset(64)..]; // 64-byte aligned, like a row of the cache
    let mut scratch_backing = vec![0u8; (1 << 20) + 128];
    let a = scratch_backing.as_ptr().align_offset(64);
    let scratch = &mut scratch_backing[a..];

    println!("### 1. Checksum of one record: ns per call · GB/s (1 GB = 1e9 B) ±noise\n");
    let names: Vec<&str> = cands.iter().map(|c| c.name).collect();
    println!("| record | {} | memcpy of the record (reference) |", names.join(" | "));
    println!("|---|{}---:|", "---:|".repeat(cands.len()));
    const ROUNDS_HOT: usize = 401;
    const TARGET_HOT: f64 = 100e-6; // seconds per sample
    for &(size, off) in cases {
        let data = &buf[off..off + size];
        let mut kernels: Vec<Kernel> = Vec::new();
        let mut iters = Vec::new();
        for c in &cands {
            let f = c.repeat;
            let n = calibrate(|n| f(data, n), TARGET_HOT);
            iters.push(n);
            kernels.push(Box::new(move || {
                let t = Instant::now();
                f(data, n);
                t.elapsed().as_secs_f64()
            }));
        }
        let dst = &mut scratch[off..off + size];
        let copy = |dst: &mut [u8], n: usize| {
            for _ in 0..n {
                dst.copy_from_slice(black_box(data));
                black_box(&mut *dst);
            }
        };
        let n = calibrate(|n| copy(dst, n), TARGET_HOT);
        iters.push(n);
        kernels.push(Box::new(move || {
            let t = Instant::now();
            copy(dst, n);
            t.elapsed().as_secs_f64()
        }));
        let samples = interleaved(&mut kernels, ROUNDS_HOT);
        let label = if off == 0 { size_label(size) } else { format!("{} at offset +{off}", size_label(size)) };
        let cells: Vec<String> = samples
            .iter()
            .zip(&iters)
            .map(|(s, n)| cell(stat(&s.iter().map(|t| t / *n as f64).collect::<Vec<_>>()), size))
            .collect();
        println!("| {label} | {} |", cells.join(" | "));
    }

    // -- The 512 MiB buffer and each candidate's stored checksum of every row.
    let mut big = vec![0u8; BIG];
    rng.fill(&mut big);
    let expected: Vec<Vec<u64>> =
        cands.iter().map(|c| big.chunks_exact(ROW).map(|row| (c.sum)(row)).collect()).collect();
    let big: &[u8] = &big;

    // -- Table 1b: 4 KiB rows at random rows of the big buffer, 256 rows per sample, fresh rows
    // each sample. (~7% of random rows may still be in the L3 from earlier samples.)
    const COLD_ROWS: usize = 256;
    const ROUNDS_COLD: usize = 801;
    let mut kernels: Vec<Kernel> = Vec::new();
    for (k, c) in cands.iter().enumerate() {
        let (f, exp) = (c.rows, &expected[k]);
        let mut r = Rng(1000 + k as u64);
        let mut idx = Vec::new();
        kernels.push(Box::new(move || {
            r.rows(&mut idx, COLD_ROWS);
            let t = Instant::now();
            let bad = f(big, &idx, exp);
            let s = t.elapsed().as_secs_f64();
            assert_eq!(bad, 0);
            s
        }));
    }
    {
        let mut r = Rng(2000);
        let mut idx = Vec::new();
        let mut dst = vec![0u8; ROW];
        kernels.push(Box::new(move || {
            r.rows(&mut idx, COLD_ROWS);
            let t = Instant::now();
            for &i in &idx {
                dst.copy_from_slice(&big[i as usize * ROW..][..ROW]);
                black_box(&mut dst);
            }
            t.elapsed().as_secs_f64()
        }));
    }
    let samples = interleaved(&mut kernels, ROUNDS_COLD);
    let cells: Vec<String> =
        samples.iter().map(|s| cell(stat(&s.iter().map(|t| t / COLD_ROWS as f64).collect::<Vec<_>>()), ROW)).collect();
    println!("| 4 KiB, random rows of 512 MiB | {} |\n", cells.join(" | "));

    // -- Table 2: the feature-cache gather.
    const ROUNDS_GATHER: usize = 4001;
    let mut kernels: Vec<Kernel> = Vec::new();
    {
        let mut r = Rng(3000);
        let (mut idx, mut out) = (Vec::new(), vec![0u8; BATCH * ROW]);
        kernels.push(Box::new(move || {
            r.rows(&mut idx, BATCH);
            let t = Instant::now();
            copy_only(big, &idx, &mut out);
            t.elapsed().as_secs_f64()
        }));
    }
    for (k, c) in cands.iter().enumerate() {
        for (v, f) in [c.copy_then_sum, c.sum_then_copy].into_iter().enumerate() {
            let exp = &expected[k];
            let mut r = Rng(4000 + 10 * k as u64 + v as u64);
            let (mut idx, mut out) = (Vec::new(), vec![0u8; BATCH * ROW]);
            kernels.push(Box::new(move || {
                r.rows(&mut idx, BATCH);
                let t = Instant::now();
                let bad = f(big, &idx, &mut out, exp);
                let s = t.elapsed().as_secs_f64();
                assert_eq!(bad, 0);
                s
            }));
        }
    }
    let samples = interleaved(&mut kernels, ROUNDS_GATHER);
    let base = stat(&samples[0]);
    // Overhead: median over rounds of (this kernel's sample / copy-only sample of the same round) - 1.
    let overhead = |s: &[f64]| {
        let ratios: Vec<f64> = s.iter().zip(&samples[0]).map(|(a, b)| a / b - 1.0).collect();
        stat(&ratios).median * 100.0
    };
    let us = |st: Stat| format!("{:.1} µs ±{:.1}%", st.median * 1e6, st.noise_pct);
    println!(
        "### 2. Gather of {BATCH} random 4 KiB rows (512 MiB buffer) into a {} KiB batch: µs per batch ±noise, overhead over copy only\n",
        BATCH * ROW / 1024
    );
    println!("(a) copy only: **{}** ({:.2} GB/s)\n", us(base), (BATCH * ROW) as f64 / base.median / 1e9);
    println!("| checksum | (b) copy, then checksum the copy | overhead (b) | (c) checksum the source, then copy | overhead (c) |");
    println!("|---|---:|---:|---:|---:|");
    for (k, c) in cands.iter().enumerate() {
        let (b, cc) = (&samples[1 + 2 * k], &samples[2 + 2 * k]);
        println!("| {} | {} | {:+.1}% | {} | {:+.1}% |", c.name, us(stat(b)), overhead(b), us(stat(cc)), overhead(cc));
    }
    println!(
        "\nOverhead = median over the {ROUNDS_GATHER} rounds of the ratio to the copy-only batch of the same round, minus 1."
    );

    // -- Table 3: what fnav ships (fnav_core::store::checksum::copy_of: copy and xxh3 in one pass, the
    // next row requested a line per line copied) against unchecked copies prefetching the way
    // fnav's gather does (the first lines of the next row, before the row is copied).
    let mut kernels: Vec<Kernel> = Vec::new();
    for (k, variant) in ["copy", "copy, next row prefetched", "fnav copy_of"].into_iter().enumerate() {
        let mut r = Rng(5000 + k as u64);
        let (mut idx, mut out) = (Vec::new(), vec![0u8; BATCH * ROW]);
        let exp = &expected[cands.iter().position(|c| c.name.contains("twox-hash")).expect("twox-hash candidate")];
        kernels.push(Box::new(move || {
            r.rows(&mut idx, BATCH);
            let t = Instant::now();
            let bad = gather_fnav_style(variant, big, &idx, &mut out, exp);
            let s = t.elapsed().as_secs_f64();
            assert_eq!(bad, 0);
            s
        }));
    }
    let samples = interleaved(&mut kernels, ROUNDS_GATHER);
    let overhead = |s: &[f64], base: &[f64]| {
        let ratios: Vec<f64> = s.iter().zip(base).map(|(a, b)| a / b - 1.0).collect();
        stat(&ratios).median * 100.0
    };
    println!("\n### 3. The same gather as fnav reads it: µs per batch ±noise\n");
    println!("| kernel | µs per batch | vs copy | vs copy, next row prefetched |");
    println!("|---|---:|---:|---:|");
    for (k, name) in
        ["(a) copy only", "(a') copy, next row's first lines prefetched", "(d) fnav: copy_of, next row streamed"]
            .into_iter()
            .enumerate()
    {
        println!(
            "| {name} | {} | {:+.1}% | {:+.1}% |",
            us(stat(&samples[k])),
            overhead(&samples[k], &samples[0]),
            overhead(&samples[k], &samples[1])
        );
    }
}

/// Gather (a), (a') and (d) of table 3.
fn gather_fnav_style(variant: &str, big: &[u8], idx: &[u32], out: &mut [u8], expected: &[u64]) -> usize {
    let row_ptr = |j: usize| idx.get(j).map(|&r| big.as_ptr().wrapping_add(r as usize * ROW));
    let mut bad = 0;
    for (j, (dst, &r)) in out.chunks_exact_mut(ROW).zip(idx).enumerate() {
        let src = &big[r as usize * ROW..][..ROW];
        if variant != "copy" {
            if let Some(next) = row_ptr(j + 1) {
                for line in 0..4 {
                    // SAFETY: a prefetch never faults and reads nothing the program sees.
                    unsafe {
                        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                            next.wrapping_add(64 * line) as *const i8,
                        )
                    };
                }
            }
        }
        if variant == "fnav copy_of" {
            // SAFETY: `src` is a live slice of ROW bytes apart from `dst`.
            let sum = unsafe { fnav_core::store::checksum::copy_of(src.as_ptr(), dst, row_ptr(j + 1)) };
            bad += (sum as u64 != expected[r as usize] & 0xFFFF_FFFF) as usize;
        } else {
            dst.copy_from_slice(src);
        }
    }
    black_box(out);
    bad
}

/// The CPU features found at run time and the xxhash-rust path picked at compile time.
fn print_environment() {
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("### Environment\n");
    #[cfg(target_arch = "x86_64")]
    {
        let f = |name: &str, on: bool| format!("{name} {}", if on { "yes" } else { "no" });
        println!(
            "- CPU features at run time: {}, {}, {}, {}, {}",
            f("sse4.2", is_x86_feature_detected!("sse4.2")),
            f("pclmulqdq", is_x86_feature_detected!("pclmulqdq")),
            f("vpclmulqdq", is_x86_feature_detected!("vpclmulqdq")),
            f("avx2", is_x86_feature_detected!("avx2")),
            f("avx512f", is_x86_feature_detected!("avx512f")),
        );
    }
    // Mirrors the cfg chain at the top of xxhash-rust's src/xxh3.rs.
    let xxh3_rust = if cfg!(target_feature = "avx512f") {
        "AVX-512"
    } else if cfg!(target_feature = "avx2") {
        "AVX2"
    } else if cfg!(target_feature = "sse2") || cfg!(target_feature = "neon") {
        "SSE2/NEON"
    } else {
        "scalar"
    };
    println!("- xxhash-rust xxh3 path (compile time, from target features): {xxh3_rust}");
    println!("- twox-hash xxh3 path (run time, inputs > 240 B): AVX2 if the CPU has it, else SSE2");
    println!("- crc32c: SSE4.2 `crc32` if the CPU has it (run time); crc32fast: PCLMULQDQ fold (run time)");
    println!("- load average at start: {}", load.trim());
    println!();
}
