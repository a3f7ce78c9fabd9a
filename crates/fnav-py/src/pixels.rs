//! Bindings of the native image batch path (fnav_core::pixels). Registered from lib.rs.

use pyo3::prelude::*;

pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
