//! Output sizes from input sizes: `smart_resize` (Qwen) and the VGGT crop.

use super::*;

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
