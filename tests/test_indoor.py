"""The indoor rig pipeline (issue 6) against synthetic ground truth.

Scenes come from `solargonio.synth.moving_light_scene` (an independent ray-cast
renderer with sensor noise, 12-bit quantization, saturation and cast shadows);
nothing here is produced by the code under test. Images are small (48 x 64) to
keep the file fast.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from solargonio import synth
from solargonio.cli import main as cli_main

# The pipeline separates with solargonio.separation (issue 2): skip until it is there.
pytest.importorskip("solargonio.separation")

from solargonio.errors import InputError
from solargonio.indoor import FLAG_BITS, run_indoor

SIZE = (48, 64)
# -80..80 deg in 4 deg steps: highlights of normals up to +-38 deg fall inside the sweep.
ANGLES = np.arange(-80.0, 80.1, 4.0)


def _scene(**kw):
    kw.setdefault("noise", 0.005)  # 0.5 % of saturation at half scale (issue 6's noise level)
    kw.setdefault("seed", 11)
    return synth.moving_light_scene(size=SIZE, angles_deg=ANGLES, **kw)


def _gt_angle_deg(scene) -> np.ndarray:
    """In-plane angle of the true normals (light in the camera x-z plane)."""
    n = scene.normals
    return np.degrees(np.arctan2(n[..., 0], -n[..., 2]))


def _angle_errors(result, scene, fit="fit"):
    f = getattr(result, fit)
    err = np.abs(f.angle_deg - _gt_angle_deg(scene))
    known = np.isfinite(err) & scene.mask
    return err[known], known


@pytest.fixture(scope="module")
def shiny():
    sc = _scene(shape="cylinder", material="shiny")
    return sc, run_indoor(sc, illuminant=sc.illuminant[0])


@pytest.fixture(scope="module")
def matte():
    sc = _scene(shape="cylinder", material="matte")
    return sc, run_indoor(sc, illuminant=sc.illuminant[0])


def test_shiny_cylinder_normals_and_reflectance(shiny):
    sc, r = shiny
    err, known = _angle_errors(r, sc)
    # Issue 6 bound: median <= 1 deg at 0.5 % noise; every object pixel is lit
    # over a wide range of angles, so all must get a normal.
    assert known.sum() == sc.mask.sum()
    assert np.median(err) <= 1.0, np.median(err)
    assert np.percentile(err, 95) <= 3.0
    # The reported uncertainty must explain the errors (not be decorative):
    # the rms z-score within a factor of 3 of 1.
    z = err / r.fit.angle_std_deg[known]
    assert 0.3 < np.sqrt(np.mean(z**2)) < 3.0
    die = (r.fit.material == 1) & sc.mask
    # Highlights of normals beyond ~38 deg are outside the sweep; the rest show one.
    assert die.sum() > 0.5 * sc.mask.sum()
    # Roughness and K_S (frame units: 3 * irradiance * ks for a white light) within 10 %.
    sa = np.nanmedian(r.fit.sigma_alpha[die])
    assert sa == pytest.approx(float(np.median(sc.sigma_alpha[die])), rel=0.10)
    ks_true = 3 * sc.irradiance[0] * np.median(sc.ks[die])
    assert np.nanmedian(r.fit.ks[die]) == pytest.approx(ks_true, rel=0.10)
    # K_D (frame units, per band): 3 E kd_m illum_m; 10 % on each band's median.
    kd_true = 3 * sc.irradiance[0] * sc.kd * sc.illuminant[0]
    for m in range(3):
        assert np.nanmedian(r.fit.kd[..., m][die]) == pytest.approx(
            float(np.median(kd_true[..., m][die])), rel=0.10
        )
    # Normals are in-plane unit vectors facing the camera.
    n = r.fit.normals[sc.mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.all(n[:, 1] == 0) and np.all(n[:, 2] < 0)
    # Outside the object: NaN, flagged.
    assert np.all(np.isnan(r.fit.angle_deg[~r.mask]))
    assert np.all(r.fit.flags[~r.mask] & FLAG_BITS["outside"])


def test_matte_cylinder_and_roughness_ordering(shiny, matte):
    sc_s, r_s = shiny
    sc_m, r_m = matte
    err, _ = _angle_errors(r_m, sc_m)
    assert np.median(err) <= 1.0
    sa_s = np.nanmedian(r_s.fit.sigma_alpha[sc_s.mask])
    sa_m = np.nanmedian(r_m.fit.sigma_alpha[sc_m.mask])
    # Ordering (issue 6) and the values: 0.08 and 0.30 rad in synth, within 15 %
    # (the matte lobe is broad and overlaps the diffuse curve).
    assert sa_s < sa_m
    assert sa_m == pytest.approx(0.30, rel=0.15)


@pytest.mark.parametrize("material", ["metal", "aluminium"])
def test_metal_prism_is_labelled_metal(material):
    # Facets at -35, 0 and 30 deg: highlights at -70, 0, 60 deg, inside the sweep.
    sc = _scene(shape="prism", material=material)
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    err, known = _angle_errors(r, sc)
    assert known.sum() >= 0.95 * sc.mask.sum()
    assert np.median(err) <= 1.0
    labels = r.fit.material[known]
    assert np.mean(labels == 3) >= 0.95, np.bincount(labels)
    assert np.all(np.isnan(r.fit.kd[known]) | (np.abs(r.fit.kd[known]) < 0.02))
    sa = np.nanmedian(r.fit.sigma_alpha[known])
    assert sa == pytest.approx(float(np.nanmedian(sc.sigma_alpha[sc.mask])), rel=0.10)


def test_textured_multicoloured_object():
    sc = _scene(shape="cylinder", material="plastic_blue", multicolor=True, texture=True)
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    err, known = _angle_errors(r, sc)
    assert known.sum() >= 0.98 * sc.mask.sum()
    assert np.median(err) <= 1.0
    # Body colour direction per pixel: median angle to the truth within 3 deg
    # (patches and texture change K_D from pixel to pixel).
    kd_true = sc.kd * sc.illuminant[0]
    a, b = r.fit.kd[known], kd_true[known]
    ok = np.all(np.isfinite(a), axis=1)
    cosang = np.sum(a[ok] * b[ok], 1) / (
        np.linalg.norm(a[ok], axis=1) * np.linalg.norm(b[ok], axis=1)
    )
    assert np.median(np.degrees(np.arccos(np.clip(cosang, -1, 1)))) <= 3.0


def test_extended_source_width_is_removed():
    # The EQ37 diffuser (R = 10, H = 1: sigma_e ~ 6 deg) widens the lobe; the
    # recovered sigma_alpha must still be the surface's (synth integrates EQ37
    # numerically over the source; 15 % tolerance for its ring sampling).
    sc = _scene(shape="cylinder", material="shiny", diffuser=(10.0, 1.0))
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    assert r.sigma_e_deg > 3.0
    die = (r.fit.material == 1) & sc.mask
    assert np.nanmedian(r.fit.sigma_alpha[die]) == pytest.approx(0.08, rel=0.15)
    err, _ = _angle_errors(r, sc)
    assert np.median(err) <= 1.0


def test_separated_and_joint_fits_agree(shiny):
    sc, r = shiny
    ej, _ = _angle_errors(r, sc, fit="joint")
    assert np.median(ej) <= 1.0


def test_degenerate_pixels_are_flagged_nan():
    sc = _scene(shape="cylinder", material="shiny")
    frames = sc.frames.copy()
    sat = sc.saturated.copy()
    mask = sc.mask.copy()
    y = SIZE[0] // 2
    xs = np.nonzero(mask[y])[0]
    never_lit, all_sat = int(xs[len(xs) // 2]), int(xs[len(xs) // 2 + 2])
    frames[:, y, never_lit] = 0.0
    sat[:, y, all_sat] = True
    r = run_indoor(frames, angles_deg=ANGLES, saturated=sat, mask=mask, illuminant=(1, 1, 1))
    f = r.fit
    for x, bit in ((never_lit, "dark"), (all_sat, "no_data")):
        assert np.isnan(f.angle_deg[y, x]) and np.all(np.isnan(f.normals[y, x]))
        assert np.isnan(f.ks[y, x]) and np.isnan(f.sigma_alpha[y, x])
        assert f.flags[y, x] & FLAG_BITS[bit], (x, f.flags[y, x])
        assert f.material[y, x] == 0
    assert np.isnan(r.height[y, never_lit]) and np.isnan(r.height[y, all_sat])
    # No specular seen (normal far from the view: highlight beyond the sweep):
    # the normal is known, roughness and K_S are NaN and flagged.
    gt = _gt_angle_deg(sc)
    far = mask & (np.abs(gt) > 45)
    assert far.any()
    assert np.all(np.isnan(f.sigma_alpha[far]) & np.isnan(f.ks[far]))
    assert np.all(f.flags[far] & FLAG_BITS["specular_absent"])
    assert np.median(np.abs(f.angle_deg[far] - gt[far])) <= 1.0
    # One frame: nothing can be fitted.
    r1 = run_indoor(sc.frames[:1], angles_deg=ANGLES[:1], illuminant=(1, 1, 1), mask=mask)
    assert np.all(np.isnan(r1.fit.angle_deg))
    assert np.all(r1.fit.flags[mask] & FLAG_BITS["no_data"])


def test_saturated_highlights_are_excluded():
    # Saturation at 0.9 of the light: highlights clip; the fits use the rest.
    sc = _scene(shape="cylinder", material="shiny", saturation=0.9)
    assert sc.saturated.any()
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    clipped = sc.saturated.any(axis=0) & sc.mask
    assert np.all(r.fit.flags[clipped] & FLAG_BITS["saturated"])
    err = np.abs(r.fit.angle_deg - _gt_angle_deg(sc))[clipped]
    assert np.median(err[np.isfinite(err)]) <= 1.0


def test_bad_arguments_raise_input_error():
    sc = _scene(shape="cylinder", material="shiny")
    with pytest.raises(InputError, match="angles"):
        run_indoor(sc.frames, angles_deg=ANGLES[:-1], illuminant=(1, 1, 1))
    with pytest.raises(InputError, match="monotonic"):
        run_indoor(sc.frames, angles_deg=ANGLES[::-1] * np.r_[1, -np.ones(len(ANGLES) - 1)])
    with pytest.raises(InputError, match="illuminant"):
        run_indoor(sc.frames, angles_deg=ANGLES, illuminant=(1, -1, 1))
    with pytest.raises(InputError, match="probe"):
        run_indoor(sc, illuminant=(1, 1, 1), probes=[(999, 0)])


def test_cli_end_to_end_on_a_rig_folder(tmp_path, capsys):
    from solargonio.io import read_exr

    sc = _scene(shape="cylinder", material="shiny")
    folder = synth.write_rig_folder(sc, tmp_path / "rig", fmt="exr")
    out = tmp_path / "out"
    x, y = int(np.nonzero(sc.mask[24])[0][10]), 24
    code = cli_main(["indoor", str(folder), "--out", str(out), "--probe", f"{x},{y}", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["illuminant_source"] == "given"  # rig.toml has the colour
    for name in (
        "normals.exr",
        "params.exr",
        "uncertainty.exr",
        "height.exr",
        "joint.exr",
        "report.json",
        "report.html",
    ):
        assert (out / name).is_file(), name
    normals, _ = read_exr(out / "normals.exr")
    gt = sc.normals
    known = np.all(np.isfinite(normals), axis=-1) & sc.mask
    assert known.sum() == sc.mask.sum()
    cosang = np.clip(np.sum(normals[known] * gt[known], axis=-1), -1, 1)
    # The cylinder's axis is along y: the true normals lie in the light's plane,
    # so the full 3-D angle is the in-plane error.
    assert np.median(np.degrees(np.arccos(cosang))) <= 1.0
    height, _ = read_exr(out / "height.exr")
    h = height if height.ndim == 2 else height[..., 0]
    ok = np.isfinite(h) & sc.mask
    # Height toward the camera up to an offset: compare after removing the mean;
    # rms error within 5 % of the true relief.
    dh = (h[ok] - h[ok].mean()) - (sc.height[ok] - sc.height[ok].mean())
    assert np.sqrt(np.mean(dh**2)) <= 0.05 * np.ptp(sc.height[ok])
    rep = json.loads((out / "report.json").read_text())
    assert rep["probes"][0]["x"] == x and rep["probes"][0]["y"] == y
    assert rep["separated"]["pixels_with_normal"] == int(sc.mask.sum())
    html = (out / "report.html").read_text()
    assert "goniochromatic" in html and html.count("data:image/png;base64") >= 4


def test_cli_bad_rig_exits_2_and_writes_nothing(tmp_path, capsys):
    sc = _scene(shape="cylinder", material="shiny")
    folder = synth.write_rig_folder(sc, tmp_path / "rig", fmt="exr")
    text = (folder / "rig.toml").read_text()
    # Drop one angle: count mismatch with the frames.
    import re

    bad = re.sub(r"angles_deg = \[([^\]]*?), [^,\]]+\]", r"angles_deg = [\1]", text)
    assert bad != text
    (folder / "rig.toml").write_text(bad)
    out = tmp_path / "out"
    assert cli_main(["indoor", str(folder), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "rig.toml" in err and "angles_deg" in err
    assert not out.exists()
    assert not any(p.name.startswith(".out") for p in tmp_path.iterdir())


def test_pinhole_camera_rig():
    # A 40 deg field of view: the view direction changes by up to +-20 deg across
    # the image; ignoring it would put the highlight (B2 = 2 phi - view) off by
    # that much. Same bounds as the orthographic shiny cylinder.
    sc = _scene(shape="cylinder", material="shiny", fov_deg=40.0)
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    err, known = _angle_errors(r, sc)
    assert known.sum() == sc.mask.sum()
    assert np.median(err) <= 1.0
    die = (r.fit.material == 1) & sc.mask
    assert np.nanmedian(r.fit.sigma_alpha[die]) == pytest.approx(0.08, rel=0.10)
    ks_true = 3 * sc.irradiance[0] * np.median(sc.ks[die])
    assert np.nanmedian(r.fit.ks[die]) == pytest.approx(ks_true, rel=0.10)


def test_illuminant_estimated_from_a_multicoloured_object():
    # Sec 3.5's last experiment: the light's colour from the chromaticity lines of
    # differently coloured pixels. A warm light; rg-chromaticity within 0.01.
    light = np.array([1.0, 0.85, 0.65])
    sc = _scene(
        shape="cylinder",
        material="plastic_blue",
        multicolor=True,
        texture=True,
        illuminant=tuple(light),
    )
    r = run_indoor(sc)
    assert r.illuminant_source == "estimated"
    truth = light / light.sum()
    assert np.hypot(*(r.illuminant[:2] - truth[:2])) <= 0.01
    err, known = _angle_errors(r, sc)
    assert known.sum() >= 0.98 * sc.mask.sum() and np.median(err) <= 1.0


def test_uniform_object_without_illuminant_asks_for_it(tmp_path, capsys):
    # One body colour: the chromaticity lines do not intersect (the thesis measured
    # the light's colour for its cylinders). The CLI must say what to give.
    sc = _scene(shape="cylinder", material="shiny")
    folder = synth.write_rig_folder(sc, tmp_path / "rig", fmt="exr")
    text = (folder / "rig.toml").read_text()
    lines = [ln for ln in text.splitlines() if not ln.strip().startswith("illuminant")]
    (folder / "rig.toml").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    assert cli_main(["indoor", str(folder), "--out", str(out)]) == 2
    assert "--illuminant" in capsys.readouterr().err
    assert not out.exists()
    # Given on the command line, it runs.
    assert cli_main(["indoor", str(folder), "--out", str(out), "--illuminant", "1,1,1"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["illuminant_source"] == "given"


def test_composite_scene_with_cast_shadows_and_fresnel():
    # Two spheres and a cylinder on a grey backdrop that receives their cast
    # shadows; Torrance-Sparrow with Fresnel and masking (not EQ27). The grey
    # backdrop cannot be separated under white light (K_D ~ K_S): joint fit.
    sc = _scene(shape="composite", material="shiny", reflectance="torrance_sparrow")
    r = run_indoor(sc, illuminant=sc.illuminant[0])
    err, known = _angle_errors(r, sc)
    # Bounds: median 1 deg (issue 6), p95 3 deg; 90 % coverage (pixels shadowed
    # in most frames may stay unknown); no dielectric called a metal (< 1 %).
    assert known.sum() >= 0.90 * sc.mask.sum()
    assert np.median(err) <= 1.0 and np.percentile(err, 95) <= 3.0
    assert np.mean(r.fit.material[sc.mask] == 3) < 0.01


def test_light_in_the_camera_yz_plane(tmp_path):
    # rig.toml [light] plane = "yz": light (0, sin a, -cos a); a plane tilted about
    # the camera x axis has its normal in that plane. Through the folder and CLI.
    sc = synth.moving_light_scene(
        "plane",
        size=SIZE,
        angles_deg=ANGLES,
        material="shiny",
        light_plane="yz",
        plane_tilt_deg=(0.0, 20.0),
        noise=0.005,
        seed=11,
    )
    folder = synth.write_rig_folder(sc, tmp_path / "rig", fmt="exr")
    assert 'plane = "yz"' in (folder / "rig.toml").read_text()
    r = run_indoor(folder)
    n = sc.normals
    truth = np.degrees(np.arctan2(n[..., 1], -n[..., 2]))
    err = np.abs(r.fit.angle_deg - truth)[sc.mask]
    assert np.isfinite(err).mean() >= 0.98 and np.nanmedian(err) <= 1.0
    # The in-plane normal lies in the camera y-z plane.
    assert np.all(r.fit.normals[sc.mask][:, 0] == 0)
