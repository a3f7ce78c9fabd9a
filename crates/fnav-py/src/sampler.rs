//! Bindings of the keyed permutation behind the elastic sampler. Registered from lib.rs.

use pyo3::prelude::*;

pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
