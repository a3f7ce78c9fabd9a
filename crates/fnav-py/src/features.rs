//! Bindings of the feature cache (fnav_core::features::cache): a writer driven by the Python encode
//! loop, and a store whose whole target array is a read-only, zero-copy buffer.

use std::ffi::{c_int, c_void};
use std::path::PathBuf;
use std::sync::Mutex;

use fnav_core::features::cache::{FeatureSpec, FeatureStore as CoreStore, FeatureWriter as CoreWriter};
use fnav_core::features::stats::{self as stats, StatsOptions};
use fnav_core::FnavError;
use pyo3::buffer::PyBuffer;
use pyo3::exceptions::PyBufferError;
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyBytes};

use crate::{run_stoppable, to_py, PyProgress};

/// Little-endian bytes of float32 or float64 values, made in the bytes object itself.
fn le_bytes<'py, T: Copy, const N: usize>(py: Python<'py>, values: &[T], f: fn(T) -> [u8; N]) -> Bound<'py, PyBytes> {
    PyBytes::new_with(py, values.len() * N, |buf| {
        for (dst, v) in buf.chunks_exact_mut(N).zip(values) {
            dst.copy_from_slice(&f(*v));
        }
        Ok(())
    })
    .expect("bytes of this size")
}

fn f32_bytes<'py>(py: Python<'py>, values: &[f32]) -> Bound<'py, PyBytes> {
    le_bytes(py, values, f32::to_le_bytes)
}

#[pyclass(module = "fnav_data._core", frozen)]
pub struct FeatureWriter {
    inner: Mutex<Option<CoreWriter>>,
}

fn finished() -> PyErr {
    to_py(FnavError::Misuse("this feature writer is finished".into()))
}

impl FeatureWriter {
    fn with<T>(&self, f: impl FnOnce(&mut CoreWriter) -> fnav_core::Result<T>) -> PyResult<T> {
        let mut guard = self.inner.lock().expect("writer lock");
        let writer = guard.as_mut().ok_or_else(finished)?;
        f(writer).map_err(to_py)
    }
}

#[pymethods]
impl FeatureWriter {
    /// Creates `features/<name>` of a dataset, or resumes it (same spec, same dataset).
    #[new]
    #[pyo3(signature = (dataset, name, spec_json, *, block_frames=fnav_core::features::cache::DEFAULT_BLOCK_FRAMES,
        threads=fnav_core::features::cache::DEFAULT_THREADS, overwrite=false))]
    fn new(
        py: Python<'_>,
        dataset: PathBuf,
        name: &str,
        spec_json: &str,
        block_frames: u64,
        threads: usize,
        overwrite: bool,
    ) -> PyResult<Self> {
        let spec: FeatureSpec = serde_json::from_str(spec_json)
            .map_err(|e| to_py(FnavError::option("spec_json", format!("not a feature spec: {e}"))))?;
        let writer =
            py.detach(|| CoreWriter::open(&dataset, name, spec, block_frames, threads, overwrite)).map_err(to_py)?;
        Ok(FeatureWriter { inner: Mutex::new(Some(writer)) })
    }

    fn meta_json(&self) -> PyResult<String> {
        self.with(|w| Ok(serde_json::to_string(w.meta()).expect("meta serialises")))
    }

    fn num_blocks(&self) -> PyResult<u64> {
        self.with(|w| Ok(w.num_blocks()))
    }

    fn pending_blocks(&self) -> PyResult<Vec<u64>> {
        self.with(|w| Ok(w.pending_blocks()))
    }

    fn block_range(&self, block: u64) -> PyResult<(u64, u64)> {
        self.with(|w| Ok(w.block_range(block)))
    }

    /// Pools float32 `[n, n_patches, dim]` patch features into frames `first..first+n`.
    fn write_patches(
        &self,
        py: Python<'_>,
        first: u64,
        patches: PyBuffer<f32>,
        n: usize,
        n_patches: usize,
    ) -> PyResult<()> {
        let values = patches.to_vec(py)?;
        py.detach(|| self.with(|w| w.write_patches(first, &values, n, n_patches)))
    }

    /// Writes already pooled float32 `[n, dim]` rows as frames `first..first+n`.
    fn write_pooled(&self, py: Python<'_>, first: u64, rows: PyBuffer<f32>) -> PyResult<()> {
        let values = rows.to_vec(py)?;
        py.detach(|| self.with(|w| w.write_pooled(first, &values)))
    }

    fn commit_block(&self, py: Python<'_>, block: u64) -> PyResult<()> {
        py.detach(|| self.with(|w| w.commit_block(block)))
    }

    /// Statistics, checksum and `complete` once every block is valid; returns meta.json. A signal
    /// whose handler raises stops it (`Interrupted`), the blocks kept valid.
    #[pyo3(signature = (*, progress=None))]
    fn finish(&self, py: Python<'_>, progress: Option<Py<PyAny>>) -> PyResult<String> {
        let writer = self.inner.lock().expect("writer lock").take();
        let writer = writer.ok_or_else(finished)?;
        let progress = PyProgress::new(progress);
        let meta = run_stoppable(py, &progress, || writer.finish(&progress))?;
        Ok(serde_json::to_string(&meta).expect("meta serialises"))
    }
}

/// A feature cache opened for reading. Supports the buffer protocol: `np.asarray(store)`
/// is the whole float16 `[frames, dim]` array, zero-copy and read-only.
#[pyclass(module = "fnav_data._core", frozen)]
pub struct FeatureStore {
    inner: CoreStore,
    shape: [ffi::Py_ssize_t; 2],
    strides: [ffi::Py_ssize_t; 2],
}

static FLOAT16_FORMAT: &[u8] = b"e\0";

#[pymethods]
impl FeatureStore {
    #[new]
    fn new(py: Python<'_>, dataset: PathBuf, name: &str) -> PyResult<Self> {
        let inner = py.detach(|| CoreStore::open(&dataset, name)).map_err(to_py)?;
        let dim = inner.dim() as ffi::Py_ssize_t;
        let rows = inner.meta().frames as ffi::Py_ssize_t;
        Ok(FeatureStore { inner, shape: [rows, dim], strides: [dim * 2, 2] })
    }

    fn meta_json(&self) -> String {
        serde_json::to_string(self.inner.meta()).expect("meta serialises")
    }

    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    /// One byte per frame: 1 where the target is valid.
    fn valid_mask(&self, py: Python<'_>) -> Vec<bool> {
        let frames = self.inner.meta().frames;
        py.detach(|| (0..frames).map(|f| self.inner.is_valid(f)).collect())
    }

    /// Checks every valid row against its checksum (once before trusting the zero-copy view of
    /// the whole array, which `gather` does not go through); GIL released.
    fn check_rows(&self, py: Python<'_>) -> PyResult<()> {
        py.detach(|| self.inner.check_rows()).map_err(to_py)
    }

    /// The stored per-dimension (mean, std) of a complete cache as float32 little-endian bytes,
    /// checked against meta.json.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<(Bound<'py, PyBytes>, Bound<'py, PyBytes>)> {
        let (mean, std) = py.detach(|| self.inner.stats()).map_err(to_py)?;
        let bytes = |v: &[f32]| PyBytes::new(py, &v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>());
        Ok((bytes(&mean), bytes(&std)))
    }

    /// The recorded covariance statistics (eps, rows, dataset_id, checksums) as JSON; raises
    /// NotFoundError before they are computed.
    fn covariance_json(&self, py: Python<'_>) -> PyResult<String> {
        let meta = py.detach(|| self.inner.covariance_meta()).map_err(to_py)?;
        Ok(serde_json::to_string(&meta).expect("covariance meta serialises"))
    }

    /// The covariance, float32 `[dim, dim]` little-endian bytes, checked against meta.json.
    fn covariance<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let m = py.detach(|| self.inner.covariance()).map_err(to_py)?;
        Ok(f32_bytes(py, &m))
    }

    /// The ZCA whitening matrix, float32 `[dim, dim]` little-endian bytes, checked.
    fn whitening<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let m = py.detach(|| self.inner.whitening()).map_err(to_py)?;
        Ok(f32_bytes(py, &m))
    }

    /// The eigenvalues, descending, float64 `[dim]` little-endian bytes, checked.
    fn eigenvalues<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let v = py.detach(|| self.inner.eigenvalues()).map_err(to_py)?;
        Ok(le_bytes(py, &v, f64::to_le_bytes))
    }

    /// The eigenvectors, one per row, float32 `[dim, dim]` little-endian bytes, checked.
    fn eigenvectors<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let m = py.detach(|| self.inner.eigenvectors()).map_err(to_py)?;
        Ok(f32_bytes(py, &m))
    }

    /// The PCA-k whitening matrix, float32 `[k, dim]` little-endian bytes.
    fn pca<'py>(&self, py: Python<'py>, k: usize) -> PyResult<Bound<'py, PyBytes>> {
        let m = py.detach(|| self.inner.pca(k)).map_err(to_py)?;
        Ok(f32_bytes(py, &m))
    }

    /// Rows of `frames` as a writeable bytearray of float16 (zeros where invalid; each valid row
    /// checked against its checksum), and the mask.
    fn gather<'py>(&self, py: Python<'py>, frames: Vec<u64>) -> PyResult<(Bound<'py, PyByteArray>, Vec<bool>)> {
        let row = self.inner.dim() * 2;
        let mut mask = Vec::new();
        let mut failure = None;
        let out = PyByteArray::new_with(py, frames.len() * row, |buf| {
            match self.inner.gather(&frames, buf) {
                Ok(m) => mask = m,
                Err(e) => failure = Some(e),
            }
            Ok(())
        })?;
        match failure {
            Some(e) => Err(to_py(e)),
            None => Ok((out, mask)),
        }
    }

    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        if view.is_null() {
            return Err(PyBufferError::new_err("no view to fill"));
        }
        if flags & ffi::PyBUF_WRITABLE == ffi::PyBUF_WRITABLE {
            return Err(PyBufferError::new_err("feature targets are read-only"));
        }
        if flags & ffi::PyBUF_ND != ffi::PyBUF_ND {
            return Err(PyBufferError::new_err("feature targets are a 2-d array; ask for shape information"));
        }
        let this = slf.get();
        let (data, len) = this.inner.data_ptr();
        // SAFETY: `view` is a valid Py_buffer to fill; the data (the store's mapping), shape and
        // strides live as long as `obj`, which the view holds a reference to. The export is
        // read-only, and it is raw memory for Python, not a Rust reference: rows of frames not
        // yet valid may still be written by an encoder.
        unsafe {
            (*view).buf = data as *mut c_void;
            (*view).len = len as ffi::Py_ssize_t;
            (*view).readonly = 1;
            (*view).itemsize = 2;
            (*view).format = if flags & ffi::PyBUF_FORMAT == ffi::PyBUF_FORMAT {
                FLOAT16_FORMAT.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).ndim = 2;
            (*view).shape = this.shape.as_ptr() as *mut _;
            (*view).strides = if flags & ffi::PyBUF_STRIDES == ffi::PyBUF_STRIDES {
                this.strides.as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).suboffsets = std::ptr::null_mut();
            (*view).internal = std::ptr::null_mut();
            (*view).obj = slf.into_any().into_ptr();
        }
        Ok(())
    }

    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}
}

/// Computes the covariance, its eigendecomposition and the whitening matrix of a complete cache
/// and stores them beside stats.npy (GIL released); returns meta.json.
#[pyfunction]
#[pyo3(signature = (dataset, name, *, eps=stats::DEFAULT_EPS, threads=stats::DEFAULT_THREADS,
    progress=None))]
fn feature_stats(
    py: Python<'_>,
    dataset: PathBuf,
    name: &str,
    eps: f64,
    threads: usize,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    let progress = PyProgress::new(progress);
    let opts = StatsOptions { eps, threads };
    let meta = py.detach(|| stats::feature_stats(&dataset, name, opts, &progress)).map_err(to_py)?;
    Ok(serde_json::to_string(&meta).expect("meta serialises"))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<FeatureWriter>()?;
    m.add_class::<FeatureStore>()?;
    m.add_function(wrap_pyfunction!(feature_stats, m)?)?;
    Ok(())
}
