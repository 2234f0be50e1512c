"""The equinox stage's segments do not cross occlusion boundaries (`solargonio.albedo`).

Two objects of one material that touch in the image (one in front of the other) are one
connected part of the material: one segment, one albedo envelope (the brighter object's) and
integrability pieces that span the occlusion. The in-plane direction ``m/|m|`` jumps there,
whatever the albedo and the sign (`_direction_jumps`), and the segments are cut along it
(`_split_at_direction_jumps`, ``equinox_normals(occlusion_split_deg=...)``).
"""

from __future__ import annotations

import numpy as np
from solargonio.albedo import (
    _direction_jumps,
    _split_at_direction_jumps,
    equinox_normals,
)

POLE = np.array([0.0, 0.9, 0.44]) / np.linalg.norm([0.0, 0.9, 0.44])


def _two_spheres(size=64):
    """Orthographic view of sphere A (front, left) partly hiding sphere B (behind, right).

    Returns normals (H, W, 3) (NaN off both), object id (H, W) (-1 off, 0 A, 1 B)."""
    v, u = (np.mgrid[0:size, 0:size] + 0.5) / size * 2.0 - 1.0
    normals = np.full((size, size, 3), np.nan)
    oid = np.full((size, size), -1)
    depth = np.full((size, size), np.inf)
    for k, (cx, cy, rad, cz) in enumerate(((-0.32, 0.05, 0.5, 0.0), (0.33, -0.05, 0.55, 1.0))):
        d2 = (u - cx) ** 2 + (v - cy) ** 2
        hit = d2 < rad**2 * 0.97
        nz = -np.sqrt(np.clip(1.0 - d2 / rad**2, 0.0, None))
        z = cz + rad * nz  # the visible cap's depth
        front = hit & (z < depth)
        normals[front] = np.stack([(u - cx) / rad, (v - cy) / rad, nz], -1)[front]
        depth[front] = z[front]
        oid[front] = k
    return normals, oid


def _equinox_path(n_frames=24):
    """Sun directions on a great circle (pole ``POLE``), behind the camera (s_z < 0)."""
    e1 = np.array([1.0, 0.0, 0.0])
    e2 = np.cross(POLE, e1)
    e2 = -e2 if e2[2] > 0 else e2
    t = np.radians(np.linspace(15.0, 165.0, n_frames))
    return np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2


def _mirror_free_error(n, truth):
    """Angle to the truth of the closer of n and its mirror about the path plane [deg]: the
    error of the magnitude |n_p| (the albedo's), whatever the sign choice."""
    m = n - 2.0 * (n @ POLE)[..., None] * POLE
    e = np.degrees(np.arccos(np.clip(np.sum(n * truth, -1), -1, 1)))
    em = np.degrees(np.arccos(np.clip(np.sum(m * truth, -1), -1, 1)))
    return np.minimum(e, em)


def test_jumps_cut_the_occlusion_and_spare_a_smooth_surface():
    rng = np.random.default_rng(3)
    normals, oid = _two_spheres()
    inside = oid >= 0
    # In-plane parts m = n_perp with noise 0.01 per component (a fit's), as the stage sees
    # them; the direction's noise is 0.01 / |m| (large near n = +-pole, where m/|m| turns
    # through every direction).
    n = normals + rng.normal(scale=0.01, size=normals.shape)
    m = n - (n @ POLE)[..., None] * POLE
    sd = 0.01 / np.linalg.norm(m, axis=-1)
    ok = inside & np.all(np.isfinite(m), -1)
    jumps = _direction_jumps(m, sd, ok)
    material = np.where(inside, 0, -1).astype(np.int32)
    segment = np.where(inside, 1, -1).astype(np.int32)
    split = _split_at_direction_jumps(material, segment, jumps)
    # Along the occlusion, A's limb faces away from B's visible cap: most of the boundary
    # pairs jump (the rest, where both happen to turn alike, must not connect the two).
    labels = np.unique(split[inside & (split > 0)])
    assert len(labels) >= 2
    for lab in labels:
        s = split == lab
        share = max(np.mean(oid[s] == 0), np.mean(oid[s] == 1))
        # Each segment lies on one object (a jump pixel joins the nearest part, so a
        # boundary pixel may go to the other side: 5 % allowed).
        assert share >= 0.95, (lab, share)
    # A smooth sphere alone: the noise and the sphere's own turning stay below the 30 deg
    # jump (next to n = +-pole, where the direction turns through every angle, pairs are not
    # judged): at most 1 % of its pixels are on a jump and it stays one segment.
    alone = inside & (oid == 0)
    jumps_alone = _direction_jumps(m, sd, alone)
    assert jumps_alone.sum() <= 0.01 * alone.sum(), jumps_alone.sum()
    one = _split_at_direction_jumps(
        np.where(alone, 0, -1).astype(np.int32), np.where(alone, 1, -1), jumps_alone
    )
    assert np.unique(one[alone]).tolist() == [1]


def test_the_hidden_object_gets_its_own_albedo():
    normals, oid = _two_spheres()
    inside = oid >= 0
    albedo = np.where(oid == 0, 0.6, 0.33)  # one material (one chromaticity), two albedos
    sun = _equinox_path()
    shade = np.clip(np.einsum("fk,hwk->fhw", sun, np.nan_to_num(normals)), 0.0, None)
    rng = np.random.default_rng(5)
    frames = albedo[None] * shade + rng.normal(scale=0.002, size=shade.shape)
    frames = np.where(inside[None], frames, 0.0).astype(np.float32)

    def run(split_deg):
        return equinox_normals(
            frames, sun, mask=inside, pole=POLE, occlusion_split_deg=split_deg, resolve=False
        )

    cut, merged = run(30.0), run(None)
    assert cut.report["occlusion_split"]["segments_after"] >= 2
    hidden = inside & (oid == 1)
    got_cut = hidden & np.all(np.isfinite(cut.n1), -1)
    got_merged = hidden & np.all(np.isfinite(merged.n1), -1)
    err_cut = _mirror_free_error(cut.n1[got_cut], normals[got_cut])
    err_merged = _mirror_free_error(merged.n1[got_merged], normals[got_merged])
    # Merged, the hidden sphere takes the front one's envelope (0.6 for 0.33): |n_p| is far
    # too large on every pixel. Cut, its own fold gives its albedo. Measured (median): 0.47
    # deg cut, 31.1 deg merged. Bounds: below 2 deg (the fit's noise and the envelope's
    # quantile), and 10x less than merged.
    assert np.median(err_cut) < 2.0, np.median(err_cut)
    assert np.median(err_merged) > 10.0 * np.median(err_cut), (
        np.median(err_merged),
        np.median(err_cut),
    )
    # The hidden sphere's pixels keep a candidate pair (the cut leaves no pixel out).
    assert got_cut.sum() >= 0.9 * got_merged.sum()
