//! Numeric kernels of solargonio.
//!
//! Every kernel is a plain Rust module that takes slices and returns Rust
//! types; none of them reads files, parses configuration or prints. The only
//! module that knows about Python is `bindings`, compiled with the `python`
//! feature (maturin enables it), so `cargo test` runs without libpython.
//!
//! Section and equation numbers (EQn) refer to Y. Sato, *Object Shape and
//! Reflectance Modeling from Color Image Sequence*, CMU-RI, 1997.

pub mod error;

/// In-plane shading and per-pixel sky offset on a near-great-circle path (equinox).
pub mod albedo;
/// Two-fold normal ambiguity resolved by integrability (EQ51-53).
pub mod ambiguity;
/// Illuminant colour from chromaticity lines (Sec 3.3.2).
pub mod illuminant;
/// Indoor rig: per-pixel Torrance-Sparrow fits (EQ39, EQ40).
pub mod indoor;
/// Height from normals (Horn-Brooks relaxation and accelerated solvers).
pub mod integrate;
/// Grid and adaptive (Delaunay) meshes from height maps.
pub mod mesh;
/// Outdoor normals from the sun's path (Sec 6.5 and beyond).
pub mod normals;
/// Goniochromatic space analysis: diffuse/specular separation (Sec 3.2-3.4).
pub mod separation;
/// Outdoor sky stage: per-pixel sky terms, shadow frames, time statistics (Sec 6.3).
pub mod sky;

#[cfg(feature = "python")]
mod bindings;

pub use error::KernelError;
