"""rig.toml parsing and validation (issue 6) and the diffuser widths of EQ37."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from solargonio.errors import InputError
from solargonio.rig import Diffuser, diffuser_profile, load_rig, parse_rig


def _folder(tmp_path, n_frames, rig_text, csv_text=None):
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(n_frames):
        (frames / f"{i:04d}.png").write_bytes(b"")  # only counted, never read here
    (tmp_path / "rig.toml").write_text(rig_text)
    if csv_text is not None:
        (tmp_path / "frames.csv").write_text(csv_text)
    return tmp_path


def test_angles_list_and_light_directions():
    rig = parse_rig("[light]\nangles_deg = [-30.0, 0.0, 45.0]\n", n_frames=3)
    assert rig.orthographic and rig.plane == "xz" and rig.illuminant is None
    a = np.radians([-30.0, 0.0, 45.0])
    # Issue 6 convention: (sin a, 0, -cos a) in the OpenCV camera frame.
    np.testing.assert_allclose(rig.light_dirs, np.stack([np.sin(a), 0 * a, -np.cos(a)], 1))
    yz = parse_rig('[light]\nangles_deg = [10.0, 20.0]\nplane = "yz"\n', n_frames=2)
    np.testing.assert_allclose(
        yz.light_dirs[0], [0, math.sin(math.radians(10)), -math.cos(math.radians(10))]
    )


def test_start_step_and_illuminant_normalised():
    rig = parse_rig("[light]\nstart_deg = -60\nstep_deg = 5\nilluminant = [2, 1, 1]\n", n_frames=25)
    np.testing.assert_allclose(rig.angles_deg, -60 + 5 * np.arange(25))
    np.testing.assert_allclose(rig.illuminant, [0.5, 0.25, 0.25])


def test_light_deg_column_of_frames_csv(tmp_path):
    csv_text = "file,light_deg\n" + "".join(f"{i:04d}.png,{-20 + 10 * i}\n" for i in range(5))
    folder = _folder(tmp_path, 5, "[camera]\northographic = true\n", csv_text)
    rig = load_rig(folder)
    np.testing.assert_allclose(rig.angles_deg, [-20, -10, 0, 10, 20])
    assert [p.name for p in rig.frame_files] == [f"{i:04d}.png" for i in range(5)]


def test_frames_counted_from_folder(tmp_path):
    folder = _folder(tmp_path, 4, "[light]\nstart_deg = 80\nstep_deg = -10\n")
    rig = load_rig(folder)
    np.testing.assert_allclose(rig.angles_deg, [80, 70, 60, 50])
    assert len(rig.frame_files) == 4


@pytest.mark.parametrize(
    ("text", "n", "words"),
    [
        ("[light]\nilluminant = [1, 1, 1]\n", 3, ["[light]", "angles_deg"]),
        ("[light]\nangles_deg = [1.0, 2.0]\n", 3, ["2 angles", "3 frames"]),
        ("[light]\nangles_deg = [0.0, 10.0, 5.0, 20.0]\n", 4, ["monotonic", "frame 2"]),
        ("[light]\nangles_deg = [0.0, 0.0, 5.0]\n", 3, ["monotonic"]),
        (
            "[light]\nangles_deg = [1, 2, 3]\n[diffuser]\nradius = -10\ndistance = 5\n",
            3,
            ["radius", "> 0"],
        ),
        (
            "[light]\nangles_deg = [1, 2, 3]\n[diffuser]\nradius = 10\ndistance = -5\n",
            3,
            ["distance", "> 0"],
        ),
        ("[light]\nangles_deg = [1, 2, 3]\n[diffuser]\nradius = 10\n", 3, ["distance", "missing"]),
        ("[light\nangles_deg = [1, 2]\n", 2, ["malformed TOML"]),
        ("[light]\nangles_deg = [1, 'x']\n", 2, ["angles_deg[1]", "number"]),
        ("[light]\nangle_deg = [1, 2]\n", 2, ["unknown key", "angle_deg"]),
        ("[light]\nangles_deg = [1, 2]\nstart_deg = 0\nstep_deg = 1\n", 2, ["not both"]),
        ("[light]\nstart_deg = 0\n", 2, ["step_deg"]),
        ("[light]\nstart_deg = 0\nstep_deg = 0\n", 2, ["step_deg", "0"]),
        ("[light]\nangles_deg = [1, 2]\nilluminant = [1, 1]\n", 2, ["illuminant"]),
        (
            "[light]\nangles_deg = [1, 2]\nilluminant = [-1, 1, 1]\n",
            2,
            ["illuminant", "non-negative"],
        ),
        ("[light]\nangles_deg = [1, 2]\n[camera]\northographic = false\n", 2, ["orthographic"]),
        ("[light]\nangles_deg = [170, 190]\n", 2, ["(-180, 180)"]),
        ("[light]\nangles_deg = [1, 2]\n[input]\ncolor = 'rainbow'\n", 2, ["[input] color"]),
    ],
)
def test_bad_rig_files_name_file_and_field(text, n, words):
    with pytest.raises(InputError) as err:
        parse_rig(text, path="somewhere/rig.toml", n_frames=n)
    msg = str(err.value)
    assert "somewhere/rig.toml" in msg
    for w in words:
        assert w in msg, msg


def test_missing_rig_file_and_empty_folder(tmp_path):
    with pytest.raises(InputError, match="rig.toml"):
        load_rig(tmp_path)
    (tmp_path / "rig.toml").write_text("[light]\nangles_deg = [1.0]\n")
    with pytest.raises(InputError, match="no (image )?frames"):
        load_rig(tmp_path)
    with pytest.raises(InputError, match="not a folder"):
        load_rig(tmp_path / "nope")


def test_frames_csv_with_a_missing_file(tmp_path):
    folder = _folder(tmp_path, 2, "[light]\nangles_deg = [1, 2]\n", "file\n0000.png\n0009.png\n")
    with pytest.raises(InputError, match="0009.png"):
        load_rig(folder)


def test_diffuser_widths_against_independent_quadrature():
    # R = 10, H = 5: eps = acos(10/15). Reference moments by adaptive quadrature
    # (scipy.integrate.quad) of EQ37, independent of the 20001-point sums in rig.py.
    r, h = 10.0, 5.0
    eps = math.acos(r / (r + h))

    def lum(p):
        return float(diffuser_profile(np.array([p]), r, h)[0])

    w0 = quad(lambda p: lum(p) * math.sin(p), 0, eps)[0]
    w2 = quad(lambda p: p * p * lum(p) * math.sin(p), 0, eps)[0]
    wc = quad(lambda p: math.cos(p) * lum(p) * math.sin(p), 0, eps)[0]
    p0 = quad(lum, -eps, eps)[0]
    p2 = quad(lambda p: p * p * lum(p), -eps, eps)[0]
    d = Diffuser.from_geometry(r, h)
    assert d.epsilon_deg == pytest.approx(math.degrees(eps), rel=1e-12)
    # Tolerance 0.2 %: Riemann sums on 20001 points vs adaptive quadrature.
    assert d.sigma_e_deg == pytest.approx(math.degrees(math.sqrt(0.5 * w2 / w0)), rel=2e-3)
    assert d.sigma_e_profile_deg == pytest.approx(math.degrees(math.sqrt(p2 / p0)), rel=2e-3)
    assert d.diffuse_gain == pytest.approx(wc / w0, rel=2e-3)
    # The least-squares Gaussian is "very similar" (Sec 3.5): within 15 % of the moment.
    assert d.sigma_e_gaussfit_deg == pytest.approx(d.sigma_e_profile_deg, rel=0.15)
    # A farther light (larger H) spreads wider.
    assert Diffuser.from_geometry(10, 30).sigma_e_deg > d.sigma_e_deg


def test_diffuser_in_rig_and_by_width():
    rig = parse_rig(
        "[light]\nangles_deg = [1, 2]\n[diffuser]\nradius = 10\ndistance = 5\n", n_frames=2
    )
    assert rig.sigma_e_rad == pytest.approx(math.radians(Diffuser.from_geometry(10, 5).sigma_e_deg))
    rig = parse_rig("[light]\nangles_deg = [1, 2]\n[diffuser]\nsigma_deg = 4.0\n", n_frames=2)
    assert rig.sigma_e_rad == pytest.approx(math.radians(4.0))
    assert rig.diffuser.diffuse_gain == pytest.approx(math.exp(-(math.radians(4.0) ** 2)))


def test_pinhole_rig_view_angles():
    rig = parse_rig(
        "[light]\nangles_deg = [1, 2]\n[camera]\northographic = false\nfov_deg = 60\n", n_frames=2
    )
    assert not rig.orthographic and rig.fov_deg == 60
    h, w = 5, 9
    f = (w / 2) / math.tan(math.radians(30))
    d = rig.view_angles(h, w)
    # Pixel right of the centre: the ray goes +x, the view (toward the camera) -x.
    assert d[2, 4] == pytest.approx(0.0)
    assert d[2, 8] == pytest.approx(-math.atan(4 / f))
    assert rig.pinhole(h, w) == pytest.approx((f, f, 4.0, 2.0))
    psi = rig.view_out_of_plane(h, w)
    assert psi[2, 8] == pytest.approx(0.0) and psi[0, 4] == pytest.approx(math.atan(2 / f))
    assert parse_rig("[light]\nangles_deg = [1, 2]\n", n_frames=2).view_angles(h, w) is None
    with pytest.raises(InputError, match="fov_deg"):
        parse_rig("[light]\nangles_deg = [1, 2]\n[camera]\nfov_deg = 40\n", n_frames=2)
    with pytest.raises(InputError, match="fov_deg"):
        parse_rig(
            "[light]\nangles_deg = [1, 2]\n[camera]\northographic = false\nfov_deg = 190\n",
            n_frames=2,
        )
