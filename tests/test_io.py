"""Image I/O: round trips per format and bit depth, colour decoding, saturation, bad input.

Every file is written at test time by an independent encoder (Pillow, tifffile, imagecodecs'
libpng, OpenEXR) and read back through solargonio.io. Expected linear values come from the
standard formulas written out here, not from solargonio's own code.
"""

from __future__ import annotations

import imagecodecs
import numpy as np
import OpenEXR
import pytest
import tifffile
from PIL import Image, ImageCms, PngImagePlugin
from solargonio import io as sio
from solargonio.errors import InputError

H, W = 24, 32
RNG = np.random.default_rng(7)


def codes8(h=H, w=W):
    return RNG.integers(0, 255, size=(h, w, 3), dtype=np.uint8)  # 0..254: nothing saturated


def codes16(h=H, w=W):
    return RNG.integers(0, 65535, size=(h, w, 3), dtype=np.uint16)


def srgb_decode_reference(v):
    """IEC 61966-2-1 decoding, written out independently of solargonio."""
    v = np.asarray(v, dtype=np.float64)
    out = np.empty_like(v)
    low = v <= 0.04045
    out[low] = v[low] / 12.92
    out[~low] = ((v[~low] + 0.055) / 1.055) ** 2.4
    return out


def png_with_chunks(path, codes, chunks=(), icc=None):
    info = PngImagePlugin.PngInfo()
    for tag, data in chunks:
        info.add(tag, data)
    kwargs = {"pnginfo": info}
    if icc is not None:
        kwargs["icc_profile"] = icc
    Image.fromarray(codes).save(path, **kwargs)
    return path


def write_exr_raw(path, channels, header=None):
    OpenEXR.File(header or {}, channels).write(str(path))
    return path


# ----------------------------------------------------------------------------- round trips


def test_png8_linear_round_trip_exact(tmp_path):
    codes = codes8()
    path = png_with_chunks(tmp_path / "a.png", codes)
    img = sio.read_image(path, color="linear")
    # float32 of code/255 is exact to 1 ulp.
    np.testing.assert_allclose(img.pixels, codes / 255.0, rtol=1e-6, atol=0)
    assert img.pixels.dtype == np.float32 and img.pixels.shape == (H, W, 3)
    assert img.bit_depth == 8 and img.format == "png"
    assert img.pixels.flags.c_contiguous


def test_png16_round_trip_keeps_16_bits(tmp_path):
    # Pillow would truncate a 16-bit RGB PNG to 8 bit; the reader must not.
    codes = codes16()
    path = tmp_path / "a16.png"
    path.write_bytes(imagecodecs.png_encode(codes))
    img = sio.read_image(path, color="linear")
    np.testing.assert_allclose(img.pixels, codes / 65535.0, rtol=1e-6, atol=0)
    assert img.bit_depth == 16
    # Odd low bytes must survive: an 8-bit truncation would make every value a multiple of 257.
    assert np.any(np.round(img.pixels * 65535).astype(np.int64) % 257 != 0)


@pytest.mark.parametrize("dtype,top", [(np.uint8, 255), (np.uint16, 65535)])
@pytest.mark.parametrize("compression", [None, "zlib", "lzw"])
def test_tiff_round_trip(tmp_path, dtype, top, compression):
    codes = codes8() if dtype == np.uint8 else codes16()
    path = tmp_path / "a.tif"
    tifffile.imwrite(path, codes, photometric="rgb", compression=compression)
    img = sio.read_image(path, color="linear")
    np.testing.assert_allclose(img.pixels, codes / top, rtol=1e-6, atol=0)
    assert img.bit_depth == (8 if dtype == np.uint8 else 16)
    assert sio.read_image(path).color_encoding == "srgb"  # integer TIFF default


def test_float_tiff_is_linear_by_default(tmp_path):
    values = RNG.random((H, W, 3), dtype=np.float32) * 4.0
    path = tmp_path / "f.tif"
    tifffile.imwrite(path, values, photometric="rgb")
    img = sio.read_image(path)
    np.testing.assert_array_equal(img.pixels, values)
    assert img.color_encoding == "linear" and img.bit_depth == 32


def test_jpeg_decodes_close_to_original(tmp_path):
    # Smooth content so that JPEG at quality 95 stays within a few codes.
    yy, xx = np.mgrid[0:H, 0:W]
    codes = np.stack([xx * 6, yy * 8, 100 + xx * 2 + yy], axis=-1).astype(np.uint8)
    path = tmp_path / "a.jpg"
    Image.fromarray(codes).save(path, quality=95)
    img = sio.read_image(path, color="linear")
    # Mean error <= 2 codes at quality 95 on a smooth ramp (JPEG is lossy).
    assert np.abs(img.pixels * 255 - codes).mean() < 2.0
    assert img.format == "jpeg" and img.bit_depth == 8
    assert sio.read_image(path).color_encoding == "srgb"


def test_exr_float_round_trip_exact(tmp_path):
    values = RNG.random((H, W, 3), dtype=np.float32) * 10.0
    path = write_exr_raw(tmp_path / "f.exr", {"RGB": values})
    img = sio.read_image(path)
    np.testing.assert_array_equal(img.pixels, values)
    assert img.color_encoding == "linear" and img.bit_depth == 32
    assert not img.saturated.any()  # no saturation level given: nothing marked


def test_exr_half_round_trip_exact(tmp_path):
    values = (RNG.random((H, W, 3)) * 10.0).astype(np.float16)
    path = write_exr_raw(tmp_path / "h.exr", {"RGB": values})
    img = sio.read_image(path)
    np.testing.assert_array_equal(img.pixels, values.astype(np.float32))
    assert img.bit_depth == 16


def test_exr_layered_rgb_is_found(tmp_path):
    values = RNG.random((H, W, 3), dtype=np.float32)
    chans = {f"beauty.{c}": values[..., i].copy() for i, c in enumerate("RGB")}
    chans["depth.Z"] = values[..., 0].copy()
    img = sio.read_image(write_exr_raw(tmp_path / "l.exr", chans))
    np.testing.assert_array_equal(img.pixels, values)


# ----------------------------------------------------------------------------- colour decoding


def test_srgb_decoding_matches_standard_formula(tmp_path):
    codes = np.arange(256, dtype=np.uint8).reshape(16, 16, 1).repeat(3, axis=2)
    img = sio.read_image(png_with_chunks(tmp_path / "ramp.png", codes), color="srgb")
    np.testing.assert_allclose(
        img.pixels, srgb_decode_reference(codes / 255.0), rtol=1e-6, atol=1e-9
    )
    # Published anchor values of the sRGB curve: code 128 -> 0.2158605, code 10 -> 0.0030353.
    assert img.pixels[8, 0, 0] == pytest.approx(0.2158605, abs=2e-7)
    assert img.pixels[0, 10, 0] == pytest.approx(10 / 255 / 12.92, rel=1e-6)
    assert img.pixels[15, 15, 0] == 1.0 and img.pixels[0, 0, 0] == 0.0


def test_gamma_argument(tmp_path):
    codes = codes8()
    path = png_with_chunks(tmp_path / "g.png", codes)
    for color in (2.2, "2.2", "gamma 2.2"):
        img = sio.read_image(path, color=color)
        np.testing.assert_allclose(img.pixels, (codes / 255.0) ** 2.2, rtol=1e-5, atol=1e-9)
        assert img.color_encoding == "gamma 2.2" and img.color_source == "argument"


def test_png_srgb_chunk_and_default(tmp_path):
    codes = codes8()
    want = srgb_decode_reference(codes / 255.0)
    plain = sio.read_image(png_with_chunks(tmp_path / "plain.png", codes))
    chunk = sio.read_image(png_with_chunks(tmp_path / "s.png", codes, [(b"sRGB", b"\x00")]))
    for img in (plain, chunk):
        np.testing.assert_allclose(img.pixels, want, rtol=1e-5, atol=1e-9)
        assert img.color_encoding == "srgb"
    assert "sRGB chunk" in chunk.color_source and "default" in plain.color_source


def test_png_gama_chunk_honoured(tmp_path):
    codes = codes8()
    # gAMA stores the file gamma x 100000: 45455 = 1/2.2; 100000 = linear.
    g22 = png_with_chunks(tmp_path / "g22.png", codes, [(b"gAMA", (45455).to_bytes(4, "big"))])
    lin = png_with_chunks(tmp_path / "g10.png", codes, [(b"gAMA", (100000).to_bytes(4, "big"))])
    img = sio.read_image(g22)
    np.testing.assert_allclose(img.pixels, (codes / 255.0) ** (1 / 0.45455), rtol=1e-5, atol=1e-9)
    assert "gAMA" in img.color_source
    img = sio.read_image(lin)
    np.testing.assert_allclose(img.pixels, codes / 255.0, rtol=1e-6)
    assert img.color_encoding == "linear"
    # An explicit argument beats the metadata.
    np.testing.assert_allclose(
        sio.read_image(lin, color="srgb").pixels,
        srgb_decode_reference(codes / 255.0),
        rtol=1e-5,
        atol=1e-9,
    )


def test_png_icc_profile_takes_precedence(tmp_path):
    codes = codes8()
    srgb_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    path = png_with_chunks(
        tmp_path / "icc.png", codes, [(b"gAMA", (100000).to_bytes(4, "big"))], icc=srgb_icc
    )
    img = sio.read_image(path)
    assert img.color_encoding == "srgb" and "ICC" in img.color_source
    np.testing.assert_allclose(
        img.pixels, srgb_decode_reference(codes / 255.0), rtol=1e-5, atol=1e-9
    )


def test_png_unrecognised_icc_profile_asks_for_color(tmp_path):
    lab_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("LAB")).tobytes()
    path = png_with_chunks(tmp_path / "lab.png", codes8(), icc=lab_icc)
    with pytest.raises(InputError, match=r"lab\.png: embedded ICC profile .* --color"):
        sio.read_image(path)
    assert sio.read_image(path, color="linear").color_encoding == "linear"
    Image.fromarray(codes8()).save(tmp_path / "lab.jpg", icc_profile=lab_icc)
    with pytest.raises(InputError, match=r"lab\.jpg: embedded ICC profile 'Lab identity"):
        sio.read_image(tmp_path / "lab.jpg")
    srgb_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    Image.fromarray(codes8()).save(tmp_path / "srgb.jpg", icc_profile=srgb_icc)
    assert "JPEG ICC profile 'sRGB" in sio.read_image(tmp_path / "srgb.jpg").color_source
    tifffile.imwrite(tmp_path / "srgb.tif", codes8(), photometric="rgb", iccprofile=srgb_icc)
    assert "TIFF ICC profile 'sRGB" in sio.read_image(tmp_path / "srgb.tif").color_source


# ----------------------------------------------------------------------------- saturation


def test_saturation_marked_at_top_code(tmp_path):
    codes8_ = codes8()
    codes8_[3, 4, 1] = 255
    codes8_[5, 6, :] = 255
    codes8_[7, 8, 0] = 254  # one below the top: not saturated
    img = sio.read_image(png_with_chunks(tmp_path / "s8.png", codes8_))
    assert set(map(tuple, np.argwhere(img.saturated))) == {(3, 4), (5, 6)}

    c16 = codes16()
    c16[1, 2, 2] = 65535
    tifffile.imwrite(tmp_path / "s16.tif", c16, photometric="rgb")
    img = sio.read_image(tmp_path / "s16.tif")
    assert set(map(tuple, np.argwhere(img.saturated))) == {(1, 2)}


def test_jpeg_saturation_threshold(tmp_path):
    codes = np.full((H, W, 3), 120, np.uint8)
    codes[8:16, 8:16] = 255  # a clipped highlight; JPEG decodes it to about 250-255
    path = tmp_path / "hl.jpg"
    Image.fromarray(codes).save(path, quality=90)
    img = sio.read_image(path)
    assert img.saturated[9:15, 9:15].all()
    assert not img.saturated[:4].any()


def test_exr_saturation_level_from_header_and_argument(tmp_path):
    values = RNG.random((H, W, 3), dtype=np.float32)
    path = write_exr_raw(tmp_path / "s.exr", {"RGB": values}, {"saturationLevel": 0.9})
    img = sio.read_image(path)
    np.testing.assert_array_equal(img.saturated, (values >= 0.9).any(axis=2))
    img = sio.read_image(path, saturation=0.5)
    np.testing.assert_array_equal(img.saturated, (values >= 0.5).any(axis=2))


# ----------------------------------------------------------------------------- bad input


def test_grey_images_rejected(tmp_path):
    grey = RNG.integers(0, 255, size=(H, W), dtype=np.uint8)
    Image.fromarray(grey).save(tmp_path / "g.png")
    Image.fromarray(grey).save(tmp_path / "g.jpg")
    tifffile.imwrite(tmp_path / "g.tif", grey, photometric="minisblack")
    write_exr_raw(tmp_path / "g.exr", {"Y": grey.astype(np.float32)})
    for name in ("g.png", "g.jpg", "g.tif", "g.exr"):
        with pytest.raises(InputError, match=rf"{name}: greyscale .*colour \(RGB\)") as err:
            sio.read_image(tmp_path / name)
        assert "\n" not in str(err.value)


def test_rgba_opaque_alpha_dropped_transparent_rejected(tmp_path):
    codes = codes8()
    rgba = np.concatenate([codes, np.full((H, W, 1), 255, np.uint8)], axis=2)
    Image.fromarray(rgba).save(tmp_path / "opaque.png")
    img = sio.read_image(tmp_path / "opaque.png", color="linear")
    np.testing.assert_allclose(img.pixels, codes / 255.0, rtol=1e-6)
    rgba[2, 3, 3] = 128
    Image.fromarray(rgba).save(tmp_path / "trans.png")
    with pytest.raises(InputError, match=r"trans\.png: RGBA image with 1 non-opaque pixels"):
        sio.read_image(tmp_path / "trans.png")
    alpha = np.ones((H, W), np.float32)
    alpha[0, 0] = 0.5
    rgb = RNG.random((H, W, 3), dtype=np.float32)
    chans = {c: rgb[..., i].copy() for i, c in enumerate("RGB")} | {"A": alpha}
    with pytest.raises(InputError, match=r"trans\.exr: RGBA image with 1 non-opaque"):
        sio.read_image(write_exr_raw(tmp_path / "trans.exr", chans))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_exr_nan_inf_rejected(tmp_path, bad):
    values = RNG.random((H, W, 3), dtype=np.float32)
    values[5, 7, 1] = bad
    path = write_exr_raw(tmp_path / "bad.exr", {"RGB": values})
    with pytest.raises(
        InputError, match=r"bad\.exr: 1 NaN or infinite samples \(first at row 5, column 7\)"
    ):
        sio.read_image(path)


def _truncate(path, fraction=0.5):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    return path


def test_truncated_files_rejected(tmp_path, capfd):
    codes = codes8(64, 64)
    png_with_chunks(tmp_path / "t.png", codes)
    Image.fromarray(codes).save(tmp_path / "t.jpg", quality=95)
    tifffile.imwrite(tmp_path / "t.tif", codes, photometric="rgb")
    write_exr_raw(
        tmp_path / "t.exr",
        {"RGB": RNG.random((64, 64, 3), dtype=np.float32)},
        {"compression": OpenEXR.NO_COMPRESSION},
    )
    capfd.readouterr()
    for name, kind in [
        ("t.png", "PNG"),
        ("t.jpg", "JPEG"),
        ("t.tif", "TIFF"),
        ("t.exr", "OpenEXR"),
    ]:
        _truncate(tmp_path / name, 0.6)
        with pytest.raises(
            InputError, match=rf"t\.{name[2:]}: truncated or corrupt {kind} file"
        ) as err:
            sio.read_image(tmp_path / name)
        assert "\n" not in str(err.value)
    # OpenEXR's C++ library prints its own complaints; none may leak onto stdout/stderr.
    out, errtext = capfd.readouterr()
    assert out == "" and errtext == ""


def test_unreadable_files_rejected(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "text.jpg").write_text("not an image")
    with pytest.raises(InputError, match=r"empty\.png: empty file"):
        sio.read_image(tmp_path / "empty.png")
    with pytest.raises(InputError, match=r"text\.jpg: not a PNG, TIFF, JPEG or OpenEXR image"):
        sio.read_image(tmp_path / "text.jpg")
    with pytest.raises(InputError, match=r"missing\.png: no such file"):
        sio.read_image(tmp_path / "missing.png")


def test_bad_color_argument(tmp_path):
    path = png_with_chunks(tmp_path / "a.png", codes8())
    for bad in ("rec709", -1.0, 0, "nan"):
        with pytest.raises(InputError, match=r"color="):
            sio.read_image(path, color=bad)


# ----------------------------------------------------------------------------- folders, stacks


def test_list_frames_natural_order_skips_hidden_and_non_images(tmp_path):
    for name in ["f10.png", "f2.png", "F1.PNG", ".hidden.png", "notes.txt", "frames.csv"]:
        (tmp_path / name).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    assert [p.name for p in sio.list_frames(tmp_path)] == ["F1.PNG", "f2.png", "f10.png"]
    frames = tmp_path / "frames"
    frames.mkdir()
    for name in ["img_0010.exr", "img_0009.exr"]:
        (frames / name).write_bytes(b"x")
    assert [p.name for p in sio.list_frames(tmp_path)] == ["img_0009.exr", "img_0010.exr"]


def test_list_frames_empty_or_missing_folder(tmp_path):
    with pytest.raises(InputError, match=r"no image frames"):
        sio.list_frames(tmp_path)
    with pytest.raises(InputError, match=r"nope: no such folder"):
        sio.list_frames(tmp_path / "nope")


def test_read_stack_and_mixed_sizes(tmp_path):
    frames = [codes8() for _ in range(3)]
    for i, codes in enumerate(frames):
        png_with_chunks(tmp_path / f"frame{i + 1}.png", codes)
    stack = sio.read_stack(tmp_path, color="linear")
    assert stack.frames.shape == (3, H, W, 3) and stack.frames.flags.c_contiguous
    np.testing.assert_allclose(stack.frames, np.stack(frames) / 255.0, rtol=1e-6)
    assert stack.saturated.shape == (3, H, W) and [p.name for p in stack.paths] == [
        "frame1.png",
        "frame2.png",
        "frame3.png",
    ]
    png_with_chunks(tmp_path / "frame2.png", codes8(H + 2, W))
    with pytest.raises(
        InputError,
        match=rf"frame2\.png: frame size {W}x{H + 2} differs from frame1\.png's {W}x{H}",
    ):
        sio.read_stack(tmp_path)


# ----------------------------------------------------------------------------- writers


def test_write_exr_layouts_and_header(tmp_path):
    rgb = RNG.random((H, W, 3), dtype=np.float32)
    rgb[0, 0, 0] = np.nan  # unknown stays NaN
    sio.write_exr(
        tmp_path / "rgb.exr",
        rgb,
        header={
            "comment": "kd",
            "exposure": 1.5,
            "frames": 12,
            "sun": (0.1, 0.2, 0.97),
            "meta": {"a": 1},
        },
    )
    f = OpenEXR.File(str(tmp_path / "rgb.exr"), separate_channels=True)
    got = np.stack([f.channels()[c].pixels for c in "RGB"], axis=-1)
    np.testing.assert_array_equal(got, rgb)
    hdr = f.header()
    assert hdr["comment"] == "kd" and hdr["exposure"] == 1.5 and hdr["frames"] == 12
    np.testing.assert_allclose(hdr["sun"], (0.1, 0.2, 0.97))
    assert hdr["meta"] == '{"a": 1}'
    assert f.channels()["R"].pixels.dtype == np.float32

    conf = RNG.random((H, W), dtype=np.float32)
    sio.write_exr(tmp_path / "conf.exr", conf)
    arr, hdr = sio.read_exr(tmp_path / "conf.exr")
    np.testing.assert_array_equal(arr, conf)
    assert hdr["channels"] == ["Y"]

    flags = RNG.integers(0, 256, size=(H, W)).astype(np.uint8)
    sio.write_exr(tmp_path / "flags.exr", {"flags": flags, "angle": conf})
    arr, hdr = sio.read_exr(tmp_path / "flags.exr")
    assert hdr["channels"] == ["angle", "flags"]
    np.testing.assert_array_equal(arr[..., 1], flags)  # exact through a UINT channel

    sio.write_exr(tmp_path / "half.exr", rgb, half=True)
    f = OpenEXR.File(str(tmp_path / "half.exr"), separate_channels=True)
    assert f.channels()["G"].pixels.dtype == np.float16
    arr, _ = sio.read_exr(tmp_path / "half.exr")
    np.testing.assert_array_equal(arr[1:], rgb[1:].astype(np.float16).astype(np.float32))

    named = RNG.random((H, W, 2), dtype=np.float32)
    sio.write_exr(tmp_path / "uv.exr", named, channels=["u", "v"])
    arr, hdr = sio.read_exr(tmp_path / "uv.exr")
    np.testing.assert_array_equal(arr, named)


def test_write_exr_failure_leaves_nothing(tmp_path):
    with pytest.raises(TypeError, match="bad"):
        sio.write_exr(tmp_path / "x.exr", np.zeros((4, 4, 3), np.float32), header={"bad": object()})
    assert list(tmp_path.iterdir()) == []


def test_png_preview_exposure_nan_and_mask(tmp_path):
    image = np.full((H, W, 3), 0.5, np.float32)
    image[0, :4] = 100.0  # a few hot pixels (< 0.5% of the image) must not set the exposure
    image[2, 2] = np.nan
    mask = np.ones((H, W), bool)
    mask[-1] = False
    sio.write_png_preview(tmp_path / "p.png", image, mask=mask, percentile=99.0)
    codes = np.asarray(Image.open(tmp_path / "p.png"))
    assert codes.shape == (H, W, 3)
    # 0.5 is the 99th percentile, so it maps to white.
    assert (codes[5, 5] == 255).all()
    assert tuple(codes[2, 2]) == sio.NAN_PREVIEW_RGB
    assert (codes[-1] == 0).all()

    ramp = np.linspace(0, 1, W, dtype=np.float32)[None, :].repeat(H, axis=0)
    sio.write_png_preview(tmp_path / "r.png", ramp, white=1.0)
    codes = np.asarray(Image.open(tmp_path / "r.png"))
    # sRGB encoding of 0.5 is 0.7354 -> code 188 (IEC 61966-2-1).
    half = np.zeros((1, 1), np.float32) + 0.5
    sio.write_png_preview(tmp_path / "h.png", half, white=1.0)
    assert tuple(np.asarray(Image.open(tmp_path / "h.png"))[0, 0]) == (188, 188, 188)
    assert codes[0, 0, 0] == 0 and codes[0, -1, 0] == 255
    assert sio.read_image(tmp_path / "r.png").color_source == "PNG sRGB chunk"
    sio.write_png_preview(tmp_path / "lin.png", half, white=1.0, srgb=False)
    assert tuple(np.asarray(Image.open(tmp_path / "lin.png"))[0, 0]) == (128, 128, 128)
