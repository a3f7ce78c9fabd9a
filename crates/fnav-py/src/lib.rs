//! Thin PyO3 bindings of fnav-core: convert arguments, release the GIL around real work,
//! and map core errors to specific Python exceptions. No format logic lives here.

mod features;
mod pixels;
mod sampler;

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fnav_core::build::{BuildOptions, Progress};
use fnav_core::dataset::Dataset as CoreDataset;
use fnav_core::index::{SampleEntry, NO_FRAME};
use fnav_core::source::{OnError, SourceSpec};
use fnav_core::FnavError;
use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyIndexError, PyOSError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

create_exception!(_core, FnavException, PyException, "Base class of fnav errors.");
create_exception!(
    _core,
    InputError,
    FnavException,
    "Bad input data; `.problem`, `.file`, `.record` and `.field` say what and where."
);
create_exception!(_core, DatasetExistsError, FnavException, "The output directory already holds a dataset.");
create_exception!(_core, NotADatasetError, FnavException, "The directory is not an fnav dataset (no manifest).");
create_exception!(_core, CorruptDatasetError, FnavException, "A dataset that does not match its manifest or index.");
create_exception!(_core, OptionError, FnavException, "An invalid option.");

pub(crate) fn to_py(err: FnavError) -> PyErr {
    let message = err.to_string();
    match err {
        FnavError::Input { problem, location, .. } => Python::attach(|py| {
            let err = InputError::new_err(message);
            let value = err.value(py);
            let set = |k: &str, v: Option<String>| value.setattr(k, v).expect("exception attributes are settable");
            set("problem", Some(problem.as_str().to_string()));
            set("file", Some(location.file.display().to_string()));
            set("record", location.record);
            set("field", location.field);
            err
        }),
        FnavError::Io { .. } => PyOSError::new_err(message),
        FnavError::DatasetExists { .. } => DatasetExistsError::new_err(message),
        FnavError::NotADataset { .. } => NotADatasetError::new_err(message),
        FnavError::Corrupt { .. } => CorruptDatasetError::new_err(message),
        FnavError::InvalidOption(_) => OptionError::new_err(message),
        FnavError::OutOfRange { .. } => PyIndexError::new_err(message),
    }
}

/// Forwards progress to a Python object with `stage(name, total)` and `advance(n)`, at most
/// every 100 ms, so worker threads rarely take the GIL.
struct PyProgress {
    target: Option<Py<PyAny>>,
    pending: AtomicU64,
    last: Mutex<Instant>,
}

impl PyProgress {
    fn new(target: Option<Py<PyAny>>) -> Self {
        PyProgress { target, pending: AtomicU64::new(0), last: Mutex::new(Instant::now()) }
    }

    fn flush(&self) {
        let Some(target) = &self.target else { return };
        let n = self.pending.swap(0, Ordering::Relaxed);
        if n > 0 {
            Python::attach(|py| {
                // A failing progress display must not fail the build.
                let _ = target.call_method1(py, "advance", (n,));
            });
        }
    }
}

impl Progress for PyProgress {
    fn stage(&self, name: &str, total: u64) {
        self.flush();
        if let Some(target) = &self.target {
            Python::attach(|py| {
                let _ = target.call_method1(py, "stage", (name, total));
            });
        }
    }

    fn advance(&self, done: u64) {
        if self.target.is_none() {
            return;
        }
        self.pending.fetch_add(done, Ordering::Relaxed);
        if let Ok(mut last) = self.last.try_lock() {
            if last.elapsed() >= Duration::from_millis(100) {
                *last = Instant::now();
                drop(last);
                self.flush();
            }
        }
    }
}

impl Drop for PyProgress {
    fn drop(&mut self) {
        self.flush();
    }
}

/// Builds a dataset; returns the manifest as JSON.
#[pyfunction]
#[pyo3(signature = (sources, out, *, workers=0, shard_bytes=fnav_core::build::DEFAULT_SHARD_BYTES,
    max_history=fnav_core::planner::DEFAULT_MAX_HISTORY, on_error="fail", overwrite=false, progress=None))]
#[allow(clippy::too_many_arguments)]
fn build_shards(
    py: Python<'_>,
    sources: Vec<String>,
    out: PathBuf,
    workers: usize,
    shard_bytes: u64,
    max_history: usize,
    on_error: &str,
    overwrite: bool,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    let specs = sources.iter().map(|s| SourceSpec::parse(s)).collect::<Result<Vec<_>, _>>().map_err(to_py)?;
    let mut opts = BuildOptions::new(specs, out);
    opts.workers = workers;
    opts.shard_bytes = shard_bytes;
    opts.max_history = max_history;
    opts.on_error = OnError::parse(on_error).map_err(to_py)?;
    opts.overwrite = overwrite;
    let progress = PyProgress::new(progress);
    let manifest = py.detach(|| fnav_core::build::build(&opts, &progress)).map_err(to_py)?;
    Ok(serde_json::to_string(&manifest).expect("manifest serialises"))
}

/// Verifies a dataset; returns the report as JSON (its `problems` list is empty when sound).
#[pyfunction]
#[pyo3(signature = (path, *, progress=None))]
fn verify(py: Python<'_>, path: PathBuf, progress: Option<Py<PyAny>>) -> PyResult<String> {
    let progress = PyProgress::new(progress);
    let report = py.detach(|| fnav_core::verify::verify(&path, &progress)).map_err(to_py)?;
    Ok(serde_json::to_string(&report).expect("report serialises"))
}

/// What a dataset holds, as JSON.
#[pyfunction]
fn inspect(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let inspection = py.detach(|| fnav_core::inspect::inspect(&path)).map_err(to_py)?;
    Ok(serde_json::to_string(&inspection).expect("inspection serialises"))
}

/// Writes the released per-step JSON; returns the record count.
#[pyfunction]
#[pyo3(signature = (path, out, *, progress=None))]
fn export_futurenav_json(py: Python<'_>, path: PathBuf, out: PathBuf, progress: Option<Py<PyAny>>) -> PyResult<u64> {
    let progress = PyProgress::new(progress);
    py.detach(|| fnav_core::export::export_futurenav_json(&path, &out, &progress)).map_err(to_py)
}

/// A built dataset: O(1) access to samples, episodes and frames through the mapped index.
#[pyclass(module = "fnav_data._core", frozen)]
struct Dataset {
    inner: CoreDataset,
}

fn sample_dict<'py>(
    py: Python<'py>,
    i: u64,
    entry: &SampleEntry,
    history: Vec<u32>,
    json: &[u8],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("index", i)?;
    d.set_item("episode", entry.episode)?;
    d.set_item("step", entry.step)?;
    d.set_item("action", entry.action)?;
    d.set_item("prev_action", entry.prev_action)?;
    d.set_item("frame_ids", history)?;
    d.set_item("next_frame_id", (entry.next_frame != NO_FRAME).then_some(entry.next_frame))?;
    d.set_item("shard", entry.shard)?;
    d.set_item("json", PyBytes::new(py, json))?;
    Ok(d)
}

#[pymethods]
impl Dataset {
    #[new]
    fn new(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| CoreDataset::open(&path)).map_err(to_py)?;
        Ok(Dataset { inner })
    }

    fn __len__(&self) -> usize {
        self.inner.num_samples() as usize
    }

    #[getter]
    fn num_episodes(&self) -> u64 {
        self.inner.num_episodes()
    }

    #[getter]
    fn num_frames(&self) -> u64 {
        self.inner.num_frames()
    }

    fn manifest_json(&self) -> String {
        serde_json::to_string(self.inner.manifest()).expect("manifest serialises")
    }

    /// Index fields of sample `i` plus its stored JSON record (`json`, bytes).
    fn sample<'py>(&self, py: Python<'py>, i: u64) -> PyResult<Bound<'py, PyDict>> {
        let entry = self.inner.sample(i).map_err(to_py)?;
        let history = self.inner.history(&entry).map_err(to_py)?;
        let json = self.inner.sample_json(i).map_err(to_py)?;
        sample_dict(py, i, &entry, history, json)
    }

    /// Index fields of episode `i` plus its stored JSON record (`json`, bytes).
    fn episode<'py>(&self, py: Python<'py>, i: u64) -> PyResult<Bound<'py, PyDict>> {
        let e = self.inner.episode(i).map_err(to_py)?;
        let json = self.inner.episode_json(i).map_err(to_py)?;
        let d = PyDict::new(py);
        d.set_item("index", i)?;
        d.set_item("shard", e.shard)?;
        d.set_item("source", e.source)?;
        d.set_item("first_frame", e.first_frame)?;
        d.set_item("num_frames", e.num_frames)?;
        d.set_item("first_sample", e.first_sample)?;
        d.set_item("num_samples", e.num_samples)?;
        d.set_item("json", PyBytes::new(py, json))?;
        Ok(d)
    }

    /// The encoded bytes (JPEG/PNG) of frame `id`.
    fn frame<'py>(&self, py: Python<'py>, id: u64) -> PyResult<Bound<'py, PyBytes>> {
        let bytes = self.inner.frame(id).map_err(to_py)?;
        Ok(PyBytes::new(py, bytes))
    }

    /// The encoded bytes of several frames, in order.
    fn frames<'py>(&self, py: Python<'py>, ids: Vec<u64>) -> PyResult<Bound<'py, PyList>> {
        let items = ids
            .iter()
            .map(|&id| self.inner.frame(id).map(|b| PyBytes::new(py, b)))
            .collect::<Result<Vec<_>, _>>()
            .map_err(to_py)?;
        PyList::new(py, items)
    }

    /// Columns of the sample table: name → (little-endian bytes, numpy dtype string).
    fn sample_columns<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let n = self.inner.num_samples();
        let mut cols: [Vec<u8>; 7] = Default::default();
        for i in 0..n {
            let s = self.inner.sample(i).map_err(to_py)?;
            cols[0].extend(s.episode.to_le_bytes());
            cols[1].extend(s.step.to_le_bytes());
            cols[2].push(s.action);
            cols[3].push(s.prev_action as u8);
            cols[4].extend(((s.next_frame != NO_FRAME) as u8).to_le_bytes());
            cols[5].extend(s.next_frame.to_le_bytes());
            cols[6].extend(s.shard.to_le_bytes());
        }
        let names = [
            ("episode", "<u4"),
            ("step", "<u4"),
            ("action", "u1"),
            ("prev_action", "i1"),
            ("has_next_frame", "?"),
            ("next_frame_id", "<u4"),
            ("shard", "<u4"),
        ];
        columns_dict(py, &names, cols)
    }

    /// Columns of the episode table (numeric fields; text comes from `episode(i)`).
    fn episode_columns<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let mut cols: [Vec<u8>; 6] = Default::default();
        for i in 0..self.inner.num_episodes() {
            let e = self.inner.episode(i).map_err(to_py)?;
            for (col, v) in
                cols.iter_mut().zip([e.shard, e.source, e.first_frame, e.num_frames, e.first_sample, e.num_samples])
            {
                col.extend(v.to_le_bytes());
            }
        }
        let names = [
            ("shard", "<u4"),
            ("source", "<u4"),
            ("first_frame", "<u4"),
            ("num_frames", "<u4"),
            ("first_sample", "<u4"),
            ("num_samples", "<u4"),
        ];
        columns_dict(py, &names, cols)
    }
}

fn columns_dict<'py, const N: usize>(
    py: Python<'py>,
    names: &[(&str, &str); N],
    cols: [Vec<u8>; N],
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for ((name, dtype), col) in names.iter().zip(cols) {
        d.set_item(*name, (PyBytes::new(py, &col), *dtype))?;
    }
    Ok(d)
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("FnavError", py.get_type::<FnavException>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("DatasetExistsError", py.get_type::<DatasetExistsError>())?;
    m.add("NotADatasetError", py.get_type::<NotADatasetError>())?;
    m.add("CorruptDatasetError", py.get_type::<CorruptDatasetError>())?;
    m.add("OptionError", py.get_type::<OptionError>())?;
    m.add("ACTION_NAMES", fnav_core::episode::ACTION_NAMES.to_vec())?;
    m.add("DEFAULT_PROMPT", fnav_core::planner::DEFAULT_PROMPT)?;
    m.add_function(wrap_pyfunction!(build_shards, m)?)?;
    m.add_function(wrap_pyfunction!(verify, m)?)?;
    m.add_function(wrap_pyfunction!(inspect, m)?)?;
    m.add_function(wrap_pyfunction!(export_futurenav_json, m)?)?;
    m.add_class::<Dataset>()?;
    features::register(m)?;
    pixels::register(m)?;
    sampler::register(m)?;
    Ok(())
}
