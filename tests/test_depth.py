"""Dense depth alignment: RANSAC scale of prior depth to sparse BA depths."""

import numpy as np

from glob3r_ns.depth import DepthAlignConfig, fit_depth_scale


def test_scale_recovered_with_outliers():
    rng = np.random.default_rng(0)
    true = rng.uniform(1.0, 10.0, 500)
    prior = true / 3.7 * (1 + 0.005 * rng.standard_normal(500))
    sparse = true.copy()
    bad = rng.random(500) < 0.3
    sparse[bad] *= rng.uniform(0.2, 3.0, bad.sum())
    fit = fit_depth_scale(prior, sparse, DepthAlignConfig())
    assert fit is not None
    assert abs(fit.scale - 3.7) / 3.7 < 0.005
    # most injected outliers are rejected, most clean samples kept
    assert fit.inliers[~bad].mean() > 0.95
    assert fit.inliers[bad].mean() < 0.15


def test_too_few_samples_gives_none():
    assert fit_depth_scale(np.ones(3), np.ones(3), DepthAlignConfig(min_inliers=10)) is None
    # invalid (zero) prior depths do not count
    prior = np.zeros(50)
    assert fit_depth_scale(prior, np.ones(50), DepthAlignConfig()) is None


def _fronto_parallel_scene(n_points: dict[int, int]):
    """Three cameras looking down +z at a plane z = 5 (identity rotations, centres along x);
    image i observes ``n_points[i]`` plane points. Returns (reconstruction, exact depth maps)."""
    from glob3r_ns.types import Cameras, Poses, Reconstruction, Tracks

    rng = np.random.default_rng(1)
    w, h, f = 64, 48, 50.0
    t = np.array([[-0.1 * i, 0.0, 0.0] for i in range(3)])
    poses = Poses(R=np.tile(np.eye(3), (3, 1, 1)), t=t, registered=np.ones(3, bool))
    cams = Cameras(params=np.array([[f, f, w / 2, h / 2, 0, 0, 0, 0]], float), sizes=np.array([[w, h]]))
    pts, img, uv = [], [], []
    for i, m in n_points.items():
        u = rng.uniform(4, w - 4, (m, 2))
        X = np.c_[(u - [w / 2, h / 2]) / f * 5.0, np.full(m, 5.0)] - t[i]  # world = camera - t
        pts.append(X)
        img.append(np.full(m, i))
        uv.append(u)
    P = np.concatenate(pts)
    tracks = Tracks(image_ids=np.concatenate(img), point_ids=np.arange(len(P)), uv=np.concatenate(uv),
                    confidence=np.ones(len(P)), num_points=len(P))
    recon = Reconstruction(names=[f"{i}.png" for i in range(3)], poses=poses, cameras=cams,
                           camera_of_image=np.zeros(3, np.int64), points=P, colors=np.zeros((len(P), 3), np.uint8),
                           tracks=tracks, reprojection_error=np.zeros(len(P)))
    return recon, np.full((h, w), 5.0, np.float32)


def test_frames_inherit_their_keyframes_scale():
    """The paper fits one scale per keyframe: a frame of the keyframe's window with too few sparse
    points of its own gets depth in scene units through its keyframe (else no depth)."""
    from glob3r_ns.depth import align_dense_depth, keyframe_scale_sources
    from glob3r_ns.types import FramePrior, Window, WindowPrediction

    recon, exact = _fronto_parallel_scene({0: 60, 1: 3, 2: 60})
    # window 0 = frames (0, 1), keyframe 0, its priors at scale 1/2; window 1 = frame 2 alone, scale 1/3
    preds = [
        WindowPrediction(Window(0, (0, 1)), (0,), [], {i: FramePrior(i, depth=exact / 2.0) for i in (0, 1)}),
        WindowPrediction(Window(1, (2,)), (2,), [], {2: FramePrior(2, depth=exact / 3.0)}),
    ]
    priors = {f: p for pred in preds for f, p in pred.priors.items()}
    assert keyframe_scale_sources(preds) == {1: 0}
    alone = align_dense_depth(recon, priors, DepthAlignConfig())
    assert 1 in alone.skipped and 1 not in alone.depth  # 3 points: no scale of its own
    inherited = align_dense_depth(recon, priors, DepthAlignConfig(), keyframe_scale_sources(preds))
    assert set(inherited.depth) == {0, 1, 2}
    for i in (0, 1, 2):
        np.testing.assert_allclose(inherited.depth[i], exact, rtol=1e-4)
