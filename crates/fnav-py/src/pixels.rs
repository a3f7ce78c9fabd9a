//! Bindings of the native image batch path (fnav_core::pixels). Registered from lib.rs.
//!
//! One call per batch: the encoded frames are borrowed from their `bytes` objects (no copy),
//! the outputs are allocated as uninitialised `bytearray`s while the GIL is held, and all
//! decoding, resizing and patchifying runs with the GIL released, writing straight into them.
//! Python wraps the buffers with `np.frombuffer` (zero copy).

use fnav_core::pixels::{BatchOptions, BatchPlan, QwenOptions, QwenSource, VggtOptions};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes, PyDict};

use crate::to_py;

/// A bytearray of `floats * 4` uninitialised bytes, and its buffer as f32 (malloc alignment).
fn float_bytearray(py: Python<'_>, floats: usize) -> PyResult<(Bound<'_, PyByteArray>, *mut f32)> {
    let len = floats.checked_mul(4).ok_or_else(|| PyValueError::new_err("output too large"))?;
    // SAFETY: a NULL source makes CPython allocate `len` uninitialised bytes; we own the only
    // reference and write every byte before Python sees it.
    let array = unsafe {
        let ptr = ffi::PyByteArray_FromStringAndSize(std::ptr::null(), len as ffi::Py_ssize_t);
        Bound::from_owned_ptr_or_err(py, ptr)?.cast_into_unchecked::<PyByteArray>()
    };
    let data = unsafe { ffi::PyByteArray_AsString(array.as_ptr()) } as *mut f32;
    if floats > 0 && (data as usize) % std::mem::align_of::<f32>() != 0 {
        return Err(PyValueError::new_err("bytearray buffer is not 4-byte aligned"));
    }
    Ok((array, data))
}

/// Raw output pointers moved into the GIL-free closure.
struct Out(*mut f32, usize, *mut f32, usize);
// SAFETY: the buffers belong to bytearrays nobody else references until this call returns.
unsafe impl Send for Out {}

/// Decodes a batch of encoded JPEG/PNG frames into Qwen3-VL `pixel_values` / `image_grid_thw`
/// and VGGT `images_vggt`. Returns a dict of bytearray buffers (float32 / int64, native order)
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
    let (qwen_buf, qwen_ptr) = float_bytearray(py, plan.qwen_len())?;
    let (vggt_buf, vggt_ptr) = float_bytearray(py, plan.vggt_len())?;
    let out = Out(qwen_ptr, plan.qwen_len(), vggt_ptr, plan.vggt_len());
    py.detach(move || {
        let out = out;
        // SAFETY: see Out; lengths are those the bytearrays were allocated with.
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
