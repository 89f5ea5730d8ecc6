"""End to end: synthetic scenes with known cameras, a real set, and bad input."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from glob3r_ns.evaluation.ground_truth import load_ground_truth
from glob3r_ns.evaluation.metrics import pose_metrics
from glob3r_ns.frontends.classical import ClassicalFrontendConfig
from glob3r_ns.image_io import ImageLoadError, load_image_set
from glob3r_ns.pipeline import PipelineConfig, ReconstructionError, reconstruct, run_pipeline
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    folder = tmp_path_factory.mktemp("orbit")
    scene = render_scene(SyntheticConfig(num_images=14, width=320, height=240, seed=3))
    write_scene(scene, folder)
    return folder, scene


def _score(result, gt_path):
    rec = result.reconstruction
    gt = load_ground_truth(gt_path)
    focal = rec.cameras.params[rec.camera_of_image, 0] / result.images.scales
    return pose_metrics(rec.names, rec.poses, gt, focal_pred=focal)


def test_synthetic_end_to_end_matches_truth(orbit, tmp_path):
    folder, _ = orbit
    out = tmp_path / "out"
    result = reconstruct(folder / "images", out, PipelineConfig())
    m = _score(result, folder / "transforms.json")
    assert m.num_registered == m.num_images == 14
    assert m.rra1 == 1.0 and m.rta1 >= 0.95, m
    assert m.auc5 > 0.85, m
    assert m.focal_error < 0.01, m
    assert m.ate_rmse_relative < 0.01, m
    assert result.mean_reprojection_error < 1.0
    # a correct model: its pairs agree with the averaged rotations, its tracks with the positions
    assert result.warnings == []
    assert result.diagnostics["rotation_outlier_fraction"] < 0.1, result.diagnostics
    assert result.diagnostics["observation_outlier_fraction"] < 0.1, result.diagnostics
    assert result.diagnostics["unconfirmed_view_fraction"] == 0.0, result.diagnostics
    assert (out / "transforms.json").is_file() and (out / "sparse_pc.ply").is_file()
    assert (out / "sparse" / "0" / "images.bin").is_file()
    assert set(result.timings) >= {
        "load images",
        "tracks",
        "rotation averaging",
        "global positioning",
        "bundle adjustment",
        "export",
    }
    # 14 ordered frames in windows of 20: no two frames are far enough apart for a loop, so no
    # global descriptors are computed (the frontend extracts the same features itself)
    assert "retrieval" not in result.timings and result.loops is None


def test_retrieval_runs_where_a_sequence_is_longer_than_the_loop_gap(orbit):
    folder, _ = orbit
    result = reconstruct(folder / "images", None, PipelineConfig(depth=False, window_size=6))
    assert "retrieval" in result.timings and result.loops is not None
    assert result.reconstruction.num_registered == 14


def test_long_sequence_solves_a_subset_and_registers_the_rest_from_its_tracks(orbit):
    """max_global_images below the frame count: the global stages run on that many frames (the
    keyframes among them) and every other frame is registered from its own track observations,
    as accurately as the frames of the global stages (exact synthetic scene)."""
    folder, _ = orbit
    config = PipelineConfig(depth=False, window_size=6, max_global_images=8)
    result = reconstruct(folder / "images", None, config)
    assert "frame registration" in result.timings and result.global_frames == 8
    m = _score(result, folder / "transforms.json")
    assert m.num_registered == 14 and result.dropped_images == [], result.warnings
    assert m.rra1 == 1.0 and m.auc5 > 0.85, m
    assert m.focal_error < 0.01, m
    rec = result.reconstruction
    # every frame holds its inlier observations of the refined points, with their errors
    counts = np.bincount(rec.tracks.image_ids, minlength=14)
    assert counts.min() >= 15, counts
    assert rec.reprojection_error.shape[0] == rec.tracks.num_observations
    assert not any("not registered" in w for w in result.warnings), result.warnings


def test_global_frames_hold_keyframes_and_loop_frames_and_spread_the_rest():
    from glob3r_ns.loops import LoopReport
    from glob3r_ns.pipeline import _global_frames
    from glob3r_ns.windows import plan_windows

    plan = plan_windows(100, True, "sequential", 20, 10, 80)
    loops = LoopReport(1, [(3, 90), (5, 91)], [(3, 90)])
    chosen = _global_frames(100, (0, 37, 64), loops, plan, 30)
    assert chosen.sum() == 30
    assert chosen[[0, 37, 64, 3, 90]].all()
    assert np.diff(np.flatnonzero(chosen)).max() <= 5  # 25 spread over 95: every 4th frame
    # loop frames beyond the bound: those in the most kept pairs first, never more than the bound
    many = LoopReport(1, [], [(3, 90), (5, 90), (7, 90), (8, 91)])
    chosen = _global_frames(100, tuple(range(0, 100, 4)), many, plan, 27)
    assert chosen.sum() == 27 and chosen[90] and chosen[[1, 3, 5, 7]].sum() == 1
    assert _global_frames(100, tuple(range(0, 100, 2)), many, plan, 27).sum() == 50  # keyframes all kept
    assert _global_frames(100, (0,), loops, plan, 100) is None
    assert _global_frames(100, (0,), loops, plan, None) is None
    exhaustive = plan_windows(100, False, "exhaustive", 20, 10, 200)
    assert _global_frames(100, (0,), None, exhaustive, 30) is None


def test_fine_observations_sharpen_the_focal(orbit):
    """SIFT on a copy at half the working resolution (as the default 512 px copy of a 1024 px
    image): the fine observations matched at working resolution for the final refinement give a
    smaller focal error on the exact synthetic camera (measured 0.30 % without, 0.11 % with them)
    and poses at least as accurate; every image stays registered."""
    folder, _ = orbit
    scores = {}
    for fine in (None, 1.5):
        frontend = ClassicalFrontendConfig(sift_max_side=160, fine_min_factor=fine)
        result = reconstruct(folder / "images", None, PipelineConfig(depth=False, frontend=frontend))
        scores[fine] = (
            _score(result, folder / "transforms.json"),
            result.reconstruction.tracks.num_observations,
        )
    (coarse, n_coarse), (fine, n_fine) = scores[None], scores[1.5]
    assert coarse.num_registered == fine.num_registered == 14
    assert n_fine > 2 * n_coarse, (n_coarse, n_fine)
    assert fine.focal_error < 0.6 * coarse.focal_error and fine.focal_error < 0.002, (coarse, fine)
    assert fine.auc5 >= coarse.auc5 - 0.005, (coarse, fine)


def test_inputs_never_modified(orbit, tmp_path):
    folder, _ = orbit
    before = {p: p.stat().st_mtime_ns for p in (folder / "images").iterdir()}
    reconstruct(folder / "images", tmp_path / "o", PipelineConfig())
    after = {p: p.stat().st_mtime_ns for p in (folder / "images").iterdir()}
    assert before == after


def test_duplicated_frames_register_at_the_same_pose(orbit, tmp_path):
    folder, _ = orbit
    dup = tmp_path / "dup"
    dup.mkdir()
    names = sorted(p.name for p in (folder / "images").iterdir())[:8]
    for n in names:
        (dup / n).write_bytes((folder / "images" / n).read_bytes())
    (dup / "zz_copy.png").write_bytes((folder / "images" / names[3]).read_bytes())
    result = reconstruct(dup, None, PipelineConfig())
    rec = result.reconstruction
    assert rec.num_registered == 9
    a, b = rec.names.index(names[3]), rec.names.index("zz_copy.png")
    c = rec.poses.centers
    extent = np.ptp(c[rec.poses.registered], axis=0).max()
    assert np.linalg.norm(c[a] - c[b]) < 0.02 * extent
    from glob3r_ns.geometry import rotation_angle_deg

    assert rotation_angle_deg(rec.poses.R[a] @ rec.poses.R[b].T) < 0.5


def test_non_overlapping_images_keep_largest_component(orbit, tmp_path):
    folder, _ = orbit
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for p in sorted((folder / "images").iterdir())[:8]:
        (mixed / p.name).write_bytes(p.read_bytes())
    rng = np.random.default_rng(0)
    for k in range(2):  # unrelated images: smooth random colour fields, nothing in common
        noise = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
        Image.fromarray(noise).resize((320, 240), Image.BICUBIC).save(mixed / f"unrelated_{k}.png")
    result = reconstruct(mixed, None, PipelineConfig())
    assert result.reconstruction.num_registered == 8
    assert set(result.dropped_images) == {"unrelated_0.png", "unrelated_1.png"}


def test_model_checks_warn_on_a_model_that_looks_wrong():
    from glob3r_ns.pipeline import _model_checks

    good = _model_checks(np.array([False] * 9 + [True]), np.ones(100, bool))
    assert good[1] == () and good[0]["rotation_outlier_fraction"] == pytest.approx(0.1)
    bad_rotations = _model_checks(np.array([False] * 6 + [True] * 4), np.ones(100, bool))
    assert len(bad_rotations[1]) == 1 and "40 % of the verified image pairs" in bad_rotations[1][0]
    bad_tracks = _model_checks(np.zeros(4, bool), np.arange(100) < 30)
    assert len(bad_tracks[1]) == 1 and "70 % of the track observations" in bad_tracks[1][0]
    one_group = _model_checks(np.zeros(4, bool), np.ones(100, bool), [40])
    assert one_group[1] == () and one_group[0]["unconfirmed_view_fraction"] == 0.0
    # nerf_synthetic_lego in sequential mode: a model whose agreeing pairs split it
    split = _model_checks(np.zeros(4, bool), np.ones(100, bool), [27, 9])
    assert len(split[1]) == 1 and "9 of 36 registered views form 1 group(s)" in split[1][0]
    assert split[0]["unconfirmed_view_fraction"] == pytest.approx(9 / 36)
    # single views outside the largest group are counted, not warned about (their pairs may be poor)
    singles = _model_checks(np.zeros(4, bool), np.ones(100, bool), [49, 1, 1])
    assert singles[1] == () and singles[0]["unconfirmed_view_fraction"] == pytest.approx(2 / 51)


@pytest.mark.parametrize("mode", ["auto", "exhaustive"])
def test_two_unrelated_scenes_register_the_larger_and_never_merge(tmp_path, mode):
    """Bad input: a capture that is two unrelated scenes (other layout and textures). The larger
    one registers, accurately; every image of the other is listed as not registered."""
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    scenes = {
        "a": render_scene(SyntheticConfig(num_images=8, width=320, height=240, seed=3)),
        "b": render_scene(SyntheticConfig(num_images=5, width=320, height=240, seed=11)),
    }
    for prefix, scene in scenes.items():
        for name, img in zip(scene.names, scene.images):
            Image.fromarray(img).save(mixed / f"{prefix}_{name}")
    result = reconstruct(mixed, None, PipelineConfig(window_mode=mode))
    rec = result.reconstruction
    assert set(result.dropped_images) == {f"b_{n}" for n in scenes["b"].names}
    assert rec.num_registered == 8
    # and it says so: the other scene is a group of its own, left out
    groups = [w for w in result.warnings if "share no verified image pair" in w]
    assert len(groups) == 1 and "(8 images registered)" in groups[0] and "5 images (b_" in groups[0], result.warnings
    a = scenes["a"]
    idx = [rec.names.index(f"a_{n}") for n in a.names]
    for p, q in [(0, 3), (1, 7), (2, 5)]:  # relative rotations of scene a against its truth
        R_est = rec.poses.R[idx[q]] @ rec.poses.R[idx[p]].T
        R_gt = a.poses.R[q] @ a.poses.R[p].T
        angle = np.degrees(np.arccos(np.clip((np.trace(R_est.T @ R_gt) - 1) / 2, -1, 1)))
        assert angle < 1.0


def test_textureless_images_fail_with_a_clear_message(tmp_path):
    for k in range(4):
        Image.fromarray(np.full((120, 160, 3), 128, np.uint8)).save(tmp_path / f"flat_{k}.png")
    with pytest.raises(ReconstructionError, match="textureless"):
        reconstruct(tmp_path, None, PipelineConfig())


def test_empty_folder_and_single_image(tmp_path):
    with pytest.raises(ImageLoadError):
        reconstruct(tmp_path, None, PipelineConfig())
    Image.fromarray(np.zeros((10, 10, 3), np.uint8)).save(tmp_path / "one.png")
    with pytest.raises(ImageLoadError):
        reconstruct(tmp_path, None, PipelineConfig())


def test_pure_rotation_gives_correct_rotations(tmp_path):
    """A pan from one centre: translation is undetermined, rotations must still be right."""
    scene = render_scene(SyntheticConfig(num_images=8, width=320, height=240, seed=5, trajectory="rotation"))
    write_scene(scene, tmp_path)
    result = reconstruct(tmp_path / "images", None, PipelineConfig())
    rec = result.reconstruction
    assert rec.num_registered == 8
    m = _score(result, tmp_path / "transforms.json")
    assert m.rra1 == 1.0 and m.focal_error < 0.01, m  # measured: every pair within 1 deg, focal 0.08 %


@pytest.mark.realdata
@pytest.mark.slow
def test_real_fountain_all_registered_and_accurate():
    folder = DATA / "strecha_fountain_p11_x4"
    if not folder.is_dir():
        pytest.skip(f"real data not found at {folder}")
    images = load_image_set(folder / "images", 1024)
    result = run_pipeline(images, PipelineConfig())
    m = _score(result, folder / "transforms.json")
    assert m.num_registered == m.num_images
    assert m.auc30 > 0.95, m
    assert m.rra1 > 0.9, m


def test_config_is_frozen_and_replaceable():
    cfg = PipelineConfig()
    cfg2 = replace(cfg, window_size=10)
    assert cfg.window_size == 20 and cfg2.window_size == 10
