//! The fast kernels of the batch path: Pillow's fixed-point bicubic as two planar passes with
//! precomputed, cached, fixed-size tap tables, and the fused "u8 → normalised f32 → final
//! layout" writers. Everything here is bit-identical to the straightforward per-pixel code
//! (`resize_rgb8`, `planar_lut` + `patchify`): padded taps carry weight 0, integer sums are
//! associative, and the float formulas are the same operations in the same order.
//!
//! Speed comes from layout, not from intrinsics: planes of u8 (one channel), a horizontal pass
//! that computes 8 outputs at once from a dense `window × 8` weight block (a broadcast
//! multiply-add LLVM vectorises), a vertical pass over whole rows, and output written once, in
//! place. The hot loops are compiled twice, for the baseline target and for AVX2, and picked
//! at run time.

use std::cell::RefCell;
use std::collections::HashMap;
use std::ops::Range;
use std::rc::Rc;

use super::resample::{coeffs, fixed_point};
use super::{Sample, PRECISION_BITS};

const LANES: usize = 8;
const BIAS: i32 = 1 << (PRECISION_BITS - 1);

#[inline(always)]
fn clip8(v: i32) -> u8 {
    // Same as Pillow's clip8: >= 1 << 30 gives 255, <= 0 gives 0.
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Horizontal taps in blocks of [`LANES`] outputs: block `b` reads `row[base[b]..base[b] + len]`
/// and weighs it with `w[b][j][lane]` (zero outside each output's own taps).
pub(crate) struct HTable {
    pub out: usize,
    len: usize,
    base: Vec<usize>,
    w: Vec<i32>,
    /// The same weights split as `w = hi·2¹¹ + lo` (`lo` in `0..2¹¹`), both i16, for pairs of
    /// window pixels: per block and pair, 8 lanes × (hi_j, hi_j+1), then 8 × (lo_j, lo_j+1).
    /// The pair sums of `vpmaddwd` then give the exact i32 sums with half the multiplies.
    w16: Vec<i16>,
}

/// Vertical taps: output row `y` reads input rows `start[y]..start[y] + taps`.
pub(crate) struct VTable {
    pub taps: usize,
    pub start: Vec<usize>,
    w: Vec<i32>,
}

fn htable(in_size: usize, out_size: usize) -> HTable {
    let c = coeffs(in_size, out_size);
    let k = fixed_point(&c);
    let nb = out_size.div_ceil(LANES);
    let mut len = 0;
    for b in 0..nb {
        let first = c.bounds[b * LANES].0;
        let last =
            (b * LANES..((b + 1) * LANES).min(out_size)).map(|x| c.bounds[x].0 + c.bounds[x].1).max().unwrap_or(first);
        len = len.max(last - first);
    }
    let len = len.min(in_size);
    let mut base = Vec::with_capacity(nb);
    let mut w = vec![0i32; nb * len * LANES];
    for b in 0..nb {
        let s = c.bounds[b * LANES].0.min(in_size - len);
        base.push(s);
        for lane in 0..LANES {
            let xx = b * LANES + lane;
            if xx >= out_size {
                break;
            }
            let (xmin, xn) = c.bounds[xx];
            for j in 0..xn {
                w[(b * len + xmin - s + j) * LANES + lane] = k[xx * c.ksize + j];
            }
        }
    }
    let pairs = len.div_ceil(2);
    let mut w16 = vec![0i16; nb * pairs * 4 * LANES];
    for b in 0..nb {
        for q in 0..pairs {
            for lane in 0..LANES {
                for e in 0..2 {
                    let j = 2 * q + e;
                    let v = if j < len { w[(b * len + j) * LANES + lane] } else { 0 };
                    let o = (b * pairs + q) * 4 * LANES;
                    w16[o + 2 * lane + e] = (v >> 11) as i16;
                    w16[o + 2 * LANES + 2 * lane + e] = (v & 0x7ff) as i16;
                }
            }
        }
    }
    HTable { out: out_size, len, base, w, w16 }
}

fn vtable(in_size: usize, out_size: usize) -> VTable {
    let c = coeffs(in_size, out_size);
    let k = fixed_point(&c);
    let taps = c.bounds.iter().map(|b| b.1).max().unwrap_or(0).min(in_size);
    let mut start = Vec::with_capacity(out_size);
    let mut w = vec![0i32; out_size * taps];
    for (yy, &(ymin, yn)) in c.bounds.iter().enumerate() {
        let s = ymin.min(in_size - taps);
        start.push(s);
        for j in 0..yn {
            w[yy * taps + ymin - s + j] = k[yy * c.ksize + j];
        }
    }
    VTable { taps, start, w }
}

type Cache<T> = HashMap<(usize, usize), Rc<T>>;

thread_local! {
    static TABLES: RefCell<(Cache<HTable>, Cache<VTable>)> = RefCell::new((HashMap::new(), HashMap::new()));
}

/// The cached tables for resizing `in_size → out_size` (a few sizes per run; capped).
pub(crate) fn tables_h(in_size: usize, out_size: usize) -> Rc<HTable> {
    TABLES.with(|t| {
        let map = &mut t.borrow_mut().0;
        if map.len() > 64 {
            map.clear();
        }
        map.entry((in_size, out_size)).or_insert_with(|| Rc::new(htable(in_size, out_size))).clone()
    })
}

pub(crate) fn tables_v(in_size: usize, out_size: usize) -> Rc<VTable> {
    TABLES.with(|t| {
        let map = &mut t.borrow_mut().1;
        if map.len() > 64 {
            map.clear();
        }
        map.entry((in_size, out_size)).or_insert_with(|| Rc::new(vtable(in_size, out_size))).clone()
    })
}

// ---------------------------------------------------------------------------------------------
// Run-time dispatch: the same safe code compiled for AVX2 where the CPU has it.

macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn imp($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) {
                    imp($($arg),*)
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features the function was compiled for.
                    return unsafe { avx2($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

/// Horizontal pass of one plane: rows `rows` of `src` (width `in_w`) into `dst`
/// (`rows.len() × t.out`).
pub(crate) fn hpass(t: &HTable, src: &[u8], in_w: usize, rows: Range<usize>, dst: &mut [u8]) {
    assert!(rows.end * in_w <= src.len() && dst.len() >= rows.len() * t.out);
    assert!(t.base.iter().all(|&b| b + t.len <= in_w) && t.w16.len() == t.base.len() * t.len.div_ceil(2) * 4 * LANES);
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: AVX2 is present; the asserts above bound every load and store.
        unsafe { hpass_avx2(t, src, in_w, rows, dst) };
        return;
    }
    hpass_scalar(t, src, in_w, rows, dst)
}

fn hpass_scalar(t: &HTable, src: &[u8], in_w: usize, rows: Range<usize>, dst: &mut [u8]) {
    let len = t.len;
    let (blocks, _) = t.w.as_chunks::<LANES>();
    for (y, out) in rows.zip(dst.chunks_exact_mut(t.out)) {
        let row = &src[y * in_w..(y + 1) * in_w];
        for (b, &base) in t.base.iter().enumerate() {
            let win = &row[base..base + len];
            let wb = &blocks[b * len..(b + 1) * len];
            let mut acc = [BIAS; LANES];
            for (&p, wj) in win.iter().zip(wb) {
                for l in 0..LANES {
                    acc[l] += p as i32 * wj[l];
                }
            }
            for (o, &a) in out[b * LANES..].iter_mut().zip(&acc) {
                *o = clip8(a);
            }
        }
    }
}

/// The same sums, 8 outputs per vector: per pair of window pixels one broadcast and two
/// `vpmaddwd` (high and low halves of the weights), recombined exactly at the end.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn hpass_avx2(t: &HTable, src: &[u8], in_w: usize, rows: Range<usize>, dst: &mut [u8]) {
    use std::arch::x86_64::*;
    let len = t.len;
    let pairs = len.div_ceil(2);
    let full = t.out / LANES;
    let bias = _mm256_set1_epi32(BIAS);
    let w = t.w16.as_ptr() as *const __m256i;
    for (y, out) in rows.zip(dst.chunks_exact_mut(t.out)) {
        let row = src.as_ptr().add(y * in_w);
        for (b, &base) in t.base.iter().enumerate() {
            let win = row.add(base);
            let wb = w.add(b * pairs * 2);
            let mut hi = _mm256_setzero_si256();
            let mut lo = _mm256_setzero_si256();
            for q in 0..pairs {
                let p0 = *win.add(2 * q) as i32;
                let p1 = if 2 * q + 1 < len { *win.add(2 * q + 1) as i32 } else { 0 };
                let pp = _mm256_set1_epi32(p0 | (p1 << 16));
                hi = _mm256_add_epi32(hi, _mm256_madd_epi16(pp, _mm256_loadu_si256(wb.add(2 * q))));
                lo = _mm256_add_epi32(lo, _mm256_madd_epi16(pp, _mm256_loadu_si256(wb.add(2 * q + 1))));
            }
            let acc = _mm256_add_epi32(_mm256_add_epi32(_mm256_slli_epi32::<11>(hi), lo), bias);
            let v = _mm256_srai_epi32::<{ PRECISION_BITS as i32 }>(acc);
            // i32 -> i16 -> u8 with saturation: the same as clamping to 0..=255.
            let v16 = _mm_packs_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
            let v8 = _mm_packus_epi16(v16, v16);
            if b < full {
                _mm_storel_epi64(out.as_mut_ptr().add(b * LANES) as *mut __m128i, v8);
            } else {
                let mut tail = [0u8; 16];
                _mm_storeu_si128(tail.as_mut_ptr() as *mut __m128i, v8);
                let n = t.out - b * LANES;
                out[b * LANES..].copy_from_slice(&tail[..n]);
            }
        }
    }
}

multiversion! {
    /// Vertical pass of one plane: output rows `rows` from `src` (width `w`, whose first row is
    /// input row `src_first`) into `dst` (`rows.len() × w`).
    pub(crate) fn vpass(t: &VTable, src: &[u8], w: usize, src_first: usize, rows: Range<usize>, dst: &mut [u8]) {
        const CHUNK: usize = 256;
        let taps = t.taps;
        for (yy, out) in rows.zip(dst.chunks_exact_mut(w)) {
            let s = t.start[yy] - src_first;
            let k = &t.w[yy * taps..(yy + 1) * taps];
            let mut x0 = 0;
            while x0 < w {
                let n = CHUNK.min(w - x0);
                let mut acc = [BIAS; CHUNK];
                let acc = &mut acc[..n];
                for (j, &kj) in k.iter().enumerate() {
                    let r = &src[(s + j) * w + x0..(s + j) * w + x0 + n];
                    for (a, &p) in acc.iter_mut().zip(r) {
                        *a += p as i32 * kj;
                    }
                }
                for (o, &a) in out[x0..x0 + n].iter_mut().zip(acc.iter()) {
                    *o = clip8(a);
                }
                x0 += n;
            }
        }
    }
}

multiversion! {
    /// Interleaved RGB to three planes.
    pub(crate) fn deinterleave(rgb: &[u8], planes: &mut [u8]) {
        let n = rgb.len() / 3;
        let (r, rest) = planes.split_at_mut(n);
        let (g, b) = rest.split_at_mut(n);
        for (((px, r), g), b) in rgb.chunks_exact(3).zip(r).zip(g).zip(b) {
            *r = px[0];
            *g = px[1];
            *b = px[2];
        }
    }
}

multiversion! {
    fn to_unit_into(src: &[u8], dst: &mut [f32]) {
        for (o, &v) in dst.iter_mut().zip(src) {
            *o = v as f32 / 255.0;
        }
    }
}

/// torchvision's ToTensor of u8 samples: `float32(v) / 255` (then the output type), written with
/// streaming stores.
pub(crate) fn to_unit<T: Sample>(src: &[u8], dst: &mut [T]) {
    const CHUNK: usize = 256;
    let mut buf = [0f32; CHUNK];
    let mut out = [T::ONE; CHUNK];
    for (s, d) in src.chunks(CHUNK).zip(dst.chunks_mut(CHUNK)) {
        to_unit_into(s, &mut buf[..s.len()]);
        for (o, &v) in out.iter_mut().zip(&buf[..s.len()]) {
            *o = T::from_f32(v);
        }
        stream_copy(d, &out[..s.len()]);
    }
    stream_fence();
}

/// Qwen's patch rows straight from three u8 planes (`[3][h][w]`) through per-channel tables:
/// each row (channel, time, y, x), the frame repeated in time. Each channel's `p × p` slab is
/// built once in a small buffer and then written `t` times in order, with non-temporal stores
/// where the output allows (66 MB per batch of 9 frames: far more than any cache, and read next
/// by someone else), so the output is written once, front to back, without being read first.
#[allow(clippy::too_many_arguments)]
pub(crate) fn patchify_u8<T: Sample>(
    out: &mut [T],
    planes: &[u8],
    h: usize,
    w: usize,
    p: usize,
    m: usize,
    t: usize,
    lut: &[[T; 256]; 3],
) {
    let (gh, gw) = (h / p, w / p);
    let slab = p * p;
    let row_len = 3 * t * slab;
    assert!(out.len() >= (gh / m * m) * (gw / m * m) * row_len && planes.len() >= 3 * h * w);
    let mut buf = vec![lut[0][0]; slab];
    let mut rows = out.chunks_exact_mut(row_len);
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for mh in 0..m {
                for mw in 0..m {
                    #[allow(clippy::expect_used)] // the output buffer is sized by the same plan
                    let dst = rows.next().expect("output sized by the plan");
                    let (y0, x0) = ((bh * m + mh) * p, (bw * m + mw) * p);
                    for (c, table) in lut.iter().enumerate() {
                        for py in 0..p {
                            let s = (c * h + y0 + py) * w + x0;
                            for (o, &v) in buf[py * p..py * p + p].iter_mut().zip(&planes[s..s + p]) {
                                *o = table[v as usize];
                            }
                        }
                        for d in dst[c * t * slab..(c + 1) * t * slab].chunks_exact_mut(slab) {
                            stream_copy(d, &buf);
                        }
                    }
                }
            }
        }
    }
    stream_fence();
}

/// `dst.copy_from_slice(src)`, with non-temporal stores for the 16-byte-aligned body.
#[inline(always)]
fn stream_copy<T: Sample>(dst: &mut [T], src: &[T]) {
    assert_eq!(dst.len(), src.len());
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        let size = std::mem::size_of::<T>();
        let addr = dst.as_ptr() as usize;
        if addr.is_multiple_of(size) {
            let head = (((16 - addr % 16) % 16) / size).min(dst.len());
            dst[..head].copy_from_slice(&src[..head]);
            let per = 16 / size;
            let n = head + (dst.len() - head) / per * per;
            // SAFETY: SSE2 is part of x86_64; every store is a 16-byte-aligned run inside `dst`,
            // every load a 16-byte run inside `src` (T is a plain number: f32 or bf16).
            unsafe {
                let (d, s) = (dst.as_mut_ptr() as *mut u8, src.as_ptr() as *const u8);
                let mut i = head * size;
                while i < n * size {
                    _mm_stream_si128(d.add(i) as *mut __m128i, _mm_loadu_si128(s.add(i) as *const __m128i));
                    i += 16;
                }
            }
            dst[n..].copy_from_slice(&src[n..]);
            return;
        }
    }
    dst.copy_from_slice(src)
}

/// Orders the non-temporal stores before whatever follows (another thread reading the output).
#[inline(always)]
pub(crate) fn stream_fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: SSE is part of x86_64.
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

/// Resizes three u8 planes (`[3][h][w]`) with Pillow's BICUBIC to `out_h × out_w` and keeps
/// output rows `rows`: `dst` becomes `[3][rows.len()][out_w]`. `tmp` is scratch.
#[allow(clippy::too_many_arguments)]
pub(crate) fn resize_planes(
    src: &[u8],
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
    rows: Range<usize>,
    dst: &mut Vec<u8>,
    tmp: &mut Vec<u8>,
) {
    let n = rows.len();
    dst.resize(3 * n * out_w, 0);
    let need_h = out_w != w;
    let need_v = out_h != h;
    match (need_h, need_v) {
        (false, false) => {
            for c in 0..3 {
                dst[c * n * w..(c + 1) * n * w].copy_from_slice(&src[(c * h + rows.start) * w..(c * h + rows.end) * w]);
            }
        }
        (true, false) => {
            let ht = tables_h(w, out_w);
            for c in 0..3 {
                hpass(
                    &ht,
                    &src[c * h * w..(c + 1) * h * w],
                    w,
                    rows.clone(),
                    &mut dst[c * n * out_w..(c + 1) * n * out_w],
                );
            }
        }
        (false, true) => {
            let vt = tables_v(h, out_h);
            for c in 0..3 {
                vpass(&vt, &src[c * h * w..(c + 1) * h * w], w, 0, rows.clone(), &mut dst[c * n * w..(c + 1) * n * w]);
            }
        }
        (true, true) => {
            let ht = tables_h(w, out_w);
            let vt = tables_v(h, out_h);
            if n == 0 {
                return;
            }
            let first = vt.start[rows.start];
            let last = vt.start[rows.end - 1] + vt.taps;
            let m = last - first;
            tmp.resize(m * out_w, 0);
            for c in 0..3 {
                hpass(&ht, &src[c * h * w..(c + 1) * h * w], w, first..last, tmp);
                vpass(&vt, tmp, out_w, first, rows.clone(), &mut dst[c * n * out_w..(c + 1) * n * out_w]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_and_scalar_horizontal_passes_agree() {
        let (w, h) = (203, 5);
        let src: Vec<u8> = (0..w * h).map(|i| ((i * 37 + i / w * 11) % 256) as u8).collect();
        for out in [1, 7, 8, 9, 100, 202, 204, 407, 640] {
            let t = htable(w, out);
            let (mut a, mut b) = (vec![0u8; h * out], vec![1u8; h * out]);
            hpass(&t, &src, w, 0..h, &mut a);
            hpass_scalar(&t, &src, w, 0..h, &mut b);
            assert_eq!(a, b, "{w} -> {out}");
        }
    }

    #[test]
    fn stream_copy_handles_any_alignment_and_length() {
        let src: Vec<f32> = (0..103).map(|i| i as f32).collect();
        for off in 0..4 {
            for n in [0, 1, 3, 4, 5, 17, 99] {
                let mut dst = vec![0f32; 104];
                stream_copy(&mut dst[off..off + n], &src[..n]);
                stream_fence();
                assert_eq!(&dst[off..off + n], &src[..n]);
            }
        }
    }
}
