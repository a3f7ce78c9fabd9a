//! Bindings of the native image batch path (fnav_core::pixels) and of the memory it writes into.
//! Registered from lib.rs.
//!
//! One batch is two calls: `ImagePlan(images, ...)` reads the headers and says how many bytes each
//! output takes; `plan.fill(images, pixel_values, images_vggt)` decodes, resizes and patchifies
//! into two writable buffers the caller chose, with the GIL released. The caller's buffers are
//! either `output_buffer(n)` (reused private memory, below) or a slot of [`SharedSlots`] (shared
//! memory a DataLoader worker writes and the main process reads in place). The encoded frames
//! are borrowed from their `bytes` objects (no copy).

use fnav_core::page_buffer::PageBuffer;
use fnav_core::pixels::{BatchOptions, BatchPlan, QwenOptions, QwenSource, VggtOptions};
use fnav_core::shared_slots::{Claim, SharedSlots as CoreSlots};
use std::ffi::{c_int, c_void};
use std::sync::Arc;

use pyo3::buffer::PyBuffer;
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

// ---------------------------------------------------------------------------------------------
// Reused private output memory

/// Writable output bytes. When the last view goes away the memory returns to a small
/// per-process pool, so the next batch of the same size writes into pages that are already
/// mapped (a fresh 66 MB `pixel_values` costs ~16k first-touch page faults, about as long as
/// decoding a frame per batch); new memory is advised for huge pages.
#[pyclass(name = "_OutputBuffer", module = "fnav_data._core", frozen)]
struct OutputBuffer {
    memory: Option<PageBuffer>,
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
        let memory = slf.get().memory.as_ref().expect("set until dropped");
        let (ptr, len) = (memory.as_mut_ptr(), memory.len());
        // SAFETY: the mapping lives as long as the object, which the view holds.
        unsafe { export_bytes(view, slf.into_any(), ptr, len, false, flags) }
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}

    fn __len__(&self) -> usize {
        self.memory.as_ref().map_or(0, |m| m.len())
    }
}

/// `nbytes` of writable, page-aligned output memory (reused from dropped buffers of that size).
#[pyfunction]
fn output_buffer(nbytes: usize) -> PyResult<OutputBuffer> {
    Ok(OutputBuffer { memory: Some(take_buffer(nbytes)?) })
}

// ---------------------------------------------------------------------------------------------
// Shared slots

/// Shared memory made before DataLoader workers fork: a worker claims a slot, writes a batch into
/// it and sends only the slot's number; the main process reads it in place and hands it back
/// when the last tensor over it is gone (see fnav_core::shared_slots).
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

    /// Claims a free slot of at least `nbytes` for this process: `(slot, generation)`, or None
    /// when every slot is taken or the batch is larger than a slot.
    fn claim(&self, nbytes: usize) -> Option<(usize, u32)> {
        self.inner.claim(std::process::id(), nbytes).map(|c| (c.slot, c.generation))
    }

    /// The writable memory of a slot this process claimed.
    fn view(&self, slot: usize) -> PyResult<SlotMemory> {
        self.check(slot)?;
        Ok(SlotMemory { slots: self.inner.clone(), slot, lease: None })
    }

    /// Takes over a slot that process `pid` sent as `generation`; the returned buffer hands the
    /// slot back when it (and every array over it) is gone.
    fn receive(&self, slot: usize, generation: u32, pid: u32) -> PyResult<SlotMemory> {
        self.check(slot)?;
        let claim = Claim { slot, generation };
        self.inner.receive(claim, pid).map_err(to_py)?;
        Ok(SlotMemory { slots: self.inner.clone(), slot, lease: Some(claim) })
    }

    /// Frees a slot this process claimed and will not send.
    fn abandon(&self, slot: usize, generation: u32) -> PyResult<bool> {
        self.check(slot)?;
        Ok(self.inner.abandon(Claim { slot, generation }, std::process::id()))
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

/// One slot's bytes, writable. A received slot is handed back when this object is dropped.
#[pyclass(name = "_SlotMemory", module = "fnav_data._core", frozen)]
struct SlotMemory {
    slots: Arc<CoreSlots>,
    slot: usize,
    lease: Option<Claim>,
}

impl Drop for SlotMemory {
    fn drop(&mut self) {
        if let Some(claim) = self.lease {
            self.slots.release(claim);
        }
    }
}

#[pymethods]
impl SlotMemory {
    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        let this = slf.get();
        let (ptr, len) = (this.slots.slot_ptr(this.slot), this.slots.slot_bytes());
        // SAFETY: the mapping lives as long as `slots`, which the object (held by the view) owns.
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
}

impl Dtype {
    fn parse(s: &str) -> PyResult<Self> {
        match s {
            "float32" => Ok(Dtype::Float32),
            "bfloat16" => Ok(Dtype::BFloat16),
            other => Err(PyValueError::new_err(format!("dtype must be \"float32\" or \"bfloat16\", not {other:?}"))),
        }
    }

    fn itemsize(self) -> usize {
        match self {
            Dtype::Float32 => 4,
            Dtype::BFloat16 => 2,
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

/// A writable, C-contiguous byte buffer's address, checked against the size and alignment the
/// plan needs.
fn out_ptr(buffer: &PyBuffer<u8>, name: &str, nbytes: usize, align: usize) -> PyResult<usize> {
    if buffer.readonly() {
        return Err(PyValueError::new_err(format!("{name}: the output buffer is read-only")));
    }
    if !buffer.is_c_contiguous() {
        return Err(PyValueError::new_err(format!("{name}: the output buffer is not contiguous")));
    }
    if buffer.len_bytes() != nbytes {
        return Err(PyValueError::new_err(format!(
            "{name}: the plan needs {nbytes} bytes, the buffer has {}",
            buffer.len_bytes()
        )));
    }
    let addr = buffer.buf_ptr() as usize;
    if !addr.is_multiple_of(align) {
        return Err(PyValueError::new_err(format!("{name}: the output buffer is not aligned to {align} bytes")));
    }
    Ok(addr)
}

#[pymethods]
impl ImagePlan {
    #[new]
    #[pyo3(signature = (images, *, qwen=true, vggt=true, patch_size=16, temporal_patch_size=2, merge_size=2,
        min_pixels=65_536, max_pixels=16_777_216, image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
        qwen_source="frame", vggt_width=644, threads=1, dtype="float32"))]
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

    #[getter]
    fn pixel_values_nbytes(&self) -> usize {
        self.plan.qwen_len() * self.dtype.itemsize()
    }

    #[getter]
    fn images_vggt_nbytes(&self) -> usize {
        self.plan.vggt_len() * self.dtype.itemsize()
    }

    /// `image_grid_thw` as native-order int64 bytes (`[n, 3]`; empty without Qwen).
    #[getter]
    fn image_grid_thw<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        let grid: Vec<u8> = self.plan.grid_thw().iter().flatten().flat_map(|v| v.to_ne_bytes()).collect();
        PyBytes::new(py, &grid)
    }

    /// Decodes the images (the ones the plan was made from) into two writable byte buffers of
    /// exactly `pixel_values_nbytes` and `images_vggt_nbytes`, with the GIL released.
    fn fill(
        &self,
        py: Python<'_>,
        images: Vec<Bound<'_, PyAny>>,
        pixel_values: PyBuffer<u8>,
        images_vggt: PyBuffer<u8>,
    ) -> PyResult<()> {
        let frames = borrow_frames(&images)?;
        let align = self.dtype.itemsize();
        let q = out_ptr(&pixel_values, "pixel_values", self.pixel_values_nbytes(), align)?;
        let v = out_ptr(&images_vggt, "images_vggt", self.images_vggt_nbytes(), align)?;
        let (qn, vn) = (self.plan.qwen_len(), self.plan.vggt_len());
        let (plan, dtype) = (&self.plan, self.dtype);
        py.detach(move || {
            // SAFETY: both buffers are exported (held by `pixel_values` / `images_vggt`) for the
            // whole call, writable, contiguous, aligned and exactly this long (checked above);
            // empty outputs get no pointer at all.
            unsafe fn out<'a, T>(addr: usize, n: usize) -> &'a mut [T] {
                if n == 0 {
                    &mut []
                } else {
                    unsafe { std::slice::from_raw_parts_mut(addr as *mut T, n) }
                }
            }
            unsafe {
                match dtype {
                    Dtype::Float32 => plan.fill::<f32>(&frames, out(q, qn), out(v, vn)),
                    Dtype::BFloat16 => plan.fill::<half::bf16>(&frames, out(q, qn), out(v, vn)),
                }
            }
        })
        .map_err(to_py)
    }
}

/// transformers' `smart_resize(height, width, factor, min_pixels, max_pixels)`.
#[pyfunction]
#[pyo3(signature = (height, width, factor=32, min_pixels=65_536, max_pixels=16_777_216))]
fn smart_resize(
    height: usize,
    width: usize,
    factor: usize,
    min_pixels: u64,
    max_pixels: u64,
) -> PyResult<(usize, usize)> {
    fnav_core::pixels::smart_resize(height, width, factor, min_pixels, max_pixels).map_err(to_py)
}

/// Decodes one JPEG/PNG to 8-bit RGB (transparency over white): `(bytes, height, width)`,
/// HWC order. The decode step of the batch path alone (tests, the decode-only ceiling).
#[pyfunction]
fn decode_rgb<'py>(py: Python<'py>, image: &[u8]) -> PyResult<(Bound<'py, PyBytes>, usize, usize)> {
    let rgb = py.detach(|| fnav_core::pixels::decode_rgb(image)).map_err(PyValueError::new_err)?;
    Ok((PyBytes::new(py, &rgb.data), rgb.height, rgb.width))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ImagePlan>()?;
    m.add_class::<SharedSlots>()?;
    m.add_function(wrap_pyfunction!(decode_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(output_buffer, m)?)?;
    m.add_function(wrap_pyfunction!(smart_resize, m)?)?;
    Ok(())
}
