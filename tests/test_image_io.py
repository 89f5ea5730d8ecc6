"""Tests of image loading: formats and modes, orientation, order, resizing, cameras, errors."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from glob3r_ns.image_io import (
    ImageLoadError,
    detect_ordered,
    exif_focal_px,
    find_images,
    load_image,
    load_image_set,
    natural_key,
)
from glob3r_ns.types import CameraModel, Cameras

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _rgb(h=24, w=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _save(path: Path, arr: np.ndarray, **kw) -> Path:
    Image.fromarray(arr).save(path, **kw)
    return path


# --------------------------------------------------------------------------------------------
# formats and modes


@pytest.mark.parametrize(
    "ext,kw,exact",
    [
        ("png", {}, True),
        ("tif", {}, True),
        ("tiff", {"compression": "tiff_lzw"}, True),
        ("bmp", {}, True),
        ("webp", {"lossless": True}, True),
        ("jpg", {"quality": 95}, False),
        ("JPEG", {"quality": 95, "format": "JPEG"}, False),
    ],
)
def test_rgb_formats(tmp_path, ext, kw, exact):
    arr = _rgb()
    if not exact:  # JPEG: smooth content so the lossy round trip stays close
        arr = np.repeat(np.linspace(0, 255, 32, dtype=np.uint8)[None, :, None], 24, 0).repeat(3, 2)
    p = _save(tmp_path / f"a.{ext}", arr, **kw)
    out = load_image(p)
    assert out.shape == (24, 32, 3) and out.dtype == np.uint8
    if exact:
        np.testing.assert_array_equal(out, arr)
    else:
        assert np.abs(out.astype(int) - arr).max() <= 6


def test_rgba_composited_over_background(tmp_path):
    rgba = np.zeros((4, 4, 4), np.uint8)
    rgba[..., :3] = [200, 100, 0]
    rgba[0, 0, 3], rgba[0, 1, 3], rgba[0, 2, 3] = 0, 255, 128
    p = _save(tmp_path / "a.png", rgba)
    white = load_image(p)
    np.testing.assert_array_equal(white[0, 0], [255, 255, 255])
    np.testing.assert_array_equal(white[0, 1], [200, 100, 0])
    a = 128 / 255
    np.testing.assert_array_equal(white[0, 2], np.round(np.array([200, 100, 0]) * a + 255 * (1 - a)))
    black = load_image(p, background=(0, 0, 0))
    np.testing.assert_array_equal(black[0, 0], [0, 0, 0])
    np.testing.assert_array_equal(black[0, 2], np.round(np.array([200, 100, 0]) * a))


def test_gray_and_gray_alpha(tmp_path):
    g = np.arange(64, dtype=np.uint8).reshape(8, 8) * 4
    out = load_image(_save(tmp_path / "g.png", g))
    assert out.shape == (8, 8, 3)
    np.testing.assert_array_equal(out, np.repeat(g[..., None], 3, 2))
    la = Image.fromarray(np.stack([g, np.zeros_like(g)], -1), mode="LA")
    la.save(tmp_path / "la.png")
    np.testing.assert_array_equal(load_image(tmp_path / "la.png"), 255)  # fully transparent -> white


@pytest.mark.parametrize("ext", ["png", "tif"])
def test_16bit_gray_scaled_to_8bit(tmp_path, ext):
    g16 = (np.arange(6, dtype=np.uint16) * 257 * 51).reshape(2, 3)  # 0, 51, ..., 255 after / 257
    p = _save(tmp_path / f"g16.{ext}", g16)
    assert Image.open(p).mode.startswith("I;16")
    out = load_image(p)
    np.testing.assert_array_equal(out[..., 0], (np.arange(6) * 51).reshape(2, 3))
    np.testing.assert_array_equal(out[..., 0], out[..., 2])


def test_16bit_rgb_png(tmp_path):
    cv2 = pytest.importorskip("cv2")
    rgb16 = (np.random.default_rng(1).integers(0, 256, (5, 6, 3)) * 257).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "c16.png"), rgb16[..., ::-1])  # cv2 writes BGR
    out = load_image(tmp_path / "c16.png")
    np.testing.assert_array_equal(out, rgb16 // 257)


def test_palette_with_and_without_transparency(tmp_path):
    arr = _rgb(8, 8)
    pal = Image.fromarray(arr).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    pal.save(tmp_path / "p.png")
    expected = np.asarray(pal.convert("RGB"))
    np.testing.assert_array_equal(load_image(tmp_path / "p.png"), expected)
    idx = np.asarray(pal)[0, 0]
    pal.save(tmp_path / "pt.png", transparency=int(idx))
    out = load_image(tmp_path / "pt.png")
    transparent = np.asarray(pal) == idx
    np.testing.assert_array_equal(out[transparent], 255)
    np.testing.assert_array_equal(out[~transparent], expected[~transparent])


def test_exif_orientation_applied(tmp_path):
    arr = np.zeros((20, 40, 3), np.uint8)  # stored landscape 40x20
    arr[:5, :5] = [255, 0, 0]  # red block in the stored top-left corner
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 CW to display"
    exif.get_ifd(0x8769)[0xA405] = 50  # FocalLengthIn35mmFilm
    _save(tmp_path / "r.jpg", arr, exif=exif, quality=95)
    _save(tmp_path / "s.jpg", arr, quality=95)
    out = load_image(tmp_path / "r.jpg")
    assert out.shape == (40, 20, 3)  # upright portrait
    assert out[:5, -5:, 0].mean() > 200 and out[:5, :5, 0].mean() < 60  # top-left went top-right
    s = load_image_set(tmp_path, max_size=None)
    assert s.names == ["r.jpg", "s.jpg"]
    np.testing.assert_array_equal(s.original_sizes, [[20, 40], [40, 20]])
    np.testing.assert_array_equal(s.camera_of_image, [0, 1])  # different upright sizes
    assert exif_focal_px(tmp_path / "r.jpg") == pytest.approx(50 / 36 * 40)
    assert exif_focal_px(tmp_path / "s.jpg") is None


# --------------------------------------------------------------------------------------------
# order


def test_natural_sort_and_find_images(tmp_path):
    for n in ["img10.png", "img2.png", "img1.png", "IMG3.png", "notes.txt", ".hidden.png", "img4.jpeg.bak"]:
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "img0.png").write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()  # a folder with an image-like name is not an image
    names = [p.name for p in find_images(tmp_path)]
    assert names == ["img1.png", "img2.png", "IMG3.png", "img10.png"]
    rec = [p.relative_to(tmp_path).as_posix() for p in find_images(tmp_path, recursive=True)]
    assert rec == ["img1.png", "img2.png", "IMG3.png", "img10.png", "sub/img0.png"]
    assert sorted(["a/x10", "a/x9", "b/x1"], key=natural_key) == ["a/x9", "a/x10", "b/x1"]


@pytest.mark.parametrize(
    "names,ordered",
    [
        ([f"frame_{i:05d}.png" for i in range(1, 12)], True),
        ([f"{i:06d}.jpg" for i in range(100, 130, 3)], True),  # subsampled video keeps its order
        ([f"{i:02d}.png" for i in range(25)], True),
        (["1341847980.722988.png", "1341847981.726650.png", "1341847982.730674.png"], True),
        ([f"r_{i}.png" for i in range(0, 100, 2)], False),  # nerf_synthetic: unordered views
        ([f"img{i}.jpg" for i in range(1, 12)], False),
        (["02928139_3448003521.jpg", "03903474_1471484089.jpg", "10265353_3838484249.jpg"], False),
        # TUM's associated frames: a zero-padded index and a timestamp, both increasing
        ([f"{i:04d}_{1305031229.528748 + 0.1 * i:.6f}.jpg" for i in range(12)], True),
        (["0000_1305031229.528748.jpg", "0001_1305031229.628753.jpg", "0002_1305031229.600000.jpg"], False),
        (["cam0_0001.png", "cam0_0002.png", "cam1_0001.png"], False),  # two cameras' frames
        (["scan_a_0001_b.png", "scan_a_0002_b.png"], True),
        (["IMG_1_2.png", "IMG_2_5.png", "IMG_3_9.png"], False),  # no counter: unpadded numbers
        (["a_001.png", "b_002.png"], False),
        (["0001.png", "0002.jpg"], False),
        (["left.png", "right.png"], False),
        (["x.png"], False),
    ],
)
def test_detect_ordered(names, ordered):
    guess = detect_ordered(names)
    assert guess.ordered is ordered
    assert guess.reason


def test_ordered_override_and_auto(tmp_path):
    for i in range(3):
        _save(tmp_path / f"frame_{i:03d}.png", _rgb(seed=i))
    assert load_image_set(tmp_path).ordered
    assert not load_image_set(tmp_path, ordered=False).ordered


# --------------------------------------------------------------------------------------------
# resizing, scales, cameras


def test_resize_keeps_aspect_and_scales(tmp_path):
    _save(tmp_path / "a.png", _rgb(100, 200, 0))
    _save(tmp_path / "b.png", _rgb(30, 40, 1))  # already small: never upscaled
    s = load_image_set(tmp_path, max_size=50)
    assert s.images[0].shape == (25, 50, 3) and s.size(0) == (50, 25)
    assert s.images[1].shape == (30, 40, 3)
    np.testing.assert_allclose(s.scales, [0.25, 1.0])
    np.testing.assert_array_equal(s.original_sizes, [[200, 100], [40, 30]])
    np.testing.assert_array_equal(s.camera_of_image, [0, 1])
    full = load_image_set(tmp_path, max_size=None)
    assert full.images[0].shape == (100, 200, 3)


def test_resize_uses_area_averaging(tmp_path):
    board = np.zeros((64, 64, 3), np.uint8)
    board[::2, ::2] = board[1::2, 1::2] = 255  # 1-pixel checkerboard
    _save(tmp_path / "a.png", board)
    _save(tmp_path / "b.png", board)
    out = load_image_set(tmp_path, max_size=16).images[0]
    assert out.shape == (16, 16, 3)
    assert np.abs(out.astype(int) - 127.5).max() <= 1  # averaged, not sampled


def test_known_intrinsics_scaled_to_working_resolution(tmp_path):
    for i in range(2):
        _save(tmp_path / f"{i:02d}.png", _rgb(100, 200, i))
    s = load_image_set(tmp_path, max_size=100, known_intrinsics=[150.0, 100.0, 50.0])
    np.testing.assert_allclose(s.known_cameras.params, [[75.0, 75.0, 50.0, 25.0, 0, 0, 0, 0]])
    np.testing.assert_array_equal(s.known_cameras.sizes, [[100, 50]])
    assert s.known_cameras.model is CameraModel.SIMPLE_PINHOLE
    s8 = load_image_set(tmp_path, max_size=100, known_intrinsics=[150, 160, 100, 50, 0.1, 0.01, 0.001, 0.002])
    np.testing.assert_allclose(s8.known_cameras.params[0], [75, 80, 50, 25, 0.1, 0.01, 0.001, 0.002])
    assert s8.known_cameras.model is CameraModel.OPENCV
    cams = Cameras(
        np.array([[150.0, 150, 100, 50, -0.1, 0, 0, 0]]), np.array([[200, 100]]), CameraModel.RADIAL
    )
    sc = load_image_set(tmp_path, max_size=100, known_intrinsics=cams)
    assert sc.known_cameras.model is CameraModel.RADIAL
    np.testing.assert_allclose(sc.known_cameras.params[0], [75, 75, 50, 25, -0.1, 0, 0, 0])
    assert load_image_set(tmp_path).known_cameras is None


def test_known_intrinsics_errors(tmp_path):
    _save(tmp_path / "a.png", _rgb(100, 200, 0))
    _save(tmp_path / "b.png", _rgb(100, 200, 1))
    wrong = Cameras(np.array([[150.0, 150, 100, 50, 0, 0, 0, 0]]), np.array([[640, 480]]))
    with pytest.raises(ImageLoadError, match=r"no camera of size \(200, 100\).*a\.png"):
        load_image_set(tmp_path, known_intrinsics=wrong)
    with pytest.raises(ImageLoadError, match="3 .*4 .*8"):
        load_image_set(tmp_path, known_intrinsics=[1.0, 2.0])
    _save(tmp_path / "c.png", _rgb(50, 60, 2))
    with pytest.raises(ImageLoadError, match="2 sizes"):
        load_image_set(tmp_path, known_intrinsics=[150.0, 100.0, 50.0])


# --------------------------------------------------------------------------------------------
# errors and input safety


def test_missing_folder_and_file_instead_of_folder(tmp_path):
    with pytest.raises(ImageLoadError, match="does not exist"):
        load_image_set(tmp_path / "nope")
    f = _save(tmp_path / "a.png", _rgb())
    with pytest.raises(ImageLoadError, match="is a file, not a folder"):
        load_image_set(f)


def test_empty_folder_lists_extensions_and_subfolders(tmp_path):
    (tmp_path / "readme.txt").write_text("no images here")
    with pytest.raises(ImageLoadError, match=r"No images in .*\.jpg.*\.png.*\.webp") as e:
        load_image_set(tmp_path)
    assert "Subfolders" not in str(e.value)
    (tmp_path / "train").mkdir()
    for i in range(2):
        _save(tmp_path / "train" / f"r_{i}.png", _rgb(seed=i))
    with pytest.raises(ImageLoadError, match=r"train/ \(2\)"):
        load_image_set(tmp_path)
    s = load_image_set(tmp_path, recursive=True)
    assert s.names == ["train/r_0.png", "train/r_1.png"]


def test_images_in_subfolders_beside_the_folders_own_are_named_as_not_read(tmp_path, caplog):
    """A folder with images of its own and more in a subfolder: its own are read, and a warning
    says which subfolders hold images that are not."""
    for i in range(2):
        _save(tmp_path / f"top_{i}.png", _rgb(seed=i))
        (tmp_path / "cam 1").mkdir(exist_ok=True)
        _save(tmp_path / "cam 1" / f"sub_{i}.png", _rgb(seed=5 + i))
    with caplog.at_level("WARNING", logger="glob3r_ns.image_io"):
        s = load_image_set(tmp_path)
    assert s.names == ["top_0.png", "top_1.png"]
    assert any("not read" in r.getMessage() and "cam 1/ (2)" in r.getMessage() for r in caplog.records), caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="glob3r_ns.image_io"):
        s = load_image_set(tmp_path, recursive=True)
    assert len(s.names) == 4 and not any("not read" in r.getMessage() for r in caplog.records)


def test_corrupt_files_are_all_named(tmp_path):
    for i in range(3):
        _save(tmp_path / f"good{i}.png", _rgb(seed=i))
    (tmp_path / "bad1.jpg").write_bytes(b"not a jpeg at all")
    (tmp_path / "bad2.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(ImageLoadError, match=r"2 of 5 files.*bad1\.jpg.*bad2\.png.*Remove or re-export"):
        load_image_set(tmp_path)


def test_skip_corrupt_warns_and_keeps_good(tmp_path, caplog):
    for i in range(2):
        _save(tmp_path / f"good{i}.png", _rgb(seed=i))
    (tmp_path / "bad.jpg").write_bytes(b"garbage")
    with caplog.at_level(logging.WARNING, logger="glob3r_ns.image_io"):
        s = load_image_set(tmp_path, skip_corrupt=True)
    assert s.names == ["good0.png", "good1.png"]
    assert any("bad.jpg" in r.getMessage() for r in caplog.records)
    (tmp_path / "good1.png").write_bytes(b"now broken")
    with pytest.raises(ImageLoadError, match=r"Only 1 of 3 .*bad\.jpg.*good1\.png.*at least 2"):
        load_image_set(tmp_path, skip_corrupt=True)


def test_single_image_is_an_error(tmp_path):
    _save(tmp_path / "only.png", _rgb())
    with pytest.raises(ImageLoadError, match=r"only\.png.*at least 2"):
        load_image_set(tmp_path)


def test_bad_max_size(tmp_path):
    with pytest.raises(ImageLoadError, match="max_size"):
        load_image_set(tmp_path, max_size=0)


def test_inputs_are_not_modified_and_outputs_read_only(tmp_path):
    paths = [_save(tmp_path / f"{i:02d}.png", _rgb(40, 60, i)) for i in range(2)]
    exif = Image.Exif()
    exif[0x0112] = 8
    paths.append(_save(tmp_path / "02.jpg", _rgb(40, 60, 2), exif=exif))
    before = [(p.read_bytes(), os.stat(p).st_mtime_ns) for p in paths]
    listing = sorted(os.listdir(tmp_path))
    s = load_image_set(tmp_path, max_size=30)
    assert [(p.read_bytes(), os.stat(p).st_mtime_ns) for p in paths] == before
    assert sorted(os.listdir(tmp_path)) == listing
    with pytest.raises(ValueError):
        s.images[0][0, 0, 0] = 1


@pytest.mark.realdata
@pytest.mark.skipif(not (DATA / "nerf_synthetic_lego" / "train").is_dir(), reason="../shared/data absent")
def test_real_nerf_synthetic_rgba():
    s = load_image_set(DATA / "nerf_synthetic_lego" / "train", max_size=100)
    assert len(s) == 40 and not s.ordered
    assert s.names[:3] == ["r_0.png", "r_2.png", "r_4.png"]
    assert s.images[0].shape == (100, 100, 3)
    np.testing.assert_array_equal(s.images[0][0, 0], [255, 255, 255])  # transparent -> white
    np.testing.assert_allclose(s.scales, 0.125)
    np.testing.assert_array_equal(s.camera_of_image, 0)


def _exif_focal(f_mm: float, px_per_mm: float) -> Image.Exif:
    """EXIF with FocalLength and FocalPlaneXResolution in pixels per mm (unit 4)."""
    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    sub[0x920A] = f_mm  # FocalLength (mm)
    sub[0xA20E] = px_per_mm  # FocalPlaneXResolution
    sub[0xA210] = 4  # FocalPlaneResolutionUnit: mm
    return exif


def test_cameras_split_by_exif_focal_and_kept_as_priors(tmp_path):
    """Same size, two zoom settings and one file without EXIF: three cameras; each EXIF focal is
    the camera's prior at working resolution (half size here)."""
    arr = np.full((40, 60, 3), 128, np.uint8)
    _save(tmp_path / "a.jpg", arr, exif=_exif_focal(4.0, 10.0), quality=95)  # 40 px
    _save(tmp_path / "b.jpg", arr, exif=_exif_focal(4.0, 10.0), quality=95)
    _save(tmp_path / "c.jpg", arr, exif=_exif_focal(8.0, 10.0), quality=95)  # 80 px: zoomed
    _save(tmp_path / "d.jpg", arr, quality=95)
    s = load_image_set(tmp_path, max_size=30)
    np.testing.assert_array_equal(s.camera_of_image, [0, 0, 1, 2])
    np.testing.assert_allclose(s.focal_priors[:2], [20.0, 40.0])
    assert np.isnan(s.focal_priors[2])
    assert load_image_set(tmp_path, max_size=None).focal_priors[0] == pytest.approx(40.0)
    for p in ("a.jpg", "b.jpg", "c.jpg"):
        (tmp_path / p).unlink()
    _save(tmp_path / "e.jpg", arr, quality=95)
    assert load_image_set(tmp_path).focal_priors is None  # no file has one
