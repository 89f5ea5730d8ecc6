"""The COLMAP anchors (incremental and global mapping) through pycolmap."""

from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.evaluation.colmap_baseline import list_images, run_colmap
from glob3r_ns.evaluation.ground_truth import load_ground_truth
from glob3r_ns.evaluation.metrics import pose_metrics
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def synthetic_scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("colmap_scene")
    scene = render_scene(SyntheticConfig(num_images=8, width=320, height=240, arc_deg=50.0, seed=3))
    image_dir = write_scene(scene, folder)
    return image_dir, load_ground_truth(folder / "transforms.json"), scene


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_run_colmap_recovers_synthetic_orbit(synthetic_scene, tmp_path, mapper):
    image_dir, gt, scene = synthetic_scene
    result = run_colmap(image_dir, tmp_path / "work", mapper=mapper, num_threads=1, max_num_features=1024)
    assert result.names == sorted(scene.names)
    assert result.poses.R.shape == (8, 3, 3) and result.camera_of_image.shape == (8,)
    assert result.num_registered == 8, f"{mapper}: only {result.num_registered}/8 registered"
    assert set(result.timings) == {"extraction", "matching", "mapping", "total"}
    assert result.timings["total"] == pytest.approx(
        result.timings["extraction"] + result.timings["matching"] + result.timings["mapping"]
    )
    assert result.model_dir is not None and (result.model_dir / "images.bin").exists()
    m = pose_metrics(result.names, result.poses, gt, focal_pred=result.focal)
    # rendered views with exact cameras (measured: all pair errors < 1 deg, AUC@30 0.997, focal 0.4 %)
    assert m.rra1 == 1.0 and m.rta5 == 1.0 and m.auc30 > 0.98, m
    assert m.ate_rmse_relative < 0.005 and m.focal_error < 0.02, m
    # the exported model is the same reconstruction
    model = load_ground_truth(result.model_dir)
    reg = [n for n, r in zip(result.names, result.poses.registered) if r]
    assert model.names == reg
    k = result.names.index(reg[0])
    np.testing.assert_allclose(model.poses.R[0], result.poses.R[k], atol=1e-9)


def test_run_colmap_rejects_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="mapper"):
        run_colmap(tmp_path, tmp_path / "w", mapper="sequential")
    with pytest.raises(FileNotFoundError):
        list_images(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no images"):
        list_images(tmp_path / "empty")


@pytest.mark.slow
@pytest.mark.realdata
def test_colmap_anchor_on_tum(tmp_path):
    """The README anchor: COLMAP incremental AUC@30 0.969 on tum_fr3_long_office (+-0.02)."""
    folder = DATA / "tum_fr3_long_office"
    if not folder.exists():
        pytest.skip(f"{folder} absent (shared data sets are not part of the repository)")
    gt = load_ground_truth(folder / "transforms.json")
    result = run_colmap(folder / "rgb", tmp_path, mapper="incremental")
    m = pose_metrics(result.names, result.poses, gt, focal_pred=result.focal)
    assert m.registration_rate == 1.0
    assert m.auc30 == pytest.approx(0.969, abs=0.02)
    assert m.focal_error < 0.05


def test_colmap_registry_entry_feeds_compare(synthetic_scene, tmp_path):
    """The compare registry's COLMAP entry: cameras per image at file resolution, scored as a method."""
    from glob3r_ns.evaluation.compare import compare_methods, run_colmap_method

    image_dir, gt, _ = synthetic_scene
    registry = {"colmap-global": run_colmap_method("global")}
    (result,) = compare_methods(image_dir, tmp_path, gt, ["colmap-global"], registry=registry)
    out = result.output
    assert (
        out.method == "colmap-global"
        and out.params.shape == (8, 8)
        and out.sizes.tolist() == [[320, 240]] * 8
    )
    assert out.seconds >= out.timings["total"] > 0
    assert result.metrics.registration_rate == 1.0 and result.metrics.focal_error < 0.02
    assert result.alignment is not None and result.alignment.rows.size == 8
