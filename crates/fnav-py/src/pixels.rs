//! Bindings of the native image batch path (fnav_core::pixels) and of the memory it writes into.
//! Registered from lib.rs.
//!
//! One batch is two calls: `ImagePlan(images, ...)` reads the headers and says how many bytes each
//! output takes; `plan.fill(images, out, pixel_values_at, images_vggt_at)` decodes, resizes and
//! patchifies into `out` at two byte offsets, with the GIL released. `out` is fnav's own output
//! memory, nothing else: `output_buffer(n)` (reused private memory) or the lease a
//! [`SharedSlots`] claim returns (shared memory a DataLoader worker writes and the main process
//! reads in place). Each counts the buffer views it has handed out, and a fill starts only when
//! there are none and holds the memory exclusively until it ends, so no array or tensor can read
//! or write it while native code writes it, and the two outputs are checked not to overlap: that
//! is what makes writing through `&mut [T]` with the GIL released sound. The encoded frames are
//! borrowed from their `bytes` objects (no copy).
//!
//! Why one module of ~720 lines: the batch path's bindings and the memory they fill (page buffers,
//! shared slots, the fill guard) are one soundness argument, stated above; splitting them would
//! spread it over files.

use fnav_core::loader::page_buffer::PageBuffer;
use fnav_core::loader::shared_slots::{Claim, SharedSlots as CoreSlots};
use fnav_core::pixels::{self as px, BatchOptions, BatchPlan, QwenOptions, QwenSource, VggtOptions};
use fnav_core::FnavError;
use std::ffi::{c_int, c_void};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;

use pyo3::exceptions::{PyBufferError, PyTypeError, PyValueError};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::to_py;

/// Fills `view` as one flat buffer of bytes (like a bytearray) over `len` bytes at `ptr`, owned
/// by `owner`, which the view keeps alive.
///
/// # Safety
/// `view` must be a valid Py_buffer to fill and `ptr..ptr+len` must stay valid while `owner` lives.
unsafe fn export_bytes(
    view: *mut ffi::Py_buffer,
    owner: Bound<'_, PyAny>,
    ptr: *mut u8,
    len: usize,
    readonly: bool,
    flags: c_int,
) -> PyResult<()> {
    if view.is_null() {
        return Err(PyBufferError::new_err("no view to fill"));
    }
    if readonly && flags & ffi::PyBUF_WRITABLE == ffi::PyBUF_WRITABLE {
        return Err(PyBufferError::new_err("this buffer is read-only"));
    }
    // SAFETY: per the function's contract.
    unsafe {
        (*view).buf = ptr as *mut c_void;
        (*view).len = len as ffi::Py_ssize_t;
        (*view).readonly = readonly as c_int;
        (*view).itemsize = 1;
        (*view).format =
            if flags & ffi::PyBUF_FORMAT == ffi::PyBUF_FORMAT { c"B".as_ptr() as *mut _ } else { std::ptr::null_mut() };
        (*view).ndim = 1;
        (*view).shape = if flags & ffi::PyBUF_ND == ffi::PyBUF_ND {
            &mut (*view).len as *mut ffi::Py_ssize_t
        } else {
            std::ptr::null_mut()
        };
        (*view).strides = if flags & ffi::PyBUF_STRIDES == ffi::PyBUF_STRIDES {
            &mut (*view).itemsize as *mut ffi::Py_ssize_t
        } else {
            std::ptr::null_mut()
        };
        (*view).suboffsets = std::ptr::null_mut();
        (*view).internal = std::ptr::null_mut();
        (*view).obj = owner.into_ptr();
    }
    Ok(())
}

/// How many buffer views of a piece of output memory exist, or that a fill holds it.
#[derive(Default)]
struct Views(AtomicUsize);

/// The `Views` value while a fill writes the memory.
const FILLING: usize = usize::MAX;

impl Views {
    /// A new view, unless a fill holds the memory.
    fn export(&self) -> PyResult<()> {
        self.0
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n != FILLING).then_some(n + 1))
            .map(|_| ())
            .map_err(|_| PyBufferError::new_err("this output memory is being filled; it can be viewed after the fill"))
    }

    fn release(&self) {
        let _ = self.0.fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| (n != FILLING && n > 0).then(|| n - 1));
    }

    /// Exclusive use for one fill: refused while any view exists (an array or tensor that could
    /// read or write the memory during the fill).
    fn begin_fill(&self) -> PyResult<FillGuard<'_>> {
        match self.0.compare_exchange(0, FILLING, Ordering::AcqRel, Ordering::Acquire) {
            Ok(_) => Ok(FillGuard(self)),
            Err(FILLING) => Err(to_py(FnavError::Misuse("this output memory is already being filled".into()))),
            Err(n) => Err(to_py(FnavError::Misuse(format!(
                "this output memory is viewed by {n} buffer(s) (arrays, tensors, memoryviews); fill writes only \
                 into memory nothing else can read or write while it runs"
            )))),
        }
    }
}

struct FillGuard<'a>(&'a Views);

impl Drop for FillGuard<'_> {
    fn drop(&mut self) {
        self.0 .0.store(0, Ordering::Release);
    }
}

// ---------------------------------------------------------------------------------------------
// Reused private output memory

/// Writable output bytes. When the last view goes away the memory returns to a small
/// per-process pool, so the next batch of the same size writes into pages that are already
/// mapped (a fresh 66 MB `pixel_values` costs ~16k first-touch page faults, about as long as
/// decoding a frame per batch); new memory is advised for huge pages.
#[pyclass(name = "_OutputBuffer", module = "fnav_data._core", frozen)]
struct OutputBuffer {
    memory: Option<PageBuffer>,
    views: Views,
}

/// Buffers waiting for reuse: at most POOL_BUFFERS, POOL_BYTES together.
static POOL: std::sync::Mutex<Vec<PageBuffer>> = std::sync::Mutex::new(Vec::new());
const POOL_BUFFERS: usize = 4;
const POOL_BYTES: usize = 1 << 30;

/// A buffer of exactly `len` bytes, from the pool if one of that size waits there (contents
/// arbitrary: the batch path writes every byte). Never blocks: a contended pool (only possible
/// in a child forked while another thread held it) is skipped.
fn take_buffer(len: usize) -> PyResult<PageBuffer> {
    if let Ok(mut pool) = POOL.try_lock() {
        if let Some(i) = pool.iter().position(|v| v.len() == len) {
            return Ok(pool.swap_remove(i));
        }
    }
    PageBuffer::new(len).map_err(to_py)
}

impl OutputBuffer {
    fn memory(&self) -> &PageBuffer {
        self.memory.as_ref().expect("set until dropped")
    }
}

impl Drop for OutputBuffer {
    fn drop(&mut self) {
        let Some(v) = self.memory.take() else { return };
        if v.is_empty() || v.len() > POOL_BYTES {
            return;
        }
        if let Ok(mut pool) = POOL.try_lock() {
            let bytes = |p: &Vec<PageBuffer>| p.iter().map(|v| v.len()).sum::<usize>();
            while !pool.is_empty() && (pool.len() >= POOL_BUFFERS || bytes(&pool) + v.len() > POOL_BYTES) {
                pool.remove(0);
            }
            pool.push(v);
        }
    }
}

#[pymethods]
impl OutputBuffer {
    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        let this = slf.get();
        this.views.export()?;
        let (ptr, len) = (this.memory().as_mut_ptr(), this.memory().len());
        // SAFETY: the mapping lives as long as the object, which the view holds.
        let exported = unsafe { export_bytes(view, slf.clone().into_any(), ptr, len, false, flags) };
        if exported.is_err() {
            this.views.release();
        }
        exported
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {
        self.views.release();
    }

    fn __len__(&self) -> usize {
        self.memory().len()
    }
}

/// `nbytes` of writable, page-aligned output memory (reused from dropped buffers of that size).
#[pyfunction]
fn output_buffer(nbytes: usize) -> PyResult<OutputBuffer> {
    Ok(OutputBuffer { memory: Some(take_buffer(nbytes)?), views: Views::default() })
}

// ---------------------------------------------------------------------------------------------
// Shared slots

/// Shared memory made before DataLoader workers fork: a worker claims a slot, writes a batch into
/// the lease the claim returns and sends only the slot's number; the main process reads it in
/// place and hands it back when the last tensor over it is gone (see fnav_core::loader::shared_slots).
/// A slot's memory is reachable only through a claim's lease (writable, in the claiming process)
/// or a receive (in the main process), so no process can view a slot it does not hold.
#[pyclass(name = "SharedSlots", module = "fnav_data._core", frozen)]
struct SharedSlots {
    inner: Arc<CoreSlots>,
}

#[pymethods]
impl SharedSlots {
    #[new]
    fn new(slots: usize, slot_bytes: usize) -> PyResult<Self> {
        Ok(SharedSlots { inner: Arc::new(CoreSlots::new(slots, slot_bytes).map_err(to_py)?) })
    }

    #[getter]
    fn slots(&self) -> usize {
        self.inner.slots()
    }

    #[getter]
    fn slot_bytes(&self) -> usize {
        self.inner.slot_bytes()
    }

    /// Claims a free slot of at least `nbytes` for this process: its lease (the slot's writable
    /// memory), or None when every slot is taken or the batch is larger than a slot.
    fn claim(&self, nbytes: usize) -> Option<SlotLease> {
        let pid = std::process::id();
        self.inner.claim(pid, nbytes).map(|claim| SlotLease {
            slots: self.inner.clone(),
            claim,
            pid,
            views: Views::default(),
            abandoned: AtomicBool::new(false),
        })
    }

    /// Takes over a slot that process `pid` sent as `generation`; the returned buffer hands the
    /// slot back when it (and every array over it) is gone. Refuses (LostSlotError) a slot that
    /// is not that process's batch of that generation.
    fn receive(&self, slot: usize, generation: u32, pid: u32) -> PyResult<SlotMemory> {
        self.check(slot)?;
        let claim = Claim { slot, generation };
        self.inner.receive(claim, pid).map_err(to_py)?;
        Ok(SlotMemory { slots: self.inner.clone(), claim })
    }

    /// `(generation, holder)`: holder 0 is free, 4294967295 the main process, else a worker pid.
    fn status(&self, slot: usize) -> PyResult<(u32, u32)> {
        self.check(slot)?;
        Ok(self.inner.status(slot))
    }
}

impl SharedSlots {
    fn check(&self, slot: usize) -> PyResult<()> {
        if slot >= self.inner.slots() {
            return Err(PyValueError::new_err(format!("slot {slot} out of range (0..{})", self.inner.slots())));
        }
        Ok(())
    }
}

/// A claimed slot, in the process that claimed it: its writable memory (buffer protocol), until
/// the batch is sent (the lease is then simply dropped) or `abandon()`ed.
#[pyclass(name = "SlotLease", module = "fnav_data._core", frozen)]
struct SlotLease {
    slots: Arc<CoreSlots>,
    claim: Claim,
    pid: u32,
    views: Views,
    abandoned: AtomicBool,
}

impl SlotLease {
    fn check_live(&self) -> PyResult<()> {
        if self.abandoned.load(Ordering::Acquire) {
            return Err(to_py(FnavError::Misuse(format!(
                "the lease of shared slot {} was abandoned; claim a slot again",
                self.claim.slot
            ))));
        }
        if std::process::id() != self.pid {
            return Err(to_py(FnavError::Misuse(format!(
                "shared slot {} was claimed by process {}, not this one ({})",
                self.claim.slot,
                self.pid,
                std::process::id()
            ))));
        }
        Ok(())
    }
}

#[pymethods]
impl SlotLease {
    #[getter]
    fn slot(&self) -> usize {
        self.claim.slot
    }

    #[getter]
    fn generation(&self) -> u32 {
        self.claim.generation
    }

    /// The address of the slot's first byte (to tell which tensors live in it).
    #[getter]
    fn address(&self) -> usize {
        self.slots.slot_ptr(self.claim.slot) as usize
    }

    /// Frees the slot: this process will not send it (its batch failed). Views made before stay
    /// valid memory but another worker may reuse the slot, so they must not be used; no new
    /// view or fill is allowed.
    fn abandon(&self) -> PyResult<()> {
        self.check_live()?;
        self.abandoned.store(true, Ordering::Release);
        self.slots.abandon(self.claim, self.pid);
        Ok(())
    }

    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        let this = slf.get();
        this.check_live()?;
        this.views.export()?;
        let (ptr, len) = (this.slots.slot_ptr(this.claim.slot), this.slots.slot_bytes());
        // SAFETY: the mapping lives as long as `slots`, which the object (held by the view) owns.
        let exported = unsafe { export_bytes(view, slf.clone().into_any(), ptr, len, false, flags) };
        if exported.is_err() {
            this.views.release();
        }
        exported
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {
        self.views.release();
    }

    fn __len__(&self) -> usize {
        self.slots.slot_bytes()
    }
}

/// A received slot's bytes, in the main process; handed back when this object is dropped.
#[pyclass(name = "_SlotMemory", module = "fnav_data._core", frozen)]
struct SlotMemory {
    slots: Arc<CoreSlots>,
    claim: Claim,
}

impl Drop for SlotMemory {
    fn drop(&mut self) {
        self.slots.release(self.claim);
    }
}

#[pymethods]
impl SlotMemory {
    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        let this = slf.get();
        let (ptr, len) = (this.slots.slot_ptr(this.claim.slot), this.slots.slot_bytes());
        // SAFETY: the mapping lives as long as `slots`, which the object (held by the view) owns;
        // the worker that wrote the slot sent it and writes it no more.
        unsafe { export_bytes(view, slf.into_any(), ptr, len, false, flags) }
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}

    fn __len__(&self) -> usize {
        self.slots.slot_bytes()
    }
}

// ---------------------------------------------------------------------------------------------
// The batch plan

#[derive(Clone, Copy, PartialEq, Eq)]
enum Dtype {
    Float32,
    BFloat16,
    /// The decoded 8-bit frames alone (`BatchPlan::fill_frames`).
    Uint8,
}

impl Dtype {
    fn parse(s: &str) -> PyResult<Self> {
        match s {
            "float32" => Ok(Dtype::Float32),
            "bfloat16" => Ok(Dtype::BFloat16),
            "uint8" => Ok(Dtype::Uint8),
            other => {
                Err(to_py(FnavError::option("dtype", format!("\"float32\", \"bfloat16\" or \"uint8\", not {other:?}"))))
            }
        }
    }

    fn itemsize(self) -> usize {
        match self {
            Dtype::Float32 => 4,
            Dtype::BFloat16 => 2,
            Dtype::Uint8 => 1,
        }
    }
}

fn borrow_frames<'a, 'py>(images: &'a [Bound<'py, PyAny>]) -> PyResult<Vec<&'a [u8]>> {
    images
        .iter()
        .enumerate()
        .map(|(i, item)| {
            item.cast::<PyBytes>().map(|b| b.as_bytes()).map_err(|_| {
                PyTypeError::new_err(format!(
                    "image {i}: expected bytes, got {}",
                    item.get_type().name().map(|n| n.to_string()).unwrap_or_default()
                ))
            })
        })
        .collect()
}

/// The layout of one batch's outputs, read from the image headers.
#[pyclass(name = "ImagePlan", module = "fnav_data._core", frozen)]
struct ImagePlan {
    plan: BatchPlan,
    dtype: Dtype,
}

/// Outputs start on page boundaries inside the output memory.
const OUTPUT_ALIGN: usize = 4096;

/// Output memory `fill` may write: fnav's own kinds, which count their views.
enum OutputMemory<'a> {
    Private(&'a OutputBuffer),
    Slot(&'a SlotLease),
}

impl<'a> OutputMemory<'a> {
    fn from_object(out: &'a Bound<'_, PyAny>) -> PyResult<Self> {
        if let Ok(b) = out.cast::<OutputBuffer>() {
            return Ok(OutputMemory::Private(b.get()));
        }
        if let Ok(l) = out.cast::<SlotLease>() {
            l.get().check_live()?;
            return Ok(OutputMemory::Slot(l.get()));
        }
        Err(to_py(FnavError::Misuse(format!(
            "fill writes only into fnav output memory (output_buffer(n), or the lease of a shared slot), which can \
             prove nothing else reads or writes it during the fill; got {}",
            out.get_type().name().map(|n| n.to_string()).unwrap_or_default()
        ))))
    }

    fn views(&self) -> &'a Views {
        match self {
            OutputMemory::Private(b) => &b.views,
            OutputMemory::Slot(l) => &l.views,
        }
    }

    fn span(&self) -> (*mut u8, usize) {
        match self {
            OutputMemory::Private(b) => (b.memory().as_mut_ptr(), b.memory().len()),
            OutputMemory::Slot(l) => (l.slots.slot_ptr(l.claim.slot), l.slots.slot_bytes()),
        }
    }
}

#[pymethods]
impl ImagePlan {
    #[new]
    #[pyo3(signature = (images, *, qwen=true, vggt=true, patch_size=px::PATCH_SIZE,
        temporal_patch_size=px::TEMPORAL_PATCH_SIZE, merge_size=px::MERGE_SIZE, min_pixels=px::QWEN3_VL_MIN_PIXELS,
        max_pixels=px::QWEN3_VL_MAX_PIXELS, image_mean=px::IMAGE_MEAN, image_std=px::IMAGE_STD,
        qwen_source=px::DEFAULT_QWEN_SOURCE, vggt_width=px::VGGT_WIDTH, threads=1, dtype="float32"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        images: Vec<Bound<'_, PyAny>>,
        qwen: bool,
        vggt: bool,
        patch_size: usize,
        temporal_patch_size: usize,
        merge_size: usize,
        min_pixels: u64,
        max_pixels: u64,
        image_mean: [f32; 3],
        image_std: [f32; 3],
        qwen_source: &str,
        vggt_width: usize,
        threads: usize,
        dtype: &str,
    ) -> PyResult<Self> {
        let dtype = Dtype::parse(dtype)?;
        let frames = borrow_frames(&images)?;
        let options = BatchOptions {
            qwen: if qwen {
                Some(QwenOptions {
                    patch_size,
                    temporal_patch_size,
                    merge_size,
                    min_pixels,
                    max_pixels,
                    mean: image_mean,
                    std: image_std,
                    source: QwenSource::parse(qwen_source).map_err(to_py)?,
                })
            } else {
                None
            },
            vggt: vggt.then(|| VggtOptions { width: vggt_width, ..Default::default() }),
            threads,
        };
        let plan = py.detach(|| BatchPlan::new(&frames, &options)).map_err(to_py)?;
        Ok(ImagePlan { plan, dtype })
    }

    #[getter]
    fn pixel_values_shape(&self) -> (usize, usize) {
        (self.plan.qwen_rows, self.plan.qwen_row_len)
    }

    #[getter]
    fn images_vggt_shape(&self) -> Vec<usize> {
        self.plan.vggt_shape.to_vec()
    }

    /// Per image, [`px::FRAME_GEOMETRY_COLUMNS`] as native-order int64 bytes (`[n, 8]`): what
    /// the decoded frames of `dtype="uint8"` are made into the model's inputs with.
    #[getter]
    fn frame_geometry<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let rows: Vec<u8> = self.plan.frame_geometry().iter().flatten().flat_map(|v| v.to_ne_bytes()).collect();
        PyBytes::new(py, &rows)
    }

    /// Bytes of the first output: `pixel_values`, or with `dtype="uint8"` the decoded frames.
    #[getter]
    fn pixel_values_nbytes(&self) -> usize {
        match self.dtype {
            Dtype::Uint8 => self.plan.frames_len(),
            _ => self.plan.qwen_len() * self.dtype.itemsize(),
        }
    }

    /// Bytes of `images_vggt` (none with `dtype="uint8"`: it is made from the frames).
    #[getter]
    fn images_vggt_nbytes(&self) -> usize {
        match self.dtype {
            Dtype::Uint8 => 0,
            _ => self.plan.vggt_len() * self.dtype.itemsize(),
        }
    }

    /// `image_grid_thw` as native-order int64 bytes (`[n, 3]`; empty without Qwen).
    #[getter]
    fn image_grid_thw<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let grid: Vec<u8> = self.plan.grid_thw().iter().flatten().flat_map(|v| v.to_ne_bytes()).collect();
        PyBytes::new(py, &grid)
    }

    /// Bytes of output memory the batch needs: `pixel_values` at offset 0, `images_vggt` at
    /// `images_vggt_at` (page-aligned, after the end of `pixel_values`).
    #[getter]
    fn nbytes(&self) -> usize {
        self.images_vggt_at() + self.images_vggt_nbytes()
    }

    #[getter]
    fn images_vggt_at(&self) -> usize {
        self.pixel_values_nbytes().div_ceil(OUTPUT_ALIGN) * OUTPUT_ALIGN
    }

    /// Decodes the images (the ones the plan was made from) into `out`, fnav output memory of at
    /// least `nbytes` (`output_buffer(n)` or a shared slot's lease) that nothing views: the GIL
    /// is released and the fill holds the memory exclusively until it returns.
    fn fill(&self, py: Python<'_>, images: Vec<Bound<'_, PyAny>>, out: Bound<'_, PyAny>) -> PyResult<()> {
        let frames = borrow_frames(&images)?;
        let memory = OutputMemory::from_object(&out)?;
        let (base, len) = memory.span();
        if len < self.nbytes() {
            return Err(to_py(FnavError::Misuse(format!(
                "the plan needs {} bytes of output memory, this one has {len}",
                self.nbytes()
            ))));
        }
        let _exclusive = memory.views().begin_fill()?;
        let (qn, vn) = (self.plan.qwen_len(), self.plan.vggt_len());
        let (q, v) = (base as usize, base as usize + self.images_vggt_at());
        let (plan, dtype) = (&self.plan, self.dtype);
        py.detach(move || {
            /// # Safety
            /// `addr..addr + n * size_of::<T>()` must be writable memory, aligned for `T`, that
            /// nothing else reads or writes while the slice lives.
            unsafe fn out<'a, T>(addr: usize, n: usize) -> &'a mut [T] {
                if n == 0 {
                    &mut []
                } else {
                    // SAFETY: per the function's contract.
                    unsafe { std::slice::from_raw_parts_mut(addr as *mut T, n) }
                }
            }
            // SAFETY: both ranges lie inside `out`'s memory (its length was checked against
            // `nbytes`), do not overlap (images_vggt starts after pixel_values ends), and are
            // aligned (page-aligned memory, page-aligned offsets). `out` is alive for the whole
            // call (we hold a reference) and nothing else can read or write it: it has no
            // buffer views and `_exclusive` refuses new ones until the fill returns; a slot is
            // held by this process's claim.
            unsafe {
                match dtype {
                    Dtype::Float32 => plan.fill::<f32>(&frames, out(q, qn), out(v, vn)),
                    Dtype::BFloat16 => plan.fill::<half::bf16>(&frames, out(q, qn), out(v, vn)),
                    Dtype::Uint8 => plan.fill_frames(&frames, out(q, plan.frames_len())),
                }
            }
        })
        .map_err(to_py)
    }
}

/// Each 8-bit sample's model input value as float32 bytes: `(qwen_frame, unit)`, the Frame
/// source's `pixel_values` per channel (`[3, 256]`) and `images_vggt`'s (`[256]`), what
/// `fnav_data.loader.to_model_inputs` indexes on the device.
#[pyfunction]
#[pyo3(signature = (image_mean=px::IMAGE_MEAN, image_std=px::IMAGE_STD))]
fn sample_tables<'py>(
    py: Python<'py>,
    image_mean: [f32; 3],
    image_std: [f32; 3],
) -> (Bound<'py, PyBytes>, Bound<'py, PyBytes>) {
    let q = QwenOptions { mean: image_mean, std: image_std, ..Default::default() };
    let qwen: Vec<u8> = px::qwen_frame_table(&q).iter().flatten().flat_map(|v| v.to_ne_bytes()).collect();
    let unit: Vec<u8> = px::unit_table().iter().flat_map(|v| v.to_ne_bytes()).collect();
    (PyBytes::new(py, &qwen), PyBytes::new(py, &unit))
}

/// `(starts, counts, ksize, weights)` of one axis of a resample.
type ResampleTaps<'py> = (Vec<usize>, Vec<usize>, usize, Bound<'py, PyBytes>);

/// A resample's taps (`taps(in_size, out_size)`) as Python values, weights as native bytes.
fn taps_to_py<'py, W, const N: usize>(
    py: Python<'py>,
    in_size: usize,
    out_size: usize,
    taps: fn(usize, usize) -> px::ResampleTaps<W>,
    to_bytes: fn(&W) -> [u8; N],
) -> PyResult<ResampleTaps<'py>> {
    if in_size == 0 || out_size == 0 {
        return Err(PyValueError::new_err(format!("cannot resample {in_size} samples to {out_size}")));
    }
    let (bounds, ksize, weights) = taps(in_size, out_size);
    let bytes: Vec<u8> = weights.iter().flat_map(to_bytes).collect();
    Ok((bounds.iter().map(|b| b.0).collect(), bounds.iter().map(|b| b.1).collect(), ksize, PyBytes::new(py, &bytes)))
}

/// The float resample's taps of one dimension (`in_size` to `out_size`): `(starts, counts,
/// ksize, weights)`, weights float32 bytes of `[out_size, ksize]`, applied in order.
#[pyfunction]
fn float_resample_taps<'py>(py: Python<'py>, in_size: usize, out_size: usize) -> PyResult<ResampleTaps<'py>> {
    taps_to_py(py, in_size, out_size, px::float_resample_taps, |w: &f32| w.to_ne_bytes())
}

/// Pillow's 8-bit resample's taps of one dimension (`in_size` to `out_size`): `(starts, counts,
/// ksize, weights)`, weights int32 bytes of `[out_size, ksize]` with `PRECISION_BITS` fraction bits.
#[pyfunction]
fn fixed_resample_taps<'py>(py: Python<'py>, in_size: usize, out_size: usize) -> PyResult<ResampleTaps<'py>> {
    taps_to_py(py, in_size, out_size, px::fixed_resample_taps, |w: &i32| w.to_ne_bytes())
}

/// transformers' `smart_resize(height, width, factor, min_pixels, max_pixels)`.
#[pyfunction]
#[pyo3(signature = (height, width, factor=px::PATCH_SIZE * px::MERGE_SIZE, min_pixels=px::QWEN3_VL_MIN_PIXELS,
    max_pixels=px::QWEN3_VL_MAX_PIXELS))]
fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: u64,
    max_pixels: u64,
) -> PyResult<(usize, usize)> {
    fnav_core::pixels::smart_resize(height, width, factor, min_pixels, max_pixels).map_err(to_py)
}

/// The released VGGT "crop" geometry of a `height` x `width` frame at output `width`
/// `vggt_width`: `(resized height, resized width, crop top, cropped height)`.
#[pyfunction]
#[pyo3(signature = (height, width, vggt_width=px::VGGT_WIDTH))]
fn vggt_geometry(height: usize, width: usize, vggt_width: usize) -> PyResult<(usize, usize, usize, usize)> {
    if height == 0 || width == 0 || vggt_width == 0 {
        return Err(to_py(FnavError::option("vggt_width", "frame and output sizes must be positive")));
    }
    Ok(fnav_core::pixels::vggt_geometry(height, width, &VggtOptions { width: vggt_width, ..VggtOptions::default() }))
}

/// Decodes one JPEG/PNG to 8-bit RGB (transparency over white): `(bytes, height, width)`,
/// HWC order. The decode step of the batch path alone (tests, the decode-only ceiling).
#[pyfunction]
fn decode_rgb<'py>(py: Python<'py>, image: &[u8]) -> PyResult<(Bound<'py, PyBytes>, usize, usize)> {
    let rgb = py
        .detach(|| fnav_core::pixels::decode_rgb(image))
        .map_err(|message| to_py(FnavError::BadImage { index: 0, message }))?;
    Ok((PyBytes::new(py, &rgb.data), rgb.height, rgb.width))
}

/// The structural check the build gives every frame, without decoding: `(format, width,
/// height)` of a JPEG/PNG, or the error naming what is wrong (magic bytes, a missing end marker,
/// a header of no or too many pixels, a JPEG too small for its header).
#[pyfunction]
fn check_image(image: &[u8]) -> PyResult<(&'static str, u32, u32)> {
    let info = fnav_core::pixels::frame_check::check_bytes(image)
        .map_err(|message| to_py(FnavError::BadImage { index: 0, message }))?;
    Ok((info.format.as_str(), info.width, info.height))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ImagePlan>()?;
    m.add_class::<SharedSlots>()?;
    m.add_class::<SlotLease>()?;
    m.add_function(wrap_pyfunction!(decode_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(check_image, m)?)?;
    m.add_function(wrap_pyfunction!(output_buffer, m)?)?;
    m.add_function(wrap_pyfunction!(smart_resize, m)?)?;
    m.add_function(wrap_pyfunction!(vggt_geometry, m)?)?;
    m.add_function(wrap_pyfunction!(sample_tables, m)?)?;
    m.add_function(wrap_pyfunction!(float_resample_taps, m)?)?;
    m.add_function(wrap_pyfunction!(fixed_resample_taps, m)?)?;
    Ok(())
}
