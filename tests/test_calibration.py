"""Self-calibration of a shared focal from fundamental matrices of known geometry."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from glob3r_ns.calibration import calibration_matrix, estimate_shared_focal, focal_cost
from glob3r_ns.geometry import skew, so3_exp
from glob3r_ns.synthetic import look_at

W, H = 800, 600


def _random_pairs(rng, n_pairs, f):
    """(F, points_i, points_j) for random two-view geometries with a shared K (principal point at centre)."""
    K = calibration_matrix(f, W, H)
    out = []
    while len(out) < n_pairs:
        R = so3_exp(rng.normal(0, 0.25, 3))
        t = rng.normal(0, 1, 3)
        t /= np.linalg.norm(t)
        X = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(4, 8, 200)]  # points in front of camera i
        Xj = X @ R.T + t
        if np.any(Xj[:, 2] < 0.5):
            continue
        ui = (X @ K.T)[:, :2] / X[:, 2:]
        uj = (Xj @ K.T)[:, :2] / Xj[:, 2:]
        Kinv = np.linalg.inv(K)
        F = Kinv.T @ skew(t) @ R @ Kinv
        out.append((F, ui, uj))
    return out


@pytest.mark.parametrize("f", [400.0, 700.0, 1500.0])
def test_noise_free_focal_recovered(f):
    rng = np.random.default_rng(0)
    pairs = _random_pairs(rng, 10, f)
    est, determined = estimate_shared_focal([p[0] for p in pairs], None, W, H)
    assert determined
    assert abs(est - f) / f < 1e-3
    assert focal_cost(f, np.array([p[0] for p in pairs]), np.ones(10), W, H) < 1e-8


def test_noisy_focal_recovered_with_outlier_pairs():
    rng = np.random.default_rng(1)
    f = 900.0
    F_list, weights = [], []
    for _, ui, uj in _random_pairs(rng, 15, f):
        F, _ = cv2.findFundamentalMat(
            ui + rng.normal(0, 0.5, ui.shape), uj + rng.normal(0, 0.5, uj.shape), cv2.FM_8POINT
        )
        F_list.append(F)
        weights.append(200.0)
    for _ in range(2):  # two wrong pairs (random rank-2 matrices) with low weight
        M = rng.normal(size=(3, 3))
        U, S, Vt = np.linalg.svd(M)
        F_list.append(U @ np.diag([S[0], S[1], 0]) @ Vt)
        weights.append(40.0)
    est, _ = estimate_shared_focal(F_list, weights, W, H)
    assert abs(est - f) / f < 0.05


def test_errors():
    with pytest.raises(ValueError):
        estimate_shared_focal([], None, W, H)
    with pytest.raises(ValueError):
        estimate_shared_focal([np.eye(3)], [1.0, 2.0], W, H)


def _look_at_origin(c):
    z = -c / np.linalg.norm(c)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ c


def test_orbit_is_degenerate_and_prior_decides():
    """Cameras whose optical axes meet in one point give E(f) with equal singular values for any f."""
    rng = np.random.default_rng(2)
    f = 1000.0
    Kinv = np.linalg.inv(calibration_matrix(f, W, H))
    cams = []
    for _ in range(8):
        a, e = rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 1.0)
        cams.append(
            _look_at_origin(4.0 * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)]))
        )
    F_list = []
    for i in range(8):
        for j in range(i + 1, 8):
            R = cams[j][0] @ cams[i][0].T
            t = cams[j][1] - R @ cams[i][1]
            F_list.append(Kinv.T @ skew(t) @ R @ Kinv)
    F = np.array(F_list)
    for trial in (300.0, 1000.0, 3000.0):  # flat data term
        assert focal_cost(trial, F, np.ones(len(F)), W, H) < 1e-9
    est, _ = estimate_shared_focal(F_list, None, W, H, prior_factor=1.2)
    assert abs(est - 1.2 * max(W, H)) < 1.0


def test_noisy_orbit_falls_back_to_the_prior():
    """With noise, a flat data term would pick an arbitrary focal; degenerate pairs are not
    informative, so the estimate is the prior (bundle adjustment frees it later)."""
    rng = np.random.default_rng(3)
    f = 1000.0
    K = calibration_matrix(f, W, H)
    cams = []
    for k in range(8):
        a = 0.15 * k
        cams.append(_look_at_origin(4.0 * np.array([np.cos(a), np.sin(a), 0.4])))
    X = rng.uniform(-1, 1, (300, 3))
    F_list = []
    for i in range(8):
        for j in range(i + 1, 8):
            uv = []
            for R, t in (cams[i], cams[j]):
                x = (X @ R.T + t) @ K.T
                uv.append(x[:, :2] / x[:, 2:] + rng.normal(0, 0.5, (300, 2)))
            F, _ = cv2.findFundamentalMat(uv[0], uv[1], cv2.FM_8POINT)
            F_list.append(F)
    assert estimate_shared_focal(F_list, None, W, H, prior_factor=1.2) == (pytest.approx(1.2 * max(W, H)), False)


def _collection(rng, focals, sizes, jitter: float, noise_px: float):
    """Pairs (cam_i, cam_j, F, inliers) of a photo collection: one camera per image, cameras on a
    ring of radius 6 looking at points near the origin (targets jittered by ``jitter``)."""
    n = len(focals)
    X = rng.uniform(-1.5, 1.5, (400, 3))
    poses = []
    for k in range(n):
        a = 2 * np.pi * k / n + rng.normal(0, 0.1)
        centre = np.array([6 * np.sin(a), -6 * np.cos(a), rng.normal(0, 0.5)])  # world z up
        poses.append(look_at(centre, rng.normal(0, jitter, 3) * (jitter > 0), rng.normal(0, 0.1)))
    Ks = [calibration_matrix(f, w, h) for f, (w, h) in zip(focals, sizes, strict=True)]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            if min(abs(i - j), n - abs(i - j)) > 2:  # neighbours on the ring see the same side
                continue
            (Ri, ti), (Rj, tj) = poses[i], poses[j]
            R, t = Rj @ Ri.T, tj - Rj @ Ri.T @ ti
            if noise_px == 0:
                F = np.linalg.inv(Ks[j]).T @ skew(t) @ R @ np.linalg.inv(Ks[i])
            else:
                ui = (X @ Ri.T + ti) @ Ks[i].T
                uj = (X @ Rj.T + tj) @ Ks[j].T
                ui = ui[:, :2] / ui[:, 2:] + rng.normal(0, noise_px, (400, 2))
                uj = uj[:, :2] / uj[:, 2:] + rng.normal(0, noise_px, (400, 2))
                F, _ = cv2.findFundamentalMat(ui, uj, cv2.FM_8POINT)
            out.append((i, j, F, 400.0))
    return out


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_focals_of_one_image_cameras_recovered_across_cameras(noise_px):
    """A photo collection with a camera per image (zoomed photos, 0.4x to 2.5x the image size):
    no camera has a pair of its own, the pairs between cameras determine every focal."""
    from glob3r_ns.calibration import calibrate_across_cameras

    rng = np.random.default_rng(1)
    focals = np.array([420.0, 2600.0, 900.0, 1500.0, 700.0, 2100.0, 1100.0, 560.0])
    sizes = np.array([(1000, 700), (700, 1000), (1024, 683), (800, 800)] * 2)
    pairs = _collection(rng, focals, sizes, jitter=1.0, noise_px=noise_px)
    start = 1.2 * sizes.max(1)  # COLMAP's prior: up to 5x off the truth here
    est, found = calibrate_across_cameras(
        start, np.zeros(8, bool), sizes, [p[0] for p in pairs], [p[1] for p in pairs], [p[2] for p in pairs],
        [p[3] for p in pairs],
    )
    assert found.all()
    tol = 1e-3 if noise_px == 0 else 0.05
    assert np.max(np.abs(est / focals - 1)) < tol, est / focals
    # a camera already determined is kept as it is
    est2, _ = calibrate_across_cameras(
        np.r_[500.0, start[1:]], np.r_[True, np.zeros(7, bool)], sizes, [p[0] for p in pairs],
        [p[1] for p in pairs], [p[2] for p in pairs],
    )
    assert est2[0] == 500.0


def test_one_free_camera_is_solved_against_determined_ones():
    """A single camera left to determine (the others fixed by their own pairs, as when two sets of
    photos of different sizes meet): its focal comes from the pairs across cameras. A one-variable
    least squares with a Jacobian sparsity crashed in SciPy's trust-region subproblem (IndexError)
    on such a capture."""
    from glob3r_ns.calibration import calibrate_across_cameras

    rng = np.random.default_rng(3)
    focals = np.array([420.0, 2600.0, 900.0, 1500.0, 700.0, 2100.0, 1100.0, 560.0])
    sizes = np.array([(1000, 700), (700, 1000), (1024, 683), (800, 800)] * 2)
    pairs = _collection(rng, focals, sizes, jitter=1.0, noise_px=0.5)
    determined = np.ones(8, bool)
    determined[3] = False
    start = focals.copy()
    start[3] = 1.2 * sizes[3].max()  # 0.64x the truth
    est, found = calibrate_across_cameras(
        start, determined, sizes, [p[0] for p in pairs], [p[1] for p in pairs], [p[2] for p in pairs],
        [p[3] for p in pairs],
    )
    assert found.all()
    assert np.array_equal(est[determined], focals[determined])
    assert abs(est[3] / focals[3] - 1) < 0.05, est[3] / focals[3]


def test_focals_across_cameras_only_up_to_scale_when_the_optical_axes_meet():
    """Every camera looking at one point (an orbit): the pairs fix the focals' ratios, not their
    common scale; none is reported determined, and the scale stays the start's."""
    from glob3r_ns.calibration import calibrate_across_cameras

    rng = np.random.default_rng(2)
    focals = np.array([500.0, 900.0, 1300.0, 700.0, 1100.0, 600.0])
    sizes = np.array([(800, 600)] * 6)
    pairs = _collection(rng, focals, sizes, jitter=0.0, noise_px=0.0)
    start = np.full(6, 960.0)
    est, found = calibrate_across_cameras(
        start, np.zeros(6, bool), sizes, [p[0] for p in pairs], [p[1] for p in pairs], [p[2] for p in pairs]
    )
    assert not found.any()
    ratio = est / focals
    assert np.max(np.abs(ratio / ratio.mean() - 1)) < 5e-3, ratio
    assert abs(np.exp(np.mean(np.log(est))) / 960.0 - 1) < 1e-9
