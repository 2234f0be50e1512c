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
* `fit_normal_sky_model` — a sky that depends on the normal: uniform sky dome seen through
  ``(1 + n.up)/2`` plus ground bounce seen through ``(1 - n.up)/2`` and proportional to the
  ground's irradiance from the sun; two coefficients per channel shared by every pixel. It fills
  pixels that are never in shadow.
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

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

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
]

#: Sky models in order of complexity; `estimate_sky` prefers the simpler one on a near tie.
SKY_MODELS = ("none", "constant", "normal-model", "per-pixel")

# Source codes of SkyEstimate.source (uint8 per pixel).
SOURCE_NONE = 0  #: no sky term (background, or model "none")
SOURCE_CONSTANT = 1  #: the constant K_sky of the shadow region
SOURCE_OWN_SHADOW = 2  #: fitted on the pixel's own shadow frames
SOURCE_NORMAL_MODEL = 3  #: predicted from the pixel's normal and albedo

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)  # Rec. 709 luminance weights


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
        Median over the region of max/median of each pixel's luminance over time: near the sky's
        own day-time variation (about 1-2) for a region in shadow, far above it for a sunlit one.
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
    max_dynamic: float = 2.5,
    max_uniformity: float = 0.25,
) -> ShadowRegion | None:
    """Find a uniform region in shadow of the sun for the whole sequence (automatic Sec 6.7).

    A pixel the sun never reaches sees only the sky, so its luminance over the day follows the
    sky's own slow variation (max/median about 1-2), while a sunlit pixel peaks several times
    above its shadow level. Candidates are pixels whose dynamic is within 25 % of the darkest
    tenth of the scene's dynamics and below ``max_dynamic``, whose time-mean is below a third of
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
        Largest max/median luminance ratio of a shadow pixel [-].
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
    lum = _luminance(frames)  # (F, H, W)
    peak = lum.max(axis=0)
    med = np.median(lum, axis=0)
    mean = lum.mean(axis=0)
    noise = _noise_sigma(frames, where)
    ok = where & (med > max(3.0 * noise, 1e-12))
    if ok.sum() < min_pixels:
        return None
    dynamic = np.full((H, W), np.inf, dtype=np.float32)
    dynamic[ok] = peak[ok] / med[ok]
    sunlit_level = np.quantile(peak[where], 0.95)
    low = np.quantile(dynamic[ok], 0.10)
    limit = min(max_dynamic, 1.25 * low + 3.0 * noise / max(np.median(med[ok]), 1e-12))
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
        med = np.median(lum, axis=0)
        dyn = float(np.median(lum.max(axis=0) / np.maximum(med, 1e-12)))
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
    normals = np.asarray(normals, dtype=np.float32)
    sun = np.asarray(sun_cam, dtype=np.float32)
    H, W, _ = normals.shape
    where = _mask_or_all(mask, (H, W)) & np.all(np.isfinite(normals), axis=-1)
    cos = np.einsum("fk,hwk->fhw", sun, np.nan_to_num(normals))
    out = (cos < -np.sin(np.radians(attached_margin_deg))) & where[None]
    if frames is not None and albedo is not None:
        alb = np.asarray(albedo, dtype=np.float32)
        if alb.ndim == 3:
            alb = np.tensordot(alb, _LUMA, axes=([-1], [0]))
        E = np.ones(len(sun), np.float32) if irradiance is None else np.asarray(irradiance)
        pred = alb[None] * E[:, None, None] * np.clip(cos, 0, None)
        lum = _luminance(np.asarray(frames))
        if sky_luminance is not None:
            lum = lum - np.asarray(sky_luminance, dtype=np.float32)
        cast = (cos >= min_lit_cos) & (lum < cast_ratio * pred) & np.isfinite(pred)
        out |= cast & where[None]
    if saturated is not None:
        out &= ~np.asarray(saturated, dtype=bool)
    return out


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
# Normal-dependent sky model (uniform dome + ground bounce)
# ---------------------------------------------------------------------------------------------


@dataclass
class NormalSkyModel:
    """Sky and ground bounce as a function of the normal, shared by all pixels.

    ``S(f, p, c) = albedo(p, c) * (sky[c] * profile[f, c] * (1 + n.up)/2
                                   + ground[c] * ground_profile[f] * (1 - n.up)/2)``

    ``(1 + n.up)/2`` is the fraction of a uniform sky dome a tilted plane sees, ``(1 - n.up)/2``
    the fraction of the ground; the ground's radiance follows its irradiance from the sun
    (``ground_profile``, e.g. E_f sin(elevation_f)). The coefficients are the ratios of sky and
    ground irradiance to the sun's, per channel.

    Attributes
    ----------
    sky, ground : (3,) float32
        Coefficients [-].
    profile : (F, 3) float32
        Sky profile (mean 1).
    ground_profile : (F,) float32
        Ground irradiance profile (mean 1; zeros for no bounce).
    up_cam : (3,) float32
        World up in the camera frame.
    residual_rms : float
        RMS of the fit on shadow observations [frame units].
    """

    sky: np.ndarray
    ground: np.ndarray
    profile: np.ndarray
    ground_profile: np.ndarray
    up_cam: np.ndarray
    residual_rms: float

    def visibility(self, normals) -> tuple[np.ndarray, np.ndarray]:
        """Sky and ground view factors ``(1 +- n.up)/2`` of each normal, each (H, W)."""
        nu = np.einsum("hwk,k->hw", np.asarray(normals, dtype=np.float32), self.up_cam)
        return 0.5 * (1.0 + nu), 0.5 * (1.0 - nu)

    def mean_term(self, normals, albedo) -> np.ndarray:
        """Sky term averaged over frames, (H, W, 3) [frame units] (as `PerPixelSky`)."""
        vs, vg = self.visibility(normals)
        alb = np.asarray(albedo, dtype=np.float32)
        if alb.ndim == 2:
            alb = alb[..., None]
        gmean = float(np.mean(self.ground_profile))
        return (
            alb * (self.sky[None, None] * vs[..., None] + self.ground * gmean * vg[..., None])
        ).astype(np.float32)

    def frame_term(self, f: int, normals, albedo) -> np.ndarray:
        """Sky term at frame ``f``, (H, W, 3) [frame units]."""
        vs, vg = self.visibility(normals)
        alb = np.asarray(albedo, dtype=np.float32)
        if alb.ndim == 2:
            alb = alb[..., None]
        return (
            alb
            * (
                (self.sky * self.profile[f])[None, None] * vs[..., None]
                + (self.ground * self.ground_profile[f])[None, None] * vg[..., None]
            )
        ).astype(np.float32)


def fit_normal_sky_model(
    frames,
    shadow,
    normals,
    albedo,
    up_cam,
    *,
    profile=None,
    ground_profile=None,
    mask=None,
    saturated=None,
    pixel_subset=None,
) -> NormalSkyModel | None:
    """Fit `NormalSkyModel`'s two coefficients per channel on the shadow observations.

    Linear least squares (robust: two Tukey reweightings) over every (frame, pixel) in shadow:
    ``I = sky * [albedo a_f (1+n.up)/2] + ground * [albedo g_f (1-n.up)/2]``.
    When the shadow pixels do not span both view factors (e.g. all face up), the ground
    coefficient is fixed to 0 and only the sky coefficient is fitted.

    Parameters
    ----------
    frames : (F, H, W, 3) float
    shadow : (F, H, W) bool
    normals : (H, W, 3) float
        Unit normals, camera frame.
    albedo : (H, W) or (H, W, 3) float
        Sun-diffuse albedo per pixel (in the units of the frames for unit sun irradiance).
    up_cam : (3,) float
        World up (ENU z) in the camera frame.
    profile : (F,) or (F, 3), optional
        Sky profile; default ones.
    ground_profile : (F,), optional
        Ground irradiance profile; default none (no ground bounce term).
    mask, saturated : optional
    pixel_subset : (H, W) bool, optional
        Restrict the fit to these pixels (for held-out evaluation).

    Returns
    -------
    NormalSkyModel or None
        None when there are fewer than 10 usable observations.
    """
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    up = np.asarray(up_cam, dtype=np.float32)
    up = up / max(np.linalg.norm(up), 1e-12)
    n = np.asarray(normals, dtype=np.float32)
    alb = np.asarray(albedo, dtype=np.float32)
    if alb.ndim == 2:
        alb = np.repeat(alb[..., None], 3, axis=-1)
    a = np.ones((F, 3)) if profile is None else np.asarray(profile, float).reshape(F, -1)
    a = np.broadcast_to(a, (F, 3))
    g = np.zeros(F) if ground_profile is None else np.asarray(ground_profile, float)
    if g.max() > 0:
        g = g / g.mean()
    where = _mask_or_all(mask, (H, W)) & np.all(np.isfinite(n), -1) & np.all(np.isfinite(alb), -1)
    if pixel_subset is not None:
        where &= np.asarray(pixel_subset, bool)
    obs = np.asarray(shadow, bool) & where[None]
    if saturated is not None:
        obs &= ~np.asarray(saturated, bool)
    fi, yi, xi = np.nonzero(obs)
    if fi.size < 10:
        return None
    nu = np.einsum("nk,k->n", n[yi, xi], up)
    vs, vg = 0.5 * (1 + nu), 0.5 * (1 - nu)
    use_ground = g.max() > 0 and np.ptp(vg) > 0.1 and np.mean(vg) > 0.05
    sky = np.zeros(3)
    ground = np.zeros(3)
    res = []
    for c in range(3):
        y = frames[fi, yi, xi, c].astype(np.float64)
        cols = [alb[yi, xi, c] * a[fi, c] * vs]
        if use_ground:
            cols.append(alb[yi, xi, c] * g[fi] * vg)
        A = np.stack(cols, axis=1).astype(np.float64)
        wts = np.ones(len(y))
        coef = np.zeros(A.shape[1])
        for _ in range(3):
            sw = np.sqrt(wts)
            coef, *_ = np.linalg.lstsq(A * sw[:, None], y * sw, rcond=None)
            r = y - A @ coef
            s = _robust_sigma(r)
            if s <= 0:
                break
            wts = _tukey(r, s)
        coef = np.maximum(coef, 0.0)  # light is never negative
        sky[c] = coef[0]
        if use_ground:
            ground[c] = coef[1]
        res.append(y - A @ coef)
    return NormalSkyModel(
        sky=sky.astype(np.float32),
        ground=ground.astype(np.float32),
        profile=np.asarray(a, np.float32).copy(),
        ground_profile=g.astype(np.float32) if use_ground else np.zeros(F, np.float32),
        up_cam=up,
        residual_rms=_robust_sigma(np.concatenate(res)),
    )


# ---------------------------------------------------------------------------------------------
# Model selection and the estimate the pipeline uses
# ---------------------------------------------------------------------------------------------


@dataclass
class SkyEstimate:
    """The sky term chosen for a scene: ``S(f, p) = profile[f] * term[p]`` (channel-wise).

    The normal-model's ground bounce has its own profile; `frame_term` handles it.

    Attributes
    ----------
    model : str
        One of `SKY_MODELS`.
    profile : (F, 3) float32
        Sky intensity profile over the day, mean 1 per channel.
    term : (H, W, 3) float32
        Sky term per pixel averaged over the day [frame units]; NaN outside the mask; 0 where the
        model is ``"none"``.
    source : (H, W) uint8
        Where each pixel's term comes from: 0 none, 1 constant, 2 own shadow frames,
        3 normal-dependent model.
    constant : ConstantSky or None
        The thesis's constant (when a shadow region exists).
    normal_model : NormalSkyModel or None
    scores : dict
        Held-out RMS residual [frame units] on the shadow observations per candidate model.
    reason : str
        Why this model was chosen (one sentence, for report.json).
    """

    model: str
    profile: np.ndarray
    term: np.ndarray
    source: np.ndarray
    constant: ConstantSky | None = None
    normal_model: NormalSkyModel | None = None
    scores: dict = field(default_factory=dict)
    reason: str = ""
    _normals: np.ndarray | None = None
    _albedo: np.ndarray | None = None

    def frame_term(self, f: int) -> np.ndarray:
        """Sky at frame ``f``, (H, W, 3) float32 [frame units]; 0 where unknown."""
        t = np.nan_to_num(self.term) * self.profile[f][None, None]
        if self.normal_model is not None and self._normals is not None:
            nm = self.source == SOURCE_NORMAL_MODEL
            if nm.any():
                full = self.normal_model.frame_term(
                    f, np.nan_to_num(self._normals), np.nan_to_num(self._albedo)
                )
                t[nm] = full[nm]
        return t.astype(np.float32)

    def subtract(self, frames, out=None) -> np.ndarray:
        """``frames - S`` frame by frame (``out=frames`` works in place), float32."""
        frames = np.asarray(frames)
        if out is None:
            out = np.empty(frames.shape, dtype=np.float32)
        if self.model == "none":
            if out is not frames:
                out[...] = frames
            return out
        for f in range(frames.shape[0]):
            np.subtract(frames[f], self.frame_term(f), out=out[f])
        return out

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
            },
            "profile_rgb": np.round(self.profile, 5).tolist(),
        }
        if self.constant is not None:
            d["constant_rgb"] = [float(v) for v in self.constant.rgb]
            d["constant_region_pixels"] = self.constant.region.n_pixels
            d["constant_region_source"] = self.constant.region.source
        if self.normal_model is not None:
            d["normal_model_sky"] = [float(v) for v in self.normal_model.sky]
            d["normal_model_ground"] = [float(v) for v in self.normal_model.ground]
        return d


def _heldout_split(obs: np.ndarray) -> np.ndarray:
    """Assign each shadow observation of a pixel alternately to fold 0 / 1 (by time rank)."""
    rank = np.cumsum(obs, axis=0) - 1
    return (rank % 2 == 1) & obs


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
    up_cam=None,
    ground_profile=None,
    prior_profile=None,
    min_frames: int = 3,
    tie_tolerance: float = 0.03,
) -> SkyEstimate:
    """Estimate the sky term of a timelapse and choose its model.

    Candidates (simplest first): ``none`` (no sky), ``constant`` (thesis Sec 6.3: K_sky of a
    shadow region, with that region's time profile), ``normal-model`` (`NormalSkyModel`, needs
    ``normals``, ``albedo`` and ``up_cam``) and ``per-pixel`` (`fit_per_pixel_sky` on each
    pixel's own shadow frames; pixels without enough shadow frames are filled by the
    normal-model if available, else the constant).

    Selection (``method="auto"``): two-fold held-out RMS residual on the shadow observations
    (each pixel's shadow frames split alternately in time; the per-pixel and profile fits use one
    fold and are scored on the other; the normal-model is fitted on one checkerboard half of the
    pixels and scored on the other). The simplest model within ``tie_tolerance`` of the best
    wins. Without shadow observations (no normals yet) only ``none`` and ``constant`` compete: a
    constant below three times the noise is no sky.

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
        From a first normal fit; needed by the normal-model.
    up_cam : (3,) optional
        World up in the camera frame.
    ground_profile : (F,), optional
        Ground irradiance profile for the bounce term (e.g. E_f sin(elevation)).
    prior_profile : (F,) or (F, 3), optional
        Prior sky profile (e.g. pvlib clear-sky diffuse irradiance), used when the data cannot
        give one.
    min_frames : int
        Fewest shadow frames for a pixel's own estimate.
    tie_tolerance : float
        Relative held-out difference treated as a tie [-].

    Returns
    -------
    SkyEstimate
    """
    if method not in ("auto", *SKY_MODELS):
        raise ValueError(f"method: expected 'auto' or one of {SKY_MODELS}, got {method!r}")
    frames = _as_stack(frames)
    F, H, W, _ = frames.shape
    where = _mask_or_all(mask, (H, W))
    zeros_term = np.where(where[..., None], 0.0, np.nan).astype(np.float32)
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
            frames, region=region, mask=None if region is not None else mask, saturated=saturated
        )
    except DegenerateSceneError as err:
        if method == "constant" or (method != "auto" and region is not None):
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
        )

    have_shadow = shadow is not None and np.asarray(shadow).any()
    have_normals = normals is not None and albedo is not None and up_cam is not None
    if method in ("per-pixel", "normal-model") and not have_shadow:
        raise InputError(
            f"sky model {method!r} needs shadow frames (a first normal fit); "
            "run the outdoor pipeline or pass shadow="
        )
    if method == "normal-model" and not have_normals:
        raise InputError("sky model 'normal-model' needs normals, albedo and up_cam")

    if method == "constant":
        est = const_estimate()
        est.reason = "sky model 'constant' requested"
        return est

    if not have_shadow:
        # Before the first normal fit: only the region's evidence.
        if const is None:
            none_est.reason = f"no shadow region and no shadow frames yet ({const_err})"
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
        est.reason = "constant K_sky of the shadow region (no shadow frames to test others yet)"
        return est

    shadow = np.asarray(shadow, bool)
    obs = shadow & where[None]
    if saturated is not None:
        obs &= ~np.asarray(saturated, bool)
    fold1 = _heldout_split(obs)
    fold0 = obs & ~fold1
    start_profile = (
        const.profile if const is not None else (prof0 if prior_profile is not None else None)
    )

    def sse(pred_fn, fold) -> tuple[float, int]:
        fi, yi, xi = np.nonzero(fold)
        if fi.size == 0:
            return float("nan"), 0
        pred = pred_fn(fi, yi, xi)
        ok = np.all(np.isfinite(pred), axis=1)
        r = frames[fi[ok], yi[ok], xi[ok]].astype(np.float64) - pred[ok]
        return float(np.sum(r**2)), int(ok.sum())

    # Score only samples every candidate can predict: pixels with per-pixel fits in both folds.
    pp_folds = [
        fit_per_pixel_sky(
            frames,
            f_,
            mask=where,
            saturated=saturated,
            profile=start_profile,
            min_frames=max(1, min_frames // 2 + 1),
        )
        for f_ in (fold0, fold1)
    ]
    scorable = np.isfinite(pp_folds[0].albedo_visibility[..., 0]) & np.isfinite(
        pp_folds[1].albedo_visibility[..., 0]
    )
    evalfold = [fold1 & scorable[None], fold0 & scorable[None]]
    if const is not None and const.region.source == "auto":
        evalfold = [e & ~const.region.mask[None] for e in evalfold]
    scores: dict[str, float] = {}

    def score(name, fns):
        tot, cnt = 0.0, 0
        for k in range(2):
            s, c = sse(fns[k], evalfold[k])
            if c:
                tot += s
                cnt += c
        scores[name] = float(np.sqrt(tot / cnt)) if cnt else float("nan")

    score("none", [lambda fi, yi, xi: np.zeros((fi.size, 3))] * 2)
    if const is not None:
        score("constant", [lambda fi, yi, xi: const.rgb[None] * const.profile[fi]] * 2)
    nm_models = [None, None]
    if have_normals:
        checker = (np.add.outer(np.arange(H), np.arange(W)) % 2).astype(bool)
        halves = [~checker, checker]
        gp = ground_profile
        prof_for_nm = start_profile
        for k in range(2):
            # Fit on one half of the pixels (all their shadow frames), score the other half.
            nm_models[k] = fit_normal_sky_model(
                frames,
                obs,
                normals,
                albedo,
                up_cam,
                profile=prof_for_nm,
                ground_profile=gp,
                mask=where,
                saturated=saturated,
                pixel_subset=halves[k],
            )
        if all(m is not None for m in nm_models):
            evalfold_nm = [
                obs & scorable[None] & halves[1][None],
                obs & scorable[None] & halves[0][None],
            ]
            tot, cnt = 0.0, 0
            for k in range(2):
                m = nm_models[k]
                vs, vg = m.visibility(np.nan_to_num(normals))
                alb = np.asarray(albedo, np.float32)
                alb = alb[..., None] if alb.ndim == 2 else alb

                def pred(fi, yi, xi, m=m, vs=vs, vg=vg, alb=alb):
                    return alb[yi, xi] * (
                        m.sky[None] * m.profile[fi] * vs[yi, xi, None]
                        + m.ground[None] * m.ground_profile[fi, None] * vg[yi, xi, None]
                    )

                s, c = sse(pred, evalfold_nm[k])
                tot += s
                cnt += c
            scores["normal-model"] = float(np.sqrt(tot / cnt)) if cnt else float("nan")

    def pp_pred(k):
        other = pp_folds[k]
        return lambda fi, yi, xi: other.albedo_visibility[yi, xi] * other.profile[fi]

    score("per-pixel", [pp_pred(0), pp_pred(1)])

    # Full-data fits of the models that may be chosen.
    pp = fit_per_pixel_sky(
        frames, obs, mask=where, saturated=saturated, profile=start_profile, min_frames=min_frames
    )
    nm_full = None
    if have_normals:
        nm_full = fit_normal_sky_model(
            frames,
            obs,
            normals,
            albedo,
            up_cam,
            profile=pp.profile,
            ground_profile=ground_profile,
            mask=where,
            saturated=saturated,
        )

    finite = {k: v for k, v in scores.items() if np.isfinite(v)}
    if method == "auto":
        if not finite:
            chosen = "constant" if const is not None else "none"
            why = "no scorable shadow observations"
        else:
            best = min(finite.values())
            chosen = next(
                m
                for m in SKY_MODELS
                if m in finite and finite[m] <= best * (1 + tie_tolerance) + 1e-12
            )
            why = (
                f"smallest held-out RMS on {int(evalfold[0].sum() + evalfold[1].sum())} shadow "
                f"samples (simplest within {tie_tolerance:.0%} of the best {best:.4g})"
            )
        if chosen == "normal-model" and nm_full is None:
            chosen = "per-pixel"
    else:
        chosen = method
        why = f"sky model {method!r} requested"

    if chosen == "none":
        none_est.scores, none_est.reason, none_est.constant = scores, why, const
        return none_est
    if chosen == "constant":
        est = const_estimate()
        est.scores, est.reason = scores, why
        return est

    term = np.full((H, W, 3), np.nan, np.float32)
    source = np.zeros((H, W), np.uint8)
    profile = pp.profile
    if chosen == "normal-model" or nm_full is not None:
        nm_term = (
            nm_full.mean_term(np.nan_to_num(normals), np.nan_to_num(albedo)) if nm_full else None
        )
    else:
        nm_term = None
    own = np.isfinite(pp.albedo_visibility[..., 0]) & where
    fill = where.copy()
    if chosen == "per-pixel":
        term[own] = pp.albedo_visibility[own]
        source[own] = SOURCE_OWN_SHADOW
        fill &= ~own
    if nm_term is not None:
        nm_ok = fill & np.all(np.isfinite(normals), -1)
        term[nm_ok] = nm_term[nm_ok]
        source[nm_ok] = SOURCE_NORMAL_MODEL
        fill &= ~nm_ok
    if fill.any():
        if const is not None:
            term[fill] = const.rgb
            source[fill] = SOURCE_CONSTANT
        else:
            # No better evidence for these pixels: the median of the known per-pixel terms.
            known = np.isfinite(term[..., 0]) & where
            term[fill] = np.median(term[known], axis=0) if known.any() else 0.0
            source[fill] = SOURCE_NONE
    if chosen == "normal-model":
        profile = nm_full.profile
    return SkyEstimate(
        model=chosen,
        profile=profile.astype(np.float32),
        term=term,
        source=source,
        constant=const,
        normal_model=nm_full,
        scores=scores,
        reason=why,
        _normals=None if normals is None else np.asarray(normals, np.float32),
        _albedo=None if albedo is None else np.asarray(albedo, np.float32),
    )
