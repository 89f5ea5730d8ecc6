"""Tracks: union of matches across windows, conflicting features split, vectorised and fast."""

from __future__ import annotations

import time

import numpy as np

from glob3r_ns.tracks import build_tracks
from glob3r_ns.types import PairMatches, Window, WindowPrediction


def _pm(i: int, j: int, kp_i, kp_j, conf=None) -> PairMatches:
    kp_i, kp_j = np.asarray(kp_i, np.int64), np.asarray(kp_j, np.int64)
    conf = np.full(len(kp_i), 0.5) if conf is None else np.asarray(conf, np.float64)
    return PairMatches(
        i=i,
        j=j,
        kp_i=kp_i,
        kp_j=kp_j,
        uv_i=np.stack([kp_i, np.full(len(kp_i), i)], 1).astype(float),
        uv_j=np.stack([kp_j, np.full(len(kp_j), j)], 1).astype(float),
        confidence=conf,
        R_ji=np.eye(3),
        t_ji=np.array([1.0, 0, 0]),
        num_inliers=len(kp_i),
    )


def _pred(index: int, frames, keyframes, matches) -> WindowPrediction:
    return WindowPrediction(Window(index, tuple(frames)), tuple(keyframes), matches)


def _as_sets(tracks) -> set[frozenset]:
    groups: dict[int, set] = {}
    for o in range(tracks.num_observations):
        # uv[:, 0] holds the keypoint id and uv[:, 1] the image in these hand-built matches
        groups.setdefault(int(tracks.point_ids[o]), set()).add((int(tracks.uv[o, 1]), int(tracks.uv[o, 0])))
    return {frozenset(g) for g in groups.values()}


def _check_consistent(tracks) -> None:
    pairs = tracks.point_ids * 1000 + tracks.image_ids
    assert np.unique(pairs).shape[0] == pairs.shape[0], "a track observes an image twice"
    assert np.all(tracks.track_lengths() >= 2)


def test_merge_across_windows():
    # window 0: 0-1 and 1-2 chain features; window 1 (overlap at image 2): 2-3 extends the chain
    w0 = _pred(0, [0, 1, 2], [0], [_pm(0, 1, [5, 6], [7, 8]), _pm(1, 2, [7], [9])])
    w1 = _pred(1, [2, 3, 4], [2], [_pm(2, 3, [9, 4], [1, 2]), _pm(2, 4, [9], [3])])
    t = build_tracks([w0, w1], 5)
    _check_consistent(t)
    expected = {
        frozenset({(0, 5), (1, 7), (2, 9), (3, 1), (4, 3)}),
        frozenset({(0, 6), (1, 8)}),
        frozenset({(2, 4), (3, 2)}),
    }
    assert _as_sets(t) == expected
    assert t.num_points == 3 and t.num_observations == 9
    np.testing.assert_allclose(t.confidence, 0.5)


def test_duplicate_matches_from_overlapping_windows_merge():
    m = _pm(0, 1, [1, 2], [3, 4], [0.2, 0.9])
    m_again = _pm(1, 0, [3, 4], [1, 2], [0.8, 0.1])  # same matches, seen from the other side
    t = build_tracks([_pred(0, [0, 1], [0], [m]), _pred(1, [0, 1], [1], [m_again])], 2)
    assert _as_sets(t) == {frozenset({(0, 1), (1, 3)}), frozenset({(0, 2), (1, 4)})}
    # highest confidence of the duplicates is kept
    conf_of = {
        int(t.uv[o, 0]): float(t.confidence[o]) for o in range(t.num_observations) if t.image_ids[o] == 0
    }
    assert conf_of == {1: 0.8, 2: 0.9}


def test_conflicting_features_are_split():
    # 0:1 - 1:1 - 2:1 - 0:2 would put features 1 and 2 of image 0 in one track.
    # The weakest edge (2:1 - 0:2, conf 0.1) is the one refused.
    ms = [
        _pm(0, 1, [1], [1], [0.9]),
        _pm(1, 2, [1], [1], [0.8]),
        _pm(2, 0, [1], [2], [0.1]),
        _pm(0, 3, [2], [5], [0.7]),
    ]
    t = build_tracks([_pred(0, [0, 1, 2, 3], [0, 1, 2], ms)], 4)
    _check_consistent(t)
    assert _as_sets(t) == {frozenset({(0, 1), (1, 1), (2, 1)}), frozenset({(0, 2), (3, 5)})}


def test_random_conflicts_never_reach_output():
    rng = np.random.default_rng(0)
    ms = []
    for _ in range(60):
        i, j = rng.choice(8, 2, replace=False)
        n = 40
        ms.append(_pm(int(i), int(j), rng.integers(0, 30, n), rng.integers(0, 30, n), rng.random(n)))
    t = build_tracks([_pred(0, range(8), range(8), ms)], 8)
    _check_consistent(t)
    # every output observation is an endpoint of some input match
    endpoints = {(m.i, int(k)) for m in ms for k in m.kp_i} | {(m.j, int(k)) for m in ms for k in m.kp_j}
    for g in _as_sets(t):
        assert g <= endpoints


def test_cap_per_keyframe_keeps_longest_tracks():
    # keyframe 0 sees 3 tracks: lengths 3, 2, 2 (conf 0.9 > 0.1); cap 2 keeps the long one and the confident one
    ms = [
        _pm(0, 1, [0, 1, 2], [0, 1, 2], [0.5, 0.9, 0.1]),
        _pm(0, 2, [0], [0], [0.5]),
    ]
    t = build_tracks([_pred(0, [0, 1, 2], [0], ms)], 3, max_points_per_keyframe=2)
    assert _as_sets(t) == {frozenset({(0, 0), (1, 0), (2, 0)}), frozenset({(0, 1), (1, 1)})}


def test_empty_and_fast():
    assert build_tracks([], 3).num_points == 0
    rng = np.random.default_rng(1)
    n_img, n_kp = 50, 20000
    ms = []
    for i in range(n_img - 1):  # 49 * 20000 ~ 1e6 matches chaining consecutive images
        ms.append(_pm(i, i + 1, np.arange(n_kp), rng.permutation(n_kp), rng.random(n_kp)))
    t0 = time.perf_counter()
    t = build_tracks([_pred(0, range(n_img), range(n_img), ms)], n_img)
    elapsed = time.perf_counter() - t0
    assert t.num_points == n_kp and np.all(t.track_lengths() == n_img)
    assert elapsed < 15.0, f"build_tracks took {elapsed:.1f} s for ~1e6 matches"
