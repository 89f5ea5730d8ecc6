"""Which intrinsics a capture determines, bounded distortion, and no silent wrong answers."""

from __future__ import annotations

import itertools
import logging
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from glob3r_ns.bundle_adjustment import BAConfig, bundle_adjust
from glob3r_ns.evaluation.ground_truth import load_ground_truth
from glob3r_ns.evaluation.metrics import pose_metrics
from glob3r_ns.geometry import rotation_angle_deg
from glob3r_ns.intrinsics import (
    IntrinsicsConfig,
    camera_problems,
    decision_sample,
    distortion_problem,
    focal_split,
    image_problems,
)
from glob3r_ns.pipeline import PipelineConfig, reconstruct
from glob3r_ns.refinement import RefineConfig, refine
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from glob3r_ns.types import CameraModel, Cameras, Tracks
from tests.test_bundle_adjustment import make_scene, perturb

torch.set_num_threads(1)


def _blank_images(n: int):
    """An ``ImageSet`` of n black 640x480 frames of one camera (for the pipeline's checks)."""
    from glob3r_ns.types import ImageSet

    return ImageSet(
        images=[np.zeros((480, 640, 3), np.uint8)] * n,
        names=[f"frame_{i}.png" for i in range(n)],
        root=Path("."),
        camera_of_image=np.zeros(n, np.int64),
        original_sizes=np.array([[640, 480]] * n),
        scales=np.ones(n),
        ordered=True,
    )


def _every_other_zoomed(zoom: float):
    """An exact 12-image orbit whose odd images are taken at ``zoom`` x the focal, 0.5 px noise:
    (scene, tracks)."""
    from glob3r_ns.geometry import project

    sc = make_scene(12, 40, noise_px=0.0, seed=2)
    tr = sc.tracks
    X = np.einsum("oij,oj->oi", sc.poses.R[tr.image_ids], sc.points[tr.point_ids]) + sc.poses.t[tr.image_ids]
    uv = np.zeros_like(tr.uv)
    for i in range(12):
        p = np.array(sc.cameras.params[0])
        p[:2] *= zoom if i % 2 else 1.0
        on = tr.image_ids == i
        uv[on] = project(X[on], p)
    uv += np.random.default_rng(3).normal(0.0, 0.5, uv.shape)
    return sc, Tracks(tr.image_ids, tr.point_ids, uv, tr.confidence, tr.num_points)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_bundle_adjustment_from_a_non_finite_cost_is_not_converged(bad):
    sc = make_scene(8, 30, noise_px=0.5, seed=4)
    poses, cameras, X = perturb(sc, seed=5)
    X = X.copy()
    X[3] = bad  # one point at NaN / infinity: the initial cost is not finite
    res = bundle_adjust(poses, cameras, sc.camera_of_image, X, sc.tracks, BAConfig())
    assert not res.converged
    assert not np.isfinite(res.initial_cost) and res.iterations == 0
    np.testing.assert_array_equal(res.poses.R, poses.R)  # nothing was changed
    # the same problem with finite points converges (the flag is not simply always False)
    X[3] = sc.points[3]
    assert bundle_adjust(poses, cameras, sc.camera_of_image, X, sc.tracks, BAConfig()).converged


def test_distortion_bound_keeps_the_projection_monotonic():
    size = np.array([1024, 309])
    # the runaway camera of kitti_short_straight (focal 836 px, k1 = 13.6)
    assert distortion_problem(np.array([836.0, 836.0, 512.0, 154.5, 13.6, 0, 0, 0]), size) is not None
    # barrel distortions that fold the projection before the corner (1 + 3 k1 r^2 < 0 first)
    for k1 in (-1.5, -0.2):
        folds = distortion_problem(np.array([600.0, 600.0, 512.0, 154.5, k1, 0, 0, 0]), size)
        assert folds is not None and "folds" in folds
    # ordinary lenses are accepted
    for k1 in (-0.1, -0.05, 0.0, 0.1):
        assert distortion_problem(np.array([600.0, 600.0, 512.0, 154.5, k1, 0, 0, 0]), size) is None
    # undistortion (pixels_to_rays) converges wherever the bound accepts: round trip at the corner
    from glob3r_ns.geometry import distort, undistort

    params = np.array([600.0, 600.0, 512.0, 154.5, -0.1, 0, 0, 0])
    corner = np.array([[-512.0 / 600.0, -154.5 / 600.0]])
    np.testing.assert_allclose(distort(undistort(corner, params[4:], 200), params[4:]), corner, atol=1e-9)


def test_camera_problems_reports_non_finite_and_runaway_cameras():
    sizes = np.array([[640, 480]] * 4)
    params = np.zeros((4, 8))
    params[:, :4] = (500.0, 500.0, 320.0, 240.0)
    params[1, 0] = np.nan
    params[2, :2] = 5.0  # a 180-degree field of view on a 640 px image
    params[3, 4] = 40.0
    problems = camera_problems(Cameras(params, sizes, CameraModel.SIMPLE_RADIAL))
    assert [p.split(":")[0] for p in problems] == ["camera 1", "camera 2", "camera 3"]
    assert camera_problems(Cameras(params[:1], sizes[:1], CameraModel.SIMPLE_RADIAL)) == []


def test_image_with_random_matches_is_unregistered_after_refinement():
    """The matches of one image replaced by random pixels: refinement removes (nearly) all of its
    observations as outliers; the image must then be unregistered, not kept at a wrong pose."""
    sc = make_scene(8, 40, views_per_point=5, noise_px=0.5, seed=11)
    rng = np.random.default_rng(12)
    uv = sc.tracks.uv.copy()
    bad = sc.tracks.image_ids == 3
    uv[bad] = rng.uniform((0, 0), (640, 480), (int(bad.sum()), 2))
    tracks = Tracks(sc.tracks.image_ids, sc.tracks.point_ids, uv, sc.tracks.confidence, sc.tracks.num_points)
    poses, cameras, X = perturb(sc, seed=13)
    ref = refine(poses, cameras, sc.camera_of_image, X, tracks, RefineConfig())
    assert ref.poses.registered[3]  # refinement alone keeps it registered
    inlier = np.isfinite(ref.reprojection_error) & (ref.reprojection_error <= 2.0)
    lost = image_problems(ref.poses, ref.cameras, sc.camera_of_image, ref.points, ref.tracks, inlier)
    assert list(lost) == [3], lost
    assert "inlier observations" in lost[3]

    from glob3r_ns.pipeline import _unregister_unsupported

    images = _blank_images(8)
    out, why = _unregister_unsupported(ref, images, PipelineConfig())
    assert list(why) == [3]
    assert not out.poses.registered[3] and out.poses.registered.sum() == 7
    assert not np.any(out.tracks.image_ids == 3)
    assert out.reprojection_error.shape == (out.tracks.num_observations,)
    assert out.points.shape == (out.tracks.num_points, 3)
    # the other images keep their right poses (relative rotations cam_a_from_cam_b)
    good = np.flatnonzero(out.poses.registered)
    for a, b in itertools.pairwise(good):
        R_rel = out.poses.R[a] @ out.poses.R[b].T
        R_true = sc.poses.R[a] @ sc.poses.R[b].T
        assert rotation_angle_deg(R_rel @ R_true.T) < 0.1


def test_well_supported_images_pass_the_check():
    sc = make_scene(8, 40, views_per_point=5, noise_px=0.5, seed=11)
    inlier = np.ones(sc.tracks.num_observations, bool)
    assert image_problems(sc.poses, sc.cameras, sc.camera_of_image, sc.points, sc.tracks, inlier) == {}
    # an image whose inlier observations are all of points on one 3D line: its pose is not fixed
    # (it may turn about the line), whatever the count; the well-spread images pass
    obs2 = np.flatnonzero(sc.tracks.image_ids == 2)[:30]
    inl = sc.tracks.image_ids != 2
    inl[obs2] = True
    X = sc.points.copy()
    line = sc.points[sc.tracks.point_ids[obs2[0]]]
    X[sc.tracks.point_ids[obs2]] = line + np.linspace(-1.0, 1.0, 30)[:, None] * np.array([0.3, 0.2, 0.1])
    lost = image_problems(sc.poses, sc.cameras, sc.camera_of_image, X, sc.tracks, inl)
    assert list(lost) == [2] and "ill-conditioned" in lost[2], lost


@pytest.mark.slow
def test_forward_motion_focal_is_recovered_or_held_never_run_away(tmp_path):
    """Straight forward motion (epipoles at the image centre): the pairs do not determine the focal
    and bundle adjustment trades it for depth. The focal must come out right or held at the best
    hypothesis; every camera finite; poses accurate."""
    true_f = 200.0
    scene = render_scene(
        SyntheticConfig(num_images=12, width=320, height=240, seed=3, trajectory="forward", focal=true_f)
    )
    write_scene(scene, tmp_path)
    result = reconstruct(tmp_path / "images", None, PipelineConfig())
    rec = result.reconstruction
    f = rec.cameras.params[0, 0]
    hypotheses = 1.2 * 320 * np.array(IntrinsicsConfig().focal_hypotheses)
    nearest = hypotheses[np.argmin(np.abs(np.log(hypotheses / true_f)))]
    assert abs(f / true_f - 1) < 0.02 or abs(f / nearest - 1) < 1e-9, (f, nearest)
    assert np.all(np.isfinite(rec.cameras.params)) and abs(rec.cameras.params[0, 4]) < 0.05
    assert np.isfinite(result.mean_reprojection_error) and result.mean_reprojection_error < 0.5
    gt = load_ground_truth(tmp_path / "transforms.json")
    m = pose_metrics(rec.names, rec.poses, gt, focal_pred=rec.cameras.params[rec.camera_of_image, 0])
    assert m.num_registered == m.num_images == 12
    assert m.auc30 > 0.97 and m.rra1 == 1.0, m
    # the summary says where the focal came from and that it was held, not "self-calibrated"
    from glob3r_ns.scripts.console import camera_summary

    summary = camera_summary(result)
    assert "the best focal hypothesis (the image pairs do not determine it)" in summary, summary
    assert ("then held" in summary) == (abs(f / nearest - 1) < 1e-9), summary


def test_focal_split_finds_the_images_that_zoomed():
    """Exact scene, 0.5 px noise, every other image taken at 1.3x the focal: the proposal splits
    the one camera into exactly those images and the others, the new camera at ~1.3x the focal."""
    from types import SimpleNamespace

    sc, tracks = _every_other_zoomed(1.3)
    ref = SimpleNamespace(poses=sc.poses, cameras=sc.cameras, points=sc.points, tracks=tracks)
    split, cameras, gap = focal_split(ref, sc.camera_of_image, BAConfig())
    np.testing.assert_array_equal(split, np.arange(12) % 2)
    assert cameras.num_cameras == 2 and gap > 0.15
    assert cameras.params[1, 0] / cameras.params[0, 0] == pytest.approx(1.3, rel=0.05)
    # a camera for each image: nothing to split
    each = replace(sc.cameras, params=np.repeat(sc.cameras.params, 12, 0), sizes=np.repeat(sc.cameras.sizes, 12, 0))
    own = SimpleNamespace(poses=sc.poses, cameras=each, points=sc.points, tracks=tracks)
    assert focal_split(own, np.arange(12), BAConfig()) is None


def test_images_that_zoomed_get_a_camera_of_their_own(tmp_path):
    """A synthetic orbit whose every other frame was zoomed 1.4x about the image centre (the same
    image size, no EXIF): one shared focal cannot fit both. The run says so and starts again with
    the zoomed frames as a second camera; its focal comes out 1.4x the other and the poses are
    accurate (with one camera: AUC@30 0.89, RRA@1 0.47). The same frames unzoomed keep one camera."""
    import cv2

    scene = render_scene(SyntheticConfig(num_images=10, width=320, height=240, seed=1))
    write_scene(scene, tmp_path / "plain")
    zoomed = tmp_path / "zoomed"
    zoomed.mkdir()
    centre = (160.0 - 0.5, 120.0 - 0.5)  # OpenCV's pixel centres are at integers
    for i, name in enumerate(scene.names):
        im = scene.images[i]
        if i % 2:
            A = cv2.getRotationMatrix2D(centre, 0.0, 1.4)
            im = cv2.warpAffine(im, A, (320, 240), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        cv2.imwrite(str(zoomed / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    gt = load_ground_truth(tmp_path / "plain" / "transforms.json")
    plain = reconstruct(tmp_path / "plain" / "images", None, PipelineConfig(depth=False))
    assert plain.reconstruction.cameras.num_cameras == 1
    assert not any("do not share one focal" in w for w in plain.warnings)
    result = reconstruct(zoomed, None, PipelineConfig(depth=False))
    rec = result.reconstruction
    assert any("do not share one focal" in w for w in result.warnings), result.warnings
    assert rec.cameras.num_cameras == 2
    np.testing.assert_array_equal(rec.camera_of_image, np.arange(10) % 2)
    f = rec.cameras.params[:, 0]
    assert abs(f[1] / f[0] / 1.4 - 1) < 0.02 and abs(f[0] / scene.cameras.params[0, 0] - 1) < 0.02, f
    m = pose_metrics(rec.names, rec.poses, gt)
    assert m.num_registered == 10 and m.auc30 > 0.97 and m.rra1 == 1.0, m
    assert "pass with 1 camera" in result.timings


def test_decision_sample_takes_whole_tracks_up_to_the_budget():
    rng = np.random.default_rng(0)
    lengths = rng.integers(2, 9, 500)
    point_ids = np.repeat(np.arange(500), lengths)
    o = point_ids.shape[0]
    tracks = Tracks(np.zeros(o, np.int64), point_ids, np.zeros((o, 2)), np.ones(o), 500)
    assert decision_sample(tracks, o) is None and decision_sample(tracks, 0) is None
    # a sample of more than half the observations would cost more than it saves
    assert decision_sample(tracks, (o + 1) // 2) is None and decision_sample(tracks, o // 2 - 1) is not None
    mask = decision_sample(tracks, o // 3)
    assert mask.shape == (500,) and mask.dtype == bool
    taken = int(lengths[mask].sum())
    assert o // 3 - 8 <= taken <= o // 3  # whole tracks, at most the budget, short by less than one track
    assert np.array_equal(mask, decision_sample(tracks, o // 3))  # deterministic
    assert not np.array_equal(mask, decision_sample(tracks, o // 3, seed=1))


@pytest.mark.slow
def test_intrinsics_decided_on_a_sample_match_the_decision_on_all_tracks(tmp_path, caplog):
    """A long capture decides its intrinsics on a sample of its tracks, then refines them once on
    all: the same freed parameters, and the focal and poses as accurate as deciding on all."""
    true_f = 300.0
    scene = render_scene(SyntheticConfig(num_images=12, width=320, height=240, seed=5, focal=true_f))
    write_scene(scene, tmp_path)
    gt = load_ground_truth(tmp_path / "transforms.json")
    out = {}
    for budget in (0, 4000):
        cfg = PipelineConfig(
            depth=False, intrinsics_selection=replace(IntrinsicsConfig(), max_decision_observations=budget)
        )
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="glob3r_ns.intrinsics"):
            rec = reconstruct(tmp_path / "images", None, cfg).reconstruction
        line = [
            r.getMessage()
            for r in caplog.records
            if r.name == "glob3r_ns.intrinsics" and r.getMessage().startswith("intrinsics:")
        ]
        assert len(line) == 1
        out[budget] = (rec, line[0])
        m = pose_metrics(rec.names, rec.poses, gt, focal_pred=rec.cameras.params[rec.camera_of_image, 0])
        assert m.num_registered == 12 and m.auc30 > 0.97, (budget, m)
        assert abs(rec.cameras.params[0, 0] / true_f - 1) < 0.01, (budget, rec.cameras.params[0])
    (full, full_line), (part, part_line) = out[0], out[4000]
    assert "sample" not in full_line and "decided on a sample" in part_line and "'all tracks'" in part_line
    assert full_line.split(";")[0].split("freed")[1] == part_line.split(";")[0].split("freed")[1]
    assert full.tracks.num_observations > 2 * 4000
    assert abs(part.cameras.params[0, 0] / full.cameras.params[0, 0] - 1) < 0.005


def test_focal_hypotheses_and_fixed_point_only_for_cameras_the_pairs_left_undetermined():
    """Two cameras, the first determined by the pairs: the focal hypotheses scale the second only,
    and the first camera's start focal is never changed by them."""
    from glob3r_ns.intrinsics import select_intrinsics

    sc = make_scene(12, 40, noise_px=0.3, seed=3)
    camera_of_image = np.arange(12) % 2
    cams = Cameras(np.repeat(sc.cameras.params, 2, 0), np.repeat(sc.cameras.sizes, 2, 0), sc.cameras.model)
    seen = []

    def start(c: Cameras):
        seen.append(c.params[:, 0].copy())
        return sc.poses, sc.points, sc.tracks

    every = IntrinsicsConfig(focal_search="all")
    ref, _ = select_intrinsics(start, cams, camera_of_image, RefineConfig(), np.array([True, False]), every)
    n_h = len(IntrinsicsConfig().focal_hypotheses)
    hyp = np.array(seen[:n_h])  # one placement per hypothesis (then the fixed-point check's)
    assert len(seen) >= n_h
    assert np.all(hyp[:, 0] == cams.params[0, 0])  # the determined camera is never scaled
    np.testing.assert_allclose(hyp[:, 1] / cams.params[1, 0], IntrinsicsConfig().focal_hypotheses)
    assert np.all(np.isfinite(ref.cameras.params))
    # one bool for every camera is the old rule: every camera is scaled together
    both = []
    select_intrinsics(
        lambda c: (both.append(c.params[:, 0].copy()), (sc.poses, sc.points, sc.tracks))[1],
        cams, camera_of_image, RefineConfig(), False, every,
    )
    both = np.array(both[:n_h])
    np.testing.assert_allclose(both[:, 0], both[:, 1])
    np.testing.assert_allclose(both[:, 0] / cams.params[0, 0], IntrinsicsConfig().focal_hypotheses)


def test_a_determined_focal_held_is_refined_as_fully_as_the_free_fits():
    """With the focal from the pairs there is one hypothesis; the held fit is refined through every
    round and the final adjustment, as the free fits it is compared with are, and it is what is
    written when nothing is freed (a scoring round at 4 px alone was written, and its count was
    compared with fully refined free fits)."""
    from glob3r_ns.intrinsics import kept_observations, select_intrinsics

    sc = make_scene(10, 40, noise_px=1.0, seed=5)
    poses, cams, X = perturb(sc, seed=6)
    held = RefineConfig(ba=replace(RefineConfig().ba, refine_focal=False, refine_distortion=False))
    start = lambda c: (poses, X, sc.tracks)
    ref, decision = select_intrinsics(start, cams, sc.camera_of_image, held, True)
    full = refine(poses, cams, sc.camera_of_image, X, sc.tracks, held)
    assert decision.freed == ()
    assert ref.tracks.num_observations == full.tracks.num_observations
    np.testing.assert_allclose(ref.reprojection_error, full.reprojection_error)
    assert len(ref.rounds) == len(held.max_error_px) + 1  # every round and the final adjustment
    assert list(decision.kept.values()) == [kept_observations(full, held.max_error_px[-1])]
    # freed, the focal 2 % off is recovered: the free fit keeps as many inliers as the held one
    ref, decision = select_intrinsics(start, cams, sc.camera_of_image, RefineConfig(), True)
    assert "focal" in decision.freed, decision.reasons
    assert abs(ref.cameras.params[0, 0] / sc.cameras.params[0, 0] - 1) < 0.005


@pytest.mark.parametrize("prior_off", [1.0, 0.5])
def test_focal_climb_places_fewer_hypotheses_and_chooses_what_scoring_all_does(prior_off):
    """The climb (``focal_search``) scores the prior and its neighbours, then goes on towards the
    better one while the score rises: with the prior right it stops after three placements, with
    the prior half the true focal it climbs to the factor 2; its choice is the one of scoring all."""
    from glob3r_ns.intrinsics import select_intrinsics

    sc = make_scene(10, 40, noise_px=0.3, seed=4)
    cams = replace(sc.cameras, params=np.array(sc.cameras.params))
    cams.params[:, :2] *= prior_off
    held = replace(RefineConfig(), ba=replace(RefineConfig().ba, refine_focal=False, refine_distortion=False))
    out = {}
    for search in ("all", "climb"):
        seen = []

        def start(c: Cameras, seen: list = seen):
            seen.append(round(float(c.params[0, 0] / cams.params[0, 0]), 2))
            return sc.poses, sc.points, sc.tracks

        _, decision = select_intrinsics(
            start, cams, sc.camera_of_image, held, False, IntrinsicsConfig(focal_search=search)
        )
        out[search] = (decision.prior_focal[0], seen)
    (f_all, seen_all), (f_climb, seen_climb) = out["all"], out["climb"]
    assert seen_all == [0.5, 0.71, 1.0, 1.41, 2.0]
    assert seen_climb == ([1.0, 0.71, 1.41] if prior_off == 1.0 else [1.0, 0.71, 1.41, 2.0])
    assert f_climb == f_all and abs(f_all / sc.cameras.params[0, 0] - 1) < 1e-9


@pytest.mark.slow
def test_forward_motion_with_an_exif_focal_keeps_it(tmp_path):
    """The forward drive above, its frames saved as JPEG with the true focal in EXIF (what a phone
    writes): the focal starts there, no hypothesis moves it, and it stays within 1 % of the truth."""
    from PIL import Image

    true_f = 200.0
    scene = render_scene(
        SyntheticConfig(num_images=12, width=320, height=240, seed=3, trajectory="forward", focal=true_f)
    )
    write_scene(scene, tmp_path)
    jpgs = tmp_path / "jpg"
    jpgs.mkdir()
    for i, name in enumerate(scene.names):
        exif = Image.Exif()
        sub = exif.get_ifd(0x8769)
        sub[0x920A], sub[0xA20E], sub[0xA210] = 4.0, true_f / 4.0, 4  # 4 mm at 50 px/mm
        Image.fromarray(scene.images[i]).save(jpgs / name.replace(".png", ".jpg"), exif=exif, quality=95)
    result = reconstruct(jpgs, None, PipelineConfig(depth=False))
    rec = result.reconstruction
    assert result.images.focal_priors is not None and result.images.focal_priors[0] == pytest.approx(true_f)
    assert abs(rec.cameras.params[0, 0] / true_f - 1) < 0.01, rec.cameras.params[0]
    gt = load_ground_truth(tmp_path / "transforms.json")
    names = [n.replace(".jpg", ".png") for n in rec.names]
    m = pose_metrics(names, rec.poses, gt, focal_pred=rec.cameras.params[rec.camera_of_image, 0])
    assert m.num_registered == 12 and m.auc30 > 0.97, m


KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti_short_straight"


@pytest.mark.skipif(not KITTI.is_dir(), reason="needs ../shared/data/kitti_short_straight")
def test_kitti_at_half_resolution_frees_the_focal_that_circles_its_fixed_point(caplog):
    """Forward driving at 512 px: the hypotheses keep the prior (614 px, 2.1x the true 295.5 px at
    that size), the freed focal needs several placements to settle and then moves by a few per cent
    each time around the truth. Held at the prior the poses were wrong (AUC@30 0.63) and points
    behind their cameras made COLMAP's mean reprojection error 8e228 px; the focal must come out
    near the truth and every kept point in front of its cameras."""
    import json

    from glob3r_ns.refinement import in_front

    with caplog.at_level(logging.INFO, logger="glob3r_ns.intrinsics"):
        result = reconstruct(KITTI / "images", None, PipelineConfig(max_image_size=512, depth=False))
    rec = result.reconstruction
    true_f = json.loads((KITTI / "transforms.json").read_text())["fl_x"] * result.images.scales[0]
    assert abs(rec.cameras.params[0, 0] / true_f - 1) < 0.03, (rec.cameras.params[0], true_f)
    assert "freed ['focal']" in caplog.text
    assert in_front(rec.poses, rec.points, rec.tracks).all()
    assert np.isfinite(result.mean_reprojection_error) and result.mean_reprojection_error < 1.0
    gt = load_ground_truth(KITTI / "transforms.json")
    m = pose_metrics(rec.names, rec.poses, gt, focal_pred=rec.cameras.params[rec.camera_of_image, 0] / result.images.scales)
    assert m.num_registered == 51 and m.auc30 > 0.95, m


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_distortion_is_freed_only_where_the_data_determine_it(seed):
    """BIC on the distortion (``distortion_criterion``): on a scene of an undistorted camera the
    fit with k1 held at 0 costs less than BIC's penalty more than the free fit (the statistic is
    about chi-square with one degree of freedom: above ln n ~ 9 in 0.3 % of draws), so the focal
    alone is freed and recovered; with a true k1 of 0.03 the statistic is far above the penalty,
    k1 is freed and recovered. The inlier test alone ("inliers") frees k1 in both."""
    from glob3r_ns.intrinsics import distortion_statistic, select_intrinsics

    config = RefineConfig()
    for k1, freed in ((0.0, ("focal",)), (0.03, ("focal", "distortion"))):
        sc = make_scene(12, 60, noise_px=0.5, k1=k1, seed=seed)
        poses, cams, X = perturb(sc, seed=seed + 10)  # focal 2 % off, k1 at 0
        start = lambda c, p=poses, X=X, t=sc.tracks: (p, X, t)
        ref, decision = select_intrinsics(start, cams, sc.camera_of_image, config, True)
        assert decision.freed == freed, decision.reasons
        assert abs(ref.cameras.params[0, 0] / sc.cameras.params[0, 0] - 1) < 0.005
        assert abs(ref.cameras.params[0, 4] - k1) < 0.005
        free = refine(poses, cams, sc.camera_of_image, X, sc.tracks, config)
        stat, penalty = distortion_statistic(free, cams, sc.camera_of_image, config.ba)
        assert penalty == pytest.approx(np.log(2 * free.tracks.num_observations), rel=1e-6)
        assert (stat > penalty) == (k1 > 0), (stat, penalty)
        if k1 > 0:
            assert stat > 10 * penalty
        _, plain = select_intrinsics(
            start, cams, sc.camera_of_image, config, True, IntrinsicsConfig(distortion_criterion="inliers")
        )
        assert plain.freed == ("focal", "distortion")


@pytest.mark.parametrize("axis,fraction,taken", [(0, 0.03, True), (1, 0.03, True), (1, 0.06, False)])
def test_principal_point_is_freed_only_within_the_bound_of_each_axis(axis, fraction, taken):
    """640x480 orbit whose true principal point sits ``fraction`` of that axis's size off centre
    (every observation shifted by it), refined with it held at the centre: freeing it finds it
    where it stays within 5 % of its own axis, and is refused at 6 % of the height (28.8 px, 4.5 %
    of the width: the bound once divided by the longer side and took it)."""
    from glob3r_ns.pipeline import _with_principal_point
    from glob3r_ns.refinement import RefineResult

    sc = make_scene(12, 40, noise_px=0.3, seed=4)
    shift = np.zeros(2)
    shift[axis] = fraction * sc.cameras.sizes[0, axis]
    tr = sc.tracks
    tracks = Tracks(tr.image_ids, tr.point_ids, tr.uv + shift, tr.confidence, tr.num_points)
    held = bundle_adjust(sc.poses, sc.cameras, sc.camera_of_image, sc.points, tracks, BAConfig())
    error = np.linalg.norm(held.residuals, axis=1)
    ref = RefineResult(held.poses, held.cameras, held.points, tracks, error, np.arange(tracks.num_points), [held])
    out = _with_principal_point(ref, sc.camera_of_image, BAConfig(), 0.05)
    centre = sc.cameras.sizes[0] / 2.0
    if taken:
        np.testing.assert_allclose(out.cameras.params[0, 2:4], centre + shift, atol=1.0)
        assert np.median(out.reprojection_error) < np.median(ref.reprojection_error)
    else:
        assert out is ref
        np.testing.assert_array_equal(out.cameras.params[0, 2:4], centre)


@pytest.mark.parametrize("zoom", [1.0, 1.3])
def test_a_camera_is_split_only_where_its_two_focals_differ(zoom, monkeypatch):
    """The zoom check's split is taken where the images' focals differ (every other image at
    1.3x), never where the two refined focals agree (one lens), even when the split fit is credited
    with 5 % more inlier observations (which the extra freedom can buy: kitti_short_straight with
    a 760 px SIFT copy once split 5 frames off at 1.00x for +2.2 %)."""
    from glob3r_ns import pipeline

    sc, tracks = _every_other_zoomed(zoom)
    config = PipelineConfig(depth=False)
    ref = refine(sc.poses, sc.cameras, sc.camera_of_image, sc.points, tracks, config.refinement)
    counted = pipeline.kept_observations
    monkeypatch.setattr(
        pipeline, "kept_observations",
        lambda r, t: int(counted(r, t) * (1.05 if r.cameras.num_cameras == 2 else 1.0)),
    )
    images = _blank_images(12)
    gain, split = pipeline._focals_differ(ref, images, tracks, sc.points, config.refinement, config.refinement.ba, config)
    assert gain >= 0.04
    if zoom == 1.0:
        assert split is None
    else:
        assert split is not None and "1.30x" in split[1]
        np.testing.assert_array_equal(split[0].camera_of_image, np.arange(12) % 2)


def test_focal_uncertainty_predicts_the_spread_of_the_focal_over_noise():
    """The profile's sigma of the focal on an orbit (12 images, 0.3 px noise) against the focal
    errors of eight adjustments with the noise drawn again: their RMS is within a factor of 1.6 of
    the mean sigma, and half the noise gives half the sigma (noise well inside the robust loss's
    1 px scale, where the cost is near quadratic)."""
    from glob3r_ns.intrinsics import focal_uncertainty

    sc = make_scene(12, 30, views_per_point=4, noise_px=0.0, seed=5)
    truth = sc.cameras.params[0, 0]

    def trial(noise: float, seed: int) -> tuple[float, float]:
        rng = np.random.default_rng(100 + seed)
        tr = sc.tracks
        tracks = Tracks(tr.image_ids, tr.point_ids, tr.uv + rng.normal(0, noise, tr.uv.shape), tr.confidence,
                        tr.num_points)
        poses, cameras, X = perturb(sc, seed=seed)
        ba = replace(BAConfig(), refine_distortion=False)
        fit = bundle_adjust(poses, cameras, sc.camera_of_image, X, tracks, ba)
        sigma = focal_uncertainty(fit.poses, fit.cameras, sc.camera_of_image, fit.points, tracks, ba)
        return fit.cameras.params[0, 0] / truth - 1.0, sigma

    runs = np.array([trial(0.3, s) for s in range(8)])
    rms, sigma = float(np.sqrt(np.mean(runs[:, 0] ** 2))), float(np.mean(runs[:, 1]))
    assert 0 < sigma < 0.01 and 1 / 1.6 < rms / sigma < 1.6, (rms, sigma, runs)
    assert np.ptp(runs[:, 1]) < 0.3 * sigma
    half = np.mean([trial(0.15, s)[1] for s in range(2)])
    assert half / sigma == pytest.approx(0.5, rel=0.15), (half, sigma)
