"""Surface normals from a diffuse image sequence under the moving sun (thesis Sec 6.5 and beyond).

Two estimators, both Rust kernels parallel over pixels:

* `thesis_normals`: the thesis's method (Sec 6.5, EQ50). Per pixel a quadratic
  fitted to the intensity over the sun's path near its temporal peak gives the
  peak sun direction ``s*`` and intensity ``I*``; the normal lies on the great
  circle through ``s*`` perpendicular to the path, at ``phi = acos(I*/K_D^sun)``
  from ``s*``. Two candidates result, mirror images about the path.
* `fit_normals`: robust per-pixel least squares with the exact sun direction of
  every frame, ``I_f = a E_f max(0, n . s_f)`` (plus an optional sky /
  ground-bounce model), with attached shadows in the model, cast-shadow and
  bright-outlier frames rejected iteratively (a cast shadow's run of frames is
  grown in time over the dark and penumbra frames next to it, so that they do not
  pull the terminator onto the shadow's edge), saturated samples excluded, a
  per-pixel albedo and angular uncertainty, and the per-frame sun irradiance
  ``E_f`` estimated jointly over all pixels (variable projection). A
  likelihood-ratio test against the mirror image about the path plane marks
  pixels whose normal the data cannot make unique (near-great-circle paths,
  i.e. the equinoxes); those get two candidates ``n1``, ``n2`` for
  `solargonio.ambiguity.resolve_ambiguity`.

Frames and units: every vector is in the OpenCV camera frame (x right, y down,
z forward). Sun vectors point from the surface toward the sun. Unit normals
point out of the surface, so a visible surface has ``n . ray < 0`` (``n_z < 0``
for an orthographic camera). Unknown values are NaN; flag bits say why.

Notes
-----
No free per-pixel offset is fitted, on purpose. Over one day every sun
direction satisfies ``p . s_f = sin(delta)`` (``p`` the celestial pole), so
``a E_f (n . s_f) = a E_f (n_perp . s_f) + a (n . p) sin(delta) E_f``: a free
offset ``c E_f`` (or a constant ``c`` when ``E`` is flat) is exactly the normal's
component along the pole, and fitting one would cost a dimension of the normal.
An ambient term therefore comes from the caller: a measured ambient radiance
(``ambient``, per pixel or per frame and pixel, subtracted) or a sky model whose
weight depends on the normal (``sky_ratio`` with ``up_cam``: isotropic sky
``k_f (1 + n.u)/2``, and ground bounce ``rho (max(0, u.s_f) + k_f) (1 - n.u)/2``).

Over a near-great-circle path with a free albedo, the component of the normal
along the pole is not determined by one pixel at all (only ``a n_perp`` is):
the thesis's two-fold ambiguity appears once the albedo is known. Ambiguous
pixels therefore take their albedo from ``albedo_prior`` (scalar or map), or,
by default, from the thesis's uniform-albedo rule (the brightest in-plane
magnitudes); textured objects on such paths need a prior map for accurate
candidates.

References
----------
Y. Sato, *Object Shape and Reflectance Modeling from Color Image Sequence*,
CMU-RI-TR-97-06, 1997, Sec 6.5. Y. Onn and A. Bruckstein, "Integrability
disambiguates surface recovery in two-image photometric stereo", IJCV 5(1), 1990.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__all__ = [
    "FitFlag",
    "NormalsFit",
    "PeakFlag",
    "PeakNormals",
    "fit_normals",
    "material_labels",
    "pool_weak_component",
    "thesis_normals",
    "WeakPool",
]


class PeakFlag(enum.IntFlag):
    """Flag bits of `PeakNormals.flags` (uint16)."""

    #: Not in the mask: candidates NaN.
    OUTSIDE_MASK = 1
    #: Fewer than ``min_lit`` valid samples above the lit threshold: NaN.
    TOO_FEW_LIT = 2
    #: The brightest sample is the first or last valid frame; the true peak lies
    #: outside the sequence and ``I*`` is only a lower bound: NaN.
    PEAK_AT_END = 4
    #: ``I* > K_D^sun``: ``phi`` clamped to 0 (normal = ``s*``).
    KD_EXCEEDED = 8
    #: The quadratic is not concave or its vertex falls outside the neighbouring
    #: frames: the sample maximum is used instead.
    NO_CURVATURE = 16
    #: Candidate ``n1`` faces away from the camera (impossible if visible).
    N1_FACING_AWAY = 32
    #: Candidate ``n2`` faces away from the camera.
    N2_FACING_AWAY = 64
    #: Some samples were excluded (invalid, saturated or non-finite).
    INVALID_SAMPLES = 128


class FitFlag(enum.IntFlag):
    """Flag bits of `NormalsFit.flags` (uint16)."""

    #: Not in the mask: NaN.
    OUTSIDE_MASK = 1
    #: Fewer than ``min_lit`` lit inlier frames (never lit, mostly in cast
    #: shadow, or too many invalid samples), or no usable albedo prior: NaN.
    TOO_FEW_LIT = 2
    #: The data cannot tell the normal from its mirror image about the path
    #: plane; ``n1``/``n2`` are the candidates (resolve with `resolve_ambiguity`).
    AMBIGUOUS = 4
    #: Uncertainty above ``max_uncertainty_deg`` (kept, low confidence); above
    #: ``nan_uncertainty_deg`` the normal is NaN.
    ILL_CONDITIONED = 8
    #: The brightest sample is below 5 noise sigmas: unreliable.
    LOW_SIGNAL = 16
    #: At least one frame rejected as cast shadow (far below the model).
    CAST_SHADOW = 32
    #: The per-pixel iterations did not converge.
    NOT_CONVERGED = 64
    #: The fitted normal (or both candidates) faces away from the camera: NaN.
    FACING_AWAY = 128
    #: Candidates built from the albedo prior (ambiguous pixel).
    ALBEDO_FROM_PRIOR = 256
    #: Ambiguity resolved because one candidate faces away from the camera.
    RESOLVED_BY_VISIBILITY = 512
    #: Some samples were excluded (invalid, saturated or non-finite).
    INVALID_SAMPLES = 1024
    #: At least one frame rejected as a bright outlier (highlight residue).
    BRIGHT_OUTLIER = 2048
    #: Ambiguous pixel whose in-plane magnitude exceeds the albedo prior: the
    #: candidates coincide on the path plane (prior too low for this pixel).
    PRIOR_EXCEEDED = 4096
    #: Unique fit whose mirror image about the path plane explains the samples as well,
    #: but only through the sky / ground-bounce model (the sun never reaches the mirror:
    #: ``mirror_min_direct``); the normal is the directly lit reading. The two readings
    #: differ by a ground-facing normal with a ~1/(rho (1 - n.u)/2) times larger albedo.
    BOUNCE_MIRROR = 8192


@dataclass(frozen=True)
class PeakNormals:
    """Result of `thesis_normals` (thesis Sec 6.5). Maps are (H, W[, 3]), camera frame."""

    #: Candidate on the pole's side of the path plane (``n1 . pole_cam >= 0``),
    #: float32 (H, W, 3), NaN where unknown.
    n1: np.ndarray
    #: Its mirror image about the great circle through ``s*``, (H, W, 3).
    n2: np.ndarray
    #: Peak intensity ``I*`` (per unit irradiance if ``irradiance`` was given), (H, W).
    peak_intensity: np.ndarray
    #: Peak sun direction ``s*`` interpolated along the path, (H, W, 3).
    peak_sun: np.ndarray
    #: ``phi = acos(I*/K_D^sun)`` [degrees], (H, W).
    phi_deg: np.ndarray
    #: ``K_D^sun`` used (NaN when a per-pixel map was given; with ``materials``, the
    #: all-pixel value that labels with too few peaks fall back to).
    kd_sun: float
    #: `PeakFlag` bits, uint16 (H, W).
    flags: np.ndarray
    #: Axis of the sun's path (right-hand rule along its motion), camera frame (3,).
    pole_cam: np.ndarray
    #: Mean angle of the sun above the path's plane [degrees] (= -declination for one day).
    path_offset_deg: float
    #: ``sqrt(lambda_min/lambda_max)`` of ``sum s s^T``: 0 for a great circle.
    path_condition: float
    #: The whole sequence's preference for ``n1`` over ``n2`` (beyond the thesis):
    #: ``(RSS(n2) - RSS(n1)) / sigma^2`` of ``I_f - K_D^sun max(0, n . s_f)`` over the
    #: valid frames, residuals truncated at 3 sigma. ~0 on a great-circle path (the
    #: thesis's case, where only integrability decides); large on a small circle.
    #: NaN where the candidates are. (H, W) float32.
    evidence: np.ndarray | None = None
    #: Noise sigma behind ``evidence`` (intensity units per unit irradiance).
    evidence_sigma: float = float("nan")
    #: ``K_D^sun`` per material label (NaN: too few peaks, ``kd_sun`` used); empty
    #: without ``materials``.
    kd_labels: tuple = ()

    @property
    def valid(self) -> np.ndarray:
        """Pixels with finite candidates, (H, W) bool."""
        return np.isfinite(self.n1[..., 0])


@dataclass(frozen=True)
class NormalsFit:
    """Result of `fit_normals`. Maps are (H, W[, C]) in the camera frame; NaN = unknown."""

    #: Unit normals, float32 (H, W, 3): the unique fit, or for ambiguous pixels
    #: the candidate on the side of the free fit (weak evidence; resolve them).
    normals: np.ndarray
    #: Albedo per pixel (H, W) or per pixel and channel (H, W, C): intensity per
    #: unit irradiance ``E`` (see ``irradiance`` for E's scale).
    albedo: np.ndarray
    #: 1-sigma angular uncertainty along the worst direction [degrees], (H, W);
    #: for ambiguous pixels conditional on the albedo prior.
    uncertainty_deg: np.ndarray
    #: Number of lit inlier frames, uint16 (H, W).
    lit_count: np.ndarray
    #: Candidate on the pole's side of the path plane, (H, W, 3); equals
    #: ``normals`` where the pixel is not ambiguous.
    n1: np.ndarray
    #: Its mirror image about the path plane, (H, W, 3); equals ``normals``
    #: where not ambiguous.
    n2: np.ndarray
    #: Pixels whose normal is two-fold, (H, W) bool.
    ambiguous: np.ndarray
    #: `FitFlag` bits, uint16 (H, W).
    flags: np.ndarray
    #: Confidence in [0, 1]: ``1/(1 + (uncertainty/5 deg)^2)``, halved where
    #: ambiguous, 0 where unknown. (H, W) float32.
    confidence: np.ndarray
    #: RMS residual of the inlier frames (intensity units), (H, W).
    residual_rms: np.ndarray
    #: Ambiguous pixels: the data's weak preference for ``n1`` over ``n2``,
    #: ``(RSS(n2) - RSS(n1)) / sigma^2`` with the albedo at its prior; NaN elsewhere.
    #: Summed over a region it is a log-likelihood ratio (x2) for the region's choice.
    evidence: np.ndarray
    #: Per-frame sun irradiance ``E_f`` used (F,): estimated (max = 1 without a
    #: prior; the prior's mean with one) or as given.
    irradiance: np.ndarray
    #: Whether ``irradiance`` was estimated from the data.
    irradiance_estimated: bool
    #: Gauss-Newton rounds of the joint irradiance estimate.
    irradiance_rounds: int
    #: Noise sigma used for the robust scale and uncertainties (intensity units).
    noise_sigma: float
    #: Albedo prior used for ambiguous pixels (NaN if a map was given or none was needed).
    albedo_prior: float
    #: Axis of the sun's path (right-hand rule along its motion), camera frame (3,).
    pole_cam: np.ndarray
    #: Mean angle of the sun above the path's plane [degrees] (= -declination for one day).
    path_offset_deg: float
    #: Spread of that angle [degrees]: ~0 for one day, larger for several days.
    path_spread_deg: float
    #: ``sqrt(lambda_min/lambda_max)`` of ``sum s s^T``: 0 for a great circle.
    path_condition: float
    #: The worst direction of ``uncertainty_deg`` (the weak axis): unit tangent vector at the
    #: normal along which the unit normal's covariance is largest, float32 (H, W, 3); over one
    #: day close to the celestial pole's tangent projection (see the module notes). NaN where
    #: the pixel is two-fold or unknown.
    weak_axis: np.ndarray | None = None
    #: 1-sigma angular uncertainty across the weak axis [degrees], (H, W); NaN where
    #: ``weak_axis`` is.
    strong_uncertainty_deg: np.ndarray | None = None

    @property
    def valid(self) -> np.ndarray:
        """Pixels with a finite normal, (H, W) bool."""
        return np.isfinite(self.normals[..., 0])

    @property
    def ambiguous_fraction(self) -> float:
        """Fraction of the valid pixels that are ambiguous."""
        v = self.valid
        return float(self.ambiguous[v].mean()) if v.any() else 0.0


def _call(fn, *args, **kwargs):
    """Call a kernel, mapping its ValueError/RuntimeError to the project's errors."""
    try:
        return fn(*args, **kwargs)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    except RuntimeError as exc:
        raise DegenerateSceneError(str(exc)) from None


def _stack(intensity, name: str = "intensity", allow_channels: bool = True) -> np.ndarray:
    a = np.asarray(intensity)
    if a.ndim == 4 and not allow_channels:
        raise InputError(f"{name}: expected shape (F, H, W), got {a.shape}")
    if a.ndim not in (3, 4) or (a.ndim == 4 and a.shape[3] not in (1, 3)):
        raise InputError(f"{name}: expected shape (F, H, W) or (F, H, W, 3), got {a.shape}")
    if a.ndim == 4 and a.shape[3] == 1:
        a = a[..., 0]
    if not np.issubdtype(a.dtype, np.number):
        raise InputError(f"{name}: expected a numeric array, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _sun(sun_cam, frames: int) -> np.ndarray:
    s = np.asarray(sun_cam, dtype=np.float64)
    if s.shape != (frames, 3):
        raise InputError(
            f"sun_cam: expected shape ({frames}, 3) (one vector per frame), got {s.shape}"
        )
    n = np.linalg.norm(s, axis=1)
    if not np.all(np.isfinite(n)) or np.any(n < 1e-9):
        raise InputError("sun_cam: every sun vector must be finite and non-zero")
    return np.ascontiguousarray(s / n[:, None])


def _optional(a, shape, dtype, name):
    if a is None:
        return None
    arr = np.asarray(a)
    if arr.shape != tuple(shape):
        raise InputError(f"{name}: expected shape {tuple(shape)}, got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=dtype)


def _irradiance(irradiance, frames):
    e = _optional(irradiance, (frames,), np.float64, "irradiance")
    if e is not None and not np.all(np.isfinite(e) & (e > 0)):
        raise InputError("irradiance: every value must be finite and > 0")
    return e


def _view(view, h, w):
    if view is None:
        return None
    v = _optional(view, (h, w, 3), np.float32, "view")
    z = v[..., 2][np.isfinite(v[..., 2])]
    if z.size and np.median(z) < 0:
        raise InputError(
            "view: expected rays from the camera into the scene (z > 0, as Camera.view_rays()); "
            "these point toward the camera -- pass their negation"
        )
    n = np.linalg.norm(v, axis=2, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.ascontiguousarray(v / n, dtype=np.float32)


def thesis_normals(
    intensity,
    sun_cam,
    mask=None,
    valid=None,
    *,
    irradiance=None,
    kd_sun=None,
    materials=None,
    view=None,
    band: int | str = "sum",
    window_deg: float = 30.0,
    min_lit: int = 3,
    lit_threshold: float | None = None,
) -> PeakNormals:
    """Two candidate normals per pixel from the intensity's peak over the sun's path (Sec 6.5, EQ50).

    Parameters
    ----------
    intensity : array (F, H, W) or (F, H, W, 3)
        Diffuse intensity from the sun only (sky subtracted, highlights removed,
        EQ49), linear, frames in time order. A colour stack is reduced by ``band``.
    sun_cam : array (F, 3)
        Unit vectors toward the sun, camera frame (OpenCV).
    mask : array (H, W) bool, optional
        Object pixels.
    valid : array (F, H, W) bool, optional
        False for saturated / invalid samples (excluded).
    irradiance : array (F,), optional
        Per-frame sun irradiance; the intensity is divided by it before the peak
        is found (the thesis assumed it constant, which biases peaks toward noon).
    kd_sun : float or array (H, W), optional
        ``K_D^sun`` [intensity units]. Default: the mean of the peak intensities
        between their 97th and 99.5th percentiles (the thesis's "brightest pixels",
        robust to a few hot or highlight pixels). Assumes a uniform albedo (per
        material with ``materials``).
    materials : array (H, W) int, optional
        Material label per pixel (>= 0; -1 = none), e.g. from `material_labels`: the
        brightest-peak rule is applied per material, so an object of several body
        colours gets one ``K_D^sun`` per colour instead of the brightest colour's for all
        (the thesis's object had one). Ignored when ``kd_sun`` is given.
    view : array (H, W, 3), optional
        Rays from the camera into the scene (camera frame, ``Camera.view_rays()``),
        for the facing test; default orthographic ``(0, 0, 1)``.
    band : int or "sum"
        Channel of a colour stack to use (the thesis used red, 0), or "sum".
    window_deg : float
        Half-width of the quadratic's window along the path [degrees].
    min_lit : int
        Minimum number of lit samples.
    lit_threshold : float, optional
        Lit threshold [intensity units]; default 2% of the 99th percentile of
        the per-pixel maxima.

    Returns
    -------
    PeakNormals
    """
    a = _stack(intensity)
    if a.ndim == 4:
        if band == "sum":
            a = np.ascontiguousarray(a.sum(axis=3, dtype=np.float32))
        elif isinstance(band, int) and 0 <= band < a.shape[3]:
            a = np.ascontiguousarray(a[..., band])
        else:
            raise InputError(f"band: expected 0, 1, 2 or 'sum', got {band!r}")
    f, h, w = a.shape
    if f < 3:
        raise InputError(f"intensity: the thesis method needs at least 3 frames, got {f}")
    kd_scalar = kd_map = None
    if kd_sun is not None:
        if np.ndim(kd_sun) == 0:
            kd_scalar = float(kd_sun)
            if not (np.isfinite(kd_scalar) and kd_scalar > 0):
                raise InputError(f"kd_sun: must be > 0, got {kd_sun}")
        else:
            kd_map = _optional(kd_sun, (h, w), np.float32, "kd_sun")
    d = _call(
        _core.thesis_normals_core,
        a,
        _sun(sun_cam, f),
        irradiance=_irradiance(irradiance, f),
        mask=_optional(mask, (h, w), np.bool_, "mask"),
        valid=_optional(valid, (f, h, w), np.bool_, "valid"),
        view=_view(view, h, w),
        kd_scalar=kd_scalar,
        kd_map=kd_map,
        materials=None
        if materials is None or kd_sun is not None
        else _optional(materials, (h, w), np.int32, "materials"),
        window_deg=float(window_deg),
        min_lit=int(min_lit),
        lit_threshold=None if lit_threshold is None else float(lit_threshold),
    )
    return PeakNormals(
        n1=d["n1"],
        n2=d["n2"],
        peak_intensity=d["peak_intensity"],
        peak_sun=d["peak_sun"],
        phi_deg=d["phi_deg"],
        kd_sun=float(d["kd_sun"]),
        flags=d["flags"],
        pole_cam=np.asarray(d["pole"]),
        path_offset_deg=float(d["path_offset_deg"]),
        path_condition=float(d["path_condition"]),
        evidence=d["evidence"],
        evidence_sigma=float(d["evidence_sigma"]),
        kd_labels=tuple(float(v) for v in d["kd_labels"]),
    )


def material_labels(
    frames,
    mask=None,
    valid=None,
    *,
    max_materials: int = 8,
    tolerance: float = 0.012,
    bright_fraction: float = 0.5,
    sample: int = 20000,
    seed: int = 0,
) -> np.ndarray:
    """Material labels from each pixel's diffuse chromaticity (k-means, k grown to fit).

    A Lambertian pixel's colour under the sun is ``K_D (x) c_f``: its chromaticity
    over the frames where it is well lit identifies its body colour whatever its
    normal. Pixels are clustered in (r, g) chromaticity by k-means with k = 1, 2, ...
    (up to ``max_materials``); the smallest k whose RMS distance to the centroids is
    below ``tolerance`` or within 25 % of the RMS with ``max_materials`` clusters is
    kept; for `thesis_normals`'s per-material ``K_D^sun``.

    Parameters
    ----------
    frames : array (F, H, W, 3)
        Linear colour frames, sky removed (highlights should be masked by ``valid``).
    mask : array (H, W) bool, optional
        Pixels to label; the others get -1.
    valid : array (F, H, W) bool, optional
        Usable samples (not clipped, not highlight).
    max_materials : int
        Most clusters.
    tolerance : float
        Target RMS chromaticity distance to the nearest centroid [-].
    bright_fraction : float
        A pixel's samples above this fraction of its brightest give its colour.
    sample : int
        Pixels used to find the centroids (all are then assigned).
    seed : int
        Seed of the k-means++ initialisation (deterministic).

    Returns
    -------
    array (H, W) int32
        Label 0.. per pixel, -1 outside the mask or without a lit sample.
    """
    from scipy.cluster.vq import kmeans2

    a = np.asarray(frames)
    if a.ndim != 4 or a.shape[3] != 3:
        raise InputError(f"frames: expected shape (F, H, W, 3), got {a.shape}")
    f, h, w, _ = a.shape
    m = np.ones((h, w), bool) if mask is None else _optional(mask, (h, w), np.bool_, "mask")
    v = None if valid is None else _optional(valid, (f, h, w), np.bool_, "valid")
    if max_materials < 1:
        raise InputError(f"max_materials: expected >= 1, got {max_materials}")
    px = np.flatnonzero(m.ravel())
    labels = np.full(h * w, -1, np.int32)
    if px.size == 0:
        return labels.reshape(h, w)
    rgb = a.reshape(f, h * w, 3)[:, px].astype(np.float64)
    lum = rgb.sum(axis=2)
    ok = np.isfinite(lum) & (lum > 0)
    if v is not None:
        ok &= v.reshape(f, h * w)[:, px]
    lum_ok = np.where(ok, lum, -np.inf)
    bright = ok & (lum_ok >= bright_fraction * lum_ok.max(axis=0, keepdims=True))
    col = np.einsum("fp,fpk->pk", bright.astype(np.float64), np.where(ok[..., None], rgb, 0.0))
    tot = col.sum(axis=1)
    # A colour needs a clear signal: sky-subtracted dark pixels have noise-sized, even
    # negative, channel sums whose "chromaticity" is anywhere.
    good = (tot > 0) & np.all(col >= 0, axis=1)
    if good.any():
        good &= tot >= 0.05 * np.median(tot[good])
    chroma = np.zeros((px.size, 2))
    chroma[good] = col[good, :2] / tot[good, None]
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return labels.reshape(h, w)
    rng = np.random.default_rng(seed)
    pts = chroma[idx]
    fit_pts = pts[rng.choice(pts.shape[0], min(sample, pts.shape[0]), replace=False)]

    def kmeans(k):
        # scipy's k-means++ seeding and Lloyd iterations (the same as albedo's clustering).
        if k == 1:
            c = fit_pts.mean(axis=0, keepdims=True)
        else:
            c, _ = kmeans2(fit_pts, k, minit="++", seed=rng)
        d2 = np.min(((fit_pts[:, None] - c[None]) ** 2).sum(-1), axis=1)
        return c, float(np.sqrt(d2.mean()))

    # The smallest k whose clusters are tight, or nearly as tight as the most clusters
    # allowed make them (texture and noise spread a material's chromaticity; splitting
    # it further gains little).
    runs = [kmeans(k) for k in range(1, max_materials + 1)]
    floor = max(tolerance, 1.25 * min(r[1] for r in runs))
    cents = next(c for c, rms in runs if rms <= floor)
    lab = np.argmin(((pts[:, None] - cents[None]) ** 2).sum(-1), axis=1).astype(np.int32)
    labels[px[idx]] = lab
    return labels.reshape(h, w)


def fit_normals(
    intensity,
    sun_cam,
    irradiance=None,
    mask=None,
    valid=None,
    view=None,
    *,
    ambient=None,
    sky_ratio=None,
    up_cam=None,
    ground_albedo: float = 0.0,
    albedo_prior=None,
    estimate_irradiance: bool | None = None,
    noise_sigma: float | None = None,
    min_lit: int = 3,
    ambiguity_chi2: float = 9.0,
    mirror_min_direct: int = 0,
    max_uncertainty_deg: float = 10.0,
    nan_uncertainty_deg: float = 45.0,
    cast_sigmas: float = 4.0,
    cast_fraction: float = 0.25,
    cast_grow_sigmas: float = 2.5,
    cast_dark_sigmas: float = 3.0,
    bright_sigmas: float = 6.0,
    irradiance_sample: int = 30000,
) -> NormalsFit:
    """Robust per-pixel normals, albedo and per-frame irradiance from a diffuse sun sequence.

    Model per pixel and frame (intensity after subtracting ``ambient``)::

        I_f = a E_f [max(0, n.s_f) + k_f (1 + n.u)/2 + rho (max(0, u.s_f) + k_f) (1 - n.u)/2]

    (the bracket's sky and bounce terms only with ``sky_ratio`` / ``ground_albedo``).
    Solved by Gauss-Newton with Huber weights; frames far below the model while
    lit (cast shadow) and far above it (highlight residue) are rejected and
    re-decided every iteration; attached shadows are the model's ``max(0, .)``.

    Parameters
    ----------
    intensity : array (F, H, W) or (F, H, W, 3)
        Diffuse intensity (linear), sky and highlights removed. The normal is fitted
        to the channel sum; the albedo per channel.
    sun_cam : array (F, 3)
        Vectors toward the sun, camera frame (normalised here).
    irradiance : array (F,), optional
        Per-frame sun irradiance ``E_f``. Given: kept fixed unless
        ``estimate_irradiance=True`` (then it is the start and sets the scale).
        Absent: estimated jointly (scale: max 1) unless ``estimate_irradiance=False``.
    mask : array (H, W) bool, optional
        Object pixels.
    valid : array (F, H, W) bool, optional
        False for saturated or otherwise invalid samples (excluded).
    view : array (H, W, 3), optional
        Rays from the camera into the scene, camera frame (``Camera.view_rays()``;
        note ``SyntheticScene.view`` points the other way); default orthographic.
        Used to reject candidates that face away from the camera.
    ambient : array, optional
        Ambient radiance to subtract, (H, W[, C]) or (F, H, W[, C]).
    sky_ratio : array (F,), optional
        Diffuse sky irradiance on a horizontal plane over the direct normal
        irradiance (DHI/DNI), for the normal-dependent isotropic sky term; needs ``up_cam``.
    up_cam : array (3,), optional
        The zenith in the camera frame (unit).
    ground_albedo : float
        Ground albedo ``rho`` for the ground-bounce term (0 = none); needs ``up_cam``.
    albedo_prior : float or array (H, W), optional
        Albedo of ambiguous pixels (same units as ``NormalsFit.albedo``). Default:
        uniform, the mean of the in-plane magnitudes between their 97th and 99.5th
        percentiles (the thesis's brightest-pixel rule).
    estimate_irradiance : bool, optional
        See ``irradiance``. On a near-great-circle path (``path_condition < 0.1``, the
        equinox) a given ``irradiance`` is kept whatever this says: a smooth change of E
        over the day is partly taken up there by the normals' free component along the
        pole, and the joint estimate drifts from a good prior on realistic scenes.
        Without one, E is still estimated. ``NormalsFit.irradiance_estimated`` says
        which happened.
    noise_sigma : float, optional
        Noise sigma of the channel-summed intensity; default: the median of the
        per-pixel residual scales.
    min_lit : int
        Minimum lit inlier frames (>= 3).
    ambiguity_chi2 : float
        The mirror hypothesis is accepted as equally good (ambiguous) when its
        residual sum exceeds the best one's by less than this times sigma^2.
    mirror_min_direct : int
        The mirror hypothesis makes a pixel ambiguous only when the sun lights the mirrored
        normal in at least this many inlier frames; a mirror that fits through the sky /
        ground-bounce model alone is flagged ``BOUNCE_MIRROR`` instead (0 = off).
    max_uncertainty_deg, nan_uncertainty_deg : float
        Flag ILL_CONDITIONED above the first [degrees]; NaN above the second.
    cast_sigmas, cast_fraction : float
        A lit frame is a cast shadow when its residual is below ``-cast_sigmas``
        sigma and below ``-cast_fraction`` times the direct prediction.
    cast_grow_sigmas, cast_dark_sigmas : float
        A cast shadow covers consecutive frames (the occluder's shadow sweeps over the
        pixel with the sun), so ``intensity`` must be in time order: a frame next to a
        cast-shadow frame joins it when it is below the model by more than
        ``cast_grow_sigmas`` sigma (a penumbra) or no brighter than the model's sky-only
        part plus ``cast_dark_sigmas`` sigma (dark: as an inlier it would pull the
        normal's terminator onto the shadow's edge). ``inf`` turns the growth off.
    bright_sigmas : float
        Frames above the model by more than this many sigma are rejected.
    irradiance_sample : int
        Pixels (regular subsample of the mask) used to estimate the irradiance.

    Returns
    -------
    NormalsFit
    """
    a = _stack(intensity)
    f, h, w = a.shape[:3]
    if min_lit < 3:
        raise InputError(f"min_lit: must be >= 3 (three unknowns per pixel), got {min_lit}")
    if f < min_lit:
        raise InputError(f"intensity: need at least {min_lit} frames, got {f}")
    e = _irradiance(irradiance, f)
    if estimate_irradiance is None:
        estimate_irradiance = e is None
    amb = None
    if ambient is not None:
        amb = np.ascontiguousarray(np.asarray(ambient), dtype=np.float32)
        tail = a.shape[3:]
        if amb.shape not in ((h, w) + tail, (f, h, w) + tail):
            raise InputError(
                f"ambient: expected shape {(h, w) + tail} or {(f, h, w) + tail}, got {amb.shape}"
            )
    k = None
    if sky_ratio is not None:
        k = _optional(sky_ratio, (f,), np.float64, "sky_ratio")
        if not np.all(np.isfinite(k) & (k >= 0)):
            raise InputError("sky_ratio: every value must be finite and >= 0")
    up = None
    if up_cam is not None:
        up = _optional(up_cam, (3,), np.float64, "up_cam")
        nu = np.linalg.norm(up)
        if not np.isfinite(nu) or nu < 1e-9:
            raise InputError("up_cam: must be a finite non-zero vector")
        up = up / nu
    if (k is not None or ground_albedo > 0) and up is None:
        raise InputError(
            "up_cam: the sky / ground-bounce model needs the zenith in the camera frame"
        )
    if not 0.0 <= ground_albedo <= 1.0:
        raise InputError(f"ground_albedo: expected a value in [0, 1], got {ground_albedo}")
    prior_scalar = prior_map = None
    if albedo_prior is not None:
        if np.ndim(albedo_prior) == 0:
            prior_scalar = float(albedo_prior)
            if not (np.isfinite(prior_scalar) and prior_scalar > 0):
                raise InputError(f"albedo_prior: must be > 0, got {albedo_prior}")
        else:
            prior_map = _optional(albedo_prior, (h, w), np.float32, "albedo_prior")
    d = _call(
        _core.fit_normals_core,
        a,
        _sun(sun_cam, f),
        irradiance=e,
        mask=_optional(mask, (h, w), np.bool_, "mask"),
        valid=_optional(valid, (f, h, w), np.bool_, "valid"),
        view=_view(view, h, w),
        ambient=amb,
        sky_ratio=k,
        up_cam=up,
        ground_albedo=float(ground_albedo),
        albedo_prior_scalar=prior_scalar,
        albedo_prior_map=prior_map,
        estimate_irradiance=bool(estimate_irradiance),
        noise_sigma=None if noise_sigma is None else float(noise_sigma),
        min_lit=int(min_lit),
        ambiguity_chi2=float(ambiguity_chi2),
        mirror_min_direct=int(mirror_min_direct),
        max_uncertainty_deg=float(max_uncertainty_deg),
        nan_uncertainty_deg=float(nan_uncertainty_deg),
        cast_sigmas=float(cast_sigmas),
        cast_fraction=float(cast_fraction),
        cast_grow_sigmas=float(cast_grow_sigmas),
        cast_dark_sigmas=float(cast_dark_sigmas),
        bright_sigmas=float(bright_sigmas),
        irradiance_sample=int(irradiance_sample),
    )
    return NormalsFit(
        normals=d["normals"],
        albedo=d["albedo"],
        uncertainty_deg=d["uncertainty_deg"],
        lit_count=d["lit_count"],
        n1=d["n1"],
        n2=d["n2"],
        ambiguous=d["ambiguous"],
        flags=d["flags"],
        confidence=d["confidence"],
        residual_rms=d["residual_rms"],
        evidence=d["evidence"],
        irradiance=d["irradiance"],
        irradiance_estimated=bool(d["irradiance_estimated"]),
        irradiance_rounds=int(d["irradiance_rounds"]),
        noise_sigma=float(d["noise_sigma"]),
        albedo_prior=float(d["albedo_prior"]),
        pole_cam=np.asarray(d["pole"]),
        path_offset_deg=float(d["path_offset_deg"]),
        path_spread_deg=float(d["path_spread_deg"]),
        path_condition=float(d["path_condition"]),
        weak_axis=d["weak_axis"],
        strong_uncertainty_deg=d["strong_uncertainty_deg"],
    )


@dataclass(frozen=True)
class WeakPool:
    """Result of `pool_weak_component`. Maps are (H, W[, 3]), camera frame."""

    #: Unit normals with the weak component fused with the neighbours' (others copied),
    #: float32 (H, W, 3), NaN where the input is.
    normals: np.ndarray
    #: 1-sigma sd along the weak axis after the fusion [degrees] (the input's where not
    #: pooled), float32 (H, W).
    weak_sd_deg: np.ndarray
    #: The neighbours' weight in the fused weak component, in [0, 1) (0: not pooled, the
    #: pixel's own reading), float32 (H, W).
    prior_share: np.ndarray
    #: Neighbours in the pool's final plane fit (0 where not pooled), uint16 (H, W).
    neighbours: np.ndarray

    @property
    def pooled(self) -> np.ndarray:
        """Pixels whose weak component took the neighbours' pool, (H, W) bool."""
        return self.neighbours > 0


def pool_weak_component(
    normals,
    weak_axis,
    weak_sd_deg,
    strong_sd_deg,
    active=None,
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
) -> WeakPool:
    """The weak normal component pooled over the neighbours that agree (a piecewise-smooth prior).

    Over one day ``p . s_f = sin(delta)`` for every sun direction, so a pixel's own data fix
    its normal's component along the weak axis (close to the celestial pole's tangent
    projection) far worse than across it; sensor noise goes mostly there. Per pixel, the
    neighbours' weak components (read in the pixel's tangent plane) within a window are fitted
    by a weighted plane in image position (weights = inverse variances along the axis; a
    plane of normals stays a plane, a linear change is not flattened, a one-sided window at an
    outline is not biased), and the plane's value at the pixel is fused with the pixel's own
    reading by their variances. Only the weak component moves.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals, camera frame; NaN = unknown (copied, never pooled from).
    weak_axis : (H, W, 3) float
        Unit weak axis per pixel (`NormalsFit.weak_axis`); NaN: the pixel takes no part.
    weak_sd_deg, strong_sd_deg : (H, W) float
        1-sigma sd along and across the weak axis [degrees] (`NormalsFit.uncertainty_deg`,
        `NormalsFit.strong_uncertainty_deg`).
    active : (H, W) bool, optional
        Pixels that take part (as pool and as source); default every usable pixel.
    radius : int
        Half-size of the square window [px] (1-32).
    strong_sigmas, strong_slope_deg : float
        A neighbour joins only if its strong component is within ``strong_sigmas`` combined
        sd plus ``strong_slope_deg`` [degrees] per pixel of distance of the pixel's: creases
        and outlines show in the component the data measure.
    weak_sigmas : float
        Neighbours off the fitted plane by more than this many sd are dropped and the plane
        refitted (a crease along the weak axis, outliers).
    prior_deg : float
        The prior's own tolerance [degrees]: the weak component's sd about the local plane,
        added to the pool's variance.
    consistency_sigmas : float
        A pixel whose own reading is farther than this many sd from the pool keeps it.
    min_neighbours : int
        Fewest neighbours for a pool.
    max_angle_deg : float
        Neighbours whose normal is farther than this [degrees] never take part.
    quadratic : bool
        A quadratic in image position as the local model instead of a plane: unbiased where
        the surface curves, at about 4x the variance of the value at the pixel.

    Returns
    -------
    WeakPool

    Notes
    -----
    The pool's variance is ``(M^-1)_00`` of the weighted plane fit (``M = X^T W X``; exact for
    independent pixel noise) plus ``prior_deg^2``; the fused variance
    ``1 / (1 / v_own + 1 / v_pool)`` is the new weak sd, so a pixel's uncertainty drops only
    by what its pooled neighbours justify. Errors the neighbours share (a sky left in all of
    them) are not reduced. Every pixel is read from the input (one Jacobi sweep).
    """
    n = np.asarray(normals)
    if n.ndim != 3 or n.shape[2] != 3:
        raise InputError(f"normals: expected shape (H, W, 3), got {n.shape}")
    h, w = n.shape[:2]
    n = np.ascontiguousarray(n, dtype=np.float32)
    wa = _optional(weak_axis, (h, w, 3), np.float32, "weak_axis")
    sw = _optional(weak_sd_deg, (h, w), np.float32, "weak_sd_deg")
    ss = _optional(strong_sd_deg, (h, w), np.float32, "strong_sd_deg")
    if wa is None or sw is None or ss is None:
        raise InputError("weak_axis, weak_sd_deg and strong_sd_deg are required")
    act = np.ones((h, w), bool) if active is None else _optional(active, (h, w), bool, "active")
    d = _call(
        _core.pool_weak_component_core,
        n,
        wa,
        sw,
        ss,
        act,
        radius=int(radius),
        strong_sigmas=float(strong_sigmas),
        strong_slope_deg=float(strong_slope_deg),
        weak_sigmas=float(weak_sigmas),
        prior_deg=float(prior_deg),
        consistency_sigmas=float(consistency_sigmas),
        min_neighbours=int(min_neighbours),
        max_angle_deg=float(max_angle_deg),
        quadratic=bool(quadratic),
    )
    return WeakPool(
        normals=d["normals"],
        weak_sd_deg=d["weak_sd_deg"],
        prior_share=d["prior_share"],
        neighbours=d["neighbours"],
    )
