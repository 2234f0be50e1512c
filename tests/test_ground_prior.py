"""Level-ground prior of the equinox stage (`solargonio.albedo._ground_prior`, flag GROUND_PRIOR).

Ground truth: planes rendered here with a known normal (Lambertian, textured albedo, isotropic sky
with the clear-sky DHI/DNI profile, noise) under the real equinox sun directions of a synthetic
site, and the composite synthetic scene, whose ground is level. The prior must take a level plane
and must refuse planes tilted where the data can see the tilt.
"""

from __future__ import annotations

import numpy as np
import pytest
from scenes import composite_scene
from solargonio import synth
from solargonio.albedo import EquinoxFlag, equinox_normals, sky_view
from solargonio.outdoor import (
    FLAG_GROUND_PRIOR,
    clear_sky_irradiance,
    clear_sky_ratio,
    input_from_scene,
    run_outdoor,
)
from solargonio.sun import sun_path_geometry


def _rotate(v, axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    return v * np.cos(a) + np.cross(k, v) * np.sin(a) + k * (k @ v) * (1.0 - np.cos(a))


def _equinox_geometry(lat):
    sc = synth.sun_path_scene(
        latitude_deg=lat, longitude_deg=0.0, date="2026-03-20", n_frames=24, size=(8, 8), seed=1
    )
    inp = input_from_scene(sc)
    el = np.degrees(np.arcsin(np.clip(sc.sun_enu[:, 2], -1.0, 1.0)))
    e, _ = clear_sky_irradiance(el)
    return np.asarray(inp.sun_cam, float), inp.up_cam(), e / e.mean(), clear_sky_ratio(el)


def _plane(lat, tilt, seed=0, shape=(40, 48)):
    """A textured Lambertian plane whose normal is the zenith tilted by ``tilt`` (kind, deg):
    "ew" about the north-south axis (the in-plane direction turns), "meridian" toward the pole
    (> 0) or away from it (the in-plane direction stays)."""
    sun, up, e, k = _equinox_geometry(lat)
    pole = sun_path_geometry(sun).pole
    kind, deg = tilt
    north = pole - (pole @ up) * up
    if kind == "ew":
        n = _rotate(up, north, deg)
    else:
        n = _rotate(up, np.cross(north, up), deg)  # positive: toward the pole
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    rho = 0.4 * (1.0 + 0.3 * np.sin(xx / 3.0) * np.cos(yy / 4.0))
    shade = np.clip(sun @ n, 0.0, None)
    sky = (k * e)[:, None, None] * rho[None] * float(sky_view(n, up, 0.2))
    y = e[:, None, None] * rho[None] * shade[:, None, None] + sky
    y = y + np.random.default_rng(seed).normal(0.0, 0.003, y.shape)
    return y.astype(np.float32), sun, up, e, k, n


def _flagged(lat, tilt):
    y, sun, up, e, k, n = _plane(lat, tilt)
    r = equinox_normals(y, sun, up_cam=up, irradiance=e, sky_profile=k * e)
    return r, (r.flags & EquinoxFlag.GROUND_PRIOR) != 0, n


@pytest.mark.parametrize("lat", [40.0, 65.0])
def test_level_plane_takes_the_zenith(lat):
    r, g, n = _flagged(lat, ("meridian", 0.0))
    # Level: the data agree everywhere (noise 0.3 % of the signal); the opening trims no edge
    # pixel of a plane that fills the image. 95 %: margin for the noisiest pixels.
    assert g.mean() >= 0.95
    err = np.degrees(np.arccos(np.clip(r.normals[g] @ n, -1.0, 1.0)))
    assert err.max() < 0.01  # the prior's answer is the zenith itself
    assert r.report["ground_prior"]["pixels"] == int(g.sum())


@pytest.mark.parametrize(
    ("lat", "tilt"),
    [
        (40.0, ("ew", 5.0)),  # the in-plane direction turns by ~6.5 deg: the level test sees it
        (65.0, ("ew", 5.0)),  # ... by ~12 deg
        (40.0, ("meridian", -35.0)),  # sky ratio 2.7 (limit 1.3)
        (65.0, ("meridian", 20.0)),  # toward the pole: sky ratio 0.59
        (65.0, ("meridian", -20.0)),  # away from it: 4.8
    ],
)
def test_tilted_plane_is_not_taken(lat, tilt):
    r, g, _ = _flagged(lat, tilt)
    assert g.sum() == 0, r.report["ground_prior"]


def test_low_latitude_is_assumed_not_tested():
    # At latitude 15 the zenith is 15 deg from the path plane: a meridian tilt of 60 deg would
    # keep the sky ratio within 1.3, so the prior cannot be tested. The sky-tested prior stays
    # off; the level answer is assumed on the planar segments along the zenith's in-plane
    # direction (`_level_planar_segments`), and the report says so.
    y, sun, up, e, k, n = _plane(15.0, ("meridian", 0.0))
    off = equinox_normals(y, sun, up_cam=up, irradiance=e, sky_profile=k * e, level_planar=False)
    assert not ((off.flags & EquinoxFlag.GROUND_PRIOR) != 0).any()
    assert "meridian tilts" in off.report["ground_prior"]["reason"]
    r, g, n = _flagged(15.0, ("meridian", 0.0))
    info = r.report["ground_prior"]
    assert "meridian tilts" in info["reason"]
    assert info["level_assumed"]["accepted"]
    # The plane fills the image: measured all of it; bound 90 %.
    assert g.mean() >= 0.9, g.mean()
    err = np.degrees(np.arccos(np.clip(r.normals[g] @ n, -1.0, 1.0)))
    assert err.max() < 0.01  # the zenith itself


def test_pipeline_composite_ground():
    """The composite scene at 65 N on the equinox: its ground (object 3) is level."""
    sc = composite_scene(65.0, "2026-03-20", 64, realism=False)
    inp = input_from_scene(sc)
    on = run_outdoor(inp, mesh="none", html=False)
    off = run_outdoor(inp, mesh="none", html=False, ground_prior=False)
    ground_truth = sc.mask & (sc.object_id == 3)
    g = (on.flags & FLAG_GROUND_PRIOR) != 0
    # Measured 0.72 of the ground (the rest: cast-shadow edges, contact with the objects,
    # pixels whose direction misses by > 3 deg); 0.6 leaves margin.
    assert g[ground_truth].mean() >= 0.6
    err = np.degrees(np.arccos(np.clip(np.sum(on.normals[g] * sc.normals[g], -1), -1, 1)))
    # Never on an object's curved or sloping part: off the ground only a level face, the
    # cylinder's cap (a 27 px planar segment joined by `_level_planar_segments`, at 0.0 deg).
    off_ground = (g & ~ground_truth)[g]
    assert np.all(err[off_ground] < 1.0), np.sort(err[off_ground])[-5:]
    assert np.percentile(err, 95) < 1.0  # the synthetic ground is exactly level
    assert not ((off.flags & FLAG_GROUND_PRIOR) != 0).any()
    # Without the prior the level ground stays two-fold and mostly unknown.
    cov_on = np.isfinite(on.normals[ground_truth][:, 0]).mean()
    cov_off = np.isfinite(off.normals[ground_truth][:, 0]).mean()
    assert cov_on >= cov_off + 0.5
    stats = on.stage("albedo").stats
    # The stage's count; the pipeline's never-lit check may still take a few (measured 23 of
    # 1720: dark stripes whose sequence the ground's irradiance curve explains as well).
    assert 0.95 * stats["ground_prior"]["pixels"] <= g.sum() <= stats["ground_prior"]["pixels"]
    assert on.report["flag_bits"]["GROUND_PRIOR"] == FLAG_GROUND_PRIOR
    assert on.report["statistics"]["ground_prior_pixels"] == int(g.sum())
    assert off.report["statistics"]["ground_prior_pixels"] == 0


def test_cli_switch():
    from solargonio.cli import build_parser

    p = build_parser()
    assert p.parse_args(["run", "x", "--out", "y"]).ground_prior is True
    assert p.parse_args(["run", "x", "--out", "y", "--no-ground-prior"]).ground_prior is False


def _plane_and_sphere(lat, sky_scale, sphere=True, tilt=0.0, seed=0):
    """A textured level (or meridian-tilted, toward the pole > 0) plane in the lower third of a
    48x64 image, and above it a uniform Lambertian sphere whose normals cross the path plane,
    under a sky ``sky_scale`` times the clear-sky profile the stage is given (a real sky's
    DHI/DNI is not pvlib's: Mitsuba's Hosek-Wilkie sky reads 1.5x)."""
    sun, up, e, k = _equinox_geometry(lat)
    pole = sun_path_geometry(sun).pole
    north = pole - (pole @ up) * up
    n_plane = _rotate(up, np.cross(north, up), tilt)
    h, w = 48, 64
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy, rad = 32.0, 15.0, 14.0
    d2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / rad**2
    disk = (d2 < 0.95) & sphere
    plane = (yy >= 32) & ~disk
    n = np.broadcast_to(n_plane, (h, w, 3)).copy()
    sph = np.stack([(xx - cx) / rad, (yy - cy) / rad, -np.sqrt(np.clip(1 - d2, 0, 1))], -1)
    n[disk] = sph[disk]
    rho = np.where(disk, 0.5, 0.3 * (1.0 + 0.3 * np.sin(xx / 3.0) * np.cos(yy / 4.0)))
    shade = np.clip(np.einsum("fk,hwk->fhw", sun, n), 0.0, None)
    sky = (sky_scale * k * e)[:, None, None] * rho * sky_view(n, up, 0.2)
    y = e[:, None, None] * rho * shade + sky
    y = y + np.random.default_rng(seed).normal(0.0, 0.003, y.shape)
    chroma = np.where(disk[..., None], np.array([1.0, 0.5, 0.3]), np.array([1.0, 1.0, 1.0]))
    r = equinox_normals(
        y.astype(np.float32), sun, mask=disk | plane, up_cam=up, irradiance=e,
        sky_profile=k * e, chroma=chroma,
    )  # fmt: skip
    return r, (r.flags & EquinoxFlag.GROUND_PRIOR) != 0, plane, disk


@pytest.mark.parametrize("lat", [40.0, 65.0])
def test_sky_scale_from_the_folds(lat):
    """Under a sky 1.8x the clear-sky profile the sphere's folds measure the scale, and the level
    plane is taken against it; without the sphere the plane is refused as before (its sky
    ratio 1.8 is outside the model's 1.3)."""
    r, g, plane, disk = _plane_and_sphere(lat, 1.8)
    gp = r.report["ground_prior"]
    # The fold pixels have n within ~14 deg of m/|m| (|m| >= 0.97 of the envelope): V(n) within
    # a few per cent; measured 1.79 at both latitudes. 8 %: that bias plus noise.
    assert gp["sky_scale"] == pytest.approx(1.8, rel=0.08)
    assert gp["sky_scale_fold_pixels"] >= 30
    assert g[plane].mean() >= 0.95
    assert not (g & disk).any()
    r0, g0, plane0, _ = _plane_and_sphere(lat, 1.8, sphere=False)
    assert r0.report["ground_prior"]["sky_scale"] == 1.0  # no folds: the model's scale
    assert g0.sum() == 0


@pytest.mark.parametrize(("lat", "tilt"), [(40.0, -35.0), (65.0, 20.0), (65.0, -20.0)])
def test_tilted_plane_refused_against_the_folds_scale(lat, tilt):
    """The folds' scale replaces the model's where it refutes it: a plane tilted toward the pole
    at 65 N (sky ratio 0.59 of level's) under a 1.8x sky reads 1.06, the model's scale, and must
    still be refused."""
    r, g, _, _ = _plane_and_sphere(lat, 1.8, tilt=tilt)
    assert r.report["ground_prior"]["sky_scale"] == pytest.approx(1.8, rel=0.08)
    assert g.sum() == 0, r.report["ground_prior"]


@pytest.mark.parametrize("lat", [40.0, 65.0])
def test_sky_evidence_read_against_the_folds_scale(lat):
    """The per-pixel sky evidence compares ``c / |m|`` with each candidate's ``V(n) / r``: under a
    1.8x sky read at the model's scale it favoured the wrong side on 82 % (40 N) / 53 % (65 N)
    of the sphere's decisive pixels (measured before the scale was applied); against the folds'
    scale every one is right (measured 1.000). 0.95: margin for noise."""
    r, _, _, disk = _plane_and_sphere(lat, 1.8)
    assert r.report["sky_scale"]["applied"]
    h, w = disk.shape
    yy, xx = np.mgrid[0:h, 0:w]
    d2 = ((xx - 32.0) ** 2 + (yy - 15.0) ** 2) / 14.0**2
    n = np.stack([(xx - 32.0) / 14.0, (yy - 15.0) / 14.0, -np.sqrt(np.clip(1 - d2, 0, 1))], -1)
    pole = r.fit.pole
    ev = r.evidence
    sel = disk & np.isfinite(ev) & (np.abs(ev) > 1.0) & (np.abs(n @ pole) > 0.2)
    assert sel.sum() >= 200
    assert ((ev[sel] > 0) == ((n @ pole)[sel] > 0)).mean() >= 0.95
    # Within the model's own factor (1.3) the scale is not applied (the folds read a little
    # high next to a ground: measured 1.1-1.5x, see _ground_prior).
    r1, _, _, _ = _plane_and_sphere(lat, 1.0)
    assert not r1.report["sky_scale"]["applied"]
