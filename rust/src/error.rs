//! The one error type kernels return; the bindings map it to Python exceptions.

use std::fmt;

/// An error a kernel reports about its inputs. The message names the
/// argument and says what was expected, so it can be shown to a user as is.
#[derive(Debug, Clone, PartialEq)]
pub enum KernelError {
    /// An argument has the wrong shape, length or value.
    InvalidInput(String),
    /// The data do not allow an answer (e.g. too few valid samples).
    Degenerate(String),
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            KernelError::InvalidInput(msg) | KernelError::Degenerate(msg) => f.write_str(msg),
        }
    }
}

impl std::error::Error for KernelError {}

/// Result type of the kernels.
pub type KernelResult<T> = Result<T, KernelError>;
