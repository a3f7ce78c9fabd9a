//! Encoded frames: the cheap structural check every frame gets (`frame_check`: format, header
//! size, end marker, without decoding; the build, `verify` and the ros2 reader use it), and the
//! native image batch path: encoded JPEG/PNG frames in, model tensors out, one call per batch.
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
//!
//! Parts: the options and constants here; `frame_check` (above); `geometry` (output sizes), `decode` (JPEG/PNG to
//! RGB), `resample` (the bicubic filters and their tables), `kernels` (their fast
//! versions), `batch` (a batch's layout, then one pass that fills it); the tests and an ignored
//! timing harness beside them.

use std::io::Cursor;

use crate::error::{FnavError, Result};
use crate::pixels::frame_check::ImageFormat;

mod batch;
mod decode;
pub mod frame_check;
mod geometry;
mod kernels;
mod resample;
#[cfg(test)]
mod tests;
#[cfg(test)]
mod timing;

pub use batch::{BatchPlan, ImageGeometry, Sample};
pub use decode::{decode_rgb, decode_rgb_into, decode_rgb_to, header_size, over_white, Rgb8};
pub use geometry::{smart_resize, vggt_geometry};
pub use resample::{
    fixed_resample_taps, float_resample_taps, qwen_frame_table, resize_planar_f32, resize_rgb8, unit_table,
    ResampleTaps, PRECISION_BITS,
};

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
