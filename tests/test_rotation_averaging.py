"""Robust rotation averaging on synthetic view graphs with known rotations."""

from __future__ import annotations

import numpy as np
import pytest

from glob3r_ns.geometry import rotation_angle_deg, so3_exp
from glob3r_ns.rotation_averaging import RotationAveragingConfig, average_rotations, edge_residuals_deg
from glob3r_ns.types import ViewGraph, ViewGraphEdge
from glob3r_ns.view_graph import initial_rotations


def _scene(n: int, degree: int, noise_deg: float, outlier_fraction: float, seed: int):
    """Random rotations, a connected graph (a ring plus random chords) and noisy relative rotations.

    Inlier noise: isotropic axis-angle with RMS angle ``noise_deg``. Outliers: uniform random
    relative rotations on ``outlier_fraction`` of the edges, chosen so that no image has more than
    40 % outlier edges (beyond that no method can tell which edges are right). Edge weights are
    random, so the spanning tree may use outliers.
    """
    rng = np.random.default_rng(seed)
    R = so3_exp(rng.normal(size=(n, 3)) * 2.0)
    pairs = {tuple(sorted((k, (k + 1) % n))) for k in range(n)}
    while len(pairs) < n * degree // 2:
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        pairs.add((a, b))
    pairs = sorted(pairs)
    node_degree = np.bincount(np.array(pairs).reshape(-1), minlength=n)
    bad_count = np.zeros(n, dtype=np.int64)
    outlier = np.zeros(len(pairs), dtype=bool)
    for k in rng.permutation(len(pairs)):
        if outlier.sum() >= round(outlier_fraction * len(pairs)):
            break
        a, b = pairs[k]
        if bad_count[a] + 1 <= 0.4 * node_degree[a] and bad_count[b] + 1 <= 0.4 * node_degree[b]:
            outlier[k] = True
            bad_count[a] += 1
            bad_count[b] += 1
    edges = []
    for (a, b), bad in zip(pairs, outlier):
        if bad:
            q = rng.normal(size=4)  # uniform random rotation (unit quaternion)
            angle = 2 * np.arccos(abs(q[0]) / np.linalg.norm(q))
            R_ba = so3_exp(q[1:] / np.linalg.norm(q[1:]) * angle)
        else:
            R_ba = so3_exp(rng.normal(size=3) * np.radians(noise_deg) / np.sqrt(3)) @ R[b] @ R[a].T
        edges.append(ViewGraphEdge(a, b, R_ba, np.zeros(3), float(rng.integers(10, 500)), 100))
    return ViewGraph(n, edges, np.ones(n, dtype=bool), []), R, outlier


def _aligned_errors_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    """Per-image angle after removing the global rotation gauge (R_est_k G ~ R_true_k)."""
    U, _, Vt = np.linalg.svd(np.einsum("kji,kjl->il", R_est, R_true))
    G = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    return rotation_angle_deg(R_est @ G @ np.swapaxes(R_true, 1, 2))


def test_noise_free_rotations_are_exact():
    graph, R, _ = _scene(40, 6, noise_deg=0.0, outlier_fraction=0.0, seed=0)
    result = average_rotations(graph, initial_rotations(graph))
    # angles from arccos are only accurate to ~1e-6 deg near zero
    assert _aligned_errors_deg(result.rotations, R).max() < 1e-5
    assert result.inlier.all() and result.registered.all()
    assert result.residual_deg.max() < 1e-5


def test_recovers_rotations_with_noise_and_20_percent_outliers():
    graph, R, outlier = _scene(100, 10, noise_deg=2.0, outlier_fraction=0.2, seed=1)
    initial = initial_rotations(graph)
    result = average_rotations(graph, initial)
    err = _aligned_errors_deg(result.rotations, R)
    assert err.mean() < 1.0 and err.max() < 3.0
    # the spanning tree alone is far off (it chains through outliers)
    assert _aligned_errors_deg(initial, R).mean() > 10.0
    assert np.mean(~result.inlier[outlier]) > 0.97  # outliers flagged
    assert outlier.mean() > 0.19
    assert np.mean(~result.inlier[~outlier]) < 0.02  # few inliers rejected
    assert result.registered.all()


def test_cauchy_kernel_also_recovers():
    graph, R, outlier = _scene(60, 8, noise_deg=1.0, outlier_fraction=0.15, seed=2)
    config = RotationAveragingConfig(kernel="cauchy", kernel_scale_deg=2.0)
    result = average_rotations(graph, initial_rotations(graph), config)
    assert _aligned_errors_deg(result.rotations, R).mean() < 1.0
    assert np.mean(~result.inlier[outlier]) > 0.95


def test_gauge_rotation_held_and_residuals_reported():
    graph, _R, _ = _scene(20, 6, noise_deg=1.0, outlier_fraction=0.0, seed=3)
    initial = initial_rotations(graph)
    result = average_rotations(graph, initial, gauge=7)
    np.testing.assert_allclose(result.rotations[7], initial[7], atol=1e-12)
    np.testing.assert_allclose(result.residual_deg, edge_residuals_deg(graph, result.rotations), atol=1e-9)
    # averaging lowers the residuals of the spanning-tree start
    assert result.residual_deg.mean() < edge_residuals_deg(graph, initial).mean()


def test_outlier_threshold_is_configurable():
    graph, _, _ = _scene(30, 6, noise_deg=2.0, outlier_fraction=0.0, seed=4)
    strict = average_rotations(
        graph, initial_rotations(graph), RotationAveragingConfig(outlier_threshold_deg=0.5)
    )
    loose = average_rotations(graph, initial_rotations(graph))
    assert (~strict.inlier).sum() > (~loose.inlier).sum()
    np.testing.assert_array_equal(strict.inlier, strict.residual_deg <= 0.5)


def test_images_outside_component_stay_unregistered():
    graph, R, _ = _scene(10, 4, noise_deg=0.0, outlier_fraction=0.0, seed=5)
    # add two images with no edges
    component = np.concatenate([graph.component, [False, False]])
    graph = ViewGraph(12, graph.edges, component, [[10], [11]])
    result = average_rotations(graph, np.tile(np.eye(3), (12, 1, 1)) @ initial_rotations(graph))
    assert not result.registered[10:].any() and result.registered[:10].all()
    np.testing.assert_allclose(result.rotations[10:], np.tile(np.eye(3), (2, 1, 1)))
    assert _aligned_errors_deg(result.rotations[:10], R).max() < 1e-5


def test_wrong_initial_shape_is_rejected():
    graph, _, _ = _scene(10, 4, noise_deg=0.0, outlier_fraction=0.0, seed=6)
    with pytest.raises(ValueError, match="initial rotations"):
        average_rotations(graph, np.tile(np.eye(3), (9, 1, 1)))
