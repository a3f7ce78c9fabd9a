//! A batch's layout from its headers ([`BatchPlan::new`]), then one pass that decodes, resamples
//! and writes every frame into the caller's buffers ([`BatchPlan::fill`]).
//!
//! Why one module of ~590 lines: the layout and the fill (the fast path and the per-pixel
//! reference the tests hold it to) must agree on every offset, so they live together.

use super::resample::resize_planar_f32_into;
use super::*;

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
pub(super) fn split_by<T>(mut out: &mut [T], lengths: impl IntoIterator<Item = usize>) -> Vec<&mut [T]> {
    let mut parts = Vec::new();
    for n in lengths {
        let (head, tail) = out.split_at_mut(n);
        parts.push(head);
        out = tail;
    }
    parts
}

pub(super) fn bad_image(index: usize, message: impl Into<String>) -> FnavError {
    FnavError::BadImage { index, message: message.into() }
}

/// Writes one image's rows of pixel_values from a planar (`[3][h][w]`) normalised image:
/// each row copies `patch` runs of `patch` floats per channel, then repeats the slab in time.
pub(super) fn patchify<T: Sample>(out: &mut [T], plane: &[f32], h: usize, w: usize, q: &QwenOptions) {
    let (p, m, t) = (q.patch_size, q.merge_size, q.temporal_patch_size);
    let (gh, gw) = (h / p, w / p);
    let row_len = 3 * t * p * p;
    let slab = p * p;
    let mut rows = out.chunks_exact_mut(row_len);
    for bh in 0..gh / m {
        for bw in 0..gw / m {
            for mh in 0..m {
                for mw in 0..m {
                    #[allow(clippy::expect_used)] // the output buffer is sized by the same plan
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
pub(super) fn planar_lut(rgb: &Rgb8, rows: std::ops::Range<usize>, lut: &[[f32; 256]; 3]) -> Vec<f32> {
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
pub(super) fn qwen_from_vggt<T: Sample>(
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
pub(super) struct FloatScratch {
    pub(super) unit: Vec<f32>,
    pub(super) crop: Vec<f32>,
    pub(super) pass: Vec<f32>,
    pub(super) out: Vec<f32>,
}

pub(super) fn qwen_from_vggt_with<T: Sample>(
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
pub(super) struct Scratch {
    pub(super) rgb: Vec<u8>,
    pub(super) planes: Vec<u8>,
    pub(super) resized: Vec<u8>,
    pub(super) qwen: Vec<u8>,
    pub(super) tmp: Vec<u8>,
    pub(super) float: FloatScratch,
}

/// The most bytes a thread's [`Scratch`] keeps from one image to the next: a 1080p frame's
/// buffers (19 MiB with the default options). Those of a larger image are freed after it, so
/// one huge image (a robot server's client may send a frame up to 4096x4096, 48 MiB of RGB
/// alone) does not hold its buffers in every decoding thread for the life of the process.
pub(super) const SCRATCH_KEEP_BYTES: usize = 24 << 20;

impl Scratch {
    /// The bytes the buffers hold (their capacity).
    pub(super) fn capacity_bytes(&self) -> usize {
        let bytes =
            [&self.rgb, &self.planes, &self.resized, &self.qwen, &self.tmp].iter().map(|v| v.capacity()).sum::<usize>();
        let f = &self.float;
        bytes + 4 * [&f.unit, &f.crop, &f.pass, &f.out].iter().map(|v| v.capacity()).sum::<usize>()
    }

    /// Frees every buffer when together they hold more than [`SCRATCH_KEEP_BYTES`].
    fn release_if_over_keep(&mut self) {
        if self.capacity_bytes() > SCRATCH_KEEP_BYTES {
            *self = Scratch::default();
        }
    }
}

thread_local! {
    pub(super) static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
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
    pub(super) fn fill_one<T: Sample>(
        &self,
        bytes: &[u8],
        g: &ImageGeometry,
        qwen_out: &mut [T],
        vggt_out: &mut [T],
    ) -> std::result::Result<(), String> {
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let s = &mut *s;
            let filled = self.fill_one_with(bytes, g, qwen_out, vggt_out, s);
            s.release_if_over_keep();
            filled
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
    pub(super) fn fill_one_reference(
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
