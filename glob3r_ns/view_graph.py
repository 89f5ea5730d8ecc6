"""View graph: images as nodes, verified pairs as edges, and the spanning-tree initialisation.

Edges come from the frontend's ``PairMatches`` (keyframe i -> frame j, relative pose
``cam_j_from_cam_i``); their weight is the number of tracks the two images share (paper,
sec. "Global initialisation"). Only the largest connected component is kept. The initial
rotations chain relative rotations along the maximum spanning tree over those weights.

Conventions: poses are ``cam_from_world`` (see ``types``); an edge (i < j) stores
``R_ji, t_ji`` with ``x_j = R_ji x_i + t_ji``, so absolute rotations satisfy ``R_j = R_ji R_i``.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from glob3r_ns.types import PairMatches, Tracks, ViewGraph, ViewGraphEdge

__all__ = [
    "build_view_graph",
    "initial_rotations",
    "maximum_spanning_tree",
    "shared_track_counts",
    "spanning_tree_root",
]


def shared_track_counts(tracks: Tracks, num_images: int) -> sp.csr_matrix:
    """(N, N) sparse symmetric matrix: entry (a, b) = number of points seen by both images a != b."""
    if tracks.num_observations == 0:
        return sp.csr_matrix((num_images, num_images), dtype=np.int64)
    if tracks.image_ids.min() < 0 or tracks.image_ids.max() >= num_images:
        raise ValueError(f"Tracks.image_ids must lie in [0, {num_images}); got max {tracks.image_ids.max()}")
    ones = np.ones(tracks.num_observations, dtype=np.int64)
    # incidence (P, N): point p is seen in image n; A^T A counts the points two images share
    incidence = sp.csr_matrix(
        (ones, (tracks.point_ids, tracks.image_ids)), shape=(tracks.num_points, num_images)
    )
    incidence.data[:] = 1  # guard against duplicated observations of one point in one image
    counts = (incidence.T @ incidence).tocsr()
    counts.setdiag(0)
    counts.eliminate_zeros()
    return counts


def _oriented(m: PairMatches) -> tuple[int, int, np.ndarray, np.ndarray]:
    """The pair as (a, b, R_ba, t_ba) with a < b (inverting cam_j_from_cam_i when i > j)."""
    R, t = np.asarray(m.R_ji, dtype=np.float64), np.asarray(m.t_ji, dtype=np.float64).reshape(3)
    if m.i < m.j:
        return m.i, m.j, R, t
    # x_j = R x_i + t  <=>  x_i = R^T x_j - R^T t
    return m.j, m.i, R.T.copy(), -R.T @ t


def build_view_graph(
    matches: list[PairMatches], tracks: Tracks, num_images: int, min_shared_tracks: int = 1
) -> ViewGraph:
    """One edge per unordered image pair, weighted by shared tracks, largest component only.

    matches: pairs from all windows; a pair matched several times (either direction) keeps the
        estimate with the most inliers, expressed with i < j.
    tracks: observations used to count the tracks shared by each pair (edge weight).
    num_images: N, the number of nodes.
    min_shared_tracks: pairs sharing fewer tracks are not edges.

    Returns a ``ViewGraph`` whose ``component`` (N,) marks the largest connected component (most
    images; ties: most total weight) and whose ``dropped_components`` lists every other component
    (isolated images included), each as sorted image indices, largest first.
    """
    if num_images < 0:
        raise ValueError(f"num_images must be >= 0, got {num_images}")
    best: dict[tuple[int, int], tuple[int, np.ndarray, np.ndarray]] = {}
    for m in matches:
        if not (0 <= m.i < num_images and 0 <= m.j < num_images):
            raise ValueError(f"PairMatches ({m.i}, {m.j}) refers to an image outside [0, {num_images})")
        if m.i == m.j:
            continue
        a, b, R, t = _oriented(m)
        if (a, b) not in best or m.num_inliers > best[(a, b)][0]:
            best[(a, b)] = (int(m.num_inliers), R, t)

    counts = shared_track_counts(tracks, num_images)
    edges: list[ViewGraphEdge] = []
    for (a, b), (inliers, R, t) in sorted(best.items()):
        weight = float(counts[a, b])
        if weight >= min_shared_tracks:
            edges.append(ViewGraphEdge(i=a, j=b, R_ji=R, t_ji=t, weight=weight, num_inliers=inliers))

    if num_images == 0:
        return ViewGraph(0, [], np.zeros(0, dtype=bool), [])
    ei = np.array([e.i for e in edges], dtype=np.int64)
    ej = np.array([e.j for e in edges], dtype=np.int64)
    w = np.array([e.weight for e in edges], dtype=np.float64)
    adjacency = sp.csr_matrix((np.ones(len(edges)), (ei, ej)), shape=(num_images, num_images))
    num_comp, labels = connected_components(adjacency, directed=False)
    sizes = np.bincount(labels, minlength=num_comp)
    comp_weight = np.bincount(labels[ei], weights=w, minlength=num_comp) if edges else np.zeros(num_comp)
    # order: most images first, then most weight, then lowest smallest image index (deterministic)
    first_index = np.array([np.flatnonzero(labels == c)[0] for c in range(num_comp)])
    order = sorted(range(num_comp), key=lambda c: (-sizes[c], -comp_weight[c], first_index[c]))
    keep = order[0]
    component = labels == keep
    dropped = [np.flatnonzero(labels == c).tolist() for c in order[1:]]
    kept_edges = [e for e in edges if component[e.i]]
    return ViewGraph(num_images=num_images, edges=kept_edges, component=component, dropped_components=dropped)


def maximum_spanning_tree(graph: ViewGraph) -> list[ViewGraphEdge]:
    """Edges of a maximum spanning tree (Kruskal) over edge weights (ties: more inliers first).

    Spans every connected part of ``graph.edges`` (the largest component after
    ``build_view_graph``); returns ``component.sum() - 1`` edges there.
    """
    order = sorted(
        range(len(graph.edges)), key=lambda k: (-graph.edges[k].weight, -graph.edges[k].num_inliers, k)
    )
    parent = list(range(graph.num_images))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    tree = []
    for k in order:
        e = graph.edges[k]
        ra, rb = find(e.i), find(e.j)
        if ra != rb:
            parent[ra] = rb
            tree.append(e)
    return tree


def spanning_tree_root(graph: ViewGraph) -> int:
    """The root image: most total edge weight (ties: highest degree, then lowest index)."""
    if not np.any(graph.component):
        raise ValueError("the view graph has no images")
    weight = np.zeros(graph.num_images)
    degree = np.zeros(graph.num_images, dtype=np.int64)
    for e in graph.edges:
        weight[e.i] += e.weight
        weight[e.j] += e.weight
        degree[e.i] += 1
        degree[e.j] += 1
    candidates = np.flatnonzero(graph.component)
    return int(max(candidates, key=lambda n: (weight[n], degree[n], -n)))


def initial_rotations(graph: ViewGraph, root: int | None = None) -> np.ndarray:
    """(N, 3, 3) cam_from_world rotations chained along the maximum spanning tree.

    The root (``spanning_tree_root`` unless given) gets the identity; for a tree edge i -> j,
    ``R_j = R_ji R_i`` (and ``R_i = R_ji^T R_j`` walking the other way). Images outside the kept
    component get the identity.
    """
    root = spanning_tree_root(graph) if root is None else int(root)
    if not graph.component[root]:
        raise ValueError(f"root image {root} is not in the view graph's kept component")
    neighbours: dict[int, list[tuple[int, np.ndarray]]] = {}
    for e in maximum_spanning_tree(graph):
        neighbours.setdefault(e.i, []).append((e.j, e.R_ji))  # R_j = R_ji R_i
        neighbours.setdefault(e.j, []).append((e.i, e.R_ji.T))  # R_i = R_ji^T R_j
    R = np.tile(np.eye(3), (graph.num_images, 1, 1))
    seen = np.zeros(graph.num_images, dtype=bool)
    seen[root] = True
    queue = deque([root])
    while queue:
        a = queue.popleft()
        for b, R_ba in neighbours.get(a, []):
            if not seen[b]:
                R[b] = R_ba @ R[a]
                seen[b] = True
                queue.append(b)
    return R
