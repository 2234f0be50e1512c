"""The sun path's two-fold normal ambiguity, resolved by integrability (thesis Sec 6.5, EQ51-53).

Over a near-great-circle sun path each pixel has two candidate normals,
mirror images about the path's plane, that explain its intensities equally well
(`solargonio.normals.fit_normals` marks them ``ambiguous``; the thesis method
`solargonio.normals.thesis_normals` always yields two). Onn and Bruckstein's
integrability constraint picks the right set: the correct field of surface
gradients ``(p, q)`` is curl-free, ``dp/dy - dq/dx = 0``.

The Rust kernel (`_core.resolve_ambiguity_core`):

1. boundary where ``angle(n1, n2) < tau`` (both sets agree), thinned to a
   one-pixel medial axis (Zhang-Suen);
2. regions: connected components off the boundary band, grown back into the
   band up to the medial axis;
3. per region the integrability integrals ``sum_R (dp/dy - dq/dx)^2`` with the
   region in set 1 (EQ52) or set 2 (EQ53), every other pixel at its known or
   neutral value; the smaller wins; ``margin = |E1 - E2| / (E1 + E2)``;
4. refinement beyond the thesis: regions merged through gaps in the boundary
   are split into tiles that may flip on their own evidence, then per-pixel
   iterated conditional modes on the boundary, small or undecided regions and
   along seams.

Onn and Bruckstein's exception, surfaces ``z = F(x) + G(y)`` in a suitable
frame (and flat regions), makes both sets integrable: the margin is then tiny
and the region is flagged `AmbiguityFlag.UNDECIDED`.

Gradients: orthographic form in the OpenCV camera frame, ``p = -n_x/n_z``,
``q = -n_y/n_z`` (``n_z < 0`` facing the camera), clipped at ``max_slope_deg``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from solargonio import _core
from solargonio.errors import InputError

__all__ = ["AmbiguityFlag", "AmbiguityResolution", "resolve_ambiguity", "resolve_fit"]


class AmbiguityFlag(enum.IntFlag):
    """Flag bits of `AmbiguityResolution.flags` (uint8)."""

    #: Outside the mask or a candidate is not finite: normal NaN.
    OUTSIDE = 1
    #: Not ambiguous: the given normal is kept.
    FIXED = 2
    #: On the thinned boundary (medial axis).
    BOUNDARY = 4
    #: In the wide boundary band (``angle(n1, n2) < tau``).
    WIDE_BOUNDARY = 8
    #: The region's margin is below ``margin_tol`` (``z = F(x) + G(y)``, flat, noise).
    UNDECIDED = 16
    #: The region has fewer than ``min_region_pixels`` pixels.
    SMALL_REGION = 32
    #: The refinement changed this pixel's choice from its region's.
    REFINED = 64
    #: The pixel's tile was flipped against its region (a boundary gap mended).
    TILE_FLIPPED = 128


@dataclass(frozen=True)
class AmbiguityResolution:
    """Result of `resolve_ambiguity`. Maps are (H, W[, 3]) in the camera frame."""

    #: Chosen unit normals, float32 (H, W, 3); NaN outside / unknown.
    normals: np.ndarray
    #: int8 (H, W): 1 or 2 = candidate chosen, 0 = not ambiguous (given normal), -1 = outside.
    choice: np.ndarray
    #: int32 (H, W): region label 1.., 0 = boundary or not ambiguous, -1 = outside.
    regions: np.ndarray
    #: `AmbiguityFlag` bits, uint8 (H, W).
    flags: np.ndarray
    #: Per region (index = label - 1): margin ``|E1 - E2| / (E1 + E2)`` in [0, 1].
    margins: np.ndarray
    #: Per region: pixels, cells, integrals E1 (EQ52) and E2 (EQ53), choice (1/2),
    #: undecided and small (bool); a structured array.
    region_table: np.ndarray
    #: Pixels whose choice the refinement changed, and tiles flipped.
    refined_pixels: int
    flipped_tiles: int
    #: Boundary threshold used [degrees] (>= ``tau_deg``, see ``band_fraction``).
    tau_used_deg: float

    @property
    def n_regions(self) -> int:
        """Number of regions."""
        return int(len(self.margins))

    @property
    def undecided(self) -> np.ndarray:
        """Pixels in regions whose margin is too small to decide, (H, W) bool."""
        return (self.flags & AmbiguityFlag.UNDECIDED) != 0


def _normals(a, name, shape=None):
    arr = np.asarray(a)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise InputError(f"{name}: expected shape (H, W, 3), got {arr.shape}")
    if shape is not None and arr.shape != shape:
        raise InputError(f"{name}: expected shape {shape} (as n1), got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.float32)


def _mask_shape(a, name, shape):
    arr = np.asarray(a)
    if arr.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, got {arr.shape}")
    return arr


def _mask(a, name, shape):
    if a is None:
        return None
    arr = np.asarray(a)
    if arr.shape != shape:
        raise InputError(f"{name}: expected shape {shape}, got {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.bool_)


def resolve_ambiguity(
    n1,
    n2,
    mask=None,
    tau_deg: float = 10.0,
    *,
    ambiguous=None,
    normals=None,
    evidence=None,
    min_region_pixels: int = 20,
    margin_tol: float = 0.1,
    refine: bool = True,
    tile: int = 16,
    max_slope_deg: float = 80.0,
    band_fraction: float = 0.1,
    strong_margin: float = 0.5,
    evidence_min: float = 9.0,
    min_significance: float = 3.0,
) -> AmbiguityResolution:
    """Choose, per region, the candidate normal set that is integrable (EQ51-53).

    Parameters
    ----------
    n1, n2 : array (H, W, 3)
        Candidate unit normals, camera frame, ordered consistently (e.g. ``n1`` on
        the pole's side of the path plane, as `fit_normals` and `thesis_normals`
        return them). NaN where unknown.
    mask : array (H, W) bool, optional
        Pixels to consider.
    tau_deg : float
        Boundary threshold on ``angle(n1, n2)`` [degrees]; above the candidates'
        noise, small against their typical separation.
    ambiguous : array (H, W) bool, optional
        Pixels that are two-fold; the others keep ``normals`` (or ``n1``) and act as
        known neighbours. Default: every valid pixel is ambiguous.
    normals : array (H, W, 3), optional
        The known normal of the non-ambiguous pixels.
    evidence : array (H, W), optional
        Per-pixel data preference for ``n1`` (``NormalsFit.evidence``: a
        log-likelihood ratio x2). Summed over a region it decides regions whose
        integrability margin is below ``strong_margin`` when ``|sum| >= evidence_min``.
    min_region_pixels : int
        Smaller regions are flagged and left to the refinement.
    margin_tol : float
        Regions with a margin below this are flagged `AmbiguityFlag.UNDECIDED`.
    refine : bool
        Run the gap-mending refinement (tiles, then per pixel).
    tile : int
        Tile size of the refinement [pixels].
    max_slope_deg : float
        Gradients are clipped at this slope [degrees].
    band_fraction : float
        The boundary threshold is raised to this quantile of ``angle(n1, n2)`` when
        larger than ``tau_deg`` (a biased albedo prior keeps candidates apart on the
        path plane; the boundary is still the valley of smallest separation).
    strong_margin, evidence_min : float
        See ``evidence``.
    min_significance : float
        A region is undecided unless ``|E1 - E2|`` exceeds this many standard
        deviations of the per-cell differences (paired test) and ``margin_tol``.

    Returns
    -------
    AmbiguityResolution
    """
    a = _normals(n1, "n1")
    b = _normals(n2, "n2", a.shape)
    hw = a.shape[:2]
    if not (np.isfinite(tau_deg) and 0 < tau_deg < 180):
        raise InputError(f"tau_deg: expected a value in (0, 180), got {tau_deg}")
    if tile < 2:
        raise InputError(f"tile: expected >= 2 pixels, got {tile}")
    try:
        d = _core.resolve_ambiguity_core(
            a,
            b,
            mask=_mask(mask, "mask", hw),
            ambiguous=_mask(ambiguous, "ambiguous", hw),
            normals=None if normals is None else _normals(normals, "normals", a.shape),
            evidence=None
            if evidence is None
            else np.ascontiguousarray(_mask_shape(evidence, "evidence", hw), dtype=np.float32),
            tau_deg=float(tau_deg),
            min_region=int(min_region_pixels),
            margin_tol=float(margin_tol),
            max_slope_deg=float(max_slope_deg),
            refine=bool(refine),
            tile=int(tile),
            band_fraction=float(band_fraction),
            strong_margin=float(strong_margin),
            evidence_min=float(evidence_min),
            min_significance=float(min_significance),
        )
    except ValueError as exc:
        raise InputError(str(exc)) from None
    n = len(d["region_margin"])
    table = np.zeros(
        n,
        dtype=[
            ("label", np.int32),
            ("pixels", np.int64),
            ("cells", np.int64),
            ("e1", np.float64),
            ("e2", np.float64),
            ("choice", np.int8),
            ("margin", np.float64),
            ("significance", np.float64),
            ("undecided", np.bool_),
            ("small", np.bool_),
            ("evidence", np.float64),
            ("by_evidence", np.bool_),
        ],
    )
    table["label"] = np.arange(1, n + 1)
    table["pixels"] = d["region_pixels"]
    table["cells"] = d["region_cells"]
    table["e1"] = d["region_e1"]
    table["e2"] = d["region_e2"]
    table["choice"] = d["region_choice"]
    table["margin"] = d["region_margin"]
    table["significance"] = d["region_significance"]
    table["undecided"] = d["region_undecided"] > 0
    table["small"] = d["region_small"] > 0
    table["evidence"] = d["region_evidence"]
    table["by_evidence"] = d["region_by_evidence"] > 0
    return AmbiguityResolution(
        normals=d["normals"],
        choice=d["choice"],
        regions=d["regions"],
        flags=d["flags"],
        margins=np.asarray(d["region_margin"], dtype=np.float64),
        region_table=table,
        tau_used_deg=float(d["tau_used_deg"]),
        refined_pixels=int(d["refined_pixels"]),
        flipped_tiles=int(d["flipped_tiles"]),
    )


def resolve_fit(fit, tau_deg: float = 10.0, **kwargs) -> AmbiguityResolution:
    """`resolve_ambiguity` on a `solargonio.normals.NormalsFit` (or `PeakNormals`).

    The fit's unique pixels are the known neighbours. For a `PeakNormals`, pixels
    where one candidate faces away from the camera, or whose sequence evidence
    exceeds ``decisive_evidence`` (default 25, i.e. 5 sigma), are known; the others
    are two-fold.
    """
    valid = fit.valid
    if hasattr(fit, "ambiguous"):
        return resolve_ambiguity(
            fit.n1,
            fit.n2,
            valid,
            tau_deg,
            ambiguous=fit.ambiguous & valid,
            normals=fit.normals,
            evidence=fit.evidence,
            **kwargs,
        )
    # PeakNormals: a candidate that faces away from the camera is impossible, so
    # such pixels are known (the other candidate); so are pixels whose whole sequence
    # decides between the candidates (``PeakNormals.evidence`` beyond
    # ``decisive_evidence``: a small-circle path lights the mirror image in other
    # frames). The rest are two-fold, the evidence a tie-breaker per region.
    from solargonio.normals import PeakFlag

    decisive = float(kwargs.pop("decisive_evidence", 25.0))
    away1 = (fit.flags & PeakFlag.N1_FACING_AWAY) != 0
    away2 = (fit.flags & PeakFlag.N2_FACING_AWAY) != 0
    ev = getattr(fit, "evidence", None)
    ev = np.zeros(valid.shape, np.float32) if ev is None else np.nan_to_num(ev)
    by_vis = valid & (away1 ^ away2)
    by_data = valid & ~by_vis & ~(away1 & away2) & (np.abs(ev) >= decisive)
    known = by_vis | by_data
    use2 = np.where(by_vis, away1, ev < 0)
    normals = np.where(use2[..., None], fit.n2, fit.n1).astype(np.float32)
    return resolve_ambiguity(
        fit.n1,
        fit.n2,
        valid & ~(away1 & away2),
        tau_deg,
        ambiguous=valid & ~known & ~(away1 & away2),
        normals=normals,
        evidence=np.where(known, 0.0, ev).astype(np.float32),
        **kwargs,
    )
