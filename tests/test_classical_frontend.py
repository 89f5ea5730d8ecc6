"""Classical frontend on real images (skips without ../shared/data) and a synthetic rotation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from glob3r_ns.frontends.base import Frontend
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.geometry import angle_between_deg, rotation_angle_deg, so3_exp
from glob3r_ns.types import Cameras, ImageSet, Window

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FOUNTAIN = DATA / "strecha_fountain_p11_x4"

torch.set_num_threads(1)
cv2.setNumThreads(1)
_FAST = ClassicalFrontendConfig(max_features=2000)  # keeps the real-data tests quick on 2 cores


def _image_set(
    root: Path, images: list[np.ndarray], names: list[str], ordered: bool, cameras=None
) -> ImageSet:
    n = len(images)
    sizes = np.array([[im.shape[1], im.shape[0]] for im in images])
    return ImageSet(root, names, images, sizes, np.ones(n), ordered, np.zeros(n, np.int64), cameras)


def _fountain(indices: list[int], known: bool, ordered: bool = False):
    if not (FOUNTAIN / "transforms.json").exists():
        pytest.skip(f"real data not found at {FOUNTAIN}")
    meta = json.loads((FOUNTAIN / "transforms.json").read_text())
    frames = sorted(meta["frames"], key=lambda f: f["file_path"])
    frames = [frames[k] for k in indices]
    images = [cv2.cvtColor(cv2.imread(str(FOUNTAIN / f["file_path"])), cv2.COLOR_BGR2RGB) for f in frames]
    poses = []
    for f in frames:
        c2w = np.array(f["transform_matrix"], dtype=np.float64)
        c2w[:3, 1:3] *= -1.0  # OpenGL -> OpenCV camera axes
        R = c2w[:3, :3].T
        poses.append((R, -R @ c2w[:3, 3]))
    f0 = frames[0]
    cams = None
    if known:
        params = np.array([[f0["fl_x"], f0["fl_y"], f0["cx"], f0["cy"], 0, 0, 0, 0]], dtype=np.float64)
        cams = Cameras(params, np.array([[f0["w"], f0["h"]]]))
    return _image_set(FOUNTAIN, images, [f["file_path"] for f in frames], ordered, cams), poses, f0["fl_x"]


def _gt_relative(poses, i, j):
    (Ri, ti), (Rj, tj) = poses[i], poses[j]
    R_ji = Rj @ Ri.T
    return R_ji, tj - R_ji @ ti


def test_protocol():
    assert isinstance(ClassicalFrontend(), Frontend)


@pytest.mark.realdata
def test_fountain_pair_known_intrinsics():
    images, poses, _ = _fountain([0, 1], known=True)
    fe = ClassicalFrontend()
    pred = fe.predict(images, Window(0, (0, 1)), ())
    assert pred.keyframes == (0, 1) and len(pred.matches) == 1
    m = pred.matches[0]
    R_gt, t_gt = _gt_relative(poses, m.i, m.j)
    assert float(rotation_angle_deg(m.R_ji.T @ R_gt)) < 2.0
    assert float(angle_between_deg(m.t_ji, t_gt)) < 5.0
    assert m.num_inliers >= 100 and m.kp_i.shape == m.kp_j.shape == (m.num_inliers,)
    # the F matrix is consistent with the returned pixels: uv_j^T F uv_i ~ 0 (pixels)
    hi, hj = np.c_[m.uv_i, np.ones(len(m.uv_i))], np.c_[m.uv_j, np.ones(len(m.uv_j))]
    line = hi @ m.F.T
    dist = np.abs(np.sum(hj * line, 1)) / np.linalg.norm(line[:, :2], axis=1)
    assert np.median(dist) < 1.0
    assert np.all((m.confidence >= 0) & (m.confidence <= 1))
    np.testing.assert_allclose(pred.priors[0].K, images.known_cameras.K(0))


@pytest.mark.realdata
def test_fountain_self_calibrated():
    images, poses, f_gt = _fountain([0, 1, 2, 3], known=False)
    fe = ClassicalFrontend(_FAST)
    pred = fe.predict(images, Window(0, (0, 1, 2, 3)), ())
    assert len(pred.matches) >= 5
    f = pred.priors[0].K[0, 0]
    assert abs(f - f_gt) / f_gt < 0.1, f"focal {f:.1f} vs ground truth {f_gt:.1f}"
    errs = [float(rotation_angle_deg(m.R_ji.T @ _gt_relative(poses, m.i, m.j)[0])) for m in pred.matches]
    assert np.median(errs) < 2.0 and max(errs) < 4.0, errs


@pytest.mark.realdata
def test_fountain_keyframe_windows_reuse_features():
    images, _, _ = _fountain([0, 1, 2, 3, 4], known=True, ordered=True)
    fe = ClassicalFrontend(_FAST)
    p0 = fe.predict(images, Window(0, (0, 1, 2)), ())
    p1 = fe.predict(images, Window(1, (1, 2, 3, 4)), p0.keyframes)
    assert p0.keyframes[0] == 0 and set(p0.keyframes) & {1, 2}  # a keyframe in the overlap
    assert set(p0.keyframes) & set(p1.keyframes)
    for p in (p0, p1):
        for m in p.matches:
            assert m.i in p.keyframes and m.j in p.window.frames and m.i != m.j
    # the same pair seen in both windows gives the same keypoint ids (features are cached)
    a = {(m.i, m.j): m for m in p0.matches}
    b = {(m.i, m.j): m for m in p1.matches}
    for key in set(a) & set(b):
        np.testing.assert_array_equal(a[key].kp_i, b[key].kp_i)
    for p in (p0, p1):
        for m in p.matches:
            assert m.kp_i.max() < fe.features(images, m.i).uv.shape[0]
            np.testing.assert_array_equal(m.uv_i, fe.features(images, m.i).uv[m.kp_i])


def _textured(rng, h=480, w=640) -> np.ndarray:
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    for _ in range(300):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 25)), c, -1)
    return img


def test_pure_rotation_is_flagged():
    """A camera rotating about its centre: warp by H = K R K^-1; translation must be flagged unknown."""
    rng = np.random.default_rng(0)
    img = _textured(rng)
    h, w = img.shape[:2]
    K = np.array([[500.0, 0, w / 2], [0, 500.0, h / 2], [0, 0, 1]])
    R = so3_exp(np.array([0.02, 0.08, 0.01]))
    # pixel convention: H maps +0.5 pixels; OpenCV warps integer-centred pixels, shift by 0.5
    S = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    H = K @ R @ np.linalg.inv(K)
    warped = cv2.warpPerspective(img, np.linalg.inv(S) @ H @ S, (w, h), flags=cv2.INTER_LINEAR)
    cams = Cameras(np.array([[500.0, 500.0, w / 2, h / 2, 0, 0, 0, 0]]), np.array([[w, h]]))
    images = _image_set(Path("."), [img, warped], ["a.png", "b.png"], False, cams)
    pred = ClassicalFrontend(ClassicalFrontendConfig(max_features=2000)).predict(
        images, Window(0, (0, 1)), ()
    )
    assert len(pred.matches) == 1
    m = pred.matches[0]
    assert np.all(m.t_ji == 0.0)
    assert float(rotation_angle_deg(m.R_ji.T @ R)) < 0.2
