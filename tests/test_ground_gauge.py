"""The level ground's pole gauge (issue 5, the solstice): `outdoor._level_ground_gauge` and
`outdoor._apply_level_ground_gauge`.

Over one day every sun direction satisfies ``p . s_f = sin(delta)``, so a sky left in a pixel's
lit frames in proportion to the irradiance, ``c a E_f``, is fitted as a tilt of the normal along
the pole p (DESIGN.md, the sun-path note). On the synthetic solstice scenes that tilt of the
level ground was 0.5-4 deg at lat 40 and 1.2-6.2 deg on the coated scene, depending on the
seed, and the ground carried 49-69 % of the summed error (bench/pbr/RESULTS.md). The ground,
found level from its own sequence, reads the gauge; the tests below put a known sky error into
frames, fit them with the normals kernel and check that the gauge takes exactly that sky out,
and nothing a sky error cannot make.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scenes import CAM_NORTH_30_FROM_ENU, angle_deg, solstice_day, turned
from solargonio import normals as normals_mod
from solargonio import outdoor

CAM_FROM_ENU = CAM_NORTH_30_FROM_ENU  # looking north, 30 deg down
UP = CAM_FROM_ENU @ np.array([0.0, 0.0, 1.0])
LAT = 40.0
DECL = 23.44


def _day(n_frames: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Sun directions (camera frame) of a solstice day at 40 N above 8 deg, and the pole."""
    return solstice_day(CAM_FROM_ENU, LAT, DECL, n_frames)


def _mean_direction(n: np.ndarray) -> np.ndarray:
    m = np.mean(n, axis=0)
    return m / np.linalg.norm(m)


def _frames(normals, albedo, sky_left, sun, E, noise, seed=0):
    """Luminance ``a E_f max(0, n.s_f) + sky_left a E_f`` (the sky a shared model left in the lit
    frames, per unit albedo and irradiance) plus Gaussian noise, (F, H, W) float32."""
    rng = np.random.default_rng(seed)
    direct = np.clip(np.einsum("fk,hwk->fhw", sun, normals), 0, None)
    lum = albedo[None] * E[:, None, None] * (direct + sky_left[None] * (direct > 0))
    return (lum + rng.normal(0.0, noise, lum.shape)).astype(np.float32)


def _fit(lum, sun, E):
    return normals_mod.fit_normals(
        lum, sun.astype(np.float32), irradiance=E, estimate_irradiance=False, min_lit=4
    )


def test_level_ground_gauge_reads_the_sky_left_and_not_a_sideways_tilt():
    """``m = a u + beta p + e w``: the gauge is the median ``beta / a`` (k); a tilt about the
    pole's direction (east-west here, which no sky error makes) is reported apart and does not
    move k. Known m on 900 pixels with 0.5 deg of noise: k within 2 % and the sideways tilt
    within 0.1 deg of the 3 deg put in."""
    rng = np.random.default_rng(3)
    _, pole = _day()
    k_true = 0.05
    a = rng.uniform(0.1, 0.3, (30, 30))
    w = np.cross(UP, pole)
    w /= np.linalg.norm(w)
    n_level = turned(UP, 3.0, np.cross(UP, w))  # 3 deg about the horizontal axis along the pole
    m = a[..., None] * (n_level[None, None] + k_true * pole[None, None])
    m += a[..., None] * rng.normal(0.0, np.radians(0.5), m.shape)
    albedo = np.linalg.norm(m, axis=-1)
    n = m / albedo[..., None]
    k, stats = outdoor._level_ground_gauge(n, albedo, np.ones((30, 30), bool), UP, pole)
    assert abs(k / k_true - 1.0) < 0.02, k
    assert abs(abs(stats["side_tilt_deg"]) - 3.0) < 0.1, stats
    k_none, why = outdoor._level_ground_gauge(n, albedo, np.ones((30, 30), bool), UP, UP)
    assert k_none is None and "pole" in why["reason"]


def test_gauge_takes_out_the_sky_the_level_ground_shows_and_the_shared_model_left():
    """Frames with a sky left in the lit frames of ``0.06 a E_f`` on a textured level ground and
    ``0.06 x 0.5 a E_f`` on a facade whose shared-model sky per unit albedo is half the ground's
    (its sky term says so): the normals kernel tilts the ground 3-4 deg along the pole and the
    facade about 1.5 deg. After the gauge: the ground within 0.3 deg of level on average and the
    facade within 0.2 deg of its normal (their mean directions: the per-pixel scatter from the
    noise, 0.001 on signals of 0.05-0.3, is ~0.7 deg and stays the fit's), a pixel in neither set unchanged; frames and sky term changed consistently."""
    sun, pole = _day()
    F = len(sun)
    E = 0.7 + 0.4 * np.sin(np.linspace(0.1, np.pi - 0.1, F))
    H, W = 24, 30
    rng = np.random.default_rng(1)
    albedo = rng.uniform(0.12, 0.3, (H, W))
    normals = np.broadcast_to(UP, (H, W, 3)).copy()
    facade_n = turned(UP, 50.0, np.array([1.0, 0.0, 0.0]))  # toward the camera and south
    normals[:8] = facade_n
    level = np.zeros((H, W), bool)
    level[10:] = True
    shared = np.zeros((H, W), bool)
    shared[:8] = True  # rows 8-9: level too, but in neither set (another sky source)
    c = 0.06
    sky_left = np.where(level, c, 0.0)
    sky_left[:8] = 0.5 * c
    lum = _frames(normals, albedo, sky_left, sun, E, 0.001)
    fit = _fit(lum, sun, E)
    err_ground = angle_deg(_mean_direction(np.asarray(fit.normals)[level]), UP)
    err_facade = angle_deg(_mean_direction(np.asarray(fit.normals)[shared]), facade_n)
    assert err_ground > 2.5 and err_facade > 1.0, (err_ground, err_facade)
    # the day-mean sky term the pipeline removed: per unit albedo twice as much on the ground
    sky_term = np.repeat((albedo * np.where(shared, 0.1, 0.2))[..., None], 3, axis=-1)
    sky_term = sky_term.astype(np.float32)
    stack = np.repeat(lum[..., None], 3, axis=-1).copy()
    before = stack.copy()
    fit2, sky2, stats = outdoor._apply_level_ground_gauge(
        fit, level, shared | level, sky_term, sun, UP, [stack]
    )
    assert stats["applied"], stats
    n2 = np.asarray(fit2.normals)
    bias_ground = angle_deg(_mean_direction(n2[level]), UP)
    bias_facade = angle_deg(_mean_direction(n2[shared]), facade_n)
    assert bias_ground < 0.2 and bias_facade < 0.2, (bias_ground, bias_facade)
    # the per-pixel scatter (noise) is the fit's: not made larger
    assert angle_deg(n2[level], UP).mean() < 1.0
    other = ~(level | shared)
    np.testing.assert_array_equal(n2[other], np.asarray(fit.normals)[other])
    # the frames lose, in each lit frame, E_f times the sky added per unit irradiance; the
    # ground's extra sky is c a E_f (sin(delta) k = c): within 10 % of it in every lit frame
    lost = (before - stack)[..., 1]
    lit = np.einsum("fk,hwk->fhw", sun, n2) > 0
    want = c * albedo[None] * E[:, None, None]
    ratio = lost[:, level] / want[:, level]
    assert np.all(np.abs(ratio[lit[:, level]] - 1.0) < 0.1), np.percentile(ratio, [0, 50, 100])
    assert np.all(lost[:, other] == 0.0)
    gained = (np.asarray(sky2) - sky_term)[..., 1]
    np.testing.assert_allclose(gained[level], lost[:, level].mean(axis=0), rtol=1e-4, atol=1e-7)


def test_gauge_refuses_a_tilt_larger_than_the_sky_removed():
    """A ground tilted 25 deg toward the pole with no sky error (within the level test's
    sky-ratio bounds it could pass as level) would need more than all the sky removed on it
    taken out again: the surface's own tilt, not the sky's. Nothing changes."""
    sun, pole = _day()
    E = np.ones(len(sun))
    H, W = 20, 20
    albedo = np.full((H, W), 0.2)
    axis = np.cross(UP, pole)
    n_tilt = turned(UP, 25.0, axis)
    if n_tilt @ pole < UP @ pole:
        n_tilt = turned(UP, -25.0, axis)
    normals = np.broadcast_to(n_tilt, (H, W, 3)).copy()
    fit = _fit(_frames(normals, albedo, np.zeros((H, W)), sun, E, 0.001), sun, E)
    sky_term = np.full((H, W, 3), 0.2 * 0.15, np.float32)  # a sky/sun ratio of 0.15
    level = np.ones((H, W), bool)
    fit2, sky2, stats = outdoor._apply_level_ground_gauge(fit, level, None, sky_term, sun, UP, [])
    assert not stats["applied"] and stats["sky_share"] > outdoor.GROUND_GAUGE_MAX_SKY_SHARE
    assert sky2 is None and fit2 is fit
    assert dataclasses.is_dataclass(fit2)


def test_lit_rank1_subtraction_of_several_stacks_is_the_per_stack_formula(tmp_path, monkeypatch):
    # `_subtract_lit_rank1` shares each block's lit test between the stacks it is given (the
    # frames and the diffuse component, spilled or in memory): every stack must come out as
    # stack[f] -= E_f [n . s_f > 0] extra, the same bits as that formula alone, including
    # unknown (NaN) normals (never lit) and rows without change.
    from solargonio._spill import SpilledStack
    from solargonio.outdoor import _subtract_lit_rank1

    rng = np.random.default_rng(4)
    F, H, W = 5, 37, 23
    normals = rng.normal(size=(H, W, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    normals[3, 4] = np.nan
    sun = rng.normal(size=(F, 3))
    sun /= np.linalg.norm(sun, axis=-1, keepdims=True)
    E = rng.uniform(0.5, 1.5, F)
    extra = rng.uniform(0.0, 0.1, (H, W, 3)).astype(np.float32)
    extra[:5] = 0.0
    extra[20:] = 0.0
    stacks = [rng.uniform(0, 1, (F, H, W, 3)).astype(np.float32) for _ in range(4)]
    before = stacks[0].copy()
    want = [s.copy() for s in stacks]
    for s in want:
        for f in range(F):
            lit = (normals @ sun[f].astype(np.float32)) > 0
            s[f] -= (np.float32(E[f]) * lit)[..., None] * extra
    spilled = [SpilledStack.from_array(s, tmp_path) for s in stacks[2:]]
    # blocks of 2 rows: several blocks, some of them without change
    monkeypatch.setattr(outdoor, "RESIDUAL_BLOCK_BYTES", 2 * W * 3 * 4 * F)
    _subtract_lit_rank1([stacks[0], None, stacks[1], *spilled], E, extra, normals, sun)
    got = [stacks[0], stacks[1], spilled[0].read_all(), spilled[1].read_all()]
    for g, w in zip(got, want):
        assert np.array_equal(g, w)
    assert not np.array_equal(want[0], before)  # something was subtracted
