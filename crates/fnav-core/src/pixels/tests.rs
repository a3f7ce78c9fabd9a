//! The batch path against its per-pixel references and transformers' numbers.

use super::batch::planar_lut;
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
    // docs/design.md, "Model": 640x480 becomes 490x644 (a 35x46 patch grid).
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
    for ((h, w), (out_h, out_w)) in
        [((490, 644), (480, 640)), ((29, 37), (64, 48)), ((17, 9), (17, 30)), ((61, 50), (20, 50)), ((3, 5), (2, 1))]
    {
        let src: Vec<f32> = (0..3 * h * w)
            .map(|_| {
                seed = seed.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (seed >> 24) as f32 / 255.0
            })
            .collect();
        let fast = resize_planar_f32(&src, 3, h, w, out_h, out_w);
        let slow =
            if (h, w) == (out_h, out_w) { src.clone() } else { resize_planar_f32_per_pixel(&src, h, w, out_h, out_w) };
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

/// Decoded outputs of a whole batch, for Rust callers (Python fills its own buffers).
#[derive(Debug, Clone)]
pub struct Batch {
    pub pixel_values: Vec<f32>,
    pub qwen_row_len: usize,
    pub image_grid_thw: Vec<[i64; 3]>,
    pub images_vggt: Vec<f32>,
    pub vggt_shape: [usize; 4],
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

#[test]
fn a_huge_image_leaves_no_buffers_in_its_thread_and_a_camera_frame_keeps_them() {
    use super::batch::{SCRATCH, SCRATCH_KEEP_BYTES};
    let opts = BatchOptions { qwen: Some(QwenOptions::default()), vggt: Some(VggtOptions::default()), threads: 1 };
    let kept = || SCRATCH.with(|s| s.borrow().capacity_bytes());
    let fill = |w: usize, h: usize| {
        let bytes = png_bytes(w as u32, h as u32, png::ColorType::Rgb, &vec![90u8; 3 * w * h]);
        let plan = BatchPlan::new(&[&bytes], &opts).unwrap();
        let (mut q, mut v) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
        plan.fill_one(&bytes, &plan.images[0], &mut q, &mut v).unwrap();
    };
    // A 1080p camera's buffers stay for the next frame (the reuse the scratch is for).
    fill(1920, 1080);
    let camera = kept();
    assert!(camera > 3 * 1920 * 1080 && camera <= SCRATCH_KEEP_BYTES, "{camera}");
    // A 4096x3072 frame needs more (its RGB and planes alone are 72 MiB): freed after it.
    fill(4096, 3072);
    assert_eq!(kept(), 0);
}
