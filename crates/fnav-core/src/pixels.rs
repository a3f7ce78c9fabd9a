//! The native image batch path: encoded JPEG/PNG frames in, model tensors out, one call per
//! batch.
//!
//! Two outputs, each optional:
//! - **Qwen3-VL** `pixel_values` `[sum of patches, C·T·P·P]` and `image_grid_thw` `[n, 3]`,
//!   exactly as transformers' `Qwen2VLImageProcessor` (the processor Qwen3-VL uses) builds them:
//!   `smart_resize` to multiples of `patch·merge` within `[min_pixels, max_pixels]`, bicubic
//!   resampling, rescale by 1/255, normalise by mean/std, the single frame repeated
//!   `temporal_patch_size` times, rows ordered (merge-block row, merge-block column, row in
//!   block, column in block) and each row laid out (channel, time, y, x).
//! - **VGGT** `images_vggt` `[n, 3, H, W]` in `[0, 1]`: the released `load_and_preprocess_images`
//!   in "crop" mode with the target width FutureNav uses (644): width → 644, height →
//!   `round(h·644/w / 14)·14`, bicubic, centre crop of the height to ≤ 644; frames of different
//!   shapes are padded (centred, value 1.0) to the largest, as the released code does.
//!
//! Resampling reproduces Pillow's `Image.resize(..., BICUBIC)` on 8-bit images bit for bit
//! (its fixed-point two-pass filter, `a = -0.5`, support scaled when shrinking), which is what
//! both reference pipelines call. Transparency is composited onto white as Pillow's
//! `alpha_composite` does (transformers' `convert_to_rgb`); grey is replicated to RGB.
//!
//! [`QwenSource::Vggt`] reproduces the released FutureNav training and evaluation code, which
//! feeds the VGGT tensor (not the decoded frame) to the Qwen processor: crop its top-left to
//! multiples of `patch·merge`, resample the float image if `smart_resize` asks for another size
//! (bicubic, antialiased, in f32, as torch's `interpolate(..., antialias=True)` that the fast
//! processor calls), no rescale, normalise.
//!
//! Speed (see `kernels`): each frame is decoded into reused per-thread scratch, split into u8
//! planes, resized with cached fixed-tap tables (an AVX2 horizontal pass, a row-wise vertical
//! pass, only the rows the crop keeps), and written once into the caller's buffers in their
//! final layout; a frame whose size `smart_resize` keeps is not resampled. The per-pixel
//! functions ([`resize_rgb8`], `patchify`) stay as the reference the tests compare against bit
//! for bit.
//!
//! Threads: `threads <= 1` works on the calling thread; more builds a local rayon pool for the
//! call and drops it after. Rayon's global pool is never touched, so the path is safe in forked
//! DataLoader workers.

use std::io::Cursor;

use crate::error::{FnavError, Result};
use crate::image::ImageFormat;

mod kernels;

/// transformers' Qwen3-VL preprocessor_config: `size = {shortest_edge: 65536, longest_edge:
/// 16777216}`, patch 16, temporal patch 2, merge 2, mean = std = 0.5, rescale 1/255, BICUBIC.
#[derive(Debug, Clone, PartialEq)]
pub struct QwenOptions {
    pub patch_size: usize,
    pub temporal_patch_size: usize,
    pub merge_size: usize,
    pub min_pixels: u64,
    pub max_pixels: u64,
    pub mean: [f32; 3],
    pub std: [f32; 3],
    pub source: QwenSource,
}

/// Qwen3-VL's image processor settings (its `preprocessor_config.json`).
pub const PATCH_SIZE: usize = 16;
pub const TEMPORAL_PATCH_SIZE: usize = 2;
pub const MERGE_SIZE: usize = 2;
pub const QWEN3_VL_MIN_PIXELS: u64 = 65_536;
pub const QWEN3_VL_MAX_PIXELS: u64 = 16_777_216;
pub const IMAGE_MEAN: [f32; 3] = [0.5; 3];
pub const IMAGE_STD: [f32; 3] = [0.5; 3];
pub const DEFAULT_QWEN_SOURCE: &str = "frame";
/// FutureNav/JanusVLN's VGGT input width (the released VGGT uses 518) and VGGT's patch, the
/// multiple heights are rounded to.
pub const VGGT_WIDTH: usize = 644;
pub const VGGT_MULTIPLE: usize = 14;
/// The columns of [`BatchPlan::frame_geometry`], per image: the frame's size; the VGGT image's
/// size after the resize, the first row its crop keeps and the rows kept; and the size Qwen's
/// pixels start from (the frame's, or with the VGGT source the VGGT image's top-left crop to the
/// patch grid), resampled to `image_grid_thw · patch_size`.
pub const FRAME_GEOMETRY_COLUMNS: [&str; 8] =
    ["height", "width", "vggt_height", "vggt_width", "vggt_top", "vggt_rows", "qwen_height", "qwen_width"];

impl Default for QwenOptions {
    fn default() -> Self {
        QwenOptions {
            patch_size: PATCH_SIZE,
            temporal_patch_size: TEMPORAL_PATCH_SIZE,
            merge_size: MERGE_SIZE,
            min_pixels: QWEN3_VL_MIN_PIXELS,
            max_pixels: QWEN3_VL_MAX_PIXELS,
            mean: IMAGE_MEAN,
            std: IMAGE_STD,
            source: QwenSource::Frame,
        }
    }
}

/// What the Qwen processor is applied to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QwenSource {
    /// The decoded frame (transformers' processor on the image, as its documentation uses it).
    Frame,
    /// The VGGT-preprocessed frame, cropped to multiples of `patch·merge` (the released
    /// FutureNav training and evaluation code).
    Vggt,
}

impl QwenSource {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "frame" => Ok(QwenSource::Frame),
            "vggt" => Ok(QwenSource::Vggt),
            other => Err(FnavError::option("qwen_source", format!("expected \"frame\" or \"vggt\", not {other:?}"))),
        }
    }
}

/// The released VGGT preprocessing, "crop" mode.
#[derive(Debug, Clone, PartialEq)]
pub struct VggtOptions {
    /// Output width; the released VGGT uses 518, FutureNav/JanusVLN 644.
    pub width: usize,
    /// Heights are rounded to a multiple of this (14, VGGT's patch).
    pub multiple: usize,
}

impl Default for VggtOptions {
    fn default() -> Self {
        VggtOptions { width: VGGT_WIDTH, multiple: VGGT_MULTIPLE }
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct BatchOptions {
    pub qwen: Option<QwenOptions>,
    pub vggt: Option<VggtOptions>,
    /// 0 or 1: the calling thread only; more: a local pool of that many threads for this call.
    pub threads: usize,
}

/// Per-image geometry, known from the headers before any pixel is decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ImageGeometry {
    pub width: usize,
    pub height: usize,
    /// Qwen: the resized height and width, the grid (t, h, w) and the first row in pixel_values.
    pub qwen_size: (usize, usize),
    /// Qwen: the (height, width) `smart_resize` starts from: the frame's, or with the VGGT source
    /// the VGGT image cropped to multiples of `patch·merge`.
    pub qwen_source_size: (usize, usize),
    pub grid_thw: [i64; 3],
    pub qwen_row: usize,
    /// VGGT: the resized (height, width) before cropping, and the crop's first row.
    pub vggt_resized: (usize, usize),
    pub vggt_crop_top: usize,
    pub vggt_size: (usize, usize),
}

/// The layout of one batch's outputs: sizes to allocate, then [`BatchPlan::fill`].
#[derive(Debug, Clone)]
pub struct BatchPlan {
    pub options: BatchOptions,
    pub images: Vec<ImageGeometry>,
    /// Total rows of pixel_values and floats per row.
    pub qwen_rows: usize,
    pub qwen_row_len: usize,
    /// `[n, 3, H, W]` of images_vggt.
    pub vggt_shape: [usize; 4],
}

/// Decoded outputs of a whole batch, for Rust callers (Python fills its own buffers).
#[derive(Debug, Clone)]
pub struct Batch {
    pub pixel_values: Vec<f32>,
    pub qwen_row_len: usize,
    pub image_grid_thw: Vec<[i64; 3]>,
    pub images_vggt: Vec<f32>,
    pub vggt_shape: [usize; 4],
}

/// The element type of the float outputs: `f32` (what transformers' processor returns) or
/// `half::bf16` (what a bfloat16 model casts its pixel inputs to first: the same values, half the
/// bytes to write and to move between processes). Rounding is to nearest, ties to even, as
/// torch's `.to(torch.bfloat16)`.
pub trait Sample: Copy + Send + Sync + 'static {
    const ONE: Self;
    fn from_f32(v: f32) -> Self;
}

impl Sample for f32 {
    const ONE: f32 = 1.0;
    #[inline(always)]
    fn from_f32(v: f32) -> f32 {
        v
    }
}

impl Sample for half::bf16 {
    const ONE: half::bf16 = half::bf16::ONE;
    /// Round to nearest, ties to even, without `half`'s NaN branch (the batch path only makes
    /// finite values), so the conversion loops vectorise; equal to `bf16::from_f32` on finite
    /// input (tested).
    #[inline(always)]
    fn from_f32(v: f32) -> half::bf16 {
        let bits = v.to_bits();
        half::bf16::from_bits(((bits + 0x7fff + ((bits >> 16) & 1)) >> 16) as u16)
    }
}

/// `out` cut into consecutive slices of the given lengths (which sum to at most its length).
fn split_by<T>(mut out: &mut [T], lengths: impl IntoIterator<Item = usize>) -> Vec<&mut [T]> {
    let mut parts = Vec::new();
    for n in lengths {
        let (head, tail) = out.split_at_mut(n);
        parts.push(head);
        out = tail;
    }
    parts
}

fn bad_image(index: usize, message: impl Into<String>) -> FnavError {
    FnavError::BadImage { index, message: message.into() }
}

/// transformers' `smart_resize`: (height, width) as multiples of `factor` within the pixel
/// limits, keeping the aspect ratio as closely as possible. Python's `round` is half-to-even.
pub fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: u64,
    max_pixels: u64,
) -> Result<(usize, usize)> {
    let (h, w, f) = (height as f64, width as f64, factor as f64);
    if h.max(w) / h.min(w) > 200.0 {
        return Err(FnavError::option(
            "height/width",
            format!("absolute aspect ratio must be smaller than 200, got {}", h.max(w) / h.min(w)),
        ));
    }
    let mut h_bar = (h / f).round_ties_even() * f;
    let mut w_bar = (w / f).round_ties_even() * f;
    if h_bar * w_bar > max_pixels as f64 {
        let beta = ((h * w) / max_pixels as f64).sqrt();
        h_bar = f.max((h / beta / f).floor() * f);
        w_bar = f.max((w / beta / f).floor() * f);
    } else if h_bar * w_bar < min_pixels as f64 {
        let beta = (min_pixels as f64 / (h * w)).sqrt();
        h_bar = (h * beta / f).ceil() * f;
        w_bar = (w * beta / f).ceil() * f;
    }
    Ok((h_bar as usize, w_bar as usize))
}

/// The released VGGT "crop" geometry: (resized height, resized width, crop top, cropped height).
pub fn vggt_geometry(height: usize, width: usize, opts: &VggtOptions) -> (usize, usize, usize, usize) {
    let new_w = opts.width;
    let m = opts.multiple as f64;
    // Python: round(height * (new_width / width) / 14) * 14, half to even.
    let new_h = ((height as f64 * (new_w as f64 / width as f64) / m).round_ties_even() * m) as usize;
    if new_h > opts.width {
        let top = (new_h - opts.width) / 2;
        (new_h, new_w, top, opts.width)
    } else {
        (new_h, new_w, 0, new_h)
    }
}

/// Width and height from the header, without decoding pixels.
pub fn header_size(bytes: &[u8]) -> std::result::Result<(usize, usize), String> {
    match ImageFormat::sniff(bytes) {
        Some(ImageFormat::Jpeg) => {
            let mut d = zune_jpeg::JpegDecoder::new(zune_core::bytestream::ZCursor::new(bytes));
            d.decode_headers().map_err(|e| format!("bad JPEG: {e}"))?;
            let (w, h) = d.dimensions().ok_or("bad JPEG: no frame header")?;
            Ok((w, h))
        }
        Some(ImageFormat::Png) => {
            let info = png::Decoder::new(Cursor::new(bytes)).read_info().map_err(|e| format!("bad PNG: {e}"))?;
            let i = info.info();
            Ok((i.width as usize, i.height as usize))
        }
        None => Err("not a JPEG or PNG (unknown magic bytes)".into()),
    }
}

/// An 8-bit RGB image, interleaved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

/// Decodes a JPEG or PNG to RGB, compositing transparency onto white.
pub fn decode_rgb(bytes: &[u8]) -> std::result::Result<Rgb8, String> {
    let mut data = Vec::new();
    let (width, height) = decode_rgb_into(bytes, &mut data)?;
    Ok(Rgb8 { width, height, data })
}

/// [`decode_rgb`] into a reused buffer (`out` becomes `3·w·h` bytes): `(width, height)`.
pub fn decode_rgb_into(bytes: &[u8], out: &mut Vec<u8>) -> std::result::Result<(usize, usize), String> {
    decode_rgb_with(bytes, move |size| {
        out.resize(size, 0);
        Ok(out.as_mut_slice())
    })
}

/// [`decode_rgb`] into `out`, which must be exactly the image's `3·w·h` bytes: `(width, height)`.
pub fn decode_rgb_to(bytes: &[u8], out: &mut [u8]) -> std::result::Result<(usize, usize), String> {
    decode_rgb_with(bytes, move |size| {
        if size == out.len() {
            Ok(out)
        } else {
            Err(format!("{size} decoded bytes for an output of {}", out.len()))
        }
    })
}

/// Decodes into the buffer `out(3·w·h)` gives once the header is read.
fn decode_rgb_with<'a>(
    bytes: &[u8],
    out: impl FnOnce(usize) -> std::result::Result<&'a mut [u8], String>,
) -> std::result::Result<(usize, usize), String> {
    match ImageFormat::sniff(bytes) {
        Some(ImageFormat::Jpeg) => {
            let options = zune_core::options::DecoderOptions::default()
                .jpeg_set_out_colorspace(zune_core::colorspace::ColorSpace::RGB)
                .set_strict_mode(true)
                .set_max_width(1 << 16)
                .set_max_height(1 << 16);
            let mut d = zune_jpeg::JpegDecoder::new_with_options(zune_core::bytestream::ZCursor::new(bytes), options);
            d.decode_headers().map_err(|e| format!("bad JPEG: {e}"))?;
            let (width, height) = d.dimensions().ok_or("bad JPEG: no frame header")?;
            crate::image::check_frame_size(width as u64, height as u64)
                .and_then(|()| crate::image::check_jpeg_data(width as u64, height as u64, bytes.len() as u64))
                .map_err(|e| format!("bad JPEG: {e}"))?;
            let size = d.output_buffer_size().ok_or("bad JPEG: image too large")?;
            if size != width * height * 3 {
                return Err(format!("bad JPEG: {size} output bytes for {width}x{height} RGB"));
            }
            d.decode_into(out(size)?).map_err(|e| format!("bad JPEG: {e}"))?;
            Ok((width, height))
        }
        Some(ImageFormat::Png) => {
            let rgb = decode_png(bytes)?;
            out(rgb.data.len())?.copy_from_slice(&rgb.data);
            Ok((rgb.width, rgb.height))
        }
        None => Err("not a JPEG or PNG (unknown magic bytes)".into()),
    }
}

fn decode_png(bytes: &[u8]) -> std::result::Result<Rgb8, String> {
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    // Palette and tRNS become RGB(A)/GA; 16-bit samples keep their high byte (as Pillow does for
    // 16-bit RGB; Pillow clips 16-bit grey instead, which renders never use).
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let header = reader.info();
    crate::image::check_frame_size(header.width.into(), header.height.into()).map_err(|e| format!("bad PNG: {e}"))?;
    let mut buf = vec![0u8; reader.output_buffer_size().ok_or("bad PNG: image too large")?];
    let info = reader.next_frame(&mut buf).map_err(|e| format!("bad PNG: {e}"))?;
    let (width, height) = (info.width as usize, info.height as usize);
    let buf = &buf[..info.buffer_size()];
    let n = width * height;
    let mut data = vec![0u8; n * 3];
    match info.color_type {
        png::ColorType::Rgb => data.copy_from_slice(&buf[..n * 3]),
        png::ColorType::Grayscale => {
            for (px, &g) in data.chunks_exact_mut(3).zip(buf) {
                px.fill(g);
            }
        }
        png::ColorType::Rgba => {
            for (px, s) in data.chunks_exact_mut(3).zip(buf.chunks_exact(4)) {
                for c in 0..3 {
                    px[c] = over_white(s[c], s[3]);
                }
            }
        }
        png::ColorType::GrayscaleAlpha => {
            for (px, s) in data.chunks_exact_mut(3).zip(buf.chunks_exact(2)) {
                px.fill(over_white(s[0], s[1]));
            }
        }
        png::ColorType::Indexed => return Err("bad PNG: palette was not expanded".into()),
    }
    Ok(Rgb8 { width, height, data })
}

/// One channel of Pillow's `alpha_composite(white, src)` (AlphaComposite.c, 7 extra bits).
#[inline]
pub fn over_white(v: u8, a: u8) -> u8 {
    if a == 0 {
        return 255;
    }
    const BITS: u32 = 7;
    let (v, a) = (v as u32, a as u32);
    let blend = 255 * (255 - a);
    let outa255 = a * 255 + blend;
    let coef1 = a * 255 * 255 * (1 << BITS) / outa255;
    let coef2 = 255 * (1 << BITS) - coef1;
    let tmp = v * coef1 + 255 * coef2 + (0x80 << BITS);
    ((((tmp >> 8) + tmp) >> 8) >> BITS) as u8
}

// ---------------------------------------------------------------------------------------------
// Resampling

fn bicubic(x: f64) -> f64 {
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
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    weights: Vec<f64>,
}

fn coeffs(in_size: usize, out_size: usize) -> Coeffs {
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

fn fixed_point(c: &Coeffs) -> Vec<i32> {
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
fn clip8(v: i32) -> u8 {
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
fn resize_planar_f32_into(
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
const ROW_BLOCK: usize = 8;

/// The width pass of [`ROW_BLOCK`] rows held as columns: output column `xx` is the taps of `xx`
/// applied, in order, to the input columns from the tap's first, in a register per column.
fn resample_columns(columns: &[[f32; ROW_BLOCK]], (bounds, ksize, k): &ResampleTaps, out: &mut [[f32; ROW_BLOCK]]) {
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
fn resample_rows(plane: &[f32], width: usize, (bounds, ksize, k): &ResampleTaps, dst: &mut [f32]) {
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

/// Writes one image's rows of pixel_values from a planar (`[3][h][w]`) normalised image:
/// each row copies `patch` runs of `patch` floats per channel, then repeats the slab in time.
fn patchify<T: Sample>(out: &mut [T], plane: &[f32], h: usize, w: usize, q: &QwenOptions) {
    let (p, m, t) = (q.patch_size, q.merge_size, q.temporal_patch_size);
    let (gh, gw) = (h / p, w / p);
    let row_len = 3 * t * p * p;
    let slab = p * p;
    let mut rows = out.chunks_exact_mut(row_len);
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for mh in 0..m {
                for mw in 0..m {
                    let dst = rows.next().expect("output sized by the plan");
                    let (y0, x0) = ((bh * m + mh) * p, (bw * m + mw) * p);
                    for c in 0..3 {
                        let base = c * t * slab;
                        for py in 0..p {
                            let src = (c * h + y0 + py) * w + x0;
                            for (o, &v) in dst[base + py * p..base + py * p + p].iter_mut().zip(&plane[src..src + p]) {
                                *o = T::from_f32(v);
                            }
                        }
                        for ti in 1..t {
                            dst.copy_within(base..base + slab, base + ti * slab);
                        }
                    }
                }
            }
        }
    }
}

/// Interleaved RGB8 to planar f32 through a per-channel table.
#[cfg(test)]
fn planar_lut(rgb: &Rgb8, rows: std::ops::Range<usize>, lut: &[[f32; 256]; 3]) -> Vec<f32> {
    let (w, n) = (rgb.width, rows.len());
    let mut planar = vec![0f32; 3 * n * w];
    let (r, rest) = planar.split_at_mut(n * w);
    let (g, b) = rest.split_at_mut(n * w);
    let src = &rgb.data[rows.start * w * 3..rows.end * w * 3];
    for (i, px) in src.chunks_exact(3).enumerate() {
        r[i] = lut[0][px[0] as usize];
        g[i] = lut[1][px[1] as usize];
        b[i] = lut[2][px[2] as usize];
    }
    planar
}

/// The released FutureNav path: the VGGT image (planar f32 `[3][vh][vw]`) cropped to multiples of
/// `patch·merge`, resampled in f32 if `smart_resize` asks for another size, normalised, patchified.
#[cfg(test)]
fn qwen_from_vggt<T: Sample>(
    qwen_out: &mut [T],
    planar: &[f32],
    vh: usize,
    vw: usize,
    rh: usize,
    rw: usize,
    q: &QwenOptions,
) {
    qwen_from_vggt_with(&mut FloatScratch::default(), qwen_out, planar, (vh, vw), (rh, rw), q);
}

/// Buffers of the float (VGGT-source) Qwen path, reused across images.
#[derive(Default)]
struct FloatScratch {
    unit: Vec<f32>,
    crop: Vec<f32>,
    pass: Vec<f32>,
    out: Vec<f32>,
}

fn qwen_from_vggt_with<T: Sample>(
    f: &mut FloatScratch,
    qwen_out: &mut [T],
    planar: &[f32],
    (vh, vw): (usize, usize),
    (rh, rw): (usize, usize),
    q: &QwenOptions,
) {
    let p = q.patch_size;
    let (sh, sw) = (vh - (vh / p) % q.merge_size * p, vw - (vw / p) % q.merge_size * p);
    let crop: &[f32] = if (sh, sw) == (vh, vw) {
        &planar[..3 * vh * vw]
    } else {
        f.crop.clear();
        for c in 0..3 {
            for y in 0..sh {
                f.crop.extend_from_slice(&planar[(c * vh + y) * vw..(c * vh + y) * vw + sw]);
            }
        }
        &f.crop
    };
    resize_planar_f32_into(crop, 3, (sh, sw), (rh, rw), &mut f.pass, &mut f.out);
    for (c, plane) in f.out.chunks_exact_mut(rh * rw).enumerate() {
        for v in plane.iter_mut() {
            *v = (*v - q.mean[c]) / q.std[c];
        }
    }
    patchify(qwen_out, &f.out, rh, rw, q);
}

/// Per-thread buffers reused across images and calls.
#[derive(Default)]
struct Scratch {
    rgb: Vec<u8>,
    planes: Vec<u8>,
    resized: Vec<u8>,
    qwen: Vec<u8>,
    tmp: Vec<u8>,
    float: FloatScratch,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

// ---------------------------------------------------------------------------------------------
// The batch

impl BatchPlan {
    /// Reads every header and lays out the outputs. Fails on the first unreadable image, naming
    /// its index.
    pub fn new(images: &[&[u8]], options: &BatchOptions) -> Result<BatchPlan> {
        if let Some(q) = &options.qwen {
            if q.patch_size == 0 || q.merge_size == 0 || q.temporal_patch_size == 0 {
                return Err(FnavError::option(
                    "patch_size/merge_size/temporal_patch_size",
                    "patch_size, merge_size and temporal_patch_size must be positive",
                ));
            }
        }
        if let Some(v) = &options.vggt {
            if v.width == 0 || v.multiple == 0 {
                return Err(FnavError::option("vggt_width", "the VGGT width and patch multiple must be positive"));
            }
        }
        let mut geoms = Vec::with_capacity(images.len());
        let mut qwen_rows = 0;
        for (i, bytes) in images.iter().enumerate() {
            let (width, height) = header_size(bytes).map_err(|e| bad_image(i, e))?;
            if width == 0 || height == 0 {
                return Err(bad_image(i, format!("empty image ({width}x{height})")));
            }
            // Qwen's "vggt" source needs the VGGT geometry even when images_vggt is not asked for.
            let vopts = options.vggt.clone().unwrap_or_default();
            let (vh, vw, top, crop_h) = vggt_geometry(height, width, &vopts);
            if vh == 0 {
                return Err(bad_image(i, format!("{width}x{height} is too flat for the VGGT geometry")));
            }
            let mut g = ImageGeometry {
                width,
                height,
                qwen_size: (0, 0),
                qwen_source_size: (0, 0),
                grid_thw: [0; 3],
                qwen_row: qwen_rows,
                vggt_resized: (vh, vw),
                vggt_crop_top: top,
                vggt_size: (crop_h, vw),
            };
            if let Some(q) = &options.qwen {
                let factor = q.patch_size * q.merge_size;
                let (sh, sw) = match q.source {
                    QwenSource::Frame => (height, width),
                    QwenSource::Vggt => {
                        let (h, w) = (crop_h, vw);
                        (
                            h - (h / q.patch_size) % q.merge_size * q.patch_size,
                            w - (w / q.patch_size) % q.merge_size * q.patch_size,
                        )
                    }
                };
                if sh == 0 || sw == 0 {
                    return Err(bad_image(
                        i,
                        format!("{width}x{height} leaves nothing after the crop to the patch grid"),
                    ));
                }
                let (rh, rw) = smart_resize(sh, sw, factor, q.min_pixels, q.max_pixels).map_err(|e| match e {
                    FnavError::InvalidOption { message, .. } => bad_image(i, message),
                    other => other,
                })?;
                let (gh, gw) = (rh / q.patch_size, rw / q.patch_size);
                g.qwen_size = (rh, rw);
                g.qwen_source_size = (sh, sw);
                g.grid_thw = [1, gh as i64, gw as i64];
                qwen_rows += gh * gw;
            }
            geoms.push(g);
        }
        let qwen_row_len = options.qwen.as_ref().map_or(0, |q| 3 * q.temporal_patch_size * q.patch_size * q.patch_size);
        let vggt_shape = match &options.vggt {
            Some(_) => {
                let h = geoms.iter().map(|g| g.vggt_size.0).max().unwrap_or(0);
                let w = geoms.iter().map(|g| g.vggt_size.1).max().unwrap_or(0);
                [images.len(), 3, h, w]
            }
            None => [0; 4],
        };
        Ok(BatchPlan { options: options.clone(), images: geoms, qwen_rows, qwen_row_len, vggt_shape })
    }

    pub fn qwen_len(&self) -> usize {
        self.qwen_rows * self.qwen_row_len
    }

    pub fn vggt_len(&self) -> usize {
        self.vggt_shape.iter().product()
    }

    pub fn grid_thw(&self) -> Vec<[i64; 3]> {
        if self.options.qwen.is_some() {
            self.images.iter().map(|g| g.grid_thw).collect()
        } else {
            Vec::new()
        }
    }

    /// Bytes of the decoded frames [`BatchPlan::fill_frames`] writes: each image's `3·h·w`.
    pub fn frames_len(&self) -> usize {
        self.frame_lengths().iter().sum()
    }

    fn frame_lengths(&self) -> Vec<usize> {
        self.images.iter().map(|g| 3 * g.height * g.width).collect()
    }

    /// Per image, what a consumer of the decoded frames needs to make the model's inputs from
    /// them: [`FRAME_GEOMETRY_COLUMNS`] (the VGGT columns are those of the default VGGT options
    /// when the plan has none; the Qwen ones 0 without Qwen).
    pub fn frame_geometry(&self) -> Vec<[i64; FRAME_GEOMETRY_COLUMNS.len()]> {
        let qwen = self.options.qwen.is_some();
        self.images
            .iter()
            .map(|g| {
                let (qh, qw) = if qwen { g.qwen_source_size } else { (0, 0) };
                [g.height, g.width, g.vggt_resized.0, g.vggt_resized.1, g.vggt_crop_top, g.vggt_size.0, qh, qw]
                    .map(|v| v as i64)
            })
            .collect()
    }

    /// Decodes and writes every image into `qwen_out` (`qwen_len()` samples) and `vggt_out`
    /// (`vggt_len()` samples). The images must be those the plan was made from.
    pub fn fill<T: Sample>(&self, images: &[&[u8]], qwen_out: &mut [T], vggt_out: &mut [T]) -> Result<()> {
        if qwen_out.len() != self.qwen_len() || vggt_out.len() != self.vggt_len() {
            return Err(FnavError::Misuse("output buffers do not match the plan".into()));
        }
        let rows: Vec<usize> = self.images.iter().map(|g| (g.grid_thw[1] * g.grid_thw[2]) as usize).collect();
        let qwen_parts = split_by(qwen_out, rows.iter().map(|r| r * self.qwen_row_len));
        self.per_image(images, qwen_parts, self.vggt_parts(vggt_out), |bytes, g, q, v| self.fill_one(bytes, g, q, v))
    }

    /// The frames decoded and nothing more: each image's `[h][w][3]` RGB bytes, one image after
    /// another (`frames_len()` bytes). What crosses a DataLoader's process boundary with
    /// `dtype="uint8"`: about a twelfth of `pixel_values` and `images_vggt` in float32 for
    /// 640x480 frames, and the CPU's work is the decode alone; the resampling (Pillow's, exact in
    /// integers), the rescale, normalisation and patch layout are done from them on the training
    /// device, with [`BatchPlan::frame_geometry`] and the taps of [`fixed_resample_taps`] and
    /// [`float_resample_taps`].
    pub fn fill_frames(&self, images: &[&[u8]], out: &mut [u8]) -> Result<()> {
        if out.len() != self.frames_len() {
            return Err(FnavError::Misuse("output buffers do not match the plan".into()));
        }
        let parts = split_by(out, self.frame_lengths());
        let none: Vec<&mut [u8]> = (0..self.images.len()).map(|_| Default::default()).collect();
        self.per_image(images, parts, none, |bytes, g, frame, _| {
            let (width, height) = decode_rgb_to(bytes, frame)?;
            if (width, height) != (g.width, g.height) {
                return Err(format!("decoded {width}x{height}, header said {}x{}", g.width, g.height));
            }
            Ok(())
        })
    }

    /// `images_vggt`'s per-image slices (empty slices without VGGT).
    fn vggt_parts<'a, T>(&self, vggt_out: &'a mut [T]) -> Vec<&'a mut [T]> {
        let per_image = if self.images.is_empty() { 0 } else { self.vggt_len() / self.images.len() };
        let mut parts: Vec<&mut [T]> =
            if per_image > 0 { vggt_out.chunks_mut(per_image).collect() } else { Vec::new() };
        parts.resize_with(self.images.len(), Default::default);
        parts
    }

    /// Runs `one` on every image with its disjoint output slices, on this thread or a pool of
    /// `threads` made for the call; the first failing image (lowest index) is the one reported.
    fn per_image<A: Send, B: Send>(
        &self,
        images: &[&[u8]],
        qwen_parts: Vec<&mut [A]>,
        vggt_parts: Vec<&mut [B]>,
        one: impl Fn(&[u8], &ImageGeometry, &mut [A], &mut [B]) -> std::result::Result<(), String> + Sync,
    ) -> Result<()> {
        if images.len() != self.images.len() {
            return Err(FnavError::Misuse(format!(
                "the plan is for {} images, fill got {}",
                self.images.len(),
                images.len()
            )));
        }
        let jobs: Vec<_> =
            images.iter().zip(&self.images).zip(qwen_parts.into_iter().zip(vggt_parts)).enumerate().collect();
        #[allow(clippy::type_complexity)]
        let run = |(i, ((bytes, g), (q, v))): (usize, ((&&[u8], &ImageGeometry), (&mut [A], &mut [B])))| {
            one(bytes, g, q, v).map_err(|e| bad_image(i, e))
        };
        if self.options.threads <= 1 || images.len() <= 1 {
            jobs.into_iter().try_for_each(run)
        } else {
            use rayon::prelude::*;
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(self.options.threads.min(images.len()))
                .build()
                .map_err(|e| FnavError::Resource {
                    message: format!("cannot start {} image threads", self.options.threads),
                    source: std::io::Error::other(e),
                })?;
            let results: Vec<Result<()>> = pool.install(|| jobs.into_par_iter().map(run).collect());
            results.into_iter().collect()
        }
    }

    /// Decodes into scratch and splits into u8 planes (`s.planes`, `[3][h][w]`); (width, height).
    fn decode_planes(
        &self,
        bytes: &[u8],
        g: &ImageGeometry,
        s: &mut Scratch,
    ) -> std::result::Result<(usize, usize), String> {
        let (width, height) = decode_rgb_into(bytes, &mut s.rgb)?;
        if (width, height) != (g.width, g.height) {
            return Err(format!("decoded {width}x{height}, header said {}x{}", g.width, g.height));
        }
        s.planes.resize(3 * width * height, 0);
        kernels::deinterleave(&s.rgb[..3 * width * height], &mut s.planes);
        Ok((width, height))
    }

    /// Writes the VGGT frame's kept rows (`resized`, `[3][crop h][vw]`) into its slice of
    /// `images_vggt` as `v / 255`; a frame smaller than the batch's largest is centred on white
    /// (1.0), as the released code does for mixed shapes.
    fn place_vggt<T: Sample>(&self, g: &ImageGeometry, resized: &[u8], out: &mut [T]) {
        let [_, _, bh, bw] = self.vggt_shape;
        let (ch, vw) = (g.vggt_size.0, g.vggt_resized.1);
        if (ch, vw) == (bh, bw) {
            kernels::to_unit(&resized[..3 * ch * vw], out);
            return;
        }
        out.fill(T::ONE);
        let (pt, pl) = ((bh - ch) / 2, (bw - vw) / 2);
        for c in 0..3 {
            for y in 0..ch {
                let (d, src) = ((c * bh + pt + y) * bw + pl, (c * ch + y) * vw);
                kernels::to_unit(&resized[src..src + vw], &mut out[d..d + vw]);
            }
        }
    }

    /// The VGGT frame's kept rows, resized from `s.planes` into `s.resized` (`[3][crop h][vw]`).
    fn resize_vggt(&self, g: &ImageGeometry, h: usize, w: usize, s: &mut Scratch) {
        let (vh, vw) = g.vggt_resized;
        let (ch, top) = (g.vggt_size.0, g.vggt_crop_top);
        kernels::resize_planes(&s.planes, h, w, vh, vw, top..top + ch, &mut s.resized, &mut s.tmp);
    }

    /// One image: decode into reused scratch, split into u8 planes, resize each output's rows
    /// straight from them, and write the floats once, in their final place.
    fn fill_one<T: Sample>(
        &self,
        bytes: &[u8],
        g: &ImageGeometry,
        qwen_out: &mut [T],
        vggt_out: &mut [T],
    ) -> std::result::Result<(), String> {
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let s = &mut *s;
            self.fill_one_with(bytes, g, qwen_out, vggt_out, s)
        })
    }

    fn fill_one_with<T: Sample>(
        &self,
        bytes: &[u8],
        g: &ImageGeometry,
        qwen_out: &mut [T],
        vggt_out: &mut [T],
        s: &mut Scratch,
    ) -> std::result::Result<(), String> {
        let (w, h) = self.decode_planes(bytes, g, s)?;
        let qwen_vggt = self.options.qwen.as_ref().is_some_and(|q| q.source == QwenSource::Vggt);
        if self.options.vggt.is_some() || qwen_vggt {
            self.resize_vggt(g, h, w, s);
        }
        if self.options.vggt.is_some() {
            self.place_vggt(g, &s.resized, vggt_out);
        }
        if let Some(q) = &self.options.qwen {
            let (rh, rw) = g.qwen_size;
            match q.source {
                QwenSource::Frame => {
                    let lut = qwen_frame_table(q).map(|table| table.map(T::from_f32));
                    let planes: &[u8] = if (rh, rw) == (h, w) {
                        &s.planes
                    } else {
                        kernels::resize_planes(&s.planes, h, w, rh, rw, 0..rh, &mut s.qwen, &mut s.tmp);
                        &s.qwen
                    };
                    kernels::patchify_u8(
                        qwen_out,
                        planes,
                        rh,
                        rw,
                        q.patch_size,
                        q.merge_size,
                        q.temporal_patch_size,
                        &lut,
                    );
                }
                QwenSource::Vggt => {
                    let (vh, vw) = g.vggt_size;
                    let mut unit = std::mem::take(&mut s.float.unit);
                    unit.resize(3 * vh * vw, 0.0);
                    kernels::to_unit(&s.resized[..3 * vh * vw], &mut unit);
                    qwen_from_vggt_with(&mut s.float, qwen_out, &unit, (vh, vw), (rh, rw), q);
                    s.float.unit = unit;
                }
            }
        }
        Ok(())
    }

    /// The straightforward per-image path the fast one must equal bit for bit (tests).
    #[cfg(test)]
    fn fill_one_reference(
        &self,
        bytes: &[u8],
        g: &ImageGeometry,
        qwen_out: &mut [f32],
        vggt_out: &mut [f32],
    ) -> std::result::Result<(), String> {
        let rgb = decode_rgb(bytes)?;
        if (rgb.width, rgb.height) != (g.width, g.height) {
            return Err(format!("decoded {}x{}, header said {}x{}", rgb.width, rgb.height, g.width, g.height));
        }
        let need_vggt =
            self.options.vggt.is_some() || self.options.qwen.as_ref().is_some_and(|q| q.source == QwenSource::Vggt);
        // The VGGT image, planar f32 in [0, 1], before batch padding.
        let vggt = need_vggt.then(|| {
            let (vh, vw) = g.vggt_resized;
            let resized = resize_rgb8(&rgb, vw, vh);
            let (ch, top) = (g.vggt_size.0, g.vggt_crop_top);
            // torchvision's ToTensor: float32(v) / 255 in f32.
            let mut lut = [[0f32; 256]; 3];
            for table in lut.iter_mut() {
                for (v, e) in table.iter_mut().enumerate() {
                    *e = v as f32 / 255.0;
                }
            }
            planar_lut(&resized, top..top + ch, &lut)
        });
        if let Some(q) = &self.options.qwen {
            let (rh, rw) = g.qwen_size;
            match q.source {
                QwenSource::Frame => {
                    let resized = resize_rgb8(&rgb, rw, rh);
                    // transformers: float64(u8) * (1/255) -> float32, then (x - mean) / std in f32.
                    let mut lut = [[0f32; 256]; 3];
                    for (c, table) in lut.iter_mut().enumerate() {
                        for (v, e) in table.iter_mut().enumerate() {
                            *e = ((v as f64 * (1.0 / 255.0)) as f32 - q.mean[c]) / q.std[c];
                        }
                    }
                    let plane = planar_lut(&resized, 0..rh, &lut);
                    patchify(qwen_out, &plane, rh, rw, q);
                }
                QwenSource::Vggt => {
                    let planar = vggt.as_ref().expect("vggt image is computed for this source");
                    let (vh, vw) = g.vggt_size;
                    qwen_from_vggt(qwen_out, planar, vh, vw, rh, rw, q);
                }
            }
        }
        if self.options.vggt.is_some() {
            let planar = vggt.as_ref().expect("vggt image is computed");
            let [_, _, bh, bw] = self.vggt_shape;
            let (h, w) = g.vggt_size;
            if (h, w) == (bh, bw) {
                vggt_out.copy_from_slice(planar);
            } else {
                // Centred white padding, as the released code does for mixed shapes.
                vggt_out.fill(1.0);
                let (top, left) = ((bh - h) / 2, (bw - w) / 2);
                for c in 0..3 {
                    for y in 0..h {
                        let dst = (c * bh + top + y) * bw + left;
                        vggt_out[dst..dst + w].copy_from_slice(&planar[(c * h + y) * w..(c * h + y + 1) * w]);
                    }
                }
            }
        }
        Ok(())
    }
}

/// Plans, allocates and fills a batch.
pub fn process_batch(images: &[&[u8]], options: &BatchOptions) -> Result<Batch> {
    let plan = BatchPlan::new(images, options)?;
    let mut pixel_values = vec![0f32; plan.qwen_len()];
    let mut images_vggt = vec![0f32; plan.vggt_len()];
    plan.fill(images, &mut pixel_values, &mut images_vggt)?;
    Ok(Batch {
        pixel_values,
        qwen_row_len: plan.qwen_row_len,
        image_grid_thw: plan.grid_thw(),
        images_vggt,
        vggt_shape: plan.vggt_shape,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(w: u32, h: u32, color: png::ColorType, data: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, w, h);
            enc.set_color(color);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().unwrap();
            writer.write_image_data(data).unwrap();
        }
        out
    }

    fn gradient(w: usize, h: usize) -> Vec<u8> {
        (0..w * h * 3).map(|i| ((i * 7 + i / (w * 3) * 13) % 256) as u8).collect()
    }

    #[test]
    fn smart_resize_matches_transformers_examples() {
        // 640x480 stays; Qwen3-VL defaults (factor 32, min 65536, max 16777216).
        assert_eq!(smart_resize(480, 640, 32, 65_536, 16_777_216).unwrap(), (480, 640));
        // 490x644 (the VGGT frame) rounds to 480x640.
        assert_eq!(smart_resize(490, 644, 32, 784, 1_605_632).unwrap(), (480, 640));
        // Small images grow to min_pixels: 100x80 -> ceil to multiples of 32.
        let (h, w) = smart_resize(80, 100, 32, 65_536, 16_777_216).unwrap();
        assert!(h * w >= 65_536 && h % 32 == 0 && w % 32 == 0);
        // Python rounds half to even: 48/32 = 1.5 -> 2, 80/32 = 2.5 -> 2.
        assert_eq!(smart_resize(48, 80, 32, 1, u64::MAX).unwrap(), (64, 64));
        assert!(smart_resize(1, 300, 32, 1, u64::MAX).is_err());
    }

    #[test]
    fn vggt_geometry_of_a_640x480_render() {
        // DESIGN §2: 640x480 becomes 490x644 (a 35x46 patch grid).
        assert_eq!(vggt_geometry(480, 640, &VggtOptions::default()), (490, 644, 0, 490));
        // Portrait frames are centre-cropped to 644 rows.
        let (h, w, top, ch) = vggt_geometry(1000, 500, &VggtOptions::default());
        assert_eq!((h, w, ch), (1288, 644, 644));
        assert_eq!(top, (1288 - 644) / 2);
    }

    #[test]
    fn over_white_matches_known_values() {
        assert_eq!(over_white(0, 255), 0);
        assert_eq!(over_white(200, 255), 200);
        assert_eq!(over_white(0, 0), 255);
        assert_eq!(over_white(0, 128), 127);
    }

    #[test]
    fn resize_to_same_size_is_identity_and_constant_stays_constant() {
        let img = Rgb8 { width: 37, height: 23, data: gradient(37, 23) };
        assert_eq!(resize_rgb8(&img, 37, 23), img);
        let flat = Rgb8 { width: 50, height: 30, data: vec![77; 50 * 30 * 3] };
        for (w, h) in [(644, 490), (17, 9), (50, 61), (13, 30)] {
            let r = resize_rgb8(&flat, w, h);
            assert_eq!((r.width, r.height), (w, h));
            assert!(r.data.iter().all(|&v| v == 77), "{w}x{h}");
        }
        let f = resize_planar_f32(&vec![0.25; 3 * 30 * 50], 3, 30, 50, 48, 64);
        assert!(f.iter().all(|v| (v - 0.25).abs() < 1e-6));
    }

    /// The float resample one output pixel at a time: the plain loops the blocked passes of
    /// `resize_planar_f32` must equal.
    fn resize_planar_f32_per_pixel(src: &[f32], h: usize, w: usize, out_h: usize, out_w: usize) -> Vec<f32> {
        let (bx, kx, wx) = float_resample_taps(w, out_w);
        let (by, ky, wy) = float_resample_taps(h, out_h);
        let mut across = vec![0f32; 3 * h * out_w];
        for (row, dst) in src.chunks_exact(w).zip(across.chunks_exact_mut(out_w)) {
            for (xx, d) in dst.iter_mut().enumerate() {
                let (x0, n) = bx[xx];
                *d = (0..n).fold(0.0, |a, j| a + wx[xx * kx + j] * row[x0 + j]);
            }
        }
        let mut out = vec![0f32; 3 * out_h * out_w];
        for (plane, dst) in across.chunks_exact(h * out_w).zip(out.chunks_exact_mut(out_h * out_w)) {
            for yy in 0..out_h {
                let (y0, n) = by[yy];
                for x in 0..out_w {
                    dst[yy * out_w + x] = (0..n).fold(0.0, |a, j| a + wy[yy * ky + j] * plane[(y0 + j) * out_w + x]);
                }
            }
        }
        out
    }

    #[test]
    fn the_blocked_float_resample_equals_the_per_pixel_loops() {
        let mut seed = 7u32;
        for ((h, w), (out_h, out_w)) in [
            ((490, 644), (480, 640)),
            ((29, 37), (64, 48)),
            ((17, 9), (17, 30)),
            ((61, 50), (20, 50)),
            ((3, 5), (2, 1)),
        ] {
            let src: Vec<f32> = (0..3 * h * w)
                .map(|_| {
                    seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                    (seed >> 24) as f32 / 255.0
                })
                .collect();
            let fast = resize_planar_f32(&src, 3, h, w, out_h, out_w);
            let slow = if (h, w) == (out_h, out_w) {
                src.clone()
            } else {
                resize_planar_f32_per_pixel(&src, h, w, out_h, out_w)
            };
            // Equal values; a sum of only zero products may differ in the sign of that zero.
            assert!(fast.iter().zip(&slow).all(|(a, b)| a == b), "{h}x{w} -> {out_h}x{out_w}");
        }
    }

    #[test]
    fn batch_shapes_and_patch_layout() {
        let (w, h) = (64usize, 64usize);
        let data = gradient(w, h);
        let bytes = png_bytes(w as u32, h as u32, png::ColorType::Rgb, &data);
        let q = QwenOptions { min_pixels: 1, ..Default::default() };
        let opts = BatchOptions { qwen: Some(q), vggt: Some(VggtOptions::default()), threads: 1 };
        let b = process_batch(&[&bytes, &bytes], &opts).unwrap();
        assert_eq!(b.image_grid_thw, vec![[1, 4, 4], [1, 4, 4]]);
        assert_eq!(b.qwen_row_len, 1536);
        assert_eq!(b.pixel_values.len(), 32 * 1536);
        assert_eq!(b.vggt_shape, [2, 3, 644, 644]);
        // Row 1 is merge block (0,0), column 1: pixel (y, x) = (py, 16 + px); channel 0, t 0 and 1.
        let row = &b.pixel_values[1536..2 * 1536];
        let expect = |c: usize, y: usize, x: usize| (data[(y * w + x) * 3 + c] as f32 / 255.0 - 0.5) / 0.5;
        assert!((row[0] - expect(0, 0, 16)).abs() < 1e-6);
        assert!((row[256 + 17] - expect(0, 1, 17)).abs() < 1e-6);
        assert!((row[2 * 256 + 3] - expect(1, 0, 19)).abs() < 1e-6);
        // Row 2 is merge block (0,0), row 1: pixel (16 + py, px).
        let row2 = &b.pixel_values[2 * 1536..3 * 1536];
        assert!((row2[5] - expect(0, 16, 5)).abs() < 1e-6);
        // Threads give the same bytes.
        let b4 = process_batch(&[&bytes, &bytes], &BatchOptions { threads: 4, ..opts }).unwrap();
        assert_eq!(b.pixel_values, b4.pixel_values);
        assert_eq!(b.images_vggt, b4.images_vggt);
    }

    fn noisy(w: usize, h: usize, seed: u64) -> Vec<u8> {
        let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..w * h * 3)
            .map(|i| {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let base = (i % (w * 3)) * 255 / (w * 3) + (i / (w * 3)) * 97 / h;
                ((base as u64 + (x >> 59)) % 256) as u8
            })
            .collect()
    }

    #[test]
    fn fast_path_equals_the_reference_path_bit_for_bit() {
        // Large sizes once (debug builds run this), small ones with every option.
        let sizes = [(640, 480), (333, 251), (97, 61), (64, 64), (13, 7), (645, 3), (5, 400), (300, 1000), (1000, 700)];
        let qwens = [
            QwenOptions::default(),
            QwenOptions { min_pixels: 784, max_pixels: 100_000, ..Default::default() },
            QwenOptions { source: QwenSource::Vggt, min_pixels: 784, max_pixels: 1_605_632, ..Default::default() },
            #[allow(clippy::excessive_precision)] // CLIP's constants, digit for digit as transformers has them
            QwenOptions {
                mean: [0.48145466, 0.4578275, 0.40821073],
                std: [0.26862954, 0.26130258, 0.27577711],
                temporal_patch_size: 3,
                merge_size: 1,
                patch_size: 14,
                ..Default::default()
            },
        ];
        for (k, &(w, h)) in sizes.iter().enumerate() {
            let bytes = png_bytes(w as u32, h as u32, png::ColorType::Rgb, &noisy(w, h, k as u64));
            let big = w * h > 200_000;
            for (qi, q) in qwens.iter().enumerate().take(if big { 1 } else { qwens.len() }) {
                for vw in [644, 518].into_iter().take(if big { 1 } else { 2 }) {
                    let opts = BatchOptions {
                        qwen: Some(q.clone()),
                        vggt: Some(VggtOptions { width: vw, ..Default::default() }),
                        threads: 1,
                    };
                    let Ok(plan) = BatchPlan::new(&[&bytes], &opts) else { continue };
                    let (mut q1, mut v1) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
                    let (mut q2, mut v2) = (vec![7f32; plan.qwen_len()], vec![7f32; plan.vggt_len()]);
                    plan.fill_one(&bytes, &plan.images[0], &mut q1, &mut v1).unwrap();
                    plan.fill_one_reference(&bytes, &plan.images[0], &mut q2, &mut v2).unwrap();
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert!(bits(&q1) == bits(&q2), "{w}x{h} qwen {qi} vggt {vw}: pixel_values differ");
                    assert!(bits(&v1) == bits(&v2), "{w}x{h} qwen {qi} vggt {vw}: images_vggt differ");
                }
            }
        }
        // Every resize of the tables against the per-pixel resampler, both directions.
        for &(w, h) in &[(640, 480), (97, 61), (13, 7), (501, 333)] {
            let img = Rgb8 { width: w, height: h, data: noisy(w, h, 9) };
            for &(ow, oh) in &[(644, 490), (w, 37), (31, h), (w * 2 + 1, h / 3 + 1), (7, 5)] {
                let r = resize_rgb8(&img, ow, oh);
                let mut planes = vec![0u8; 3 * w * h];
                kernels::deinterleave(&img.data, &mut planes);
                let (mut out, mut tmp) = (Vec::new(), Vec::new());
                kernels::resize_planes(&planes, h, w, oh, ow, 0..oh, &mut out, &mut tmp);
                let mut expect = vec![0u8; 3 * ow * oh];
                kernels::deinterleave(&r.data, &mut expect);
                assert!(out == expect, "{w}x{h} -> {ow}x{oh}");
            }
        }
    }

    #[test]
    fn bfloat16_rounding_equals_half_on_finite_values() {
        let mut x = 0x1234_5678u32;
        for _ in 0..200_000 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let v = f32::from_bits(x);
            if v.is_finite() && half::bf16::from_f32(v).is_finite() {
                assert_eq!(<half::bf16 as Sample>::from_f32(v).to_bits(), half::bf16::from_f32(v).to_bits(), "{v}");
            }
        }
        for v in [0.0f32, -0.0, 1.0, -1.0, 1.0 / 255.0, 0.5, f32::MIN_POSITIVE] {
            assert_eq!(<half::bf16 as Sample>::from_f32(v).to_bits(), half::bf16::from_f32(v).to_bits(), "{v}");
        }
    }

    #[test]
    fn bfloat16_output_is_the_float32_output_rounded() {
        let a = png_bytes(70, 50, png::ColorType::Rgb, &noisy(70, 50, 3));
        let b = png_bytes(64, 64, png::ColorType::Rgb, &noisy(64, 64, 4));
        let imgs: Vec<&[u8]> = vec![&a, &b];
        for source in [QwenSource::Frame, QwenSource::Vggt] {
            let opts = BatchOptions {
                qwen: Some(QwenOptions { min_pixels: 784, source, ..Default::default() }),
                vggt: Some(VggtOptions { width: 84, ..Default::default() }),
                threads: 1,
            };
            let plan = BatchPlan::new(&imgs, &opts).unwrap();
            let (mut q32, mut v32) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
            let (mut q16, mut v16) = (vec![half::bf16::ZERO; plan.qwen_len()], vec![half::bf16::ZERO; plan.vggt_len()]);
            plan.fill(&imgs, &mut q32, &mut v32).unwrap();
            plan.fill(&imgs, &mut q16, &mut v16).unwrap();
            let round = |v: &[f32]| v.iter().map(|&x| half::bf16::from_f32(x).to_bits()).collect::<Vec<_>>();
            let bits = |v: &[half::bf16]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&q16), round(&q32), "{source:?}");
            assert_eq!(bits(&v16), round(&v32), "{source:?}");
        }
    }

    #[test]
    fn decoded_frames_and_their_geometry_give_the_float_paths_images() {
        // Mixed sizes (so images_vggt is padded), two threads, both Qwen sources.
        let a = png_bytes(70, 50, png::ColorType::Rgb, &noisy(70, 50, 5));
        let b = png_bytes(64, 64, png::ColorType::Rgb, &noisy(64, 64, 6));
        let imgs: Vec<&[u8]> = vec![&a, &b, &a];
        for source in [QwenSource::Frame, QwenSource::Vggt] {
            let q = QwenOptions { min_pixels: 784, source, ..Default::default() };
            let vggt = VggtOptions { width: 84, ..Default::default() };
            let opts = BatchOptions { qwen: Some(q.clone()), vggt: Some(vggt), threads: 2 };
            let plan = BatchPlan::new(&imgs, &opts).unwrap();
            let mut frames = vec![7u8; plan.frames_len()];
            plan.fill_frames(&imgs, &mut frames).unwrap();
            let decoded: Vec<u8> = imgs.iter().flat_map(|i| decode_rgb(i).unwrap().data).collect();
            assert!(frames == decoded, "{source:?}: the frames are the decoded images");
            // The geometry's VGGT columns: Pillow's resize of the frame, those rows, is the image
            // images_vggt holds (the 64x64 one unpadded: the batch's largest).
            let (mut q32, mut v32) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
            plan.fill(&imgs, &mut q32, &mut v32).unwrap();
            let geometry = plan.frame_geometry();
            let [h, w, vh, vw, top, rows, qh, qw] = geometry[1].map(|v| v as usize);
            let rgb = decode_rgb(&b).unwrap();
            assert_eq!((h, w), (64, 64));
            let resized = resize_rgb8(&rgb, vw, vh);
            let unit = unit_table();
            let expect = planar_lut(&resized, top..top + rows, &[unit; 3]);
            let per_image = plan.vggt_len() / 3;
            assert_eq!([rows, vw], [plan.vggt_shape[2], plan.vggt_shape[3]]);
            assert!(expect.iter().map(|x| x.to_bits()).eq(v32[per_image..2 * per_image].iter().map(|x| x.to_bits())));
            // The Qwen columns: the frame's size, or the VGGT crop's to the patch grid.
            let g = &plan.images[1];
            let want = if source == QwenSource::Frame { (h, w) } else { g.qwen_source_size };
            assert_eq!((qh, qw), want);
            assert!(qh <= rows.max(h) && qw <= vw.max(w));
        }
        let bad = BatchPlan::new(&imgs, &BatchOptions::default()).unwrap();
        let err = bad.fill_frames(&imgs, &mut [0u8; 5]).unwrap_err();
        assert!(matches!(err, FnavError::Misuse(_)), "{err}");
    }

    #[test]
    fn bad_bytes_name_the_image_index() {
        let good = png_bytes(8, 8, png::ColorType::Grayscale, &[9; 64]);
        let opts = BatchOptions { qwen: Some(QwenOptions::default()), vggt: None, threads: 1 };
        let err = process_batch(&[&good, b"not an image"], &opts).unwrap_err();
        assert!(matches!(err, FnavError::BadImage { index: 1, .. }), "{err}");
        // A header that reads but data that does not: truncated PNG.
        let truncated = &good[..good.len() - 20];
        let err = process_batch(&[&good, &good, truncated], &BatchOptions { threads: 2, ..opts }).unwrap_err();
        assert!(matches!(err, FnavError::BadImage { index: 2, .. }), "{err}");
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use std::time::Instant;

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    }

    fn time(label: &str, reps: usize, mut f: impl FnMut()) {
        f();
        let runs: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect();
        let min = runs.iter().cloned().fold(f64::INFINITY, f64::min);
        eprintln!("{label:<44} {:>7.2} ms median, {min:>7.2} min (of {reps})", median(runs));
    }

    /// Stage times per batch of 9 frames:
    /// `FNAV_PIXELS_FRAMES=dir cargo test --release -p fnav-core --lib pixels::timing -- --ignored --nocapture`
    /// (`dir` holds the JPEGs, e.g. those bench/bench_pixels.py encodes; a synthetic PNG otherwise).
    #[test]
    #[ignore]
    fn stage_times() {
        let frames: Vec<Vec<u8>> = match std::env::var("FNAV_PIXELS_FRAMES") {
            Ok(dir) => {
                let mut paths: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
                paths.sort();
                paths.iter().map(|p| std::fs::read(p).unwrap()).collect()
            }
            Err(_) => {
                let (w, h) = (640, 480);
                let data: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7 + i / (w * 3) * 13) % 256) as u8).collect();
                let mut out = Vec::new();
                {
                    let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
                    enc.set_color(png::ColorType::Rgb);
                    let mut wr = enc.write_header().unwrap();
                    wr.write_image_data(&data).unwrap();
                }
                vec![out; 9]
            }
        };
        let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
        let reps = 15;
        if std::env::var("FNAV_PIXELS_PROFILE_FILL").is_ok() {
            // Only the whole path on warm buffers, for a profiler.
            let opts =
                BatchOptions { qwen: Some(QwenOptions::default()), vggt: Some(VggtOptions::default()), threads: 1 };
            let plan = BatchPlan::new(&refs, &opts).unwrap();
            let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
            time("fill, both outputs, warm buffers", 100, || plan.fill(&refs, &mut qo, &mut vo).unwrap());
            return;
        }
        let n = refs.len();
        let mut rgb = Vec::new();
        time(&format!("decode x{n}"), reps, || {
            for b in &refs {
                decode_rgb_into(b, &mut rgb).unwrap();
            }
        });
        let (w, h) = decode_rgb_into(refs[0], &mut rgb).unwrap();
        let mut planes = vec![0u8; 3 * w * h];
        time(&format!("deinterleave x{n}"), reps, || {
            for _ in 0..n {
                kernels::deinterleave(&rgb, &mut planes);
            }
        });
        let (vh, vw, _, _) = vggt_geometry(h, w, &VggtOptions::default());
        let (mut out, mut tmp) = (Vec::new(), Vec::new());
        time(&format!("resize {w}x{h} -> {vw}x{vh} x{n}"), reps, || {
            for _ in 0..n {
                kernels::resize_planes(&planes, h, w, vh, vw, 0..vh, &mut out, &mut tmp);
            }
        });
        let img = Rgb8 { width: w, height: h, data: rgb.clone() };
        time(&format!("resize (per-pixel reference) x{n}"), 3, || {
            for _ in 0..n {
                std::hint::black_box(resize_rgb8(&img, vw, vh));
            }
        });
        let mut unit = vec![0f32; 3 * vh * vw];
        time(&format!("to_unit x{n}"), reps, || {
            for _ in 0..n {
                kernels::to_unit(&out, &mut unit);
            }
        });
        let q = QwenOptions::default();
        let lut = [[0.5f32; 256]; 3];
        let mut pv = vec![0f32; (h / 16) * (w / 16) * 1536];
        time(&format!("patchify_u8 x{n} (warm buffer)"), reps, || {
            for _ in 0..n {
                kernels::patchify_u8(&mut pv, &planes, h, w, 16, 2, 2, &lut);
            }
        });
        let opts = BatchOptions { qwen: Some(q), vggt: Some(VggtOptions::default()), threads: 1 };
        let plan = BatchPlan::new(&refs, &opts).unwrap();
        let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
        time("fill, both outputs, warm buffers", reps, || plan.fill(&refs, &mut qo, &mut vo).unwrap());
        time("fill, both outputs, fresh buffers", reps, || {
            let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
            plan.fill(&refs, &mut qo, &mut vo).unwrap();
        });
        time("fresh buffers: allocate + first touch", reps, || {
            let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
            qo.iter_mut().step_by(1024).for_each(|v| *v = 1.0);
            vo.iter_mut().step_by(1024).for_each(|v| *v = 1.0);
            std::hint::black_box((&qo, &vo));
        });
    }
}
