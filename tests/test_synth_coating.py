"""synth's glossy coating (``sun_path_scene(coating=True)``) against formulas written here.

The Fresnel reflectance below is the textbook s/p-polarised form (Hecht, Optics, 4.42-4.43),
not the renderer's; the lobe's blur is checked against the Gaussian's own law.
"""

from __future__ import annotations

import math

import numpy as np
from solargonio import synth

IOR = 1.5


def fresnel_sp(cos_i, n=IOR):
    """Unpolarised reflectance air -> glass from the s and p amplitude coefficients."""
    cos_i = np.clip(cos_i, 1e-9, 1.0)
    sin_t = np.sqrt(1 - cos_i**2) / n
    cos_t = np.sqrt(1 - sin_t**2)
    rs = (cos_i - n * cos_t) / (cos_i + n * cos_t)
    rp = (n * cos_i - cos_t) / (n * cos_i + cos_t)
    return 0.5 * (rs**2 + rp**2)


F0 = fresnel_sp(np.ones(1))[0]  # 0.04 at IOR 1.5
MAT = synth.Material(kd=(0.5, 0.4, 0.3), ks=0.5, sigma_alpha=0.1)


def _scene(**kw):
    base = dict(shape="sphere", size=(56, 56), n_frames=5, noise=0, material=MAT, seed=2)
    base.update(kw)
    return synth.sun_path_scene(**base)


def _up_cam(s):
    return s.camera_from_enu @ np.array([0.0, 0.0, 1.0])


def test_default_has_no_coating():
    s = _scene(sky=False, ground_bounce=False)
    assert s.ambient_specular is None
    n = s.normals[s.mask].astype(float)
    e = 3 * s.irradiance[:, None] * s.illuminant
    for f in range(s.n_frames):
        cos_i = n @ s.light_dirs[f]
        lit = cos_i > 0.05
        expected = s.kd[s.mask][lit] * e[f] * cos_i[lit, None]
        # EQ27's body is Lambertian: float32 storage only
        np.testing.assert_allclose(s.diffuse[f][s.mask][lit], expected, rtol=1e-5)


def test_coated_body_is_darkened_by_fresnel_transmission_in_and_out():
    s = _scene(sky=False, ground_bounce=False, coating=True)
    n = s.normals[s.mask].astype(float)
    v = s.view[s.mask].astype(float)
    cos_r = np.einsum("ij,ij->i", n, v)
    e = 3 * s.irradiance[:, None] * s.illuminant
    worst_grazing = 1.0
    for f in range(s.n_frames):
        cos_i = n @ s.light_dirs[f]
        lit = cos_i > 0.02
        factor = np.sqrt((1 - fresnel_sp(cos_i)) * (1 - fresnel_sp(cos_r)) / (1 - F0) ** 2)
        expected = s.kd[s.mask] * e[f] * (cos_i * factor)[:, None]
        # float32 storage; the two Fresnel forms agree to rounding
        np.testing.assert_allclose(s.diffuse[f][s.mask][lit], expected[lit], rtol=1e-4)
        grazing = lit & (cos_i < 0.15)
        if grazing.any():
            worst_grazing = min(worst_grazing, float(factor[grazing].min()))
    # the effect has Mitsuba's size: ~0.7 of normal incidence at cos(i) 0.1 (RESULTS.md)
    assert worst_grazing < 0.8


def _mirror(s):
    """Per object pixel: normal, view vector, cos(n, v), the mirror direction's up component
    and the coat's gain (the lobe's integral x Fresnel at the mirror angle, relative to F0)."""
    n = s.normals[s.mask].astype(float)
    v = s.view[s.mask].astype(float)
    cos_r = np.einsum("ij,ij->i", n, v)
    r = 2 * cos_r[:, None] * n - v
    sig, ks = MAT.sigma_alpha, MAT.ks
    return n, v, cos_r, r @ _up_cam(s), 8 * math.pi * sig**2 * ks * fresnel_sp(cos_r) / F0


def test_coat_mirrors_the_sky_fresnel_weighted_and_blurred_at_the_horizon():
    # a lone sphere, no ground light: the coat's image is sky (isotropic) or nothing
    # a camera looking steeply down: many mirror directions point at the sky
    s = _scene(ground_bounce=False, coating=True, aerosol_depth=0.02, camera_elevation_deg=-50.0)
    n, v, cos_r, r_up, gain = _mirror(s)
    sig = MAT.sigma_alpha
    for f in range(s.n_frames):
        refl = s.ambient_specular[f][s.mask].astype(float)
        l_sky = s.sky_irradiance[f] / math.pi
        # away from the sun's (circumsolar) mirror direction
        h = s.light_dirs[f] + v
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        far = np.arccos(np.clip(np.einsum("ij,ij->i", h, n), -1, 1)) > 5 * sig
        # lobe (width 2 sigma) wholly above the horizon and above the tangent plane
        whole = far & (r_up > math.sin(6 * sig)) & (cos_r > math.sin(6 * sig))
        assert whole.sum() > 40
        np.testing.assert_allclose(refl[whole], gain[whole, None] * l_sky, rtol=2e-3)
        # Fresnel: grazing views mirror several times more than frontal ones
        front = whole & (cos_r > 0.9)
        side = whole & (cos_r < 0.45)
        if front.any() and side.any():
            assert refl[side, 1].mean() > 2.5 * refl[front, 1].mean()
        # blur at the horizon: the share of the lobe above it follows the Gaussian of
        # width 2 sigma in the angle above the horizon (32 samples: +-0.1)
        edge = far & (np.abs(r_up) < math.sin(2 * sig)) & (cos_r > math.sin(6 * sig))
        assert edge.sum() > 5
        share = refl[edge, 1] / (gain[edge] * l_sky[1])
        gauss = 0.5 * (1 + np.vectorize(math.erf)(np.arcsin(r_up[edge]) / (2 * sig * math.sqrt(2))))
        np.testing.assert_allclose(share, gauss, atol=0.1)
        # below the horizon, nothing (no ground light here)
        below = far & (r_up < -math.sin(6 * sig))
        assert np.abs(refl[below]).max() < 1e-6


def test_coat_reflects_the_ground_below_the_horizon():
    s = _scene(sky=False, coating=True, ground_albedo=0.3)
    n, v, cos_r, r_up, gain = _mirror(s)
    sig = MAT.sigma_alpha
    below = (r_up < -math.sin(6 * sig)) & (cos_r > math.sin(6 * sig))
    assert below.sum() > 30
    for f in range(s.n_frames):
        l_gnd = 0.3 * s.ground_irradiance[f] / math.pi
        got = s.ambient_specular[f][s.mask][below].astype(float)
        np.testing.assert_allclose(got, gain[below, None] * l_gnd, rtol=2e-3)


def test_coating_keeps_the_frames_consistent():
    s = _scene(coating=True, noise=0, shape="composite", size=(48, 48), multicolor=True)
    clean = s.diffuse.astype(float) + s.specular + s.ambient
    np.testing.assert_allclose(np.clip(clean, 0, 1), s.frames, atol=1.0 / 4095)
    assert np.all(s.ambient_specular <= s.ambient + 1e-7)
    assert np.all(s.ambient_specular >= 0)


def test_composite_coat_share_has_mitsubas_size():
    """Mitsuba's roughplastic scenes (RESULTS.md): the coat (highlights + its mirror image)
    is 9.6 % of the sunlit object light at lat 40 solstice, 14 % on sky-facing pixels; the
    uncoated EQ27 scene's highlights alone are ~5 % (measured)."""
    s = _scene(coating=True, shape="composite", size=(48, 48), multicolor=True, texture=True,
               reflectance="torrance_sparrow")  # fmt: skip
    ground = max(range(len(s.primitives)), key=lambda k: s.primitives[k]["kind"] == "rect")
    obj = s.mask & (s.object_id != ground)
    lum = np.array([0.2126, 0.7152, 0.0722])
    coat = (s.specular + s.ambient_specular) @ lum
    full = (s.diffuse + s.specular + s.ambient) @ lum
    lit = obj[None] & ~s.shadow
    share = coat[lit].sum() / full[lit].sum()
    assert 0.07 < share < 0.2, share


def test_surroundings_are_not_coated():
    """The ground keeps its own (uncoated) reflection: only the objects wear the coat."""
    kw = dict(shape="composite", size=(40, 40), n_frames=3, noise=0, seed=4)
    plain, coated = synth.sun_path_scene(**kw), synth.sun_path_scene(coating=True, **kw)
    ground = max(range(len(plain.primitives)), key=lambda k: plain.primitives[k]["kind"] == "rect")
    g = plain.mask & (plain.object_id == ground)
    assert g.sum() > 100
    np.testing.assert_allclose(coated.diffuse[:, g], plain.diffuse[:, g], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(coated.ambient[:, g], plain.ambient[:, g], rtol=1e-5, atol=1e-8)
    obj = plain.mask & (plain.object_id != ground)
    assert np.abs(coated.ambient[:, obj] - plain.ambient[:, obj]).max() > 1e-3
