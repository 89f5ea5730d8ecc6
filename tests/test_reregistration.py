"""Re-registration of images left out by absolute pose against the final tracks."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from glob3r_ns.geometry import project, rotation_angle_deg
from glob3r_ns.intrinsics import IntrinsicsConfig
from glob3r_ns.refinement import RefineResult
from glob3r_ns.reregistration import ReregisterConfig, register_from_tracks, reregister
from glob3r_ns.types import CameraModel, Cameras, Poses, Tracks

W, H, F = 640, 480, 500.0


def _look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(np.array([0.0, -1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
    return R, -R @ centre


def _scene(left_out: int, seed: int = 0, num_images: int = 8, num_points: int = 600):
    """True poses and points, and a refined result in which ``left_out`` is unregistered and has no
    observations; also every image's noisy observations (image -> (point ids, pixels))."""
    rng = np.random.default_rng(seed)
    params = np.array([F, F, W / 2, H / 2, -0.02, 0.0, 0.0, 0.0])
    X = rng.uniform(-2.0, 2.0, (num_points, 3))
    R, t = [], []
    for a in np.radians(np.linspace(-40, 40, num_images)):
        Ri, ti = _look_at(8.0 * np.array([np.sin(a), 0.3, -np.cos(a)]), np.zeros(3))
        R.append(Ri)
        t.append(ti)
    R, t = np.array(R), np.array(t)
    seen: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for i in range(num_images):
        uv = project(X @ R[i].T + t[i], params) + rng.normal(0, 0.3, (num_points, 2))
        inside = (uv[:, 0] > 0) & (uv[:, 0] < W) & (uv[:, 1] > 0) & (uv[:, 1] < H)
        ids = np.flatnonzero(inside & (rng.random(num_points) < 0.7))
        seen[i] = (ids, uv[ids])
    img = np.concatenate([np.full(seen[i][0].shape[0], i) for i in seen if i != left_out])
    pts = np.concatenate([seen[i][0] for i in seen if i != left_out])
    uv = np.concatenate([seen[i][1] for i in seen if i != left_out])
    tracks, kept = Tracks(img, pts, uv, np.ones(img.shape[0]), num_points).subset_with_index(
        np.ones(img.shape[0], bool)
    )
    registered = np.ones(num_images, bool)
    registered[left_out] = False
    R_ref, t_ref = R.copy(), t.copy()
    R_ref[left_out], t_ref[left_out] = np.eye(3), 0.0
    cameras = Cameras(params[None], np.array([[W, H]]), CameraModel.SIMPLE_RADIAL)
    ref = RefineResult(
        Poses(R_ref, t_ref, registered),
        cameras,
        X[kept],
        tracks,
        np.full(tracks.num_observations, 0.4),
        kept,
        [],
    )
    return ref, (R, t), seen, kept


def _correspondences(ref, seen, kept, u: int, outliers: float, rng, random_pixels: bool = False):
    """(u, j) -> pixel correspondences of the points both see (as a frontend's verified pair
    would give them), a fraction ``outliers`` of them wrong; all wrong with random_pixels."""
    new_id = {int(old): k for k, old in enumerate(kept)}

    def corr(a: int, j: int):
        assert a == u
        ids_u, uv_u = seen[u]
        obs = np.flatnonzero(ref.tracks.image_ids == j)
        track_uv = {int(ref.tracks.point_ids[o]): ref.tracks.uv[o] for o in obs}
        rows = [(k, track_uv[new_id[int(p)]]) for k, p in enumerate(ids_u) if new_id.get(int(p)) in track_uv]
        if len(rows) < 20:
            return None
        uv_a = np.array([uv_u[k] for k, _ in rows])
        uv_j = np.array([b for _, b in rows])
        wrong = rng.random(len(rows)) < outliers
        if random_pixels:
            wrong[:] = True
        uv_a[wrong] = rng.uniform((0, 0), (W, H), (int(wrong.sum()), 2))
        return uv_a, uv_j, np.ones(len(rows))

    return corr


@pytest.mark.parametrize("outliers", [0.0, 0.4])
def test_left_out_image_is_registered_with_its_true_pose(outliers):
    # an image whose window pairs were all dropped: its correspondences with registered images
    # (partly wrong) give it a pose within noise of the truth, checked like any image
    u = 3
    ref, (R, t), seen, kept = _scene(u)
    rng = np.random.default_rng(1)
    corr = _correspondences(ref, seen, kept, u, outliers, rng)
    out, accepted, rejected = reregister(ref, np.zeros(8, np.int64), {u: [2, 4, 1]}, corr, 2.0)
    assert u in accepted and not rejected
    assert out.poses.registered.all()
    assert rotation_angle_deg(out.poses.R[u] @ R[u].T) < 0.1
    centre = -R[u].T @ t[u]
    assert np.linalg.norm(out.poses.centers[u] - centre) < 0.01 * np.linalg.norm(centre)
    # the image gained its inlier observations, each point once, with their errors
    mine = out.tracks.image_ids == u
    assert mine.sum() >= IntrinsicsConfig().min_observations
    assert np.unique(out.tracks.point_ids[mine]).shape[0] == mine.sum()
    assert out.reprojection_error.shape[0] == out.tracks.num_observations
    assert np.all(out.reprojection_error[mine] <= 2.0)
    # the rest is the refinement's, unchanged
    others = ~np.eye(8, dtype=bool)[u]
    np.testing.assert_array_equal(out.poses.R[others], ref.poses.R[others])
    np.testing.assert_array_equal(out.points, ref.points)
    n = ref.tracks.num_observations
    np.testing.assert_array_equal(out.tracks.uv[:n], ref.tracks.uv)


def test_image_with_random_matches_stays_unregistered():
    # correspondences to random pixels: no pose may be written for the image
    u = 3
    ref, _, seen, kept = _scene(u)
    corr = _correspondences(ref, seen, kept, u, 1.0, np.random.default_rng(2), random_pixels=True)
    out, accepted, rejected = reregister(ref, np.zeros(8, np.int64), {u: [2, 4, 1, 5, 0]}, corr, 2.0)
    assert not accepted and u in rejected
    assert not out.poses.registered[u]
    assert out is ref


def test_partners_found_by_covisibility_and_none_without_pairs():
    # only one candidate verifies; the images that share its points are tried next and give more
    # matches. An image with no verifying partner is reported, not registered
    u = 0
    ref, (R, _), seen, kept = _scene(u)
    corr = _correspondences(ref, seen, kept, u, 0.0, np.random.default_rng(3))
    calls: list[int] = []

    def counted(a, j):
        calls.append(j)
        return corr(a, j)

    cfg = ReregisterConfig(max_partners=1, covisible_partners=3)
    out, accepted, _ = reregister(ref, np.zeros(8, np.int64), {u: [1]}, counted, 2.0, cfg)
    assert u in accepted and len(calls) == 4 and calls[0] == 1
    assert rotation_angle_deg(out.poses.R[u] @ R[u].T) < 0.1
    out, accepted, rejected = reregister(ref, np.zeros(8, np.int64), {u: [1, 2]}, lambda a, j: None, 2.0)
    assert not accepted and "0 2D-3D matches" in rejected[u]


def test_pipeline_registers_an_image_whose_window_pairs_were_dropped(tmp_path, monkeypatch):
    # end to end: every window's pairs with one image are dropped (as a loop filter or a window
    # plan that never holds its neighbours would), so it is out of the view graph; re-registration
    # finds it through the frontend's pair verification, at its true pose
    from glob3r_ns import pipeline
    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.evaluation.metrics import pose_metrics
    from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

    write_scene(render_scene(SyntheticConfig(num_images=10, width=320, height=240, seed=3)), tmp_path)
    names = sorted(p.name for p in (tmp_path / "images").iterdir())
    left_out = 4
    original = pipeline._predict

    def without_left_out(*args):
        pred = original(*args)
        return replace(pred, matches=[m for m in pred.matches if left_out not in (m.i, m.j)])

    monkeypatch.setattr(pipeline, "_predict", without_left_out)
    config = pipeline.PipelineConfig(depth=False)
    result = pipeline.reconstruct(tmp_path / "images", None, config)
    rec = result.reconstruction
    assert rec.poses.registered.all() and result.dropped_images == []
    assert (rec.tracks.image_ids == left_out).sum() >= 15
    gt = load_ground_truth(tmp_path / "transforms.json")
    m = pose_metrics(rec.names, rec.poses, gt)
    assert m.rra1 == 1.0, m
    assert m.auc5 > 0.85, m
    assert not any("not registered" in w for w in result.warnings)
    # without the pass it stays out
    off = replace(config, reregistration=ReregisterConfig(enabled=False))
    result = pipeline.reconstruct(tmp_path / "images", None, off)
    assert result.dropped_images == [names[left_out]]


def _all_tracks(seen: dict, num_points: int) -> Tracks:
    """Every image's observations in the scene's own point numbering (a frontend's tracks)."""
    img = np.concatenate([np.full(seen[i][0].shape[0], i) for i in seen])
    pts = np.concatenate([seen[i][0] for i in seen])
    uv = np.concatenate([seen[i][1] for i in seen])
    return Tracks(img, pts, uv, np.ones(img.shape[0]), num_points)


@pytest.mark.parametrize("outliers", [0.0, 0.4])
def test_frame_registers_from_its_own_tracks(outliers):
    # a frame left out of the global stages: its own observations of the refined points (a
    # fraction of them on wrong pixels) give its true pose; nothing else moves
    u = 5
    ref, (R, t), seen, kept = _scene(u)
    tracks = _all_tracks(seen, 600)
    rng = np.random.default_rng(4)
    wrong = (tracks.image_ids == u) & (rng.random(tracks.num_observations) < outliers)
    tracks.uv[wrong] = rng.uniform((0, 0), (W, H), (int(wrong.sum()), 2))
    point_of = np.full(600, -1, np.int64)
    point_of[kept] = np.arange(kept.shape[0])
    calls = []
    out, accepted, rejected = register_from_tracks(
        ref, np.zeros(8, np.int64), [u], tracks, point_of, 2.0, advance=lambda: calls.append(1)
    )
    assert u in accepted and not rejected and calls == [1]
    assert rotation_angle_deg(out.poses.R[u] @ R[u].T) < 0.1
    centre = -R[u].T @ t[u]
    assert np.linalg.norm(out.poses.centers[u] - centre) < 0.01 * np.linalg.norm(centre)
    mine = out.tracks.image_ids == u
    assert mine.sum() >= 0.9 * ((tracks.image_ids == u) & ~wrong & (point_of[tracks.point_ids] >= 0)).sum()
    # each observation of u names the refined point of its own track
    own = dict(zip(map(tuple, seen[u][1].tolist()), seen[u][0].tolist(), strict=True))
    got = [own[tuple(p)] for p in out.tracks.uv[mine].tolist()]
    np.testing.assert_array_equal(point_of[got], out.tracks.point_ids[mine])
    assert np.all(out.reprojection_error[mine] <= 2.0)
    others = ~np.eye(8, dtype=bool)[u]
    np.testing.assert_array_equal(out.poses.R[others], ref.poses.R[others])
    np.testing.assert_array_equal(out.points, ref.points)


def test_frame_without_enough_refined_points_stays_unregistered():
    # a frame whose observations are of points the refinement does not hold, or on random
    # pixels: no pose is written, and why is reported
    u = 5
    ref, _, seen, kept = _scene(u)
    tracks = _all_tracks(seen, 600)
    point_of = np.full(600, -1, np.int64)
    point_of[kept] = np.arange(kept.shape[0])
    none = point_of.copy()
    none[seen[u][0]] = -1
    out, accepted, rejected = register_from_tracks(ref, np.zeros(8, np.int64), [u], tracks, none, 2.0)
    assert not accepted and "observations of refined points" in rejected[u] and out is ref
    mine = tracks.image_ids == u
    tracks.uv[mine] = np.random.default_rng(5).uniform((0, 0), (W, H), (int(mine.sum()), 2))
    out, accepted, rejected = register_from_tracks(ref, np.zeros(8, np.int64), [u], tracks, point_of, 2.0)
    assert not accepted and u in rejected and not out.poses.registered[u]
