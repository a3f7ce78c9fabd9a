//! Bindings of the keyed permutation behind the elastic sampler. Registered from lib.rs.
//!
//! `Permutation(n, seed, epoch, block_size=1, shuffle=True)` holds only the key (O(1) memory);
//! lookups of many positions run with the GIL released.

use fnav_core::loader::permutation::BlockPermutation;
use pyo3::prelude::*;

use crate::to_py;

/// `Permutation`'s constructor arguments, for pickling.
type Args = (u64, u64, u64, u64, bool);

/// Calls with more positions than this release the GIL.
const DETACH_ABOVE: usize = 4096;

/// The permutation of `0..n` for `(seed, epoch)`: blocks of `block_size` consecutive indices
/// are shuffled, the order inside a block is kept (`block_size=1`: every index is shuffled).
/// With `shuffle=False` it is the identity. A pure function of its arguments.
#[pyclass(module = "fnav_data._core", frozen, name = "Permutation")]
pub struct PyPermutation {
    inner: BlockPermutation,
    args: Args,
}

#[pymethods]
impl PyPermutation {
    #[new]
    #[pyo3(signature = (n, seed, epoch, *, block_size=1, shuffle=true))]
    fn new(n: u64, seed: u64, epoch: u64, block_size: u64, shuffle: bool) -> PyResult<Self> {
        let inner = BlockPermutation::new(n, seed, epoch, block_size, shuffle).map_err(to_py)?;
        Ok(PyPermutation { inner, args: (n, seed, epoch, block_size, shuffle) })
    }

    fn __len__(&self) -> usize {
        self.inner.len() as usize
    }

    /// The index at position `p` (`0 <= p < n`).
    fn __getitem__(&self, p: u64) -> PyResult<u64> {
        self.inner.get(p).map_err(to_py)
    }

    /// The indices at `positions` (each `< n`).
    fn take(&self, py: Python<'_>, positions: Vec<u64>) -> PyResult<Vec<u64>> {
        let run = || positions.iter().map(|&p| self.inner.get(p)).collect::<fnav_core::Result<Vec<u64>>>();
        if positions.len() > DETACH_ABOVE { py.detach(run) } else { run() }.map_err(to_py)
    }

    /// The indices at positions `(start + j * step) mod n` for `j < count`: one rank's slice
    /// of an epoch, wrapping around at `n` (padding).
    fn progression(&self, py: Python<'_>, start: u64, step: u64, count: usize) -> PyResult<Vec<u64>> {
        let run = || {
            let mut out = vec![0u64; count];
            self.inner.fill_progression(start, step, &mut out).map(|()| out)
        };
        if count > DETACH_ABOVE { py.detach(run) } else { run() }.map_err(to_py)
    }

    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, Args)> {
        let (n, seed, epoch, block, shuffle) = slf.get().args;
        let ctor = slf.py().import("fnav_data._core")?.getattr("_permutation")?;
        Ok((ctor, (n, seed, epoch, block, shuffle)))
    }

    fn __repr__(&self) -> String {
        let (n, seed, epoch, block, shuffle) = self.args;
        format!(
            "Permutation(n={n}, seed={seed}, epoch={epoch}, block_size={block}, shuffle={})",
            if shuffle { "True" } else { "False" }
        )
    }
}

/// Positional constructor used by pickling.
#[pyfunction]
fn _permutation(n: u64, seed: u64, epoch: u64, block_size: u64, shuffle: bool) -> PyResult<PyPermutation> {
    PyPermutation::new(n, seed, epoch, block_size, shuffle)
}

/// The indices at `positions` of the permutation of `0..n` for `(seed, epoch)`.
#[pyfunction]
#[pyo3(signature = (seed, epoch, n, positions, *, block_size=1))]
fn permute(py: Python<'_>, seed: u64, epoch: u64, n: u64, positions: Vec<u64>, block_size: u64) -> PyResult<Vec<u64>> {
    PyPermutation::new(n, seed, epoch, block_size, true)?.take(py, positions)
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPermutation>()?;
    m.add_function(wrap_pyfunction!(_permutation, m)?)?;
    m.add_function(wrap_pyfunction!(permute, m)?)?;
    Ok(())
}
