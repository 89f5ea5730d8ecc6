"""Pose metrics respond correctly to known perturbations of the truth."""

from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.evaluation.ground_truth import GroundTruth
from glob3r_ns.evaluation.metrics import pairwise_errors, pose_auc, pose_metrics
from glob3r_ns.geometry import so3_exp
from glob3r_ns.types import CameraModel, Cameras, Poses


def _orbit_gt(n: int = 12, seed: int = 0) -> GroundTruth:
    """Cameras on a noisy circle of radius 4 looking at the origin."""
    rng = np.random.default_rng(seed)
    Rs, ts = [], []
    for k in range(n):
        a = 2 * np.pi * k / n
        c = np.array([4 * np.cos(a), 4 * np.sin(a), 0.5 * rng.standard_normal()])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world -> cam_from_world rotation
        Rs.append(R)
        ts.append(-R @ c)
    params = np.tile([500.0, 500.0, 320.0, 240.0, 0, 0, 0, 0], (n, 1))
    cams = Cameras(params=params, sizes=np.tile([640, 480], (n, 1)), model=CameraModel.PINHOLE)
    poses = Poses(R=np.stack(Rs), t=np.stack(ts), registered=np.ones(n, bool))
    return GroundTruth(
        names=[f"{k:04d}.png" for k in range(n)], poses=poses, cameras=cams, source=Path("synthetic")
    )


def _similarity(poses: Poses, s: float, Rw: np.ndarray, tw: np.ndarray) -> Poses:
    """Same cameras in a world x' = s Rw x + tw: R' = R Rw^T, t' = s t - R' tw."""
    R = poses.R @ Rw.T
    t = s * poses.t - np.einsum("nij,j->ni", R, tw)
    return Poses(R=R, t=t, registered=poses.registered.copy())


def test_similarity_of_truth_scores_perfect():
    gt = _orbit_gt()
    pred = _similarity(gt.poses, 3.7, so3_exp(np.array([0.3, -1.0, 2.0])), np.array([5.0, -2.0, 1.0]))
    names = [f"images/{n}" for n in gt.names]  # folder prefixes are ignored (basename match)
    m = pose_metrics(names, pred, gt, focal_pred=500.0)
    assert m.registration_rate == 1.0 and m.num_registered == 12
    for v in (m.rra1, m.rta1, m.rra5, m.rta15):
        assert v == 1.0
    assert m.auc5 > 1 - 1e-6 and m.auc30 > 1 - 1e-6
    assert m.ate_rmse < 1e-9 and m.ate_rmse_relative < 1e-9
    assert m.focal_error == pytest.approx(0.0, abs=1e-12)


def test_rotation_noise_lowers_rra1_only():
    gt = _orbit_gt()
    rng = np.random.default_rng(1)
    # 2 degrees about a random axis per camera, centres unchanged
    axes = rng.standard_normal((12, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    dR = so3_exp(axes * np.radians(2.0))
    R = dR @ gt.poses.R
    centers = gt.centers
    t = -np.einsum("nij,nj->ni", R, centers)
    m = pose_metrics(gt.names, Poses(R=R, t=t, registered=np.ones(12, bool)), gt)
    # relative rotation error of a pair is at most 2 + 2 = 4 degrees and typically ~2.8
    assert m.rra1 < 0.2
    assert m.rra5 == 1.0 and m.rra15 == 1.0
    assert m.ate_rmse < 1e-9  # centres are exact
    assert m.auc30 < 1.0 and m.auc30 > 0.8
    assert np.isnan(m.focal_error)


def test_missing_image_counts_as_failure():
    gt = _orbit_gt(n=10)
    keep = [k for k in range(10) if k != 3]
    names = [gt.names[k] for k in keep] + ["not_in_gt.png"]
    R = np.concatenate([gt.poses.R[keep], np.eye(3)[None]])
    t = np.concatenate([gt.poses.t[keep], np.zeros((1, 3))])
    m = pose_metrics(names, Poses(R=R, t=t, registered=np.ones(10, bool)), gt)
    assert m.num_images == 10 and m.num_registered == 9
    assert m.registration_rate == pytest.approx(0.9)
    # 9 of the 45 pairs contain image 3: they fail at every threshold
    assert m.rra15 == pytest.approx(36 / 45) and m.rta15 == pytest.approx(36 / 45)
    assert m.auc30 == pytest.approx(36 / 45, abs=1e-6)
    # an image present but flagged unregistered is the same as a missing one
    reg = np.ones(10, bool)
    reg[0] = False
    m2 = pose_metrics(gt.names, Poses(R=gt.poses.R, t=gt.poses.t, registered=reg), gt)
    assert m2.num_registered == 9 and m2.rra1 == pytest.approx(36 / 45)


def test_translation_direction_error_and_ate():
    gt = _orbit_gt()
    rng = np.random.default_rng(2)
    noise = 0.05 * rng.standard_normal((12, 3))
    centers = gt.centers + noise
    t = -np.einsum("nij,nj->ni", gt.poses.R, centers)
    m = pose_metrics(gt.names, Poses(R=gt.poses.R, t=t, registered=np.ones(12, bool)), gt)
    assert m.rra1 == 1.0  # rotations untouched
    assert m.rta1 < 1.0
    rmse_raw = np.sqrt(np.mean(np.sum(noise**2, 1)))
    # the identity is one admissible Sim(3), so the aligned error can only be smaller
    assert 0.3 * rmse_raw < m.ate_rmse <= rmse_raw + 1e-12
    extent = max(np.linalg.norm(a - b) for a in gt.centers for b in gt.centers)
    assert m.ate_rmse_relative == pytest.approx(m.ate_rmse / extent)


def test_focal_error_relative():
    gt = _orbit_gt()
    m = pose_metrics(gt.names, gt.poses, gt, focal_pred=550.0)
    assert m.focal_error == pytest.approx(0.1)
    per_image = np.full(12, 500.0)
    per_image[:6] = 450.0
    assert pose_metrics(gt.names, gt.poses, gt, focal_pred=per_image).focal_error == pytest.approx(0.05)


def test_pose_auc_known_values():
    e = np.array([0.0, 15.0, np.inf, 45.0])
    # exact integral: mean(max(0, 1 - e / 30)) = (1 + 0.5 + 0 + 0) / 4
    assert pose_auc(e, 30.0) == pytest.approx(0.375)
    # VGGSfM steps d = 1..30: e=0 passes all 30, e=15 passes d=16..30 (15 of 30)
    assert pose_auc(e, 30.0, step_deg=1.0) == pytest.approx((1 + 0.5) / 4)
    assert pose_auc(np.array([2.5]), 5.0) == pytest.approx(0.5)
    assert np.isnan(pose_auc(np.array([]), 5.0))


def test_pairwise_errors_shapes_and_infinities():
    gt = _orbit_gt(n=5)
    reg = np.array([True, True, False, True, True])
    errs = pairwise_errors(gt.names, Poses(R=gt.poses.R, t=gt.poses.t, registered=reg), gt)
    assert errs.i.shape == (10,) and np.all(errs.i < errs.j)
    bad = (errs.i == 2) | (errs.j == 2)
    assert np.all(np.isinf(errs.max_deg[bad])) and np.all(errs.max_deg[~bad] < 1e-5)


def test_bad_inputs_raise():
    gt = _orbit_gt(n=4)
    with pytest.raises(ValueError, match="unique"):
        pose_metrics(["0000.png"] * 4, gt.poses, gt)
    with pytest.raises(ValueError, match="names"):
        pose_metrics(gt.names[:3], gt.poses, gt)
