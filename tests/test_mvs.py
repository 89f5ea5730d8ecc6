"""Multi-view stereo: depth against the exact depth of rendered scenes, confidence on sky and
occlusions, the batched path against the plain loop, units (scale check, frames without depth)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch

from glob3r_ns.depth import DepthAlignConfig, check_depth_scale, dense_depth
from glob3r_ns.geometry import project
from glob3r_ns.mvs import (
    MVSConfig,
    _make_view,
    _relative,
    compute_mvs,
    cost_volume,
    cost_volume_reference,
    select_sources,
)
from glob3r_ns.synthetic import SyntheticConfig, render_scene, sparse_tracks
from glob3r_ns.types import DenseDepth, Poses, Reconstruction

torch.set_num_threads(1)


def _scene(**kw):
    cfg = SyntheticConfig(**{"num_images": 5, "width": 96, "height": 72, "arc_deg": 40.0, **kw})
    scene = render_scene(cfg)
    points, tracks = sparse_tracks(scene, per_image=150)
    return scene, points, tracks


def _mvs(scene, points, tracks, config=None, **kw):
    config = MVSConfig() if config is None else config
    cam_of = np.zeros(len(scene.images), dtype=np.int64)
    return compute_mvs(scene.images, scene.cameras, cam_of, scene.poses, points, tracks, config, **kw)


@pytest.fixture(scope="module")
def orbit():
    scene, points, tracks = _scene()
    return scene, points, tracks, _mvs(scene, points, tracks)


def test_depth_matches_analytic_depth(orbit):
    scene, _p, _t, dense = orbit
    assert not dense.skipped
    rel, confident, surface = [], 0, 0
    for i, d in dense.depth.items():
        gt, c = scene.depths[i], dense.confidence[i]
        ok = (gt > 0) & (c > 0)
        rel.append(np.abs(d[ok] - gt[ok]) / gt[ok])
        confident += ok.sum()
        surface += (gt > 0).sum()
        assert np.all(d[c == 0] == 0), "unconfident pixels carry no depth"
    rel = np.concatenate(rel)
    assert np.median(rel) < 0.01
    assert np.mean(rel < 0.05) > 0.9
    assert confident / surface > 0.5


def test_sky_and_occluded_pixels_get_zero_confidence():
    # two views: a pixel whose surface point is hidden (or outside) in the only source cannot
    # be matched, and must not be trusted
    # the two views at the end of a wide orbit, 10 degrees apart: the first sees some sky
    full = render_scene(SyntheticConfig(num_images=11, width=96, height=72, arc_deg=100.0))
    R, t = full.poses.R[:2], full.poses.t[:2]
    scene = replace(
        full, images=full.images[:2], depths=full.depths[:2], names=full.names[:2],
        poses=Poses(R, t, np.ones(2, dtype=bool)),
    )
    points, tracks = sparse_tracks(scene, per_image=150)
    dense = _mvs(scene, points, tracks, replace(MVSConfig(), min_consistent=1))
    params = scene.cameras.params[0]
    h, w = scene.depths[0].shape
    sky_total = occ_total = sky_conf = occ_conf = vis_total = vis_conf = 0
    for i, j in ((0, 1), (1, 0)):
        gt, c = scene.depths[i], dense.confidence[i]
        sky = gt == 0
        sky_total += sky.sum()
        sky_conf += (c[sky] > 0).sum()
        # away from the horizon (more than the NCC window radius) no sky pixel is trusted
        near_surface = cv2.dilate((gt > 0).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        assert np.all(c[sky & ~near_surface] == 0)
        ys, xs = np.nonzero(gt > 0)
        X = scene.world_points(i, np.stack([xs + 0.5, ys + 0.5], 1))
        Xj = X @ scene.poses.R[j].T + scene.poses.t[j]
        uv = project(Xj, params)
        col, row = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (col >= 0) & (col < w) & (row >= 0) & (row < h) & (Xj[:, 2] > 0)
        zj = np.zeros(len(X))
        zj[inside] = scene.depths[j][row[inside], col[inside]]
        visible = inside & (np.abs(zj - Xj[:, 2]) < 0.02 * Xj[:, 2])
        hidden = inside & (zj > 0) & (zj < 0.9 * Xj[:, 2])  # something clearly in front
        occ = ~inside | hidden
        occ_total += occ.sum()
        occ_conf += (c[ys[occ], xs[occ]] > 0).sum()
        vis_img = np.zeros((h, w), np.uint8)
        vis_img[ys[visible], xs[visible]] = 1
        near_visible = cv2.dilate(vis_img, np.ones((5, 5), np.uint8)) > 0
        far = occ & ~near_visible[ys, xs]  # more than the NCC window radius from any visible pixel
        assert np.all(c[ys[far], xs[far]] == 0)
        vis_total += visible.sum()
        vis_conf += (c[ys[visible], xs[visible]] > 0).sum()
    assert sky_total > 100 and occ_total > 100
    assert sky_conf / sky_total < 0.05
    assert occ_conf / occ_total < 0.1  # the rest: within a window of a visible edge
    assert vis_conf / vis_total > 0.5  # and the test can fail the other way: visible pixels are kept


@pytest.mark.parametrize("k1", [0.0, -0.1])
def test_cost_volume_equals_reference_loop(k1):
    scene, _p, _t = _scene(num_images=3, width=16, height=12, k1=k1, supersample=1)
    params = scene.cameras.params[0]
    ref = _make_view(scene.images[1], params, 1.0, "cpu")
    srcs = [(_make_view(scene.images[j], params, 1.0, "cpu"), *_relative(scene.poses, 1, j)) for j in (0, 2)]
    rng = np.random.default_rng(0)
    base = np.where(scene.depths[1] > 0, scene.depths[1], 8.0)
    hyp = base[None] * rng.uniform(0.9, 1.1, (3, 12, 16))  # per-pixel hypotheses
    fast = cost_volume(ref, srcs, torch.from_numpy(hyp).float(), 2, 100).numpy()
    slow = cost_volume_reference(ref, srcs, hyp, 2)
    assert np.mean(slow == -1) < 0.9  # most windows are inside the sources
    np.testing.assert_allclose(fast, slow, atol=2e-3)


def test_mvs_fast_path_equals_reference_path():
    scene, points, tracks = _scene(num_images=3, width=20, height=16, supersample=1, arc_deg=20.0)
    cfg = MVSConfig(num_planes=8, coarse_size=8, num_sources=2, min_consistent=1)
    fast = _mvs(scene, points, tracks, cfg)
    slow = _mvs(scene, points, tracks, cfg, reference=True)
    assert fast.depth.keys() == slow.depth.keys() and fast.depth
    for i in fast.depth:
        both = (fast.confidence[i] > 0) & (slow.confidence[i] > 0)
        either = (fast.confidence[i] > 0) | (slow.confidence[i] > 0)
        assert both.sum() >= 0.95 * either.sum() and both.sum() > 0
        np.testing.assert_allclose(fast.depth[i][both], slow.depth[i][both], rtol=1e-3)


def test_source_views_prefer_baseline_over_identity():
    scene, points, tracks = _scene(num_images=5)
    src = select_sources(scene.poses, points, tracks, 2)
    for i, s in src.items():
        assert i not in s and len(s) == 2
        assert all(abs(j - i) <= 2 for j in s)  # neighbours along the orbit, not the far end


def _recon(scene, points, tracks):
    n = len(scene.images)
    return Reconstruction(
        names=list(scene.names),
        poses=scene.poses,
        cameras=scene.cameras,
        camera_of_image=np.zeros(n, dtype=np.int64),
        points=points,
        colors=np.zeros((len(points), 3), np.uint8),
        tracks=tracks,
        reprojection_error=np.zeros(tracks.num_observations),
    )


def test_frames_without_sparse_points_get_no_depth(orbit):
    scene, points, tracks, _ = orbit
    keep = (tracks.image_ids != 2) | (np.arange(tracks.num_observations) % 100 == 0)  # frame 2: a few left
    sub, kept = tracks.subset_with_index(keep)
    assert 0 < (sub.image_ids == 2).sum() < 10
    dense = dense_depth(_recon(scene, points[kept], sub), scene.images, {}, DepthAlignConfig(), MVSConfig())
    assert 2 not in dense.depth and 2 in dense.skipped
    assert {0, 1, 3, 4} <= set(dense.depth)


def test_scale_check_rejects_depth_in_wrong_units(orbit):
    scene, points, tracks, dense = orbit
    recon = _recon(scene, points, tracks)
    kept, scales = check_depth_scale(recon, dense)
    assert set(kept.depth) == set(dense.depth)
    assert all(abs(s - 1.0) < 0.01 for s in scales.values())
    wrong = DenseDepth({i: d * 1.1 for i, d in dense.depth.items()}, dense.confidence)
    bad, _ = check_depth_scale(recon, wrong)
    assert not bad.depth and len(bad.skipped) == len(dense.depth)


def test_prior_depth_is_aligned_and_checked_for_consistency(orbit):
    """Learned-frontend path: priors in unknown units are scaled to the scene; a frame whose
    prior disagrees with its neighbours gets (almost) no confidence."""
    from glob3r_ns.types import FramePrior

    scene, points, tracks, _ = orbit
    rng = np.random.default_rng(0)
    priors = {}
    for i, gt in enumerate(scene.depths):
        d = gt / 3.7
        if i == 2:  # wrong shape, right scale at the sparse points is impossible: noise
            d = np.where(gt > 0, d * rng.uniform(0.7, 1.3, gt.shape), 0.0)
        priors[i] = FramePrior(frame=i, depth=d.astype(np.float32), depth_confidence=np.ones_like(gt))
    dense = dense_depth(_recon(scene, points, tracks), scene.images, priors, DepthAlignConfig(), MVSConfig())
    for i in (0, 1, 3, 4):
        gt, d, c = scene.depths[i], dense.depth[i], dense.confidence[i]
        ok = c > 0
        assert ok.sum() > 0.5 * (gt > 0).sum()
        np.testing.assert_allclose(d[ok], gt[ok], rtol=0.01)
    if 2 in dense.depth:
        assert (dense.confidence[2] > 0).mean() < 0.1
