"""Meshes from height maps, their files, and the ``solargonio mesh`` command.

The error bound of the adaptive mesh is checked independently of the code under
test: matplotlib's triangulation interpolates the mesh at every pixel centre.
"""

from __future__ import annotations

import json

import numpy as np
import OpenEXR
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from matplotlib.tri import LinearTriInterpolator, Triangulation
from plyfile import PlyData
from solargonio.cli import main
from solargonio.errors import DegenerateSceneError, InputError
from solargonio.integrate import integrate
from solargonio.mesh import adaptive_mesh, grid_mesh, read_obj

H, W = 64, 80
V, U = np.mgrid[0:H, 0:W].astype(np.float64)


def bumpy():
    """Two Gaussian bumps and a ramp [px]; mask: a disc with a hole and a notch."""
    h = 10 * np.exp(-((U - 30) ** 2 + (V - 30) ** 2) / 120) + 4 * np.exp(
        -((U - 55) ** 2 + (V - 40) ** 2) / 40
    )
    h += 0.05 * U
    mask = (U - 40) ** 2 + (V - 32) ** 2 < 30**2
    mask &= (U - 50) ** 2 + (V - 22) ** 2 > 5**2  # hole
    mask &= ~((U > 36) & (U < 44) & (V > 45))  # concave notch from below
    return h, mask


def mesh_height_at_pixels(mesh, heights):
    """Mesh heights interpolated at every pixel centre (NaN outside every triangle)."""
    rows, cols = mesh.pixels[:, 0], mesh.pixels[:, 1]
    tri = Triangulation(cols.astype(float), rows.astype(float), mesh.faces)
    interp = LinearTriInterpolator(tri, heights[rows, cols])
    out = interp(U, V)
    return np.ma.filled(out.astype(float), np.nan)


def test_grid_mesh_counts_and_orientation():
    h = 0.1 * U
    mask = np.ones((H, W), bool)
    mask[10, 10] = False
    m = grid_mesh(h, mask)
    # every block gives 2 triangles, the 4 blocks around the missing pixel 1 each
    assert m.n_triangles == 2 * (H - 1) * (W - 1) - 4
    assert m.n_vertices == H * W - 1
    assert m.frame == "image"
    # image frame (u, -v, h): the ramp rises along +x, faces point toward +z (viewer)
    fn = m.face_normals()
    assert (fn[:, 2] > 0).all()
    np.testing.assert_allclose(m.vertices[:, 0], m.pixels[:, 1])
    np.testing.assert_allclose(m.vertices[:, 1], -m.pixels[:, 0])
    np.testing.assert_allclose(m.vertices[:, 2], 0.1 * m.pixels[:, 1], atol=1e-5)


def test_adaptive_mesh_error_bound_and_boundary():
    h, mask = bumpy()
    bound = 0.1
    grid = grid_mesh(h, mask)
    m = adaptive_mesh(h, mask, max_error=bound)
    assert m.max_error <= bound
    assert m.n_triangles < 0.3 * grid.n_triangles  # far fewer where it is flat
    z = mesh_height_at_pixels(m, h.astype(np.float32))
    zg = mesh_height_at_pixels(grid, h.astype(np.float32))
    covered = np.isfinite(zg)
    # the adaptive mesh covers exactly the grid mesh's pixels: no face crosses the
    # hole or the notch, none is missing inside
    assert np.array_equal(np.isfinite(z), covered)
    assert not np.isfinite(z[~mask]).any()
    # bound holds at every covered pixel (float32 heights: 1e-5 slack)
    assert np.nanmax(np.abs(z - h)[covered]) <= bound + 1e-5
    # a tighter bound needs more triangles and still holds
    fine = adaptive_mesh(h, mask, max_error=0.02)
    assert fine.n_triangles > m.n_triangles
    zf = mesh_height_at_pixels(fine, h.astype(np.float32))
    assert np.nanmax(np.abs(zf - h)[covered]) <= 0.02 + 1e-5


def test_vertex_normals_and_colors_from_maps():
    h, mask = bumpy()
    hu = np.gradient(h, axis=1)
    hv = np.gradient(h, axis=0)
    n = np.stack([-hu, -hv, -np.ones_like(h)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[10, 40] = np.nan  # missing normal: falls back to the mesh's own
    colors = np.stack([U / W, V / H, np.full_like(U, 0.5)], -1)
    m = grid_mesh(h, mask, normals=n, colors=colors)
    r, c = m.pixels[:, 0], m.pixels[:, 1]
    # image frame = camera frame rotated by diag(1, -1, -1)
    expect = n[r, c] * np.array([1, -1, -1])
    ok = np.isfinite(expect).all(axis=1)
    np.testing.assert_allclose(m.normals[ok], expect[ok], atol=1e-6)
    assert np.isfinite(m.normals).all()
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-5)
    np.testing.assert_allclose(m.colors, colors[r, c], atol=1e-6)
    # triangles face the same way as the normal map
    fn = m.face_normals()
    vn = m.normals[m.faces].mean(axis=1)
    assert ((fn * vn).sum(axis=1) > 0.5).all()


def test_pinhole_world_coordinates_from_depth():
    # a tilted plane in front of a pinhole camera, as integrate returns it
    fx = fy = 90.0
    cx, cy = W / 2 - 0.5, H / 2 - 0.5
    nrm = np.array([0.3, -0.2, -1.0])
    nrm /= np.linalg.norm(nrm)
    normals = np.broadcast_to(nrm, (H, W, 3)).astype(np.float32).copy()
    res = integrate(normals, camera=(fx, fy, cx, cy), reference_depth=4.0)
    m = adaptive_mesh(res, normals=normals)
    assert m.frame == "camera"
    # depth is not linear in (u, v) under perspective (1/Z is), so a few vertices
    # are needed; far fewer than the grid's
    assert 2 <= m.n_triangles < 200
    d = m.vertices @ nrm
    np.testing.assert_allclose(d, d.mean(), atol=2e-5 * 4.0)  # all on one plane
    np.testing.assert_allclose(m.vertices[:, 2].mean(), 4.0, rtol=0.05)
    # pixels project back to where they came from
    u = fx * m.vertices[:, 0] / m.vertices[:, 2] + cx
    v = fy * m.vertices[:, 1] / m.vertices[:, 2] + cy
    np.testing.assert_allclose(u, m.pixels[:, 1], atol=1e-4)
    np.testing.assert_allclose(v, m.pixels[:, 0], atol=1e-4)
    assert (m.face_normals() @ nrm > 0.999).all()


def test_enu_frame_and_orthographic_pitch():
    h, mask = bumpy()
    rot = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # camera_from_enu: looking north
    cam = {"model": "orthographic", "pixel_pitch": 0.01, "camera_from_enu": rot}
    m = grid_mesh(h, mask, camera=cam, frame="enu")
    r, c = m.pixels[:, 0], m.pixels[:, 1]
    cam_xyz = 0.01 * np.stack([c, r, -h[r, c]], 1)
    np.testing.assert_allclose(m.vertices, cam_xyz @ rot, atol=1e-9)  # R^T x per row
    with pytest.raises(InputError, match="enu"):
        grid_mesh(h, mask, frame="enu")


def test_ply_round_trip(tmp_path):
    h, mask = bumpy()
    colors = np.stack([U / W, V / H, np.full_like(U, 0.2)], -1)
    m = adaptive_mesh(h, mask, max_error=0.1, colors=colors)
    path = m.save(tmp_path / "m.ply")
    ply = PlyData.read(str(path))
    assert ply.text is False and ply.byte_order == "<"
    v = ply["vertex"]
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], 1), m.vertices, atol=1e-4)
    np.testing.assert_allclose(np.stack([v["nx"], v["ny"], v["nz"]], 1), m.normals, atol=1e-6)
    faces = np.stack(ply["face"]["vertex_indices"])
    np.testing.assert_array_equal(faces, m.faces)
    # colours are sRGB-encoded 8-bit: 0.2 linear -> 124
    assert (v["blue"] == 124).all()
    assert not list(tmp_path.glob(".*"))  # no temporary left behind


def test_obj_round_trip(tmp_path):
    h, mask = bumpy()
    m = adaptive_mesh(h, mask, max_error=0.2)
    path = m.save(tmp_path / "m.obj")
    verts, faces, normals = read_obj(path)
    np.testing.assert_allclose(verts, m.vertices, rtol=1e-6, atol=1e-5)
    np.testing.assert_array_equal(faces, m.faces)
    np.testing.assert_allclose(normals, m.normals, atol=1e-6)
    text = path.read_text().splitlines()
    assert sum(line.startswith("f ") for line in text) == m.n_triangles
    assert text[-1].startswith("f ") and "//" in text[-1]
    with pytest.raises(InputError):
        m.save(tmp_path / "m.stl")


def test_degenerate_meshes_raise():
    h = np.full((H, W), np.nan)
    with pytest.raises(DegenerateSceneError):
        grid_mesh(h)
    with pytest.raises(DegenerateSceneError):
        adaptive_mesh(np.zeros((H, W)), np.zeros((H, W), bool))
    with pytest.raises(InputError, match="max_error"):
        adaptive_mesh(np.zeros((H, W)), max_error=-1)
    with pytest.raises(InputError, match="height"):
        grid_mesh(np.zeros(5))


# --- the CLI -------------------------------------------------------------------------


def write_exr(path, arr):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    chans = {"RGB": arr.astype(np.float32)} if arr.ndim == 3 else {"Y": arr.astype(np.float32)}
    OpenEXR.File(header, chans).write(str(path))


def sphere_normals():
    cu, cv, radius = W / 2, H / 2, 28.0
    r2 = (U - cu) ** 2 + (V - cv) ** 2
    mask = r2 < (0.85 * radius) ** 2
    s = np.sqrt(np.maximum(radius**2 - r2, 1e-6))
    n = np.stack([(U - cu) / s, (V - cv) / s, -np.ones_like(U)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    n[~mask] = np.nan
    return n, s, mask


def test_cli_mesh_writes_mesh_and_height(tmp_path, capsys):
    n, truth, mask = sphere_normals()
    src = tmp_path / "normals.exr"
    write_exr(src, n)
    out, hout = tmp_path / "mesh.ply", tmp_path / "height.exr"
    code = main(["mesh", str(src), "--out", str(out), "--height-out", str(hout), "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["n_components"] == 1 and summary["max_error"] <= 0.5
    ply = PlyData.read(str(out))
    assert ply["face"].count == summary["triangles"] > 0
    height = OpenEXR.File(str(hout)).channels()["Y"].pixels
    d = height[mask] - truth[mask]
    assert np.sqrt(np.mean((d - d.mean()) ** 2)) < 0.05  # as in test_integrate
    assert np.isnan(height[~mask]).all()


@pytest.mark.parametrize("bad", ["missing", "not_exr", "two_channels", "bad_mask", "bad_out"])
def test_cli_mesh_bad_input_exit_2_nothing_written(tmp_path, bad, capsys):
    n, _, _ = sphere_normals()
    src = tmp_path / "normals.exr"
    write_exr(src, n)
    out = tmp_path / "mesh.ply"
    args = ["mesh", str(src), "--out", str(out), "--height-out", str(tmp_path / "h.exr")]
    if bad == "missing":
        args[1] = str(tmp_path / "nope.exr")
    elif bad == "not_exr":
        (tmp_path / "junk.exr").write_bytes(b"not an exr at all")
        args[1] = str(tmp_path / "junk.exr")
    elif bad == "two_channels":
        write_exr(src, n[..., 0])
    elif bad == "bad_mask":
        args += ["--mask", str(tmp_path / "nomask.png")]
    else:
        args[3] = str(tmp_path / "mesh.stl")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("solargonio: error:") and err.count("\n") == 1
    expected = {"normals.exr"} | ({"junk.exr"} if bad == "not_exr" else set())
    assert {p.name for p in tmp_path.iterdir()} == expected  # nothing (half-)written


def test_cli_mesh_empty_mask_is_exit_2(tmp_path, capsys):
    n, _, _ = sphere_normals()
    src = tmp_path / "normals.exr"
    write_exr(src, n)
    from PIL import Image

    Image.fromarray(np.zeros((H, W), np.uint8)).save(tmp_path / "mask.png")
    out = tmp_path / "mesh.ply"
    assert main(["mesh", str(src), "--out", str(out), "--mask", str(tmp_path / "mask.png")]) == 2
    assert "mask" in capsys.readouterr().err
    assert not out.exists()


# --- random masks (hypothesis): no crash, bound and coverage hold --------------------


@given(
    mask=arrays(bool, (14, 17), elements=st.booleans()),
    bound=st.sampled_from([0.0, 0.05, 0.5]),
)
def test_adaptive_mesh_random_masks(mask, bound):
    """Pinches, one-pixel lines and holes of random masks: same region as the grid."""
    v, u = np.mgrid[0:14, 0:17].astype(np.float64)
    h = np.sin(u / 3.0) * 2 + 0.1 * v**2
    try:
        grid = grid_mesh(h, mask)
    except DegenerateSceneError:
        with pytest.raises(DegenerateSceneError):
            adaptive_mesh(h, mask, max_error=bound)
        return
    m = adaptive_mesh(h, mask, max_error=bound)
    assert m.max_error <= bound + 1e-6
    assert m.covered_pixels == grid.covered_pixels

    # area of the two meshes (in pixel coordinates) is the same: same region
    def area(mesh):
        p = mesh.pixels[mesh.faces][..., ::-1].astype(float)  # (T, 3, [x, y])
        a = (p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1]) - (p[:, 1, 1] - p[:, 0, 1]) * (
            p[:, 2, 0] - p[:, 0, 0]
        )
        assert (a < 0).all()  # clockwise in image coordinates, none degenerate
        return -a.sum() / 2

    assert area(m) == pytest.approx(area(grid), abs=1e-9)
    assert mask[m.pixels[:, 0], m.pixels[:, 1]].all()


def test_frame_follows_the_camera_given_to_integrate():
    n, _, mask = sphere_normals()
    res = integrate(n.astype(np.float32), mask)
    assert res.camera is None
    assert grid_mesh(res).frame == "image"  # no camera anywhere: viewer frame
    cam = integrate(n.astype(np.float32), mask, camera={"model": "orthographic"})
    assert grid_mesh(cam).frame == "camera"


def test_grid_mesh_leaves_steps_between_components_open():
    """Two surfaces side by side, 40 px apart in height (an object set on the ground behind
    it): with their labels no triangle joins them; without, the step is bridged."""
    from solargonio.mesh import grid_mesh

    h = np.zeros((20, 30), np.float32)
    h[:, 15:] = 40.0
    labels = np.where(np.arange(30)[None, :] < 15, 1, 2) * np.ones((20, 1), int)
    joined = grid_mesh(h)
    apart = grid_mesh(h, components=labels)

    def spans(mesh):
        cols = mesh.pixels[:, 1][mesh.faces]
        return int(((cols < 15).any(axis=1) & (cols >= 15).any(axis=1)).sum())

    assert spans(joined) > 0
    assert spans(apart) == 0
    # every triangle inside one label is kept: 2 x 19 x 14 cells, 2 triangles each
    assert apart.n_triangles == 2 * (19 * 14) * 2
