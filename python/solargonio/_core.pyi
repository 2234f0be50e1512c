"""Type stubs of the compiled kernels (rust/src/bindings).

Arrays are float32 unless stated; stacks are (F, H, W, 3) C-contiguous.
"""

from typing import Any

import numpy as np

__version__: str

# --- separation ---

# --- illuminant ---

# --- normals ---

# --- ambiguity ---

# --- integrate ---
def integrate_normals(
    normals: np.ndarray,
    mask: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    pinhole: tuple[float, float, float, float] | None = None,
    method: str = "pcg",
    tol: float = 1e-6,
    max_iterations: int = 1000,
    max_slope_deg: float = 85.0,
    robust_rounds: int = 0,
    reference_depth: float = 1.0,
) -> dict[str, Any]:
    """Integrate (H, W, 3) float32 normals (OpenCV frame, n_z < 0 facing the camera).

    mask (H, W) bool, weights (H, W) float32, pinhole (fx, fy, cx, cy) [pixels] or None
    (orthographic). method "pcg" | "multigrid" | "relaxation". Returns a dict with
    "height" (H, W) float32 (toward the camera, per-component mean zero, NaN unknown),
    "depth" (H, W) float32 or None (pinhole), "components" (H, W) int32, "flags" (H, W)
    uint8, "component_sizes" (n,) int64, "n_components", "iterations", "residual_rms",
    "relative_residual", "converged". Raises ValueError on bad input, RuntimeError when
    no height can be integrated.
    """

# --- mesh ---
def grid_mesh_pixels(height: np.ndarray, mask: np.ndarray | None = None) -> dict[str, Any]:
    """Grid mesh of an (H, W) float32 height map on pixel centres.

    Returns "vertex_pixels" (V,) uint32 flat pixel indices (row * W + col), "faces" (T, 3)
    uint32 (clockwise in image coordinates = counter-clockwise seen from the camera),
    "max_error" (0.0) and "covered_pixels". RuntimeError if nothing can be meshed.
    """

def adaptive_mesh_pixels(
    height: np.ndarray, mask: np.ndarray | None = None, max_error: float = 0.5
) -> dict[str, Any]:
    """Constrained Delaunay mesh of the grid region refined until |height - mesh| <= max_error
    at every covered valid pixel; same dict as `grid_mesh_pixels`, "max_error" the largest
    error left."""

# --- indoor ---
