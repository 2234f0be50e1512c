"""Type stubs of the compiled kernels (rust/src/bindings).

Arrays are float32 unless stated; stacks are (F, H, W, 3) C-contiguous.
"""

from typing import Any

import numpy as np

__version__: str

# --- separation ---
def separate_stack(
    stack: np.ndarray,
    illuminant: np.ndarray,
    mask: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
    *,
    noise_floor: float = 0.0,
    min_angle_deg: float = 3.0,
    min_valid: int = 3,
    max_residual: float = 0.02,
    seed_fraction: float = 0.2,
    window_sigmas: float = 2.0,
    saturation_level: float = ...,
    want_diffuse: bool = True,
    want_specular: bool = True,
    diffuse_out: np.ndarray | None = None,
    specular_out: np.ndarray | None = None,
    per_frame_kd: str = "tinted",
) -> dict[str, np.ndarray | None]:
    """Per-pixel goniochromatic separation (Sec 3.2-3.4) of a (F, H, W, 3) float32 stack.

    illuminant: (3,) or (F, 3) float32, finite positive. mask: (H, W) bool;
    saturated: (F, H, W) bool. Returns diffuse, specular ((F, H, W, 3) or None), kd
    (H, W, 3) unit sum, confidence, angle_rad, residual (H, W) float32, flags (H, W)
    uint8, valid_count (H, W) uint32. diffuse_out / specular_out: float32 (F, H, W, 3)
    C-contiguous writable arrays written in place and returned as diffuse / specular.
    per_frame_kd: model of an (F, 3) illuminant, "tinted" (the light's colour tints the
    body too: K_D,f = K_D * E_f, the 8-lane estimator) or "fixed" (K_D the same in every
    frame: the scalar 3-D estimator). ValueError on bad input.
    """

def separation_flag_bits() -> dict[str, int]:
    """Flag bits of separate_stack: MASKED, FEW_SAMPLES, DARK, SATURATED, UNSEPARATED, HIGH_RESIDUAL."""

def specular_frame(
    no_sky: np.ndarray, diffuse: np.ndarray, mask: np.ndarray, separated: bool
) -> tuple[np.ndarray, np.ndarray]:
    """One frame's specular component (H, W, 3) float32 and specular energy (H, W) float32.

    ``d = no_sky - nan_to_num(diffuse)``; energy ``(d0 + d1) + d2`` with NaN as 0 (as
    ``numpy.nansum(d, axis=-1)`` in float32); the component is ``d`` in ``mask`` (0 when
    ``separated`` is false) and NaN outside. ``no_sky``, ``diffuse`` (H, W, 3) float32,
    ``mask`` (H, W) bool, C-contiguous.
    """

# --- illuminant ---
def estimate_illuminant_lines(
    stack: np.ndarray,
    mask: np.ndarray | None = None,
    saturated: np.ndarray | None = None,
    *,
    noise_floor: float = 0.0,
    saturation_level: float = ...,
    min_samples: int = 6,
    min_extent: float = 0.02,
    max_thickness_ratio: float = 0.1,
    min_line_angle_deg: float = 10.0,
    distance_floor: float = 0.001,
    max_lines: int = 20000,
    iterations: int = 2000,
    min_inliers: int = 6,
    seed: int = ...,
) -> dict[str, object]:
    """Illuminant rg chromaticity from per-pixel chromaticity lines (Sec 3.3.2), RANSAC.

    Returns chromaticity (2,), covariance (2, 2), candidates, rms_distance,
    line_pixel (N,) int64, line_centroid (N, 2), line_direction (N, 2).
    RuntimeError when the scene allows no estimate, ValueError on bad input.
    """

# --- normals ---
def thesis_normals_core(
    intensity: np.ndarray,
    sun_cam: np.ndarray,
    irradiance: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    view: np.ndarray | None = None,
    kd_scalar: float | None = None,
    kd_map: np.ndarray | None = None,
    materials: np.ndarray | None = None,
    window_deg: float = 30.0,
    min_lit: int = 3,
    lit_threshold: float | None = None,
    kd_quantiles: tuple[float, float] = (0.97, 0.995),
) -> dict[str, Any]:
    """Thesis Sec 6.5 peak normals. intensity (F, H, W) float32, sun_cam (F, 3) float64
    unit, irradiance (F,) float64, mask (H, W) bool, valid (F, H, W) bool, view (H, W, 3)
    float32 rays into the scene, kd_map (H, W) float32, materials (H, W) int32 labels
    (K_D^sun per label, -1 = none). Returns "n1", "n2" (H, W, 3), "peak_intensity",
    "phi_deg" (H, W), "peak_sun" (H, W, 3), "flags" (H, W) uint16, "kd_sun", "kd_labels"
    (list), "evidence" (H, W) float32, "evidence_sigma", "pole" (3 floats), "path_offset_deg", "path_spread_deg", "path_condition".
    ValueError on bad input, RuntimeError when no pixel has an interior peak."""

def fit_normals_core(
    intensity: np.ndarray,
    sun_cam: np.ndarray,
    irradiance: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    view: np.ndarray | None = None,
    ambient: np.ndarray | None = None,
    sky_ratio: np.ndarray | None = None,
    up_cam: np.ndarray | None = None,
    ground_albedo: float = 0.0,
    albedo_prior_scalar: float | None = None,
    albedo_prior_map: np.ndarray | None = None,
    estimate_irradiance: bool = True,
    noise_sigma: float | None = None,
    min_lit: int = 3,
    max_iter: int = 20,
    ambiguity_chi2: float = 9.0,
    mirror_min_direct: int = 0,
    max_uncertainty_deg: float = 10.0,
    nan_uncertainty_deg: float = 45.0,
    cast_sigmas: float = 4.0,
    cast_fraction: float = 0.25,
    cast_grow_sigmas: float = 2.5,
    cast_dark_sigmas: float = 3.0,
    bright_sigmas: float = 6.0,
    irradiance_iters: int = 15,
    irradiance_sample: int = 30000,
    kd_quantiles: tuple[float, float] = (0.97, 0.995),
    min_condition: float = 0.02,
    model_error: float = 0.005,
) -> dict[str, Any]:
    """Robust per-pixel normals with joint per-frame irradiance. intensity (F, H, W) or
    (F, H, W, C) float32; ambient (H, W[, C]) or (F, H, W[, C]) float32; sky_ratio (F,)
    and up_cam (3,) float64. Returns "normals", "n1", "n2" (H, W, 3), "albedo" (H, W[, C]),
    "uncertainty_deg", "residual_rms", "confidence" (H, W) float32, "weak_axis" (H, W, 3) and
    "strong_uncertainty_deg" (H, W) float32 (NaN where two-fold or unknown), "lit_count" uint16,
    "ambiguous" bool, "flags" uint16 (H, W), "irradiance" (F,) float64,
    "irradiance_estimated", "irradiance_rounds", "noise_sigma", "albedo_prior", "pole",
    "path_offset_deg", "path_spread_deg", "path_condition"."""

def broad_highlight_counts_core(
    luminance: np.ndarray,  # (F, H, W) float32, 0 at invalid samples
    valid: np.ndarray,  # (F, H, W) bool
    diffuse: np.ndarray,  # (F, rows, W, 3) float32 for image rows `rows` (NaN read as 0)
    *,
    rows: tuple[int, int] | None = None,  # default all
    bright_share: float = 0.2,  # bright: above this share of the pixel's peak luminance
    specular_level: float = 0.1,  # specular: lum - lum(diffuse) above this times |lum|
) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel (rows, W) int32: valid bright frames and those of them with a separated
    specular above the level (the broad-highlight detection)."""

def pool_weak_component_core(
    normals: np.ndarray,  # (H, W, 3) float32
    weak_axis: np.ndarray,  # (H, W, 3) float32
    weak_sd_deg: np.ndarray,  # (H, W) float32
    strong_sd_deg: np.ndarray,  # (H, W) float32
    active: np.ndarray,  # (H, W) bool
    *,
    radius: int = 3,
    strong_sigmas: float = 3.0,
    strong_slope_deg: float = 1.5,
    weak_sigmas: float = 2.0,
    prior_deg: float = 0.5,
    consistency_sigmas: float = 3.0,
    min_neighbours: int = 6,
    max_angle_deg: float = 30.0,
    quadratic: bool = False,
) -> dict[str, Any]:
    """The weak normal component pooled over agreeing neighbours (see
    `solargonio.normals.pool_weak_component`). Returns "normals" (H, W, 3), "weak_sd_deg",
    "prior_share" (H, W) float32 and "neighbours" (H, W) uint16."""

def broad_lobe_normals_core(
    luminance: np.ndarray,
    valid: np.ndarray,
    normals: np.ndarray,
    albedo: np.ndarray,
    irradiance: np.ndarray,
    sun_cam: np.ndarray,
    view: np.ndarray | None,
    noise_sigma: float,
    sigmas: list[float],
    iterations: int,
) -> np.ndarray:
    """Broad-highlight normal refit with EQ27's lobe (robust LM per lobe width [rad], the
    lowest Huber cost wins). luminance (N, F) float32, valid (N, F) bool, normals (N, 3),
    albedo (N,), irradiance (F,), sun_cam (F, 3), view (N, 3) unit vectors toward the camera
    or None for (0, 0, -1), all float64. Returns (N, 3) float32 unit normals (the input's
    where the refit fails)."""

# --- ambiguity ---
def resolve_ambiguity_core(
    n1: np.ndarray,
    n2: np.ndarray,
    mask: np.ndarray | None = None,
    ambiguous: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    evidence: np.ndarray | None = None,
    tau_deg: float = 10.0,
    min_region: int = 20,
    margin_tol: float = 0.1,
    max_slope_deg: float = 80.0,
    refine: bool = True,
    tile: int = 16,
    icm_sweeps: int = 10,
    band_fraction: float = 0.1,
    strong_margin: float = 0.5,
    evidence_min: float = 9.0,
    min_significance: float = 3.0,
) -> dict[str, Any]:
    """Integrability choice between candidate normal sets (EQ51-53). n1, n2, normals
    (H, W, 3) float32; mask, ambiguous (H, W) bool; evidence (H, W) float32. Returns
    "normals" (H, W, 3), "choice" int8, "regions" int32, "flags" uint8 (H, W), per-region
    float64 arrays "region_pixels", "region_cells", "region_e1", "region_e2",
    "region_choice", "region_margin", "region_significance", "region_undecided", "region_small",
    "region_evidence", "region_by_evidence", and "tau_used_deg", "refined_pixels",
    "flipped_tiles"."""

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
    cycle: str = "W",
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

def mesh_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float32 of float64 (V, 3) vertices and uint32
    (T, 3) faces (right-hand rule); zero for vertices without a face."""

# --- indoor ---
# Per-pixel fits of EQ39/EQ40 (rust/src/indoor.rs). Inputs are frame-major
# (F, N): N pixels, F frames; theta = light angles [rad]. Every function returns
# a dict of (N,) arrays: angle, angle_std [rad], a1, a1_std, a2, a2_std [rad],
# b1, b1_std, b2, b2_std [rad], b3, b3_std [rad^2], ks, ks_std, sigma_alpha,
# sigma_alpha_std [rad] (float64, NaN unknown), n_diffuse, n_specular (uint32),
# flags (uint16, INDOOR_FLAG_*), material (uint8, INDOOR_MATERIAL_*), leak (float64).

def indoor_fit_separated(
    theta: np.ndarray,  # (F,) float64 [rad]
    diffuse: np.ndarray,  # (F, N) float32 separated diffuse magnitude
    specular: np.ndarray,  # (F, N) float32 separated specular magnitude
    valid: np.ndarray,  # (F, N) bool usable samples
    saturated: np.ndarray,  # (F, N) bool (only sets INDOOR_FLAG_SATURATED)
    *,
    view_angles: np.ndarray
    | None = None,  # (N,) float64 in-plane view angle [rad]; None = orthographic
    sigma_e: float = 0.0,  # extended source width [rad]
    noise_floor: float = 1e-4,
    detect_sigma: float = 5.0,
    terminator_margin: float = 0.0873,  # [rad]
    max_iter: int = 100,
    ks_gain_power: float = 2.0,
) -> dict[str, np.ndarray]: ...
def indoor_fit_joint(
    theta: np.ndarray,  # (F,) float64 [rad]
    intensity: np.ndarray,  # (F, N) float32 unseparated intensity
    valid: np.ndarray,  # (F, N) bool
    saturated: np.ndarray,  # (F, N) bool
    *,
    view_angles: np.ndarray | None = None,  # (N,) float64 [rad]; None = orthographic
    sigma_e: float = 0.0,
    noise_floor: float = 1e-4,
    detect_sigma: float = 5.0,
    terminator_margin: float = 0.0873,
    max_iter: int = 100,
    ks_gain_power: float = 2.0,
    multistart: bool = True,  # False: only the naive start (brightest frame = highlight)
) -> dict[str, np.ndarray]: ...

INDOOR_FLAG_NO_DATA: int
INDOOR_FLAG_DARK: int
INDOOR_FLAG_DIFFUSE_ABSENT: int
INDOOR_FLAG_SPECULAR_ABSENT: int
INDOOR_FLAG_SPECULAR_OUT_OF_RANGE: int
INDOOR_FLAG_SATURATED: int
INDOOR_FLAG_INCONSISTENT: int
INDOOR_FLAG_ROUGHNESS_UNRESOLVED: int
INDOOR_FLAG_FIT_FAILED: int
INDOOR_MATERIAL_UNKNOWN: int
INDOOR_MATERIAL_DIELECTRIC: int
INDOOR_MATERIAL_MATTE: int
INDOOR_MATERIAL_METAL: int

# --- albedo ---
def fit_in_plane_core(
    intensity: np.ndarray,
    sun_cam: np.ndarray,
    irradiance: np.ndarray,
    sky_profile: np.ndarray,
    pole: np.ndarray,
    mask: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    bounce_profile: np.ndarray | None = None,
    bounce: np.ndarray | None = None,
    noise_sigma: float = 0.0,
    min_lit: int = 4,
    cast_sigmas: float = 4.0,
    cast_fraction: float = 0.25,
    bright_sigmas: float = 6.0,
    bright_fraction: float = 0.1,
    max_iterations: int = 15,
) -> dict[str, Any]:
    """Per pixel y_f = E_f max(0, m.s_f) + c g_f (- b h_f) with m in the path plane (pole).
    intensity (F, H, W) float32; sun_cam (F, 3), irradiance, sky_profile, bounce_profile (F,),
    pole (3,) float64; mask (H, W), valid (F, H, W) bool; bounce (H, W) float32. Returns "m"
    (H, W, 3), "sky", "rms" (H, W) float32, "cov" (H, W, 6) float32, "lit", "sky_samples",
    "flags" (H, W) uint16, "states" (F, H, W) uint8, "e1", "e2" (lists). ValueError on bad
    input."""

# --- sky ---
def sky_subtract(
    frames: np.ndarray,  # (F, H, W, 3) float32, C-contiguous, modified in place
    sky: dict,  # profile (F, 3), term (H, W, 3) float32; optional normal model: coeffs
    # (F, K, 3) float32, order int, normals (H, W, 3), albedo (H, W, 3), scale (H, W) | None,
    # use_model (H, W) bool
    *,
    previous: dict | None = None,  # the same for a first round: bound as a residual
    extra: np.ndarray | None = None,  # (F, H, W, 3) float32, gets the same term subtracted
    noise_sigma: float = 0.0,
) -> None:
    """Subtract a sky term frame by frame in place: bounded to [0, max(I + 3 sigma, 0)], or
    with ``previous`` to [-S1 - 3 sigma, max(I, 0) + 3 sigma]. ValueError on bad shapes."""

def sky_own_scale(
    frames: np.ndarray,  # (F, H, W, 3) float32
    obs: np.ndarray,  # (F, H, W) bool shadow samples to use
    normals: np.ndarray,  # (H, W, 3) float32
    albedo: np.ndarray,  # (H, W, 3) float32
    coeffs: np.ndarray,  # (F, K, 3) float32
    order: int,
    min_frames: int,
) -> np.ndarray:
    """(H, W) float64 per-pixel multiplier of the normal-dependent sky in [0, 3] (one robust
    pass at 3 sigma); NaN where fewer than ``min_frames`` samples."""

def sky_fit_normal_model(
    colour: np.ndarray,  # (N, 3) float64 shadow samples' colours
    albedo: np.ndarray,  # (N, 3) float64 their pixels' albedo (times the scale)
    normals: np.ndarray,  # (N, 3) float64 their pixels' unit normals
    frame: np.ndarray,  # (N,) int64 frame of each sample, non-decreasing
    profile: np.ndarray,  # (F, 3) float64 day profile of the sky
    order: int,
    ridge: float,
) -> tuple[np.ndarray, float]:
    """(F, K, 3) float64 coefficients of the normal-dependent sky and the robust residual RMS
    (see solargonio.sky.fit_normal_sky_model). ValueError on bad shapes or unsorted frames."""

def sky_shadow_frames(
    normals: np.ndarray,  # (H, W, 3) float32
    sun: np.ndarray,  # (F, 3) float32
    consider: np.ndarray,  # (H, W) bool
    margin_sin: np.ndarray,  # (H, W) float32 sine of the attached margin
    irradiance: np.ndarray,  # (F,) float32
    *,
    frames: np.ndarray | None = None,  # (F, H, W, 3) float32
    albedo: np.ndarray | None = None,  # (H, W) float32 luminance albedo
    sky_luminance: np.ndarray | None = None,  # (F, H, W) float32
    sky_u: np.ndarray | None = None,  # (F, J) float32 ...
    sky_v: np.ndarray | None = None,  # ... times (H, W, J) float32
    saturated: np.ndarray | None = None,  # (F, H, W) bool
    noise: float = 0.0,
    max_over_sky: float = 3.0,
    cast_ratio: float = 0.3,
    min_lit_cos: float = 0.2,
) -> np.ndarray:
    """(F, H, W) bool attached/cast shadow frames (see solargonio.sky.shadow_frames)."""

def sky_horizontal_mad(luminance: np.ndarray, mask: np.ndarray) -> float | None:
    """Median absolute deviation (float32, as numpy.median) of the horizontal neighbour
    differences of (K, H, W) float32 luminance images where the (H, W) bool mask holds at both
    pixels, the finite ones; None when there is none."""

def sky_time_stats(frames: np.ndarray, quantiles: list[float]) -> dict[str, np.ndarray]:
    """Per-pixel luminance over time of (F, H, W, 3) float32: peak, mean (H, W) float32 and
    quantiles (H, W, Q) float32 (linear interpolation, as numpy.quantile)."""

def sky_lit_colour_sums(
    frames: np.ndarray,  # (F, H, W, 3) float32 (NaN counts as 0)
    valid: np.ndarray,  # (F, H, W) bool
    normals: np.ndarray,  # (H, W, 3) float32 (NaN: never lit)
    sun: np.ndarray,  # (F, 3) float32
    min_cos: float = 0.3,
) -> dict[str, np.ndarray]:
    """lit_sum (H, W, 3) over valid frames with n.s > min_cos, all_sum (H, W, 3) over valid
    frames (float32), lit_count (H, W) int32."""

def sky_own_colour_sums(
    frames: np.ndarray,  # (F, H, W, 3) float32, C-contiguous
    shadow: np.ndarray,  # (F, H, W) bool: each pixel's own shadow frames
    mask: np.ndarray,  # (H, W) bool: pixels that take part
    first: dict,  # the first sky round (as for sky_subtract)
    second: dict,  # the residual sky round
    *,
    saturated: np.ndarray | None = None,  # (F, H, W) bool: never used
    residual_sigma: float | None = None,  # apply the residual round on the fly (its sigma)
    min_frames: int = 3,
    bounds: tuple[float, float] = (-0.5, 1.0),
) -> tuple[np.ndarray, int, float, float]:
    """Per-pixel sky colour scale (H, W, 3) float64 (NaN where fewer than ``min_frames``
    shadow samples), the number of such pixels and the held-out sums of squares without
    (e0) and with (e1) the correction. ValueError on bad shapes."""

def sky_apply_rounds(
    frames: np.ndarray,  # (F, H, W, 3) float32, C-contiguous, modified in place
    first: dict,
    second: dict,
    *,
    rows: tuple[int, int] | None = None,  # image rows to apply to (default all)
    extra: np.ndarray | None = None,  # (F, rows, W, 3) float32, gets the same subtracted
    residual_sigma: float | None = None,  # apply the residual round (second bounded by first)
    scale: np.ndarray | None = None,  # (H, W, 3) float32 colour scale ...
    apply: np.ndarray | None = None,  # ... (H, W) bool at these pixels
    floor: float = 0.0,  # lowest value a corrected sample may reach (where it was above)
) -> np.ndarray:
    """Residual round and colour correction ``scale (first + second)`` in place; returns the
    correction summed over frames, (rows, W, 3) float64."""
