"""compare / report / tnt with a fake method registry (no reconstruction, no NeRF)."""

from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.evaluation import tnt as tnt_module
from glob3r_ns.evaluation.compare import MethodOutput, compare_methods, load_method_output, save_method_output
from glob3r_ns.evaluation.ground_truth import load_ground_truth
from glob3r_ns.evaluation.report import pose_table, psnr_scene_table, write_report
from glob3r_ns.evaluation.tnt import find_scenes, run_tnt
from glob3r_ns.geometry import so3_exp
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from glob3r_ns.types import Poses


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("report_scene")
    s = render_scene(SyntheticConfig(num_images=10, width=64, height=48, supersample=1, seed=5))
    image_dir = write_scene(s, folder)
    return image_dir, load_ground_truth(folder / "transforms.json"), s


def _fake(scene, noise_deg: float, drop: int | None, seconds: float, name: str):
    """A registry entry returning the true cameras with rotation noise and one image dropped."""
    _, _, s = scene

    def run(image_dir: Path, work_dir: Path) -> MethodOutput:
        rng = np.random.default_rng(0)
        n = len(s.names)
        R = s.poses.R.copy()
        if noise_deg:
            axes = rng.standard_normal((n, 3))
            R = so3_exp(axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(noise_deg)) @ R
        c = s.poses.centers
        t = -np.einsum("nij,nj->ni", R, c)
        reg = np.ones(n, bool)
        if drop is not None:
            reg[drop] = False
        params = np.repeat(s.cameras.params, n, 0)
        params[:, :2] *= 1.1  # 10 % focal error
        return MethodOutput(
            name,
            list(s.names),
            Poses(R, t, reg),
            params,
            np.repeat(s.cameras.sizes, n, 0),
            seconds,
            {"total": seconds},
        )

    return run


def _registry(scene):
    return {
        "exact": _fake(scene, 0.0, None, 2.0, "exact"),
        "noisy": _fake(scene, 3.0, 4, 4.0, "noisy"),
        "broken": lambda image_dir, work_dir: (_ for _ in ()).throw(RuntimeError("boom")),
    }


def test_compare_and_report(scene, tmp_path):
    image_dir, gt, _ = scene
    results = compare_methods(
        image_dir, tmp_path, gt, ["exact", "noisy", "broken"], registry=_registry(scene)
    )
    assert [r.output.method for r in results] == ["exact", "noisy"]  # the failing method is left out
    exact, noisy = results
    assert exact.metrics.auc30 > 0.999 and exact.metrics.rra1 == 1.0
    assert exact.metrics.focal_error == pytest.approx(0.1)
    assert noisy.metrics.num_registered == 9 and noisy.metrics.rra1 < exact.metrics.rra1
    table = pose_table(results, reference="exact")
    lines = table.splitlines()
    assert len(lines) == 4 and "time / exact" in lines[0]
    assert lines[2].split("|")[-2].strip() == "1.00" and lines[3].split("|")[-2].strip() == "2.00"
    assert "9/10" in lines[3]
    path = write_report(tmp_path / "report", "synthetic", results, gt, reference="exact")
    text = path.read_text()
    assert "![trajectories](trajectories.png)" in text and "| exact |" in text
    for png in ("trajectories.png", "pair_errors.png"):
        data = (tmp_path / "report" / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    import json

    saved = json.loads((tmp_path / "report" / "results.json").read_text())
    assert saved["methods"]["noisy"]["pose_metrics"]["num_registered"] == 9


def test_method_output_round_trip(scene, tmp_path):
    out = _fake(scene, 1.0, 2, 3.5, "noisy")(scene[0], tmp_path)
    back = load_method_output(save_method_output(out, tmp_path / "cams.npz"))
    assert back.names == out.names and back.method == "noisy" and back.seconds == 3.5
    np.testing.assert_array_equal(back.poses.registered, out.poses.registered)
    np.testing.assert_allclose(back.poses.R, out.poses.R)
    np.testing.assert_allclose(back.params, out.params)


def test_psnr_scene_table_average_and_best():
    table = psnr_scene_table(
        {"Barn": {"a": 20.0, "b": 22.0}, "Truck": {"a": 18.0, "b": None}, "Family": {"a": 19.0, "b": 16.0}},
        ["a", "b"],
    )
    lines = table.splitlines()
    assert lines[2] == "| Barn | 20.00 | **22.00** |"
    assert lines[3] == "| Truck | 18.00 | - |"
    # the average covers the scenes both methods finished: (20 + 19) / 2 and (22 + 16) / 2
    assert lines[-1] == "| Avg. (2 of 3 scenes) | **19.50** | 19.00 |"


def test_find_scenes_layouts_and_order(tmp_path):
    for scene, sub in (("Truck", "images"), ("Barn", ""), ("my_scene", "rgb"), ("Auditorium", "frames_x")):
        d = tmp_path / scene / sub if sub else tmp_path / scene
        d.mkdir(parents=True)
        (d / "00001.jpg").write_bytes(b"")
    (tmp_path / "notes").mkdir()  # no images: not a scene
    found = find_scenes(tmp_path)
    assert list(found) == ["Auditorium", "Barn", "Truck", "my_scene"]  # paper order, then the rest
    assert found["Truck"] == tmp_path / "Truck" / "images" and found["Barn"] == tmp_path / "Barn"
    with pytest.raises(ValueError, match="not found"):
        find_scenes(tmp_path, ["Ballroom"])


def test_tnt_resumes_scene_by_scene(scene, tmp_path, monkeypatch):
    image_dir, _, _ = scene
    root = tmp_path / "tnt"
    for name in ("Barn", "Truck"):
        (root / name).mkdir(parents=True)
        (root / name / "images").symlink_to(image_dir)
    calls = []

    def fake_psnr(posed, output_dir, config, scene=None, progress=None):
        calls.append((scene, output_dir.parent.name))
        # a stand-in score: more registered images -> higher "PSNR"
        return type("R", (), {"psnr": 10.0 + posed.poses.registered.sum()})()

    monkeypatch.setattr(tnt_module, "run_psnr", fake_psnr)
    registry = _registry(scene)
    result = run_tnt(root, tmp_path / "out", ["exact", "noisy", "broken"], registry=registry)
    assert result.psnr["Barn"] == {"exact": 20.0, "noisy": 19.0, "broken": None}
    assert (tmp_path / "out" / "Barn" / "broken" / "failed.txt").read_text().startswith("RuntimeError: boom")
    assert "| Avg. (0 of 2 scenes) |" not in result.table  # no average over a column of failures
    assert (tmp_path / "out" / "tnt_psnr.md").exists() and len(calls) == 4
    # a re-run reuses the stored cameras: the methods are not called again
    calls.clear()
    never = {k: (lambda image_dir, work_dir: pytest.fail("re-ran a finished method")) for k in registry}
    again = run_tnt(root, tmp_path / "out", ["exact", "noisy", "broken"], registry=never)
    assert again.psnr == result.psnr and len(calls) == 4


def test_poses_command_writes_metrics(scene, tmp_path):
    import json

    from glob3r_ns.scripts.evaluate import PosesCommand

    transforms = scene[0].parent / "transforms.json"
    # the ground truth scored against itself, with one frame missing from the "prediction"
    meta = json.loads(transforms.read_text())
    meta["frames"] = meta["frames"][1:]
    (tmp_path / "pred").mkdir()
    (tmp_path / "pred" / "transforms.json").write_text(json.dumps(meta))
    out = tmp_path / "metrics.json"
    assert PosesCommand(prediction=tmp_path / "pred", ground_truth=transforms, json_out=out).main() == 0
    m = json.loads(out.read_text())
    assert m["num_registered"] == 9 and m["registration_rate"] == pytest.approx(0.9)
    assert m["rra1"] == pytest.approx(36 / 45) and m["focal_error"] == pytest.approx(0.0, abs=1e-9)


def test_psnr_command_tiny_keeps_explicit_flags():
    import dataclasses

    from glob3r_ns.scripts.evaluate import _with_tiny_defaults

    from glob3r_ns.evaluation.psnr import PsnrConfig

    assert _with_tiny_defaults(PsnrConfig()) == PsnrConfig.tiny()
    c = _with_tiny_defaults(dataclasses.replace(PsnrConfig(), iterations=200, num_nerf_samples_per_ray=16))
    assert (c.iterations, c.num_nerf_samples_per_ray) == (200, 16)
    assert c.num_rays_per_batch == PsnrConfig.tiny().num_rays_per_batch == 256
