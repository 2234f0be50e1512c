"""Stage 1 of the outdoor pipeline: the light of the sky (thesis Sec 6.3, EQ45-EQ47) and beyond.

What this module holds
----------------------
* `find_shadow_region` — a uniform region that the sun never lights (automatic form of the
  thesis's hand-picked region, Sec 6.7, Fig. 89).
* `constant_sky` — the thesis's constant sky colour K_sky: the mean colour of that region
  (EQ46-EQ47), plus the region's own per-frame colour as a time profile of the sky.
* `shadow_frames` — which frames of each pixel are in attached or cast shadow of the sun, from a
  fitted normal and albedo (the evidence a per-pixel offset cannot mimic).
* `fit_per_pixel_sky` — per-pixel sky ``a_f (x) b_p``: a time-varying sky intensity profile
  ``a_f`` (F, 3) shared by all pixels times a per-pixel sky albedo-visibility ``b_p`` (H, W, 3),
  a rank-1 robust fit on the shadow frames only.
* `fit_normal_sky_model` — a sky that depends on the normal: the irradiance of the whole
  environment but the sun (sky dome, circumsolar and horizon brightening, ground bounce) as
  low-order spherical harmonics of the normal, per frame, shared by every pixel
  (`NormalSkyModel`). It fills pixels that are never in shadow, and a per-pixel visibility
  from the pixel's own shadow frames scales it where they exist.
* `estimate_sky` — chooses between ``none``, ``constant``, ``normal-model`` and ``per-pixel`` by
  the held-out residual on shadow observations and returns a `SkyEstimate`.

Why shadow frames, not an offset
--------------------------------
Over one day every sun direction s satisfies ``p . s = sin(declination)`` (p the celestial pole),
so ``K_D E (n . s) + c`` with a free per-pixel constant c is confounded with the normal's
component along p (DESIGN.md, note on the sun's path). Fitting the sky as a free offset of each
pixel's own lit sequence would therefore trade sky for shape. Here the per-pixel sky is fitted
only where the sun does not reach the pixel (its own attached or cast shadow frames), where the
observation *is* the sky term, or predicted by a normal-dependent model whose coefficients are
shared by all pixels.

Order in the pipeline (decided and documented)
----------------------------------------------
The thesis subtracts K_sky *before* the separation (Sec 6.3 before 6.4) because the
goniochromatic model M = G K (EQ31) has two colour vectors; a third additive colour breaks it. The
outdoor pipeline keeps that order for the constant part (found without normals), and estimates
the per-pixel part *jointly* with the normals: a first normal fit gives the shadow frames, the sky
is fitted on them (raw frames: in shadow there is no sun, so no highlight and no sun-diffuse), the
chosen sky is subtracted from the frames, and separation and normals are run again.

Conventions: frames are (F, H, W, 3) float32 linear radiance, normals are unit vectors in the
OpenCV camera frame, sun vectors point from the surface to the sun. Unknown values are NaN.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__all__ = [
    "SKY_MODELS",
    "ConstantSky",
    "NormalSkyModel",
    "PerPixelSky",
    "ShadowRegion",
    "SkyEstimate",
    "constant_sky",
    "estimate_sky",
    "find_shadow_region",
    "fit_normal_sky_model",
    "fit_per_pixel_sky",
    "shadow_frames",
    "sh_basis",
]

#: Sky models in order of complexity; `estimate_sky` prefers the simpler one on a near tie.
SKY_MODELS = ("none", "constant", "normal-model", "per-pixel")

# Source codes of SkyEstimate.source (uint8 per pixel).
SOURCE_NONE = 0  #: no sky term (background, or model "none")
SOURCE_CONSTANT = 1  #: the constant K_sky of the shadow region
SOURCE_OWN_SHADOW = 2  #: fitted on the pixel's own shadow frames
SOURCE_NORMAL_MODEL = 3  #: predicted from the pixel's normal and albedo
SOURCE_NEAREST = 4  #: fallback: the term of the nearest pixel with a source 2 or 3 term

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)  # Rec. 709 luminance weights


def take_rows(a: np.ndarray, idx) -> np.ndarray:
    """``a[idx]`` for an (N, C) array and an integer index array: the same rows by
    `numpy.take` (numpy's 2-D fancy indexing is ~4x slower at 1 MP: 17 vs 4.4 ms for
    360 000 rows of 3)."""
    return np.take(a, idx, axis=0)


def put_rows(a: np.ndarray, idx, values) -> None:
    """``a[idx] = values`` for a C-contiguous (N, C) array and distinct integer ``idx``: each
    row moved as one C-element item (numpy's 2-D fancy assignment is ~3x slower at 1 MP).
    Values of another dtype or layout take numpy's assignment (it casts without a copy)."""
    values = np.asarray(values)
    if (
        a.ndim != 2
        or not a.flags.c_contiguous
        or not values.flags.c_contiguous
        or values.dtype != a.dtype
        or values.shape != (len(idx), a.shape[1])
    ):
        a[idx] = values
        return
    row = np.dtype((np.void, a.dtype.itemsize * a.shape[1]))
    np.put(a.view(row).reshape(-1), idx, values.view(row).reshape(-1))


def _as_stack(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"frames: expected a (F, H, W, 3) stack, got shape {frames.shape}")
    if frames.shape[0] < 2:
        raise InputError(f"frames: need at least 2 frames, got {frames.shape[0]}")
    return frames


def _luminance(frames: np.ndarray) -> np.ndarray:
    return np.tensordot(frames, _LUMA, axes=([-1], [0])).astype(np.float32, copy=False)


def _mask_or_all(mask, shape) -> np.ndarray:
    if mask is None:
        return np.ones(shape, dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != tuple(shape):
        raise InputError(f"mask: expected shape {tuple(shape)}, got {mask.shape}")
    return mask


def _all_finite(a) -> np.ndarray:
    """``np.all(np.isfinite(a), -1)``, channel by channel for a last axis of 3: numpy's
    reduction over so short an axis was 4x slower (25 vs 6 ms on (1024, 1024, 3), several
    calls per sky estimate)."""
    a = np.asarray(a)
    if a.shape[-1] != 3:
        return np.all(np.isfinite(a), -1)
    return np.isfinite(a[..., 0]) & np.isfinite(a[..., 1]) & np.isfinite(a[..., 2])


def _norm3(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of (N, 3) rows channel by channel: the same bits (numpy
    adds the three squares in order, ``(x0^2 + x1^2) + x2^2``; tests/test_sky.py), 2.8x faster
    (its reduction over an axis of 3 is numpy's slow path; 1 MP sky stage: the held-out clip
    level's norms of ~4 M shadow samples)."""
    return np.sqrt(x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1] + x[..., 2] * x[..., 2])


def _flat_rows(a: np.ndarray, last: int):
    """``a`` as rows of its last ``last`` axes' size without a copy (None when it is not
    C-contiguous), for gathers by flat index (``take`` on rows is 1.5-4x faster than indexing
    with one index array per axis, the same values)."""
    if not a.flags.c_contiguous:
        return None
    return a.reshape((-1,) + a.shape[a.ndim - last :]) if last else a.reshape(-1)


def _robust_sigma(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return 0.0
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _noise_sigma(frames: np.ndarray, mask: np.ndarray) -> float:
    """Temporal-independent noise level [frame units]: MAD of horizontal pixel differences.

    Differences of neighbouring pixels cancel smooth shading; the MAD ignores edges. The result
    is the per-sample noise (difference / sqrt(2)), pooled over a few frames.
    """
    f_idx = np.linspace(0, frames.shape[0] - 1, min(4, frames.shape[0])).astype(int)
    lum = np.stack([_luminance(frames[f]) for f in f_idx])
    # The differences and their two medians in Rust (selection instead of numpy's partition
    # of copies of ~4 M values at 1 MP, six calls per run): the same float32 medians as
    # `_robust_sigma` of the concatenated differences (`_noise_sigma_numpy`, its test's
    # reference), the same arithmetic after them.
    mad = _core.sky_horizontal_mad(lum, np.ascontiguousarray(mask, dtype=bool))
    if mad is None:
        return 0.0
    return float(1.4826 * np.float32(mad)) / np.sqrt(2.0)


def _noise_sigma_numpy(frames: np.ndarray, mask: np.ndarray) -> float:
    """`_noise_sigma` in NumPy (before its Rust core): the reference of its test."""
    f_idx = np.linspace(0, frames.shape[0] - 1, min(4, frames.shape[0])).astype(int)
    both = mask[:, 1:] & mask[:, :-1]
    diffs = []
    for f in f_idx:
        y = _luminance(frames[f])
        d = (y[:, 1:] - y[:, :-1])[both]
        if d.size:
            diffs.append(d)
    if not diffs:
        return 0.0
    return _robust_sigma(np.concatenate(diffs)) / np.sqrt(2.0)


# ---------------------------------------------------------------------------------------------
# Shadow region and the thesis's constant sky (Sec 6.3)
# ---------------------------------------------------------------------------------------------


@dataclass
class ShadowRegion:
    """A region lit only by the sky (never by the sun) over the whole sequence.

    Attributes
    ----------
    mask : (H, W) bool
        The region's pixels.
    source : str
        ``"mask"`` (given), ``"box"`` (given as a box) or ``"auto"`` (found).
    dynamic : float
        Median over the region of the 95 %/5 % quantile ratio of each pixel's luminance over
        time: the sky's own day-time variation (about 1.5-4) for a region in shadow, far above
        it (about 10) for a sunlit one, even a flat one lit all day.
    uniformity : float
        Spatial coefficient of variation of the pixels' time-mean luminance (0 = uniform).
    """

    mask: np.ndarray
    source: str
    dynamic: float
    uniformity: float

    @property
    def n_pixels(self) -> int:
        """Number of pixels in the region."""
        return int(self.mask.sum())


def _region_from(region, shape) -> tuple[np.ndarray, str]:
    """A user region (mask or (row0, row1, col0, col1) box in pixels) as a boolean mask."""
    if isinstance(region, ShadowRegion):
        return region.mask, region.source
    arr = np.asarray(region)
    if arr.shape == tuple(shape):
        return arr.astype(bool), "mask"
    if arr.shape == (4,):
        r0, r1, c0, c1 = (int(v) for v in arr)
        if not (0 <= r0 < r1 <= shape[0] and 0 <= c0 < c1 <= shape[1]):
            raise InputError(
                f"sky region box {tuple(int(v) for v in arr)}: expected (row0, row1, col0, col1) "
                f"with 0 <= row0 < row1 <= {shape[0]} and 0 <= col0 < col1 <= {shape[1]}"
            )
        m = np.zeros(shape, dtype=bool)
        m[r0:r1, c0:c1] = True
        return m, "box"
    raise InputError(
        f"sky region: expected an (H, W) mask of shape {tuple(shape)} or a "
        f"(row0, row1, col0, col1) box, got shape {arr.shape}"
    )


def find_shadow_region(
    frames,
    mask=None,
    saturated=None,
    *,
    min_pixels: int = 12,
    max_dynamic: float = 5.0,
    max_uniformity: float = 0.25,
) -> ShadowRegion | None:
    """Find a uniform region in shadow of the sun for the whole sequence (automatic Sec 6.7).

    A pixel the sun never reaches sees only the sky, so its luminance over the day follows the
    sky's own slow variation (95 %/5 % quantile ratio about 1.5-4), while a sunlit pixel goes
    from the low morning sun to noon. Candidates are pixels whose dynamic is within 30 % of the
    lowest tenth of the scene's dynamics and below ``max_dynamic``, whose time-mean is below a third of
    the scene's sunlit level and above the noise; the largest connected, spatially uniform
    group of them is the region.

    Parameters
    ----------
    frames : (F, H, W, 3) float32
        Linear radiance.
    mask : (H, W) bool, optional
        Where to look (e.g. the object); default everywhere.
    saturated : (F, H, W) bool, optional
        Clipped samples; pixels with any are not candidates.
    min_pixels : int
        Smallest acceptable region [pixels].
    max_dynamic : float
        Largest 95 %/5 % quantile luminance ratio of a shadow pixel [-].
    max_uniformity : float
        Largest spatial coefficient of variation of the region's mean luminance [-].

    Returns
    -------
    ShadowRegion or None
        None when the scene has no such region (every pixel is sunlit at some time).
    """
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    where = _mask_or_all(mask, (H, W))
    if saturated is not None:
        where = where & ~np.asarray(saturated, dtype=bool).any(axis=0)
    # Per-pixel luminance statistics over time in one pass (no (F, H, W) luminance copy).
    stats = _core.sky_time_stats(np.ascontiguousarray(frames, dtype=np.float32), [0.05, 0.95])
    peak, mean = stats["peak"], stats["mean"]
    lo, hi = stats["quantiles"][..., 0], stats["quantiles"][..., 1]
    noise = _noise_sigma(frames, where)
    ok = where & (lo > max(3.0 * noise, 1e-12))
    if ok.sum() < min_pixels:
        return None
    # High/low quantile ratio over the day: a flat surface lit all day goes from the low
    # morning sun to noon (ratio ~10), the sky alone changes by a factor ~2-4.
    dynamic = np.full((H, W), np.inf, dtype=np.float32)
    dynamic[ok] = hi[ok] / lo[ok]
    sunlit_level = np.quantile(peak[where], 0.95)
    low = np.quantile(dynamic[ok], 0.10)
    limit = min(max_dynamic, 1.3 * low + 3.0 * noise / max(np.median(lo[ok]), 1e-12))
    cand = ok & (dynamic <= limit) & (mean <= sunlit_level / 3.0)
    # Opening removes isolated pixels that happen to be dim (noise, thin shadow lines).
    cand = ndimage.binary_opening(cand, structure=np.ones((3, 3), bool)) & cand
    labels, n = ndimage.label(cand)
    if n == 0:
        return None
    sizes = np.bincount(labels.ravel())[1:]
    best = None
    for lab in np.argsort(sizes)[::-1][:8] + 1:
        if sizes[lab - 1] < min_pixels:
            break
        region = labels == lab
        m = mean[region]
        centre = np.median(m)
        # Keep the pixels near the region's typical colour: a uniform region (Sec 6.7).
        spread = _robust_sigma(m)
        keep = region & (np.abs(mean - centre) <= max(3.0 * spread, 3.0 * noise, 1e-6 * centre))
        if keep.sum() < min_pixels:
            continue
        uni = float(np.std(mean[keep]) / max(np.mean(mean[keep]), 1e-12))
        if uni <= max_uniformity:
            best = ShadowRegion(
                mask=keep,
                source="auto",
                dynamic=float(np.median(dynamic[keep])),
                uniformity=uni,
            )
            break
    return best


@dataclass
class ConstantSky:
    """The thesis's sky term K_sky (Sec 6.3, EQ46-EQ47) and the region's time profile.

    Attributes
    ----------
    rgb : (3,) float32
        K_sky: the mean colour of the shadow region over all frames [frame units] (EQ47
        subtracts it from every pixel).
    profile : (F, 3) float32
        The region's per-frame mean colour divided by ``rgb`` (mean 1 over frames): how the sky
        changes during the day. All ones for a sky that does not change.
    spread : (3,) float32
        Standard deviation of the region's pixel colours (the thesis reports it as "variance").
    region : ShadowRegion
        The region used.
    """

    rgb: np.ndarray
    profile: np.ndarray
    spread: np.ndarray
    region: ShadowRegion

    def frame_term(self, f: int) -> np.ndarray:
        """Sky colour subtracted at frame ``f``, (3,) [frame units]: ``rgb * profile[f]``."""
        return (self.rgb * self.profile[f]).astype(np.float32)


def constant_sky(frames, region=None, mask=None, saturated=None) -> ConstantSky:
    """The constant sky colour K_sky from a region in shadow (thesis Sec 6.3).

    Parameters
    ----------
    frames : (F, H, W, 3) float32
        Linear radiance.
    region : (H, W) bool mask, (row0, row1, col0, col1) box [pixels], ShadowRegion, or None
        The shadow region; None finds one with `find_shadow_region`.
    mask : (H, W) bool, optional
        Object mask for the automatic search.
    saturated : (F, H, W) bool, optional
        Clipped samples, ignored.

    Returns
    -------
    ConstantSky

    Raises
    ------
    DegenerateSceneError
        No region given and none found.
    InputError
        A given region is malformed or empty.
    """
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    if region is None:
        found = find_shadow_region(frames, mask=mask, saturated=saturated)
        if found is None:
            raise DegenerateSceneError(
                "no uniform region in shadow of the sun found for the sky colour; give one "
                "(sky region mask or box) or use sky model per-pixel or none"
            )
        reg = found
    else:
        m, src = _region_from(region, (H, W))
        if m.sum() == 0:
            raise InputError("sky region: the given region has no pixels; give a non-empty one")
        lum = _luminance(frames)[:, m]
        lo = np.quantile(lum, 0.05, axis=0)
        dyn = float(np.median(np.quantile(lum, 0.95, axis=0) / np.maximum(lo, 1e-12)))
        mm = lum.mean(axis=0)
        reg = ShadowRegion(
            mask=m,
            source=src,
            dynamic=dyn,
            uniformity=float(np.std(mm) / max(np.mean(mm), 1e-12)),
        )
    sel = reg.mask
    if saturated is not None:
        sat = np.asarray(saturated, dtype=bool)[:, sel]  # (F, N)
    else:
        sat = np.zeros((F, int(sel.sum())), dtype=bool)
    samples = frames[:, sel, :].astype(np.float64)  # (F, N, 3)
    w = (~sat)[..., None].astype(np.float64)
    per_frame = (samples * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1.0)  # (F, 3)
    rgb = per_frame.mean(axis=0)
    if not np.all(np.isfinite(rgb)):
        raise DegenerateSceneError("sky region: all of its samples are saturated; give another")
    profile = np.where(rgb > 0, per_frame / np.where(rgb > 0, rgb, 1.0), 1.0)
    spread = samples.mean(axis=0).std(axis=0)
    return ConstantSky(
        rgb=rgb.astype(np.float32),
        profile=profile.astype(np.float32),
        spread=spread.astype(np.float32),
        region=reg,
    )


# ---------------------------------------------------------------------------------------------
# Shadow frames from a fitted normal
# ---------------------------------------------------------------------------------------------


def shadow_frames(
    normals,
    sun_cam,
    *,
    frames=None,
    albedo=None,
    irradiance=None,
    mask=None,
    saturated=None,
    sky_luminance=None,
    sky_luminance_factors=None,
    uncertainty_deg=None,
    max_over_sky: float = 3.0,
    attached_margin_deg: float = 3.0,
    cast_ratio: float = 0.3,
    min_lit_cos: float = 0.2,
) -> np.ndarray:
    """Frames of each pixel in attached or cast shadow of the sun, (F, H, W) bool.

    Attached shadow: ``n . s < -sin(attached_margin_deg)`` (the margin keeps frames near the
    terminator, where a small normal error flips the answer, out of the set). Cast shadow
    (needs ``frames`` and ``albedo``): the model predicts a clearly lit pixel
    (``n . s >= min_lit_cos``) but the observed luminance is below ``cast_ratio`` of the
    predicted sun-diffuse luminance — something blocks the sun.

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals, OpenCV camera frame; NaN = unknown (never a shadow frame).
    sun_cam : (F, 3) float
        Unit vectors toward the sun, camera frame.
    frames : (F, H, W, 3) float, optional
        Observed radiance, for cast shadows.
    albedo : (H, W) or (H, W, 3) float, optional
        Sun-diffuse albedo so that luminance = albedo * irradiance[f] * (n . s), for cast shadows.
    irradiance : (F,) float, optional
        Per-frame sun irradiance (relative); default ones.
    mask : (H, W) bool, optional
        Pixels to consider.
    saturated : (F, H, W) bool, optional
        Clipped samples are never shadow frames.
    sky_luminance : float or (H, W) or (F, H, W), optional
        Sky luminance still in ``frames`` (e.g. of `constant_sky`), removed before the cast
        shadow test; default 0 (frames already without sky).
    sky_luminance_factors : ((F, J), (H, W, J)) float, optional
        The same as a low-rank product ``sum_j u[f, j] v[h, w, j]`` (e.g. an isotropic sky and
        ground bounce: J = 2), without an (F, H, W) array; instead of ``sky_luminance``.
    uncertainty_deg : (H, W) float, optional
        Per-pixel normal uncertainty [degrees]; twice it is added to the attached margin, so
        that an uncertain normal does not turn lit frames into "shadow" ones.
    max_over_sky : float
        With ``sky_luminance`` and ``frames``: a shadow sample brighter than this many times
        the expected sky (plus 3 noise sigma) is lit after all (a wrong normal), and dropped.
    attached_margin_deg : float
        [degrees] below the terminator.
    cast_ratio : float
        Observed / predicted luminance under which a lit frame is a cast shadow [-].
    min_lit_cos : float
        Smallest ``n . s`` at which a cast shadow is tested [-].

    Returns
    -------
    (F, H, W) bool
    """
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    sun = np.ascontiguousarray(sun_cam, dtype=np.float32)
    H, W, _ = normals.shape
    F = sun.shape[0]
    where = _mask_or_all(mask, (H, W)) & np.all(np.isfinite(normals), axis=-1)
    margin = np.full((H, W), float(attached_margin_deg))
    if uncertainty_deg is not None:
        margin = margin + 2.0 * np.nan_to_num(np.asarray(uncertainty_deg, float), nan=45.0)
    margin_sin = np.sin(np.radians(np.clip(margin, 0.0, 60.0))).astype(np.float32)
    kw: dict = {}
    if frames is not None:
        kw["frames"] = np.ascontiguousarray(frames, dtype=np.float32)
        if sky_luminance is not None and sky_luminance_factors is not None:
            raise InputError("shadow_frames: give sky_luminance or sky_luminance_factors, not both")
        if sky_luminance_factors is not None:
            u, v = sky_luminance_factors
            kw["sky_u"] = np.ascontiguousarray(u, dtype=np.float32)
            kw["sky_v"] = np.ascontiguousarray(v, dtype=np.float32)
        elif sky_luminance is not None:
            sl = np.asarray(sky_luminance, dtype=np.float32)
            if sl.ndim == 0:  # one level everywhere: rank one, no (F, H, W) array
                kw["sky_u"] = np.full((F, 1), float(sl), np.float32)
                kw["sky_v"] = np.ones((H, W, 1), np.float32)
            elif sl.shape == (H, W):
                kw["sky_u"] = np.ones((F, 1), np.float32)
                kw["sky_v"] = np.ascontiguousarray(sl[..., None])
            else:
                kw["sky_luminance"] = np.ascontiguousarray(np.broadcast_to(sl, (F, H, W)))
        if "sky_u" in kw or "sky_luminance" in kw:
            kw["noise"] = _noise_sigma(kw["frames"], where)
        if albedo is not None:
            alb = np.asarray(albedo, dtype=np.float32)
            if alb.ndim == 3:
                alb = np.tensordot(alb, _LUMA, axes=([-1], [0]))
            kw["albedo"] = np.ascontiguousarray(alb, dtype=np.float32)
    if saturated is not None:
        kw["saturated"] = np.ascontiguousarray(saturated, dtype=bool)
    E = np.ones(F, np.float32) if irradiance is None else np.asarray(irradiance, np.float32)
    return _core.sky_shadow_frames(
        normals,
        sun,
        where,
        margin_sin,
        np.ascontiguousarray(E, dtype=np.float32),
        max_over_sky=float(max_over_sky),
        cast_ratio=float(cast_ratio),
        min_lit_cos=float(min_lit_cos),
        **kw,
    )


# ---------------------------------------------------------------------------------------------
# Per-pixel sky: a_f (x) b_p on the shadow frames
# ---------------------------------------------------------------------------------------------


@dataclass
class PerPixelSky:
    """Per-pixel sky ``S(f, p) = profile[f] * albedo_visibility[p]`` (channel-wise).

    Attributes
    ----------
    profile : (F, 3) float32
        Sky intensity profile shared by all pixels, mean 1 over frames per channel.
    albedo_visibility : (H, W, 3) float32
        Per-pixel sky term averaged over the day [frame units]: the product of the pixel's
        albedo and its view of the sky (and ground); NaN where the pixel has fewer than
        ``min_frames`` shadow frames.
    count : (H, W) int32
        Shadow frames used per pixel.
    residual_rms : float
        Robust RMS of the fit on the shadow observations [frame units].
    """

    profile: np.ndarray
    albedo_visibility: np.ndarray
    count: np.ndarray
    residual_rms: float


def _subsample(sel: np.ndarray, max_n: int, seed: int = 0) -> np.ndarray:
    """``sel`` with at most ``max_n`` True entries kept (a fixed random subset)."""
    if int(sel.sum()) <= max_n:
        return sel
    out = np.zeros(sel.shape, dtype=bool)
    fi, pix = _subsample_indices(sel, max_n, seed)
    out.reshape(sel.shape[0], -1)[fi, pix] = True
    return out


def _subsample_indices(sel, max_n: int, seed: int = 0, where=None, exclude=None):
    """The entries `_subsample` keeps, as indices ``(frame, flat pixel)`` in frame-major
    order (``np.nonzero`` order), without building the (F, H, W) masks.

    ``sel`` (F, H, W) bool; the entries used are ``sel & where[None] & ~exclude`` (``where``
    (H, W) and ``exclude`` (F, H, W) optional), combined frame by frame. The same random
    subset as ``_subsample`` of the combined mask (same generator calls).
    """
    F = sel.shape[0]
    w = None if where is None else np.asarray(where, bool).reshape(-1)
    idx = []
    for f in range(F):
        m = np.asarray(sel[f], bool).reshape(-1)
        if w is not None:
            m = m & w
        if exclude is not None:
            m = m & ~np.asarray(exclude[f], bool).reshape(-1)
        idx.append(np.flatnonzero(m))
    n = sum(i.size for i in idx)
    if n > max_n:
        # Bernoulli thinning (about max_n kept) of the True entries only, frame by frame: far
        # cheaper than a permutation of n indices or a random number for every sample.
        rng = np.random.default_rng(seed)
        idx = [i[rng.random(i.size, dtype=np.float32) < (max_n / n)] for i in idx]
    fi = np.concatenate([np.full(i.size, f, np.intp) for f, i in enumerate(idx)])
    return fi, np.concatenate(idx).astype(np.intp, copy=False)


def _tukey(r: np.ndarray, scale: float, c: float = 4.685) -> np.ndarray:
    u = r / max(scale * c, 1e-12)
    return np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)


def fit_per_pixel_sky(
    frames,
    shadow,
    mask=None,
    saturated=None,
    *,
    profile=None,
    min_frames: int = 3,
    iterations: int = 6,
) -> PerPixelSky:
    """Rank-1 robust fit of the sky on the shadow frames: ``I(f, p, c) = a(f, c) b(p, c)``.

    Alternating weighted least squares over the observed (shadow, unclipped) samples with Tukey
    reweighting, so that penumbra and mis-detected frames (positive outliers) lose their weight.
    The profile is normalised to mean 1 per channel; frames with no shadow sample take the
    profile by interpolation over time (or from ``profile`` if given).

    Parameters
    ----------
    frames : (F, H, W, 3) float
        Radiance (raw frames: in shadow, only the sky contributes).
    shadow : (F, H, W) bool
        Shadow frames per pixel (e.g. from `shadow_frames`).
    mask : (H, W) bool, optional
        Pixels to fit.
    saturated : (F, H, W) bool, optional
        Clipped samples, ignored.
    profile : (F,) or (F, 3) float, optional
        Starting profile (e.g. `ConstantSky.profile` or a clear-sky diffuse irradiance); kept
        fixed when no pixel has shadow samples in enough frames to estimate it.
    min_frames : int
        Fewest shadow frames for a pixel's own estimate.
    iterations : int
        Alternations.

    Returns
    -------
    PerPixelSky
    """
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    shadow = np.asarray(shadow, dtype=bool)
    if shadow.shape != (F, H, W):
        raise InputError(f"shadow: expected shape {(F, H, W)}, got {shadow.shape}")
    where = _mask_or_all(mask, (H, W))
    obs = shadow & where[None]
    if saturated is not None:
        obs &= ~np.asarray(saturated, dtype=bool)
    count_all = obs.sum(axis=0)
    pix = count_all >= min_frames  # (H, W)
    idx = np.flatnonzero(pix)
    P = idx.size
    b_map = np.full((H, W, 3), np.nan, dtype=np.float32)
    count = np.where(pix, count_all, 0).astype(np.int32)
    if profile is None:
        a = np.ones((F, 3))
    else:
        a = np.broadcast_to(np.asarray(profile, dtype=np.float64).reshape(F, -1), (F, 3)).copy()
        a /= np.maximum(a.mean(axis=0, keepdims=True), 1e-12)
    if P == 0:
        return PerPixelSky(a.astype(np.float32), b_map, count, float("nan"))
    vals = frames.reshape(F, H * W, 3)[:, idx, :].astype(np.float64)  # (F, P, 3)
    w0 = obs.reshape(F, H * W)[:, idx].astype(np.float64)[..., None]  # (F, P, 1)
    w = np.broadcast_to(w0, vals.shape).copy()
    frames_with_obs = w0[..., 0].sum(axis=1) >= max(3, min(10, P // 20 + 1))
    scale = 0.0
    for it in range(iterations):
        b = (w * a[:, None, :] * vals).sum(axis=0) / np.maximum(
            (w * a[:, None, :] ** 2).sum(axis=0), 1e-30
        )  # (P, 3)
        num = (w * b[None] * vals).sum(axis=1)
        den = (w * b[None] ** 2).sum(axis=1)
        a_new = a.copy()
        good = frames_with_obs & np.all(den > 0, axis=1)
        a_new[good] = num[good] / den[good]
        if good.sum() >= 2 and (~good).any():
            t = np.arange(F)
            for c in range(3):
                if profile is None:
                    a_new[~good, c] = np.interp(t[~good], t[good], a_new[good, c])
                else:
                    # Scale the given profile to the estimated one where both exist.
                    k = np.median(a_new[good, c] / np.maximum(a[good, c], 1e-12))
                    a_new[~good, c] = a[~good, c] * k
        if good.sum() >= 1:
            a = a_new / np.maximum(np.abs(a_new).mean(axis=0, keepdims=True), 1e-12)
        r = vals - a[:, None, :] * b[None]
        scale = _robust_sigma(r[w0[..., 0] > 0].ravel())
        if it < iterations - 1 and scale > 0:
            w = w0 * _tukey(r, scale)
    b = (w * a[:, None, :] * vals).sum(axis=0) / np.maximum(
        (w * a[:, None, :] ** 2).sum(axis=0), 1e-30
    )
    flat = b_map.reshape(H * W, 3)
    flat[idx] = b.astype(np.float32)
    return PerPixelSky(a.astype(np.float32), b_map, count, float(scale))


# ---------------------------------------------------------------------------------------------
# Normal-dependent sky model: spherical-harmonic irradiance per frame
# ---------------------------------------------------------------------------------------------


def sh_basis(normals, order: int = 1) -> np.ndarray:
    """Real spherical-harmonic basis of irradiance up to ``order`` (0, 1 or 2), (..., K).

    Unnormalised polynomial form: order 0 ``[1]``; order 1 adds ``[x, y, z]``; order 2 adds
    ``[xy, yz, xz, x^2 - y^2, 3 z^2 - 1]`` (K = 1, 4, 9). The span of each order is invariant
    under rotation, so the camera frame serves as well as ENU. The irradiance a Lambertian
    surface receives from any distant light is within a few per cent of its order-2 expansion
    (Ramamoorthi & Hanrahan 2001), within about 10 % of order 1.
    """
    n = np.asarray(normals, dtype=np.float64)
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    cols = [np.ones_like(x)]
    if order >= 1:
        cols += [x, y, z]
    if order >= 2:
        cols += [x * y, y * z, x * z, x * x - y * y, 3.0 * z * z - 1.0]
    return np.stack(cols, axis=-1)


def _sh_terms(normals, order: int):
    """The columns of `sh_basis` one at a time, float64 (..., ): no (..., K) array."""
    n = np.asarray(normals)
    x, y, z = (n[..., i].astype(np.float64) for i in range(3))
    yield np.ones_like(x)
    if order >= 1:
        yield x
        yield y
        yield z
    if order >= 2:
        yield x * y
        yield y * z
        yield x * z
        yield x * x - y * y
        yield 3.0 * z * z - 1.0


def _sh_irradiance(normals, coeffs) -> np.ndarray:
    """``sh_basis(normals) @ coeffs`` for coeffs (K, 3), (..., 3) float64, accumulated term by
    term (an order-2 basis of a 1 MP image is 72 MB, twice over while it is stacked)."""
    coeffs = np.asarray(coeffs, dtype=np.float64)
    order = {1: 0, 4: 1, 9: 2}[coeffs.shape[0]]
    out = None
    for k, yk in enumerate(_sh_terms(normals, order)):
        term = yk[..., None] * coeffs[k]
        out = term if out is None else out + term
    return out


@dataclass
class NormalSkyModel:
    """Sky (and ground bounce) irradiance as a function of the normal, per frame, for all pixels.

    ``S(f, p, c) = albedo(p, c) * scale(p) * sum_k coeffs[f, k, c] Y_k(n_p)``, Y = `sh_basis`.
    The coefficients describe the whole environment seen by the object except the sun's disc:
    the sky dome, its brightening around the sun and at the horizon, and the ground's bounce
    (directions below the horizon); they change frame by frame. Occlusion by other objects is
    not modelled; the per-pixel ``scale`` (from the pixel's own shadow frames) absorbs it.

    Attributes
    ----------
    coeffs : (F, K, 3) float32
        Per-frame irradiance coefficients per channel [frame units per unit albedo].
    order : int
        Spherical-harmonic order (K = 1, 4 or 9).
    residual_rms : float
        Robust RMS of the fit on the shadow observations [frame units].
    """

    coeffs: np.ndarray
    order: int
    residual_rms: float

    def frame_term(self, f: int, normals, albedo, scale=None, basis=None) -> np.ndarray:
        """Sky term at frame ``f``, (H, W, 3) float32 [frame units].

        ``basis`` is ``sh_basis(normals, order)`` if already computed (saves time per frame).
        """
        Y = sh_basis(np.nan_to_num(normals), self.order) if basis is None else basis
        irr = Y @ self.coeffs[f].astype(Y.dtype)  # (H, W, 3)
        alb = np.asarray(albedo, dtype=np.float32)
        alb = alb[..., None] if alb.ndim == 2 else alb
        out = alb * irr
        if scale is not None:
            out = out * np.asarray(scale, np.float64)[..., None]
        return np.nan_to_num(out).astype(np.float32)

    def mean_term(self, normals, albedo, scale=None) -> np.ndarray:
        """Sky term averaged over frames, (H, W, 3) float32 [frame units].

        Evaluated in blocks of rows (every step is per pixel, so the values are the same):
        whole, its float64 temporaries were ~120 MB at 1 MP, the sky refinement's peak.
        """
        coeffs = self.coeffs.mean(axis=0)
        normals = np.asarray(normals)
        albedo = np.asarray(albedo)
        out = np.empty(normals.shape[:-1] + (3,), np.float32)
        rows = max(1, 65536 // max(1, int(np.prod(normals.shape[1:-1]))))
        for r0 in range(0, normals.shape[0], rows):
            r = slice(r0, r0 + rows)
            irr = _sh_irradiance(np.nan_to_num(normals[r]), coeffs)
            alb = np.asarray(albedo[r], dtype=np.float64)
            alb = alb[..., None] if alb.ndim == normals.ndim - 1 else alb
            block = alb * irr
            if scale is not None:
                sc = np.asarray(scale, np.float64)
                block = block * (sc[r] if sc.ndim else sc)[..., None]
            out[r] = np.nan_to_num(block)
        return out

    def predict(self, fi, yi, xi, normals, albedo, scale=None) -> np.ndarray:
        """Sky at samples (frame fi, row yi, column xi), (N, 3) [frame units]."""
        normals = np.asarray(normals)
        alb_all = np.asarray(albedo)
        alb_all = alb_all[..., None] if alb_all.ndim == 2 else alb_all
        out = np.empty((len(fi), 3))
        # Gathers by flat pixel index where the maps allow (the same values, faster).
        n_rows, a_rows = _flat_rows(normals, 1), _flat_rows(alb_all, 1)
        W = normals.shape[1]
        step = 1 << 20  # bounded memory for large images
        for a in range(0, len(fi), step):
            sl = slice(a, a + step)
            pix = yi[sl] * W + xi[sl]
            n_s = normals[yi[sl], xi[sl]] if n_rows is None else np.take(n_rows, pix, axis=0)
            Y = sh_basis(np.nan_to_num(n_s), self.order)  # (n, K)
            irr = np.einsum("nk,nkc->nc", Y, self.coeffs[fi[sl]].astype(np.float64))
            a_s = alb_all[yi[sl], xi[sl]] if a_rows is None else np.take(a_rows, pix, axis=0)
            o = a_s.astype(np.float64) * irr
            if scale is not None:
                o = o * np.asarray(scale, np.float64)[yi[sl], xi[sl], None]
            out[sl] = o
        return out


def fit_normal_sky_model(
    frames,
    shadow,
    normals,
    albedo,
    *,
    order: int = 1,
    profile=None,
    mask=None,
    saturated=None,
    pixel_subset=None,
    scale=None,
    ridge: float = 5.0,
    max_samples: int = 200_000,
) -> NormalSkyModel | None:
    """Fit `NormalSkyModel` on the shadow observations of all pixels.

    Two steps per channel, each robust (Tukey reweighting): (1) a day-constant environment times
    the sky profile, ``coeffs[f] = profile[f] * G``, by least squares over every shadow sample;
    (2) per frame, ridge regression of that frame's samples toward ``profile[f] * G`` with a
    weight worth ``ridge`` samples, so that frames with few or similar shadow normals stay near
    the day's environment while well-sampled frames follow the sun's motion (circumsolar sky,
    ground bounce growing with the sun's elevation).

    Parameters
    ----------
    frames : (F, H, W, 3) float
    shadow : (F, H, W) bool
    normals : (H, W, 3) float
        Unit normals, camera frame (from a first normal fit).
    albedo : (H, W) or (H, W, 3) float
        Diffuse albedo per pixel (frame units at unit sun irradiance; a common scale is absorbed
        by the coefficients).
    order : {0, 1, 2}
        Spherical-harmonic order.
    profile : (F,) or (F, 3), optional
        Day profile of the sky for step 1; default ones.
    mask, saturated, pixel_subset : optional
        Samples to use (``pixel_subset`` for held-out evaluation).
    scale : (H, W), optional
        Per-pixel multiplier (visibility) applied to the albedo.
    ridge : float
        Weight of the day environment in the per-frame step [samples].
    max_samples : int
        At most this many shadow samples are used (a fixed random subset; the model has only
        F K 3 unknowns).

    Returns
    -------
    NormalSkyModel or None
        None when there are fewer than 3 K usable samples.
    """
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    n = np.asarray(normals, dtype=np.float32)
    alb = np.asarray(albedo, dtype=np.float32)
    if alb.ndim == 2:
        alb = np.repeat(alb[..., None], 3, axis=-1)
    where = _mask_or_all(mask, (H, W)) & _all_finite(n) & _all_finite(alb)
    if pixel_subset is not None:
        where &= np.asarray(pixel_subset, bool)
    # The samples, frame-major (fi sorted), without (F, H, W) temporaries.
    fi, pix = _subsample_indices(
        np.asarray(shadow, bool),
        max_samples,
        where=where,
        exclude=None if saturated is None else np.asarray(saturated, bool),
    )
    K = {0: 1, 1: 4, 2: 9}[int(order)]
    if fi.size < 3 * K:
        return None
    a = np.ones((F, 3)) if profile is None else np.asarray(profile, float).reshape(F, -1)
    a = np.ascontiguousarray(np.broadcast_to(a, (F, 3)), dtype=np.float64)
    # One gather of the samples' colours, albedos (times the scale) and normals; the robust
    # fits run in Rust (`_core.sky_fit_normal_model`, the same arithmetic: ~10x faster than the
    # numpy passes over the (N, K) design it replaces, 1 MP bench).
    vals = frames.reshape(-1, 3)[fi * (H * W) + pix].astype(np.float64)  # (N, 3)
    albs = alb.reshape(-1, 3)[pix].astype(np.float64)
    if scale is not None:
        albs *= np.asarray(scale, float).reshape(-1)[pix][:, None]
    coeffs, rms = _core.sky_fit_normal_model(
        np.ascontiguousarray(vals),
        np.ascontiguousarray(albs),
        np.ascontiguousarray(n.reshape(-1, 3)[pix], dtype=np.float64),
        np.ascontiguousarray(fi, dtype=np.int64),
        a,
        int(order),
        float(ridge),
    )
    return NormalSkyModel(coeffs=coeffs.astype(np.float32), order=int(order), residual_rms=rms)


def _own_scale(frames, obs, model, normals, albedo, min_frames, saturated=None) -> np.ndarray:
    """Per-pixel multiplier of a `NormalSkyModel` from the pixel's own shadow frames, (H, W).

    ``scale = sum I P / sum P^2`` over the pixel's shadow samples (all channels), P the model's
    prediction; one robust pass drops samples beyond 3 sigma. NaN where fewer than
    ``min_frames`` samples or no prediction; clipped to [0, 3].
    """
    o = obs if saturated is None else obs & ~np.asarray(saturated, bool)
    alb = np.asarray(albedo, dtype=np.float32)
    if alb.ndim == 2:
        alb = np.repeat(alb[..., None], 3, axis=-1)
    return _core.sky_own_scale(
        np.ascontiguousarray(frames, dtype=np.float32),
        np.ascontiguousarray(o, dtype=bool),
        np.ascontiguousarray(normals, dtype=np.float32),
        np.ascontiguousarray(alb),
        np.ascontiguousarray(model.coeffs, dtype=np.float32),
        int(model.order),
        int(min_frames),
    )


# ---------------------------------------------------------------------------------------------
# Model selection and the estimate the pipeline uses
# ---------------------------------------------------------------------------------------------


@dataclass
class SkyEstimate:
    """The sky term chosen for a scene.

    ``S(f, p)`` is ``profile[f] * term[p]`` for the constant and the rank-1 per-pixel fit, and
    ``albedo(p) * scale(p) * SH(n_p) . coeffs[f]`` where a `NormalSkyModel` is used; `frame_term`
    evaluates either.

    Attributes
    ----------
    model : str
        One of `SKY_MODELS`.
    profile : (F, 3) float32
        Sky intensity profile over the day, mean 1 per channel (for the normal model: of the
        mean sky term over the mask).
    term : (H, W, 3) float32
        Sky term per pixel averaged over the day [frame units]; NaN outside the mask; 0 where the
        model is ``"none"``.
    source : (H, W) uint8
        Where each pixel's term comes from: 0 none, 1 constant, 2 own shadow frames (rank-1 fit,
        or the normal model scaled by the pixel's own shadow frames), 3 normal-dependent model,
        4 the nearest source-2/3 pixel's term (pixels without a normal, when the constant's
        held-out RMS is over 3x the chosen model's).
    scale : (H, W) float32 or None
        Per-pixel multiplier of the normal model (1 where the pixel has no shadow frames).
    constant : ConstantSky or None
        The thesis's constant (when a shadow region exists).
    normal_model : NormalSkyModel or None
    scores : dict
        Held-out RMS residual [frame units] on the shadow observations per candidate model.
    reason : str
        Why this model was chosen (one sentence, for report.json).
    noise_sigma : float
        Noise level of the frames [frame units] (for the bound of `bounded_frame_term`).
    """

    model: str
    profile: np.ndarray
    term: np.ndarray
    source: np.ndarray
    constant: ConstantSky | None = None
    normal_model: NormalSkyModel | None = None
    scale: np.ndarray | None = None
    scores: dict = field(default_factory=dict)
    reason: str = ""
    noise_sigma: float = 0.0
    _normals: np.ndarray | None = None
    _albedo: np.ndarray | None = None
    _basis: np.ndarray | None = None

    def frame_term(self, f: int) -> np.ndarray:
        """Sky at frame ``f``, (H, W, 3) float32 [frame units]; 0 where unknown."""
        t = np.nan_to_num(self.term) * self.profile[f][None, None]
        if self.normal_model is not None and self._normals is not None:
            nm = (self.source == SOURCE_NORMAL_MODEL) | (self.source == SOURCE_OWN_SHADOW)
            if nm.any():
                if self._basis is None:
                    self._basis = sh_basis(self._normals, self.normal_model.order).astype(
                        np.float32
                    )
                full = self.normal_model.frame_term(
                    f,
                    self._normals,
                    np.nan_to_num(self._albedo),
                    scale=self.scale,
                    basis=self._basis,
                )
                t[nm] = full[nm]
        return t.astype(np.float32)

    def frame_term_at(self, idx) -> Callable[..., np.ndarray]:
        """`frame_term` at flat pixel indices ``idx`` only: ``at(f)`` gives (len(idx), 3) float32,
        ``frame_term(f).reshape(-1, 3)[idx]``; ``at(f, rows)`` the same at positions ``rows``
        of ``idx`` alone (``at(f)[rows]``). The frame-invariant parts (the term, the normal
        model's basis, albedo and scale at those pixels) are gathered once, so a pass over the
        frames costs O(len(idx)) per frame (O(len(rows)) with ``rows``) instead of several
        full-image temporaries."""
        idx = np.asarray(idx, np.intp)
        term = np.nan_to_num(np.asarray(self.term).reshape(-1, 3)[idx])
        profile = self.profile
        model = self.normal_model
        nm_pos = None  # positions in idx of the normal model's pixels
        if model is not None and self._normals is not None:
            nm = (self.source == SOURCE_NORMAL_MODEL) | (self.source == SOURCE_OWN_SHADOW)
            nm = nm.reshape(-1)[idx]
            if nm.any():
                nm_pos = np.flatnonzero(nm)
                rows_nm = idx[nm_pos]
                if self._basis is not None:
                    basis = self._basis.reshape(-1, self._basis.shape[-1])[rows_nm]
                else:
                    normals = np.asarray(self._normals).reshape(-1, 3)[rows_nm]
                    basis = sh_basis(normals, model.order).astype(np.float32)
                alb = np.asarray(np.nan_to_num(self._albedo), dtype=np.float32)
                alb = alb[..., None] if alb.ndim == 2 else alb
                alb = alb.reshape(-1, alb.shape[-1])[rows_nm]
                scale = None
                if self.scale is not None:
                    scale = np.asarray(self.scale, np.float64).reshape(-1)[rows_nm]
                # position in idx -> row of the gathered arrays (-1: not the model's pixel)
                nm_row = np.full(idx.size, -1, np.intp)
                nm_row[nm_pos] = np.arange(nm_pos.size)

        def model_term(f: int, g) -> np.ndarray:
            # NormalSkyModel.frame_term's arithmetic on the gathered rows ``g`` (it cannot be
            # called on them: an (N, 3) albedo would read as a grey (H, W) one)
            if isinstance(g, slice):
                out = alb[g] * (basis[g] @ model.coeffs[f].astype(basis.dtype))
                if scale is not None:
                    out = out * scale[g][:, None]
            else:
                out = take_rows(alb, g) * (
                    take_rows(basis, g) @ model.coeffs[f].astype(basis.dtype)
                )
                if scale is not None:
                    out = out * np.take(scale, g)[:, None]
            return np.nan_to_num(out, copy=False)

        def at(f: int, rows=None) -> np.ndarray:
            if rows is None:
                t = term * profile[f][None]
                if nm_pos is not None:
                    put_rows(t, nm_pos, model_term(f, slice(None)))
            else:
                t = take_rows(term, rows) * profile[f][None]
                if nm_pos is not None:
                    g = nm_row[rows]
                    use = g >= 0
                    if use.any():
                        t[use] = model_term(f, g[use])
            return t.astype(np.float32, copy=False)

        return at

    def bounded_frame_term(self, f: int, frame) -> np.ndarray:
        """`frame_term` clipped to what light allows: ``0 <= S <= I + 3 sigma``.

        The sun only adds light, so no pixel can hold more sky than it shows; the bound keeps
        a model evaluated far from its data (an extreme albedo or normal) from removing
        signal that is not there.
        """
        t = self.frame_term(f)
        upper = np.asarray(frame, np.float32) + 3.0 * float(self.noise_sigma)
        return np.clip(t, 0.0, np.maximum(upper, 0.0)).astype(np.float32)

    def kernel_field(self) -> dict:
        """The sky term as the arrays `solargonio._core.sky_subtract` evaluates (``frame_term``
        of every frame, without building it)."""
        d = {
            "profile": np.ascontiguousarray(self.profile, dtype=np.float32),
            "term": np.ascontiguousarray(self.term, dtype=np.float32),
        }
        if self.normal_model is not None and self._normals is not None:
            nm = (self.source == SOURCE_NORMAL_MODEL) | (self.source == SOURCE_OWN_SHADOW)
            if nm.any():
                alb = np.nan_to_num(np.asarray(self._albedo, dtype=np.float32))
                if alb.ndim == 2:
                    alb = np.repeat(alb[..., None], 3, axis=-1)
                d.update(
                    coeffs=np.ascontiguousarray(self.normal_model.coeffs, dtype=np.float32),
                    order=int(self.normal_model.order),
                    normals=np.ascontiguousarray(self._normals, dtype=np.float32),
                    albedo=np.ascontiguousarray(alb),
                    scale=None
                    if self.scale is None
                    else np.ascontiguousarray(self.scale, dtype=np.float32),
                    use_model=np.ascontiguousarray(nm),
                )
        return d

    def subtract(self, frames, out=None) -> np.ndarray:
        """``frames - S`` frame by frame (``out=frames`` works in place), float32; S is
        `bounded_frame_term` (evaluated per pixel in Rust, no per-frame temporaries)."""
        frames = np.asarray(frames)
        if out is None:
            out = np.array(frames, dtype=np.float32, copy=True)
        elif out is not frames:
            out[...] = frames
        if self.model == "none":
            return out
        if out.dtype != np.float32 or not out.flags.c_contiguous:
            raise InputError("subtract: out must be a C-contiguous float32 (F, H, W, 3) array")
        _core.sky_subtract(out, self.kernel_field(), noise_sigma=float(self.noise_sigma))
        return out

    def subtract_residual(self, frames, previous: SkyEstimate, extra=None) -> None:
        """Remove this estimate as a residual of ``previous`` from ``frames`` in place (and
        from ``extra``, e.g. the diffuse component, when given).

        The residual may be negative (``previous`` removed too much), never below minus what
        ``previous`` removed (its unbounded `frame_term`) less 3 sigma, never more than the
        pixel shows (``max(I, 0) + 3 sigma``); sigma is this estimate's ``noise_sigma``.
        """
        if self.model == "none":
            return
        _core.sky_subtract(
            frames,
            self.kernel_field(),
            previous=previous.kernel_field(),
            extra=extra,
            noise_sigma=float(self.noise_sigma),
        )

    def summary(self) -> dict:
        """JSON-ready description for report.json."""
        src = self.source
        d = {
            "model": self.model,
            "reason": self.reason,
            "heldout_rms": {
                k: (None if not np.isfinite(v) else float(v)) for k, v in self.scores.items()
            },
            "pixels_by_source": {
                "constant": int((src == SOURCE_CONSTANT).sum()),
                "own_shadow_frames": int((src == SOURCE_OWN_SHADOW).sum()),
                "normal_model": int((src == SOURCE_NORMAL_MODEL).sum()),
                "nearest_pixel": int((src == SOURCE_NEAREST).sum()),
            },
            "profile_rgb": np.round(self.profile, 5).tolist(),
        }
        if self.constant is not None:
            d["constant_rgb"] = [float(v) for v in self.constant.rgb]
            d["constant_region_pixels"] = self.constant.region.n_pixels
            d["constant_region_source"] = self.constant.region.source
        if self.normal_model is not None:
            d["normal_model_order"] = self.normal_model.order
            d["normal_model_day_coeffs"] = np.round(self.normal_model.coeffs.mean(0), 6).tolist()
        return d


def _heldout_split(obs: np.ndarray) -> np.ndarray:
    """Assign each shadow observation of a pixel alternately to fold 0 / 1 (by time rank)."""
    out = np.zeros(obs.shape, dtype=bool)
    odd = np.zeros(obs.shape[1:], dtype=bool)  # parity of the observations before frame f
    for f in range(obs.shape[0]):
        np.logical_and(obs[f], odd, out=out[f])
        odd ^= obs[f]
    return out


def estimate_sky(
    frames,
    *,
    method: str = "auto",
    region=None,
    mask=None,
    saturated=None,
    shadow=None,
    normals=None,
    albedo=None,
    prior_profile=None,
    min_frames: int = 3,
    tie_tolerance: float = 0.01,
    order: int | None = None,
    model_pixels=None,
) -> SkyEstimate:
    """Estimate the sky term of a timelapse and choose its model.

    Candidates (simplest first): ``none`` (no sky), ``constant`` (thesis Sec 6.3: K_sky of a
    shadow region, with that region's time profile), ``normal-model`` (`NormalSkyModel`: the
    environment's irradiance as spherical harmonics of the normal, per frame, shared by all
    pixels; needs ``normals`` and ``albedo``) and ``per-pixel`` (each pixel's own shadow frames:
    with normals, the normal model times a per-pixel visibility fitted on them; without, the
    rank-1 fit `fit_per_pixel_sky`). Pixels without enough shadow frames take the normal model
    (else the constant).

    Selection (``method="auto"``): held-out RMS residual (each sample's squared residual norm
    capped at three times the typical shadow brightness, so mis-detected lit samples do not
    swamp the comparison) on the shadow observations of the pixels that have some in both
    halves of their shadow frames (split alternately in time).
    The normal model is fitted on one checkerboard half of the pixels and scored on the other
    (orders 1 and 2 compete; the better is the candidate); the per-pixel fits use one time half
    and are scored on the other. The simplest model within ``tie_tolerance`` of the best wins.
    Without shadow observations only ``none`` and ``constant`` compete: a constant below three
    times the noise is no sky.

    Parameters
    ----------
    frames : (F, H, W, 3) float
        Raw radiance (before separation).
    method : {"auto", "none", "constant", "normal-model", "per-pixel"}
    region : mask, box or ShadowRegion, optional
        Shadow region for the constant; default found automatically.
    mask : (H, W) bool, optional
        Object pixels.
    saturated : (F, H, W) bool, optional
    shadow : (F, H, W) bool, optional
        Shadow frames (`shadow_frames`); needed by the per-pixel and normal models.
    normals, albedo : optional
        From a first normal fit ((H, W, 3) camera frame; (H, W) or (H, W, 3)).
    prior_profile : (F,) or (F, 3), optional
        Prior sky profile (e.g. pvlib clear-sky diffuse irradiance), used when the data cannot
        give one.
    min_frames : int
        Fewest shadow frames for a pixel's own estimate.
    tie_tolerance : float
        Relative held-out difference treated as a tie [-].
    order : {1, 2}, optional
        Spherical-harmonic order of the normal model; default chosen by held-out residual.
        With a given ``method`` and ``order`` nothing is scored (faster; ``scores`` empty).
    model_pixels : (H, W) bool, optional
        Pixels the shared normal-dependent model is fitted on (default: the whole mask). The
        term is still given at every mask pixel; `run_outdoor` leaves out the pixels whose
        first-fit normal disagrees with its neighbours when the level ground takes its own sky.

    Returns
    -------
    SkyEstimate
    """
    if method not in ("auto", *SKY_MODELS):
        raise ValueError(f"method: expected 'auto' or one of {SKY_MODELS}, got {method!r}")
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    where = _mask_or_all(mask, (H, W))
    model_where = where if model_pixels is None else where & np.asarray(model_pixels, bool)
    zeros_term = np.where(where[..., None], np.zeros((H, W, 3), np.float32), np.nan)
    zeros_term = zeros_term.astype(np.float32)
    if prior_profile is not None:
        prof0 = np.broadcast_to(np.asarray(prior_profile, float).reshape(F, -1), (F, 3)).copy()
        prof0 /= np.maximum(prof0.mean(axis=0, keepdims=True), 1e-12)
    else:
        prof0 = np.ones((F, 3))
    none_est = SkyEstimate(
        model="none",
        profile=prof0.astype(np.float32),
        term=zeros_term,
        source=np.zeros((H, W), np.uint8),
    )
    if method == "none":
        none_est.reason = "sky model 'none' requested"
        return none_est

    const = None
    const_err = ""
    try:
        const = constant_sky(
            frames,
            region=region,
            mask=None if region is not None else mask,
            saturated=saturated,
        )
    except DegenerateSceneError as err:
        if method == "constant" or region is not None:
            raise
        const_err = str(err)
    noise = _noise_sigma(frames, where)

    def const_estimate() -> SkyEstimate:
        term = np.where(where[..., None], const.rgb[None, None], np.nan).astype(np.float32)
        return SkyEstimate(
            model="constant",
            profile=const.profile.copy(),
            term=term,
            source=np.where(where, SOURCE_CONSTANT, SOURCE_NONE).astype(np.uint8),
            constant=const,
            noise_sigma=noise,
        )

    have_shadow = shadow is not None and np.asarray(shadow).any()
    have_normals = normals is not None and albedo is not None
    if method in ("per-pixel", "normal-model") and not have_shadow:
        raise InputError(
            f"sky model {method!r} needs shadow frames (a first normal fit); "
            "run the outdoor pipeline or pass shadow="
        )
    if method == "normal-model" and not have_normals:
        raise InputError("sky model 'normal-model' needs normals and albedo")

    if method == "constant":
        est = const_estimate()
        est.reason = "sky model 'constant' requested"
        return est

    if not have_shadow:
        # Before the first normal fit: only the region's evidence.
        if const is None:
            none_est.reason = f"no shadow region and no shadow frames ({const_err})"
            return none_est
        lum = float(const.rgb @ _LUMA)
        if lum <= 3.0 * noise:
            none_est.reason = (
                f"shadow region's sky luminance {lum:.3g} is within 3 sigma of the noise "
                f"({noise:.3g}): no sky to remove"
            )
            none_est.constant = const
            return none_est
        est = const_estimate()
        est.reason = "constant K_sky of the shadow region (no shadow frames to test others)"
        return est

    shadow = np.asarray(shadow, bool)
    obs = shadow & where[None]
    if saturated is not None:
        obs &= ~np.asarray(saturated, bool)
    if have_normals:
        normals = np.asarray(normals, np.float32)
        albedo = np.asarray(albedo, np.float32)
        obs &= _all_finite(normals)[None]
        alb_ok = np.isfinite(albedo) if albedo.ndim == 2 else _all_finite(albedo)
        obs &= alb_ok[None]
    # With a given method and order nothing is scored: no folds, no clip level (the sky
    # refinement's call; at 1 MP they were ~0.5 s of it).
    skip_scoring = method != "auto" and order is not None
    if skip_scoring:
        fold0 = fold1 = folds = None
    else:
        fold1 = _heldout_split(obs)
        fold0 = obs & ~fold1
        folds = (fold0, fold1)
    if const is not None:
        start_profile = const.profile
    elif prior_profile is not None:
        start_profile = prof0
    else:
        start_profile = None
    half_min = max(1, min_frames // 2)
    scores: dict[str, float] = {}
    if skip_scoring:
        sel_all = None
    else:
        scorable = (fold0.sum(0) >= half_min) & (fold1.sum(0) >= half_min)
        if const is not None and const.region.source == "auto":
            scorable &= ~const.region.mask
        sel_all = obs & scorable[None]

    # Bounded loss with one clip level for every candidate: shadow samples that were lit after
    # all (a wrong first-pass normal) would otherwise dominate every score alike and blur the
    # choice. The level is three times the typical shadow sample's brightness.
    if sel_all is not None and sel_all.any():
        # Frame by frame: the shadow samples of a 1 MP stack gathered at once are ~100 MB.
        vals = np.concatenate([_norm3(frames[f][sel_all[f]]) for f in range(F)])
        clip = 3.0 * float(np.median(vals)) + 3.0 * noise
        del vals
    else:
        clip = np.inf
    # Score on at most 300 000 of the scorable shadow samples (a fixed subset): enough for a 1 %
    # comparison. Held as indices (frame-major, the order of np.nonzero): each score selects
    # from them with a boolean vector, not with an (F, H, W) mask and its np.nonzero.
    if skip_scoring:
        ev_f = ev_y = ev_x = ev_pix = np.zeros(0, np.intp)
    else:
        ev_f, ev_pix = _subsample_indices(sel_all, 300_000, seed=1)
        ev_y, ev_x = np.divmod(ev_pix, W)
    ev_sample = ev_f * (H * W) + ev_pix  # flat (frame, pixel) index of each sample
    del sel_all
    frame_rows = _flat_rows(frames, 1)  # (F H W, 3) view for the gathers by flat index

    def sse(pred_fn, keep=None) -> tuple[float, int]:
        """Clipped squared residual sum and count over the evaluation samples ``keep``."""
        if keep is None:
            fi, yi, xi, flat = ev_f, ev_y, ev_x, ev_sample
        else:
            fi, yi, xi, flat = ev_f[keep], ev_y[keep], ev_x[keep], ev_sample[keep]
        if fi.size == 0:
            return 0.0, 0
        pred = pred_fn(fi, yi, xi)
        ok = _all_finite(pred)
        if frame_rows is not None:
            obs_ok = np.take(frame_rows, flat[ok], axis=0)
        else:
            obs_ok = frames[fi[ok], yi[ok], xi[ok]]
        r = obs_ok.astype(np.float64) - pred[ok]
        r2 = np.minimum(np.sum(r**2, axis=1), clip**2)
        return float(np.sum(r2)), int(ok.sum())

    def at_samples(a) -> np.ndarray:
        """An (F, H, W) or (H, W) array's values at the evaluation samples."""
        rows = _flat_rows(a, 0)
        if rows is None:
            return a[ev_f, ev_y, ev_x] if a.ndim == 3 else a[ev_y, ev_x]
        return np.take(rows, ev_sample if a.ndim == 3 else ev_pix)

    def rms(parts) -> float:
        tot = sum(p[0] for p in parts)
        cnt = sum(p[1] for p in parts)
        return float(np.sqrt(tot / cnt)) if cnt else float("nan")

    scores["none"] = rms([sse(lambda fi, yi, xi: np.zeros((fi.size, 3)))])
    if const is not None:
        scores["constant"] = rms([sse(lambda fi, yi, xi: const.rgb[None] * const.profile[fi])])
    best_order = order if skip_scoring and have_normals else None
    if have_normals and not skip_scoring:
        checker = (np.add.outer(np.arange(H), np.arange(W)) % 2).astype(bool)
        halves = (~checker, checker)
        half_models: dict[int, list] = {}
        for order in (1, 2):
            parts = []
            models = []
            for k in range(2):
                m = fit_normal_sky_model(
                    frames,
                    obs,
                    normals,
                    albedo,
                    order=order,
                    profile=start_profile,
                    mask=model_where,
                    pixel_subset=halves[k],
                )
                if m is None:
                    parts = []
                    break
                models.append(m)
                parts.append(
                    sse(
                        lambda fi, yi, xi, m=m: m.predict(fi, yi, xi, normals, albedo),
                        at_samples(halves[1 - k]),
                    )
                )
            scores[f"normal-model-order{order}"] = rms(parts) if parts else float("nan")
            half_models[order] = models
        o1 = scores.get("normal-model-order1", float("nan"))
        o2 = scores.get("normal-model-order2", float("nan"))
        if np.isfinite(o1) or np.isfinite(o2):
            best_order = 2 if (np.isfinite(o2) and not (o1 <= o2 * (1 + tie_tolerance))) else 1
            scores["normal-model"] = o2 if best_order == 2 else o1
        # Per-pixel: the same held-out normal model (fitted on the other pixel half) times each
        # pixel's visibility fitted on one time half of its shadow frames, scored on the other.
        if best_order is not None and len(half_models.get(best_order, [])) == 2:
            parts = []
            for k in range(2):
                m = half_models[best_order][k]
                other = halves[1 - k][None]
                for j in range(2):
                    scl = _own_scale(frames, folds[j] & other, m, normals, albedo, half_min)
                    scl = np.where(np.isfinite(scl), scl, 1.0)
                    parts.append(
                        sse(
                            lambda fi, yi, xi, m=m, scl=scl: m.predict(
                                fi, yi, xi, normals, albedo, scl
                            ),
                            at_samples(folds[1 - j]) & at_samples(halves[1 - k]),
                        )
                    )
            scores["per-pixel"] = rms(parts)
    elif not skip_scoring:
        parts = []
        for k in range(2):
            pp_k = fit_per_pixel_sky(
                frames, folds[k], mask=where, profile=start_profile, min_frames=half_min
            )
            keep = at_samples(folds[1 - k]) & at_samples(
                np.isfinite(pp_k.albedo_visibility[..., 0])
            )
            parts.append(
                sse(
                    lambda fi, yi, xi, pp_k=pp_k: pp_k.albedo_visibility[yi, xi] * pp_k.profile[fi],
                    keep,
                )
            )
        scores["per-pixel"] = rms(parts)

    candidates = {k: v for k, v in scores.items() if k in SKY_MODELS and np.isfinite(v)}
    n_eval = int(ev_f.size)
    # The held-out folds (2 (F, H, W) masks) are done with: free them before the final fits.
    del folds, fold0, fold1
    ev_f = ev_y = ev_x = None  # (the scores' closures hold them)
    if method == "auto":
        if not candidates or n_eval == 0:
            chosen = "constant" if const is not None else "none"
            why = "no scorable shadow observations (pixels with shadow frames in both halves)"
            if chosen == "none" and have_normals and best_order is not None:
                chosen = "normal-model"
                why += "; the normal-dependent model fitted on all shadow frames is used"
        else:
            best = min(candidates.values())
            chosen = next(
                m
                for m in SKY_MODELS
                if m in candidates and candidates[m] <= best * (1 + tie_tolerance) + 1e-12
            )
            why = (
                f"smallest held-out RMS on {n_eval} shadow samples "
                f"(simplest within {tie_tolerance:.0%} of the best {best:.4g})"
            )
    else:
        chosen = method
        why = f"sky model {method!r} requested"

    if const is None and const_err:
        # Auto selection never fails because one candidate is impossible: say why it was out.
        why += f"; the constant K_sky was not a candidate: {const_err}"
    if chosen == "none":
        none_est.scores, none_est.reason, none_est.constant = scores, why, const
        return none_est
    if chosen == "constant":
        est = const_estimate()
        est.scores, est.reason = scores, why
        return est

    term = np.full((H, W, 3), np.nan, np.float32)
    source = np.zeros((H, W), np.uint8)
    nm_full = None
    scale = None
    if have_normals:
        nm_full = fit_normal_sky_model(
            frames,
            obs,
            normals,
            albedo,
            order=1 if best_order is None else best_order,
            profile=start_profile,
            mask=model_where,
        )
    if nm_full is not None:
        scale = np.ones((H, W), np.float32)
        own = np.zeros((H, W), bool)
        if chosen == "per-pixel":
            s_own = _own_scale(frames, obs, nm_full, normals, albedo, min_frames)
            own = np.isfinite(s_own) & where
            scale[own] = s_own[own]
        alb_c = albedo if albedo.ndim == 3 else albedo[..., None]
        ok = where & _all_finite(normals) & _all_finite(alb_c) & np.any(alb_c > 0, -1)
        mean = nm_full.mean_term(normals, np.nan_to_num(albedo), scale)
        term[ok] = mean[ok]
        source[ok & own] = SOURCE_OWN_SHADOW
        source[ok & ~own] = SOURCE_NORMAL_MODEL
        fill = where & ~ok
        # Profile of the mean sky over the mask (for the report and the rank-1 fallback).
        # mean_p(alb scale Y(n_p)) . coeffs[f]: linear in the coefficients, so one pass.
        albok = (albedo[..., None] if albedo.ndim == 2 else albedo)[ok] * scale[ok][:, None]
        # u[k] = mean_p Y_k(n_p) albok[p], one basis column at a time.
        u = np.stack([yk @ albok for yk in _sh_terms(normals[ok], nm_full.order)])
        u /= max(int(ok.sum()), 1)  # (K, 3)
        prof = np.einsum("kc,fkc->fc", u, nm_full.coeffs.astype(np.float64))
        profile = prof / np.maximum(prof.mean(0, keepdims=True), 1e-12)
    else:
        pp = fit_per_pixel_sky(
            frames, obs, mask=where, profile=start_profile, min_frames=min_frames
        )
        own = np.isfinite(pp.albedo_visibility[..., 0]) & where
        term[own] = pp.albedo_visibility[own]
        source[own] = SOURCE_OWN_SHADOW
        fill = where & ~own
        profile = pp.profile
    if fill.any():
        known = np.isfinite(term[..., 0]) & where
        # The shadow region's constant is one region's colour; where the held-out test found it
        # far worse than the chosen model (at 0 deg N, solstice: RMS 0.092 vs 0.0066) it is no
        # evidence for other surfaces, and the pixels without a first normal (mostly ground
        # beside the objects, in cast shadow much of the day) are better served by the nearest
        # pixel whose term is known (bench_outdoor, 0 deg N solstice: those 513 pixels 35.4 ->
        # 16.7 deg, full pipeline 7.2 -> 6.1 deg at the same coverage).
        s_const, s_chosen = scores.get("constant", np.nan), scores.get(chosen, np.nan)
        const_poor = bool(
            np.isfinite(s_const) and np.isfinite(s_chosen) and s_const > 3.0 * s_chosen
        )
        if const is not None and not (const_poor and known.any()):
            term[fill] = const.rgb
            source[fill] = SOURCE_CONSTANT
        elif const_poor and known.any():
            from scipy.ndimage import distance_transform_edt

            _, (iy, ix) = distance_transform_edt(~known, return_indices=True)
            term[fill] = term[iy[fill], ix[fill]]
            source[fill] = SOURCE_NEAREST
        else:
            # No better evidence for these pixels: the median of the known per-pixel terms.
            known = np.isfinite(term[..., 0]) & where
            term[fill] = np.median(term[known], axis=0) if known.any() else 0.0
            source[fill] = SOURCE_NONE
    return SkyEstimate(
        model=chosen,
        profile=np.asarray(profile, np.float32),
        term=term,
        source=source,
        constant=const,
        normal_model=nm_full,
        scale=scale,
        scores=scores,
        reason=why,
        noise_sigma=noise,
        _normals=None if normals is None else np.nan_to_num(np.asarray(normals, np.float32)),
        _albedo=None if albedo is None else np.asarray(albedo, np.float32),
    )
