"""`glob3r-ns reconstruct` as a user runs it (subprocess)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pycolmap
import pytest

CLI = [sys.executable, "-m", "glob3r_ns.scripts.reconstruct", "reconstruct"]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=900, check=False)


@pytest.mark.slow
def test_demo_on_the_embedded_scene(tmp_path):
    out = tmp_path / "demo"
    res = _run("--output", str(out), "--synthetic.num-images", "8")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Pose error against the known cameras" in res.stdout
    assert "Registered 8 of 8 images" in res.stdout
    # the camera line: one camera, its focal (the demo's is 0.875 * 320 px) and where it came from
    found = re.search(r"1 camera \((\w+)\): focal ([0-9.]+) px \(original resolution; start:", res.stdout)
    assert found is not None, res.stdout
    # an orbit: the pairs do not determine the focal, the hypotheses give its start, then it is freed
    text = " ".join(res.stdout.split())
    assert "start: the best focal hypothesis (the image pairs do not determine it); then refined" in text, text
    assert abs(float(found.group(2)) / 280.0 - 1) < 0.02, found.group(0)
    assert "ns-train nerfacto --data" in res.stdout
    meta = json.loads((out / "transforms.json").read_text())
    assert len(meta["frames"]) == 8 and meta["ply_file_path"] == "sparse_pc.ply"
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 8


def test_missing_folder_is_a_clear_error(tmp_path):
    res = _run("--images", str(tmp_path / "nope"), "--output", str(tmp_path / "out"))
    assert res.returncode == 1
    assert "nope" in res.stdout + res.stderr
    assert not (tmp_path / "out" / "transforms.json").exists()


def test_help_lists_options():
    res = _run("--help")
    assert res.returncode == 0
    for opt in ("--images", "--output", "--pipeline.window-size", "--pipeline.intrinsics"):
        assert opt in res.stdout


@pytest.mark.parametrize("name", ["glob3r-ns-reconstruct.txt", "ns-process-data-glob3r.txt"])
def test_help_snapshot_is_current(name):
    """The --help text cli.py prints without torch is what tyro prints now (else regenerate it:
    `.venv/bin/python -m glob3r_ns.scripts.help_text`)."""
    from glob3r_ns.scripts import help_text

    kept = (help_text.HELP_DIR / name).read_text(encoding="utf-8")
    assert help_text.render(*help_text.COMMANDS[name]) == kept, (
        f"scripts/help/{name} is stale: run .venv/bin/python -m glob3r_ns.scripts.help_text"
    )


def test_closed_pipe_is_quiet():
    """`glob3r-ns ... | head -1`: a reader that goes away ends the command quietly, no
    BrokenPipeError traceback (1 MB of output: more than a pipe buffers, so the write must fail)."""
    code = (
        "import sys; from glob3r_ns.scripts.cli import run_guarded\n"
        "def main():\n"
        "    for _ in range(1000):\n"
        "        sys.stdout.write('x' * 1023 + '\\n')\n"
        "    return 0\n"
        "run_guarded(main)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, bufsize=0
    )
    assert proc.stdout.read(16) == b"x" * 16
    proc.stdout.close()
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0
    assert "Traceback" not in stderr and "BrokenPipe" not in stderr


def test_camera_line_says_when_the_distortion_was_held():
    """The summary's camera line: a focal refined with the distortion held (BIC, an undistorted
    camera) says so; with both freed, or for a model without distortion, it does not."""
    from types import SimpleNamespace

    import numpy as np
    from glob3r_ns.scripts.console import camera_summary

    from glob3r_ns.types import CameraModel, Cameras, Poses

    def line(freed, model=CameraModel.SIMPLE_RADIAL):
        cams = Cameras(np.array([[500.0, 500.0, 320, 240, 0.0, 0, 0, 0]]), np.array([[640, 480]]), model)
        poses = Poses(np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)), np.ones(3, bool))
        rec = SimpleNamespace(cameras=cams, camera_of_image=np.zeros(3, int), poses=poses)
        images = SimpleNamespace(scales=np.ones(3), camera_of_image=np.zeros(3, int), known_cameras=None, focal_priors=None)
        return camera_summary(
            SimpleNamespace(reconstruction=rec, images=images, focal_from_pairs=np.ones(1, bool), intrinsics_freed=freed)
        )

    assert "then refined, the distortion held: the data do not determine it" in line(("focal",))
    assert "distortion held" not in line(("focal", "distortion"))
    assert "distortion held" not in line(("focal",), CameraModel.SIMPLE_PINHOLE)
    assert "held: the data do not determine it" in line(()) and "distortion held" not in line(())
