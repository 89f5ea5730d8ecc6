"""Multi-view tracks from the pairwise matches of all windows.

Observations are (image, keypoint id) nodes; every match of every window is an edge between two
nodes (duplicate edges from overlapping windows are merged, keeping the highest confidence).
Tracks are the connected components (scipy.sparse.csgraph, vectorised).

A component that holds two different features of one image is inconsistent. It is *split*: its
edges are re-joined greedily in order of decreasing confidence, refusing any union that would
put two features of one image into the same track (a Kruskal-style pass, run only on the
inconsistent components, usually a small fraction). Nodes left alone are dropped. So no output
track observes an image twice.

Observation confidence = mean confidence of the kept edges incident to it. Tracks with fewer
than two observations are dropped. Optionally, at most ``max_points_per_keyframe`` tracks are
kept per keyframe: tracks are ranked by (length, mean confidence) and a track survives when it is
among the best ``max_points_per_keyframe`` tracks of at least one keyframe it observes.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from glob3r_ns.types import Tracks, WindowPrediction

__all__ = ["build_tracks"]


def _find(parent: dict[int, int], x: int) -> int:
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:
        parent[x], x = root, parent[x]
    return root


def _split_component(
    edges: np.ndarray, conf: np.ndarray, node_image: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy conflict-free union of one component's (E, 2) edges by decreasing confidence.

    Returns the kept edge mask (E,) and a (nodes,) -> root mapping as two arrays (nodes, roots).
    """
    parent: dict[int, int] = {}
    images: dict[int, set[int]] = {}
    for n in np.unique(edges):
        parent[int(n)] = int(n)
        images[int(n)] = {int(node_image[n])}
    keep = np.zeros(edges.shape[0], dtype=bool)
    for e in np.argsort(-conf, kind="stable"):
        a, b = _find(parent, int(edges[e, 0])), _find(parent, int(edges[e, 1]))
        if a == b:
            keep[e] = True
            continue
        if images[a] & images[b]:
            continue  # would observe one image twice
        if len(images[a]) < len(images[b]):
            a, b = b, a
        parent[b] = a
        images[a] |= images.pop(b)
        keep[e] = True
    nodes = np.array(sorted(parent), dtype=np.int64)
    roots = np.array([_find(parent, int(n)) for n in nodes], dtype=np.int64)
    return keep, np.stack([nodes, roots])


def build_tracks(
    predictions: Sequence[WindowPrediction],
    num_images: int,
    max_points_per_keyframe: int | None = None,
) -> Tracks:
    """Tracks (flat observations) from the matches of all windows.

    predictions: the frontend's outputs (all windows); their PairMatches carry keypoint ids that
        are stable per image across windows.
    num_images: number of images (image ids are in [0, num_images)).
    max_points_per_keyframe: optional cap (see module docstring); None keeps every track.
    Returns ``Tracks`` whose points each observe an image at most once and at least two images.
    """
    matches = [m for p in predictions for m in p.matches if m.kp_i.shape[0] > 0]
    keyframes = np.zeros(num_images, dtype=bool)
    for p in predictions:
        keyframes[list(p.keyframes)] = True
    if not matches:
        return Tracks(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0), 0)
    for m in matches:
        if not (0 <= m.i < num_images and 0 <= m.j < num_images) or m.i == m.j:
            raise ValueError(f"match between images {m.i} and {m.j} is outside [0, {num_images})")
    img = np.concatenate([np.r_[np.full(len(m.kp_i), m.i), np.full(len(m.kp_j), m.j)] for m in matches])
    kp = np.concatenate([np.r_[m.kp_i, m.kp_j] for m in matches]).astype(np.int64)
    uv = np.concatenate([np.r_[m.uv_i, m.uv_j] for m in matches]).astype(np.float64)
    conf_half = np.concatenate([m.confidence for m in matches]).astype(np.float64)
    sizes = np.array([len(m.kp_i) for m in matches])
    # Endpoint a of match k is at position offsets[k] + r, endpoint b at offsets[k] + len + r.
    offsets = np.r_[0, np.cumsum(2 * sizes)[:-1]]
    pos_a = np.concatenate([o + np.arange(s) for o, s in zip(offsets, sizes)])
    pos_b = pos_a + np.repeat(sizes, sizes)

    key = img.astype(np.int64) * (int(kp.max()) + 1) + kp
    uniq, first, node_of = np.unique(key, return_index=True, return_inverse=True)
    num_nodes = uniq.shape[0]
    node_image, node_uv = img[first].astype(np.int64), uv[first]

    ea, eb = node_of[pos_a], node_of[pos_b]
    lo, hi = np.minimum(ea, eb), np.maximum(ea, eb)
    # merge duplicate edges, keep the highest confidence
    ekey = lo * num_nodes + hi
    order = np.lexsort((-conf_half, ekey))
    ekey, lo, hi, conf = ekey[order], lo[order], hi[order], conf_half[order]
    firsts = np.r_[True, ekey[1:] != ekey[:-1]]
    lo, hi, conf = lo[firsts], hi[firsts], conf[firsts]
    same_image = node_image[lo] == node_image[hi]  # a match inside one image is meaningless
    lo, hi, conf = lo[~same_image], hi[~same_image], conf[~same_image]

    graph = coo_matrix((np.ones(lo.shape[0]), (lo, hi)), shape=(num_nodes, num_nodes))
    _, label = connected_components(graph, directed=False)
    # consistent = each (component, image) holds one node
    ci = np.unique(label.astype(np.int64) * num_images + node_image)
    per_comp = np.bincount(ci // num_images, minlength=label.max() + 1)
    comp_nodes = np.bincount(label, minlength=label.max() + 1)
    bad_comp = comp_nodes > per_comp
    edge_keep = ~bad_comp[label[lo]]
    root = label.astype(np.int64).copy()
    next_id = int(label.max()) + 1
    bad_edges = np.flatnonzero(bad_comp[label[lo]])
    if bad_edges.shape[0]:
        comp_of_edge = label[lo[bad_edges]]
        order = np.argsort(comp_of_edge, kind="stable")
        bad_edges, comp_of_edge = bad_edges[order], comp_of_edge[order]
        cuts = np.flatnonzero(np.r_[True, comp_of_edge[1:] != comp_of_edge[:-1], True])
        for s, e in itertools.pairwise(cuts):
            idx = bad_edges[s:e]
            keep, (nodes, roots) = _split_component(np.stack([lo[idx], hi[idx]], 1), conf[idx], node_image)
            edge_keep[idx] = keep
            _, new = np.unique(roots, return_inverse=True)
            root[nodes] = next_id + new
            next_id += int(new.max()) + 1
    lo, hi, conf = lo[edge_keep], hi[edge_keep], conf[edge_keep]

    # observation confidence: mean over kept incident edges; nodes without kept edges are dropped
    deg = np.bincount(np.r_[lo, hi], minlength=num_nodes)
    csum = np.bincount(np.r_[lo, hi], weights=np.r_[conf, conf], minlength=num_nodes)
    alive = deg > 0
    counts = np.bincount(root[alive], minlength=next_id)
    alive &= counts[root] >= 2
    nodes = np.flatnonzero(alive)
    obs_conf = csum[nodes] / deg[nodes]
    uniq_roots, point = np.unique(root[nodes], return_inverse=True)
    num_points = int(uniq_roots.shape[0])
    tracks = Tracks(node_image[nodes], point.astype(np.int64), node_uv[nodes], obs_conf, num_points)
    if max_points_per_keyframe is not None:
        tracks = _cap_per_keyframe(tracks, keyframes, max_points_per_keyframe)
    return tracks


def _cap_per_keyframe(tracks: Tracks, keyframes: np.ndarray, cap: int) -> Tracks:
    """Keep tracks that are among the ``cap`` best (length, mean confidence) of some keyframe."""
    length = tracks.track_lengths().astype(np.float64)
    mean_conf = np.bincount(tracks.point_ids, weights=tracks.confidence, minlength=tracks.num_points)
    mean_conf = mean_conf / np.maximum(length, 1)
    score_rank = np.lexsort((-mean_conf, -length))  # best point first
    rank_of_point = np.empty(tracks.num_points, dtype=np.int64)
    rank_of_point[score_rank] = np.arange(tracks.num_points)
    # rank of each observation among the observations of its image, best points first
    obs_order = np.lexsort((rank_of_point[tracks.point_ids], tracks.image_ids))
    img_sorted = tracks.image_ids[obs_order]
    starts = np.r_[0, np.flatnonzero(img_sorted[1:] != img_sorted[:-1]) + 1]
    within = np.arange(obs_order.shape[0]) - np.repeat(starts, np.diff(np.r_[starts, obs_order.shape[0]]))
    obs_rank = np.empty_like(within)
    obs_rank[obs_order] = within
    selects = keyframes[tracks.image_ids] & (obs_rank < cap)
    keep_point = np.zeros(tracks.num_points, dtype=bool)
    keep_point[tracks.point_ids[selects]] = True
    return tracks.subset(keep_point[tracks.point_ids])
