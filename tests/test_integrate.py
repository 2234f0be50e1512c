"""Height from normals against analytic surfaces with known height.

Every surface is given by its height h(u, v) toward the camera [pixels] and its
exact gradients; the normals are n = (-h_u, -h_v, -1) / |.| in the OpenCV frame
(so that ``h_u = n_x / n_z`` and n_z < 0 faces the camera). Heights are compared after removing the mean, since the
offset of each component is not observable.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.integrate import (
    FLAG_DISCONTINUITY,
    FLAG_INVALID_NORMAL,
    FLAG_ISOLATED,
    FLAG_OUTSIDE,
    camera_model,
    integrate,
)

H, W = 72, 96
V, U = np.mgrid[0:H, 0:W].astype(np.float64)


def normals_of(hu: np.ndarray, hv: np.ndarray) -> np.ndarray:
    n = np.stack([-hu, -hv, -np.ones_like(hu)], axis=-1)
    return (n / np.linalg.norm(n, axis=-1, keepdims=True)).astype(np.float32)


def rmse(height: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    d = height[where].astype(np.float64) - truth[where]
    return float(np.sqrt(np.mean((d - d.mean()) ** 2)))


def sphere_cap(radius=40.0, frac=0.85):
    cu, cv = W / 2 - 0.5, H / 2 - 0.5
    r2 = (U - cu) ** 2 + (V - cv) ** 2
    mask = r2 < (frac * radius) ** 2
    s = np.sqrt(np.maximum(radius**2 - r2, 1e-9))
    return s, -(U - cu) / s, -(V - cv) / s, mask


SURFACES = {
    # name: (height, h_u, h_v, mask, bound [px]) -- bounds are ~3x the O(h^2 h''')
    # trapezoid error measured analytically for each curvature, far below the
    # errors of a wrong sign or a lost component (tens of pixels).
    "sphere_cap": (*sphere_cap(), 0.05),
    "cylinder": (
        np.sqrt(50.0**2 - (U - W / 2) ** 2),
        -(U - W / 2) / np.sqrt(50.0**2 - (U - W / 2) ** 2),
        np.zeros_like(U),
        np.ones((H, W), bool),
        0.05,
    ),
    "saddle": (
        ((U - W / 2) ** 2 - (V - H / 2) ** 2) / 80.0,
        2 * (U - W / 2) / 80.0,
        -2 * (V - H / 2) / 80.0,
        np.ones((H, W), bool),
        # quadratic: the trapezoid rule is exact up to rounding
        1e-3,
    ),
    "plane": (
        0.3 * U - 0.7 * V,
        np.full_like(U, 0.3),
        np.full_like(U, -0.7),
        np.ones((H, W), bool),
        1e-3,
    ),
}


@pytest.mark.parametrize("name", sorted(SURFACES))
def test_analytic_surfaces(name):
    h, hu, hv, mask, bound = SURFACES[name]
    res = integrate(normals_of(hu, hv), mask)
    assert res.converged
    assert res.n_components == 1
    assert np.array_equal(res.valid, mask)
    assert np.isnan(res.height[~mask]).all()
    assert rmse(res.height, h, mask) < bound
    # each component is pinned to mean zero
    assert abs(float(np.mean(res.height[mask]))) < 1e-3


def test_sphere_sign_is_toward_the_camera():
    h, hu, hv, mask = sphere_cap()
    res = integrate(normals_of(hu, hv), mask)
    cv, cu = H // 2, W // 2
    # centre of a sphere bulging toward the camera is higher than its rim
    rim = res.height[mask & ((U - cu) ** 2 + (V - cv) ** 2 > 30**2)].mean()
    assert res.height[cv, cu] - rim > 10.0


def test_surface_with_a_hole_and_nan_inside_mask():
    h, hu, hv, mask = sphere_cap()
    n = normals_of(hu, hv)
    hole = (U - 40) ** 2 + (V - 30) ** 2 < 8**2
    n[hole] = np.nan  # NaN inside the mask = a hole, not an error
    res = integrate(n, mask)
    inside = mask & ~hole
    assert np.array_equal(res.valid, inside)
    assert np.isnan(res.height[hole]).all()
    assert (res.flags[hole] & FLAG_INVALID_NORMAL).all()
    assert (res.flags[~mask] & FLAG_OUTSIDE).all()
    assert rmse(res.height, h, inside) < 0.05  # as for the full cap


def test_two_components_independent_offsets():
    h = 0.2 * U + 0.1 * V
    mask = np.zeros((H, W), bool)
    mask[5:40, 5:40] = True
    mask[10:60, 60:90] = True
    # shift the second component's truth by 100: integration cannot see it
    truth = h + np.where(U >= 50, 100.0, 0.0)
    res = integrate(normals_of(np.full_like(U, 0.2), np.full_like(U, 0.1)), mask)
    assert res.n_components == 2
    assert list(res.component_sizes) == [50 * 30, 35 * 35]
    for label in (1, 2):
        comp = res.components == label
        assert abs(float(res.height[comp].mean())) < 1e-3
        assert rmse(res.height, truth, comp) < 1e-3
    assert set(np.unique(res.components)) == {0, 1, 2}


def test_one_pixel_component_is_flagged_not_crashing():
    mask = np.zeros((H, W), bool)
    mask[10:20, 10:20] = True
    mask[50, 50] = True  # no neighbour
    res = integrate(normals_of(np.zeros_like(U), np.zeros_like(U)), mask)
    assert res.n_components == 1
    assert np.isnan(res.height[50, 50])
    assert res.flags[50, 50] & FLAG_ISOLATED
    assert res.components[50, 50] == 0


@pytest.mark.parametrize("case", ["empty", "nan", "single", "away"])
def test_degenerate_inputs_raise_clear_errors(case):
    n = normals_of(np.zeros_like(U), np.zeros_like(U))
    mask = np.ones((H, W), bool)
    if case == "empty":
        mask[:] = False
    elif case == "nan":
        n[:] = np.nan
    elif case == "single":
        mask[:] = False
        mask[3, 3] = True
    else:
        n[..., 2] = 1.0  # every normal faces away from the camera
    with pytest.raises(DegenerateSceneError) as info:
        integrate(n, mask)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) > 20


def test_bad_arguments_are_input_errors():
    n = normals_of(np.zeros_like(U), np.zeros_like(U))
    with pytest.raises(InputError, match="normals"):
        integrate(n[..., :2])
    with pytest.raises(InputError, match="mask"):
        integrate(n, np.ones((H, W + 1), bool))
    with pytest.raises(InputError, match="weights"):
        integrate(n, weights=-np.ones((H, W)))
    with pytest.raises(InputError, match="method"):
        integrate(n, method="fft")
    with pytest.raises(InputError, match="camera"):
        integrate(n, camera=(100.0, -1.0, 10.0, 10.0))
    # a full, uniform domain takes the DCT path, which has no multigrid: still refused
    with pytest.raises(InputError, match="cycle"):
        integrate(n, cycle="X")


def test_noisy_normals():
    h, hu, hv, mask = sphere_cap()
    rng = np.random.default_rng(1)
    n = normals_of(hu, hv).astype(np.float64)
    n += rng.normal(0, np.deg2rad(2.0), n.shape)  # ~2 degrees of normal noise
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    res = integrate(n.astype(np.float32), mask)
    # gradient noise ~0.035-0.1 per pixel is integrated (low-pass): the height
    # error stays well below one gradient-noise step times sqrt(log N) ~ 0.3 px
    assert rmse(res.height, h, mask) < 0.3
    assert res.residual_rms > 0.02  # the misfit sees the noise


def test_relaxation_reaches_the_same_minimum():
    h, hu, hv, mask = sphere_cap(radius=20, frac=0.8)
    n = normals_of(hu, hv)
    fast = integrate(n, mask, method="pcg", tol=1e-9)
    ref = integrate(n, mask, method="relaxation", tol=1e-9)
    mg = integrate(n, mask, method="multigrid", tol=1e-9)
    assert ref.converged and mg.converged
    assert ref.iterations > 20 * fast.iterations
    valid = fast.valid
    np.testing.assert_allclose(ref.height[valid], fast.height[valid], atol=1e-4)
    np.testing.assert_allclose(mg.height[valid], fast.height[valid], atol=1e-4)


def test_weights_suppress_corrupted_normals():
    h, hu, hv, mask = sphere_cap()
    n = normals_of(hu, hv)
    # a disk of wrong normals inside the cap (not cutting it: weights cannot fix
    # the offset between two parts joined only by down-weighted edges)
    bad = ((U - 60) ** 2 + (V - 36) ** 2 < 6**2) & mask
    n[bad] = normals_of(np.full_like(U, 2.0), np.zeros_like(U))[bad]  # 63 deg off
    plain = integrate(n, mask)
    w = np.where(bad, 1e-4, 1.0)
    weighted = integrate(n, mask, weights=w)
    e_plain, e_w = rmse(plain.height, h, mask), rmse(weighted.height, h, mask)
    # the weighted solve interpolates across the bad band from the good normals
    assert e_w < 0.2 < e_plain


def test_robust_weights_find_a_step():
    # A flat surface with a strip of wildly wrong normals (as at an occluding
    # contour or a failed normal fit): the robust solve should cut them off.
    h = np.zeros_like(U)
    hu = np.zeros_like(U)
    hv = np.zeros_like(U)
    wrong = (U >= 46) & (U < 50) & (V > 20) & (V < 50)
    hu[wrong] = 3.0  # outliers: wildly inconsistent normals
    mask = np.ones((H, W), bool)
    n = normals_of(hu, hv)
    plain = integrate(n, mask)
    robust = integrate(n, mask, robust=True)
    # truth is flat; the robust solve keeps far less of the outliers' ramp
    assert rmse(robust.height, h, mask) < 0.5 * rmse(plain.height, h, mask)
    assert ((robust.flags[wrong] & FLAG_DISCONTINUITY) != 0).mean() > 0.9
    assert (robust.flags[V < 10] & FLAG_DISCONTINUITY).sum() == 0


def test_perspective_sphere_depth():
    h, w = 64, 80
    fx = fy = 70.0
    cx, cy = w / 2 - 0.5, h / 2 - 0.5
    centre = np.array([0.2, -0.1, 10.0])
    radius = 3.0
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    # ray-sphere intersection: |t r - c|^2 = R^2, nearest root
    a = (rays**2).sum(-1)
    b = -2 * (rays @ centre)
    c = centre @ centre - radius**2
    disc = b * b - 4 * a * c
    hit = disc > 0
    t = (-b - np.sqrt(np.where(hit, disc, 0))) / (2 * a)
    points = rays * t[..., None]
    normals = (points - centre) / radius
    # keep the sphere up to 70 deg from the view: nearer the rim the log depth has a
    # square-root singularity that any finite-difference scheme smears over pixels
    view = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    mask = hit & ((normals * view).sum(-1) > np.cos(np.deg2rad(70)))
    normals[~mask] = np.nan
    depth = np.where(mask, t, np.nan)  # rays have z = 1, so t = Z
    ref = float(np.nanmean(depth))
    res = integrate(normals.astype(np.float32), mask, camera=(fx, fy, cx, cy), reference_depth=ref)
    ok = res.valid
    assert np.array_equal(ok, mask)
    err = np.abs(res.depth[ok] - depth[ok] * ref / depth[ok].mean())
    # 3 m sphere at 10 m (relief ~2 m): depth within 0.2% of Z everywhere, i.e. ~2 mm;
    # a wrong sign or a missed ray factor gives errors of several percent
    assert err.max() / depth[ok].min() < 2e-3
    np.testing.assert_allclose(res.height[ok], ref - res.depth[ok], rtol=0, atol=1e-5)
    # the orthographic formula on the same normals is visibly wrong in shape
    ortho = integrate(normals.astype(np.float32), mask)
    assert ortho.residual_rms > 5 * res.residual_rms


def test_camera_forms_are_duck_typed():
    class Cam:
        width, height = W, H
        fx, fy, cx, cy = 80.0, 80.0, 47.5, 35.5
        camera_from_enu = np.eye(3)

    assert camera_model(Cam()).pinhole == (80.0, 80.0, 47.5, 35.5)
    assert camera_model({"fx": 80, "fy": 81, "cx": 1, "cy": 2}).pinhole == (80.0, 81.0, 1.0, 2.0)
    ortho = camera_model({"model": "orthographic", "pixel_pitch": 0.01})
    assert ortho.kind == "orthographic" and ortho.pixel_pitch == 0.01
    assert camera_model(None).kind == "orthographic"

    class Small(Cam):
        width = 10

    with pytest.raises(InputError, match="camera"):
        integrate(normals_of(np.zeros_like(U), np.zeros_like(U)), camera=Small())


@pytest.mark.parametrize(
    "shape, bound",
    [
        # full hemisphere to the rim: the last pixels before the silhouette carry
        # slopes up to 85 deg, whose finite differences dominate the error
        ("sphere", 0.3),
        ("cylinder", 0.1),
        # flat facets are exact; the pixels straddling a crease carry one facet's
        # normal, an error of up to ~0.5 px along each crease line
        ("prism", 0.2),
        ("plane", 1e-3),
    ],
)
def test_synth_scene_height_convention(shape, bound):
    """synth's ground-truth height uses the same convention (toward the camera, px)."""
    from solargonio import synth

    scene = synth.moving_light_scene(shape, size=(48, 64), angles_deg=[0.0, 20.0])
    res = integrate(scene.normals, scene.mask)
    ok = res.valid & np.isfinite(scene.height)
    assert ok.sum() > 0.95 * scene.mask.sum()
    assert rmse(res.height, scene.height.astype(np.float64), ok) < bound


def test_accepts_solargonio_camera():
    from solargonio.camera import Camera

    cam = Camera.pinhole(W, H, fx=80.0)
    model = camera_model(cam)
    assert model.pinhole == (80.0, 80.0, (W - 1) / 2, (H - 1) / 2)
    ortho = camera_model(Camera.orthographic(W, H, pixel_size=0.002))
    assert ortho.kind == "orthographic" and ortho.pixel_pitch == 0.002
    n = normals_of(np.full_like(U, 0.1), np.zeros_like(U))
    # orthographic camera: same heights as no camera
    a = integrate(n, camera=Camera.orthographic(W, H, pixel_size=0.002))
    b = integrate(n)
    np.testing.assert_allclose(a.height, b.height, atol=1e-5)


# --- random masks (hypothesis): the minimum, checked by an independent solver --------


@given(
    mask=arrays(bool, (12, 15), elements=st.booleans()),
    seed=st.integers(0, 2**16),
)
def test_random_masks_reach_the_least_squares_minimum(mask, seed):
    """Any mask: either a clear DegenerateSceneError, or the minimiser of the edge
    energy (checked against scipy's LSQR on the same edges), mean zero per component."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import lsqr

    rng = np.random.default_rng(seed)
    hu = rng.normal(0, 0.5, mask.shape)
    hv = rng.normal(0, 0.5, mask.shape)  # non-integrable on purpose
    w = rng.uniform(0.2, 1.0, mask.shape)
    n = normals_of(hu, hv)
    try:
        res = integrate(n, mask, weights=w, tol=1e-12)
    except DegenerateSceneError:
        padded = np.pad(mask, 1)
        neighbours = padded[:-2, 1:-1] | padded[2:, 1:-1] | padded[1:-1, :-2] | padded[1:-1, 2:]
        assert not (mask & neighbours).any()  # truly no two neighbouring pixels
        return
    # independent: weighted least squares on the edges via LSQR
    idx = -np.ones(mask.shape, int)
    idx[mask] = np.arange(mask.sum())
    rows, cols, vals, rhs = [], [], [], []
    p = (n[..., 0] / n[..., 2]).astype(np.float64)
    q = (n[..., 1] / n[..., 2]).astype(np.float64)
    e = 0
    for i in range(mask.shape[0]):
        for j in range(mask.shape[1]):
            for di, dj, g in ((0, 1, p), (1, 0, q)):
                a, b = (i, j), (i + di, j + dj)
                if b[0] < mask.shape[0] and b[1] < mask.shape[1] and mask[a] and mask[b]:
                    sw = np.sqrt(min(w[a], w[b]))
                    rows += [e, e]
                    cols += [idx[a], idx[b]]
                    vals += [-sw, sw]
                    rhs.append(sw * 0.5 * (g[a] + g[b]))
                    e += 1
    A = sp.csr_matrix((vals, (rows, cols)), shape=(e, mask.sum()))
    z = lsqr(A, np.array(rhs), atol=1e-14, btol=1e-14, iter_lim=20000)[0]
    ref = np.full(mask.shape, np.nan)
    ref[mask] = z[idx[mask]]
    for lab in range(1, res.n_components + 1):
        c = res.components == lab
        assert abs(res.height[c].mean()) < 1e-4
        np.testing.assert_allclose(res.height[c], ref[c] - ref[c].mean(), atol=1e-3)
    iso = mask & (res.components == 0)
    assert np.isnan(res.height[iso]).all() and (res.flags[iso] & FLAG_ISOLATED).all()


@pytest.mark.parametrize("camera", [None, (70.0, 75.0, 40.0, 30.0)])
def test_dct_path_reaches_the_pcg_minimum(camera):
    """Full rectangle: 'auto' takes the DCT solve; it must equal the iterative minimum."""
    rng = np.random.default_rng(3)
    hu = 0.3 * np.sin(U / 9.0) + rng.normal(0, 0.05, U.shape)  # noisy: not integrable
    hv = 0.2 * np.cos(V / 7.0) + rng.normal(0, 0.05, U.shape)
    n = normals_of(hu, hv)
    fast = integrate(n, camera=camera)
    ref = integrate(n, camera=camera, method="pcg", tol=1e-10)
    assert fast.method == "dct" and ref.method == "pcg"
    np.testing.assert_allclose(fast.height, ref.height, atol=1e-4)
    assert fast.relative_residual < 1e-9
    assert fast.residual_rms == pytest.approx(ref.residual_rms, rel=1e-4)
    if camera is not None:
        np.testing.assert_allclose(fast.depth, ref.depth, rtol=1e-5)
    # any hole, weight map or robust request falls back to the iterative solver
    m = np.ones((H, W), bool)
    m[5, 5] = False
    assert integrate(n, m).method == "pcg"
    assert integrate(n, weights=np.where(U > 10, 1.0, 0.5)).method == "pcg"
    with pytest.raises(InputError, match="dct"):
        integrate(n, m, method="dct")


# --- fragmented, strongly weighted domain (like the pipeline's height stage) ----------


def _fragmented_scene(size=192, seed=7):
    """A disc with many small holes, thin cracks and tiny islands, weights over four
    decades: the shape of the outdoor pipeline's height problem (hundreds of
    components, confidence from ~1e-5 to 1)."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:size, 0:size].astype(np.float64)
    truth = 8 * np.sin(u / 23.0) * np.cos(v / 31.0) + 0.15 * u - 0.1 * v
    hu = 8 / 23.0 * np.cos(u / 23.0) * np.cos(v / 31.0) + 0.15
    hv = -8 / 31.0 * np.sin(u / 23.0) * np.sin(v / 31.0) - 0.1
    c = size / 2
    mask = (u - c) ** 2 + (v - c) ** 2 < (0.45 * size) ** 2
    for ci, cj, r in zip(*rng.uniform(0, size, (2, 250)), rng.uniform(0.5, 2.5, 250)):
        mask &= (u - cj) ** 2 + (v - ci) ** 2 >= r * r
    for _ in range(6):  # one-pixel cracks
        i, j, a = *rng.uniform(0, size, 2), rng.uniform(0, np.pi)
        t = np.arange(size // 4)
        ii, jj = (i + t * np.sin(a)).astype(int), (j + t * np.cos(a)).astype(int)
        ok = (ii < size) & (jj < size)
        mask[ii[ok], jj[ok]] = False
    for i, j in rng.integers(1, size - 4, (60, 2)):  # islands of 1x1 .. 2x3 px
        li, lj = rng.integers(1, 3), rng.integers(1, 4)
        mask[i - 1 : i + li + 1, j - 1 : j + lj + 1] = False
        mask[i : i + li, j : j + lj] = True
    log_w = -2.0 * (1 + np.sin(9 * u / size + 2) * np.cos(7 * v / size)) - rng.uniform(
        0, 1, u.shape
    )
    w = 10.0**log_w
    w[rng.uniform(size=u.shape) < 0.02] = 1e-4
    n = normals_of(hu, hv)
    noise = rng.normal(0, np.deg2rad(0.5), n.shape)
    n = n + noise.astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[~mask] = np.nan
    return n, mask, w.astype(np.float32), truth


def _weighted_direct_solve(n, mask, w):
    """Independent minimiser of the same edge energy: scipy's sparse direct solve of the
    weighted normal equations, every component pinned at one pixel."""
    import scipy.sparse as sp
    import scipy.sparse.csgraph as csg
    from scipy.sparse.linalg import spsolve

    p = n[..., 0].astype(np.float64) / n[..., 2]
    q = n[..., 1].astype(np.float64) / n[..., 2]
    h, wd = mask.shape
    idx = -np.ones(mask.shape, np.int64)
    idx[mask] = np.arange(mask.sum())
    i0s, i1s, gs, ws = [], [], [], []
    for di, dj, g in ((0, 1, p), (1, 0, q)):
        a = mask[: h - di, : wd - dj] & mask[di:, dj:]
        i0s.append(idx[: h - di, : wd - dj][a])
        i1s.append(idx[di:, dj:][a])
        gs.append(0.5 * (g[: h - di, : wd - dj][a] + g[di:, dj:][a]))
        ws.append(np.minimum(w[: h - di, : wd - dj][a], w[di:, dj:][a]).astype(np.float64))
    i0, i1, g, we = (np.concatenate(x) for x in (i0s, i1s, gs, ws))
    m, ne = int(mask.sum()), len(i0)
    d = sp.csr_matrix(
        (np.r_[-np.ones(ne), np.ones(ne)], (np.r_[np.arange(ne), np.arange(ne)], np.r_[i0, i1])),
        shape=(ne, m),
    )
    lap = (d.T @ sp.diags(we) @ d).tocsr()
    b = d.T @ (we * g)
    _, lab = csg.connected_components(abs(d.T) @ abs(d), directed=False)
    _, pins = np.unique(lab, return_index=True)
    keep = np.ones(m, bool)
    keep[pins] = False
    z = np.zeros(m)
    z[keep] = spsolve(lap[keep][:, keep].tocsc(), b[keep])
    out = np.full(mask.shape, np.nan)
    out[mask] = z[idx[mask]]
    return out


def test_fragmented_weighted_domain_matches_direct_solve():
    """A fragmented weighted domain: iterations bounded, and at 1e-6 the per-component
    rms height error against the truth equal to the direct solve's to the 4th
    significant digit; at the pipeline's 1e-4 the heights within 0.05 px of it."""
    n, mask, w, truth = _fragmented_scene()
    ref = _weighted_direct_solve(n, mask, w)
    tight = integrate(n, mask, weights=w, tol=1e-6)
    assert tight.n_components > 40  # the fixture really is fragmented
    # Measured 32 iterations (W-cycle preconditioner): a regression of the
    # preconditioner on fragmented weighted domains fails this.
    assert tight.converged and tight.iterations <= 36, tight.iterations
    loose = integrate(n, mask, weights=w, tol=1e-4)
    assert loose.iterations <= 22, loose.iterations  # measured 19
    for lab in range(1, tight.n_components + 1):
        c = tight.components == lab
        e_ref = rmse(ref, truth, c)
        e_pcg = rmse(tight.height, truth, c)
        # 4th significant digit of the rms error (measured agreement ~1e-6 relative),
        # plus the float32 resolution of the returned heights for 2-px islands
        assert abs(e_pcg - e_ref) <= 1e-4 * e_ref + 1e-6, (lab, e_pcg, e_ref)
        d = tight.height[c] - ref[c]
        assert np.abs(d - d.mean()).max() < 1e-4  # measured 1.1e-5 px
        d = loose.height[c] - ref[c]
        # the relief is ~20 px; measured 0.027 px at 1e-4 (the residual's tolerance)
        assert np.abs(d - d.mean()).max() < 0.05
