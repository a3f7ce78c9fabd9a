//! JPEG/PNG to 8-bit RGB: header sizes without decoding, full decodes into reused buffers,
//! transparency onto white.

use super::*;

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
pub(super) fn decode_rgb_with<'a>(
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
            crate::pixels::frame_check::check_frame_size(width as u64, height as u64)
                .and_then(|()| {
                    crate::pixels::frame_check::check_jpeg_data(width as u64, height as u64, bytes.len() as u64)
                })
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

pub(super) fn decode_png(bytes: &[u8]) -> std::result::Result<Rgb8, String> {
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    // Palette and tRNS become RGB(A)/GA; 16-bit samples keep their high byte (as Pillow does for
    // 16-bit RGB; Pillow clips 16-bit grey instead, which renders never use).
    decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = decoder.read_info().map_err(|e| format!("bad PNG: {e}"))?;
    let header = reader.info();
    crate::pixels::frame_check::check_frame_size(header.width.into(), header.height.into())
        .map_err(|e| format!("bad PNG: {e}"))?;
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
