//! Pillow-exact bicubic resampling of 8-bit images, the antialiased float resampling of the VGGT
//! source, and the cached tables and taps the kernels use.

use super::*;

pub(super) fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Pillow's `precompute_coeffs` for BICUBIC: per output pixel the first input index, the count
/// and the normalised weights (`ksize` per pixel).
pub(super) struct Coeffs {
    pub(super) ksize: usize,
    pub(super) bounds: Vec<(usize, usize)>,
    pub(super) weights: Vec<f64>,
}

pub(super) fn coeffs(in_size: usize, out_size: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut weights = vec![0.0; out_size * ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) truncates toward zero; values here are > -1 only after the clamp.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize - xmin;
        let k = &mut weights[xx * ksize..xx * ksize + ksize];
        let mut ww = 0.0;
        for (x, kx) in k.iter_mut().enumerate().take(xmax) {
            let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
            *kx = w;
            ww += w;
        }
        if ww != 0.0 {
            for kx in k.iter_mut().take(xmax) {
                *kx /= ww;
            }
        }
        bounds.push((xmin, xmax));
    }
    Coeffs { ksize, bounds, weights }
}

/// Fraction bits of Pillow's fixed-point weights: a sum `s` of `weight · sample` products from
/// `1 << (PRECISION_BITS - 1)` becomes the 8-bit `clamp(s >> PRECISION_BITS, 0, 255)`.
pub const PRECISION_BITS: u32 = 32 - 8 - 2;

pub(super) fn fixed_point(c: &Coeffs) -> Vec<i32> {
    c.weights
        .iter()
        .map(|&w| {
            let s = w * (1u32 << PRECISION_BITS) as f64;
            if w < 0.0 {
                (-0.5 + s) as i32
            } else {
                (0.5 + s) as i32
            }
        })
        .collect()
}

#[inline]
pub(super) fn clip8(v: i32) -> u8 {
    if v >= (1 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Pillow's `Image.resize((w, h), BICUBIC)` of an 8-bit RGB image, bit for bit: horizontal pass
/// into an 8-bit buffer (only the rows the vertical pass reads), then the vertical pass; a
/// dimension that keeps its size is not filtered.
pub fn resize_rgb8(src: &Rgb8, out_w: usize, out_h: usize) -> Rgb8 {
    if out_w == src.width && out_h == src.height {
        return src.clone();
    }
    let need_h = out_w != src.width;
    let need_v = out_h != src.height;
    let cv = coeffs(src.height, out_h);
    let kv = fixed_point(&cv);
    let (row_first, row_last) =
        if need_v { (cv.bounds[0].0, cv.bounds[out_h - 1].0 + cv.bounds[out_h - 1].1) } else { (0, src.height) };
    let tmp = if need_h {
        let ch = coeffs(src.width, out_w);
        let kh = fixed_point(&ch);
        let rows = row_last - row_first;
        let mut out = vec![0u8; rows * out_w * 3];
        for y in 0..rows {
            let src_row = &src.data[(y + row_first) * src.width * 3..(y + row_first + 1) * src.width * 3];
            let dst_row = &mut out[y * out_w * 3..(y + 1) * out_w * 3];
            for xx in 0..out_w {
                let (xmin, xn) = ch.bounds[xx];
                let k = &kh[xx * ch.ksize..xx * ch.ksize + xn];
                let mut s = [1i32 << (PRECISION_BITS - 1); 3];
                for (x, &kx) in k.iter().enumerate() {
                    let p = &src_row[(xmin + x) * 3..(xmin + x) * 3 + 3];
                    s[0] += p[0] as i32 * kx;
                    s[1] += p[1] as i32 * kx;
                    s[2] += p[2] as i32 * kx;
                }
                dst_row[xx * 3] = clip8(s[0]);
                dst_row[xx * 3 + 1] = clip8(s[1]);
                dst_row[xx * 3 + 2] = clip8(s[2]);
            }
        }
        Rgb8 { width: out_w, height: rows, data: out }
    } else {
        Rgb8 {
            width: src.width,
            height: row_last - row_first,
            data: src.data[row_first * src.width * 3..row_last * src.width * 3].to_vec(),
        }
    };
    if !need_v {
        return tmp;
    }
    let w3 = tmp.width * 3;
    let mut out = vec![0u8; out_h * w3];
    let mut acc = vec![0i32; w3];
    for yy in 0..out_h {
        let (ymin, yn) = cv.bounds[yy];
        let ymin = ymin - row_first;
        let k = &kv[yy * cv.ksize..yy * cv.ksize + yn];
        acc.fill(1 << (PRECISION_BITS - 1));
        for (y, &ky) in k.iter().enumerate() {
            let row = &tmp.data[(ymin + y) * w3..(ymin + y + 1) * w3];
            for (a, &p) in acc.iter_mut().zip(row) {
                *a += p as i32 * ky;
            }
        }
        for (o, &a) in out[yy * w3..(yy + 1) * w3].iter_mut().zip(&acc) {
            *o = clip8(a);
        }
    }
    Rgb8 { width: tmp.width, height: out_h, data: out }
}

/// Antialiased bicubic resize of a planar f32 image (`[c][h][w]`), in f32: the weights of
/// torch's `interpolate(mode="bicubic", antialias=True, align_corners=False)` (Pillow's filter,
/// `a = -0.5`), width first, then height.
pub fn resize_planar_f32(src: &[f32], channels: usize, h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
    let (mut pass, mut out) = (Vec::new(), Vec::new());
    resize_planar_f32_into(src, channels, (h, w), (out_h, out_w), &mut pass, &mut out);
    out
}

/// [`resize_planar_f32`] into `out`, with `pass` holding the width pass: buffers a caller reuses
/// across images (fresh multi-MB buffers per image cost more in page faults than the arithmetic).
///
/// Each output is its taps' products added in tap order from zero, as a per-pixel loop does. The
/// width pass takes eight rows at a time, transposed in a small tile, through [`resample_rows`],
/// so that eight independent outputs share each vector operation (a sum of only zero products may
/// differ in the sign of that zero, which the normalisation after it removes).
pub(super) fn resize_planar_f32_into(
    src: &[f32],
    channels: usize,
    (h, w): (usize, usize),
    (out_h, out_w): (usize, usize),
    pass: &mut Vec<f32>,
    out: &mut Vec<f32>,
) {
    let mid: &[f32] = if out_w != w {
        let taps = float_resample_taps(w, out_w);
        pass.resize(channels * h * out_w, 0.0); // every element is written below
        let (mut tile_in, mut tile_out) = (vec![[0f32; ROW_BLOCK]; w], vec![[0f32; ROW_BLOCK]; out_w]);
        for (src_rows, dst_rows) in src.chunks(w * ROW_BLOCK).zip(pass.chunks_mut(out_w * ROW_BLOCK)) {
            let rows = src_rows.len() / w;
            for (r, row) in src_rows.chunks_exact(w).enumerate() {
                for (column, &v) in tile_in.iter_mut().zip(row) {
                    column[r] = v;
                }
            }
            resample_columns(&tile_in, &taps, &mut tile_out);
            for (r, row) in dst_rows.chunks_exact_mut(out_w).enumerate().take(rows) {
                for (o, column) in row.iter_mut().zip(&tile_out) {
                    *o = column[r];
                }
            }
        }
        pass
    } else {
        src
    };
    if out_h == h {
        out.clear();
        out.extend_from_slice(mid);
        return;
    }
    let taps = float_resample_taps(h, out_h);
    out.resize(channels * out_h * out_w, 0.0); // resample_rows zeroes what it writes
    for (plane, dst) in mid.chunks_exact(h * out_w).zip(out.chunks_exact_mut(out_h * out_w)) {
        resample_rows(plane, out_w, &taps, dst);
    }
}

/// Rows the width pass resamples together (one AVX register of f32).
pub(super) const ROW_BLOCK: usize = 8;

/// The width pass of [`ROW_BLOCK`] rows held as columns: output column `xx` is the taps of `xx`
/// applied, in order, to the input columns from the tap's first, in a register per column.
pub(super) fn resample_columns(
    columns: &[[f32; ROW_BLOCK]],
    (bounds, ksize, k): &ResampleTaps,
    out: &mut [[f32; ROW_BLOCK]],
) {
    for (xx, o) in out.iter_mut().enumerate() {
        let (xmin, xn) = bounds[xx];
        let mut acc = [0f32; ROW_BLOCK];
        for (&weight, column) in k[xx * ksize..xx * ksize + xn].iter().zip(&columns[xmin..xmin + xn]) {
            for (a, &v) in acc.iter_mut().zip(column) {
                *a += weight * v;
            }
        }
        *o = acc;
    }
}

/// One plane's rows resampled: `dst` row `yy` is the taps of `yy` applied, in order, to the
/// source rows from the tap's first (`dst` is zeroed here).
pub(super) fn resample_rows(plane: &[f32], width: usize, (bounds, ksize, k): &ResampleTaps, dst: &mut [f32]) {
    dst.fill(0.0);
    for (yy, out_row) in dst.chunks_exact_mut(width).enumerate() {
        let (ymin, yn) = bounds[yy];
        for (y, &ky) in k[yy * ksize..yy * ksize + yn].iter().enumerate() {
            let row = &plane[(ymin + y) * width..(ymin + y + 1) * width];
            for (o, &p) in out_row.iter_mut().zip(row) {
                *o += ky * p;
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Patchify

/// Each 8-bit sample's `pixel_values` value per channel, for the Frame source: transformers'
/// rescale and normalise, `float32(float64(v) * (1/255))`, then `(x - mean) / std` in f32.
pub fn qwen_frame_table(q: &QwenOptions) -> [[f32; 256]; 3] {
    let mut lut = [[0f32; 256]; 3];
    for (c, table) in lut.iter_mut().enumerate() {
        for (v, e) in table.iter_mut().enumerate() {
            *e = ((v as f64 * (1.0 / 255.0)) as f32 - q.mean[c]) / q.std[c];
        }
    }
    lut
}

/// Each 8-bit sample's `images_vggt` value: torchvision's ToTensor, `float32(v) / 255`.
pub fn unit_table() -> [f32; 256] {
    std::array::from_fn(|v| v as f32 / 255.0)
}

/// The taps of Pillow's 8-bit resample ([`resize_rgb8`]) of one dimension, `in_size` to
/// `out_size`: per output index the first input index and the tap count, and `ksize` integer
/// weights per output index (zeros after its count) of [`PRECISION_BITS`] fraction bits.
pub fn fixed_resample_taps(in_size: usize, out_size: usize) -> ResampleTaps<i32> {
    let c = coeffs(in_size, out_size);
    let weights = fixed_point(&c);
    (c.bounds, c.ksize, weights)
}

/// Per output index (first input index, tap count), the taps per index, the weights.
pub type ResampleTaps<W = f32> = (Vec<(usize, usize)>, usize, Vec<W>);

/// The taps of the float resample ([`resize_planar_f32`]) of one dimension, `in_size` to
/// `out_size`: per output index the first input index and the tap count, and `ksize` f32 weights
/// per output index (zeros after its count), applied in order.
pub fn float_resample_taps(in_size: usize, out_size: usize) -> ResampleTaps {
    let c = coeffs(in_size, out_size);
    (c.bounds, c.ksize, c.weights.iter().map(|&x| x as f32).collect())
}
