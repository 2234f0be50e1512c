"""Albedo evidence for near-great-circle sun paths (the equinox), and the normals it gives.

On a day near an equinox the sun's directions lie close to a plane through the origin (the
path plane, pole ``p``). A Lambertian pixel then shows only ``m = rho n_perp``, the albedo
times the in-plane part of its normal: the out-of-plane part ``|n_p| = sqrt(1 - |m|^2/rho^2)``
needs the albedo ``rho``, and its sign is the thesis's two-fold ambiguity, the mirror image
about the path plane (thesis Sec 6.5, EQ50; Onn and Bruckstein, EQ51-53). The thesis takes one
``K_D^sun`` for the whole object from its brightest pixels. A textured, multi-material scene
breaks that. This module collects the evidence a scene offers instead:

1. The in-plane fit with a per-pixel sky offset (`fit_in_plane`, Rust kernel
   ``_core.fit_in_plane_core``): ``y_f = E_f max(0, m . s_f) + c g_f``. At the equinox
   ``p . s_f ~ 0``, so the offset is *not* confounded with the normal (it is on any other
   day, DESIGN.md): the sky comes out of each pixel's own sequence, and the pipeline's sky
   stage, which needs the full normal, is not needed for ``m``. The per-frame sun
   irradiance ``E_f`` and the sky profile ``g_f`` are estimated jointly over pixels.
2. Materials: clusters of diffuse chromaticity (the separation's K_D where available); a
   material's connected parts are the segments. Per segment the albedo is the robust upper
   envelope of ``|m|`` (pixels whose normal lies in the path plane reach it): the thesis's
   ``K_D^sun``, per segment.
3. The sky coefficient ``c = rho V(n)``, ``V(n) = (1 + n.u)/2 + rho_g (1 - n.u)/2`` (isotropic
   sky plus ground bounce, ``u`` the zenith): it depends on ``n_p`` and so breaks the mirror
   symmetry, weakly. Per pixel it is a log-likelihood ratio between the two candidates
   (``evidence``); per segment it also gives the albedo the envelope cannot, where no normal
   of the segment reaches the path plane (a ground plane, a face turned away from it). The
   sky's strength in the units of ``g_f`` is the clear-sky model's guess; the folds measure it
   (`_fold_sky_scale`), and where they refute the model it is read against theirs.
4. Visibility: a surface the camera sees faces it (``n . ray < 0``); a candidate that does not
   is impossible, which often settles a pixel outright.
5. Integrability (EQ51-53, `solargonio.ambiguity.resolve_ambiguity`) decides the rest per
   region, with the sky evidence summed over regions whose integrability margin is weak.

Pixels whose evidence is insufficient (no albedo for their segment, no lit frames, the
candidates both facing away) stay unknown (NaN) and are flagged.

Conventions: OpenCV camera frame (x right, y down, z forward); normals point out of the
surface (a visible one has ``n . ray < 0``); sun vectors point toward the sun; intensities
linear. Albedo units: intensity per unit of the mean sun irradiance (``E`` has mean 1).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from solargonio import _core
from solargonio.errors import DegenerateSceneError, InputError

__all__ = [
    "EquinoxFlag",
    "EquinoxNormals",
    "InPlaneFit",
    "equinox_normals",
    "fit_in_plane",
    "material_segments",
    "equinox_stage",
    "lit_colour",
    "sky_view",
]

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)

#: Sample states of `InPlaneFit.states` (as the kernel's ``sample_state``).
STATE_INVALID, STATE_LIT, STATE_ATTACHED, STATE_CAST, STATE_BRIGHT = 0, 1, 2, 3, 4


class EquinoxFlag(enum.IntFlag):
    """Flag bits of `EquinoxNormals.flags` (uint16)."""

    #: Not in the mask.
    OUTSIDE = 1
    #: Fewer than ``min_lit`` lit frames: unknown.
    TOO_FEW_LIT = 2
    #: Two candidates remain after visibility (sent to the integrability stage).
    AMBIGUOUS = 4
    #: One candidate faces away from the camera: the other is the answer.
    BY_VISIBILITY = 8
    #: Both candidates face away from the camera: unknown.
    FACING_AWAY = 16
    #: ``|m|`` exceeds the segment's albedo: the normal is put in the path plane.
    ALBEDO_EXCEEDED = 32
    #: The segment's albedo comes from the sky coefficient (no normal reaches the plane).
    ALBEDO_FROM_SKY = 64
    #: The segment is too small or has no usable albedo evidence: unknown.
    NO_ALBEDO = 128
    #: No sky-only sample: the sky coefficient rests on the lit frames alone.
    NO_SKY_SAMPLE = 256
    #: The brightest sample is below 5 noise sigmas.
    LOW_SIGNAL = 512
    #: Uncertainty above ``max_uncertainty_deg``.
    ILL_CONDITIONED = 1024
    #: The pixel's region has neither a clear integrability margin nor enough sky evidence,
    #: or the pixel is a direction jump cut out of a region that spanned an occlusion
    #: (`_span_cut`): unknown (NaN) unless ``undecided_unknown=False``.
    UNDECIDED = 2048
    #: The segment is planar (its in-plane directions agree): one normal for the segment.
    PLANAR = 4096
    #: Level-ground prior (`_ground_prior`): the pixel's in-plane part agrees with ``n = up``
    #: on the large flat segment at the bottom of the image; its normal is the zenith. At low
    #: latitudes, where the sky cannot test a meridian tilt, the level answer on planar
    #: segments along the zenith's in-plane direction (`_level_planar_segments`: assumed).
    GROUND_PRIOR = 8192
    #: The pixel's own window of cells (`_local_integrability`) prefers the other candidate
    #: to its region's choice, with significance: its normal is kept, its confidence lowered.
    LOCALLY_CONTRADICTED = 16384
    #: The pixel's integrability region spans an occlusion (`_regions_spanning_jumps`: pieces
    #: of two or more segments and jumps of the in-plane direction inside): one choice made for
    #: several surfaces; its normal is kept, its confidence lowered.
    REGION_SPANS_OCCLUSION = 32768


@dataclass(frozen=True)
class InPlaneFit:
    """Result of `fit_in_plane`. Maps are (H, W[, k]), camera frame; NaN = unknown."""

    #: ``m = rho n_perp`` (H, W, 3), in the path plane.
    m: np.ndarray
    #: Sky coefficient ``c`` (H, W): the pixel's radiance per unit of ``g``.
    sky: np.ndarray
    #: Covariance of ``(m.e1, m.e2, c)``: (H, W, 6) upper triangle 00, 01, 02, 11, 12, 22.
    cov: np.ndarray
    #: RMS residual (H, W).
    rms: np.ndarray
    #: Lit frames (H, W) and sky-only frames (attached or cast shadow) (H, W).
    lit: np.ndarray
    sky_samples: np.ndarray
    #: Kernel flag bits (H, W): 1 outside, 2 too few lit, 4 no sky sample, 8 not converged,
    #: 16 low signal, 32 sky clamped at 0.
    flags: np.ndarray
    #: Sample states (F, H, W) uint8: 0 invalid, 1 lit, 2 attached, 3 cast shadow, 4 bright.
    states: np.ndarray
    #: Sun irradiance ``E_f`` (F,), mean 1, and sky profile ``g_f`` (F,) used.
    irradiance: np.ndarray
    sky_profile: np.ndarray
    #: Pole of the path plane and the in-plane basis, camera frame (3,).
    pole: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    #: Joint estimation rounds of E and g.
    rounds: int

    @property
    def valid(self) -> np.ndarray:
        """Pixels with a fit (H, W) bool."""
        return np.isfinite(self.m[..., 0])


def _check_stack(intensity) -> np.ndarray:
    a = np.asarray(intensity)
    if a.ndim == 4 and a.shape[-1] == 3:
        a = np.tensordot(a, _LUMA, axes=([-1], [0]))
    if a.ndim != 3:
        raise InputError(f"intensity: expected (F, H, W) or (F, H, W, 3), got shape {a.shape}")
    return np.ascontiguousarray(a, dtype=np.float32)


def _unit(v, name) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or np.linalg.norm(v) < 1e-9:
        raise InputError(f"{name}: expected a finite non-zero 3-vector")
    return v / np.linalg.norm(v)


def fit_in_plane(
    intensity,
    sun_cam,
    pole,
    *,
    irradiance=None,
    sky_profile=None,
    mask=None,
    valid=None,
    noise_sigma: float | None = None,
    min_lit: int = 4,
    estimate: bool = True,
    rounds: int = 4,
    sample: int = 20000,
    bounce=None,
) -> InPlaneFit:
    """Per-pixel ``y_f = E_f max(0, m . s_f) + c g_f`` with ``m`` in the path plane.

    Parameters
    ----------
    intensity : (F, H, W) or (F, H, W, 3)
        Linear intensity *with* the sky in it (colour stacks are reduced to luminance).
    sun_cam : (F, 3)
        Unit vectors toward the sun, camera frame.
    pole : (3,)
        Pole of the path plane, camera frame (`solargonio.sun.sun_path_geometry`).
    irradiance : (F,), optional
        Sun irradiance start ``E_f`` (default flat); rescaled to mean 1.
    sky_profile : (F,), optional
        Sky irradiance profile ``g_f`` in units of the mean sun irradiance, e.g. the clear-sky
        DHI/DNI ratio times ``E_f`` (default ``0.15 E_f``). Its scale sets the units of ``c``.
    mask : (H, W) bool, optional
    valid : (F, H, W) bool, optional
        False for clipped or otherwise unusable samples.
    noise_sigma : float, optional
        Intensity noise sigma (a floor for the robust scale); default from the data.
    min_lit : int
        Fewest lit frames for an answer.
    estimate : bool
        Re-estimate ``E_f`` and ``g_f`` jointly over the pixels (alternation on a regular
        subsample of at most ``sample`` pixels, ``rounds`` rounds); the scale of ``E`` stays
        mean 1 and that of ``g`` its start's (both are gauges absorbed by ``m`` and ``c``).
    bounce : (profile (F,), coefficient (H, W)), optional
        Known light from the sunlit ground, ``b_p h_f``, removed from every sample first
        (``h_f = E_f max(0, u.s_f)``; at the equinox it is in-plane and would pass for ``m``).

    Returns
    -------
    InPlaneFit
    """
    y = _check_stack(intensity)
    F, H, W = y.shape
    sun = np.asarray(sun_cam, dtype=np.float64)
    if sun.shape != (F, 3):
        raise InputError(f"sun_cam: expected shape ({F}, 3), got {sun.shape}")
    sun = sun / np.linalg.norm(sun, axis=1, keepdims=True)
    p = _unit(pole, "pole")
    E = np.ones(F) if irradiance is None else np.asarray(irradiance, dtype=np.float64)
    if E.shape != (F,) or not np.all(np.isfinite(E) & (E > 0)):
        raise InputError(f"irradiance: expected {F} finite positive values")
    E = E / E.mean()
    g = 0.15 * E if sky_profile is None else np.asarray(sky_profile, dtype=np.float64)
    if g.shape != (F,) or not np.all(np.isfinite(g) & (g >= 0)):
        raise InputError(f"sky_profile: expected {F} finite values >= 0")
    g_mean0 = max(float(g.mean()), 1e-12)
    m = np.ones((H, W), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (H, W):
        raise InputError(f"mask: expected shape {(H, W)}, got {m.shape}")
    v = None if valid is None else np.ascontiguousarray(valid, dtype=bool)
    if v is not None and v.shape != (F, H, W):
        raise InputError(f"valid: expected shape {(F, H, W)}, got {v.shape}")
    if min_lit < 3:
        raise InputError(f"min_lit: must be >= 3, got {min_lit}")
    if noise_sigma is None:
        d = np.diff(y[:, m], axis=0) if m.any() else np.zeros(1)
        noise_sigma = float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))
    ys = np.where(np.isfinite(y), y, 0.0).astype(np.float32) if not np.isfinite(y).all() else y
    if v is None:
        v = np.isfinite(y)

    bounce_kw = {}
    if bounce is not None:
        hp = np.ascontiguousarray(bounce[0], dtype=np.float64)
        bm = np.ascontiguousarray(bounce[1], dtype=np.float32)
        if hp.shape != (F,) or bm.shape != (H, W):
            raise InputError(f"bounce: expected a ({F},) profile and an {(H, W)} map")
        bounce_kw = dict(bounce_profile=hp, bounce=bm)

    def run(sel_mask):
        d = _core.fit_in_plane_core(
            ys,
            np.ascontiguousarray(sun),
            np.ascontiguousarray(E),
            np.ascontiguousarray(g),
            np.ascontiguousarray(p),
            mask=np.ascontiguousarray(sel_mask),
            valid=v,
            noise_sigma=float(noise_sigma),
            min_lit=int(min_lit),
            **bounce_kw,
        )
        return d

    n_rounds = 0
    if estimate and m.sum() >= 16:
        step = max(1, int(math.ceil(math.sqrt(m.sum() / max(sample, 16)))))
        sub = np.zeros_like(m)
        sub[step // 2 :: step, step // 2 :: step] = True
        sub &= m
        for _ in range(rounds):
            d = run(sub)
            ok = np.isfinite(d["m"][..., 0]) & sub
            if ok.sum() < 16:
                break
            mm = d["m"][ok].astype(np.float64)  # (N, 3)
            c = d["sky"][ok].astype(np.float64)
            st = d["states"][:, ok]  # (F, N)
            yy = y[:, ok].astype(np.float64)
            ms = mm @ sun.T  # (N, F): m . s_f
            lit = st.T == STATE_LIT
            shadow = (st.T == STATE_ATTACHED) | (st.T == STATE_CAST)
            # E_f: least squares of (y - c g) on m.s over the lit samples; g_f: of (y - E m.s)
            # on c over every used sample.
            num = np.sum(np.where(lit, (yy.T - c[:, None] * g[None]) * ms, 0.0), axis=0)
            den = np.sum(np.where(lit, ms * ms, 0.0), axis=0)
            E_new = np.where(den > 0, num / np.maximum(den, 1e-300), E)
            E_new = np.clip(E_new, 0.05 * E.max(), None)
            E_new = E_new / E_new.mean()
            used = lit | shadow
            sun_part = np.where(lit, E_new[None] * ms, 0.0)
            num_g = np.sum(np.where(used, (yy.T - sun_part) * c[:, None], 0.0), axis=0)
            den_g = np.sum(np.where(used, c[:, None] ** 2, 0.0), axis=0)
            g_new = np.where(den_g > 0, num_g / np.maximum(den_g, 1e-300), g)
            g_new = np.clip(g_new, 0.0, None)
            g_new = g_new * (g_mean0 / max(float(g_new.mean()), 1e-12))
            change = max(
                float(np.max(np.abs(E_new - E))), float(np.max(np.abs(g_new - g)) / g_mean0)
            )
            E, g = E_new, g_new
            n_rounds += 1
            if change < 1e-3:
                break
    d = run(m)
    return InPlaneFit(
        m=d["m"],
        sky=d["sky"],
        cov=d["cov"],
        rms=d["rms"],
        lit=d["lit"],
        sky_samples=d["sky_samples"],
        flags=d["flags"],
        states=d["states"],
        irradiance=E,
        sky_profile=g,
        pole=p,
        e1=np.asarray(d["e1"]),
        e2=np.asarray(d["e2"]),
        rounds=n_rounds,
    )


def sky_view(normals, up_cam, ground_albedo: float = 0.2) -> np.ndarray:
    """Isotropic sky plus ground bounce a surface sees, per unit horizontal sky irradiance.

    ``V(n) = (1 + n.u)/2 + rho_g (1 - n.u)/2`` [-]: 1 for a horizontal surface facing up,
    ``(1 + rho_g)/2`` for a vertical one.
    """
    nu = np.asarray(normals, np.float64) @ np.asarray(up_cam, np.float64)
    return (1.0 + nu) / 2.0 + ground_albedo * (1.0 - nu) / 2.0


def _cluster_chroma(chroma: np.ndarray, tol: float, max_k: int, seed: int = 0) -> np.ndarray:
    """Labels of chromaticities (N, 2): the fewest k-means clusters whose RMS spread is
    below ``tol`` (at most ``max_k``)."""
    from scipy.cluster.vq import kmeans2

    n = len(chroma)
    if n == 0:
        return np.zeros(0, int)
    rng = np.random.default_rng(seed)
    sub = chroma if n <= 20000 else chroma[rng.choice(n, 20000, replace=False)]
    best = np.zeros(n, int)
    for k in range(1, max_k + 1):
        if k == 1:
            cent = sub.mean(axis=0, keepdims=True)
        else:
            cent, _ = kmeans2(sub, k, minit="++", seed=seed)
        lab = np.argmin(((chroma[:, None, :] - cent[None]) ** 2).sum(-1), axis=1)
        spread = 0.0
        for j in range(len(cent)):
            s = lab == j
            if s.sum() > 0:
                spread = max(spread, float(np.sqrt(((chroma[s] - cent[j]) ** 2).sum(-1).mean())))
        best = lab
        if spread <= tol:
            break
    return best


def material_segments(
    chroma, mask, *, tol: float = 0.035, max_materials: int = 10, min_pixels: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """Materials (clusters of diffuse chromaticity) and their connected parts.

    Parameters
    ----------
    chroma : (H, W, 3)
        Diffuse colour (any scale: only the chromaticity counts), e.g. the separation's K_D.
    mask : (H, W) bool
    tol : float
        Largest RMS chromaticity spread of a material (rg chromaticity units).
    max_materials : int
    min_pixels : int
        Connected parts smaller than this get segment label 0 (too small to judge alone).

    Returns
    -------
    material : (H, W) int32
        0.. per material, -1 outside.
    segment : (H, W) int32
        1.. per connected part of a material, 0 for small parts, -1 outside.
    """
    from scipy import ndimage

    c = np.asarray(chroma, np.float64)
    mask = np.asarray(mask, bool) & np.all(np.isfinite(c), -1) & (c.sum(-1) > 0)
    H, W = mask.shape
    material = np.full((H, W), -1, np.int32)
    segment = np.full((H, W), -1, np.int32)
    if not mask.any():
        return material, segment
    rg = c[mask][:, :2] / c[mask].sum(-1, keepdims=True)
    material[mask] = _cluster_chroma(rg, tol, max_materials)
    segment[mask] = 0
    nxt = 1
    for k in np.unique(material[mask]):
        here = material == k
        lab, n = ndimage.label(here, structure=np.ones((3, 3), bool))
        if n == 0:
            continue
        segment[here], nxt = _large_parts(lab, n, here, min_pixels, nxt)
    return material, segment


#: `_direction_jumps`: neighbours whose in-plane directions ``m/|m|`` differ by more than this
#: [degrees] (and by `DIRECTION_JUMP_Z` of their own noise) are on an occlusion boundary or a
#: crease. Measured with the defaults on the bench's synthetic equinox scenes (96 px): 52 / 75 /
#: 55 % of the pixels on a boundary between two objects are found at 0 / 40 / 65 N, 1.3 / 0.4 /
#: 1.0 % of the others are (limbs, the ground's contact shadows); Mitsuba equinox renders (true
#: mask): 0.8-3.9 % of the pixels off object boundaries (the box's creases among them).
DIRECTION_JUMP_DEG = 30.0
DIRECTION_JUMP_Z = 4.0
#: ... and the two in-plane vectors ``m`` this fraction of the largest ``|m|`` nearby apart
#: (next to n = +-pole the direction turns fast, ``m`` does not).
DIRECTION_JUMP_REL = 0.45


def _direction_jumps(
    m, dir_sd, ok, min_deg=DIRECTION_JUMP_DEG, min_z=DIRECTION_JUMP_Z, min_rel=DIRECTION_JUMP_REL
):
    """Pixels (both of each 4-neighbour pair) where the in-plane direction ``m/|m|`` jumps.

    The in-plane direction is what the equinox sun path measures free of the albedo (a
    texture scales ``|m|``, not its direction) and of the undecided sign, so its jumps mark
    occlusion boundaries and creases without depending on either; across a smooth surface it
    turns gradually, except next to ``n = +-pole`` where ``m`` passes through 0 and its
    direction through every angle (``m`` itself stays smooth there): a jump also needs the
    vectors to differ by ``min_rel`` of the largest ``|m|`` within 4 px. ``m`` (H, W, 3) is
    the in-plane fit, ``dir_sd`` (H, W) the direction's 1-sigma noise [radians], ``ok`` the
    pixels with an in-plane fit.
    """
    from scipy import ndimage

    H, W = ok.shape
    m = np.asarray(m, np.float64)  # float32 would turn the 1e-300 floor into 0
    ok = ok & np.all(np.isfinite(m), -1)
    mv = np.where(ok[..., None], m, 0.0)
    mag = np.linalg.norm(mv, axis=-1)
    mhat = mv / np.maximum(mag, 1e-300)[..., None]
    scale = ndimage.maximum_filter(mag, size=9)
    jumps = np.zeros((H, W), bool)
    sd = np.where(np.isfinite(dir_sd), dir_sd, np.inf)
    for a, b in (
        ((slice(None, -1), slice(None)), (slice(1, None), slice(None))),
        ((slice(None), slice(None, -1)), (slice(None), slice(1, None))),
    ):
        pair = ok[a] & ok[b]
        pair &= np.linalg.norm(mv[a] - mv[b], axis=-1) > min_rel * np.maximum(scale[a], scale[b])
        ang = np.arccos(np.clip(np.sum(mhat[a] * mhat[b], -1), -1.0, 1.0))
        jump = pair & (ang > math.radians(min_deg)) & (ang > min_z * np.hypot(sd[a], sd[b]))
        jumps[a] |= jump
        jumps[b] |= jump
    return jumps


def _large_parts(lab, n: int, here, min_pixels: int, first: int):
    """Labels ``first..`` for the parts of ``lab`` (``n`` parts) with at least ``min_pixels``
    pixels, 0 for the smaller ones, at the pixels ``here``; and the next free label."""
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    big = np.flatnonzero(sizes[1:] >= min_pixels) + 1
    relabel = np.zeros(n + 1, np.int32)
    relabel[big] = np.arange(first, first + big.size, dtype=np.int32)
    return relabel[lab[here]], first + int(big.size)


def _split_at_direction_jumps(material, segment, jumps, min_pixels: int = 20):
    """Segments (`material_segments`) re-cut so that none connects across ``jumps``.

    A material's connected part can span two objects that touch in the image (one occluding
    the other) or two faces of a crease: its albedo envelope then mixes both and the
    integrability pieces built on it cross the occlusion. The parts are taken off the jump
    pixels; each jump pixel then joins the nearest part of its material. Parts smaller than
    ``min_pixels`` get label 0 (as in `material_segments`).
    """
    from scipy import ndimage

    inside = segment >= 0
    out = np.where(inside, 0, -1).astype(np.int32)
    nxt = 1
    for k in np.unique(material[inside]):
        here = (material == k) & inside
        lab, n = ndimage.label(here & ~jumps, structure=np.ones((3, 3), bool))
        if n == 0:
            continue
        if (here & jumps).any():
            near = ndimage.distance_transform_edt(
                lab == 0, return_distances=False, return_indices=True
            )
            lab = np.where(here, lab[near[0], near[1]], 0)
        out[here], nxt = _large_parts(lab, n, here, min_pixels, nxt)
    return out


@dataclass
class EquinoxNormals:
    """Result of `equinox_normals`. Maps are (H, W[, 3]), camera frame; NaN = unknown."""

    #: Chosen unit normals (H, W, 3) after visibility and integrability.
    normals: np.ndarray
    #: Candidates on the pole's side (n1) and its mirror (n2), (H, W, 3).
    n1: np.ndarray
    n2: np.ndarray
    #: Albedo used per pixel (H, W) [intensity per unit mean sun irradiance].
    albedo: np.ndarray
    #: Two-fold pixels after visibility (H, W) bool.
    ambiguous: np.ndarray
    #: Sky-coefficient preference for n1 per pixel (log-likelihood ratio x2), NaN elsewhere.
    evidence: np.ndarray
    #: 1-sigma angular uncertainty [degrees] (H, W).
    uncertainty_deg: np.ndarray
    #: `EquinoxFlag` bits (H, W) uint16.
    flags: np.ndarray
    #: Material label (H, W) and segment label (H, W) (see `material_segments`).
    material: np.ndarray
    segment: np.ndarray
    #: Per segment: label, material, pixels, albedo, source ("envelope"/"sky"/"material"),
    #: envelope and sky estimates, their ratio (the margin between the two evidences).
    segments: list = field(default_factory=list)
    #: The in-plane fit behind it.
    fit: InPlaneFit | None = None
    #: The integrability resolution (or None when nothing was two-fold).
    resolution: object | None = None
    #: Summary for report.json.
    report: dict = field(default_factory=dict)
    #: Pixels whose normal is the level-ground prior's zenith (H, W) bool (see `_ground_prior`).
    ground: np.ndarray | None = None
    #: The part of `uncertainty_deg` from the fit's noise alone (without the albedo's spread,
    #: `_albedo_spread`) [degrees] (H, W): the pipeline's height solve weights by it.
    noise_uncertainty_deg: np.ndarray | None = None


def _robust_upper(values: np.ndarray, q: float) -> float:
    """The upper envelope of ``|m| = rho sqrt(1 - n_p^2)`` over a segment: ``rho``.

    Where the normals cross the path plane the density of ``|m|`` is singular just below
    ``rho`` (``d|m|/dn_p = 0`` there), so its mode among the upper values marks ``rho``; the
    quantile ``q`` caps it (a few outliers above -- highlight residue, bounce -- move a high
    quantile, not the mode).
    """
    v = np.sort(values[np.isfinite(values)])
    if v.size == 0:
        return float("nan")
    upper = float(v[min(v.size - 1, int(round(q * (v.size - 1))))])
    if v.size < 30:
        return upper
    lo = float(v[int(0.6 * (v.size - 1))])
    top = v[v >= lo]
    bins = max(8, min(60, top.size // 8))
    hist, edges = np.histogram(top, bins=bins, range=(lo, upper))
    smooth = np.convolve(hist, [1, 2, 1], mode="same")
    k = int(np.argmax(smooth))
    return float(min(0.5 * (edges[k] + edges[k + 1]), upper))


def _sky_albedo(mag, mhat, c, pole, up, ground_albedo, var_c, chunk: int = 16384):
    """Per pixel, for each sign, the albedo ``rho`` that makes ``rho V(n(rho))`` equal the sky
    coefficient ``c`` (grid over ``r = |m|/rho``). Returns (rho_plus, rho_minus, cost_plus,
    cost_minus) arrays (N,). Works in chunks of ``chunk`` pixels (bounded memory)."""
    rs = np.linspace(0.05, 1.0, 96)
    n_all = len(mag)
    out = np.full((4, n_all), np.nan)
    for a in range(0, n_all, chunk):
        b = min(n_all, a + chunk)
        for j, sg in enumerate((1.0, -1.0)):
            n = mhat[a:b, None, :] * rs[None, :, None] + sg * np.sqrt(1 - rs**2)[
                None, :, None
            ] * np.asarray(pole)
            V = sky_view(n, up, ground_albedo)  # (n, R)
            rho = mag[a:b, None] / rs[None]
            cost = (c[a:b, None] - rho * V) ** 2 / var_c[a:b, None]
            k = np.argmin(cost, axis=1)
            ar = np.arange(b - a)
            out[j, a:b] = rho[ar, k]
            out[2 + j, a:b] = cost[ar, k]
    return out[0], out[1], out[2], out[3]


def _candidates(mhat, r, pole):
    """The mirror pair ``mhat r +- sqrt(1 - r^2) p`` (n1 on the pole's side)."""
    np_ = np.sqrt(np.clip(1.0 - r**2, 0.0, 1.0))[..., None]
    ip = mhat * r[..., None]
    return ip + np_ * pole, ip - np_ * pole


def _segment_albedo(
    mag,
    mhat,
    c,
    var_c,
    ok,
    material,
    segment,
    pole,
    up,
    ground_albedo,
    q,
    sky_err,
    planar_deg,
    fold_test=True,
):
    """Per segment the albedo from the evidence; on a planar segment its one in-plane fraction.

    A curved segment whose normals cross the path plane reaches ``|m| = rho`` there: its albedo
    is the robust upper envelope (quantile ``q``) of ``|m|`` -- the thesis's K_D^sun, per
    segment. A planar segment (in-plane directions within ``planar_deg``) never does; but its
    normal is one vector, so ``r = |n_perp|`` is one number for it (any spread of ``|m|`` there is
    texture), found from the sky coefficient's ratio ``c/|m| = V(n)/r`` for each side of the
    path plane; the side whose constant normal explains the ratios better is kept.
    Returns ``(albedo (H, W), r_plus, r_minus, table)``: on planar segments ``r_plus`` and
    ``r_minus`` (H, W) are the in-plane fractions of the hypotheses on the pole's side and
    the other (NaN elsewhere: there ``r = |m| / albedo`` for both).
    """
    from scipy import ndimage

    H, W = mag.shape
    albedo = np.full(H * W, np.nan)
    r_plus = np.full(H * W, np.nan)
    r_minus = np.full(H * W, np.nan)
    table = []
    sky_ok = up is not None
    mag_f, mhat_f, c_f, var_f = mag.ravel(), mhat.reshape(-1, 3), c.ravel(), var_c.ravel()
    seg_ok = np.where(ok, segment, 0)
    seg_f = seg_ok.ravel()
    # Pixel indices per segment (one sort, no full-image pass per segment).
    idx_all = np.flatnonzero(seg_f > 0)
    order = idx_all[np.argsort(seg_f[idx_all], kind="stable")]
    labs, starts = np.unique(seg_f[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    boxes = ndimage.find_objects(seg_ok)
    members = {}
    for lab, i0, i1 in zip(labs, starts, ends, strict=True):
        idx = order[i0:i1]
        members[int(lab)] = idx
        mg = mag_f[idx]
        env = _robust_upper(mg, q)
        mean_dir = np.median(mhat_f[idx], axis=0)
        mean_dir = mean_dir / max(np.linalg.norm(mean_dir), 1e-12)
        spread = _spread_deg(mhat_f[idx])
        row = {
            "segment": int(lab),
            "material": int(np.bincount(material.ravel()[idx]).argmax()),
            "pixels": int(idx.size),
            "in_plane_spread_deg": spread,
            "envelope": env,
        }
        planar = sky_ok and spread < planar_deg
        s2 = np.empty(0, np.int64)
        if sky_ok:
            s2 = idx[np.isfinite(c_f[idx]) & (c_f[idx] > 0)]
            if not planar and s2.size > 4000:  # only reported: a regular subsample will do
                s2 = s2[:: int(math.ceil(s2.size / 4000))]
        if s2.size >= 4:
            rp, rm, _, _ = _sky_albedo(
                mag_f[s2],
                mhat_f[s2],
                c_f[s2],
                pole,
                up,
                ground_albedo,
                (var_f[s2] + (sky_err * c_f[s2]) ** 2) + 1e-12,
            )
            row["sky_albedo_plus"] = float(np.median(rp))
            row["sky_albedo_minus"] = float(np.median(rm))
        if planar and "sky_albedo_plus" in row:
            var_rel = var_f[s2] / np.maximum(c_f[s2], 1e-12) ** 2 + sky_err**2
            qobs = np.log(c_f[s2] / np.maximum(mag_f[s2], 1e-12))
            # One normal per hypothesis (the plane's): r from the median sky ratio.
            for sign, rho, r_map in ((1.0, rp, r_plus), (-1.0, rm, r_minus)):
                r_s = float(np.clip(np.median(mag_f[s2] / rho), 0.0, 1.0))
                n_s = mean_dir * r_s + sign * np.sqrt(max(0.0, 1.0 - r_s**2)) * pole
                qp = np.log(sky_view(n_s, up, ground_albedo) / max(r_s, 1e-3))
                cost = float(np.sum(np.minimum((qobs - qp) ** 2 / var_rel, 16.0)))
                r_map[idx] = r_s
                key = "plus" if sign > 0 else "minus"
                row[f"r_{key}"] = r_s
                row[f"sky_cost_{key}"] = cost
            albedo[idx] = mag_f[idx] / max(row["r_plus"], 1e-3)
            row.update(source="sky (planar segment: one normal per side)")
            row["albedo"] = float(np.median(albedo[idx]))
        else:
            fold = True
            if fold_test:
                box = boxes[int(lab) - 1]
                # The ridge inside (the depth test) alone: where |m| stays flat the envelope
                # pixels are still at one angle to the path plane near it (the sky scale's
                # reading, `_fold_sky_scale`, takes them), but no albedo.
                row["ridge_inside"] = _has_fold(mag[box], seg_ok[box] == lab, env, min_drop=None)
                row["flat"] = bool(np.percentile(mg, 10) > FOLD_MIN_DROP * env)
                fold = row["ridge_inside"] and not row["flat"]  # = _has_fold(min_drop=0.9)
            row["fold"] = bool(fold)
            albedo[idx] = env
            row.update(source="envelope" if fold else "envelope (no fold: a lower bound)")
            row["albedo"] = env
            if "sky_albedo_plus" in row and env > 0:
                row["sky_to_envelope"] = max(row["sky_albedo_plus"], row["sky_albedo_minus"]) / env
        table.append(row)
    # A curved segment without a fold: its envelope only bounds the albedo from below; the
    # albedo of the same material where a fold shows it takes its place, else it stays unknown.
    folded = {}
    for r in table:
        if r["source"] == "envelope":
            folded.setdefault(r["material"], []).append(r["albedo"])
    for row in table:
        if row["source"] != "envelope (no fold: a lower bound)":
            continue
        idx = members[row["segment"]]
        vals = folded.get(row["material"], [])
        if vals and max(vals) >= row["envelope"]:
            row["albedo"] = float(max(np.median(vals), row["envelope"]))
            row["source"] = "material (envelope of its folded segments)"
            albedo[idx] = row["albedo"]
        else:
            row["source"] = "none (no fold, no folded segment of its material)"
            albedo[idx] = np.nan
    # Parts too small to judge alone take their material's median segment albedo.
    small = (ok & (segment == 0)).ravel()
    mat_f = material.ravel()
    for k in np.unique(mat_f[small]):
        if folded.get(int(k)):
            albedo[small & (mat_f == k)] = float(np.median(folded[int(k)]))
    return (
        albedo.reshape(H, W),
        r_plus.reshape(H, W),
        r_minus.reshape(H, W),
        table,
    )


#: `_has_fold`: a fold's ridge has ``|m|`` falling away from it: at least a tenth of the
#: segment's pixels lie below this fraction of the envelope (``|n_p| > 0.44``, 26 deg off the
#: path plane).
FOLD_MIN_DROP = 0.9


def _has_fold(
    mag,
    sel,
    env,
    near: float = 0.97,
    min_depth: float = 2.0,
    min_drop: float | None = FOLD_MIN_DROP,
) -> bool:
    """Whether a segment's normals cross the path plane inside it (a fold of ``|m|``).

    Where the normals cross the plane ``|m| = rho`` is a ridge with ``|m|`` falling to both
    sides, so the pixels near the envelope lie inside the segment. When the segment never
    reaches the plane its largest ``|m|`` sit on its rim (the part closest to the plane) and
    the envelope is only a lower bound of the albedo. Test: the median distance to the
    segment's rim of the pixels within ``near`` of the envelope is at least ``min_depth`` px,
    and ``|m|`` falls below `FOLD_MIN_DROP` of the envelope on at least a tenth of the
    segment (``min_drop``; None: the depth test alone). A curved segment whose ``|m|`` stays
    flat keeps its normals at one angle to the path plane (a cone about the pole: the front of
    a vertical cylinder seen from the pole's side, Mitsuba lat40 equinox: ``|n_perp|``
    0.64-0.74, 51 % of its pixels within 3 % of the envelope, whose "ridge" is texture): the
    envelope there is ``rho |n_perp|``, no albedo.
    """
    from scipy import ndimage

    top = sel & (mag >= near * env)
    if top.sum() < 5:
        return False
    if min_drop is not None and np.percentile(mag[sel], 10) > min_drop * env:
        return False
    # Padded: a segment cut out of a bigger image by its bounding box still has its rim there.
    depth = ndimage.distance_transform_edt(np.pad(sel, 1))[1:-1, 1:-1]
    return bool(np.median(depth[top]) >= min_depth)


#: Level-ground prior (`_ground_prior`): a candidate region holds at least this fraction of the
#: fitted pixels (and `GROUND_MIN_PIXELS`) ...
GROUND_MIN_FRACTION = 0.05
GROUND_MIN_PIXELS = 100
#: ... and at least this share of the mask's lowest tenth of pixels (along the image's "down",
#: the zenith's projection reversed): the surface the objects stand on.
GROUND_MIN_LOW_SHARE = 0.25
#: The prior runs only where the sky test excludes meridian tilts beyond this [degrees]
#: (ground_sky_ratio 1.3: from about latitude 40 on at the equinox).
GROUND_MAX_TILT_DEG = 25.0
#: Largest turn of an area's in-plane direction across it (linear fit in the image, 5th to
#: 95th percentile) [degrees]. Measured: level ground 0.1-3.2 (96 px composite scenes at 40 and
#: 65 N), a 64 px sphere's strip through the zenith's direction 28.
GROUND_MAX_TURN_DEG = 8.0
#: Width of the opening that keeps only areas of agreeing directions [pixels]: a curved
#: surface's strip whose in-plane direction happens to match the zenith's is narrower.
GROUND_OPENING_PX = 5


#: The scene's sky scale (`_fold_sky_scale`) needs at least this many fold pixels; with fewer
#: the clear-sky profile's own scale stands (1).
SKY_SCALE_MIN_PIXELS = 30
#: A fold pixel lies within this fraction of its segment's envelope (``r >= 0.97``: the normal
#: within ~14 deg of the path plane, ``V(n)`` within a few per cent of ``V(m/|m|)``); above
#: ``1.05 x`` the envelope are outliers the envelope's mode left out.
SKY_SCALE_FOLD_BAND = (0.97, 1.05)


def _fold_sky_scale(mag, mhat, c, ok, segment, up, ground_albedo, q, planar_deg, fold_test=True):
    """The scene's sky scale: the sky coefficient per unit of the sky model where the normal is
    known, at the folds of the curved segments.

    ``c`` is in the units of the sky profile ``g_f``, whose scale is the clear-sky model's
    DHI/DNI (`fit_in_plane`: a gauge the data cannot fix); a real sky's differs by the
    aerosols and the sky's anisotropy (Mitsuba's Hosek-Wilkie sky at turbidity 3: DHI/DNI
    0.18 against pvlib's 0.12), and the joint estimation of ``g_f``'s shape moves it too. On a
    segment whose normals cross the path plane the pixels at the envelope have ``|m| = rho``
    and ``n = m/|m|``: there ``c = S rho V(n)`` gives the scale ``S = c / (|m| V(m/|m|))``
    with nothing unknown. The segments are `_segment_albedo`'s curved ones (in-plane spread
    at least ``planar_deg``; envelope at quantile ``q``) whose ridge lies inside them
    (`_has_fold`'s depth test): those whose ``|m|`` stays flat count too (no albedo, but
    their envelope pixels keep one angle to the path plane near it; Mitsuba lat65 equinox:
    the only such segment, ``|n_perp|`` up to 0.93). Returns ``(S, pixels)``; ``(1.0, n)``
    when fewer than `SKY_SCALE_MIN_PIXELS` fold pixels exist (the clear-sky model's scale
    stands).
    """
    from scipy import ndimage

    lo, hi = SKY_SCALE_FOLD_BAND
    seg_ok = np.where(ok, segment, 0)
    seg_f = seg_ok.ravel()
    mag_f, mhat_f, c_f = mag.ravel(), mhat.reshape(-1, 3), c.ravel()
    # Pixel indices per segment from one sort, as in `_segment_albedo`.
    idx_all = np.flatnonzero(seg_f > 0)
    order = idx_all[np.argsort(seg_f[idx_all], kind="stable")]
    labs, starts = np.unique(seg_f[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    boxes = ndimage.find_objects(seg_ok)
    vals = []
    for lab, i0, i1 in zip(labs, starts, ends, strict=True):
        idx = order[i0:i1]
        mg = mag_f[idx]
        env = _robust_upper(mg, q)
        if not np.isfinite(env) or env <= 0 or _spread_deg(mhat_f[idx]) < planar_deg:
            continue
        if fold_test:
            box = boxes[int(lab) - 1]
            if not _has_fold(mag[box], seg_ok[box] == lab, env, min_drop=None):
                continue
        cc = c_f[idx]
        use = np.isfinite(cc) & (cc > 0) & (mg >= lo * env) & (mg <= hi * env)
        if not use.any():
            continue
        v = sky_view(mhat_f[idx[use]], up, ground_albedo)
        vals.append(cc[use] / np.maximum(mg[use] * v, 1e-12))
    n = int(sum(v.size for v in vals))
    if n < SKY_SCALE_MIN_PIXELS:
        return 1.0, n
    return float(np.median(np.concatenate(vals))), n


def _meridian_tilts_passing(up, pole, ground_albedo, lim):
    """The tilts [deg] of a plane inside the meridian plane (toward the pole > 0) whose sky
    ratio ``V(n) |u_perp| / |n_perp|`` stays within ``[1/lim, lim]`` of level's: what the
    sky test cannot tell from level ground (the interval around 0)."""
    w = pole - float(pole @ up) * up
    if np.linalg.norm(w) < 1e-9:
        return None
    w = w / np.linalg.norm(w)
    s = float(np.linalg.norm(up - float(up @ pole) * pole))
    tilts = np.arange(0.0, 90.5, 0.5)
    out = []
    for sign in (1.0, -1.0):
        last = 0.0
        for t in tilts:
            n = np.cos(np.radians(t)) * up + sign * np.sin(np.radians(t)) * w
            n_perp = float(np.linalg.norm(n - float(n @ pole) * pole))
            k = float(sky_view(n, up, ground_albedo)) * s / max(n_perp, 1e-9)
            if not 1.0 / lim <= k <= lim:
                break
            last = t
        out.append(sign * last)
    return [out[1], out[0]]


#: `_level_planar_segments`: the opening of its per-pixel area [pixels]. Measured on the
#: bench's 96 px equinox scenes at 0 N, seeds 7-11: 5 (as `GROUND_OPENING_PX`) 3.49 deg /
#: coverage 0.387, 3 3.02 / 0.420, none 2.84 / 0.443; on Mitsuba lat0 (automatic mask) 3 and 5
#: put no pixel of the true object mask into it, none one.
LEVEL_OPENING_PX = 3


def _level_planar_segments(
    ok, segment, seg_table, mag, mhat, var_mag, pole, up, ray, o, info, require_low=True
):
    """The level-ground prior where the sky cannot test it (low latitudes), on planar segments.

    Near the equator the zenith lies almost in the path plane: a plane tilted toward the pole
    or away changes ``|n_perp|`` too little for the sky to see (`_meridian_tilts_passing`:
    +-48 deg at 0 N), so `_ground_prior` does not run. The planar segments' own sky ratio then
    decided the ground by a knife edge: where its ``r`` clipped at 1 the level answer came out
    (bench scene, 0 N, seeds 7-9: the ground returned at 4-7 deg), where it did not the ground
    was undecided (seeds 10 and 11: coverage 0.04 and 0.15). Here the level answer is taken on
    the planar segments whose median in-plane direction is the zenith's within
    `PLANAR_LEVEL_DEG`, that face the camera, when together they hold at least
    `GROUND_MIN_LOW_SHARE` of the mask's lowest tenth (the ground under the objects), as
    `_ground_prior` does at higher latitudes; report.json says the meridian tilt is assumed
    (``level_assumed``). With ``require_low=False`` (the sky-tested ground already found, at
    higher latitudes) the segments only join it, and each must also pass `_ground_prior`'s
    turn test: bench scenes at 40 / 65 N, seeds 7-11, 7.67 / 12.83 -> 7.56 / 12.49 deg,
    better or equal on all ten, Mitsuba unchanged. Returns ``(ground (H, W) bool, info)``.
    """
    from scipy import ndimage

    H, W = ok.shape
    ground = np.zeros((H, W), bool)
    u_perp = up - float(up @ pole) * pole
    s = float(np.linalg.norm(u_perp))
    if s < 0.15:
        return ground, info
    u_hat = u_perp / s
    visible = np.sum(ray * up, -1) < -o["facing_tolerance"]
    down = -np.asarray(up[:2], np.float64)
    if np.linalg.norm(down) <= 0.2 or not ok.any():
        return ground, info
    yy, xx = np.mgrid[0:H, 0:W]
    t = (xx * down[0] + yy * down[1]) / np.linalg.norm(down)
    lowest = ok & (t >= np.percentile(t[ok], 90))
    rows = []
    for row in seg_table:
        if "sky_cost_plus" not in row:  # not planar
            continue
        sel = ok & (segment == row["segment"]) & visible
        if sel.sum() < 0.5 * row["pixels"]:
            continue
        med = np.median(mhat[sel], axis=0)
        cos = float(med @ u_hat) / max(float(np.linalg.norm(med)), 1e-12)
        ang = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
        if ang <= PLANAR_LEVEL_DEG and not require_low:
            # Joining the sky-tested ground: a segment must also be one plane by the level
            # test of `_ground_prior` (its in-plane direction turns by at most
            # GROUND_MAX_TURN_DEG across it). Without it, at 40 / 65 N seed 7 a sphere's top
            # joined (101 / 197 px at 12.7 / 20.6 deg).
            phi = np.degrees(np.arctan2(np.cross(u_hat, mhat[sel]) @ pole, mhat[sel] @ u_hat))
            a = np.stack([np.ones(phi.size), xx[sel], yy[sel]], axis=1).astype(np.float64)
            coef = np.linalg.lstsq(a, phi, rcond=None)[0]
            trend = a[:, 1:] @ coef[1:]
            turn = float(np.percentile(trend, 95) - np.percentile(trend, 5))
            if turn > GROUND_MAX_TURN_DEG:
                continue
        if ang <= PLANAR_LEVEL_DEG:
            ground |= sel
            rows.append({"segment": int(row["segment"]), "pixels": int(sel.sum()), "dir_deg": ang})
    # Per pixel as in `_ground_prior`: the in-plane direction agrees (here within
    # PLANAR_LEVEL_DEG or 3 sigma of its own noise) and the pixel lies inside an area of such
    # pixels (an opening): a segment's rim pixels on an object's edge are left out.
    with np.errstate(invalid="ignore"):
        pix_ang = np.degrees(np.arccos(np.clip(mhat @ u_hat, -1.0, 1.0)))
    sig = np.degrees(np.sqrt(np.maximum(var_mag, 0.0)) / np.maximum(mag, 1e-12))
    tol = np.maximum(PLANAR_LEVEL_DEG, 3.0 * np.nan_to_num(sig, nan=90.0))
    ground &= np.isfinite(pix_ang) & (pix_ang <= tol)
    box = np.ones((LEVEL_OPENING_PX, LEVEL_OPENING_PX), bool)
    ground = ndimage.binary_opening(ground, structure=box) & ground
    low_share = float((lowest & ground).sum() / max(int(lowest.sum()), 1))
    accepted = bool(ground.any() and (low_share >= GROUND_MIN_LOW_SHARE or not require_low))
    info = dict(info)
    info["level_assumed" if require_low else "joined_planar"] = {
        "segments": rows,
        "low_share": low_share,
        "accepted": accepted,
        "why": "planar segments along the zenith's in-plane direction; the meridian tilt "
        "is not testable here and assumed level"
        if require_low
        else "planar segments along the zenith's in-plane direction, one plane by the turn "
        "test, joined to the sky-tested ground",
    }
    if not accepted:
        return np.zeros((H, W), bool), info
    info["pixels"] = int(ground.sum())
    return ground, info


def _ground_prior(mag, mhat, c, var_mag, ok, pole, up, ray, o, sky_scale=1.0):
    """Pixels a level-ground prior may decide: ``n = up`` where the data agree with it.

    On a near-great-circle path a pixel shows only ``m = rho n_perp``; for level ground
    ``n_perp`` is the zenith's in-plane part ``u_perp``, whatever the albedo. Material segments
    are not used (a textured ground falls apart into many). Instead:

    * per pixel, the in-plane direction ``m/|m|`` lies within ``max(ground_dir_deg, 3 sigma)``
      of ``u_perp`` (sigma from the fit's covariance) and the zenith faces the camera; an
      opening of `GROUND_OPENING_PX` keeps only areas of such pixels (a curved surface's strip
      whose direction crosses the zenith's is narrower). A plane tilted with an east-west
      component fails this (its ``n_perp`` turns by about ``tilt / |u_perp|``);
    * a plane's in-plane direction is one vector: fitted linearly in the image, the signed
      direction may turn by at most `GROUND_MAX_TURN_DEG` across an area (between its 5th and
      95th percentile), which a curved surface's strip does not pass;
    * per connected area: large (`GROUND_MIN_FRACTION` of the fitted pixels, at least
      `GROUND_MIN_PIXELS`), its median direction within ``ground_dir_deg``, and consistent
      with the sky. A tilt inside the meridian plane (toward the pole or away; a vertical
      face toward the equator too) keeps ``m``'s direction and changes only ``|n_perp|``,
      which the sky coefficient sees: for level ground ``c = S rho V(up) = S rho`` with
      ``rho = |m| / |u_perp|`` and ``S`` the sky's strength in the units of the sky profile,
      so the median of ``c |u_perp| / |m|`` must lie within a factor ``ground_sky_ratio`` of
      ``S``. ``S`` is not known: the clear-sky profile's own scale (1) is one reference, the
      objects' folds another (``sky_scale``, `_fold_sky_scale`: where a curved surface's
      normals cross the path plane ``n = m/|m|`` is known, and with it ``c / (|m| V(n)) = S``;
      a real sky's DHI/DNI differs from pvlib's clear sky by the aerosols: Mitsuba's
      Hosek-Wilkie sky at turbidity 3 has 0.18 against 0.12, and its ground reads 2.0-2.2
      against the model's scale, 0.86-0.93 against the folds'). Where the folds refute the
      model's scale (``S`` outside ``[1/lim, lim]``) the ratio must agree with ``S``; where
      they agree with it, with either (the folds read 1.1-1.5x above a level ground next to
      the objects, whose sky they partly hide: synth at 65 N, 1.18 against 0.80). The
      meridian tilts it cannot exclude are reported
      (`_meridian_tilts_passing`; with 1.3 at latitude 40: -24..+14 deg, at 65: -8..+6 deg);
      where they reach beyond `GROUND_MAX_TILT_DEG` (low latitudes) the prior does not run;
    * one area must be low in the image (at least `GROUND_MIN_LOW_SHARE` of the mask's
      lowest tenth along the image's "down", the zenith's projection reversed): the ground.
      Then the other areas that pass the tests are taken as level too (the ground beyond an
      object that cuts it; a level top face); without such a ground none is.

    Needs the zenith (``up``) at least ~9 deg from the path's pole (``|u_perp| >= 0.15``).
    Returns ``(ground (H, W) bool, info dict for report.json)``.
    """
    from scipy import ndimage

    H, W = ok.shape
    ground = np.zeros((H, W), bool)
    info = {"enabled": True, "pixels": 0, "areas": []}
    if up is None:
        info["reason"] = "no camera orientation: the zenith is unknown"
        return ground, info
    u_perp = up - float(up @ pole) * pole
    s = float(np.linalg.norm(u_perp))
    info["zenith_in_plane"] = s
    lim = o["ground_sky_ratio"]
    info["meridian_tilt_not_excluded_deg"] = _meridian_tilts_passing(
        up, pole, o["ground_albedo"], lim
    )
    if s < 0.15:
        info["reason"] = "the zenith is within 9 deg of the path's pole (nothing to test)"
        return ground, info
    passing = info["meridian_tilt_not_excluded_deg"]
    if passing is None or max(abs(passing[0]), abs(passing[1])) > GROUND_MAX_TILT_DEG:
        # Near the equator the zenith lies almost in the path plane: a meridian tilt changes
        # |n_perp| too little for the sky to see it.
        info["reason"] = (
            f"the sky cannot exclude meridian tilts beyond {GROUND_MAX_TILT_DEG:g} deg here "
            "(the zenith is too close to the path plane)"
        )
        info["tilt_gate"] = True
        return ground, info
    u_hat = u_perp / s
    refs = {float(sky_scale)} if not 1.0 / lim <= sky_scale <= lim else {1.0, float(sky_scale)}
    visible = np.sum(ray * up, -1) < -o["facing_tolerance"]
    yy, xx = np.mgrid[0:H, 0:W]
    down = -np.asarray(up[:2], np.float64)
    if np.linalg.norm(down) > 0.2:  # the camera does not look straight down: "low" has a sense
        t = (xx * down[0] + yy * down[1]) / np.linalg.norm(down)
        lowest = ok & (t >= np.percentile(t[ok], 90)) if ok.any() else ok
    else:
        lowest = ok.copy()
    with np.errstate(invalid="ignore", divide="ignore"):
        ang = np.degrees(np.arccos(np.clip(mhat @ u_hat, -1.0, 1.0)))
        sig = np.degrees(np.sqrt(np.maximum(var_mag, 0.0)) / np.maximum(mag, 1e-12))
        ratio = c * s / np.maximum(mag, 1e-12)
    tol = np.maximum(o["ground_dir_deg"], 3.0 * np.nan_to_num(sig, nan=90.0))
    pix_ok = ok & visible & np.isfinite(ang) & (ang <= tol)
    box = np.ones((GROUND_OPENING_PX, GROUND_OPENING_PX), bool)
    area = ndimage.binary_opening(pix_ok, structure=box) & pix_ok
    lab, n = ndimage.label(area, structure=np.ones((3, 3), bool))
    min_px = max(GROUND_MIN_PIXELS, int(GROUND_MIN_FRACTION * ok.sum()))
    n_low = max(int(lowest.sum()), 1)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    rows = []
    for k in np.flatnonzero(sizes[1:] >= min_px) + 1:
        sel = lab == k
        med = np.median(mhat[sel], axis=0)
        med_ang = float(np.degrees(np.arccos(np.clip(med @ u_hat / np.linalg.norm(med), -1, 1))))
        use_c = sel & np.isfinite(ratio) & (c > 0)
        kr = float(np.median(ratio[use_c])) if use_c.sum() >= 10 else float("nan")
        # A plane's in-plane direction is one vector; a curved surface's turns across the
        # area (a sphere's strip through the zenith's direction): the signed angle about the
        # pole, fitted linearly in the image, may change by at most GROUND_MAX_TURN_DEG.
        phi = np.degrees(np.arctan2(np.cross(u_hat, mhat[sel]) @ pole, mhat[sel] @ u_hat))
        a = np.stack([np.ones(phi.size), xx[sel], yy[sel]], axis=1).astype(np.float64)
        coef = np.linalg.lstsq(a, phi, rcond=None)[0]
        trend = a[:, 1:] @ coef[1:]
        turn = float(np.percentile(trend, 95) - np.percentile(trend, 5))
        row = {
            "pixels": int(sel.sum()),
            "low_share": float((lowest & sel).sum() / n_low),
            "median_direction_deg": med_ang,
            "direction_turn_deg": turn,
            "sky_ratio": kr,
            "accepted": False,
        }
        checks = {
            "level": med_ang <= o["ground_dir_deg"] and turn <= GROUND_MAX_TURN_DEG,
            "sky": bool(np.isfinite(kr) and any(ref / lim <= kr <= ref * lim for ref in refs)),
        }
        row["failed"] = [name for name, v in checks.items() if not v]
        if not row["failed"] and row["low_share"] >= GROUND_MIN_LOW_SHARE:
            row["accepted"] = True
            ground |= sel
        elif not row["failed"]:
            row["failed"] = ["low"]
        rows.append((row, sel))
    # Once the ground is found, other areas that pass the level and sky tests are level too
    # (the ground beyond an object that cuts it, a level top face).
    if ground.any():
        for row, sel in rows:
            if row["failed"] == ["low"]:
                row.update(accepted=True, failed=[], joined="level area besides the ground")
                ground |= sel
    info["areas"] = [row for row, _ in rows]
    info["pixels"] = int(ground.sum())
    return ground, info


def _sky_validation(evidence, one, known, n1, min_pixels: int = 50):
    """How often the sky evidence agrees with visibility where visibility decided.

    Visibility is a hard constraint; the sky-view model is not (unmodelled bounce and
    interreflection inflate the sky coefficient and bias it toward upward-facing candidates).
    On the pixels one candidate of which faces away, the evidence's sign is checked against the
    visible candidate. Returns ``(agreement in [0, 1] or NaN, pixels used)``.
    """
    ev = np.asarray(evidence, np.float64)
    use = one & np.isfinite(ev) & (np.abs(ev) > 1.0)
    if use.sum() < min_pixels:
        return float("nan"), int(use.sum())
    is1 = np.all(np.isclose(known[use], n1[use], atol=1e-6), axis=-1)
    agree = (ev[use] > 0) == is1
    return float(agree.mean()), int(use.sum())


def _spread_deg(dirs) -> float:
    """Robust spread of unit vectors (N, 3): median angle to their median direction [deg]."""
    d = np.median(dirs, axis=0)
    d = d / max(np.linalg.norm(d), 1e-12)
    return float(np.degrees(np.median(np.arccos(np.clip(dirs @ d, -1, 1)))))


def _total_curl(n, ambiguous) -> float:
    """Mean squared curl ``(p_y - q_x)^2`` (EQ52/53) over the cells touching a two-fold pixel,
    orthographic gradients with slopes clipped at 80 deg as in the ambiguity kernel."""
    fin = np.all(np.isfinite(n), -1)
    nn = np.where(fin[..., None], n, np.array([0.0, 0.0, -1.0]))
    nz = np.minimum(nn[..., 2], -0.17)
    p = -nn[..., 0] / nz
    q = -nn[..., 1] / nz
    curl = (np.diff(p, axis=0)[:, :-1] - np.diff(q, axis=1)[:-1, :]) ** 2
    ok = fin[:-1, :-1] & fin[1:, :-1] & fin[:-1, 1:]
    ok &= ambiguous[:-1, :-1] | ambiguous[1:, :-1] | ambiguous[:-1, 1:]
    return float(curl[ok].sum() / max(int(ok.sum()), 1))


def _pieces(ambiguous, regions, segment, outside_kernel=None):
    """Integrability regions cut along the segments (connected parts), labels 1..; 0 for the
    kernel's boundary pixels (region 0). Pixels ``outside_kernel`` (not given to the
    integrability kernel) are cut along their segments alone."""
    from scipy import ndimage

    inside = regions > 0
    if outside_kernel is not None:
        inside = inside | outside_kernel
    key = np.where(
        ambiguous & inside, np.maximum(regions, 0).astype(np.int64) * 100003 + segment, -1
    )
    out = np.zeros(ambiguous.shape, np.int64)
    valid = key >= 0
    if not valid.any():
        return out
    _, inv = np.unique(key[valid], return_inverse=True)
    compact = np.zeros(ambiguous.shape, np.int64)
    compact[valid] = inv + 1
    nxt = 1
    for k, sl in enumerate(ndimage.find_objects(compact), start=1):
        if sl is None:
            continue
        lab, n = ndimage.label(compact[sl] == k, structure=np.ones((3, 3), bool))
        if n:
            box = out[sl]
            box[lab > 0] = lab[lab > 0] + (nxt - 1)
            nxt += n
    return out


def _gradients(n):
    """Orthographic gradients ``(p, q)`` of unit normals (..., 3) in the OpenCV camera frame,
    ``p = -n_x/n_z``, ``q = -n_y/n_z``, slopes clipped at 80 deg as in the ambiguity kernel."""
    ms = math.tan(math.radians(80.0))
    nz = np.minimum(n[..., 2], -1e-6)
    return np.clip(-n[..., 0] / nz, -ms, ms), np.clip(-n[..., 1] / nz, -ms, ms)


def _cell_curl(p, q):
    """Curl ``dp/dy - dq/dx`` of the 2x2 cells of (H, W) gradient maps, (H-1, W-1) (EQ52/53),
    with the ambiguity kernel's stencil."""
    dp_dy = 0.5 * ((p[1:, :-1] + p[1:, 1:]) - (p[:-1, :-1] + p[:-1, 1:]))
    dq_dx = 0.5 * ((q[:-1, 1:] + q[1:, 1:]) - (q[:-1, :-1] + q[1:, :-1]))
    return dp_dy - dq_dx


def _curl_chi2(n):
    """Squared cell curl (EQ52/53) of a normal field (H, W, 3) over its variance under
    isotropic noise of the normals, (H-1, W-1): a gradient's noise grows as ``1/n_z^2`` toward
    grazing, so an unweighted integral prefers whichever candidate faces the camera more
    (noise curl, not shape). With the variance each candidate's cells are chi-square under
    noise and the two integrals compare as likelihoods. Normals facing away count as at the
    80 deg slope clip."""
    nz = np.maximum(np.abs(np.nan_to_num(n[..., 2], nan=1.0)), math.cos(math.radians(80.0)))
    v = 1.0 / nz**4 + 1.0 / nz**2
    var = 0.25 * (v[:-1, :-1] + v[:-1, 1:] + v[1:, :-1] + v[1:, 1:])
    return _cell_curl(*_gradients(np.nan_to_num(n))) ** 2 / var


#: `_local_integrability`: the window [cells] over which a pixel's own integrability evidence
#: is summed, and the paired significance and margin at which it counts.
LOCAL_CHECK_BOX = 11
LOCAL_CHECK_Z = 3.0
LOCAL_CHECK_MARGIN = 0.1
#: The confidence of a pixel the check contradicts is multiplied by this.
LOCAL_CHECK_CONFIDENCE = 0.5


def _local_integrability(
    n1f, n2f, two_fold, segment, cut=None, box=LOCAL_CHECK_BOX, weighting="chi2"
):
    """Per pixel the integrability evidence (EQ52/53) of the ``box`` x ``box`` cells around it.

    Only cells whose four corners are two-fold, in one segment and in the pixel's own part
    (connected component of the two-fold pixels off ``cut``, e.g. the boundary band where the
    candidates come close: the path plane's crossing, across which the right candidate
    changes) count. So no neighbour's current choice enters (a region's choice does not vote
    for itself), no cell straddles a material boundary (often an occlusion) and no window
    reaches across the boundary band. ``weighting``: "chi2" divides each cell's squared curl
    by the candidate's own curl variance under noise (`_curl_chi2`: unbiased on noise, but a
    candidate pair whose ``|n_p|`` is off reads as the other candidate more often), "kernel"
    weights both by the smaller ``n_z^2`` as the integrability kernel does (biased toward the
    more frontal candidate under noise: 12 % of the decisive windows wrong on a 64 px sphere
    with 1 deg of noise). Returns ``(choice (H, W) int8: 1 or 2, the candidate whose window is
    more integrable; z (H, W): |E1 - E2| over the paired standard deviation of the cell
    differences; margin (H, W): |E1 - E2| / (E1 + E2))``, 0 where no cell counts.
    """
    from scipy import ndimage

    H, W = two_fold.shape
    if weighting == "kernel":
        # The kernel's weight, the same for both candidates: the smaller n_z^2.
        zz = np.fmax(n1f[..., 2], n2f[..., 2])
        zw = np.nan_to_num(np.where(zz < 0, zz * zz, 0.0))
        cw = np.minimum.reduce([zw[:-1, :-1], zw[:-1, 1:], zw[1:, :-1], zw[1:, 1:]])
        e1 = cw * _cell_curl(*_gradients(np.nan_to_num(n1f))) ** 2
        e2 = cw * _cell_curl(*_gradients(np.nan_to_num(n2f))) ** 2
    elif weighting == "chi2":
        e1 = _curl_chi2(n1f)
        e2 = _curl_chi2(n2f)
    else:
        raise ValueError(f"weighting: expected 'chi2' or 'kernel', got {weighting!r}")
    part_sel = two_fold & (segment > 0)
    if cut is not None:
        part_sel &= ~cut
    # Parts: connected two-fold pixels of one segment off the cut.
    part = np.zeros((H, W), np.int64)
    nxt = 0
    for lab, sl in enumerate(ndimage.find_objects(np.where(part_sel, segment, 0)), start=1):
        if sl is None:
            continue
        comp, n = ndimage.label(part_sel[sl] & (segment[sl] == lab))
        box_p = part[sl]
        box_p[comp > 0] = comp[comp > 0] + nxt
        nxt += n
    c = part[:-1, :-1]
    same = (c == part[:-1, 1:]) & (c == part[1:, :-1]) & (c == part[1:, 1:]) & (c > 0)
    same &= np.isfinite(e1) & np.isfinite(e2)
    cell_part = np.where(same, c, 0)
    diff = np.where(same, e1 - e2, 0.0)
    tot = np.where(same, e1 + e2, 0.0)
    choice = np.zeros((H, W), np.int8)
    z = np.zeros((H, W))
    margin = np.zeros((H, W))
    h = box // 2
    for lab, sl in enumerate(ndimage.find_objects(cell_part), start=1):
        if sl is None:
            continue
        y0, y1 = max(sl[0].start - h, 0), min(sl[0].stop + h, H - 1)
        x0, x1 = max(sl[1].start - h, 0), min(sl[1].stop + h, W - 1)
        own = cell_part[y0:y1, x0:x1] == lab
        d = np.where(own, diff[y0:y1, x0:x1], 0.0)
        sums = [
            ndimage.uniform_filter(v, box, mode="constant")
            for v in (d, d * d, np.where(own, tot[y0:y1, x0:x1], 0.0))
        ]
        # A pixel reads the cells around its own top-left corner; only its own part's.
        px = part[y0:y1, x0:x1] == lab
        # The window sums are means x box^2; the paired z needs that factor once.
        zb = box * np.abs(sums[0]) / np.sqrt(np.maximum(sums[1], 1e-300))
        mb = np.abs(sums[0]) / np.maximum(sums[2], 1e-300)
        has = px & (sums[1] > 0)
        choice[y0:y1, x0:x1][has] = np.where(sums[0][has] < 0, 1, 2)
        z[y0:y1, x0:x1][has] = zb[has]
        margin[y0:y1, x0:x1][has] = mb[has]
    return choice, z, margin


def _small_and_insignificant(region_row, margin_tol=0.1, min_significance=3.0) -> bool:
    """A kernel region below its ``min_region_pixels`` is flagged SMALL_REGION, not UNDECIDED,
    and handed to the kernel's per-pixel refinement; when its own integrals do not decide it
    either (margin below ``margin_tol`` or significance below ``min_significance``, the
    kernel's defaults) its choice is a guess, not a decision."""
    if region_row is None or not bool(region_row["small"]):
        return False
    return bool(
        float(region_row["margin"]) < margin_tol
        or float(region_row["significance"]) < min_significance
    )


#: `_regions_spanning_jumps`: a region spans an occlusion when it holds pieces of at least
#: this many pixels of two or more segments and at least `SPAN_MIN_JUMPS` jump pixels.
SPAN_MIN_PIECE = 20
SPAN_MIN_JUMPS = 3
#: The confidence of a pixel in such a region is multiplied by this (`equinox_stage`).
SPAN_CONFIDENCE = 0.5


def _regions_spanning_jumps(regions, segment, decided, jumps):
    """Pixels (H, W) of the integrability regions that span an occlusion.

    The kernel's regions are connected through the two-fold pixels, so one region can run
    across an occlusion boundary or a crease (where the in-plane direction jumps,
    `_direction_jumps`) onto another surface, and its one choice is made for both. Measured
    on the bench's 96 px synthetic equinox scenes (seeds 7-11): 20-59 % of such regions'
    decided two-fold pixels on the wrong candidate at 65 N, 9-26 % at 40 N, against 0-12 %
    elsewhere on 7 of 9 scenes with both kinds (the pipeline's confidence-error rank
    correlation +0.36 -> -0.41 at 65 N seed 7, more negative on all ten 40 / 65 N scenes; none
    flagged on the Mitsuba renders). On 64 px scenes it is weaker: the flagged pixels were the
    worse ones on 3 of 6 (40 / 65 N, seeds 7-9). A confidence signal, not a reason to drop
    the choice.
    """
    out = np.zeros(regions.shape, bool)
    labs = np.unique(regions[decided & (regions > 0)])
    for lab in labs:
        sel = regions == lab
        if int((sel & jumps).sum()) < SPAN_MIN_JUMPS:
            continue
        segs = segment[sel & decided & (segment > 0)]
        if segs.size == 0:
            continue
        counts = np.bincount(segs)
        if int((counts >= SPAN_MIN_PIECE).sum()) >= 2:
            out |= sel
    return out


def _decide(
    res,
    n1f,
    n2f,
    normals,
    ambiguous,
    evidence,
    segment,
    planar,
    seg_table,
    one,
    known,
    n1,
    evidence_min,
    min_pixels,
    mhat,
    planar_piece_deg=8.0,
):
    """The final choice per piece (integrability region x segment); updates ``normals``.

    * Curved pieces: the integrability kernel's choice (EQ52/53 with its refinement) stands
      unless the kernel calls the region undecided (or small with insignificant integrals,
      `_small_and_insignificant`); then the summed sky evidence decides if it
      reaches ``evidence_min`` *and* the sky evidence agrees with visibility on at least 80 % of
      the pixels visibility settled (`_sky_validation`); else the piece is undecided.
    * Planar pieces: both candidate fields are planes, equally integrable (the kernel's
      integral then only prefers the candidate seen more frontally, whose gradients and so
      noise curl are smaller): the segment's sky costs of its two one-normal hypotheses
      decide when they differ by ``evidence_min`` and the sky passed its visibility check;
      else undecided. So is a flat piece of a curved segment.

    Returns ``(undecided (H, W) bool, rows for report.json, sky check dict)``.
    """
    agreement, n_check = _sky_validation(evidence, one, known, n1)
    sky_ok = bool(np.isfinite(agreement) and agreement >= 0.8)
    sky_check = {"agreement_with_visibility": agreement, "pixels": n_check, "trusted": sky_ok}
    regions = np.asarray(res.regions)
    kernel_undecided = np.asarray(res.undecided, bool)

    pieces = _pieces(ambiguous, regions, segment, outside_kernel=planar & ambiguous)
    ev = np.nan_to_num(evidence).ravel()
    seg_rows = {r["segment"]: r for r in seg_table}
    table = {int(r["label"]): r for r in res.region_table}
    H, W = ambiguous.shape
    undecided = np.zeros(H * W, bool)
    rows = []
    pf, seg_f, reg_f = (
        pieces.ravel(),
        np.maximum(segment, 0).ravel(),
        np.maximum(regions, 0).ravel(),
    )
    planar_f, kund_f, mhat_f = planar.ravel(), kernel_undecided.ravel(), mhat.reshape(-1, 3)
    nf, n1_f, n2_f = normals.reshape(-1, 3), n1f.reshape(-1, 3), n2f.reshape(-1, 3)
    # Pixel indices per piece from one sort (no full-image pass per piece).
    idx_all = np.flatnonzero(pf > 0)
    order = idx_all[np.argsort(pf[idx_all], kind="stable")]
    labs, starts = np.unique(pf[order], return_index=True)
    ends = np.r_[starts[1:], len(order)]
    for lab, i0, i1 in zip(labs, starts, ends, strict=True):
        sel = order[i0:i1]
        seg = int(np.bincount(seg_f[sel]).argmax())
        reg = int(np.bincount(reg_f[sel]).argmax())
        kr = table.get(reg)
        row = {
            "piece": int(lab),
            "region": reg,
            "segment": seg,
            "pixels": int(sel.size),
            "integrability_margin": None if kr is None else float(kr["margin"]),
            "sky_evidence": float(ev[sel].sum()),
        }
        choice = 0  # 0: the kernel's choice stands; 1/2: this candidate; -1: undecided
        if planar_f[sel].mean() > 0.5 and "sky_cost_plus" in seg_rows.get(seg, {}):
            d = seg_rows[seg]["sky_cost_minus"] - seg_rows[seg]["sky_cost_plus"]
            row["planar_sky_cost_difference"] = float(d)
            if sky_ok and abs(d) >= evidence_min:
                choice, by = (1 if d > 0 else 2), "sky (planar hypotheses, validated)"
            elif not sky_ok:
                choice, by = -1, "undecided (planar; the sky model failed its visibility check)"
            else:
                choice, by = -1, "undecided (planar: the sky does not tell the two planes apart)"
        elif sel.size >= min_pixels and _spread_deg(mhat_f[sel]) < planar_piece_deg:
            # Not a planar segment, but this piece of it is flat: both candidate fields are
            # planes there, which integrability cannot tell apart.
            choice, by = -1, "undecided (flat piece: both candidates integrable)"
        elif seg <= 0:
            # Fragments too small to be a segment borrow their material's albedo: their
            # candidates are guesses, not evidence.
            choice, by = -1, "undecided (fragment without its own albedo evidence)"
        elif kund_f[sel].mean() <= 0.5 and not _small_and_insignificant(kr):
            by = "integrability"
        elif sky_ok and abs(row["sky_evidence"]) >= evidence_min:
            choice, by = (1 if row["sky_evidence"] > 0 else 2), "sky (validated by visibility)"
        else:
            # Undecided by the kernel and by the sky. A piece below ``min_pixels`` once kept
            # the kernel's refined (per-pixel ICM) guess: on the bench's 96 px equinox scenes at
            # 0 N those guesses were mostly wrong (seeds 8-9: 9 of 10 pieces >= 10 px, z 0.1-2.3).
            choice, by = -1, "undecided" if sel.size >= min_pixels else "undecided (small piece)"
        if choice == 1:
            nf[sel] = n1_f[sel]
        elif choice == 2:
            nf[sel] = n2_f[sel]
        elif choice == -1:
            undecided[sel] = True
        row.update(decided_by=by, choice=int(choice))
        rows.append(row)
    normals[...] = nf.reshape(H, W, 3)  # (a no-op when reshape gave a view)
    undecided = undecided.reshape(H, W)
    return undecided, rows, sky_check


def equinox_normals(
    intensity,
    sun_cam,
    *,
    mask=None,
    valid=None,
    pole=None,
    irradiance=None,
    sky_profile=None,
    chroma=None,
    view=None,
    up_cam=None,
    ground_albedo: float = 0.2,
    noise_sigma: float | None = None,
    min_lit: int = 4,
    envelope_quantile: float = 0.95,
    sky_model_error: float = 0.1,
    facing_tolerance: float = 0.05,
    max_uncertainty_deg: float = 10.0,
    resolve: bool = True,
    tau_deg: float = 10.0,
    planar_deg: float = 4.0,
    fold_test: bool = True,
    albedo_slack: float = 0.25,
    evidence_clip: float = 4.0,
    evidence_min: float = 9.0,
    min_piece_pixels: int = 20,
    undecided_unknown: bool = True,
    bounce_rounds_max: int = 0,
    ground_prior: bool = True,
    ground_dir_deg: float = 3.0,
    ground_sky_ratio: float = 1.3,
    local_check: bool = True,
    occlusion_split_deg: float | None = DIRECTION_JUMP_DEG,
    span_cut: bool = True,
    level_planar: bool = True,
) -> EquinoxNormals:
    """Normals on a near-great-circle sun path from albedo evidence, visibility and integrability.

    Parameters
    ----------
    intensity : (F, H, W, 3) or (F, H, W)
        Linear frames with the sky in them (the in-plane fit takes the sky per pixel); a colour
        stack also gives the materials' chromaticity when ``chroma`` is not given.
    sun_cam : (F, 3)
        Unit vectors toward the sun, camera frame.
    mask : (H, W) bool, optional
    valid : (F, H, W) bool, optional
        Usable samples (clipped and highlight samples False).
    pole : (3,), optional
        Pole of the path plane; default `solargonio.sun.sun_path_geometry(sun_cam).pole`.
    irradiance, sky_profile : (F,), optional
        Starts of the per-frame sun irradiance and sky profile (see `fit_in_plane`).
    chroma : (H, W, 3), optional
        Diffuse colour per pixel (e.g. the separation's K_D) for the materials; default the
        colour of each pixel's lit frames.
    view : (H, W, 3), optional
        Rays from the camera into the scene (``Camera.view_rays()``); default orthographic
        ``(0, 0, 1)``.
    up_cam : (3,), optional
        Zenith in the camera frame; without it there is no sky evidence.
    ground_albedo : float
        Ground albedo of the sky-view model ``V(n)``.
    noise_sigma : float, optional
    min_lit : int
    envelope_quantile : float
        Cap of a segment's albedo: the quantile of ``|m|`` above the envelope's mode (see
        `_robust_upper`).
    sky_model_error : float
        Relative error of the sky-view model, added to the sky coefficient's variance.
    facing_tolerance : float
        A candidate faces away when ``n . ray > facing_tolerance`` (cosine).
    max_uncertainty_deg : float
        Flag ILL_CONDITIONED above [degrees].
    resolve : bool
        Resolve the remaining two-fold pixels by integrability (`resolve_ambiguity`).
    tau_deg : float
        Boundary threshold of the integrability regions [degrees]; ``2 tau_deg`` is tried too
        and kept when its resolved field is 10 % more integrable.
    planar_deg : float
        A segment whose in-plane directions agree within this (median angle) [degrees] is
        planar: one normal per side of the path plane, from the sky ratio.
    fold_test : bool
        Take a curved segment's envelope as its albedo only where its normals cross the path
        plane inside it (`_has_fold`); else its material's, else unknown.
    albedo_slack : float
        Visibility rejects a candidate only if it also faces away with ``r (1 + slack)``
        (an albedo that much lower).
    evidence_clip, evidence_min : float
        Per-pixel sky log-likelihood ratios are clipped at ``evidence_clip``; a region's sum
        decides when at least ``evidence_min`` and the sky passed its visibility check.
    min_piece_pixels : int
        Pieces (integrability region x segment) at least this big are judged on their own.
    undecided_unknown : bool
        Undecided pixels get NaN normals (else the integrability kernel's guess, flagged).
    bounce_rounds_max : int
        Rounds of refitting with the light of the sunlit ground modelled from the current
        normals (``bounce`` of `fit_in_plane`). Default 0: measured on a shiny 64 px sphere at
        40 deg N with ground bounce, one round raised the MAE from 8.9 to 20.7 deg and the
        oracle-choice error from 8.8 to 11.4 deg (the ground's light on a face depends on
        the very sign being decided, and its strength on the ground's unknown albedo).
    ground_prior : bool
        Level-ground prior (`_ground_prior`): on the large flat segment at the bottom of the
        image whose in-plane directions agree with the zenith's and whose sky coefficient
        agrees with a level surface, ``n = up`` (flagged GROUND_PRIOR). Needs ``up_cam``.
    ground_dir_deg : float
        Direction tolerance of the level-ground test (at least 3 sigma of the pixel's own)
        [degrees].
    ground_sky_ratio : float
        Largest factor between the sky coefficient and a level surface's, ``c |u_perp| / |m|``
        against 1 (the meridian-tilt test).
    local_check : bool
        Check each integrability decision against the pixel's own window of cells
        (`_local_integrability`, `LOCAL_CHECK_BOX` cells, significance `LOCAL_CHECK_Z`, margin
        `LOCAL_CHECK_MARGIN`): where it prefers the other candidate the pixel is flagged
        LOCALLY_CONTRADICTED (its normal kept; `equinox_stage` multiplies its confidence by
        `LOCAL_CHECK_CONFIDENCE`, the pipeline flags it LOW_MARGIN). Planar segments are not
        checked (both of their candidate planes are integrable).
    occlusion_split_deg : float or None
        Segments are cut where the in-plane direction ``m/|m|`` of neighbours jumps by more
        than this [degrees] (`_direction_jumps`: occlusion boundaries and creases, found
        without the albedo or the sign), so that no segment's albedo envelope and no
        integrability piece spans two surfaces. None: materials' connected parts only.
    span_cut : bool
        Where an integrability region spans an occlusion (`_regions_spanning_jumps`), run the
        kernel again with that region's direction-jump pixels cut out of its mask
        (`_span_cut`; the cut pixels are UNDECIDED, unknown); report.json ``span_cut``.
    level_planar : bool
        Where the sky cannot test the level-ground prior (low latitudes, `_ground_prior`'s
        tilt gate), take the level answer on the planar segments along the zenith's in-plane
        direction (`_level_planar_segments`; flag GROUND_PRIOR; report.json
        ``ground_prior.level_assumed``). Needs ``ground_prior`` and ``up_cam``.

    Returns
    -------
    EquinoxNormals

    Notes
    -----
    What one day at the equinox allows (measured, 64 px spheres with sky, bounce and noise):
    a uniform albedo gives 3-9 deg; several body colours ~15 deg; a multiplicative texture
    ~25 deg (the envelope bounds a textured albedo, it does not give it); a plane stays
    two-fold (both mirror planes are integrable, and the sky model's bias is larger than
    the difference it would have to see). Frames of several days remove the ambiguity: the
    pipeline then does not call this function.
    """
    stack = np.asarray(intensity)
    if stack.ndim == 4 and stack.shape[-1] == 3:
        lum = np.tensordot(stack, _LUMA, axes=([-1], [0])).astype(np.float32)
    elif stack.ndim == 3:
        lum = np.ascontiguousarray(stack, dtype=np.float32)
        stack = None
    else:
        raise InputError(f"intensity: expected (F, H, W, 3) or (F, H, W), got {stack.shape}")
    F, H, W = lum.shape
    m_ = np.ones((H, W), bool) if mask is None else np.asarray(mask, bool)
    if m_.shape != (H, W):
        raise InputError(f"mask: expected shape {(H, W)}, got {m_.shape}")
    sun = np.asarray(sun_cam, np.float64)
    if pole is None:
        from solargonio.sun import sun_path_geometry

        pole = sun_path_geometry(sun).pole
    p = _unit(pole, "pole")
    up = None if up_cam is None else _unit(up_cam, "up_cam")
    ray = (
        np.broadcast_to(np.array([0.0, 0.0, 1.0]), (H, W, 3))
        if view is None
        else np.asarray(view, np.float64)
    )
    if ray.shape != (H, W, 3):
        raise InputError(f"view: expected shape {(H, W, 3)}, got {ray.shape}")
    opts = dict(
        ground_albedo=ground_albedo,
        envelope_quantile=envelope_quantile,
        sky_model_error=sky_model_error,
        facing_tolerance=facing_tolerance,
        max_uncertainty_deg=max_uncertainty_deg,
        resolve=resolve,
        tau_deg=tau_deg,
        planar_deg=planar_deg,
        fold_test=fold_test,
        albedo_slack=albedo_slack,
        evidence_clip=evidence_clip,
        evidence_min=evidence_min,
        min_piece_pixels=min_piece_pixels,
        undecided_unknown=undecided_unknown,
        ground_prior=bool(ground_prior),
        ground_dir_deg=float(ground_dir_deg),
        ground_sky_ratio=float(ground_sky_ratio),
        local_check=bool(local_check),
        span_cut=bool(span_cut),
        level_planar=bool(level_planar),
    )
    fit_kw = dict(
        irradiance=irradiance,
        sky_profile=sky_profile,
        mask=m_,
        valid=valid,
        noise_sigma=noise_sigma,
        min_lit=min_lit,
    )
    fit = fit_in_plane(lum, sun, p, **fit_kw)
    if (m_ & fit.valid).sum() < 4:
        raise DegenerateSceneError("equinox normals: fewer than 4 pixels with lit frames")
    if chroma is None:
        if stack is None:
            chroma = np.ones((H, W, 3), np.float32)
        else:
            # The colour of the direct sun's part: lit frames weighted by their sun shading.
            shade = np.clip(np.einsum("fk,hwk->fhw", sun, np.nan_to_num(fit.m)), 0, None)
            w = (fit.states == STATE_LIT) * shade * fit.irradiance[:, None, None]
            chroma = np.einsum(
                "fhw,fhwc->hwc", w.astype(np.float32), np.nan_to_num(stack).astype(np.float32)
            )
    material, segment = material_segments(chroma, m_ & fit.valid)
    # The sky scale is read on the unsplit segments: a cut segment's new rim fails more folds'
    # depth test, and the level-ground prior's sky test reads the scale at a knife edge
    # (bench scene seed 9 at 40 N: 1.526 -> 1.548 from 234 -> 189 fold pixels refused the
    # whole ground, 4312 px).
    unsplit = segment
    split_info = {"enabled": occlusion_split_deg is not None}
    if occlusion_split_deg is not None:
        mvec = fit.m.astype(np.float64)
        mag = np.linalg.norm(mvec, axis=-1)
        cov = fit.cov.astype(np.float64)
        dir_sd = np.sqrt(np.maximum(cov[..., 0] + cov[..., 3], 0.0) / 2.0) / np.maximum(mag, 1e-12)
        jumps = _direction_jumps(
            mvec,
            dir_sd,
            m_ & fit.valid & (mag > 0),
            min_deg=float(occlusion_split_deg),
        )
        before = int(segment.max(initial=0))
        segment = _split_at_direction_jumps(material, segment, jumps)
        split_info.update(
            deg=float(occlusion_split_deg),
            jump_pixels=int(jumps.sum()),
            segments_before=before,
            segments_after=int(segment.max(initial=0)),
        )
    out = _solve(fit, m_, material, segment, p, up, ray, opts, scale_segment=unsplit)
    bounce_rounds = 0
    if up is not None and ground_albedo > 0 and bounce_rounds_max > 0:
        # Light from the sunlit ground (E_f max(0, u.s_f) x ground albedo x (1 - n.u)/2):
        # at the equinox it looks like in-plane sun shading and inflates |m| on faces turned
        # down; modelled with the current normals and refitted.
        h = fit.irradiance * np.clip(sun @ up, 0.0, None)
        for _ in range(bounce_rounds_max):
            n_now = out.normals
            inplane = (out.n1 + out.n2) / 2.0  # the candidates' common part, where undecided
            n_use = np.where(np.isfinite(n_now), n_now, inplane)
            nu = np.nan_to_num(n_use @ up)
            b = np.nan_to_num(out.albedo) * ground_albedo * (1.0 - nu) / 2.0
            b = np.where(np.isfinite(out.albedo), b, 0.0).astype(np.float32)
            fit = fit_in_plane(lum, sun, p, bounce=(h, b), **fit_kw)
            out = _solve(fit, m_, material, segment, p, up, ray, opts, scale_segment=unsplit)
            bounce_rounds += 1
    out.report["bounce_rounds"] = bounce_rounds
    out.report["occlusion_split"] = split_info
    out.report["ground_albedo"] = ground_albedo if up is not None else None
    return out


#: `_unsupported_planar_answers`: a planar segment's one answer in the path plane is the level
#: ground's when its median in-plane direction is within this of the zenith's [degrees].
#: Measured on the bench's 96 px equinox scenes at 0 N (seeds 7-9): the ground's segments
#: 0.2-6.2 deg off (two small ones 15, returned at 14-15 deg), the upright cylinder's 89-91.
PLANAR_LEVEL_DEG = 10.0


def _unsupported_planar_answers(
    single, segment, mhat, pole, up, evidence, one, known, n1, tol=PLANAR_LEVEL_DEG
):
    """Pixels (H, W) of planar segments whose one answer (both one-normal hypotheses at
    ``r = 1``: the normal in the path plane, not two-fold) rests on nothing but an untrusted
    sky: they become undecided.

    A planar segment's ``r = |n_perp|`` comes from the sky ratio alone; when it reaches 1 the
    two hypotheses meet and the pixels are not two-fold, so the check that makes planar
    pieces undecided where the sky failed its visibility check (`_decide`) never saw them. At
    0 N the upright cylinder is "planar" (all its in-plane directions point east-west) and was
    returned so at 17-59 deg per segment (bench scene seeds 8 and 9, 1279 and 577 px). Kept:
    segments whose median in-plane direction is the zenith's within ``tol`` [degrees] (level
    ground, the known-normal anchor; returned at 4-7 deg there), and all of them where the sky
    is trusted."""
    out = np.zeros(single.shape, bool)
    if up is None or not single.any():
        return out
    agreement, _ = _sky_validation(evidence, one, known, n1)
    if np.isfinite(agreement) and agreement >= 0.8:
        return out
    u_perp = up - float(up @ pole) * pole
    if np.linalg.norm(u_perp) < 1e-6:
        return single.copy()
    u_hat = u_perp / np.linalg.norm(u_perp)
    for lab in np.unique(segment[single]):
        sel = single & (segment == lab)
        med = np.median(mhat[sel], axis=0)
        cos = float(med @ u_hat) / max(float(np.linalg.norm(med)), 1e-12)
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) > tol:
            out |= sel
    return out


def _span_cut(regions, spanning, jumps):
    """The direction-jump pixels (H, W) inside the regions that hold ``spanning`` pixels, and
    how many such regions there are: what `_solve` cuts out of the kernel's mask so that a
    region spanning an occlusion falls apart into its surfaces. Regions that span nothing
    keep their pixels (on the Mitsuba equinox renders none spans: the cut of every jump pixel
    there made lat65's automatic mask 11.62 -> 13.30 deg and halved lat0's coverage)."""
    labs = np.unique(regions[spanning & (regions > 0)])
    inside = np.isin(regions, labs) & (regions > 0)
    return jumps & inside, int(labs.size)


def _choose(
    kernel_mask,
    cut,
    n1f,
    n2f,
    normals0,
    ambiguous0,
    known,
    evidence,
    segment,
    planar,
    seg_table,
    one,
    n1,
    mhat,
    sep,
    o,
):
    """One pass of the choice on the two-fold pixels: the integrability kernel
    (`resolve_ambiguity`) on ``kernel_mask`` at two boundary thresholds, `_decide` per piece
    and the local check (`_local_integrability`). ``cut`` (H, W) bool or None: two-fold pixels
    left out of the kernel's mask on purpose; they are undecided. Nothing is modified in place;
    returns a dict (res, tau_info, normals, undecided, rows, sky_check, contradicted,
    decided)."""
    from solargonio.ambiguity import resolve_ambiguity

    normals = normals0.copy()
    ambiguous = ambiguous0 if cut is None else ambiguous0 & ~cut
    # Two boundary thresholds: a gap in the boundary band (noisy candidates near the path
    # plane, a limb) merges both sides of a surface into one region, which then gets one
    # choice and is half wrong; a wider band closes such gaps but may swallow small regions.
    # The resolution whose whole field is more integrable (total EQ52/53 curl over the
    # two-fold cells, 10 % lower) is kept.
    tried = []
    for tau in (o["tau_deg"], 2.0 * o["tau_deg"]):
        r_k = resolve_ambiguity(
            n1f.astype(np.float32),
            n2f.astype(np.float32),
            kernel_mask,
            min(tau, 60.0),
            ambiguous=ambiguous,
            normals=np.nan_to_num(known).astype(np.float32),
            evidence=np.where(ambiguous, np.nan_to_num(evidence), 0.0).astype(np.float32),
        )
        field = normals.copy()
        field[ambiguous] = np.asarray(r_k.normals)[ambiguous]
        tried.append((_total_curl(field, ambiguous), r_k, float(min(tau, 60.0))))
    pick = 1 if tried[1][0] < 0.9 * tried[0][0] else 0
    res = tried[pick][1]
    tau_info = {
        "tau_deg": tried[pick][2],
        "curl_per_cell": {f"{t[2]:g}": t[0] for t in tried},
    }
    normals[ambiguous] = np.asarray(res.normals)[ambiguous]
    undecided, region_rows, sky_check = _decide(
        res,
        n1f,
        n2f,
        normals,
        ambiguous,
        evidence,
        segment,
        planar,
        seg_table,
        one,
        known,
        n1,
        o["evidence_min"],
        o["min_piece_pixels"],
        mhat,
    )
    if cut is not None:
        undecided = undecided | cut
    # A second, local reading of integrability: a pixel whose own window of cells (no
    # neighbour's choice in it, noise-weighted) prefers the other candidate with significance
    # contradicts its region's choice (a region merged across the path plane's crossing
    # through a gap in the boundary takes one choice for both sides, or the pixel's |n_p| is
    # off): flagged, its confidence lowered (`equinox_stage`).
    contradicted = np.zeros(ambiguous.shape, bool)
    if o["local_check"]:
        curved = ambiguous & ~planar
        band = ambiguous & (sep < float(res.tau_used_deg))  # the kernel's boundary band
        lc, lz, lm = _local_integrability(n1f, n2f, curved, segment, cut=band)
        fin = np.all(np.isfinite(normals), -1)
        d1 = np.sum(np.nan_to_num(normals) * np.nan_to_num(n1f), -1)
        d2 = np.sum(np.nan_to_num(normals) * np.nan_to_num(n2f), -1)
        current = np.where(d1 >= d2, 1, 2)
        contradicted = curved & fin & ~undecided & (lc != current)
        contradicted &= (lz >= LOCAL_CHECK_Z) & (lm >= LOCAL_CHECK_MARGIN)
    decided = ambiguous0 & ~undecided & np.all(np.isfinite(normals), -1)
    return {
        "res": res,
        "tau_info": tau_info,
        "normals": normals,
        "undecided": undecided,
        "rows": region_rows,
        "sky_check": sky_check,
        "contradicted": contradicted,
        "decided": decided,
    }


#: `_albedo_spread`: the relative spread of a segment's albedo is read as the quantile
#: ``ALBEDO_SPREAD_QUANTILE`` of ``|m| / albedo`` minus 1, and taken at least
#: ``ALBEDO_SPREAD_MIN`` and at most ``ALBEDO_SPREAD_MAX``. Measured on the bench's 96 px
#: equinox scenes (40 N seed 7, 65 N seed 8, curved segments >= 60 px, against the truth's
#: ``|m| / |n_perp|``): the quantile 0.17-0.46 on textured segments whose rms log error of
#: the albedo is 0.17-0.43; 0.01-0.14 (with one 0.45) without the texture, rms 0.04-0.20;
#: below the floor it misses segments whose albedo is off as a whole (a material's albedo
#: borrowed from its folded segments: 0.02 against 0.63).
ALBEDO_SPREAD_QUANTILE = 0.9
ALBEDO_SPREAD_MIN = 0.1
ALBEDO_SPREAD_MAX = 0.5


def _albedo_spread(mag, albedo, curved, segment, material):
    """Per pixel (H, W) the relative spread of its segment's albedo; 0 off ``curved``.

    A curved segment takes one albedo, its envelope's (or its material's): what shows that
    the albedo varies within it (a texture, highlight residue, bounce) is how far ``|m|``
    rises above it, as ``|m| <= rho`` for every pixel of a uniform segment. That share
    (`ALBEDO_SPREAD_QUANTILE`) is the segment's spread, at least `ALBEDO_SPREAD_MIN` (the
    envelope's own error: an albedo too high leaves no pixel above it) and at most
    `ALBEDO_SPREAD_MAX`. Small parts (segment 0) take their material's spread.
    """
    out = np.zeros(mag.size)
    seg_f, mat_f = segment.ravel(), material.ravel()
    cur_f = np.asarray(curved, bool).ravel()
    ratio = np.where(cur_f, mag.ravel() / np.where(cur_f, albedo.ravel(), 1.0), np.nan)
    # Pixel indices per segment (one sort, no full-image pass per segment).
    idx = np.flatnonzero(cur_f & (seg_f > 0))
    idx = idx[np.argsort(seg_f[idx], kind="stable")]
    starts = np.unique(seg_f[idx], return_index=True)[1]
    by_material = {}
    ends = np.append(starts[1:], idx.size)[: starts.size]
    for i0, i1 in zip(starts, ends, strict=True):
        members = idx[i0:i1]
        v = float(np.nanquantile(ratio[members], ALBEDO_SPREAD_QUANTILE)) - 1.0
        v = min(max(v, ALBEDO_SPREAD_MIN), ALBEDO_SPREAD_MAX)
        out[members] = v
        by_material.setdefault(int(np.bincount(mat_f[members].clip(0)).argmax()), []).append(v)
    small = np.flatnonzero(cur_f & (seg_f <= 0))
    for k in np.unique(mat_f[small]):
        vals = by_material.get(int(k))
        out[small[mat_f[small] == k]] = float(np.median(vals)) if vals else ALBEDO_SPREAD_MAX
    return out.reshape(mag.shape)


def _solve(fit, m_, material, segment, p, up, ray, o, scale_segment=None) -> EquinoxNormals:
    """Albedo evidence, candidates, visibility, sky evidence and the choice, for one fit.

    ``scale_segment``: the segments whose folds read the sky scale (`_fold_sky_scale`),
    default ``segment``."""
    H, W = m_.shape
    flags = np.zeros((H, W), np.uint16)
    flags[~m_] |= np.uint16(EquinoxFlag.OUTSIDE)
    ok = m_ & fit.valid
    flags[m_ & ~fit.valid] |= np.uint16(EquinoxFlag.TOO_FEW_LIT)
    flags[ok & ((fit.flags & 4) != 0)] |= np.uint16(EquinoxFlag.NO_SKY_SAMPLE)
    flags[ok & ((fit.flags & 16) != 0)] |= np.uint16(EquinoxFlag.LOW_SIGNAL)
    mvec = fit.m.astype(np.float64)
    mag = np.linalg.norm(mvec, axis=-1)
    mhat = mvec / np.maximum(mag, 1e-300)[..., None]
    c = fit.sky.astype(np.float64)
    var_c = np.maximum(fit.cov[..., 5].astype(np.float64), 0.0)
    ground_albedo = o["ground_albedo"]
    sky_model_error = o["sky_model_error"]
    facing_tolerance = o["facing_tolerance"]

    # The sky's strength in the units of the sky profile, read at the folds (`_fold_sky_scale`).
    # Where it refutes the clear-sky model's scale (outside ground_sky_ratio either way) the sky
    # coefficient is read against it: the planar segments' sky albedo, the sky evidence.
    sky_scale, scale_px = (
        _fold_sky_scale(
            mag,
            mhat,
            c,
            ok,
            segment if scale_segment is None else scale_segment,
            up,
            ground_albedo,
            o["envelope_quantile"],
            o["planar_deg"],
            o["fold_test"],
        )  # fmt: skip
        if up is not None
        else (1.0, 0)
    )
    lim = o["ground_sky_ratio"]
    scale_applied = not 1.0 / lim <= sky_scale <= lim
    c_model = c / sky_scale if scale_applied else c
    # Per segment: the albedo (or, on a plane, the in-plane fraction r) from the evidence.
    albedo, r_plus, r_minus, seg_table = _segment_albedo(
        mag,
        mhat,
        c_model,
        var_c / sky_scale**2 if scale_applied else var_c,
        ok,
        material,
        segment,
        p,
        up,
        ground_albedo,
        o["envelope_quantile"],
        sky_model_error,
        o["planar_deg"],
        fold_test=o["fold_test"],
    )
    for row in seg_table:
        if row["source"].startswith("sky"):
            flags[ok & (segment == row["segment"])] |= np.uint16(EquinoxFlag.ALBEDO_FROM_SKY)
    # Level ground (its own evidence and tests, `_ground_prior`): n = up, rho = |m| / |u_perp|.
    ground = np.zeros((H, W), bool)
    ground_info = {"enabled": False}
    if o["ground_prior"]:
        var_m = np.maximum(fit.cov[..., 0] + fit.cov[..., 3], 0.0).astype(np.float64) / 2.0
        ground, ground_info = _ground_prior(
            mag, mhat, c, var_m, ok, p, up, ray, o, sky_scale=sky_scale
        )
        ground_info.update(sky_scale=sky_scale, sky_scale_fold_pixels=scale_px)
        if ground_info.get("tilt_gate") and o["level_planar"]:
            ground, ground_info = _level_planar_segments(
                ok, segment, seg_table, mag, mhat, var_m, p, up, ray, o, ground_info
            )
        elif ground.any() and o["level_planar"]:
            # The sky-tested ground found: planar segments along the zenith's direction that
            # its per-pixel 3 deg test left out join it, if one plane by its turn test (the
            # cylinder's level cap, ground pieces in the objects' shade of the sky).
            extra, ground_info = _level_planar_segments(
                ok & ~ground,
                segment,
                seg_table,
                mag,
                mhat,
                var_m,
                p,
                up,
                ray,
                o,
                ground_info,
                require_low=False,
            )
            ground |= extra
            ground_info["pixels"] = int(ground.sum())
    if ground.any():
        u_perp_len = float(np.linalg.norm(up - float(up @ p) * p))
        albedo = np.where(ground, mag / u_perp_len, albedo)
        r_plus[ground] = np.nan
        r_minus[ground] = np.nan
        flags[ground] &= np.uint16(0xFFFF ^ int(EquinoxFlag.ALBEDO_FROM_SKY))
        flags[ground] |= np.uint16(EquinoxFlag.GROUND_PRIOR)
    no_alb = ok & ~(np.isfinite(albedo) & (albedo > 0))
    flags[no_alb] |= np.uint16(EquinoxFlag.NO_ALBEDO)
    good = ok & ~no_alb

    # Candidates n = mhat r +- sqrt(1 - r^2) p, r = |m| / rho (on a plane each side's own r).
    r = np.where(good, np.clip(mag / np.where(good, albedo, 1.0), 0.0, 1.0), np.nan)
    planar = good & np.isfinite(r_plus)
    flags[planar] |= np.uint16(EquinoxFlag.PLANAR)
    flags[good & ~planar & (mag > albedo)] |= np.uint16(EquinoxFlag.ALBEDO_EXCEEDED)
    r1 = np.where(planar, r_plus, r)
    r2 = np.where(planar, r_minus, r)
    n1 = _candidates(mhat, r1, p)[0]
    n2 = _candidates(mhat, r2, p)[1]
    n1[~good] = np.nan
    n2[~good] = np.nan
    # Visibility, robust to the albedo's uncertainty: a candidate is impossible only if it
    # faces away both at r and at r (1 + albedo_slack) (a lower albedo pulls it toward the
    # in-plane direction, which may face the camera).
    n1h = _candidates(mhat, np.clip(r1 * (1.0 + o["albedo_slack"]), 0.0, 1.0), p)[0]
    n2h = _candidates(mhat, np.clip(r2 * (1.0 + o["albedo_slack"]), 0.0, 1.0), p)[1]
    for cand in (n1, n2, n1h, n2h):  # the prior's one answer: not two-fold, faces the camera
        cand[ground] = up
    away1 = (np.sum(n1 * ray, -1) > facing_tolerance) & (np.sum(n1h * ray, -1) > facing_tolerance)
    away2 = (np.sum(n2 * ray, -1) > facing_tolerance) & (np.sum(n2h * ray, -1) > facing_tolerance)
    # On a planar segment each side's r comes from the sky model alone, too uncertain for a
    # hard visibility verdict between them: both hypotheses stay (the planar sky costs decide,
    # or nothing). But where both face away (or their one answer does, r = 1) no side is
    # possible: unknown. Measured on the bench's 96 px equinox scene at 0 N seed 8: a 59 px
    # segment of the upright cylinder returned at 133 deg, its one normal facing away.
    planar_away = planar & away1 & away2
    away1 &= ~planar
    away2 &= ~planar
    both = good & ((away1 & away2) | planar_away)
    one = good & (away1 ^ away2)
    flags[both] |= np.uint16(EquinoxFlag.FACING_AWAY)
    flags[one] |= np.uint16(EquinoxFlag.BY_VISIBILITY)
    known = np.where(away1[..., None], n2, n1)
    np_ = np.sqrt(np.clip(1.0 - r**2, 0.0, 1.0))
    # Candidates within 2 degrees of each other are one answer.
    sep = np.degrees(np.arccos(np.clip(np.sum(np.nan_to_num(n1) * np.nan_to_num(n2), -1), -1, 1)))
    ambiguous = good & ~away1 & ~away2 & ~both & (sep > 2.0)
    flags[ambiguous] |= np.uint16(EquinoxFlag.AMBIGUOUS)

    # Sky evidence per pixel on the albedo-free ratio c / |m| = V(n) / r (a texture cancels),
    # in log units with the sky model's relative error; clipped so no pixel outvotes a region.
    evidence = np.full((H, W), np.nan, np.float32)
    if up is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            q = np.log(np.maximum(c_model, 1e-12) / np.maximum(mag, 1e-12))
            q1 = np.log(sky_view(np.nan_to_num(n1), up, ground_albedo) / np.maximum(r1, 1e-3))
            q2 = np.log(sky_view(np.nan_to_num(n2), up, ground_albedo) / np.maximum(r2, 1e-3))
            rel_var = var_c / np.maximum(c, 1e-12) ** 2 + sky_model_error**2
            ev = ((q - q2) ** 2 - (q - q1) ** 2) / rel_var
        use = good & np.isfinite(ev) & (c > 0)
        evidence[use] = np.clip(ev[use], -o["evidence_clip"], o["evidence_clip"]).astype(np.float32)

    # Uncertainty: propagate the in-plane covariance through r = |m|/rho, and the albedo's own
    # spread within the pixel's segment (`_albedo_spread`: one albedo for a textured segment).
    cov = fit.cov.astype(np.float64)
    var_mag = np.maximum(cov[..., 0] + cov[..., 3], 0.0) / 2.0
    spread = _albedo_spread(mag, albedo, good & ~planar & ~ground, segment, material)
    # A planar segment's r rests on the sky model's ratio: its relative error.
    spread = np.where(planar, sky_model_error, spread)
    dr_noise = np.sqrt(var_mag) / np.where(good, albedo, 1.0)
    dr = np.hypot(dr_noise, spread * np.nan_to_num(r))
    # n_p = sqrt(1 - r^2): d(angle) = dr / sqrt(1 - r^2) (capped at the sqrt behaviour
    # at the plane, sqrt(2 dr)), plus the in-plane direction's error dm/|m|.
    ddir = np.sqrt(var_mag) / np.maximum(mag, 1e-12)
    unc, unc_noise = (
        np.degrees(np.hypot(np.minimum(d / np.maximum(np_, 1e-6), np.sqrt(2.0 * d)), ddir))
        for d in (dr, dr_noise)
    )
    if ground.any():
        # The prior's error as far as the data see it: the in-plane direction's offset from
        # the zenith's and its own noise (a meridian tilt is invisible here, see _ground_prior).
        off = np.arccos(np.clip(mhat @ ((up - float(up @ p) * p) / u_perp_len), -1.0, 1.0))
        unc = np.where(ground, np.degrees(np.hypot(off, ddir)), unc)
        unc_noise = np.where(ground, unc, unc_noise)
    unc[~good] = np.nan
    unc_noise[~good] = np.nan
    flags[good & (unc > o["max_uncertainty_deg"])] |= np.uint16(EquinoxFlag.ILL_CONDITIONED)

    normals = np.where(ambiguous[..., None], n1, known)
    normals[~good | both] = np.nan
    planar_single = _unsupported_planar_answers(
        planar & good & ~both & ~ambiguous & ~ground, segment, mhat, p, up, evidence, one,
        known, n1,
    )  # fmt: skip
    normals[planar_single] = np.nan
    flags[planar_single] |= np.uint16(EquinoxFlag.UNDECIDED)
    res = None
    region_rows = []
    if o["resolve"] and ambiguous.any():
        n1f = np.where(good[..., None], np.where(ambiguous[..., None], n1, known), np.nan)
        n2f = np.where(good[..., None], np.where(ambiguous[..., None], n2, known), np.nan)
        # Planar segments are decided by their own sky costs (both of their candidate planes
        # are integrable), the level ground by its prior: neither goes into the objects'
        # regions, whose choice it would sway (across a contact the surface is not continuous).
        kernel_mask = good & ~both & ~ground & ~planar
        jumps = _direction_jumps(fit.m, ddir, ok & (mag > 0))
        choice_args = (n1f, n2f, normals, ambiguous, known, evidence, segment, planar)
        choice_args += (seg_table, one, n1, mhat, sep, o)
        first = _choose(kernel_mask, None, *choice_args)
        spanning = first["decided"] & _regions_spanning_jumps(
            np.asarray(first["res"].regions), segment, first["decided"], jumps
        )
        span_cut = {"enabled": bool(o["span_cut"]), "regions": 0, "cut_pixels": 0}
        chosen = first
        if o["span_cut"] and spanning.any():
            # A region spanning an occlusion makes one choice for several surfaces (20-59 %
            # of its decided pixels wrong at 65 N): the kernel runs again with that region's
            # direction-jump pixels cut out of its mask, so the surfaces become regions of
            # their own. Only such regions are cut (`_span_cut`).
            cut, n_cut_regions = _span_cut(np.asarray(first["res"].regions), spanning, jumps)
            cut &= ambiguous
            if cut.any():
                chosen = _choose(kernel_mask & ~cut, cut, *choice_args)
                span_cut.update(regions=n_cut_regions, cut_pixels=int(cut.sum()))
                # The surfaces of a cut region are still decided on less evidence than
                # their own interior would give (their rims are gone, their regions small):
                # they keep the flag of the region they came from (its confidence halved; at
                # 65 N without it the confidence-error rank correlation went -0.65 -> +0.11).
                was_spanning = _span_cut(
                    np.asarray(first["res"].regions), spanning, np.ones_like(cut)
                )[0]
                spanning = chosen["decided"] & (
                    was_spanning
                    | _regions_spanning_jumps(
                        np.asarray(chosen["res"].regions), segment, chosen["decided"], jumps
                    )
                )
        res, tau_info, sky_check = chosen["res"], chosen["tau_info"], chosen["sky_check"]
        region_rows, undecided = chosen["rows"], chosen["undecided"]
        normals[...] = chosen["normals"]
        flags[chosen["contradicted"]] |= np.uint16(EquinoxFlag.LOCALLY_CONTRADICTED)
        flags[undecided] |= np.uint16(EquinoxFlag.UNDECIDED)
        flags[spanning] |= np.uint16(EquinoxFlag.REGION_SPANS_OCCLUSION)
        if o["undecided_unknown"]:
            normals[undecided] = np.nan
    else:
        sky_check = {}
        tau_info = {}
        span_cut = {"enabled": bool(o["span_cut"]), "regions": 0, "cut_pixels": 0}
    # The albedo of the chosen side (planar segments: each side has its own).
    on1 = np.sum(np.nan_to_num(normals) * p, -1) >= 0
    alb_out = np.where(planar, mag / np.maximum(np.where(on1, r1, r2), 1e-3), albedo)
    report = {
        "pixels": int(m_.sum()),
        "fitted": int(ok.sum()),
        "with_albedo": int(good.sum()),
        "by_visibility": int(one.sum()),
        "facing_away": int(both.sum()),
        "two_fold": int(ambiguous.sum()),
        "materials": int(len(np.unique(material[ok]))),
        "segments": seg_table,
        "irradiance": np.round(fit.irradiance, 4).tolist(),
        "sky_profile": np.round(fit.sky_profile, 5).tolist(),
        "sky_evidence": up is not None,
        "regions": int(res.n_regions) if res is not None else 0,
        "region_decisions": region_rows,
        "undecided_pixels": int(((flags & EquinoxFlag.UNDECIDED) != 0).sum()),
        "locally_contradicted_pixels": int(((flags & EquinoxFlag.LOCALLY_CONTRADICTED) != 0).sum()),
        "region_spans_occlusion_pixels": int(
            ((flags & EquinoxFlag.REGION_SPANS_OCCLUSION) != 0).sum()
        ),
        "sky_check": sky_check,
        "boundary": tau_info,
        "span_cut": span_cut,
        "planar_unsupported_pixels": int(planar_single.sum()),
        "median_margin": float(np.median(res.margins))
        if res is not None and res.n_regions
        else None,
        "ground_prior": ground_info,
        "sky_scale": {"value": sky_scale, "fold_pixels": scale_px, "applied": scale_applied},
    }
    return EquinoxNormals(
        normals=normals.astype(np.float32),
        n1=np.where(good[..., None], n1, np.nan).astype(np.float32),
        n2=np.where(good[..., None], n2, np.nan).astype(np.float32),
        albedo=np.where(good & np.isfinite(normals[..., 0]), alb_out, np.nan).astype(np.float32),
        ambiguous=ambiguous,
        evidence=evidence,
        uncertainty_deg=unc.astype(np.float32),
        flags=flags,
        material=material,
        segment=segment,
        segments=seg_table,
        fit=fit,
        resolution=res,
        report=report,
        ground=ground,
        noise_uncertainty_deg=unc_noise.astype(np.float32),
    )


@dataclass
class PipelineEquinox:
    """What `equinox_stage` hands back to the outdoor pipeline (see `solargonio.outdoor`)."""

    #: The normal fit with the equinox answer in it (same type as the pipeline's fit).
    fit: object
    #: The full result.
    result: EquinoxNormals
    #: Sun-only luminance ``y_f - c g_f`` (F, H, W) where the in-plane fit has an answer.
    sun_luminance: np.ndarray
    #: Day-mean sky luminance ``c mean(g)`` (H, W), NaN where unknown.
    sky_luminance: np.ndarray
    #: Two-fold pixels (after visibility) and the undecided ones (unknown), (H, W) bool.
    two_fold: np.ndarray
    undecided: np.ndarray
    #: Pixels decided by the level-ground prior (H, W) bool.
    ground: np.ndarray
    #: Decided two-fold pixels whose own integrability window prefers the other candidate
    #: (`_local_integrability`; flag LOCALLY_CONTRADICTED), (H, W) bool.
    contradicted: np.ndarray
    #: Stage statistics for report.json.
    stats: dict

    def region_resolution(self):
        """The integrability resolution with this stage's undecided pixels, and those the
        local check contradicts or whose region spans an occlusion (low-margin decisions: the
        pipeline flags LOW_MARGIN and halves their confidence), marked UNDECIDED (None when no
        pixel was two-fold)."""
        import dataclasses

        from solargonio.ambiguity import AmbiguityFlag

        res = self.result.resolution
        if res is None:
            return None
        fl = np.asarray(res.flags).copy()
        spans = (self.result.flags & EquinoxFlag.REGION_SPANS_OCCLUSION) != 0
        fl[self.undecided | self.contradicted | spans] |= np.uint8(AmbiguityFlag.UNDECIDED)
        return dataclasses.replace(res, flags=fl)


def equinox_stage(
    fit,
    luminance_with_sky,
    frames,
    sun_cam,
    mask,
    valid,
    *,
    up_cam=None,
    view=None,
    irradiance_prior=None,
    sky_ratio=None,
    chroma=None,
    noise_sigma=None,
    min_lit: int = 4,
    tau_deg: float | None = None,
    ground_albedo: float = 0.2,
    ground_prior: bool = True,
) -> PipelineEquinox:
    """The outdoor pipeline's step for a near-great-circle path: `equinox_normals` on the frames
    *with* their sky (the per-pixel offset is identifiable there; the pipeline's sky stage,
    which needs the full normal, is not), its answer put into the pipeline's normal fit.

    Parameters
    ----------
    fit : solargonio.normals.NormalsFit
        The pipeline's least-squares fit (its irradiance scale is kept for the albedo units).
    luminance_with_sky : (F, H, W)
        Luminance of the frames before the sky removal.
    frames : (F, H, W, 3) or None
        Colour frames (for the materials' chromaticity when ``chroma`` is None).
    sun_cam : (F, 3)
    mask : (H, W) bool
    valid : (F, H, W) bool
        Samples the normal fit may use.
    up_cam : (3,), optional
    view : (H, W, 3), optional
        Rays into the scene (``Camera.view_rays()``); default orthographic.
    irradiance_prior : (F,), optional
        Clear-sky direct-normal irradiance (the start of ``E_f``).
    sky_ratio : (F,), optional
        Clear-sky DHI/DNI per frame (the start of the sky profile ``g_f = ratio E_f``).
    chroma : (H, W, 3), optional
        Diffuse colour (the separation's K_D).
    noise_sigma, min_lit, tau_deg, ground_albedo, ground_prior
        As in `equinox_normals`.
    """
    import dataclasses

    from solargonio.normals import FitFlag

    lum = np.asarray(luminance_with_sky, np.float32)
    F, H, W = lum.shape
    E0 = None if irradiance_prior is None else np.asarray(irradiance_prior, np.float64)
    g0 = None
    if sky_ratio is not None:
        base = np.ones(F) if E0 is None else E0 / max(float(E0.mean()), 1e-12)
        g0 = np.asarray(sky_ratio, np.float64) * base
    kw = {} if tau_deg is None else {"tau_deg": float(tau_deg)}
    eq = equinox_normals(
        lum,
        sun_cam,
        mask=mask,
        valid=valid,
        irradiance=E0,
        sky_profile=g0,
        chroma=chroma if chroma is not None else lit_colour(frames, valid),
        view=view,
        up_cam=up_cam,
        ground_albedo=ground_albedo,
        noise_sigma=noise_sigma,
        min_lit=min_lit,
        ground_prior=ground_prior,
        **kw,
    )
    ef = eq.fit
    known = np.isfinite(eq.normals[..., 0])
    undecided = (eq.flags & EquinoxFlag.UNDECIDED) != 0
    two_fold = eq.ambiguous & mask
    # The pipeline's albedo units: intensity per unit of its own irradiance scale.
    scale = 1.0 / max(float(np.mean(np.asarray(fit.irradiance, np.float64))), 1e-12)
    albedo = (eq.albedo * scale).astype(np.float32)
    if np.asarray(fit.albedo).ndim == 3:
        albedo = np.repeat(albedo[..., None], np.asarray(fit.albedo).shape[2], axis=2)
    flags = np.zeros((H, W), np.uint16)
    flags[~mask] |= np.uint16(FitFlag.OUTSIDE_MASK)
    flags[mask & ((eq.flags & (EquinoxFlag.TOO_FEW_LIT | EquinoxFlag.NO_ALBEDO)) != 0)] |= (
        np.uint16(FitFlag.TOO_FEW_LIT)
    )
    flags[mask & ((eq.flags & EquinoxFlag.LOW_SIGNAL) != 0)] |= np.uint16(FitFlag.LOW_SIGNAL)
    flags[mask & ((eq.flags & EquinoxFlag.ILL_CONDITIONED) != 0)] |= np.uint16(
        FitFlag.ILL_CONDITIONED
    )
    flags[mask & ((eq.flags & EquinoxFlag.FACING_AWAY) != 0)] |= np.uint16(FitFlag.FACING_AWAY)
    flags[mask & ((eq.flags & EquinoxFlag.BY_VISIBILITY) != 0)] |= np.uint16(
        FitFlag.RESOLVED_BY_VISIBILITY
    )
    flags[two_fold] |= np.uint16(FitFlag.AMBIGUOUS | FitFlag.ALBEDO_FROM_PRIOR)
    # Level ground: two-fold per pixel too, decided by a prior (its albedo follows from it).
    ground = mask & np.asarray(eq.ground, bool) & known
    flags[ground] |= np.uint16(FitFlag.AMBIGUOUS | FitFlag.ALBEDO_FROM_PRIOR)
    unc = eq.uncertainty_deg
    conf = np.where(known, 1.0 / (1.0 + (np.nan_to_num(unc, nan=90.0) / 5.0) ** 2), 0.0)
    conf = np.where(two_fold | ground, 0.5 * conf, conf)
    # Where the pixel's own integrability window prefers the mirror image (`_solve`).
    contradicted = mask & ((eq.flags & EquinoxFlag.LOCALLY_CONTRADICTED) != 0)
    conf = np.where(contradicted, LOCAL_CHECK_CONFIDENCE * conf, conf)
    # Where the pixel's region spans an occlusion (one choice for several surfaces).
    spans = mask & ((eq.flags & EquinoxFlag.REGION_SPANS_OCCLUSION) != 0)
    conf = np.where(spans, SPAN_CONFIDENCE * conf, conf).astype(np.float32)
    new_fit = dataclasses.replace(
        fit,
        normals=eq.normals,
        albedo=albedo,
        uncertainty_deg=unc,
        lit_count=ef.lit.astype(np.asarray(fit.lit_count).dtype),
        n1=np.where(known[..., None], eq.normals, eq.n1).astype(np.float32),
        n2=np.where(known[..., None], eq.normals, eq.n2).astype(np.float32),
        # Two-fold before the choice (visibility, integrability, sky): decided here, so the
        # pipeline's ambiguity stage does not run again on them.
        ambiguous=mask & (two_fold | ground | ((eq.flags & EquinoxFlag.BY_VISIBILITY) != 0)),
        flags=flags,
        confidence=conf,
        residual_rms=ef.rms,
        evidence=eq.evidence,
    )
    fin = np.isfinite(ef.sky)
    sun_lum = np.where(fin[None], lum - ef.sky[None] * ef.sky_profile[:, None, None], lum)
    sky_l = np.where(fin, ef.sky * float(np.mean(ef.sky_profile)), np.nan).astype(np.float32)
    big_rows = [r for r in eq.report.get("region_decisions", []) if r["pixels"] >= 20]
    stats = {
        "evidence": "in-plane fit with per-pixel sky offset; albedo per material segment "
        "(envelope, or the sky ratio on planar segments); visibility; integrability "
        "(EQ51-53) per region; sky evidence where validated",
        **{k: v for k, v in eq.report.items() if k not in ("region_decisions", "segments")},
        "segments": eq.segments,
        "pieces": big_rows,
        "small_pieces": len(eq.report.get("region_decisions", [])) - len(big_rows),
        "decided_pixels": int((known & two_fold).sum()),
        "undecided_pixels": int((undecided & mask).sum()),
    }
    return PipelineEquinox(
        fit=new_fit,
        result=eq,
        sun_luminance=sun_lum.astype(np.float32),
        sky_luminance=sky_l,
        two_fold=two_fold,
        undecided=undecided & mask,
        ground=ground,
        contradicted=contradicted,
        stats=stats,
    )


def lit_colour(frames, valid=None) -> np.ndarray:
    """Per pixel the summed colour of its brighter valid samples (above half its brightest),
    (H, W, 3): under the sun mostly the diffuse colour, for the materials' chromaticity."""
    a = np.asarray(frames)
    lum = np.tensordot(a, _LUMA, axes=([-1], [0]))
    ok = np.isfinite(lum) & (np.ones_like(lum, bool) if valid is None else np.asarray(valid))
    lum_ok = np.where(ok, lum, -np.inf)
    bright = ok & (lum_ok >= 0.5 * lum_ok.max(axis=0, keepdims=True))
    return np.einsum("fhw,fhwc->hwc", bright.astype(np.float32), np.nan_to_num(a))
