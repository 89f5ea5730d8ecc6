"""View graph construction, maximum spanning tree and the chained initial rotations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import minimum_spanning_tree

from glob3r_ns.geometry import relative_pose, so3_exp
from glob3r_ns.types import PairMatches, Tracks, ViewGraph, ViewGraphEdge
from glob3r_ns.view_graph import (
    agreeing_groups,
    build_view_graph,
    closure_check,
    initial_rotations,
    maximum_spanning_tree,
    rotation_cycle_filter,
    shared_track_counts,
    spanning_tree_root,
)


def _poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return so3_exp(rng.normal(size=(n, 3)) * 1.5), rng.normal(size=(n, 3))


def _match(i: int, j: int, R: np.ndarray, t: np.ndarray, inliers: int = 100) -> PairMatches:
    R_ji, t_ji = relative_pose(R[i], t[i], R[j], t[j])
    empty = np.zeros((0, 2))
    return PairMatches(
        i=i,
        j=j,
        kp_i=np.zeros(0, np.int64),
        kp_j=np.zeros(0, np.int64),
        uv_i=empty,
        uv_j=empty,
        confidence=np.zeros(0),
        R_ji=R_ji,
        t_ji=t_ji / np.linalg.norm(t_ji),
        num_inliers=inliers,
    )


def _tracks_for_pairs(shared: dict[tuple[int, int], int]) -> Tracks:
    """Two-view tracks: ``shared[(a, b)]`` points seen by exactly images a and b."""
    images, points = [], []
    p = 0
    for (a, b), k in shared.items():
        for _ in range(k):
            images += [a, b]
            points += [p, p]
            p += 1
    n = len(images)
    return Tracks(np.array(images, np.int64), np.array(points, np.int64), np.zeros((n, 2)), np.ones(n), p)


def test_shared_track_counts_counts_points_seen_by_both_images():
    # point 0 seen by 0,1,2; point 1 by 0,1; point 2 by 2,3
    tracks = Tracks(
        np.array([0, 1, 2, 0, 1, 2, 3]), np.array([0, 0, 0, 1, 1, 2, 2]), np.zeros((7, 2)), np.ones(7), 3
    )
    counts = shared_track_counts(tracks, 5).toarray()
    expected = np.zeros((5, 5))
    expected[0, 1] = expected[1, 0] = 2
    expected[0, 2] = expected[2, 0] = expected[1, 2] = expected[2, 1] = 1
    expected[2, 3] = expected[3, 2] = 1
    np.testing.assert_array_equal(counts, expected)


def test_duplicated_pairs_keep_most_inliers_and_are_oriented_i_lt_j():
    R, t = _poses(3)
    noisy_R = so3_exp(np.array([0.0, 0.3, 0.0])) @ R[1]
    matches = [
        _match(0, 1, np.stack([R[0], noisy_R, R[2]]), t, inliers=50),  # wrong, fewer inliers
        _match(1, 0, R, t, inliers=80),  # right, reversed direction, most inliers
        _match(2, 1, R, t, inliers=30),  # only estimate of pair (1, 2), reversed
    ]
    tracks = _tracks_for_pairs({(0, 1): 5, (1, 2): 3})
    graph = build_view_graph(matches, tracks, 3)
    assert [(e.i, e.j) for e in graph.edges] == [(0, 1), (1, 2)]
    for e in graph.edges:
        R_ji, t_ji = relative_pose(R[e.i], t[e.i], R[e.j], t[e.j])
        np.testing.assert_allclose(e.R_ji, R_ji, atol=1e-12)
        np.testing.assert_allclose(e.t_ji, t_ji / np.linalg.norm(t_ji), atol=1e-12)
    assert graph.edges[0].num_inliers == 80 and graph.edges[0].weight == 5.0
    assert graph.edges[1].num_inliers == 30 and graph.edges[1].weight == 3.0


def test_largest_component_kept_and_others_reported():
    R, t = _poses(9)
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (0, 4), (5, 6), (7, 8)]
    matches = [_match(a, b, R, t) for a, b in pairs]
    tracks = _tracks_for_pairs({p: 10 for p in pairs})
    # image 9 exists but is never matched
    graph = build_view_graph(matches, tracks, 10)
    np.testing.assert_array_equal(np.flatnonzero(graph.component), [0, 1, 2, 3, 4])
    assert sorted(graph.dropped_components) == [[5, 6], [7, 8], [9]]
    assert {(e.i, e.j) for e in graph.edges} == {(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)}


def test_pairs_sharing_too_few_tracks_are_not_edges():
    R, t = _poses(3)
    matches = [_match(0, 1, R, t), _match(1, 2, R, t)]
    tracks = _tracks_for_pairs({(0, 1): 20, (1, 2): 2})
    graph = build_view_graph(matches, tracks, 3, min_shared_tracks=5)
    assert [(e.i, e.j) for e in graph.edges] == [(0, 1)]
    assert graph.dropped_components == [[2]]


def test_bad_image_index_is_rejected():
    R, t = _poses(3)
    with pytest.raises(ValueError, match="outside"):
        build_view_graph([_match(0, 2, R, t)], _tracks_for_pairs({(0, 2): 1}), 2)


def _random_graph(n: int, extra: int, seed: int) -> tuple[ViewGraph, np.ndarray]:
    rng = np.random.default_rng(seed)
    R, _ = _poses(n, seed)
    pairs = {(k, k + 1) for k in range(n - 1)}
    while len(pairs) < n - 1 + extra:
        a, b = sorted(rng.choice(n, 2, replace=False).tolist())
        pairs.add((a, b))
    edges = [
        ViewGraphEdge(a, b, R[b] @ R[a].T, np.array([1.0, 0, 0]), float(rng.integers(1, 1000)), 10)
        for a, b in sorted(pairs)
    ]
    return ViewGraph(n, edges, np.ones(n, dtype=bool), []), R


def test_maximum_spanning_tree_has_maximum_total_weight():
    graph, _ = _random_graph(30, 60, seed=1)
    tree = maximum_spanning_tree(graph)
    assert len(tree) == 29
    # reference: scipy's minimum spanning tree on (big - weight)
    big = 1e4
    ii = [e.i for e in graph.edges]
    jj = [e.j for e in graph.edges]
    M = sp.csr_matrix(([big - e.weight for e in graph.edges], (ii, jj)), shape=(30, 30))
    ref = minimum_spanning_tree(M)
    ref_weight = 29 * big - ref.sum()
    assert sum(e.weight for e in tree) == pytest.approx(ref_weight)


def test_root_is_the_image_with_most_weight():
    edges = [
        ViewGraphEdge(0, 1, np.eye(3), np.zeros(3), 5.0, 1),
        ViewGraphEdge(1, 2, np.eye(3), np.zeros(3), 5.0, 1),
        ViewGraphEdge(2, 3, np.eye(3), np.zeros(3), 50.0, 1),
    ]
    graph = ViewGraph(4, edges, np.ones(4, dtype=bool), [])
    assert spanning_tree_root(graph) == 2


def test_initial_rotations_chain_exactly_without_noise():
    graph, R = _random_graph(40, 80, seed=2)
    R0 = initial_rotations(graph)
    root = spanning_tree_root(graph)
    np.testing.assert_allclose(R0[root], np.eye(3), atol=1e-12)
    # noise-free chaining: R0_k = R_k R_root^T for every image
    np.testing.assert_allclose(R0, R @ R[root].T[None], atol=1e-10)


def test_initial_rotations_identity_outside_component():
    R, t = _poses(5)
    matches = [_match(0, 1, R, t), _match(1, 2, R, t), _match(3, 4, R, t)]
    graph = build_view_graph(matches, _tracks_for_pairs({(0, 1): 4, (1, 2): 4, (3, 4): 4}), 5)
    R0 = initial_rotations(graph)
    np.testing.assert_allclose(R0[3:], np.tile(np.eye(3), (2, 1, 1)))
    root = spanning_tree_root(graph)
    np.testing.assert_allclose(R0[:3], R[:3] @ R[root].T[None], atol=1e-10)


def _flip(R: np.ndarray) -> np.ndarray:
    """R followed by a 180 deg turn about the camera's y axis (a symmetric-structure mistake)."""
    return so3_exp(np.array([0.0, np.pi, 0.0])) @ R


def test_cycle_filter_drops_flipped_edges_and_keeps_the_rest():
    R, t = _poses(8, seed=3)
    rng = np.random.default_rng(1)
    rotations = {}
    for a in range(8):
        for b in range(a + 1, 8):
            noise = so3_exp(rng.normal(size=3) * np.radians(0.5))  # ~1 deg: consistent
            rotations[(a, b)] = noise @ relative_pose(R[a], t[a], R[b], t[b])[0]
    wrong = {(0, 3), (2, 5), (4, 7)}
    for k in wrong:
        rotations[k] = _flip(rotations[k])
    assert rotation_cycle_filter(rotations, max_cycle_error_deg=10.0) == wrong


def test_cycle_filter_leaves_edges_on_no_triangle():
    R, t = _poses(4, seed=4)
    chain = {(k, k + 1): _flip(relative_pose(R[k], t[k], R[k + 1], t[k + 1])[0]) for k in range(3)}
    assert rotation_cycle_filter(chain) == set()


def test_build_view_graph_removes_a_flipped_pair():
    R, t = _poses(5, seed=5)
    matches = [_match(a, b, R, t) for a in range(5) for b in range(a + 1, 5)]
    bad = _match(1, 3, R, t)
    matches[[(m.i, m.j) for m in matches].index((1, 3))] = replace(bad, R_ji=_flip(bad.R_ji))
    tracks = _tracks_for_pairs({(a, b): 5 for a in range(5) for b in range(a + 1, 5)})
    pairs = {(e.i, e.j) for e in build_view_graph(matches, tracks, 5, max_cycle_error_deg=10.0).edges}
    assert (1, 3) not in pairs and len(pairs) == 9
    unfiltered = build_view_graph(matches, tracks, 5)  # the filter is opt-in
    assert (1, 3) in {(e.i, e.j) for e in unfiltered.edges}


def test_cycle_filter_keeps_a_bridge_even_when_its_triangles_fail():
    """One triangle with a flipped edge plus a pendant edge (2, 3): all three triangle edges fail
    their only triangle; once one is dropped the other two are bridges and stay (keep_connected);
    without keep_connected all three go. The pendant edge is on no triangle and always stays."""
    R, t = _poses(4, seed=6)
    rel = {(a, b): relative_pose(R[a], t[a], R[b], t[b])[0] for a in range(4) for b in range(a + 1, 4)}
    rotations = {k: rel[k] for k in [(0, 1), (0, 2), (1, 2), (2, 3)]}
    rotations[(0, 1)] = _flip(rotations[(0, 1)])
    dropped = rotation_cycle_filter(rotations, 10.0)
    assert len(dropped) == 1 and dropped <= {(0, 1), (0, 2), (1, 2)}
    assert len(rotation_cycle_filter(rotations, 10.0, keep_connected=False)) == 3


def _orbit(azimuths_deg) -> np.ndarray:
    """cam_from_world rotations of cameras on a horizontal circle, all looking at its centre."""
    out = []
    for phi in np.radians(np.asarray(azimuths_deg, dtype=np.float64)):
        z = -np.array([np.cos(phi), np.sin(phi), 0.0])  # forward, to the centre
        y = np.array([0.0, 0.0, -1.0])  # down
        out.append(np.stack([np.cross(y, z), y, z]))
    return np.stack(out)


def _orbit_verify(R: np.ndarray, max_angle_deg: float = 45.0, calls: list | None = None):
    """A stand-in for matching: a pair verifies (with its true rotation) when the two cameras look
    within ``max_angle_deg`` of each other, else it does not."""

    def verify(k: int, l: int):
        if calls is not None:
            calls.append((k, l))
        R_lk = R[l] @ R[k].T
        return R_lk if np.degrees(np.arccos(np.clip(R_lk[2, 2], -1, 1))) < max_angle_deg else None

    return verify


def _two_groups(with_true_bridge: bool) -> tuple[np.ndarray, dict]:
    """Cameras 0-4 at azimuth 0..80 and 5-9 at 130..210 (20 deg steps), each group a strip of
    triangles; (4, 5) is the correct pair between them (50 deg) and (0, 7) a symmetric flip that
    places 7 (at 170 deg) as if it were at 350 deg, 10 deg from camera 0."""
    az = [0, 20, 40, 60, 80, 130, 150, 170, 190, 210]
    R = _orbit(az)
    edges = [(g + k, g + k + s) for g in (0, 5) for s in (1, 2) for k in range(5 - s)]
    if with_true_bridge:
        edges.append((4, 5))
    rotations = {(a, b): R[b] @ R[a].T for a, b in edges}
    rotations[(0, 7)] = _orbit([170 + 180])[0] @ R[0].T
    return R, rotations


def test_closure_check_drops_a_flip_and_keeps_the_correct_pair():
    R, rotations = _two_groups(with_true_bridge=True)
    assert rotation_cycle_filter(rotations, 10.0) == set()  # both on no triangle: unjudged
    calls: list = []
    dropped, added = closure_check(rotations, _orbit_verify(R, calls=calls), 10.0)
    assert dropped == {(0, 7)}
    # the flip predicts that the neighbours of 7 look close to 0 and 1: those were tried
    assert calls and all(b in range(5, 10) and a in range(5) for a, b in calls)
    assert added == {}


def test_closure_check_never_disconnects_unless_asked():
    R, rotations = _two_groups(with_true_bridge=False)
    verify = _orbit_verify(R)
    assert closure_check(rotations, verify, 10.0)[0] == set()  # the flip is the only bridge
    assert closure_check(rotations, verify, 10.0, keep_connected=False)[0] == {(0, 7)}


def test_closure_check_returns_the_pairs_that_agree():
    """A chain that zig-zags (0, 20, 5, 25, 10 deg): every edge is on no triangle, and pairs two
    apart look closer than the edges; they verify in agreement, so nothing is dropped and they are
    returned as new pairs with their rotations."""
    R = _orbit([0, 20, 5, 25, 10])
    rotations = {(k, k + 1): R[k + 1] @ R[k].T for k in range(4)}
    dropped, added = closure_check(rotations, _orbit_verify(R), 10.0)
    assert dropped == set()
    assert {(0, 2), (1, 3), (2, 4)} <= set(added)
    for (a, b), R_ba in added.items():
        np.testing.assert_allclose(R_ba, R[b] @ R[a].T, atol=1e-9)


def _groups_joined_wrong(anchor: int, placed_deg: float) -> tuple[np.ndarray, dict, object]:
    """Twelve cameras 10 deg apart on an orbit (0..110) and eight more (170..240), each group
    with its pairs up to 40 deg apart; every true pair between the groups is gone (they "did not
    match") and one wrong pair (anchor, 12) joins them, placing camera 12 (truly at 170) at
    ``placed_deg``. ``verify`` matches a pair within 40 deg of each other, inside one group only."""
    az = [10 * k for k in range(12)] + [170 + 10 * k for k in range(8)]
    R = _orbit(az)
    edges = [(a, a + s) for s in (1, 2, 3, 4) for a in range(20 - s) if (a < 12) == (a + s < 12)]
    rotations = {(a, b): R[b] @ R[a].T for a, b in edges}
    rotations[(anchor, 12)] = _orbit([placed_deg])[0] @ R[anchor].T
    inner = _orbit_verify(R, 40.0)

    def verify(k: int, l: int):
        return inner(k, l) if (k < 12) == (l < 12) else None

    return R, rotations, verify


@pytest.mark.parametrize(
    "anchor, placed_deg",
    [(11, 90.0), (5, 50.0)],  # joined 80 deg wrong, folding back; 12 a look-alike of view 5
)
def test_a_wrong_pair_joining_two_groups_is_dropped_and_the_groups_not_merged(anchor, placed_deg):
    R, rotations, verify = _groups_joined_wrong(anchor, placed_deg)
    bridge = (anchor, 12)
    assert bridge not in rotation_cycle_filter(rotations, 10.0)  # on no triangle: unjudged
    assert closure_check(rotations, verify, 10.0, 3)[0] == set()  # kept to stay connected
    dropped, _ = closure_check(rotations, verify, 10.0, 3, disconnect_min_misses=6)
    assert dropped == {bridge}
    # what is left is two components; the view graph keeps the larger, the other is reported
    n = 20
    t = np.eye(3)[0] * np.arange(n)[:, None]
    matches = [
        replace(_match(a, b, R, t), R_ji=R_ba) for (a, b), R_ba in rotations.items() if (a, b) not in dropped
    ]
    graph = build_view_graph(matches, _tracks_for_pairs({k: 30 for k in rotations}), n)
    assert np.flatnonzero(graph.component).tolist() == list(range(12))
    assert graph.dropped_components == [list(range(12, 20))]


def test_a_look_alike_pair_on_triangles_is_rejected_by_the_cycle_filter():
    """A look-alike pair injected inside a group (it closes triangles with correct pairs, camera
    7 taken for a view 180 deg round the object) breaks them all and is the one edge dropped."""
    R, rotations, _ = _groups_joined_wrong(11, 120.0)
    rotations = {k: v for k, v in rotations.items() if k != (11, 12)}
    rotations[(5, 7)] = _orbit([70 + 180])[0] @ R[5].T
    assert rotation_cycle_filter(rotations, 10.0) == {(5, 7)}


def _circle_cameras(n: int, step_deg: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """Cameras on a circle of radius 5 around the origin, looking at it (cam_from_world)."""
    R, t = np.zeros((n, 3, 3)), np.zeros((n, 3))
    for k in range(n):
        a = np.radians(step_deg * k)
        c = 5.0 * np.array([np.sin(a), 0.0, -np.cos(a)])
        z = -c / np.linalg.norm(c)
        x = np.cross(np.array([0.0, 1.0, 0.0]), z)
        R[k] = np.stack([x, np.cross(z, x), z])
        t[k] = -R[k] @ c
    return R, t


def test_agreeing_groups_split_a_model_that_hangs_a_group_on_a_wrong_pair():
    """The pairs of a correct model (0.3 px noise) agree with it: one group. A model that places
    views 5-7 wrongly as a group (their orbit tilted 40 deg about the object, as a wrong joining pair would)
    keeps their pairs among themselves but contradicts the correct pairs joining them to views
    0-4: two groups. Unregistered images belong to no group."""
    from glob3r_ns.types import Cameras, Poses
    from glob3r_ns.view_graph import epipolar_error_px

    n = 8
    R, t = _circle_cameras(n)
    rng = np.random.default_rng(0)
    X = rng.uniform(-1.0, 1.0, size=(200, 3))
    cams = Cameras(np.array([[300.0, 300.0, 160.0, 120.0, 0, 0, 0, 0]]), np.array([[320, 240]]))
    K = cams.K(0)

    def uv(k: int) -> np.ndarray:
        x = (X @ R[k].T + t[k]) @ K.T
        return x[:, :2] / x[:, 2:] + rng.normal(scale=0.3, size=(X.shape[0], 2))

    obs = [uv(k) for k in range(n)]
    matches = []
    for i in range(n):
        for j in range(i + 1, min(i + 3, n)):
            m = _match(i, j, R, t)
            matches.append(replace(m, uv_i=obs[i], uv_j=obs[j], kp_i=np.arange(200), kp_j=np.arange(200)))
    camera_of_image = np.zeros(n, np.int64)
    truth = Poses(R, t, np.ones(n, bool))
    assert np.median(epipolar_error_px(matches[0], truth, cams, camera_of_image)) < 0.5
    groups = agreeing_groups(matches, truth, cams, camera_of_image, max_error_px=2.0)
    assert [g.tolist() for g in groups] == [list(range(n))]
    Q = so3_exp(np.array([np.radians(40.0), 0.0, 0.0]))  # world rotation about the object
    R_bad = R.copy()
    R_bad[5:] = R[5:] @ Q.T  # centres rotated by Q, relative poses within 5-7 unchanged
    wrong = Poses(R_bad, t, np.ones(n, bool))
    groups = agreeing_groups(matches, wrong, cams, camera_of_image, max_error_px=2.0)
    assert [g.tolist() for g in groups] == [[0, 1, 2, 3, 4], [5, 6, 7]]
    registered = np.ones(n, bool)
    registered[7] = False
    groups = agreeing_groups(matches, replace(wrong, registered=registered), cams, camera_of_image, 2.0)
    assert [g.tolist() for g in groups] == [[0, 1, 2, 3, 4], [5, 6]]
