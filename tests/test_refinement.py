"""Rounds of BA + outlier filtering + re-triangulation on synthetic scenes with known truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from glob3r_ns.bundle_adjustment import BAConfig
from glob3r_ns.geometry import umeyama
from glob3r_ns.refinement import RefineConfig, in_front, refine, triangulate_tracks, triangulation_angles_deg
from glob3r_ns.types import Poses, Tracks
from tests.test_bundle_adjustment import make_scene, perturb, pose_errors, with_outliers

torch.set_num_threads(1)


def test_triangulate_tracks_recovers_noiseless_points():
    sc = make_scene(6, 20, noise_px=0.0, k1=-0.05, seed=20)
    X = triangulate_tracks(sc.poses, sc.cameras, sc.camera_of_image, sc.tracks)
    np.testing.assert_allclose(X, sc.points, atol=1e-6 * sc.extent)


def test_triangulation_angle_of_known_configuration():
    # cameras at x = 0 and x = 1 (identity rotation), point at (0.5, 0, 0.5): rays meet at 90 deg
    R = np.repeat(np.eye(3)[None], 3, 0)
    t = -np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0]])
    poses = Poses(R, t, np.ones(3, bool))
    tracks = Tracks(np.array([0, 1, 2, 0, 2]), np.array([0, 0, 0, 1, 1]), np.zeros((5, 2)), np.ones(5), 2)
    points = np.array([[0.5, 0.0, 0.5], [0.25, 0.0, 100.0]])
    ang = triangulation_angles_deg(points, poses, tracks)
    np.testing.assert_allclose(ang[0], 90.0, atol=1e-9)
    np.testing.assert_allclose(ang[1], 2 * np.degrees(np.arctan(0.25 / 100.0)), rtol=1e-9)


def test_refine_removes_injected_outliers():
    sc = make_scene(12, 40, noise_px=0.5, k1=-0.05, seed=21)
    tracks, bad = with_outliers(sc.tracks, 0.08, seed=22)
    poses, cameras, X = perturb(sc, seed=23)
    cfg = RefineConfig(ba=BAConfig(loss="cauchy"), max_error_px=(4.0, 2.0))
    res = refine(poses, cameras, sc.camera_of_image, X, tracks, cfg)

    # which input observations survived: (image, input point) pairs are unique
    key_in = tracks.image_ids * tracks.num_points + tracks.point_ids
    key_out = res.tracks.image_ids * tracks.num_points + res.point_index[res.tracks.point_ids]
    survived = np.isin(key_in, key_out)
    assert not survived[bad].any()  # every injected outlier is gone
    assert survived[~bad].mean() > 0.9  # nearly all good observations are kept
    assert res.reprojection_error.shape == (res.tracks.num_observations,)
    assert res.reprojection_error.max() <= 2.5
    assert res.tracks.track_lengths().min() >= 2
    assert res.points.shape == (res.tracks.num_points, 3)
    assert len(res.rounds) == 3
    rot_err, centre_err = pose_errors(res.poses, sc)
    assert rot_err < 0.05 and centre_err < 1e-3
    assert abs(res.cameras.params[0, 0] / sc.cameras.params[0, 0] - 1) < 1e-3
    # the kept points match the truth after the similarity that aligns the cameras
    s, R, t = umeyama(res.poses.centers, sc.poses.centers)
    aligned = s * res.points @ R.T + t
    err = np.linalg.norm(aligned - sc.points[res.point_index], axis=1) / sc.extent
    assert np.median(err) < 1e-3 and err.max() < 1e-2


def _with_point_seen_by_0_and_1(sc, seen_at: np.ndarray, placed_at: np.ndarray) -> tuple[np.ndarray, Tracks]:
    """The scene's points and tracks plus one point at ``placed_at`` observed by cameras 0 and 1
    at the pixels where ``seen_at`` projects (pinhole)."""
    uv = []
    for i in (0, 1):
        xc = sc.poses.R[i] @ seen_at + sc.poses.t[i]
        uv.append(sc.cameras.params[0, :2] * xc[:2] / xc[2] + sc.cameras.params[0, 2:4])
    tr = sc.tracks
    tracks = Tracks(
        np.r_[tr.image_ids, [0, 1]],
        np.r_[tr.point_ids, [tr.num_points, tr.num_points]],
        np.r_[tr.uv, np.array(uv)],
        np.r_[tr.confidence, [1.0, 1.0]],
        tr.num_points + 1,
    )
    return np.r_[sc.points, placed_at[None]], tracks


def test_refine_drops_points_with_small_triangulation_angle():
    sc = make_scene(8, 30, noise_px=0.3, seed=24)
    tr = sc.tracks
    # a far point seen by two neighbouring cameras: tiny triangulation angle
    far = sc.poses.centers[0] + 1e4 * sc.poses.R[0][2]
    points, tracks = _with_point_seen_by_0_and_1(sc, far, far)
    res = refine(sc.poses, sc.cameras, sc.camera_of_image, points, tracks, RefineConfig(max_error_px=(4.0,)))
    assert tr.num_points not in res.point_index
    assert res.tracks.num_points == tr.num_points



@pytest.mark.parametrize("rounds", [(4.0,), ()])
def test_refine_drops_points_behind_their_cameras(rounds):
    """A point far behind two cameras, observed where the point as far in front would be: both
    reprojection errors are ~0 (x/z, y/z do not see the sign), yet no such observation exists.
    Dropped by the rounds' filter and, with no round, after the final adjustment, even with the
    angle test off; COLMAP's error of it would be infinite."""
    sc = make_scene(8, 30, noise_px=0.3, seed=24)
    d = sc.poses.R[0][2] + sc.poses.R[1][2]
    d /= np.linalg.norm(d)
    front, behind = sc.poses.centers[0] + 1e6 * d, sc.poses.centers[0] - 1e6 * d
    tr = sc.tracks
    points, tracks = _with_point_seen_by_0_and_1(sc, front, behind)
    assert not in_front(sc.poses, points, tracks)[-2:].any()
    cfg = RefineConfig(max_error_px=rounds, min_triangulation_angle_deg=0.0)
    res = refine(sc.poses, sc.cameras, sc.camera_of_image, points, tracks, cfg)
    assert tr.num_points not in res.point_index
    assert in_front(res.poses, res.points, res.tracks).all()
    assert res.reprojection_error.shape == (res.tracks.num_observations,)
    assert res.tracks.num_points == tr.num_points  # nothing else lost

def test_refine_reuses_adjustment_when_nothing_is_filtered():
    # clean observations: no round removes anything, so the second filtering round reuses the
    # first adjustment, and the final one (tighter tolerance) starts at it
    sc = make_scene(8, 30, noise_px=0.3, seed=25)
    poses, cameras, X = perturb(sc, seed=26)
    cfg = RefineConfig(max_error_px=(4.0, 2.0))
    res = refine(poses, cameras, sc.camera_of_image, X, sc.tracks, cfg)
    assert res.tracks.num_observations == sc.tracks.num_observations
    assert len(res.rounds) == 3
    assert res.rounds[1] is res.rounds[0] and res.rounds[0].converged
    assert res.rounds[0].iterations <= cfg.filter_max_iterations
    assert res.rounds[2] is not res.rounds[1]
    assert res.rounds[2].initial_cost == res.rounds[0].final_cost  # nothing re-triangulated
    assert res.rounds[2].final_cost <= res.rounds[2].initial_cost
    # the same optimum as one full adjustment from the start
    full = refine(poses, cameras, sc.camera_of_image, X, sc.tracks, RefineConfig(max_error_px=()))
    assert abs(res.rounds[-1].final_cost / full.rounds[-1].final_cost - 1) < 1e-6
    np.testing.assert_allclose(res.points, full.points, atol=1e-5 * sc.extent)
