"""View graph: images as nodes, verified pairs as edges, and the spanning-tree initialisation.

Edges come from the frontend's ``PairMatches`` (keyframe i -> frame j, relative pose
``cam_j_from_cam_i``); their weight is the number of tracks the two images share (paper,
sec. "Global initialisation"). Optionally, edges whose relative rotation contradicts most of
the triangles it closes are dropped first (``rotation_cycle_filter``: a symmetric structure
matched the wrong way round, e.g. a ~180 deg flip, breaks every loop it is part of, while a
correct edge closes its loops R_kj R_ji ~ R_ki within a few degrees), and an edge on no
triangle can be tested by the pairs it predicts should match (``closure_check``). Only the largest
connected component is kept. The initial rotations chain relative rotations along the maximum
spanning tree over those weights.

Conventions: poses are ``cam_from_world`` (see ``types``); an edge (i < j) stores
``R_ji, t_ji`` with ``x_j = R_ji x_i + t_ji``, so absolute rotations satisfy ``R_j = R_ji R_i``.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from glob3r_ns.types import Cameras, PairMatches, Poses, Tracks, ViewGraph, ViewGraphEdge

logger = logging.getLogger(__name__)

__all__ = [
    "agreeing_groups",
    "build_view_graph",
    "closure_check",
    "epipolar_error_px",
    "initial_rotations",
    "maximum_spanning_tree",
    "rotation_cycle_filter",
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


def _adjacency(keys: list[tuple[int, int]]) -> dict[int, set[int]]:
    """Neighbours of every image over the edges ``keys``."""
    adj: dict[int, set[int]] = {}
    for a, b in keys:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    return adj


def _disconnects(adj: dict[int, set[int]], removed: set[tuple[int, int]], edge: tuple[int, int]) -> bool:
    """Whether removing ``edge`` (besides the ``removed`` ones) disconnects its two images."""
    a, b = edge
    seen, stack = {a}, [a]
    while stack:
        x = stack.pop()
        for y in adj[x]:
            k = (min(x, y), max(x, y))
            if y not in seen and k not in removed and k != edge:
                if y == b:
                    return False
                seen.add(y)
                stack.append(y)
    return True


def _angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angles in degrees of (..., 3, 3) rotation matrices (from the trace)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def epipolar_error_px(
    m: PairMatches, poses: Poses, cameras: Cameras, camera_of_image: np.ndarray
) -> np.ndarray:
    """(M,) Sampson distance in pixels of each correspondence of ``m`` to the epipolar geometry
    of a model: ``E = [t]x R`` from the model's relative pose of images ``m.i``, ``m.j`` (poses
    cam_from_world), rays undistorted with the model's cameras, scaled by the focal of ``m.i``.
    A near-zero baseline (pure rotation) makes every correspondence that the relative rotation
    maps right agree, whatever the direction of ``t``."""
    from glob3r_ns.geometry import pixels_to_rays, skew

    R_i, R_j = poses.R[m.i], poses.R[m.j]
    R = R_j @ R_i.T
    t = poses.t[m.j] - R @ poses.t[m.i]
    E = skew(t / max(float(np.linalg.norm(t)), 1e-12)) @ R
    p_i = cameras.params[int(camera_of_image[m.i])]
    p_j = cameras.params[int(camera_of_image[m.j])]
    x_i, x_j = pixels_to_rays(m.uv_i, p_i), pixels_to_rays(m.uv_j, p_j)
    x_i, x_j = x_i / x_i[:, 2:3], x_j / x_j[:, 2:3]
    Ex, Etx = x_i @ E.T, x_j @ E
    num = np.sum(x_j * Ex, 1) ** 2
    den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300)) * float(p_i[0])


def agreeing_groups(
    matches: list[PairMatches],
    poses: Poses,
    cameras: Cameras,
    camera_of_image: np.ndarray,
    max_error_px: float,
) -> list[np.ndarray]:
    """The registered images of a model grouped by the verified pairs that agree with it.

    A pair agrees when the median epipolar distance of its correspondences to the model's
    relative pose (``epipolar_error_px``) is at most ``max_error_px``; pairs without
    correspondences carry no evidence and never agree. Returns the connected components of the
    registered images (``poses.registered``) under the agreeing pairs, largest first, as arrays
    of image indices.

    Why: in a correct model every part of the capture is tied to the rest by pairs whose
    correspondences the model reproduces. A group of views hung on wrong pairs (a symmetric
    object matched the wrong way round) is placed by them, and the correct pairs joining it to
    the other views then contradict the model by tens of degrees (measured on
    ``nerf_synthetic_lego`` in sequential mode, at 2 px: groups of 27 and 9 views, the 9 placed
    ~146 deg wrong; in exhaustive mode 36 and 4, the 4 attached through a wrong pair; one group
    on every other posed set, whose pairs' median distances are below 1 px for 90 % of them).
    The pairs' own relative rotations are no such test: on ``dtu_scan65`` (a narrow field of
    view) many disagree with a correct model by more than 5 deg.
    """
    registered = np.asarray(poses.registered, bool)
    n = registered.shape[0]
    ii, jj = [], []
    for m in matches:
        if not (registered[m.i] and registered[m.j]) or m.uv_i.shape[0] == 0:
            continue
        if float(np.median(epipolar_error_px(m, poses, cameras, camera_of_image))) <= max_error_px:
            ii.append(m.i)
            jj.append(m.j)
    A = sp.coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(n, n))
    _, label = connected_components(A, directed=False)
    groups = [np.flatnonzero(registered & (label == c)) for c in np.unique(label[registered])]
    return sorted(groups, key=lambda g: (-g.shape[0], int(g[0])))


def rotation_cycle_filter(
    rotations: dict[tuple[int, int], np.ndarray],
    max_cycle_error_deg: float = 5.0,
    max_bad_fraction: float = 0.5,
    keep_connected: bool = True,
    candidates: set[tuple[int, int]] | None = None,
) -> set[tuple[int, int]]:
    """Edges to drop because their rotation breaks most of the triangles they close.

    rotations: (a, b) with a < b -> (3, 3) ``R_ba`` (cam_b_from_cam_a).
    A triangle a < b < c is consistent when the angle of ``R_cb R_ba R_ca^T`` is at most
    ``max_cycle_error_deg``. Greedy: while some edge has more than ``max_bad_fraction`` of its
    triangles inconsistent, the worst one (highest bad fraction, then most bad triangles) is
    dropped and the triangles are counted again without it, since one wrong edge also spoils its
    neighbours' triangles; an edge left with no triangle that way is then judged on all of its
    original triangles. Edges on no triangle are never dropped (nothing to check them against),
    and with ``keep_connected`` neither is an edge whose removal would disconnect its two images
    (a doubtful connection is left to robust rotation averaging rather than losing the images).
    candidates: when given, only these edges may be dropped (e.g. new loop edges judged against
    an accepted sequential graph); the others still count in every triangle.
    Returns the dropped (a, b) keys.
    """
    keys = sorted(rotations)
    index = {k: e for e, k in enumerate(keys)}
    adj = _adjacency(keys)
    tri = [(index[(a, b)], index[(b, c)], index[(a, c)]) for a, b in keys for c in adj[a] & adj[b] if c > b]
    if not tri:
        return set()
    t = np.asarray(tri, dtype=np.int64)  # (T, 3) edge ids: ab, bc, ac
    R = np.stack([np.asarray(rotations[k], dtype=np.float64) for k in keys])
    bad = _angle_deg(R[t[:, 1]] @ R[t[:, 0]] @ np.transpose(R[t[:, 2]], (0, 2, 1))) > max_cycle_error_deg
    alive_tri = np.ones(t.shape[0], dtype=bool)
    dropped: set[tuple[int, int]] = set()
    protected = np.zeros(len(keys), dtype=bool)
    if candidates is not None:
        protected = np.array([k not in candidates for k in keys], dtype=bool)

    for _ in range(2 * len(keys)):
        n = np.bincount(t[alive_tri].ravel(), minlength=len(keys)).astype(np.float64)
        nb = np.bincount(t[alive_tri & bad].ravel(), minlength=len(keys)).astype(np.float64)
        frac = np.where((n > 0) & ~protected, nb / np.maximum(n, 1.0), 0.0)
        if not np.any(frac > max_bad_fraction):
            break
        worst = int(np.lexsort((-nb, -frac))[0])
        if keep_connected and _disconnects(adj, dropped, keys[worst]):
            protected[worst] = True
            continue
        dropped.add(keys[worst])
        alive_tri &= ~np.any(t == worst, axis=1)
    # An edge whose triangles all went with dropped edges is judged on all its original triangles
    # (otherwise a wrong edge whose wrong neighbours were dropped first would escape unchecked).
    n_all = np.bincount(t.ravel(), minlength=len(keys))
    nb_all = np.bincount(t[bad].ravel(), minlength=len(keys))
    n_alive = np.bincount(t[alive_tri].ravel(), minlength=len(keys))
    for e in np.flatnonzero((n_all > 0) & (n_alive == 0) & (nb_all > max_bad_fraction * n_all)):
        if candidates is not None and keys[int(e)] not in candidates:
            continue
        if not (keep_connected and _disconnects(adj, dropped, keys[int(e)])):
            dropped.add(keys[int(e)])
    return dropped


def _axis_angle_deg(R: np.ndarray) -> float:
    """Angle in degrees between the optical axes of two cameras related by R (cam_b_from_cam_a)."""
    return float(np.degrees(np.arccos(np.clip(R[2, 2], -1.0, 1.0))))


def closure_check(
    rotations: dict[tuple[int, int], np.ndarray],
    verify: Callable[[int, int], np.ndarray | None],
    max_error_deg: float = 10.0,
    min_misses: int = 3,
    keep_connected: bool = True,
    disconnect_min_misses: int | None = None,
) -> tuple[set[tuple[int, int]], dict[tuple[int, int], np.ndarray]]:
    """Edges on no triangle whose implied placement predicts matches that are missing.

    ``rotation_cycle_filter`` cannot judge an edge that closes no triangle; on a symmetric object
    such an edge is often the one wrong pair joining two groups of views (a ~180 deg flip), with
    no correct pair to outvote it. It can still be tested by what it predicts (the "missing
    correspondences" argument of Zach et al., CVPR 2008). Chaining through an edge (a, b),
    ``R_lk = R_lb R_ba R_ak`` places every neighbour k of a (or a itself) against every
    neighbour l of b (or b). A pair (k, l) predicted to look in directions closer than the
    graph's median edge does (half of the verified pairs are wider) is one that should match, so
    it is verified now, ``verify(k, l)`` (k < l) returning its ``R_lk`` or None. It *supports*
    the edge when its rotation is within ``max_error_deg`` of the prediction, and is a *miss*
    when it does not verify; a pair that verifies with another rotation counts as neither (the
    views overlap; the chained prediction carries the error of three pairs). For a flip the
    predicted neighbours are views of the far side of the object and do not match, while for a
    correct edge a predicted-close pair fails only now and then: each miss is evidence against
    the edge and a single support is strong evidence for it. So an edge with at least
    ``min_misses`` misses and no support is dropped; greedily, most misses first, re-testing the
    others without it (a flip also spoils the predictions of its neighbours' edges), and with
    ``keep_connected`` never when that would disconnect its two images, unless the evidence
    against it is overwhelming: at least ``disconnect_min_misses`` misses (None: never). Such an
    edge is the only link of a group of views to the others (the two sides of a symmetric
    object, two unrelated scenes, two groups of a capture joined by a wrong pair), and keeping it
    would place the whole group wrongly: it is dropped, and the smaller side goes unregistered.

    rotations: (a, b) with a < b -> (3, 3) ``R_ba`` (cam_b_from_cam_a).
    Returns (dropped (a, b) keys, supporting pairs (k, l), k < l, not in ``rotations`` -> their
    verified ``R_lk``, for the edges that were kept).
    """
    keys = sorted(rotations)
    if not keys:
        return set(), {}
    adj = _adjacency(keys)
    # pairs closer than this are squarely in the range where this graph's pairs match
    reference = float(np.median([_axis_angle_deg(np.asarray(rotations[k])) for k in keys]))
    tested: dict[tuple[int, int], np.ndarray | None] = {}
    dropped: set[tuple[int, int]] = set()
    protected: set[tuple[int, int]] = set()

    def rel(x: int, y: int) -> np.ndarray:
        """cam_y_from_cam_x from the edge (x, y)."""
        return np.asarray(rotations[(x, y)]) if x < y else np.asarray(rotations[(y, x)]).T

    def test(a: int, b: int) -> tuple[int, dict[tuple[int, int], np.ndarray]]:
        """(misses, supporting pairs) of edge (a, b), predicting only through edges that have not
        failed the test (dropped, or kept only to stay connected)."""
        failed = dropped | protected
        na = {k for k in adj[a] if (min(a, k), max(a, k)) not in failed}
        nb = {k for k in adj[b] if (min(b, k), max(b, k)) not in failed}
        if na & nb:
            return 0, {}  # on a triangle: the cycle filter's job
        R_ba = rel(a, b)
        miss, support = 0, {}
        for k in sorted({a} | (na - {b})):
            R_ak = np.eye(3) if k == a else rel(k, a)
            for l in sorted({b} | (nb - {a})):
                if (k, l) == (a, b):
                    continue
                R_lk = (np.eye(3) if l == b else rel(b, l)) @ R_ba @ R_ak
                if _axis_angle_deg(R_lk) >= reference:
                    continue
                key, pred = ((k, l), R_lk) if k < l else ((l, k), R_lk.T)
                if key in rotations:
                    if key in failed:
                        continue
                    obs = np.asarray(rotations[key])
                else:
                    if key not in tested:
                        tested[key] = verify(*key)
                    obs = tested[key]
                if obs is None:
                    miss += 1
                elif _angle_deg(obs @ pred.T) <= max_error_deg:
                    support[key] = obs
        return miss, support

    while True:
        results = {e: test(*e) for e in keys if e not in dropped and e not in protected}
        bad = [e for e, (miss, support) in results.items() if miss >= min_misses and not support]
        if not bad:
            break
        worst = min(bad, key=lambda e: (-results[e][0], e))
        if keep_connected and _disconnects(adj, dropped, worst):
            if disconnect_min_misses is None or results[worst][0] < disconnect_min_misses:
                protected.add(worst)
                continue
            logger.info(
                "closure check: pair %s is the only link between two groups of views and %d of the "
                "pairs it predicts to overlap do not match: dropped (the groups are not merged)",
                worst,
                results[worst][0],
            )
        dropped.add(worst)
    added: dict[tuple[int, int], np.ndarray] = {}
    for e in keys:
        if e not in dropped:
            added.update({k: v for k, v in test(*e)[1].items() if k not in rotations})
    return dropped, added


def build_view_graph(
    matches: list[PairMatches],
    tracks: Tracks,
    num_images: int,
    min_shared_tracks: int = 1,
    max_cycle_error_deg: float | None = None,
) -> ViewGraph:
    """One edge per unordered image pair, weighted by shared tracks, largest component only.

    matches: pairs from all windows; a pair matched several times (either direction) keeps the
        estimate with the most inliers, expressed with i < j.
    tracks: observations used to count the tracks shared by each pair (edge weight).
    num_images: N, the number of nodes.
    min_shared_tracks: pairs sharing fewer tracks are not edges.
    max_cycle_error_deg: triangle closure threshold of ``rotation_cycle_filter`` (None, the
        default: no filter; on a sequence with a few noisy keyframe pairs the filter also drops
        correct edges and measurably hurts the result, so it is opt-in here and applied by the
        classical frontend to exhaustive windows, where flips are the failure it targets).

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

    if max_cycle_error_deg is not None:
        drop = rotation_cycle_filter({k: v[1] for k, v in best.items()}, max_cycle_error_deg)
        best = {k: v for k, v in best.items() if k not in drop}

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
