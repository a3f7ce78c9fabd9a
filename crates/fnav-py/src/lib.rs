//! Thin PyO3 bindings of fnav-core: convert arguments, release the GIL around real work,
//! and map core errors to specific Python exceptions. No format logic lives here.

mod features;
mod pixels;
mod sampler;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use fnav_core::build::merge::{MergeOptions, ShardTransfer};
use fnav_core::build::part::Part;
use fnav_core::build::BuildOptions;
use fnav_core::progress::Progress;
use fnav_core::readers::source::{OnError, SourceSpec};
use fnav_core::store::dataset::{Dataset as CoreDataset, Sample};
use fnav_core::store::index::NO_FRAME;
use fnav_core::FnavError;
use pyo3::exceptions::{
    PyFileExistsError, PyFileNotFoundError, PyIsADirectoryError, PyNotADirectoryError, PyOSError, PyPermissionError,
    PyRuntimeError,
};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList, PyTuple};

/// The module that defines every exception class (`python/fnav_data/errors.py`): the classes
/// live in Python so that they have importable names and pickle with their fields.
const ERRORS_MODULE: &str = "fnav_data.errors";

/// An instance of `fnav_data.errors.<class>(message, **fields)`.
fn raise(py: Python<'_>, class: &str, message: String, fields: &[(&str, Py<PyAny>)]) -> PyErr {
    let made = (|| -> PyResult<PyErr> {
        let kwargs = PyDict::new(py);
        for (name, value) in fields {
            kwargs.set_item(name, value)?;
        }
        let instance = py.import(ERRORS_MODULE)?.getattr(class)?.call((message.as_str(),), Some(&kwargs))?;
        Ok(PyErr::from_value(instance))
    })();
    made.unwrap_or_else(|e| PyRuntimeError::new_err(format!("{message} (and raising {class} failed: {e})")))
}

/// An `OSError` of the subclass the error's kind calls for (`FileNotFoundError`, ...), with the
/// path as its `filename`.
fn os_error(path: &std::path::Path, source: &std::io::Error) -> PyErr {
    use std::io::ErrorKind;
    let file = path.display().to_string();
    let reason = source.to_string();
    if let Some(errno) = source.raw_os_error() {
        // OSError(errno, ...) makes the subclass for errno itself.
        return PyOSError::new_err((errno, reason, file));
    }
    match source.kind() {
        ErrorKind::NotFound => PyFileNotFoundError::new_err((reason, file)),
        ErrorKind::PermissionDenied => PyPermissionError::new_err((reason, file)),
        ErrorKind::AlreadyExists => PyFileExistsError::new_err((reason, file)),
        ErrorKind::IsADirectory => PyIsADirectoryError::new_err((reason, file)),
        ErrorKind::NotADirectory => PyNotADirectoryError::new_err((reason, file)),
        _ => PyOSError::new_err(format!("{file}: {reason}")),
    }
}

pub(crate) fn to_py(err: FnavError) -> PyErr {
    let message = err.to_string();
    Python::attach(|py| {
        let obj = |v: Option<String>| v.into_pyobject(py).expect("str").unbind();
        let num = |v: Option<u64>| v.into_pyobject(py).expect("int").unbind();
        let path = |p: &std::path::Path| obj(Some(p.display().to_string()));
        match err {
            FnavError::Input { problem, location, .. } => raise(
                py,
                "InputError",
                message,
                &[
                    ("problem", obj(Some(problem.as_str().into()))),
                    ("file", path(&location.file)),
                    ("record", obj(location.record)),
                    ("field", obj(location.field)),
                ],
            ),
            FnavError::BadImage { index, .. } => raise(
                py,
                "ImageError",
                message,
                &[
                    ("problem", obj(Some("unreadable_image".into()))),
                    ("record", obj(Some(format!("image {index}")))),
                    ("image", num(Some(index as u64))),
                ],
            ),
            FnavError::Io { path, source } => os_error(&path, &source),
            FnavError::DatasetExists { path: p } => raise(py, "DatasetExistsError", message, &[("file", path(&p))]),
            FnavError::NotADataset { path: p, reason } => {
                raise(py, "NotADatasetError", message, &[("file", path(&p)), ("reason", obj(Some(reason)))])
            }
            FnavError::Corrupt(c) => raise(
                py,
                "CorruptDatasetError",
                message,
                &[
                    ("problem", obj(Some(c.problem.as_str().into()))),
                    ("file", path(&c.file)),
                    ("offset", num(c.offset)),
                    ("sample", num(c.sample)),
                    ("frame", num(c.frame)),
                ],
            ),
            FnavError::InvalidOption { option, message: detail } => raise(
                py,
                "OptionError",
                message,
                &[("option", obj(Some(option.into()))), ("detail", obj(Some(detail)))],
            ),
            FnavError::NotFound { what, name, .. } => {
                raise(py, "NotFoundError", message, &[("what", obj(Some(what.into()))), ("name", obj(Some(name)))])
            }
            FnavError::Resource { source, .. } => {
                raise(py, "ResourceError", message, &[("errno", num(source.raw_os_error().map(|e| e as u64)))])
            }
            FnavError::LostSlot { slot, .. } => {
                raise(py, "LostSlotError", message, &[("slot", num(Some(slot as u64)))])
            }
            FnavError::Misuse(_) => raise(py, "UsageError", message, &[]),
            FnavError::EncoderOutput(_) => raise(py, "EncoderOutputError", message, &[]),
            FnavError::Interrupted { .. } => raise(py, "Interrupted", message, &[]),
            FnavError::OutOfRange { what, index, len } => raise(
                py,
                "OutOfRangeError",
                message,
                &[("what", obj(Some(what.into()))), ("index", num(Some(index))), ("len", num(Some(len)))],
            ),
        }
    })
}

/// Forwards progress to a Python object with `stage(name, total)` and `advance(n)`, at most
/// every 100 ms, so worker threads rarely take the GIL; and carries [`run_stoppable`]'s request
/// to stop to the core.
struct PyProgress {
    target: Option<Py<PyAny>>,
    pending: AtomicU64,
    last: Mutex<Instant>,
    stop: AtomicBool,
}

impl PyProgress {
    fn new(target: Option<Py<PyAny>>) -> Self {
        PyProgress {
            target,
            pending: AtomicU64::new(0),
            last: Mutex::new(Instant::now()),
            stop: AtomicBool::new(false),
        }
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

    fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

impl Drop for PyProgress {
    fn drop(&mut self) {
        self.flush();
    }
}

/// How often a call that can be stopped runs Python's signal handlers.
const SIGNAL_POLL: Duration = Duration::from_millis(20);
/// The stack of the thread that does the work: the size of a main thread's.
const WORK_STACK_BYTES: usize = 8 << 20;

/// Runs `work` with the GIL released on a thread of its own, while the calling thread runs
/// Python's signal handlers every [`SIGNAL_POLL`] (Python runs them only in the main thread, and
/// otherwise not before the call returns). An exception a handler raises (`KeyboardInterrupt` on
/// Ctrl-C) asks the work, through `progress`, to stop at its next safe point; the call then raises
/// `fnav_data.errors.Interrupted` (a `KeyboardInterrupt` saying where the work stopped) caused by
/// that exception, or the exception itself if the work had finished.
fn run_stoppable<T: Send>(
    py: Python<'_>,
    progress: &PyProgress,
    work: impl FnOnce() -> fnav_core::Result<T> + Send,
) -> PyResult<T> {
    use std::sync::mpsc::{channel, RecvTimeoutError};
    let mut raised: Option<PyErr> = None;
    let result = py.detach(|| {
        std::thread::scope(|scope| {
            let (done, finished) = channel::<()>();
            let worker = std::thread::Builder::new()
                .name("fnav-call".into())
                .stack_size(WORK_STACK_BYTES)
                .spawn_scoped(scope, move || {
                    let result = work();
                    let _ = done.send(());
                    result
                })
                .map_err(|e| FnavError::Resource { message: "cannot start the call's thread".into(), source: e })?;
            // Disconnected: the work panicked; join passes the panic on.
            while let Err(RecvTimeoutError::Timeout) = finished.recv_timeout(SIGNAL_POLL) {
                if raised.is_none() {
                    if let Err(e) = Python::attach(|py| py.check_signals()) {
                        raised = Some(e);
                        progress.stop.store(true, Ordering::Relaxed);
                    }
                }
            }
            worker.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))
        })
    });
    match (result, raised) {
        (Err(err @ FnavError::Interrupted { .. }), Some(cause)) => {
            let err = to_py(err);
            err.set_cause(py, Some(cause));
            Err(err)
        }
        (Ok(_), Some(cause)) => Err(cause),
        (result, _) => result.map_err(to_py),
    }
}

/// Builds a dataset; returns the manifest as JSON. A signal whose handler raises (Ctrl-C) stops
/// it at a safe point: `Interrupted`, with nothing of the build kept.
#[pyfunction]
#[pyo3(signature = (sources, out, *, workers=fnav_core::build::DEFAULT_WORKERS,
    shard_bytes=fnav_core::build::DEFAULT_SHARD_BYTES, max_history=fnav_core::build::samples::DEFAULT_MAX_HISTORY,
    on_error=OnError::default().as_str(), overwrite=false, part=None, progress=None))]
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
    part: Option<&str>,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    let specs = sources.iter().map(|s| SourceSpec::parse(s)).collect::<Result<Vec<_>, _>>().map_err(to_py)?;
    let mut opts = BuildOptions::new(specs, out);
    opts.workers = workers;
    opts.shard_bytes = shard_bytes;
    opts.max_history = max_history;
    opts.on_error = OnError::parse(on_error).map_err(to_py)?;
    opts.overwrite = overwrite;
    opts.part = part.map(Part::parse).transpose().map_err(to_py)?;
    let progress = PyProgress::new(progress);
    let manifest = run_stoppable(py, &progress, || fnav_core::build::build(&opts, &progress))?;
    Ok(serde_json::to_string(&manifest).expect("manifest serialises"))
}

/// Joins the parts of a partitioned build; returns the merged manifest as JSON. A signal whose
/// handler raises stops it: `Interrupted`, the output removed.
#[pyfunction]
#[pyo3(signature = (parts, out, *, shards=ShardTransfer::CHOICES[0], overwrite=false, progress=None))]
fn merge(
    py: Python<'_>,
    parts: Vec<PathBuf>,
    out: PathBuf,
    shards: &str,
    overwrite: bool,
    progress: Option<Py<PyAny>>,
) -> PyResult<String> {
    let opts = MergeOptions { parts, out, transfer: ShardTransfer::parse(shards).map_err(to_py)?, overwrite };
    let progress = PyProgress::new(progress);
    let manifest = run_stoppable(py, &progress, || fnav_core::build::merge::merge(&opts, &progress))?;
    Ok(serde_json::to_string(&manifest).expect("manifest serialises"))
}

/// Verifies a dataset; returns the report as JSON (its `problems` list is empty when sound).
#[pyfunction]
#[pyo3(signature = (path, *, progress=None))]
fn verify(py: Python<'_>, path: PathBuf, progress: Option<Py<PyAny>>) -> PyResult<String> {
    let progress = PyProgress::new(progress);
    let report = py.detach(|| fnav_core::audit::verify::verify(&path, &progress)).map_err(to_py)?;
    Ok(serde_json::to_string(&report).expect("report serialises"))
}

/// What a dataset holds, as JSON.
#[pyfunction]
fn inspect(py: Python<'_>, path: PathBuf) -> PyResult<String> {
    let inspection = py.detach(|| fnav_core::audit::inspect::inspect(&path)).map_err(to_py)?;
    Ok(serde_json::to_string(&inspection).expect("inspection serialises"))
}

/// Writes the released per-step JSON; returns the record count.
#[pyfunction]
#[pyo3(signature = (path, out, *, progress=None))]
fn export_futurenav_json(py: Python<'_>, path: PathBuf, out: PathBuf, progress: Option<Py<PyAny>>) -> PyResult<u64> {
    let progress = PyProgress::new(progress);
    py.detach(|| fnav_core::store::futurenav_json::export_futurenav_json(&path, &out, &progress)).map_err(to_py)
}

/// The checksum the core records for every stored record (frames, records, index records,
/// feature rows), for tools that write or check them.
#[pyfunction]
fn record_checksum(data: &[u8]) -> u32 {
    fnav_core::store::checksum::of(data)
}

/// The frames a sample at step `t` shows (the released history rule, the current frame last):
/// the build's sample rule (`fnav_core::build::samples`), for agents that build prompts step by step.
#[pyfunction]
#[pyo3(signature = (t, max_history=fnav_core::build::samples::DEFAULT_MAX_HISTORY))]
fn history_frames(t: usize, max_history: usize) -> Vec<u32> {
    fnav_core::build::samples::history_frames(t, max_history)
}

/// A built dataset: O(1) access to samples, episodes and frames through the mapped index.
#[pyclass(module = "fnav_data._core", frozen)]
struct Dataset {
    inner: CoreDataset,
}

fn sample_dict<'py>(py: Python<'py>, i: u64, sample: Sample, json: Option<&[u8]>) -> PyResult<Bound<'py, PyDict>> {
    let Sample { entry, history } = sample;
    let d = PyDict::new(py);
    d.set_item("index", i)?;
    d.set_item("episode", entry.episode)?;
    d.set_item("step", entry.step)?;
    d.set_item("action", entry.action)?;
    d.set_item("prev_action", entry.prev_action)?;
    d.set_item("frame_ids", history)?;
    d.set_item("next_frame_id", (entry.next_frame != NO_FRAME).then_some(entry.next_frame))?;
    d.set_item("shard", entry.shard)?;
    if let Some(json) = json {
        d.set_item("json", PyBytes::new(py, json))?;
    }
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

    /// Index fields of sample `i`, with `record` its stored JSON record (`json`, bytes) and with
    /// `frames` the encoded bytes of its frames (`frames`, in `frame_ids` order). Everything read
    /// is checked against its checksum; a failure names the sample (and the frame). A loader that
    /// needs no record leaves it unread: on large sets the records are most of the shard bytes.
    #[pyo3(signature = (i, *, frames=false, record=true))]
    fn sample<'py>(&self, py: Python<'py>, i: u64, frames: bool, record: bool) -> PyResult<Bound<'py, PyDict>> {
        let sample = self.inner.sample(i).map_err(to_py)?;
        let json = if record { Some(self.inner.sample_json(i, &sample.entry).map_err(to_py)?) } else { None };
        let images = if frames { Some(self.inner.sample_frames(i, &sample.history).map_err(to_py)?) } else { None };
        let d = sample_dict(py, i, sample, json)?;
        if let Some(images) = images {
            d.set_item("frames", PyList::new(py, images.into_iter().map(|b| PyBytes::new(py, b)))?)?;
        }
        Ok(d)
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

    /// Columns of the sample table: name → (little-endian bytes, numpy dtype string).
    fn sample_columns<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let n = self.inner.num_samples();
        let mut cols: [Vec<u8>; 7] = Default::default();
        for i in 0..n {
            let s = self.inner.sample(i).map_err(to_py)?.entry;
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

/// The facts and defaults the core owns; the Python modules, the CLI and the stubs take them
/// from here (one place each).
fn add_constants(m: &Bound<'_, PyModule>) -> PyResult<()> {
    use fnav_core::build::{self, samples};
    use fnav_core::features::{cache, stats};
    use fnav_core::{episode, pixels, readers};
    m.add("ACTION_NAMES", PyTuple::new(m.py(), episode::ACTION_NAMES)?)?;
    m.add("STOP", episode::STOP)?;
    m.add("MOVE_FORWARD", episode::MOVE_FORWARD)?;
    m.add("TURN_LEFT", episode::TURN_LEFT)?;
    m.add("TURN_RIGHT", episode::TURN_RIGHT)?;
    m.add("NO_PREVIOUS_ACTION", episode::NO_PREVIOUS_ACTION)?;
    m.add("FORWARD_STEP_M", episode::FORWARD_STEP_M)?;
    m.add("TURN_ANGLE_DEG", episode::TURN_ANGLE_DEG)?;
    m.add("DEFAULT_PROMPT", samples::DEFAULT_PROMPT)?;
    m.add("DEFAULT_MAX_HISTORY", samples::DEFAULT_MAX_HISTORY)?;
    m.add("DEFAULT_SHARD_BYTES", build::DEFAULT_SHARD_BYTES)?;
    m.add("DEFAULT_WORKERS", build::DEFAULT_WORKERS)?;
    m.add("DEFAULT_ON_ERROR", OnError::default().as_str())?;
    m.add("ON_ERROR_CHOICES", PyTuple::new(m.py(), OnError::CHOICES)?)?;
    m.add("SHARD_TRANSFER_CHOICES", PyTuple::new(m.py(), ShardTransfer::CHOICES)?)?;
    m.add("DEFAULT_RXR_LANGUAGES", readers::vlnce::DEFAULT_LANGUAGES)?;
    m.add("DEFAULT_BLOCK_FRAMES", cache::DEFAULT_BLOCK_FRAMES)?;
    m.add("DEFAULT_POOL_THREADS", cache::DEFAULT_THREADS)?;
    m.add("POOLINGS", PyTuple::new(m.py(), cache::POOLINGS)?)?;
    m.add("DEFAULT_STATS_EPS", stats::DEFAULT_EPS)?;
    m.add("DEFAULT_STATS_THREADS", stats::DEFAULT_THREADS)?;
    m.add("PATCH_SIZE", pixels::PATCH_SIZE)?;
    m.add("TEMPORAL_PATCH_SIZE", pixels::TEMPORAL_PATCH_SIZE)?;
    m.add("MERGE_SIZE", pixels::MERGE_SIZE)?;
    m.add("QWEN3_VL_MIN_PIXELS", pixels::QWEN3_VL_MIN_PIXELS)?;
    m.add("QWEN3_VL_MAX_PIXELS", pixels::QWEN3_VL_MAX_PIXELS)?;
    m.add("IMAGE_MEAN", PyTuple::new(m.py(), pixels::IMAGE_MEAN)?)?;
    m.add("IMAGE_STD", PyTuple::new(m.py(), pixels::IMAGE_STD)?)?;
    m.add("DEFAULT_QWEN_SOURCE", pixels::DEFAULT_QWEN_SOURCE)?;
    m.add("VGGT_WIDTH", pixels::VGGT_WIDTH)?;
    m.add("VGGT_MULTIPLE", pixels::VGGT_MULTIPLE)?;
    m.add("FRAME_GEOMETRY_COLUMNS", PyTuple::new(m.py(), pixels::FRAME_GEOMETRY_COLUMNS)?)?;
    m.add("RESAMPLE_PRECISION_BITS", pixels::PRECISION_BITS)?;
    Ok(())
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    add_constants(m)?;
    m.add_function(wrap_pyfunction!(build_shards, m)?)?;
    m.add_function(wrap_pyfunction!(merge, m)?)?;
    m.add_function(wrap_pyfunction!(verify, m)?)?;
    m.add_function(wrap_pyfunction!(inspect, m)?)?;
    m.add_function(wrap_pyfunction!(export_futurenav_json, m)?)?;
    m.add_function(wrap_pyfunction!(record_checksum, m)?)?;
    m.add_function(wrap_pyfunction!(history_frames, m)?)?;
    m.add_class::<Dataset>()?;
    features::register(m)?;
    pixels::register(m)?;
    sampler::register(m)?;
    Ok(())
}
