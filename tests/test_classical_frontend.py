"""Classical frontend on real images (skips without ../shared/data) and a synthetic rotation."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from glob3r_ns.frontends.base import Frontend
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig, _textured_box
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


def test_textured_box_crops_a_uniform_background():
    grey = np.full((300, 400), 255, np.uint8)
    grey[100:150, 200:260] = cv2.cvtColor(_textured(np.random.default_rng(1), 50, 60), cv2.COLOR_RGB2GRAY)
    # a level change is marked on the pixel after it: the box reaches one pixel past the patch
    assert _textured_box(grey, margin=16) == (200 - 16, 100 - 16, 261 + 16, 151 + 16)
    assert _textured_box(np.zeros((30, 40), np.uint8)) == (0, 0, 40, 30)  # uniform: whole image


def test_keypoints_are_in_working_resolution_pixels():
    """SIFT on a downscaled (and cropped) copy: keypoints come back in the input's +0.5 pixels.

    The same picture at 2x size, SIFT'd at the small size, must give twice the coordinates."""
    small = _textured(np.random.default_rng(2), 240, 320)
    canvas = np.full((300, 400, 3), 255, np.uint8)
    canvas[40:280, 50:370] = small  # uniform margin: exercises the crop too
    big = cv2.resize(canvas, (800, 600), interpolation=cv2.INTER_NEAREST)
    cfg = ClassicalFrontendConfig(max_features=500, sift_max_side=400)
    images = _image_set(Path("."), [canvas, big], ["a.png", "b.png"], False)
    fe = ClassicalFrontend(cfg)
    a, b = fe.features(images, 0).uv, fe.features(images, 1).uv
    assert a.shape[0] > 200
    # nearest keypoint of the big image for each small-image keypoint, in big pixels
    d = np.linalg.norm((2.0 * a)[:, None] - b[None], axis=2).min(1)
    assert np.median(d) < 0.2, np.median(d)


def _strip_set(n: int, step: int) -> ImageSet:
    """n crops of one wide textured picture, each shifted by ``step`` pixels: neighbours overlap."""
    wide = _textured(np.random.default_rng(3), 240, 320 + step * (n - 1))
    crops = [np.ascontiguousarray(wide[:, k * step : k * step + 320]) for k in range(n)]
    return _image_set(Path("."), crops, [f"{k}.png" for k in range(n)], False)


def test_exhaustive_candidates_are_nearest_neighbours_and_connected():
    images = _strip_set(7, 90)  # 320 px crops 90 px apart: k and k + 4 do not overlap
    fe = ClassicalFrontend(
        ClassicalFrontendConfig(max_features=600, screen_features=200, exhaustive_neighbours=2)
    )
    pairs = fe.candidate_pairs(images, tuple(range(7)))
    assert {(k, k + 1) for k in range(6)} <= set(pairs)  # chain neighbours always selected
    assert len(pairs) < 21 and all(b - a <= 2 for a, b in pairs)
    pred = fe.predict(images, Window(0, tuple(range(7))), ())
    matched = {(m.i, m.j) for m in pred.matches}
    # frames 0 and 6 have only two candidates, fewer than min_verified_partners (3): they try
    # their next partners; crops 3 apart still overlap by 50 px, 4 apart not at all
    assert all(b - a <= 3 for a, b in matched) and matched - set(pairs)
    assert {(k, k + 1) for k in range(6)} <= {(m.i, m.j) for m in pred.matches}
    # pairs that cannot be screened (fewer features than screen_features) all stay candidates
    unscreened = ClassicalFrontendConfig(max_features=600, screen_features=5000, exhaustive_neighbours=2)
    assert len(ClassicalFrontend(unscreened).candidate_pairs(images, tuple(range(7)))) == 21
    # with selection off every pair is a candidate
    every = ClassicalFrontend(ClassicalFrontendConfig(exhaustive_neighbours=0))
    assert len(every.candidate_pairs(images, tuple(range(7)))) == 21


@pytest.mark.slow
@pytest.mark.realdata
def test_lego_exhaustive_window_is_connected_and_mostly_right():
    """The symmetric, unordered lego orbit: one exhaustive window must connect all 40 images, with
    few wrong pairs and no flipped one left after verification and the triangle and closure
    checks."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.image_io import load_image_set

    root = DATA / "nerf_synthetic_lego"
    if not (root / "transforms.json").exists():
        pytest.skip(f"real data not found at {root}")
    images = load_image_set(root / "train", 1024, False, None)
    gt = load_ground_truth(root / "transforms.json")
    index = {name: k for k, name in enumerate(gt.names)}
    g = [index[Path(name).name] for name in images.names]
    n = len(images)
    pred = ClassicalFrontend().predict(images, Window(0, tuple(range(n))), ())
    errs = np.array(
        [
            float(rotation_angle_deg(m.R_ji @ (gt.poses.R[g[m.j]] @ gt.poses.R[g[m.i]].T).T))
            for m in pred.matches
        ]
    )
    ii, jj = [m.i for m in pred.matches], [m.j for m in pred.matches]
    graph = coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1
    assert len(pred.matches) >= 60
    # the focal is a prior here (orbits do not fix it), so correct pairs are off by a few degrees
    assert np.mean(errs > 30.0) < 0.1, np.sort(errs)[-10:]
    # flips (views from opposite sides matched on the symmetric structure) are rejected: by the
    # triangle check, or, on no triangle, by the closure check, which only keeps one where that
    # would split the window
    assert np.sum(errs > 90.0) == 0, np.sort(errs)[-10:]


def test_calibrated_five_point_pose_beats_the_projection_of_F_on_few_shallow_matches():
    """25 matches of a shallow scene (0.5 m of depth at 5 m, 0.7 px noise), as a wide-baseline pair
    of a hand-held capture gives: F (seven degrees of freedom) is poorly determined and the pose
    of its projection onto the essential manifold is off by up to several degrees; the calibrated
    five-point pose that ``_calibrated_pose`` keeps when it is better supported is closer (measured
    over 10 draws: median 1.47 -> 0.94 deg, worst 5.81 -> 1.61 deg)."""
    from glob3r_ns import two_view

    f, W, H = 600.0, 640, 480
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]])
    fe_err, kept_err = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        X = np.c_[rng.uniform(-1.5, 1.5, (25, 2)), rng.uniform(5, 5.5, 25)]
        R_ji = so3_exp(rng.normal(0, 0.3, 3))
        t_ji = rng.normal(0, 1, 3)
        t_ji /= np.linalg.norm(t_ji)
        xc = X @ R_ji.T + t_ji
        if xc[:, 2].min() < 1:
            continue
        ui, uj = X @ K.T, xc @ K.T
        ui = ui[:, :2] / ui[:, 2:] + rng.normal(0, 0.7, (25, 2))
        uj = uj[:, :2] / uj[:, 2:] + rng.normal(0, 0.7, (25, 2))
        F, inl = two_view.fundamental(ui, uj, 1.5, 0.999, 2000)
        xi = cv2.undistortPoints(ui[inl].reshape(-1, 1, 2), K, None).reshape(-1, 2)
        xj = cv2.undistortPoints(uj[inl].reshape(-1, 1, 2), K, None).reshape(-1, 2)
        U, _, Vt = np.linalg.svd(K.T @ F @ K)
        fe = two_view.recover_pose(U @ np.diag([1.0, 1.0, 0.0]) @ Vt, xi, xj)
        R, _, keep = ClassicalFrontend()._calibrated_pose(fe, xi, xj, 3.0 / f)
        fe_err.append(float(rotation_angle_deg(fe[0] @ R_ji.T)))
        kept_err.append(float(rotation_angle_deg(R @ R_ji.T)))
        assert keep.dtype == bool and keep.shape == (xi.shape[0],) and keep.mean() > 0.8
    assert len(kept_err) >= 8
    assert np.median(kept_err) < 0.7 * np.median(fe_err), (kept_err, fe_err)
    assert max(kept_err) < 2.5 and max(kept_err) < max(fe_err), (kept_err, fe_err)
