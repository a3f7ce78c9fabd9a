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

use super::{coeffs, fixed_point, PRECISION_BITS};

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
        let last = (b * LANES..((b + 1) * LANES).min(out_size)).map(|x| c.bounds[x].0 + c.bounds[x].1).max().unwrap_or(first);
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
    HTable { out: out_size, len, base, w }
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

thread_local! {
    static TABLES: RefCell<(HashMap<(usize, usize), Rc<HTable>>, HashMap<(usize, usize), Rc<VTable>>)> =
        RefCell::new((HashMap::new(), HashMap::new()));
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
    assert!(t.base.iter().all(|&b| b + t.len <= in_w) && t.w.len() == t.base.len() * t.len * LANES);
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

/// The same sums with one broadcast multiply-add per window pixel (8 outputs per vector).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn hpass_avx2(t: &HTable, src: &[u8], in_w: usize, rows: Range<usize>, dst: &mut [u8]) {
    use std::arch::x86_64::*;
    let len = t.len;
    let full = t.out / LANES;
    let bias = _mm256_set1_epi32(BIAS);
    let w = t.w.as_ptr();
    for (y, out) in rows.zip(dst.chunks_exact_mut(t.out)) {
        let row = src.as_ptr().add(y * in_w);
        for (b, &base) in t.base.iter().enumerate() {
            let win = row.add(base);
            let wb = w.add(b * len * LANES);
            let mut acc0 = bias;
            let mut acc1 = _mm256_setzero_si256();
            let mut j = 0;
            while j + 1 < len {
                let p0 = _mm256_set1_epi32(*win.add(j) as i32);
                let p1 = _mm256_set1_epi32(*win.add(j + 1) as i32);
                acc0 = _mm256_add_epi32(acc0, _mm256_mullo_epi32(p0, _mm256_loadu_si256(wb.add(j * LANES) as *const __m256i)));
                acc1 = _mm256_add_epi32(acc1, _mm256_mullo_epi32(p1, _mm256_loadu_si256(wb.add((j + 1) * LANES) as *const __m256i)));
                j += 2;
            }
            if j < len {
                let p0 = _mm256_set1_epi32(*win.add(j) as i32);
                acc0 = _mm256_add_epi32(acc0, _mm256_mullo_epi32(p0, _mm256_loadu_si256(wb.add(j * LANES) as *const __m256i)));
            }
            let v = _mm256_srai_epi32::<{ PRECISION_BITS as i32 }>(_mm256_add_epi32(acc0, acc1));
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
    /// torchvision's ToTensor of one u8 row: `float32(v) / 255`.
    pub(crate) fn to_unit(src: &[u8], dst: &mut [f32]) {
        for (o, &v) in dst.iter_mut().zip(src) {
            *o = v as f32 / 255.0;
        }
    }
}

multiversion! {
    /// Qwen's patch rows straight from three u8 planes (`[3][h][w]`) through per-channel tables:
    /// each row (channel, time, y, x), the frame repeated in time.
    pub(crate) fn patchify_u8(out: &mut [f32], planes: &[u8], h: usize, w: usize, p: usize, m: usize, t: usize, lut: &[[f32; 256]; 3]) {
        let (gh, gw) = (h / p, w / p);
        let slab = p * p;
        let row_len = 3 * t * slab;
        let mut rows = out.chunks_exact_mut(row_len);
        for bh in 0..gh / m {
            for bw in 0..gw / m {
                for mh in 0..m {
                    for mw in 0..m {
                        let dst = rows.next().expect("output sized by the plan");
                        let (y0, x0) = ((bh * m + mh) * p, (bw * m + mw) * p);
                        for (c, table) in lut.iter().enumerate() {
                            let base = c * t * slab;
                            for py in 0..p {
                                let s = (c * h + y0 + py) * w + x0;
                                let src = &planes[s..s + p];
                                let d = &mut dst[base + py * p..base + py * p + p];
                                for (o, &v) in d.iter_mut().zip(src) {
                                    *o = table[v as usize];
                                }
                            }
                            let (first, rest) = dst[base..base + t * slab].split_at_mut(slab);
                            for copy in rest.chunks_exact_mut(slab) {
                                copy.copy_from_slice(first);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Resizes three u8 planes (`[3][h][w]`) with Pillow's BICUBIC to `out_h × out_w` and keeps
/// output rows `rows`: `dst` becomes `[3][rows.len()][out_w]`. `tmp` is scratch.
#[allow(clippy::too_many_arguments)]
pub(crate) fn resize_planes(src: &[u8], h: usize, w: usize, out_h: usize, out_w: usize, rows: Range<usize>, dst: &mut Vec<u8>, tmp: &mut Vec<u8>) {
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
                hpass(&ht, &src[c * h * w..(c + 1) * h * w], w, rows.clone(), &mut dst[c * n * out_w..(c + 1) * n * out_w]);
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
