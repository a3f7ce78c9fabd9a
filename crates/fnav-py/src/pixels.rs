//! Bindings of the native image batch path (fnav_core::pixels). Registered from lib.rs.
//!
//! One call per batch: the encoded frames are borrowed from their `bytes` objects (no copy),
//! the outputs are writable buffer objects (reused memory when an earlier batch's arrays are
//! gone, see [`PixelBuffer`]) made while the GIL is held, and all decoding, resizing and
//! patchifying runs with the GIL released, writing straight into them. Python wraps the
//! buffers with `np.frombuffer` (zero copy).

use fnav_core::pixels::{BatchOptions, BatchPlan, QwenOptions, QwenSource, VggtOptions};
use std::ffi::{c_int, c_void};

use pyo3::exceptions::{PyBufferError, PyTypeError, PyValueError};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use crate::to_py;

/// An output buffer of f32 handed to Python through the buffer protocol (writable bytes, which
/// `np.frombuffer` views as float32 without a copy). When the last view goes away its memory
/// returns to a small per-process pool, so the next batch of the same size writes into pages
/// that are already mapped: a fresh 66 MB `pixel_values` costs ~16k first-touch page faults
/// (about as long as the decode of a frame per batch), a reused one none.
#[pyclass(name = "_PixelBuffer", module = "fnav_data._core", frozen)]
struct PixelBuffer {
    data: Vec<f32>,
    ptr: *mut f32,
    len: usize,
}

// SAFETY: `ptr` points into `data`, which is never reallocated while the object lives.
unsafe impl Send for PixelBuffer {}
unsafe impl Sync for PixelBuffer {}

/// Buffers waiting for reuse: at most POOL_BUFFERS, POOL_BYTES together.
static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());
const POOL_BUFFERS: usize = 4;
const POOL_BYTES: usize = 512 << 20;

/// A buffer of exactly `len` floats, from the pool if one of that size waits there (contents
/// arbitrary: the batch path writes every element). Never blocks: a contended pool (only
/// possible in a child forked while another thread held it) is skipped.
fn take_buffer(len: usize) -> Vec<f32> {
    if let Ok(mut pool) = POOL.try_lock() {
        if let Some(i) = pool.iter().position(|v| v.len() == len) {
            return pool.swap_remove(i);
        }
    }
    vec![0f32; len]
}

impl Drop for PixelBuffer {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.data);
        if v.is_empty() {
            return;
        }
        if let Ok(mut pool) = POOL.try_lock() {
            let bytes = |p: &Vec<Vec<f32>>| p.iter().map(|v| v.len() * 4).sum::<usize>();
            while !pool.is_empty() && (pool.len() >= POOL_BUFFERS || bytes(&pool) + v.len() * 4 > POOL_BYTES) {
                pool.remove(0);
            }
            if v.len() * 4 <= POOL_BYTES {
                pool.push(v);
            }
        }
    }
}

#[pymethods]
impl PixelBuffer {
    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        if view.is_null() {
            return Err(PyBufferError::new_err("no view to fill"));
        }
        let this = slf.get();
        // SAFETY: `view` is a valid Py_buffer to fill; the memory lives as long as `obj`, which
        // the view holds a reference to. One flat writable buffer of bytes, like a bytearray.
        unsafe {
            (*view).buf = this.ptr as *mut c_void;
            (*view).len = (this.len * 4) as ffi::Py_ssize_t;
            (*view).readonly = 0;
            (*view).itemsize = 1;
            (*view).format = if flags & ffi::PyBUF_FORMAT == ffi::PyBUF_FORMAT { c"B".as_ptr() as *mut _ } else { std::ptr::null_mut() };
            (*view).ndim = 1;
            (*view).shape = if flags & ffi::PyBUF_ND == ffi::PyBUF_ND { &mut (*view).len as *mut ffi::Py_ssize_t } else { std::ptr::null_mut() };
            (*view).strides = if flags & ffi::PyBUF_STRIDES == ffi::PyBUF_STRIDES { &mut (*view).itemsize as *mut ffi::Py_ssize_t } else { std::ptr::null_mut() };
            (*view).suboffsets = std::ptr::null_mut();
            (*view).internal = std::ptr::null_mut();
            (*view).obj = slf.into_any().into_ptr();
        }
        Ok(())
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}

    fn __len__(&self) -> usize {
        self.len * 4
    }
}

fn pixel_buffer(py: Python<'_>, floats: usize) -> PyResult<(Bound<'_, PixelBuffer>, *mut f32)> {
    let mut v = take_buffer(floats);
    let ptr = v.as_mut_ptr();
    let b = Bound::new(py, PixelBuffer { data: v, ptr, len: floats })?;
    Ok((b, ptr))
}

/// Raw output pointers moved into the GIL-free closure.
struct Out(*mut f32, usize, *mut f32, usize);
// SAFETY: the buffers belong to objects nobody else references until this call returns.
unsafe impl Send for Out {}

/// Decodes a batch of encoded JPEG/PNG frames into Qwen3-VL `pixel_values` / `image_grid_thw`
/// and VGGT `images_vggt`. Returns a dict of writable buffers (float32 / int64, native order)
/// and shapes; `fnav_data.pixels` wraps them as arrays.
#[pyfunction]
#[pyo3(signature = (images, *, qwen=true, vggt=true, patch_size=16, temporal_patch_size=2, merge_size=2,
    min_pixels=65_536, max_pixels=16_777_216, image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
    qwen_source="frame", vggt_width=644, threads=1))]
#[allow(clippy::too_many_arguments)]
fn process_images<'py>(
    py: Python<'py>,
    images: Vec<Bound<'py, PyAny>>,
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
) -> PyResult<Bound<'py, PyDict>> {
    let mut bytes: Vec<&[u8]> = Vec::with_capacity(images.len());
    for (i, item) in images.iter().enumerate() {
        let b = item
            .cast::<PyBytes>()
            .map_err(|_| PyTypeError::new_err(format!("image {i}: expected bytes, got {}", item.get_type().name().map(|n| n.to_string()).unwrap_or_default())))?;
        // `bytes` objects are immutable and `images` keeps them alive for this call.
        bytes.push(b.as_bytes());
    }
    let options = BatchOptions {
        qwen: qwen
            .then(|| -> PyResult<QwenOptions> {
                Ok(QwenOptions {
                    patch_size,
                    temporal_patch_size,
                    merge_size,
                    min_pixels,
                    max_pixels,
                    mean: image_mean,
                    std: image_std,
                    source: QwenSource::parse(qwen_source).map_err(to_py)?,
                })
            })
            .transpose()?,
        vggt: vggt.then(|| VggtOptions { width: vggt_width, ..Default::default() }),
        threads,
    };
    let plan = py.detach(|| BatchPlan::new(&bytes, &options)).map_err(to_py)?;
    let (qwen_buf, qwen_ptr) = pixel_buffer(py, plan.qwen_len())?;
    let (vggt_buf, vggt_ptr) = pixel_buffer(py, plan.vggt_len())?;
    let out = Out(qwen_ptr, plan.qwen_len(), vggt_ptr, plan.vggt_len());
    py.detach(move || {
        let out = out;
        // SAFETY: see Out; lengths are those the buffers were allocated with.
        let (q, v) = unsafe {
            (
                if out.1 == 0 { &mut [][..] } else { std::slice::from_raw_parts_mut(out.0, out.1) },
                if out.3 == 0 { &mut [][..] } else { std::slice::from_raw_parts_mut(out.2, out.3) },
            )
        };
        plan.fill(&bytes, q, v).map(|()| plan)
    })
    .map_err(to_py)
    .and_then(|plan| {
        let d = PyDict::new(py);
        let grid: Vec<[i64; 3]> = plan.grid_thw();
        let grid_bytes: Vec<u8> = grid.iter().flatten().flat_map(|v| v.to_ne_bytes()).collect();
        d.set_item("pixel_values", qwen_buf)?;
        d.set_item("pixel_values_shape", (plan.qwen_rows, plan.qwen_row_len))?;
        d.set_item("image_grid_thw", PyBytes::new(py, &grid_bytes))?;
        d.set_item("image_grid_thw_shape", (grid.len(), 3))?;
        d.set_item("images_vggt", vggt_buf)?;
        d.set_item("images_vggt_shape", plan.vggt_shape.to_vec())?;
        Ok(d)
    })
}

/// transformers' `smart_resize(height, width, factor, min_pixels, max_pixels)`.
#[pyfunction]
#[pyo3(signature = (height, width, factor=32, min_pixels=65_536, max_pixels=16_777_216))]
fn smart_resize(height: usize, width: usize, factor: usize, min_pixels: u64, max_pixels: u64) -> PyResult<(usize, usize)> {
    fnav_core::pixels::smart_resize(height, width, factor, min_pixels, max_pixels).map_err(to_py)
}

/// Decodes one JPEG/PNG to 8-bit RGB (transparency over white): `(bytes, height, width)`,
/// HWC order. The decode step of `process_images` alone (tests, the decode-only ceiling).
#[pyfunction]
fn decode_rgb<'py>(py: Python<'py>, image: &[u8]) -> PyResult<(Bound<'py, PyBytes>, usize, usize)> {
    let rgb = py.detach(|| fnav_core::pixels::decode_rgb(image)).map_err(PyValueError::new_err)?;
    Ok((PyBytes::new(py, &rgb.data), rgb.height, rgb.width))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(decode_rgb, m)?)?;
    m.add_function(wrap_pyfunction!(process_images, m)?)?;
    m.add_function(wrap_pyfunction!(smart_resize, m)?)?;
    Ok(())
}
