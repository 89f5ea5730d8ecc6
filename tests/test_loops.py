"""Loop association: loop-window planning, loop-pair outlier checks, and a closed loop."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from glob3r_ns.loops import filter_loop_predictions
from glob3r_ns.rotation_averaging import average_rotations
from glob3r_ns.types import PairMatches, Tracks, Window, WindowPlan, WindowPrediction
from glob3r_ns.view_graph import build_view_graph, initial_rotations
from glob3r_ns.windows import plan_loop_windows, plan_order


def test_plan_order_walks_the_windows():
    plan = WindowPlan("sequential", [Window(0, (3, 1, 0)), Window(1, (0, 2))], 3, 2)
    assert plan_order(plan, 5).tolist() == [2, 1, 3, 0, -1]


def test_plan_loop_windows_joins_similar_far_keyframes():
    n = 100
    keys = list(range(0, n, 10))  # keyframes 0, 10, ..., 90
    S = np.eye(n)
    S[0, 90] = S[90, 0] = 0.9  # a revisit far apart
    S[10, 90] = S[90, 10] = 0.7  # its neighbour: covered by the first window
    S[20, 30] = S[30, 20] = 0.95  # similar, but close in the sequence
    S[40, 80] = S[80, 40] = 0.3  # far, below the threshold
    wins = plan_loop_windows(keys, S, np.arange(n), threshold=0.5, min_gap=20, neighbours=1, first_index=7)
    assert len(wins) == 1
    assert wins[0].index == 7
    assert wins[0].frames == (0, 10, 80, 90)  # both keyframes and their keyframe neighbours
    assert plan_loop_windows(keys, S, np.arange(n), threshold=0.95, min_gap=20) == []


def test_plan_loop_windows_adds_the_best_overlapping_near_frames():
    # keyframes every 10 frames of 100; the revisit's best-overlapping views are frames 3 and 96
    # (not keyframes): the window gets them beside the keyframes 0 / 10 and 80 / 90
    n = 100
    keys = list(range(0, n, 10))
    S = np.eye(n)
    S[0, 90] = S[90, 0] = 0.6
    S[3, 96] = S[96, 3] = 0.95
    S[5, 94] = S[94, 5] = 0.8
    S[4, 96] = S[96, 4] = 0.9  # shares frame 96 with the best pair: not a second pair
    S[2, 8] = S[8, 2] = 0.99  # close in the sequence: never a loop pair
    kw = {"threshold": 0.5, "min_gap": 20, "neighbours": 1, "near_radius": 10}
    (one,) = plan_loop_windows(keys, S, np.arange(n), near_pairs=1, **kw)
    assert one.frames == (0, 3, 10, 80, 90, 96)
    (two,) = plan_loop_windows(keys, S, np.arange(n), near_pairs=2, **kw)
    assert two.frames == (0, 3, 5, 10, 80, 90, 94, 96)
    (none,) = plan_loop_windows(keys, S, np.arange(n), near_pairs=0, **kw)
    assert none.frames == (0, 10, 80, 90)


def _pair(i, j, R_ji, inliers=50):
    one = np.zeros(1, dtype=np.int64)
    return PairMatches(
        i, j, one, one, np.zeros((1, 2)), np.zeros((1, 2)), np.ones(1), R_ji, np.zeros(3), inliers
    )


def _rel(R, a, b):
    """cam_b_from_cam_a of cam_from_world rotations."""
    return R[b] @ R[a].T


def _tracks(keys):
    img = np.array([x for k in keys for x in k], dtype=np.int64)
    pts = np.repeat(np.arange(len(keys)), 2)
    return Tracks(img, pts, np.zeros((img.size, 2)), np.ones(img.size), len(keys))


def test_loop_edges_close_a_drifting_loop():
    # A closed orbit of 40 views, 9 deg apart. The sequential pairs (k, k+1), (k, k+2) are exact
    # relative rotations of a drifted trajectory (0.1 deg about a tilted axis per view: 3.9 deg
    # between the first and last views), so their triangles close and only a loop can tell.
    n = 40
    R_true = np.stack([Rotation.from_euler("y", 9.0 * k, degrees=True).as_matrix() for k in range(n)])
    step = Rotation.from_rotvec(np.radians(0.1) * np.array([1.0, 0.3, 0.0]) / np.hypot(1.0, 0.3))
    R_drift = np.stack([(step**k).as_matrix() @ R_true[k] for k in range(n)])
    seq_keys = [(k, k + d) for d in (1, 2) for k in range(n - d)]
    sequential = [
        WindowPrediction(
            Window(0, tuple(range(n))), (), [_pair(a, b, _rel(R_drift, a, b)) for a, b in seq_keys]
        )
    ]
    # loop window: views 38, 39 against 0, 1 (true geometry) plus one wrong pair (60 deg off)
    loop_keys = [(0, 38), (0, 39), (1, 38), (1, 39)]
    wrong = Rotation.from_euler("x", 60.0, degrees=True).as_matrix() @ _rel(R_true, 2, 37)
    loop_matches = [_pair(a, b, _rel(R_true, a, b)) for a, b in loop_keys] + [_pair(2, 37, wrong)]
    loops = [WindowPrediction(Window(1, (0, 1, 2, 37, 38, 39)), (), loop_matches)]
    kept_preds, report = filter_loop_predictions(
        sequential, loops, np.arange(n), min_gap=20, max_cycle_error_deg=5.0
    )
    assert report.verified == sorted(loop_keys + [(2, 37)])
    assert report.kept == sorted(loop_keys)  # the wrong pair closes no consistent triangle

    def first_to_last_error(preds, keys):
        matches = [m for p in preds for m in p.matches]
        graph = build_view_graph(matches, _tracks(keys), n)
        R = average_rotations(graph, initial_rotations(graph)).rotations
        est, gt = _rel(R, 0, n - 1), _rel(R_true, 0, n - 1)
        return np.degrees(Rotation.from_matrix(est @ gt.T).magnitude())

    open_loop = first_to_last_error(sequential, seq_keys)
    closed = first_to_last_error(sequential + kept_preds, seq_keys + loop_keys)
    assert open_loop > 3.5
    assert closed < 0.5, closed


def test_pose_graph_pass_closes_a_large_drift():
    # 100 views 3.6 deg apart, 0.3 deg of drift per view (29.7 deg at the seam): the single
    # robust pass treats the 9 loop edges as outliers; the pose-graph pass spreads the drift.
    from glob3r_ns.loops import average_rotations_with_loops

    n = 100
    R_true = np.stack([Rotation.from_euler("y", 3.6 * k, degrees=True).as_matrix() for k in range(n)])
    step = Rotation.from_rotvec(np.radians(0.3) * np.array([0.0, 1.0, 0.0]))
    R_drift = np.stack([(step**k).as_matrix() @ R_true[k] for k in range(n)])
    seq_keys = [(k, k + d) for d in range(1, 6) for k in range(n - d)]
    loop_keys = [(a, b) for a in (0, 1, 2) for b in (97, 98, 99)]
    matches = [_pair(a, b, _rel(R_drift, a, b)) for a, b in seq_keys]
    matches += [_pair(a, b, _rel(R_true, a, b)) for a, b in loop_keys]
    graph = build_view_graph(matches, _tracks(seq_keys + loop_keys), n)

    def seam_error(R):
        return np.degrees(Rotation.from_matrix(_rel(R, 0, n - 1) @ _rel(R_true, 0, n - 1).T).magnitude())

    single = average_rotations(graph, initial_rotations(graph)).rotations
    closed = average_rotations_with_loops(graph, set(loop_keys))
    assert seam_error(single) > 25.0
    assert seam_error(closed.rotations) < 3.0
    assert closed.registered.all()
