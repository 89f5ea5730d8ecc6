"""The learned frontend on tiny random models: valid predictions, conventions, coverage, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from glob3r_ns.frontends.base import Frontend
from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.frontends.pi3x import (
    Pi3XClassicalFrontend,
    Pi3XFrontend,
    Pi3XFrontendConfig,
    WindowGeometry,
    coverage,
    estimate_intrinsics,
    make_pi3x_frontend,
)
from glob3r_ns.models.checkpoint import CheckpointError
from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig
from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig
from glob3r_ns.synthetic import SyntheticConfig, render_scene
from glob3r_ns.types import ImageSet, Window

torch.set_num_threads(1)


def _image_set(width: int, height: int, n: int = 4) -> ImageSet:
    scene = render_scene(
        SyntheticConfig(num_images=n, width=width, height=height, supersample=1, arc_deg=15.0)
    )
    sizes = np.array([[width, height]] * n)
    return ImageSet(Path("."), scene.names, scene.images, sizes, np.ones(n), True, np.zeros(n, int))


@pytest.fixture(scope="module")
def tiny_models() -> tuple[Pi3X, MatchingHead]:
    torch.manual_seed(0)
    return Pi3X(Pi3XConfig.tiny()).eval(), MatchingHead(MatchingHeadConfig.tiny()).eval()


def test_dense_frontend_returns_valid_predictions(tiny_models) -> None:
    backbone, head = tiny_models
    images = _image_set(84, 63)  # working resolution differs from the model's 56 x 42
    cfg = Pi3XFrontendConfig(
        device="cpu",
        pixel_limit=56 * 42,
        warp_confidence=0.0,
        depth_confidence=0.0,
        min_matches=1,
        points_per_keyframe=64,
    )
    frontend = Pi3XFrontend(backbone, head, cfg)
    assert isinstance(frontend, Frontend)
    window = Window(index=0, frames=(0, 1, 2, 3))
    pred = frontend.predict(images, window, previous_keyframes=())
    assert pred.window == window and pred.keyframes[0] == 0 and set(pred.keyframes) <= set(window.frames)
    assert set(pred.priors) == set(window.frames)
    for f, prior in pred.priors.items():
        assert prior.frame == f and prior.depth.shape == (63, 84) and prior.depth.dtype == np.float32
        assert prior.depth_confidence.shape == (63, 84) and (prior.depth > 0).all()
        R = prior.cam_from_world[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
        assert prior.K[0, 2] == pytest.approx(42.0) and prior.K[1, 2] == pytest.approx(31.5)  # centre, scaled
    np.testing.assert_allclose(pred.priors[0].cam_from_world, np.eye(4), atol=1e-6)  # window frame = camera 0
    assert pred.matches
    for m in pred.matches:
        assert m.i in pred.keyframes and m.j in window.frames and m.i != m.j and m.metric
        assert len(m.kp_i) == len(m.kp_j) == len(m.uv_i) == len(m.uv_j) == len(m.confidence) == m.num_inliers
        assert m.num_inliers <= 64 and len(np.unique(m.kp_j)) == len(m.kp_j)
        for kp, uv in ((m.kp_i, m.uv_i), (m.kp_j, m.uv_j)):
            assert ((uv >= 0) & (uv < [84, 63])).all()
            np.testing.assert_array_equal(kp, np.floor(uv[:, 1]) * 84 + np.floor(uv[:, 0]))
        np.testing.assert_array_equal(m.uv_i % 1.0, 0.5)  # keyframe points at pixel centres
        # relative pose agrees with the priors: cam_j_from_cam_i = T_j T_i^-1
        T = pred.priors[m.j].cam_from_world @ np.linalg.inv(pred.priors[m.i].cam_from_world)
        np.testing.assert_allclose(m.R_ji, T[:3, :3], atol=1e-9)
        np.testing.assert_allclose(m.t_ji, T[:3, 3], atol=1e-9)
    # deterministic, and the confidence threshold drops matches
    again = frontend.predict(images, window, ())
    np.testing.assert_array_equal(again.matches[0].kp_j, pred.matches[0].kp_j)
    strict = Pi3XFrontend(backbone, head, Pi3XFrontendConfig(**{**cfg.__dict__, "warp_confidence": 0.999}))
    assert sum(m.num_inliers for m in strict.predict(images, window, ()).matches) < sum(
        m.num_inliers for m in pred.matches
    )


def test_previous_keyframes_are_kept(tiny_models) -> None:
    backbone, head = tiny_models
    images = _image_set(56, 42)
    cfg = Pi3XFrontendConfig(device="cpu", pixel_limit=56 * 42, min_matches=1, points_per_keyframe=16)
    pred = Pi3XFrontend(backbone, head, cfg).predict(images, Window(1, (1, 2, 3)), previous_keyframes=(0, 2))
    assert 2 in pred.keyframes and 0 not in pred.keyframes


def test_bad_input_messages(tiny_models, tmp_path: Path) -> None:
    backbone, head = tiny_models
    frontend = Pi3XFrontend(backbone, head, Pi3XFrontendConfig(device="cpu", pixel_limit=56 * 42))
    images = _image_set(56, 42, n=2)
    with pytest.raises(ValueError, match="at least 2 frames"):
        frontend.predict(images, Window(0, (0,)), ())
    small = ImageSet(
        Path("."),
        ["a.png", "b.png"],
        [np.zeros((10, 30, 3), np.uint8)] * 2,
        np.array([[30, 10]] * 2),
        np.ones(2),
        True,
        np.zeros(2, int),
    )
    with pytest.raises(ValueError, match="smaller than one 14x14 Pi3X patch"):
        frontend.predict(small, Window(0, (0, 1)), ())
    with pytest.raises(ValueError, match="matching-checkpoint"):
        make_pi3x_frontend(Pi3XFrontendConfig(mode="dense", pi3x_checkpoint=str(tmp_path / "x.safetensors")))
    with pytest.raises(CheckpointError, match="does not exist"):
        make_pi3x_frontend(
            Pi3XFrontendConfig(mode="priors-classical", pi3x_checkpoint=str(tmp_path / "x.safetensors"))
        )
    wrong = MatchingHead(MatchingHeadConfig.tiny(token_dim=128))
    with pytest.raises(ValueError, match="128-d tokens"):
        Pi3XFrontend(backbone, wrong, Pi3XFrontendConfig(device="cpu"))


def test_coverage_rule_on_known_geometry() -> None:
    h, w = 30, 40
    K = np.array([[30.0, 0, 20], [0, 30, 15], [0, 0, 1]])
    depth = np.full((h, w), 5.0, np.float32)
    away = np.eye(4)
    away[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # looks the other way
    shifted = np.eye(4)
    shifted[0, 3] = -2.5  # centre 2.5 m to the right (the view is 6.67 m wide at 5 m)
    geo = WindowGeometry(
        (0, 1, 2, 3),
        np.stack([np.eye(4), np.eye(4), away, shifted]),
        np.stack([K] * 4),
        np.stack([depth] * 4),
        np.ones((4, h, w), np.float32),
    )
    assert coverage(geo, 1, [0], 2, 0.1, 0.05) == pytest.approx(1.0)
    assert coverage(geo, 2, [0], 2, 0.1, 0.05) == 0.0
    # columns sampled at u = 1.5, 3.5, ... are seen by camera 0 when the world point's
    # x = (u - 20) / 30 * 5 + 2.5 < 20 / 30 * 5: u < 25, 12 of the 20 sample columns
    assert coverage(geo, 3, [0], 2, 0.1, 0.05) == pytest.approx(12 / 20)
    assert coverage(geo, 3, [0, 2], 2, 0.1, 0.05) == pytest.approx(coverage(geo, 3, [0], 2, 0.1, 0.05))
    low = WindowGeometry(geo.frames, geo.cam_from_world, geo.K, geo.depth, np.zeros((4, h, w), np.float32))
    assert coverage(low, 1, [0], 2, 0.1, 0.05) == 0.0  # no confident pixels


def test_intrinsics_from_point_map() -> None:
    h, w, fx, fy = 28, 42, 35.0, 33.0
    v, u = np.mgrid[0:h, 0:w] + 0.5
    z = np.random.default_rng(0).uniform(1, 5, (h, w))
    pts = np.stack([(u - w / 2) / fx * z, (v - h / 2) / fy * z, z], -1)
    K = estimate_intrinsics(pts, np.ones((h, w), bool))
    np.testing.assert_allclose(K, [[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], atol=1e-9)


def test_priors_with_classical_tracks(tiny_models) -> None:
    backbone, _ = tiny_models
    images = _image_set(160, 120, n=3)
    classical = ClassicalFrontend(ClassicalFrontendConfig())
    frontend = Pi3XClassicalFrontend(
        backbone, classical, Pi3XFrontendConfig(device="cpu", pixel_limit=56 * 42)
    )
    window = Window(0, (0, 1, 2))
    pred = frontend.predict(images, window, ())
    ref = ClassicalFrontend(ClassicalFrontendConfig()).predict(images, window, ())
    assert pred.keyframes == ref.keyframes and len(pred.matches) == len(ref.matches)
    for a, b in zip(pred.matches, ref.matches):
        assert (a.i, a.j) == (b.i, b.j) and np.array_equal(a.kp_j, b.kp_j)
    assert all(p.depth.shape == (120, 160) and p.K is not None for p in pred.priors.values())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_autocast_matches_cpu_shapes(tiny_models) -> None:
    backbone, head = tiny_models
    images = _image_set(56, 42, n=3)
    cfg = Pi3XFrontendConfig(
        device="cuda", precision="auto", pixel_limit=56 * 42, warp_confidence=0.0, min_matches=1
    )
    gpu = Pi3XFrontend(backbone, head, cfg).predict(images, Window(0, (0, 1, 2)), ())
    cpu = Pi3XFrontend(backbone, head, Pi3XFrontendConfig(**{**cfg.__dict__, "device": "cpu"})).predict(
        images, Window(0, (0, 1, 2)), ()
    )
    for f in (0, 1, 2):
        assert gpu.priors[f].depth.shape == cpu.priors[f].depth.shape
        np.testing.assert_allclose(
            gpu.priors[f].cam_from_world[:3, :3], cpu.priors[f].cam_from_world[:3, :3], atol=0.05
        )
    backbone.cpu(), head.cpu()
