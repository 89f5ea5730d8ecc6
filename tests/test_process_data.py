"""`ns-process-data glob3r`: bad input, atomic outputs, video frames, the CLI in a subprocess.

Fast tests run the command in-process with the reconstruction replaced by an exact synthetic
one (``_fake_reconstruct``), so they test this command's own work (checks, copying, downscales,
staging and commit) and not the SfM. The slow tests run the real command in a subprocess.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import get_args

import cv2
import numpy as np
import pytest
from glob3r_ns.scripts.process_data import ProcessGlob3r, _run, commands, extract_video_frames

from glob3r_ns import output_dir as output_dir_module
from glob3r_ns.types import CameraModel, WindowPlan
from tests.test_export import FULL_SIZE, make_synthetic_scene

VENV_BIN = Path(sys.executable).parent


def _snapshot(root: Path) -> dict[str, str]:
    """Relative path -> content hash of every file under ``root`` (dirs as 'dir')."""
    if not root.exists():
        return {}
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = "dir" if p.is_dir() else hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def _fake_reconstruct(scratch: Path, unregistered=(), with_depth=False, fail: BaseException | None = None):
    """A stand-in for glob3r_ns.pipeline.reconstruct returning an exact synthetic reconstruction of
    the images it is given (which must be make_synthetic_scene's, copied by the command)."""
    from glob3r_ns.image_io import load_image_set
    from glob3r_ns.pipeline import PipelineResult

    calls = []

    def fake(image_dir, output_dir, config, progress=None):
        calls.append(config)
        if fail is not None:
            raise fail
        images = load_image_set(Path(image_dir), max_size=FULL_SIZE[0] // 2)
        recon, _ = make_synthetic_scene(
            scratch / f"run{len(calls)}",
            num_images=len(images),
            unregistered=unregistered,
            with_depth=with_depth,
        )
        recon = dataclasses.replace(recon, names=list(images.names))
        plan = WindowPlan(mode="sequential", windows=[], size=20, stride=10)
        return PipelineResult(recon, images, plan, {"fake sfm": 0.0}, 0.0, [])

    fake.calls = calls
    return fake


@pytest.fixture()
def scene(tmp_path):
    """make_synthetic_scene's images in tmp/in (8 random PNGs of FULL_SIZE)."""
    make_synthetic_scene(tmp_path / "in", num_images=8)
    return tmp_path / "in"


def _cmd(out: Path, **kw) -> ProcessGlob3r:
    return ProcessGlob3r(output_dir=out, gpu=False, **kw)


# ----------------------------------------------------------------------------- outputs


def test_pipeline_messages_name_options_this_command_has():
    """The pipeline's messages name glob3r-ns's options (``--pipeline.window-mode``); ns-process-data
    glob3r prints them as its own (``--window-mode``, ``ns_options``), and every one so named exists
    in both commands' --help (the committed snapshots, ``scripts/help``)."""
    import re

    from glob3r_ns.scripts.process_data import ns_options

    root = Path(__file__).resolve().parents[1]
    named = set()
    for source in (root / "glob3r_ns").rglob("*.py"):
        named |= set(re.findall(r"--pipeline\.([a-z0-9][a-z0-9.-]*[a-z0-9])", source.read_text()))
    assert "no-shared-intrinsics" in named and "window-mode" in named
    ours = (root / "scripts" / "help" / "glob3r-ns-reconstruct.txt").read_text()
    theirs = (root / "scripts" / "help" / "ns-process-data-glob3r.txt").read_text()
    for name in sorted(named):
        assert f"--pipeline.{name}" in ours, name
        assert ns_options(f"try --pipeline.{name} X") == f"try --{name} X"
        assert f"--{name}" in theirs, name


def test_outputs_like_ns_process_data_images(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s", with_depth=True))
    out = tmp_path / "out"
    assert _run(_cmd(out, data=scene, num_downscales=2)) == 0
    names = [f"frame_{k:05d}.png" for k in range(1, 9)]  # nerfstudio's renaming, 1-based
    assert sorted(p.name for p in (out / "images").iterdir()) == names
    for k, factor in ((1, 2), (2, 4)):
        sizes = {cv2.imread(str(p)).shape[:2] for p in (out / f"images_{factor}").iterdir()}
        assert sizes == {(FULL_SIZE[1] // factor, FULL_SIZE[0] // factor)}
        assert sorted(p.name for p in (out / f"depths_{factor}").iterdir()) == names
    meta = json.loads((out / "transforms.json").read_text())
    assert [f["file_path"] for f in meta["frames"]] == [f"images/{n}" for n in names]
    assert (meta["w"], meta["h"]) == FULL_SIZE
    assert meta["ply_file_path"] == "sparse_pc.ply" and "applied_transform" in meta
    assert all(f["depth_file_path"].startswith("depth/") for f in meta["frames"])
    for rel in ("sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "sparse_pc.ply"):
        assert (out / rel).is_file()
    # copies are byte-identical to the inputs
    src = sorted(scene.iterdir())
    for k, p in enumerate(src):
        assert (out / "images" / names[k]).read_bytes() == p.read_bytes()
    assert not list(out.glob(".glob3r-tmp-*"))


def test_images_in_subfolders_of_data_are_named_as_not_read(tmp_path, scene, monkeypatch, caplog):
    """The images are staged in OUT/images, where the loader cannot see --data's subfolders: the
    command itself names them (the user's folder, not the staging copy)."""
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s", with_depth=False))
    (scene / "more").mkdir()
    shutil.copy(next(iter(sorted(scene.glob("*.png")))), scene / "more" / "extra.png")
    with caplog.at_level("WARNING"):
        assert _run(_cmd(tmp_path / "out", data=scene)) == 0
    lines = [r.getMessage() for r in caplog.records if "not read" in r.getMessage()]
    assert len(lines) == 1 and str(scene) in lines[0] and "more/ (1)" in lines[0] and "only the 8" in lines[0], lines


def test_rerun_replaces_only_our_outputs(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s", with_depth=True))
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    (out / "colmap").mkdir()
    (out / "colmap" / "database.db").write_text("an ns-process-data images run")
    assert _run(_cmd(out, data=scene, num_downscales=3)) == 0
    assert (out / "images_8").is_dir() and (out / "depths_8").is_dir()
    first = (out / "transforms.json").read_text()

    monkeypatch.setattr(
        "glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s2", unregistered=(2,))
    )
    assert _run(_cmd(out, data=scene, num_downscales=1)) == 0
    assert not (out / "images_4").exists() and not (out / "images_8").exists()  # our stale downscales
    assert not (out / "depth").exists() and not (out / "depths_2").exists()  # no depth this time
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "colmap" / "database.db").read_text() == "an ns-process-data images run"
    assert (out / "transforms.json").read_text() != first
    assert len(json.loads((out / "transforms.json").read_text())["frames"]) == 7


def test_killed_during_reconstruction_keeps_previous_outputs(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s"))
    out = tmp_path / "out"
    assert _run(_cmd(out, data=scene, num_downscales=1)) == 0
    before = _snapshot(out)
    monkeypatch.setattr(
        "glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s", fail=KeyboardInterrupt())
    )
    with pytest.raises(KeyboardInterrupt):
        _run(_cmd(out, data=scene, num_downscales=1))
    assert _snapshot(out) == before  # staging removed, nothing of the previous run changed


def test_killed_during_commit_leaves_no_transforms_json(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s"))
    out = tmp_path / "out"
    assert _run(_cmd(out, data=scene, num_downscales=1)) == 0
    (out / "notes.txt").write_text("mine")
    real_replace = os.replace

    def dying_replace(src, dst):
        if Path(dst) == out / "sparse_pc.ply":
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(output_dir_module.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        _run(_cmd(out, data=scene, num_downscales=1))
    assert not (out / "transforms.json").exists()
    assert (out / "notes.txt").read_text() == "mine"
    monkeypatch.setattr(output_dir_module.os, "replace", real_replace)
    (out / ".glob3r-tmp-stale").mkdir()  # what a SIGKILL leaves behind
    assert _run(_cmd(out, data=scene, num_downscales=1)) == 0
    assert (out / "transforms.json").exists() and not list(out.glob(".glob3r-tmp-*"))


def test_skip_image_processing_reuses_output_images(tmp_path, scene, monkeypatch):
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", _fake_reconstruct(tmp_path / "s"))
    out = tmp_path / "out"
    assert _run(_cmd(out, data=scene, num_downscales=1)) == 0
    images_before = _snapshot(out / "images")
    assert _run(_cmd(out, data=out / "images", skip_image_processing=True)) == 0
    assert _snapshot(out / "images") == images_before and (out / "images_2").is_dir()
    # without --skip-image-processing the same input would be replaced: refused
    before = _snapshot(out)
    assert _run(_cmd(out, data=out / "images")) == 1
    assert _snapshot(out) == before


def test_pipeline_config_mapping():
    cmd = _cmd(Path("out"), matching_method="exhaustive", camera_type="perspective")
    cfg = cmd.pipeline_config("video")
    assert cfg.window_mode == "exhaustive" and cfg.camera_model == CameraModel.OPENCV and cfg.ordered == "yes"
    assert _cmd(Path("out"), camera_type="simple_pinhole").pipeline_config("images").camera_model == (
        CameraModel.SIMPLE_PINHOLE
    )

    def devices(c) -> list[str]:
        found = []
        for f in dataclasses.fields(c):
            v = getattr(c, f.name)
            found += [v] if f.name == "device" else devices(v) if dataclasses.is_dataclass(v) else []
        return found

    assert devices(cfg) and set(devices(cfg)) == {"cpu"}  # --no-gpu reaches every stage with a device


def test_commands_union_has_native_and_ours():
    names = {
        getattr(a, "name", None) for arg in get_args(commands()) for a in getattr(arg, "__metadata__", ())
    }
    assert {"images", "video", "glob3r"} <= names


# ----------------------------------------------------------------------------- video


def _write_video(path: Path, num_frames: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    assert writer.isOpened()
    for i in range(num_frames):
        frame = np.zeros((48, 64, 3), np.uint8)
        frame[:, : 2 * i + 1] = 255  # frame i is identifiable by its bar width
        writer.write(frame)
    writer.release()


def test_video_frames(tmp_path):
    video = tmp_path / "clip.mp4"
    _write_video(video, 30)
    out = tmp_path / "frames"
    out.mkdir()
    paths = extract_video_frames(video, out, num_frames_target=10)
    assert [p.name for p in paths] == [f"frame_{k:05d}.png" for k in range(1, 11)]
    widths = [int((cv2.imread(str(p))[24] > 128).any(axis=1).sum()) for p in paths]
    expected = 2 * np.round(np.linspace(0, 29, 10)).astype(int) + 1  # evenly spaced source frames
    assert np.all(np.abs(np.array(widths) - expected) <= 2)  # mp4v blurs the bar edge a little
    more = tmp_path / "all"
    more.mkdir()
    assert len(extract_video_frames(video, more, num_frames_target=300)) == 30


def test_video_input_runs_as_a_sequence(tmp_path, monkeypatch):
    video = tmp_path / "clip.mp4"
    _write_video(video, 12)
    fake = _fake_reconstruct(tmp_path / "s")
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", fake)
    monkeypatch.setattr("tests.test_process_data.FULL_SIZE", (64, 48))
    monkeypatch.setattr("tests.test_export.FULL_SIZE", (64, 48))
    out = tmp_path / "out"
    assert _run(_cmd(out, data=video, num_frames_target=6, num_downscales=1)) == 0
    assert len(list((out / "images").iterdir())) == 6
    assert fake.calls[0].ordered == "yes"


# ----------------------------------------------------------------------------- bad input


def _bad_cases(tmp_path: Path, scene: Path) -> dict[str, tuple[ProcessGlob3r, str]]:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"\x00not a video" * 100)
    return {
        "unknown path": (_cmd(tmp_path / "out", data=tmp_path / "nope"), "does not exist"),
        "no images": (_cmd(tmp_path / "out", data=empty), "holds no images"),
        "output inside input": (_cmd(scene / "out", data=scene), "inside the input folder"),
        "not writable": (_cmd(Path("/proc/glob3r_out"), data=scene), "cannot write"),
        "broken video": (_cmd(tmp_path / "out", data=broken), "could not decode"),
        "not a video": (_cmd(tmp_path / "out", data=scene / "img_000.png"), "not a video"),
        "skip with video": (_cmd(tmp_path / "out", data=broken, skip_image_processing=True), "not a video"),
    }


@pytest.mark.parametrize(
    "case",
    [
        "unknown path",
        "no images",
        "output inside input",
        "not writable",
        "broken video",
        "not a video",
        "skip with video",
    ],
)
def test_bad_input_one_line_error_nothing_touched(tmp_path, scene, capsys, monkeypatch, case):
    fake = _fake_reconstruct(tmp_path / "s")
    monkeypatch.setattr("glob3r_ns.pipeline.reconstruct", fake)
    cmd, expected = _bad_cases(tmp_path, scene)[case]
    before = _snapshot(tmp_path)
    assert _run(cmd) == 1
    text = capsys.readouterr().err.strip()
    assert expected in text and text.startswith("error:")
    assert len(text.splitlines()) == 1
    assert _snapshot(tmp_path) == before  # nothing created, nothing changed
    assert not fake.calls


def test_not_writable_without_root(tmp_path, scene, capsys, monkeypatch):
    monkeypatch.setattr(output_dir_module.os, "access", lambda path, mode: False)
    out = tmp_path / "locked" / "out"
    assert _run(_cmd(out, data=scene)) == 1
    assert "cannot write" in capsys.readouterr().err and not out.parent.exists()


# ----------------------------------------------------------------------------- subprocess


def _cli() -> list[str]:
    """The venv's ns-process-data when it is ours (entry points installed), else the module."""
    script = VENV_BIN / "ns-process-data"
    if script.exists() and "glob3r_ns" in script.read_text(errors="replace"):
        return [str(script)]
    return [sys.executable, "-m", "glob3r_ns.scripts.process_data"]


def _env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "COLUMNS": "200"}


@pytest.mark.slow
def test_installed_ns_process_data_has_glob3r():
    """The console script pip/uv installed is ours and still offers nerfstudio's subcommands."""
    script = VENV_BIN / "ns-process-data"
    assert "glob3r_ns" in script.read_text(errors="replace"), (
        f"{script} is not glob3r-ns's: reinstall glob3r-ns after nerfstudio (make setup does)"
    )
    top = subprocess.run(
        [str(script), "--help"], check=False, capture_output=True, text=True, env=_env(), timeout=300
    )
    assert top.returncode == 0
    for sub in ("images", "video", "polycam", "glob3r"):
        assert sub in top.stdout
    ours = subprocess.run(
        [str(script), "glob3r", "--help"],
        check=False,
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert ours.returncode == 0
    for option in (
        "--data",
        "--output-dir",
        "--num-downscales",
        "--matching-method",
        "--window-size",
        "--gpu",
    ):
        assert option in ours.stdout
    assert (VENV_BIN / "glob3r-process-data").exists()


@pytest.mark.slow
def test_cli_bad_input_exit_code(tmp_path):
    r = subprocess.run(
        [*_cli(), "glob3r", "--data", str(tmp_path / "nope"), "--output-dir", str(tmp_path / "out")],
        check=False,
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert r.returncode == 1
    assert "does not exist" in r.stderr and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_full_run_then_nerfacto_trains(tmp_path):
    """Full `ns-process-data glob3r` on a rendered synthetic scene in a subprocess; the COLMAP model
    agrees with transforms.json; nerfstudio's own parser + datamanager + nerfacto train on it."""
    import pycolmap
    from nerfstudio.configs.method_configs import method_configs

    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.export import camera_to_world_opengl
    from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
    from tests.test_dataparser import tiny_nerfacto, train_steps

    scene_dir = tmp_path / "scene"
    image_dir = write_scene(render_scene(SyntheticConfig(num_images=8, width=128, height=96)), scene_dir)
    out = tmp_path / "out"
    r = subprocess.run(
        [
            *_cli(),
            "glob3r",
            "--data",
            str(image_dir),
            "--output-dir",
            str(out),
            "--num-downscales",
            "1",
            "--no-gpu",
        ],
        check=False,
        capture_output=True,
        text=True,
        env=_env(),
        timeout=900,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "Registered" in r.stdout and "ns-train nerfacto --data" in r.stdout

    meta = json.loads((out / "transforms.json").read_text())
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == len(meta["frames"]) >= 6
    cam = rec.cameras[1]
    assert (cam.width, cam.height) == (meta["w"], meta["h"]) == (128, 96)
    assert cam.focal_length_x == pytest.approx(meta["fl_x"]) and cam.principal_point_x == pytest.approx(
        meta["cx"]
    )
    for frame in meta["frames"]:
        image = rec.images[frame["colmap_im_id"]]
        T = image.cam_from_world().matrix()
        np.testing.assert_allclose(
            camera_to_world_opengl(T[:, :3], T[:, 3]), frame["transform_matrix"], atol=1e-9
        )

    # the poses are right: relative rotations agree with the rendered cameras to a few degrees
    gt = load_ground_truth(scene_dir / "transforms.json")
    gt_R = {n: gt.poses.R[k] for k, n in enumerate(gt.names)}
    ours = {}
    for frame in meta["frames"]:
        T = rec.images[frame["colmap_im_id"]].cam_from_world().matrix()
        ours[int(Path(frame["file_path"]).stem.split("_")[1]) - 1] = T[:, :3]  # frame_00001 <- frame_00000
    src_names = sorted(gt.names)
    keys = sorted(ours)
    for a, b in itertools.pairwise(keys):
        rel_ours = ours[b] @ ours[a].T
        rel_gt = gt_R[src_names[b]] @ gt_R[src_names[a]].T
        angle = np.degrees(np.arccos(np.clip((np.trace(rel_ours.T @ rel_gt) - 1) / 2, -1, 1)))
        assert angle < 2.0

    # `ns-train nerfacto --data OUT`: nerfstudio's default parser and datamanager, a few CPU steps
    losses = train_steps(tiny_nerfacto(method_configs["nerfacto"], out), steps=3)
    assert all(np.isfinite(v) for step in losses for v in step.values())


@pytest.mark.slow
def test_demo_without_data_prints_pose_error(tmp_path, capsys):
    """`ns-process-data glob3r --output-dir OUT` alone: synthetic scene, pose error, next command."""
    from glob3r_ns.synthetic import SyntheticConfig

    cmd = _cmd(
        tmp_path / "demo", num_downscales=1, synthetic=SyntheticConfig(num_images=8, width=128, height=96)
    )
    metrics = cmd._demo()
    text = capsys.readouterr().out
    assert "Pose error against the known cameras" in text and "ns-train nerfacto --data" in text
    # an exact scene: every image registers; measured RRA@1 0.93, RRA@5 1.0, AUC@30 0.973 (margin for noise)
    assert metrics.num_registered == metrics.num_images == 8
    assert metrics.rra1 >= 0.85 and metrics.rra5 == 1.0 and metrics.auc30 > 0.95, metrics
    assert (tmp_path / "demo" / "transforms.json").exists()


def test_warnings_name_the_users_files():
    """Warnings of the pipeline name images by their staging copies' names; the summary maps them
    back to the user's names (and leaves other text alone)."""
    from glob3r_ns.scripts.process_data import user_names

    original = {"frame_00002.jpg": "IMG_7.jpg", "frame_00010.jpg": "0009.jpg"}
    text = "frame_00002.jpg unregistered after refinement; frame_00010.jpg too; frame_00003.jpg kept"
    assert user_names(text, original) == (
        "IMG_7.jpg unregistered after refinement; 0009.jpg too; frame_00003.jpg kept"
    )
    assert user_names(text, {}) == text
