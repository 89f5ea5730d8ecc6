"""Fault suite: bad and unusual inputs as a user meets them, on the synthetic scene (issue 13).

Every case asserts the exit status, that the message names the user's own file (never the
staging copy ``OUT/.glob3r-tmp-*`` or a renamed ``frame_00005.png``) and only options that
exist, that the inputs are byte-identical afterwards (hashes), and that OUT holds either the
previous result or the new one, never a mix. The real pipeline runs on small renders of
``glob3r_ns.synthetic`` (a few seconds each); a run whose reconstruction is not the point reuses
the real result of the same images (``memo``) or a stand-in (``tests.test_process_data``).
Exit codes are README's "Exit codes".
"""

from __future__ import annotations

import dataclasses
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from glob3r_ns.scripts import cli
from glob3r_ns.scripts.process_data import ProcessGlob3r, _run
from glob3r_ns.scripts.reconstruct import Reconstruct

from glob3r_ns import output_dir as od
from glob3r_ns.pipeline import PipelineConfig
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from tests.test_process_data import _fake_reconstruct
from tests.test_process_data import _snapshot as _hashes

SMALL = {"width": 240, "height": 180, "supersample": 1}


# ----------------------------------------------------------------------------- helpers




def _render(folder: Path, names: list[str] | None = None, **cfg) -> Path:
    """Write a synthetic scene's images into ``folder`` (renamed to ``names`` if given)."""
    scene = render_scene(SyntheticConfig(**{**SMALL, **cfg}))
    tmp = folder.parent / (folder.name + "_render")
    images = write_scene(scene, tmp)
    folder.mkdir(parents=True, exist_ok=True)
    for k, p in enumerate(sorted(images.iterdir())):
        shutil.move(str(p), folder / (names[k] if names else p.name))
    shutil.rmtree(tmp)
    return folder


def _assert_consistent(out: Path) -> None:
    """OUT is one complete result or none: every frame of transforms.json exists, every file of
    the manifest exists, and no staging folder or lock is left behind."""
    assert not list(out.glob(od.STAGING_PREFIX + "*")), "staging folder left behind"
    assert not (out / od.LOCK_NAME).exists(), "lock left behind"
    if not (out / "transforms.json").exists():
        return
    meta = json.loads((out / "transforms.json").read_text())
    for frame in meta["frames"]:
        assert (out / frame["file_path"]).is_file(), frame["file_path"]
    assert (out / meta["ply_file_path"]).is_file()
    for rel in od.read_manifest(out):
        assert (out / rel).exists(), f"manifest names {rel}, which is missing"


def _ns(out: Path, data: Path | None, **kw) -> ProcessGlob3r:
    return ProcessGlob3r(output_dir=out, data=data, gpu=False, num_downscales=1, **kw)


def _g(out: Path, images: Path, **kw) -> Reconstruct:
    return Reconstruct(output=out, images=images, **kw)


def _no_internal_names(text: str) -> None:
    assert od.STAGING_PREFIX not in text and "frame_0" not in text and "skip_corrupt" not in text, text
    assert "Traceback" not in text, text


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "200"}


CLI = [sys.executable, "-m", "glob3r_ns.scripts.cli"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """8 orbit views, named like a phone's photos (unordered names)."""
    root = tmp_path_factory.mktemp("scene")
    return _render(root / "photos", [f"IMG_{k}.png" for k in (3, 10, 7, 1, 22, 5, 14, 9)], num_images=8)


@pytest.fixture(scope="module")
def memo():
    """A stand-in for ``glob3r_ns.pipeline.reconstruct`` that runs the real pipeline once per
    distinct set of image contents and config, then returns that result (root set to the
    folder it is called with): reruns whose reconstruction is not under test cost nothing."""
    from glob3r_ns import pipeline

    real, cache = pipeline.reconstruct, {}

    def run(image_dir, output_dir, config, progress=None):
        key = (tuple(sorted(_hashes(Path(image_dir)).values())), repr(config))
        if key not in cache:
            cache[key] = real(image_dir, None, config, progress)
        r = cache[key]
        return dataclasses.replace(r, images=dataclasses.replace(r.images, root=Path(image_dir)))

    run.cache = cache
    return run


@pytest.fixture(scope="module")
def baseline(scene, memo, tmp_path_factory):
    """A finished ``ns-process-data glob3r`` output of ``scene`` (real pipeline), to copy."""
    out = tmp_path_factory.mktemp("baseline") / "out"
    mp = pytest.MonkeyPatch()
    mp.setattr("glob3r_ns.pipeline.reconstruct", memo)
    try:
        assert _run(_ns(out, scene)) == 0
    finally:
        mp.undo()
    _assert_consistent(out)
    return out


def _previous(baseline: Path, tmp_path: Path) -> Path:
    out = tmp_path / "out"
    shutil.copytree(baseline, out, symlinks=True)
    return out


def _never_called(*args, **kw):
    raise AssertionError("the reconstruction ran although the input check should have failed")


# ----------------------------------------------------------------------------- input checks


def test_empty_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _never_called)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images")
    before = _hashes(empty)
    assert _run(_ns(tmp_path / "out", empty)) == 1
    assert _g(tmp_path / "out", empty).main() == 1
    err = capsys.readouterr().err
    assert err.count(f"{empty}") >= 2 and "holds no images" in err
    _no_internal_names(err)
    assert _hashes(empty) == before and not (tmp_path / "out").exists()


def test_one_image_names_the_users_file(tmp_path, capsys, scene):
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(scene / "IMG_7.png", one / "0004.png")
    before = _hashes(one)
    assert _run(_ns(tmp_path / "out", one)) == 1
    err = capsys.readouterr().err
    assert "0004.png" in err and str(one) in err
    _no_internal_names(err)
    assert _g(tmp_path / "out", one).main() == 1
    assert "0004.png" in capsys.readouterr().err
    assert _hashes(one) == before and not (tmp_path / "out").exists()


def test_corrupt_files_named_as_the_user_named_them(tmp_path, capsys, scene, baseline):
    data = tmp_path / "data"
    shutil.copytree(scene, data)
    _ok, buf = cv2.imencode(".jpg", cv2.imread(str(scene / "IMG_1.png")))
    (data / "0004.jpg").write_bytes(buf.tobytes()[: len(buf) // 3])  # truncated JPEG
    (data / "junk.png").write_bytes(b"\x89PNG not really" * 20)  # not an image at all
    out = _previous(baseline, tmp_path)
    before_in, before_out = _hashes(data), _hashes(out)
    assert _run(_ns(out, data)) == 1
    err = capsys.readouterr().err
    assert "junk.png" in err and "cannot be decoded" in err and "Remove or re-export" in err
    _no_internal_names(err)
    (data / "junk.png").unlink()
    before_in = _hashes(data)
    assert _run(_ns(out, data)) == 1
    err = capsys.readouterr().err
    assert "0004.jpg" in err and str(data) in err, err
    _no_internal_names(err)
    assert _hashes(data) == before_in and _hashes(out) == before_out


def test_duplicates_reported_as_duplicates(tmp_path, capsys, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _never_called)
    monkeypatch.setattr("glob3r_ns.scripts.reconstruct.reconstruct", _never_called)
    data = tmp_path / "data"
    shutil.copytree(scene, data)
    shutil.copy(data / "IMG_5.png", data / "IMG_5 copy.png")
    before = _hashes(data)
    assert _run(_ns(tmp_path / "out", data)) == 1
    assert _g(tmp_path / "out", data).main() == 1
    err = capsys.readouterr().err
    assert err.count("are duplicates (identical files)") == 2
    assert err.count("IMG_5 copy.png = IMG_5.png") == 2  # both files, in the folder's order
    assert _hashes(data) == before and not (tmp_path / "out").exists()


def test_textureless_images(tmp_path, capsys):
    data = tmp_path / "walls"
    data.mkdir()
    for k in range(6):  # flat grey, each a different grey (so not duplicates)
        cv2.imwrite(str(data / f"wall_{k}.png"), np.full((120, 160, 3), 60 + 20 * k, np.uint8))
    before = _hashes(data)
    assert _run(_ns(tmp_path / "out", data)) == 1
    err = capsys.readouterr().err
    assert str(data) in err and "textureless" in err
    _no_internal_names(err)
    assert _hashes(data) == before and not (tmp_path / "out").exists()


def test_num_frames_target_one_blames_the_option(tmp_path, capsys):
    video = tmp_path / "clip.mp4"
    _write_video(video, _render(tmp_path / "frames", num_images=6))
    assert _run(_ns(tmp_path / "out", video, num_frames_target=1)) == 1
    err = capsys.readouterr().err
    assert "--num-frames-target 1" in err and "at least 2 frames" in err
    assert not (tmp_path / "out").exists()


def _write_video(path: Path, frames: Path) -> None:
    files = sorted(frames.iterdir())
    h, w = cv2.imread(str(files[0])).shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()


def test_video(tmp_path, monkeypatch):
    """A video in, its frames out (the stand-in reconstruction: the frame handling is tested)."""
    video = tmp_path / "clip.mp4"
    frames = tmp_path / "frames"
    frames.mkdir()
    for k in range(8):
        cv2.imwrite(
            str(frames / f"{k:03d}.png"), np.random.default_rng(k).integers(0, 255, (64, 96, 3), np.uint8)
        )
    _write_video(video, frames)
    monkeypatch.setattr("tests.test_process_data.FULL_SIZE", (96, 64))
    monkeypatch.setattr("tests.test_export.FULL_SIZE", (96, 64))
    fake = _fake_reconstruct(tmp_path / "s")
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", fake)
    before = _hashes(tmp_path / "clip.mp4")
    out = tmp_path / "out"
    assert _run(_ns(out, video, num_frames_target=6)) == 0
    assert len(list((out / "images").iterdir())) == 6 and fake.calls[0].ordered == "yes"
    assert _hashes(video) == before
    _assert_consistent(out)


# ----------------------------------------------------------------------------- output folder


def test_output_folder_checked_before_any_work(tmp_path, capsys, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _never_called)
    monkeypatch.setattr("glob3r_ns.scripts.reconstruct.reconstruct", _never_called)
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    nested = tmp_path / "prev"
    (nested / "images").mkdir(parents=True)
    for p in list(scene.iterdir())[:4]:
        shutil.copy(p, nested / "images" / p.name)
    cases = [
        (a_file, scene, "is a file"),
        (scene, scene, "is the input folder"),
        (scene / "out", scene, "is inside the input folder"),
        (Path("/proc/glob3r_out"), scene, "cannot write"),
        (nested, nested / "images", "which this run replaces"),
    ]
    for out, data, expected in cases:
        before = {**_hashes(tmp_path), **_hashes(scene)}
        t0 = time.perf_counter()
        assert _run(_ns(out, data)) == 1, (out, expected)
        assert _g(out, data).main() == 1, (out, expected)
        assert time.perf_counter() - t0 < 10.0
        err = capsys.readouterr().err
        assert err.count(expected) == 2 and "--output-dir" in err and re.search(r"--output(?!-)", err), err
        assert str(out) in err
        _no_internal_names(err)
        assert {**_hashes(tmp_path), **_hashes(scene)} == before


def test_user_files_in_out_are_never_replaced(tmp_path, capsys, scene, baseline, memo, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", memo)
    out = _previous(baseline, tmp_path)
    (out / "images" / "mine.txt").write_text("my notes")
    before = _hashes(out)
    assert _run(_ns(out, scene)) == 1
    err = capsys.readouterr().err
    assert f"{out / 'images' / 'mine.txt'} was not written by glob3r" in err
    assert _hashes(out) == before
    (out / "images" / "mine.txt").unlink()
    (out / "images_16").mkdir()
    (out / "images_16" / "keep.png").write_bytes(b"user data")
    (out / "notes.txt").write_text("mine")
    assert _run(_ns(out, scene)) == 0
    assert (out / "images_16" / "keep.png").read_bytes() == b"user data"
    assert (out / "notes.txt").read_text() == "mine"
    _assert_consistent(out)


def test_outputs_follow_the_umask(baseline):
    if od.default_mode(False) != 0o644:
        pytest.skip("the test process's umask is not 022")
    for rel in ("transforms.json", "sparse_pc.ply", "sparse/0/cameras.bin", "images/frame_00001.png"):
        assert (baseline / rel).stat().st_mode & 0o777 == 0o644, rel
    for rel in ("images", "images_2", "sparse", "sparse/0"):
        assert (baseline / rel).stat().st_mode & 0o777 == 0o755, rel


def test_reconstruct_replaces_its_previous_images(tmp_path, monkeypatch):
    """`glob3r-ns reconstruct` twice into one OUT: the second run's images only (not 11 + 17)."""
    from tests.test_export import make_synthetic_scene

    for n, name in ((8, "a"), (6, "b")):
        make_synthetic_scene(tmp_path / name, num_images=n, seed=n)
    fake = _fake_reconstruct(tmp_path / "s")
    monkeypatch.setattr("glob3r_ns.scripts.reconstruct.reconstruct", fake)
    out = tmp_path / "out"
    assert _g(out, tmp_path / "a").main() == 0
    assert _g(out, tmp_path / "b").main() == 0
    assert len(list((out / "images").iterdir())) == 6
    _assert_consistent(out)


# ----------------------------------------------------------------------------- the process


# A test runner started in the background inherits an ignored SIGINT, and Python then installs
# no KeyboardInterrupt handler: the child puts Ctrl-C back, as a terminal would have it.
_WITH_CTRL_C = (
    "import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
    "sys.argv = sys.argv[1:]; runpy.run_module('glob3r_ns.scripts.cli', run_name='__main__')"
)


def _start(out: Path, data: Path) -> subprocess.Popen:
    args = ["ns-process-data", "glob3r", "--data", str(data), "--output-dir", str(out), "--no-gpu"]
    return subprocess.Popen(
        [sys.executable, "-c", _WITH_CTRL_C, "cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )


def _wait_for_staging(proc: subprocess.Popen, out: Path, timeout: float = 240.0) -> None:
    t0 = time.monotonic()
    while not list(out.glob(od.STAGING_PREFIX + "*")):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < timeout
        time.sleep(0.05)


def _visible(hashes: dict[str, str]) -> dict[str, str]:
    """Hashes without the lock, the manifest and staging folders (what a kill may leave)."""
    return {
        k: v
        for k, v in hashes.items()
        if not k.startswith((od.STAGING_PREFIX, od.LOCK_NAME, od.MANIFEST_NAME))
    }


def test_sigkill_at_random_points_then_rerun(tmp_path, scene, baseline, memo, monkeypatch):
    out = _previous(baseline, tmp_path)
    previous = _hashes(out)
    inputs = _hashes(scene)
    rng = random.Random(13)
    for _ in range(2):
        proc = _start(out, scene)
        _wait_for_staging(proc, out)
        time.sleep(rng.uniform(0.0, 3.0))
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
        assert _hashes(scene) == inputs
        now = _visible(_hashes(out))
        if now != _visible(previous) and (out / "transforms.json").exists():
            # not the previous result: then the complete new one
            meta = json.loads((out / "transforms.json").read_text())
            assert all((out / f["file_path"]).is_file() for f in meta["frames"])
            assert all((out / rel).exists() for rel in od.read_manifest(out))
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", memo)
    assert _run(_ns(out, scene)) == 0  # the stale lock and staging folder are taken over
    _assert_consistent(out)
    assert _hashes(scene) == inputs


@pytest.mark.parametrize(
    ("sig", "code", "word"), [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")]
)
def test_sigint_and_sigterm_are_one_line_and_clean(tmp_path, scene, baseline, sig, code, word):
    out = _previous(baseline, tmp_path)
    before, inputs = _hashes(out), _hashes(scene)
    proc = _start(out, scene)
    _wait_for_staging(proc, out)
    proc.send_signal(sig)
    _stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == code
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(word), stderr
    assert _hashes(out) == before and _hashes(scene) == inputs  # staging and lock removed


def test_a_second_run_into_a_locked_folder_refuses(tmp_path, capsys, scene, baseline, memo, monkeypatch):
    out = _previous(baseline, tmp_path)
    code = (
        "import sys, time; from glob3r_ns.output_dir import OutputSession\n"
        f"with OutputSession({str(out)!r}, '--output-dir', []):\n"
        "    print('locked', flush=True); time.sleep(600)"
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        before = _hashes(out)
        monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _never_called)
        assert _run(_ns(out, scene)) == 1
        err = capsys.readouterr().err
        assert f"in use by another glob3r run (pid {holder.pid}" in err and "--output-dir" in err
        assert _hashes(out) == before
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert (out / od.LOCK_NAME).exists()  # what a killed run leaves: taken over by the next one
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", memo)
    assert _run(_ns(out, scene)) == 0
    _assert_consistent(out)


# ----------------------------------------------------------------------------- scenes


def test_two_unrelated_scenes_mixed(tmp_path, capsys, memo, monkeypatch):
    """8 views of one scene and 4 of another: the 8 are registered, the 4 named as dropped."""
    data = _render(tmp_path / "mixed", [f"a{k}.png" for k in range(8)], num_images=8)
    other = _render(
        tmp_path / "other", [f"b{k}.png" for k in range(4)], num_images=4, seed=5, trajectory="random"
    )
    for p in other.iterdir():
        shutil.move(str(p), data / p.name)
    inputs = _hashes(data)
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", memo)
    out = tmp_path / "out"
    code = _run(_ns(out, data))
    text = capsys.readouterr()
    assert code == 0, text.err
    meta = json.loads((out / "transforms.json").read_text())
    registered = {renamed_to_original(data, f["file_path"]) for f in meta["frames"]}
    print("registered:", sorted(registered))
    assert registered == {f"a{k}.png" for k in range(8)}
    dropped = " ".join(line for line in text.out.splitlines() if "Not registered" in line)
    assert all(f"b{k}.png" in dropped for k in range(4)), text.out  # the user's names
    _no_internal_names(text.err)
    assert _hashes(data) == inputs
    _assert_consistent(out)


def renamed_to_original(data: Path, file_path: str) -> str:
    """The user's name of an OUT/images/frame_0000k file: the k-th image of ``data`` in natural
    order (the order ns-process-data glob3r copies in)."""
    from glob3r_ns.image_io import find_images

    return find_images(data)[int(Path(file_path).stem.split("_")[1]) - 1].name


def test_pure_rotation_warns_and_never_makes_up_a_baseline(tmp_path, capsys, memo, monkeypatch):
    data = _render(tmp_path / "pan", num_images=8, trajectory="rotation")
    truth = render_scene(SyntheticConfig(**SMALL, num_images=8, trajectory="rotation"))
    inputs = _hashes(data)
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", memo)
    out = tmp_path / "out"
    assert _run(_ns(out, data)) == 1
    err = capsys.readouterr().err
    assert "only rotated" in err and "--rotation-only" in err and str(data) in err
    _no_internal_names(err)
    assert not out.exists()
    assert _run(_ns(out, data, rotation_only=True)) == 0
    meta = json.loads((out / "transforms.json").read_text())
    centres = np.array([np.array(f["transform_matrix"])[:3, 3] for f in meta["frames"]])
    assert len(centres) == 8 and np.abs(centres).max() < 1e-9  # one centre, no baseline
    focal_true = truth.cameras.params[0, 0]
    assert abs(meta["fl_x"] - focal_true) / focal_true < 0.02
    assert _hashes(data) == inputs
    _assert_consistent(out)


def test_static_camera_is_an_error_with_or_without_rotation_only(tmp_path, capsys):
    """Seven frames of a camera that never moved (one render, sensor noise added to each copy):
    no pair has parallax or rotation, no point triangulates, and before the check the run
    reported 7 of 7 registered with 0 points, a mean reprojection error of nan and exit 0."""
    one = _render(tmp_path / "one", num_images=2)
    image = cv2.imread(str(min(one.iterdir())))
    data = tmp_path / "tripod"
    data.mkdir()
    rng = np.random.default_rng(0)
    for k in range(7):
        noisy = np.clip(image + rng.normal(0.0, 3.0, image.shape), 0, 255).astype(np.uint8)
        cv2.imwrite(str(data / f"frame_{k:03d}.png"), noisy)
    inputs = _hashes(data)
    for flags in ({}, {"rotation_only": True}):
        out = tmp_path / f"out{len(flags)}"
        assert _run(_g(out, data, depth=False, **flags)) == 1
        err = capsys.readouterr().err
        assert "no 3D point could be triangulated" in err and "barely moved" in err and str(data) in err, err
        _no_internal_names(err)
        assert not (out / "transforms.json").exists()
        if out.exists():
            _assert_consistent(out)
    assert _hashes(data) == inputs


def test_one_camera_per_image_with_exif_focals(tmp_path, capsys):
    """``--pipeline.no-shared-intrinsics`` on photos whose EXIF gives a focal: each image's camera
    starts at its file's EXIF focal. Before, the per-camera EXIF priors (one camera) were indexed
    by the new per-image cameras and the run died with an IndexError traceback."""
    from PIL import Image

    png = _render(tmp_path / "png", num_images=8)
    true_f = render_scene(SyntheticConfig(**SMALL, num_images=8)).cameras.params[0, 0]
    data = tmp_path / "photos"
    data.mkdir()
    for p in sorted(png.iterdir()):
        exif = Image.Exif()
        sub = exif.get_ifd(0x8769)
        sub[0x920A], sub[0xA20E], sub[0xA210] = 4.0, true_f / 4.0, 4  # 4 mm at true_f / 4 px per mm
        Image.open(p).convert("RGB").save(data / (p.stem + ".jpg"), exif=exif, quality=95)
    inputs = _hashes(data)
    out = tmp_path / "out"
    pipeline = PipelineConfig(shared_intrinsics=False, depth=False)
    code = _run(_g(out, data, depth=False, pipeline=pipeline))
    text = capsys.readouterr()
    assert code == 0, text.err
    assert "Traceback" not in text.err
    assert "8 cameras" in text.out and "start: EXIF for 8 of 8" in text.out and "hypothesis" not in text.out, text.out
    meta = json.loads((out / "transforms.json").read_text())
    focals = np.array([f.get("fl_x", meta.get("fl_x")) for f in meta["frames"]])
    assert len(focals) == 8 and np.all(np.abs(focals / true_f - 1) < 0.05), focals
    assert _hashes(data) == inputs


def test_dense_sequence_with_near_zero_baselines(tmp_path, capsys):
    """16 orbit frames 1 degree apart: before the estimators were made to fail softly
    (``two_view``), one of these pairs killed the run with OpenCV's "!model.empty()" assertion
    in cv2.findFundamentalMat. Now a degenerate pair is dropped and the run succeeds. (Random
    degenerate pairs fed to every estimator one by one: tests/test_two_view.py.)"""
    data = _render(tmp_path / "dense", num_images=16, arc_deg=15.0)
    inputs = _hashes(data)
    out = tmp_path / "out"
    code = _run(_g(out, data, depth=False))
    text = capsys.readouterr()
    assert code == 0, text.err
    assert "Traceback" not in text.err and "error" not in text.err.lower(), text.err
    meta = json.loads((out / "transforms.json").read_text())
    assert len(meta["frames"]) == 16
    assert _hashes(data) == inputs


# ----------------------------------------------------------------------------- order, registration


def test_order_decided_on_the_users_names(tmp_path, monkeypatch):
    from tests.test_export import make_synthetic_scene

    make_synthetic_scene(tmp_path / "set", num_images=8)  # img_000.png ... : a sequence
    unordered = tmp_path / "unordered"
    unordered.mkdir()
    for k, p in enumerate(sorted((tmp_path / "set").iterdir())):
        shutil.copy(p, unordered / f"view_{k}.png")  # unpadded counters: a set
    fake = _fake_reconstruct(tmp_path / "s")
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", fake)
    assert _run(_ns(tmp_path / "o1", unordered)) == 0
    assert _run(_ns(tmp_path / "o2", tmp_path / "set")) == 0
    assert [c.ordered for c in fake.calls] == ["no", "yes"]
    from glob3r_ns.pipeline import load_images

    assert load_images(unordered, PipelineConfig()).ordered is False  # glob3r-ns decides the same


def test_few_registered_is_exit_3_and_said(tmp_path, capsys, monkeypatch):
    from tests.test_export import make_synthetic_scene

    make_synthetic_scene(tmp_path / "in", num_images=8)
    fake = _fake_reconstruct(tmp_path / "s", unregistered=(0, 1, 2, 3, 4, 5))
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", fake)
    monkeypatch.setattr("glob3r_ns.scripts.reconstruct.reconstruct", fake)
    assert _run(_ns(tmp_path / "o1", tmp_path / "in")) == cli.EXIT_LOW_REGISTRATION
    assert _g(tmp_path / "o2", tmp_path / "in").main() == cli.EXIT_LOW_REGISTRATION
    err = capsys.readouterr().err
    assert err.count("registered 2 of 8 images, fewer than --min-registered-fraction 0.5") == 2
    assert (tmp_path / "o1" / "transforms.json").exists() and (tmp_path / "o2" / "transforms.json").exists()
    assert _g(tmp_path / "o3", tmp_path / "in", min_registered_fraction=0.2).main() == 0


def test_demo_pose_error_bound(capsys):
    good = SimpleNamespace(auc30=0.99, focal_error=0.01)
    bad = SimpleNamespace(auc30=0.5, focal_error=0.01)
    assert cli.demo_status(good, "demo") == 0
    assert cli.demo_status(bad, "demo") == cli.EXIT_DEMO_POSE_ERROR
    assert "AUC@30 0.500" in capsys.readouterr().err


# ----------------------------------------------------------------------------- glob3r-eval


def test_eval_poses_failures_are_clear(tmp_path, capsys, baseline):
    from glob3r_ns.scripts.evaluate import PosesCommand

    gt_dir = tmp_path / "gt"
    write_scene(render_scene(SyntheticConfig(**SMALL, num_images=4)), gt_dir)  # frame_0000x names
    gt = gt_dir / "transforms.json"
    gt.write_text(gt.read_text().replace("frame_", "shot_"))  # names the prediction does not have
    assert PosesCommand(prediction=tmp_path / "nope.json", ground_truth=gt).main() == 1
    assert "prediction not found" in capsys.readouterr().err
    assert PosesCommand(prediction=baseline, ground_truth=tmp_path / "gt.json").main() == 1
    assert "ground truth not found" in capsys.readouterr().err
    assert PosesCommand(prediction=baseline, ground_truth=gt).main() == 1  # IMG_* vs frame_*
    err = capsys.readouterr().err
    assert "no image name" in err and "shot_" in err and "frame_" in err
    cut = tmp_path / "cut.json"
    cut.write_text(gt.read_text()[:200])
    assert PosesCommand(prediction=cut, ground_truth=gt).main() == 1
    err = capsys.readouterr().err
    assert f"{cut} is not valid JSON" in err and "truncated" in err


def test_eval_compare_fails_when_a_method_failed(tmp_path, capsys, monkeypatch):
    from glob3r_ns.scripts.evaluate import CompareCommand

    from glob3r_ns.evaluation import compare
    from glob3r_ns.types import Poses

    images = _render(tmp_path / "images", num_images=4)

    def ours(image_dir, out_dir):
        n = 4
        poses = Poses(np.tile(np.eye(3), (n, 1, 1)), np.zeros((n, 3)), np.ones(n, bool))
        params = np.tile([200.0, 200.0, 120.0, 90.0, 0, 0, 0, 0], (n, 1))
        names = sorted(p.name for p in image_dir.iterdir())
        return compare.MethodOutput("glob3r", names, poses, params, np.tile([240, 180], (n, 1)), 1.0, {})

    def broken(image_dir, out_dir):
        raise RuntimeError("colmap crashed")

    registry = {"glob3r": ours, "colmap-incremental": broken, "colmap-global": broken}
    monkeypatch.setattr(compare, "default_registry", lambda: registry)
    cmd = CompareCommand(images=images, output_dir=tmp_path / "cmp", methods=("glob3r", "colmap-incremental"))
    assert cmd.main() == 1
    assert "colmap-incremental failed" in capsys.readouterr().err


# ----------------------------------------------------------------------------- fast path


def test_help_and_bad_arguments_answer_before_torch(tmp_path):
    """`glob3r-ns --help`, the subcommands' --help (the kept snapshot) and calls with a bad path,
    a misspelt nested option or a bad choice finish before torch is imported (issue 13 asks
    < 1.5 s on a 2-core CPU; the bound here is generous for a loaded machine)."""
    calls = [
        (["glob3r-ns", "--help"], 0, "reconstruct"),
        (
            ["glob3r-ns", "reconstruct", "--images", str(tmp_path / "nope"), "--output", str(tmp_path / "o")],
            1,
            "does not exist",
        ),
        (["glob3r-ns", "reconstruct", "--help"], 0, "--pipeline.window-size INT"),
        (["ns-process-data", "glob3r", "--help"], 0, "--output-dir PATH"),
        (["glob3r-ns", "reconstruct", "--imagez", "x"], 2, "unknown option --imagez"),
        (
            ["glob3r-ns", "reconstruct", "--pipeline.windw-size", "3"],
            2,
            "unknown option --pipeline.windw-size (did you mean --pipeline.window-size?)",
        ),
        (
            ["glob3r-ns", "reconstruct", "--pipeline.window_mode=loop", "--output", str(tmp_path / "o")],
            2,
            "--pipeline.window_mode 'loop' is not one of auto, sequential, exhaustive",
        ),
        (["ns-process-data", "glob3r", "--camera-model", "FISHEYE"], 2, "'FISHEYE' is not one of"),
        (
            [
                "ns-process-data",
                "glob3r",
                "--data",
                str(tmp_path / "nope"),
                "--output-dir",
                str(tmp_path / "o"),
            ],
            1,
            "does not exist",
        ),
    ]
    for args, code, expected in calls:
        t0 = time.perf_counter()
        r = subprocess.run([*CLI, *args], capture_output=True, text=True, env=_env(), timeout=60, check=False)
        seconds = time.perf_counter() - t0
        assert r.returncode == code, r.stderr
        assert expected in (r.stdout if code == 0 else r.stderr)
        assert seconds < 5.0, f"{args}: {seconds:.2f} s"
        assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_process_data_help_first_line(capsys):
    import tyro

    with pytest.raises(SystemExit):
        tyro.cli(ProcessGlob3r, args=["--help"])
    text = capsys.readouterr().out
    assert "Path to the data, either a video file" in text and "Path the data" not in text
