"""Retrieval: VLAD against its plain reference, and revisits of a synthetic orbit found."""

from __future__ import annotations

import numpy as np

from glob3r_ns.retrieval import (
    RetrievalConfig,
    build_vocabulary,
    calibrated_similarity,
    global_descriptors,
    rootsift_features,
    similarity,
    vlad,
    vlad_reference,
)
from glob3r_ns.synthetic import SyntheticConfig, render_scene


def _unit_rows(rng, k, d=16):
    x = np.abs(rng.normal(size=(k, d))).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_vlad_matches_reference():
    rng = np.random.default_rng(0)
    descs = [_unit_rows(rng, k) for k in (40, 7, 0, 25)]
    voc = build_vocabulary(descs, RetrievalConfig(num_words=5, kmeans_iterations=5))
    assert voc.shape == (5, 16)
    fast = vlad(descs, voc)
    ref = vlad_reference(descs, voc)
    np.testing.assert_allclose(fast, ref, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(fast[[0, 1, 3]], axis=1), 1.0, atol=1e-5)
    assert np.all(fast[2] == 0)  # no descriptors: a row of zeros


def test_global_descriptors_rank_a_perturbed_copy_first():
    rng = np.random.default_rng(1)
    descs = [_unit_rows(rng, 60) for _ in range(6)]
    noisy = descs[2] + 0.02 * rng.normal(size=descs[2].shape).astype(np.float32)
    descs.append(noisy / np.linalg.norm(noisy, axis=1, keepdims=True))
    S = similarity(global_descriptors(descs, RetrievalConfig(num_words=8)))
    np.testing.assert_allclose(np.diag(S), 1.0, atol=1e-5)
    row = S[6].copy()
    row[6] = -np.inf
    assert int(np.argmax(row)) == 2


def test_calibrated_similarity_divides_by_anchor_median():
    S = np.array([[1.0, 0.2, 0.1], [0.2, 1.0, 0.4], [0.1, 0.4, 1.0]])
    C = calibrated_similarity(S, [(0, 1), (1, 2), (0, 2)])
    np.testing.assert_allclose(C, S / 0.2)
    np.testing.assert_allclose(calibrated_similarity(S, []), S)


def test_retrieval_finds_revisits_of_a_synthetic_orbit():
    # Two laps of a closed orbit around the 'ring' scene: lap A every 15 deg, lap B every
    # 14.4 deg with pixel noise (no image repeats another). A revisit is a lap-B view within
    # 5 deg of a lap-A view. Similarity is calibrated on lap A's consecutive views, like the
    # pipeline calibrates on consecutive keyframes.
    base = {"arc_deg": 360.0, "scene": "ring", "supersample": 1, "width": 160, "height": 120}
    lap_a = render_scene(SyntheticConfig(num_images=24, **base))
    lap_b = render_scene(SyntheticConfig(num_images=25, noise=2.0, **base))
    az = np.r_[np.arange(24) * 15.0, np.arange(25) * 14.4]
    feats = [rootsift_features(im) for im in lap_a.images + lap_b.images]
    S = calibrated_similarity(similarity(global_descriptors(feats)), [(k, k + 1) for k in range(23)])
    diff = np.abs((az[:, None] - az[None, :] + 180.0) % 360.0 - 180.0)
    cross = np.zeros_like(diff, dtype=bool)
    cross[:24, 24:] = True
    revisit = cross & (diff <= 5.0)
    far = cross & (diff > 45.0)
    assert revisit.sum() >= 15
    recall = float(np.mean(S[revisit] >= 0.5))  # the paper's threshold
    assert recall >= 0.95, recall
    assert float(np.mean(S[far] >= 0.5)) <= 0.02
