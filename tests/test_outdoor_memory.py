"""The outdoor pipeline's out-of-memory path (issue 5's memory target): results spilled to disk.

With ``spill`` on, the diffuse component is separated row block by row block into a temporary
file, the later passes over it go block by block, and the sky-free frames go to disk once no
stage reads them; the result's stacks are memory maps. None of that may change a single bit:
every output is compared exactly (``array_equal``, NaN = NaN) with the in-memory path on small
synthetic scenes, with blocks of a few rows so that many block boundaries are crossed. The
memory saved itself is measured in bench/bench_outdoor.py (RSS is too noisy for a unit test).
"""

from __future__ import annotations

import numpy as np
import pytest
from solargonio import _spill, synth
from solargonio.errors import InputError
from solargonio.io import read_exr
from solargonio.outdoor import input_from_scene, run_outdoor

SIZE = (48, 64)
FRAMES = 16


def _scene(**kw):
    args = dict(
        latitude_deg=40.0,
        longitude_deg=0.0,
        date="2026-06-21",
        n_frames=FRAMES,
        size=SIZE,
        texture=True,
        multicolor=True,
        material="shiny",
        noise=0.005,
        seed=11,
    )
    args.update(kw)
    return synth.sun_path_scene(**args)


@pytest.fixture
def small_blocks(monkeypatch):
    # 5 rows of the 48-row stack per block: 10 blocks, so every block-wise pass crosses
    # block boundaries (the default block is 24 MB, the whole of these stacks).
    monkeypatch.setattr(_spill, "DEFAULT_BLOCK_BYTES", FRAMES * SIZE[1] * 3 * 4 * 5)


def _equal(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")


def _assert_same(mem, disk):
    for name in ("normals", "albedo", "confidence", "flags", "sky", "height", "mask", "fit_valid"):
        assert _equal(getattr(mem, name), getattr(disk, name)), name
    for name in ("diffuse", "frames_no_sky"):
        assert isinstance(getattr(disk, name), np.memmap), name
        assert isinstance(getattr(mem, name), np.ndarray), name
        assert not isinstance(getattr(mem, name), np.memmap), name
        assert _equal(getattr(mem, name), getattr(disk, name)), name
    for f in range(mem.diffuse.shape[0]):
        assert _equal(mem.specular_frame(f), disk.specular_frame(f)), f
    if mem.separation is None:
        assert disk.separation is None
    else:
        for name in ("kd", "confidence", "angle_deg", "residual", "flags", "valid_count"):
            assert _equal(getattr(mem.separation, name), getattr(disk.separation, name)), name
        assert mem.separation.noise_floor == disk.separation.noise_floor
    assert mem.report["statistics"] == disk.report["statistics"]
    assert disk.report["memory"]["spilled"] and not mem.report["memory"]["spilled"]


def test_spilled_run_is_bit_identical_with_separation_and_sky_refinement(tmp_path, small_blocks):
    scene = _scene()
    mem = run_outdoor(scene, spill=False)
    disk = run_outdoor(scene, spill=tmp_path)
    # The case that exercises every block-wise pass: highlights separated, the second sky
    # round subtracted from the spilled diffuse stack.
    assert mem.stage("highlights").status == "run"
    assert mem.stage("normals").stats["sky_refinement"] is not None
    _assert_same(mem, disk)
    # The spill files are anonymous: nothing is ever left in the folder.
    assert list(tmp_path.iterdir()) == []


def test_spilled_run_is_bit_identical_without_separation_and_partial_mask(tmp_path, small_blocks):
    # No highlights (the rendered specular taken out) and an object mask: the diffuse output is
    # the sky-free frames with NaN outside the mask, made frame by frame on disk.
    scene = _scene(material="lambertian", seed=6)
    inp = input_from_scene(scene)
    exposure = np.ones(len(inp.frames)) if scene.exposure is None else np.asarray(scene.exposure)
    inp.frames = (inp.frames - scene.specular * exposure[:, None, None, None]).astype(np.float32)
    frames = inp.frames.copy()
    mask = np.ones(SIZE, bool)
    mask[:, :6] = False
    mem = run_outdoor(inp, mask=mask, mesh="none", spill=False)
    assert np.array_equal(inp.frames, frames)  # the caller's arrays are never modified
    disk = run_outdoor(inp, mask=mask, mesh="none", spill=tmp_path)
    assert np.array_equal(inp.frames, frames)
    assert mem.separation is None
    _assert_same(mem, disk)
    assert np.isnan(disk.diffuse[:, :, :6]).all()


@pytest.mark.parametrize(
    "scene_kw, run_kw",
    [
        # Near a great circle: the equinox stage reads the frames after the normal fits.
        (dict(latitude_deg=0.0, date="2026-03-20", seed=3), {}),
        # The thesis method reads them too (its K_D^sun clusters).
        (dict(seed=14), dict(normals_method="both")),
    ],
    ids=["equinox-stage", "thesis-and-least-squares"],
)
def test_spilled_run_is_bit_identical_when_late_stages_read_the_frames(
    tmp_path, small_blocks, scene_kw, run_kw
):
    scene = _scene(**scene_kw)
    mem = run_outdoor(scene, mesh="none", spill=False, **run_kw)
    disk = run_outdoor(scene, mesh="none", spill=tmp_path, **run_kw)
    if "normals_method" in run_kw:
        assert _equal(mem.thesis_normals, disk.thesis_normals)
    else:
        assert mem.stage("albedo").status == "run"
    _assert_same(mem, disk)


def test_spilled_save_writes_the_same_files(tmp_path, small_blocks):
    scene = _scene(seed=12)
    mem = run_outdoor(scene, mesh="none", spill=False)
    disk = run_outdoor(scene, mesh="none", spill=True)
    a = mem.save(tmp_path / "mem", html=False)
    b = disk.save(tmp_path / "disk", html=False)
    names = sorted(p.relative_to(a) for p in a.rglob("*.exr"))
    assert names == sorted(p.relative_to(b) for p in b.rglob("*.exr"))
    assert any(str(n).startswith("specular/") for n in names)
    for n in names:
        assert _equal(read_exr(a / n)[0], read_exr(b / n)[0]), n
    # Frames written on one thread or several: the same files, report.html too.
    one = disk.save(tmp_path / "one", html=True, frame_threads=1)
    two = disk.save(tmp_path / "two", html=True, frame_threads=3)
    for n in names:
        assert _equal(read_exr(one / n)[0], read_exr(two / n)[0]), n
    assert (one / "report.html").stat().st_size > 0 and (two / "report.html").is_file()
    # Writing into the memory map is what save writes (the map is the file).
    disk.diffuse[0, 0, 0] = 7.0
    c = disk.save(tmp_path / "edited", html=False, per_frame=True)
    assert read_exr(c / "diffuse" / "0000.exr")[0][0, 0, 0] == 7.0


def test_auto_spill_keeps_small_stacks_in_memory():
    res = run_outdoor(_scene(seed=13), mesh="none")  # spill="auto": 1.7 MB is below the limit
    assert not isinstance(res.diffuse, np.memmap) and not res.report["memory"]["spilled"]


def test_spilled_stack_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    stack = rng.normal(size=(3, 7, 5, 3)).astype(np.float32)
    disk = _spill.SpilledStack(stack.shape, tmp_path)
    for r0, r1 in disk.row_blocks(block_bytes=3 * 5 * 3 * 4 * 2):  # 2 rows a block
        assert r1 - r0 <= 2
        disk.write_rows(r0, stack[:, r0:r1])
    assert np.array_equal(disk.array, stack)
    assert np.array_equal(disk.read_rows(2, 6), stack[:, 2:6])
    assert np.array_equal(disk.read_frame(-1), stack[2])
    disk.array[1, 3] = 0.5  # the map and the file are one
    assert (disk.read_frame(1)[3] == 0.5).all()
    assert disk.backs(disk.array) and not disk.backs(stack)
    with pytest.raises(ValueError, match="does not fit"):
        disk.write_rows(0, stack[:2, :2])
    with pytest.raises(IndexError):
        disk.read_frame(3)
    assert np.array_equal(disk.read_pixel(4, 2), stack[:, 4, 2])
    assert np.array_equal(disk[1], disk.read_all()[1])
    parked = _spill.SpilledArrays({"a": stack[0], "b": stack[1, :, :, 0] > 0}, tmp_path)
    assert parked.names == ["a", "b"]
    back = parked.restore()
    assert np.array_equal(back["a"], stack[0]) and back["b"].dtype == bool
    assert np.array_equal(back["b"], stack[1, :, :, 0] > 0)
    assert list(tmp_path.iterdir()) == []


def test_exr_writes_from_threads_share_the_output_capture(tmp_path, capfd):
    # write_exr silences OpenEXR by redirecting fds 1 and 2 process-wide; threads writing at
    # once must neither lose a file nor leave the redirection in place.
    from concurrent.futures import ThreadPoolExecutor

    from solargonio.io import write_exr

    rng = np.random.default_rng(1)
    images = [rng.random((64, 48, 3), dtype=np.float32) for _ in range(16)]
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda i: write_exr(tmp_path / f"{i}.exr", images[i]), range(16)))
    for i, img in enumerate(images):
        assert np.array_equal(read_exr(tmp_path / f"{i}.exr")[0], img)
    print("still on stdout")
    assert "still on stdout" in capfd.readouterr().out


def test_full_spill_disk_is_a_clear_error_before_any_work(tmp_path, monkeypatch):
    """A spill folder without room: InputError naming the folder (the CLI's exit code 2) at
    allocation, not an OSError (or SIGBUS through the map) in the middle of a stage, and no
    OUT written."""
    import errno
    import os

    def no_room(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", no_room, raising=False)
    with pytest.raises(InputError, match=f"spill folder {tmp_path}: no room for"):
        _spill.SpilledStack((2, 4, 4, 3), tmp_path)
    with pytest.raises(InputError, match="spill folder"):
        _spill.SpilledArrays({"a": np.ones((4, 4), np.float32)}, tmp_path)
    out = tmp_path / "out"
    with pytest.raises(InputError, match="spill folder"):
        run_outdoor(_scene(seed=13), out=out, spill=True, mesh="none", html=False)
    assert not out.exists()


def test_parked_frames_are_not_kept_in_memory(tmp_path, monkeypatch):
    """Frames parked on disk leave memory: while the normal stage's fit runs, no array the
    pipeline parked may still be alive (a reference held past its stage, e.g. in the level
    ground's argument tuple or a closure's defaults, kept a second stack-sized array resident
    when the frames came back: 1 MP peak 4.0x the stack instead of 2.8x, bench_outdoor)."""
    import gc
    import weakref

    from solargonio import outdoor

    scene = _scene(seed=12)
    parked = []
    from_array = outdoor.SpilledStack.from_array

    def recording(array, directory=None):
        if isinstance(array, np.ndarray) and array.ndim == 4:
            parked.append(weakref.ref(array))
        return from_array(array, directory)

    alive_during_fit = []
    call_fit = outdoor._call_fit

    def checking(*args, **kw):
        if parked:  # the normal stage's fit (the first fit runs before anything is parked)
            gc.collect()
            alive_during_fit.append(sum(ref() is not None for ref in parked))
        return call_fit(*args, **kw)

    monkeypatch.setattr(outdoor.SpilledStack, "from_array", staticmethod(recording))
    monkeypatch.setattr(outdoor, "_call_fit", checking)
    res = run_outdoor(scene, mesh="none", spill=tmp_path)
    # the case with the level ground's own sky choice (its argument tuple held the frames)
    assert res.stage("shadows").stats["level_ground"]["pixels"] > 0
    assert parked and alive_during_fit, "the frames were never parked before a fit"
    assert alive_during_fit[0] == 0, f"{alive_during_fit[0]} parked stack(s) still in memory"
