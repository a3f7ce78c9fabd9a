//! Cheap structural checks of encoded frames: the magic bytes, the dimensions in the header,
//! and the end marker (which catches truncated files) — without decoding pixels, so checking
//! costs a few small reads per file rather than a decode.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::Path;

use crate::error::{FnavError, InputProblem, Location, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpeg,
    Png,
}

impl ImageFormat {
    pub fn sniff(bytes: &[u8]) -> Option<Self> {
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            Some(ImageFormat::Jpeg)
        } else if bytes.starts_with(PNG_SIGNATURE) {
            Some(ImageFormat::Png)
        } else {
            None
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            ImageFormat::Jpeg => "jpeg",
            ImageFormat::Png => "png",
        }
    }
}

/// The largest frame a dataset holds and the loader decodes, in pixels (8192×8192): checked from
/// the header at build time, so a frame that claims more is refused there, not at training.
pub const MAX_FRAME_PIXELS: u64 = 1 << 26;

/// Refuses a frame size the loader would not decode: no pixels, or more than [`MAX_FRAME_PIXELS`].
pub fn check_frame_size(width: u64, height: u64) -> std::result::Result<(), String> {
    if width == 0 || height == 0 {
        return Err(format!("the header says {width}x{height}: no pixels"));
    }
    if width.saturating_mul(height) > MAX_FRAME_PIXELS {
        return Err(format!("the header says {width}x{height}, more than {MAX_FRAME_PIXELS} pixels"));
    }
    Ok(())
}

/// Refuses a JPEG too small for the size its header claims. Every 8×8 luma block costs at least
/// one bit of entropy-coded data (its DC code, in any baseline or progressive scan), so fewer than
/// `width·height/512` bytes cannot hold the image: decoders pad what is missing with grey rather
/// than fail, which would turn a few kilobytes claiming 4096×4096 into a plausible frame.
pub fn check_jpeg_data(width: u64, height: u64, bytes: u64) -> std::result::Result<(), String> {
    let needed = width.div_ceil(8) * height.div_ceil(8) / 8;
    if bytes < needed {
        return Err(format!(
            "the header says {width}x{height}, which needs at least {needed} bytes of image data; the file has {bytes}"
        ));
    }
    Ok(())
}

const PNG_SIGNATURE: &[u8] = b"\x89PNG\r\n\x1a\n";
const PNG_IEND: &[u8] = b"\x00\x00\x00\x00IEND\xAE\x42\x60\x82";
/// Enough for the headers of nearly every JPEG and PNG; a JPEG whose frame header sits further
/// in (large EXIF blocks) gets a second, larger read.
const HEAD_BYTES: usize = 4 * 1024;
const MAX_HEAD_BYTES: usize = 256 * 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameInfo {
    pub format: ImageFormat,
    pub width: u32,
    pub height: u32,
    pub bytes: u64,
}

/// Checks a frame file on disk, reading only its head and its last bytes.
pub fn check_file(path: &Path) -> Result<FrameInfo> {
    let mut file = File::open(path).map_err(|e| {
        let problem = if e.kind() == std::io::ErrorKind::NotFound {
            InputProblem::MissingFrame
        } else {
            InputProblem::UnreadableImage
        };
        FnavError::input(problem, Location::file(path), format!("cannot open frame: {e}"))
    })?;
    let unreadable = |message: String| FnavError::input(InputProblem::UnreadableImage, Location::file(path), message);
    let size = file.metadata().map_err(|e| unreadable(e.to_string()))?.len();
    let read_head = |file: &mut File, len: usize| -> Result<Vec<u8>> {
        let mut head = vec![0u8; len.min(size as usize)];
        file.seek(SeekFrom::Start(0)).map_err(|e| unreadable(e.to_string()))?;
        file.read_exact(&mut head).map_err(|e| unreadable(e.to_string()))?;
        Ok(head)
    };
    let mut head = read_head(&mut file, HEAD_BYTES)?;
    let tail_len = 16.min(size) as usize;
    let mut tail = vec![0u8; tail_len];
    file.seek(SeekFrom::End(-(tail_len as i64))).map_err(|e| unreadable(e.to_string()))?;
    file.read_exact(&mut tail).map_err(|e| unreadable(e.to_string()))?;
    let mut checked = check_parts(&head, &tail, size);
    if checked.as_ref().is_err_and(|e| e.contains("SOF")) && (head.len() as u64) < size {
        head = read_head(&mut file, MAX_HEAD_BYTES)?;
        checked = check_parts(&head, &tail, size);
    }
    checked.map_err(unreadable)
}

/// Checks encoded bytes held in memory.
pub fn check_bytes(bytes: &[u8]) -> std::result::Result<FrameInfo, String> {
    let tail = &bytes[bytes.len().saturating_sub(16)..];
    check_parts(&bytes[..bytes.len().min(MAX_HEAD_BYTES)], tail, bytes.len() as u64)
}

fn check_parts(head: &[u8], tail: &[u8], size: u64) -> std::result::Result<FrameInfo, String> {
    match ImageFormat::sniff(head) {
        Some(ImageFormat::Jpeg) => {
            // Encoders may pad after the EOI marker; allow zero padding only.
            let end = tail.iter().rposition(|b| *b != 0).map_or(0, |i| i + 1);
            if end < 2 || tail[end - 2..end] != [0xFF, 0xD9] {
                return Err("truncated JPEG: no end-of-image marker (FFD9)".into());
            }
            let (width, height) = jpeg_dimensions(head).ok_or("JPEG without a readable frame header (SOF)")?;
            check_frame_size(width.into(), height.into())?;
            check_jpeg_data(width.into(), height.into(), size)?;
            Ok(FrameInfo { format: ImageFormat::Jpeg, width, height, bytes: size })
        }
        Some(ImageFormat::Png) => {
            if !tail.ends_with(PNG_IEND) {
                return Err("truncated PNG: no IEND chunk at the end".into());
            }
            if head.len() < 24 || &head[12..16] != b"IHDR" {
                return Err("PNG without an IHDR header".into());
            }
            let (Ok(width), Ok(height)) = (head[16..20].try_into(), head[20..24].try_into()) else {
                return Err("PNG without an IHDR header".into());
            };
            let (width, height) = (u32::from_be_bytes(width), u32::from_be_bytes(height));
            check_frame_size(width.into(), height.into())?;
            Ok(FrameInfo { format: ImageFormat::Png, width, height, bytes: size })
        }
        None => Err("not a JPEG or PNG file (unknown magic bytes)".into()),
    }
}

/// Walks JPEG segments to the first start-of-frame marker.
fn jpeg_dimensions(head: &[u8]) -> Option<(u32, u32)> {
    let mut i = 2;
    while i + 4 <= head.len() {
        if head[i] != 0xFF {
            return None;
        }
        let marker = head[i + 1];
        if marker == 0xFF {
            i += 1;
            continue;
        }
        let length = u16::from_be_bytes([head[i + 2], head[i + 3]]) as usize;
        let is_sof = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
        if is_sof {
            if i + 9 > head.len() {
                return None;
            }
            let height = u16::from_be_bytes([head[i + 5], head[i + 6]]) as u32;
            let width = u16::from_be_bytes([head[i + 7], head[i + 8]]) as u32;
            return Some((width, height));
        }
        i += 2 + length;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny_jpeg() -> Vec<u8> {
        // SOI, an APP0 stub, SOF0 for 64x48, EOI.
        let mut v = vec![0xFF, 0xD8, 0xFF, 0xE0, 0x00, 0x04, 0x00, 0x00];
        v.extend([0xFF, 0xC0, 0x00, 0x11, 0x08, 0x00, 0x30, 0x00, 0x40]);
        v.extend([0u8; 12]);
        v.extend([0xFF, 0xD9]);
        v
    }

    #[test]
    fn reads_jpeg_dimensions_and_refuses_truncation() {
        let jpeg = tiny_jpeg();
        let info = check_bytes(&jpeg).unwrap();
        assert_eq!((info.width, info.height, info.format), (64, 48, ImageFormat::Jpeg));
        assert!(check_bytes(&jpeg[..jpeg.len() - 2]).unwrap_err().contains("truncated JPEG"));
    }

    #[test]
    fn refuses_a_jpeg_too_small_for_its_header() {
        let mut bomb = tiny_jpeg();
        bomb[13..17].copy_from_slice(&[0x10, 0x00, 0x10, 0x00]); // 4096x4096 in 31 bytes
        let message = check_bytes(&bomb).unwrap_err();
        assert!(message.contains("4096x4096") && message.contains("32768 bytes"), "{message}");
        assert!(check_jpeg_data(640, 480, 600).is_ok() && check_jpeg_data(640, 480, 599).is_err());
    }

    #[test]
    fn refuses_unknown_bytes() {
        assert!(check_bytes(b"GIF89a....").unwrap_err().contains("not a JPEG or PNG"));
    }

    #[test]
    fn png_needs_its_iend_chunk() {
        let mut png = PNG_SIGNATURE.to_vec();
        png.extend([0, 0, 0, 13]);
        png.extend(b"IHDR");
        png.extend(320u32.to_be_bytes());
        png.extend(240u32.to_be_bytes());
        png.extend([8, 2, 0, 0, 0, 0, 0, 0, 0]);
        let mut complete = png.clone();
        complete.extend(PNG_IEND);
        let info = check_bytes(&complete).unwrap();
        assert_eq!((info.width, info.height), (320, 240));
        assert!(check_bytes(&png).is_err());
    }
}
