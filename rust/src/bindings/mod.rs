//! PyO3 bindings: the only place that converts numpy arrays to slices,
//! releases the GIL around kernel calls and maps `KernelError` to Python
//! exceptions. One file per kernel family, each with a `register` function.

use pyo3::prelude::*;

mod albedo;
mod ambiguity;
mod illuminant;
mod indoor;
mod integrate;
mod mesh;
mod normals;
mod separation;
mod sky;

pub(crate) mod common;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    separation::register(m)?;
    illuminant::register(m)?;
    normals::register(m)?;
    ambiguity::register(m)?;
    integrate::register(m)?;
    mesh::register(m)?;
    indoor::register(m)?;
    albedo::register(m)?;
    sky::register(m)?;
    Ok(())
}
