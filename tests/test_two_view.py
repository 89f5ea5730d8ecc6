"""Two-view estimators on degenerate input, and planar pairs through the homography."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from glob3r_ns import two_view
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.geometry import angle_between_deg, rotation_angle_deg, so3_exp
from glob3r_ns.types import Cameras, ImageSet

cv2.setNumThreads(1)
K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])


def _degenerate_pairs(rng: np.random.Generator) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, uv_i, uv_j) pixel pairs that no estimator can fit a model to."""
    cases = []
    for k in range(5):
        s = rng.uniform(0, 300, 60)
        line = np.stack([s, 0.4 * s + rng.uniform(0, 50)], 1)  # collinear in both images
        cases.append((f"collinear{k}", line, line[rng.permutation(60)] * 1.1))
        one = np.tile(rng.uniform(0, 300, (1, 2)), (50, 1))  # all identical points
        cases.append((f"identical{k}", one, one + 3.0))
        few = rng.uniform(0, 300, (3, 2))  # fewer than every minimal sample (4)
        cases.append((f"few{k}", few, few + rng.normal(0, 1, few.shape)))
        dup = np.repeat(rng.uniform(0, 300, (2, 2)), 40, axis=0)  # two distinct points, duplicated
        cases.append((f"duplicates{k}", dup, dup[::-1].copy()))
        bad = rng.uniform(0, 300, (40, 2))
        bad[rng.integers(0, 40)] = np.nan
        cases.append((f"nan{k}", bad, rng.uniform(0, 300, (40, 2))))
    cases.append(("empty", np.zeros((0, 2)), np.zeros((0, 2))))
    return cases


def test_every_estimator_returns_none_on_degenerate_pairs():
    rng = np.random.default_rng(0)
    for name, a, b in _degenerate_pairs(rng):
        xa, xb = (a - K[:2, 2]) / K[0, 0], (b - K[:2, 2]) / K[0, 0]
        assert two_view.fundamental(a, b, 1.5, 0.999, 2000) is None, name
        assert two_view.essential(xa, xb, 0.005, 0.999, 2000) is None, name
        assert two_view.homography(a, b, 1.5) is None, name
        E = np.diag([1.0, 1.0, 0.0])
        assert two_view.recover_pose(E, xa, xb) is None, name
        assert two_view.pose_from_homography(np.eye(3), xa, xb, 0.005) is None, name


def test_estimators_never_raise_on_random_near_degenerate_pairs():
    """Random mixes of a few good points with duplicates, collinear runs and outliers: each
    estimator returns None or a finite model of the right shape, never raises."""
    rng = np.random.default_rng(1)
    for _ in range(60):
        m = int(rng.integers(4, 30))
        a = rng.uniform(0, 300, (m, 2))
        kind = rng.integers(0, 3)
        if kind == 0:
            a[m // 2 :] = a[0]  # half duplicates of one point
        elif kind == 1:
            a[:, 1] = 0.5 * a[:, 0] + rng.normal(0, 1e-3, m)  # almost collinear
        b = a + rng.normal(0, 2.0, a.shape) + (rng.uniform(-20, 20, (1, 2)) if rng.random() < 0.5 else 0)
        xa, xb = (a - K[:2, 2]) / K[0, 0], (b - K[:2, 2]) / K[0, 0]
        for out in (
            two_view.fundamental(a, b, 1.5, 0.999, 500),
            two_view.essential(xa, xb, 0.005, 0.999, 500),
            two_view.homography(a, b, 1.5),
        ):
            if out is not None:
                assert out[0].shape == (3, 3) and np.all(np.isfinite(out[0])) and out[1].shape == (m,)
        rp = two_view.recover_pose(np.diag([1.0, 1.0, 0.0]), xa, xb)
        assert rp is None or (np.all(np.isfinite(rp[0])) and rp[2].shape == (m,))


def _plane_pair(rng, R, t, n, d, num=300, off_plane=0.0):
    """Normalised points of a plane n^T X = d (camera i), seen from cam_j_from_cam_i (R, t), with
    ``off_plane`` of them moved off the plane; 0.3 px noise at K's focal."""
    X = []
    while len(X) < num:
        x = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.4, 0.4), 1.0])
        depth = d / (n @ x)
        if depth > 0:
            X.append(x * depth * (1.0 + (rng.uniform(-0.3, 0.3) if rng.random() < off_plane else 0.0)))
    X = np.array(X)
    Xj = X @ R.T + t
    xi, xj = X[:, :2] / X[:, 2:], Xj[:, :2] / Xj[:, 2:]
    keep = Xj[:, 2] > 0
    noise = 0.3 / K[0, 0]
    return xi[keep] + rng.normal(0, noise, xi[keep].shape), xj[keep] + rng.normal(0, noise, xj[keep].shape)


@pytest.mark.parametrize("tilt_deg", [0.0, 25.0])
def test_pose_from_homography_recovers_rotation_translation_and_normal(tilt_deg):
    rng = np.random.default_rng(2)
    n = so3_exp(np.radians([tilt_deg, 0.0, 0.0])) @ np.array([0.0, 0.0, 1.0])
    R, t = so3_exp(np.radians([1.0, -6.0, 0.5])), np.array([0.8, 0.1, 0.15])
    # a tilted plane alone is ambiguous (two physical solutions); 30 % off-plane points decide
    xi, xj = _plane_pair(rng, R, t, n, 4.0, off_plane=0.0 if tilt_deg == 0 else 0.3)
    uvi, uvj = xi * K[0, 0] + K[:2, 2], xj * K[0, 0] + K[:2, 2]
    H, _ = two_view.homography(uvi, uvj, 1.5 if tilt_deg == 0 else 4.0)
    M = np.linalg.inv(K) @ H @ K
    R_h, t_h, n_h, support = two_view.pose_from_homography(M, xi, xj, 2.0 / K[0, 0])
    assert rotation_angle_deg(R_h.T @ R) < 0.5
    assert angle_between_deg(t_h, t) < 3.0
    assert angle_between_deg(n_h, n) < 3.0
    assert support.mean() > 0.9


def _textured(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    img = np.zeros((h, w), np.float32)
    for s in (4, 8, 16, 32):
        noise = rng.uniform(0, 255, (h // s + 2, w // s + 2)).astype(np.float32)
        img += cv2.resize(noise, (w + 2 * s, h + 2 * s), interpolation=cv2.INTER_CUBIC)[s : s + h, s : s + w]
    img = (img - img.min()) / (img.max() - img.min()) * 255
    return np.repeat(img[..., None], 3, axis=2).astype(np.uint8)


def _plane_images(R: np.ndarray, t: np.ndarray, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera i sees a fronto-parallel textured plane at depth d; camera j (cam_j_from_cam_i R, t)
    sees it through the plane's homography K (R + t n^T / d) K^-1."""
    rng = np.random.default_rng(3)
    big = _textured(rng, 480, 640)  # the plane's texture, larger than the view: no border in j
    Hc = np.array([[1.0, 0, 160], [0, 1.0, 120], [0, 0, 1]])  # view i = centre crop of the texture
    img_i = cv2.warpPerspective(big, np.linalg.inv(Hc), (320, 240), flags=cv2.INTER_LINEAR)
    H = K @ (R + np.outer(t, [0.0, 0.0, 1.0]) / d) @ np.linalg.inv(K)
    img_j = cv2.warpPerspective(big, H @ np.linalg.inv(Hc), (320, 240), flags=cv2.INTER_LINEAR)
    return img_i, img_j


@pytest.mark.parametrize("known", [True, False])
def test_plane_only_pair_registers_through_the_homography(known):
    R, t = so3_exp(np.radians([0.5, 4.0, 0.3])), np.array([-0.5, 0.05, 0.1])
    img_i, img_j = _plane_images(R, t, 4.0)
    cams = Cameras(np.array([[300.0, 300.0, 160.0, 120.0, 0, 0, 0, 0]]), np.array([[320, 240]]))
    images = ImageSet(
        Path("."),
        ["a.png", "b.png"],
        [img_i, img_j],
        np.array([[320, 240]] * 2),
        np.ones(2),
        False,
        np.zeros(2, np.int64),
        cams if known else None,
    )
    fe = ClassicalFrontend(ClassicalFrontendConfig(max_features=1000))
    g = fe.pair(images, 0, 1)
    assert g is not None and g.h_ratio >= 0.8
    Ks = {0: K} if not known else fe.intrinsics(images)  # uncalibrated: the focal is given here
    m = fe._pose(images, g, Ks)
    assert m is not None and m.num_inliers >= 0.9 * g.idx_i.shape[0]
    assert rotation_angle_deg(m.R_ji.T @ R) < 0.5
    assert angle_between_deg(m.t_ji, t) < 5.0


def test_a_failing_estimator_drops_or_rescues_the_pair_never_raises(monkeypatch):
    """OpenCV's USAC assertion inside findFundamentalMat (seen on dense sequences) must not
    escape: the planar pair is kept by its homography instead, and a pair no estimator can fit is
    dropped."""
    R, t = so3_exp(np.radians([0.0, 3.0, 0.0])), np.array([-0.4, 0.0, 0.0])
    img_i, img_j = _plane_images(R, t, 4.0)
    images = ImageSet(
        Path("."),
        ["a.png", "b.png"],
        [img_i, img_j],
        np.array([[320, 240]] * 2),
        np.ones(2),
        False,
        np.zeros(2, np.int64),
        None,
    )

    def fail(*args, **kwargs):
        raise cv2.error("(-215:Assertion failed) !model.empty() in function 'setModelParameters'")

    monkeypatch.setattr(cv2, "findFundamentalMat", fail)
    fe = ClassicalFrontend(ClassicalFrontendConfig(max_features=1000))
    g = fe.pair(images, 0, 1)
    assert g is not None and g.F is None and g.h_ratio == 1.0
    m = fe._pose(images, g, {0: K})
    assert m is not None and rotation_angle_deg(m.R_ji.T @ R) < 0.5 and angle_between_deg(m.t_ji, t) < 5.0
    monkeypatch.setattr(cv2, "findHomography", fail)
    assert ClassicalFrontend(ClassicalFrontendConfig(max_features=1000)).pair(images, 0, 1) is None


FIXTURES = Path(__file__).resolve().parent / "fixtures"


def test_pairs_that_crash_usac_are_kept_by_their_homography():
    """Putative matches of frames (48, 49) and (98, 99) of the synthetic scene rendered as a dense
    sequence (``SyntheticConfig(num_images=100, trajectory="orbit", arc_deg=100, supersample=1)``,
    1 deg apart): OpenCV 4.10's USAC-MAGSAC raises ``!model.empty()`` on them. The wrapper returns
    None and the pair is still explained by a homography (a near-rotation pair)."""
    data = np.load(FIXTURES / "usac_crash_pairs.npz")
    for key in ("48_49", "98_99"):
        uv_i, uv_j = data[f"uv_i_{key}"].astype(np.float64), data[f"uv_j_{key}"].astype(np.float64)
        fit = two_view.fundamental(uv_i, uv_j, 1.5, 0.999, 2000)
        assert fit is None or fit[0].shape == (3, 3)
        _, inliers = two_view.homography(uv_i, uv_j, 1.5)
        assert inliers.mean() > 0.8


@pytest.mark.parametrize("ratio,size,confidence", [(0.8, 4, 0.999), (0.5, 7, 0.99), (0.3, 4, 0.999)])
def test_ransac_iterations_are_the_fewest_that_reach_the_confidence(ratio, size, confidence):
    n = two_view.ransac_iterations(ratio, size, confidence)
    miss = 1.0 - ratio**size  # a sample holds an outlier
    assert miss**n <= 1.0 - confidence < miss ** (n - 1)
    assert two_view.ransac_iterations(1.0, size, confidence) == 1
    with pytest.raises(ValueError):
        two_view.ransac_iterations(0.0, size, confidence)
