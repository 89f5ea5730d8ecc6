"""Loop association: verified long-range pairs become loop edges of the view graph.

Paper supplement: keyframe global descriptors, cosine similarity above 0.5 gives an extra
matching window, long-range matches are added as loop constraints. Here the extra windows come
from ``windows.plan_loop_windows`` (retrieval over the sequential pass's keyframes) and are
matched and verified by the frontend like any window. This module decides which of their
long-range pairs are kept:

- a *loop pair* is a verified pair whose two images are more than ``min_gap`` positions apart
  in the sequence (no sequential window held both);
- loop pairs are judged against the sequential pairs, which are accepted as they are, by the
  triangle test of ``view_graph.rotation_cycle_filter`` restricted to the loop pairs (greedy,
  worst first: a loop pair is dropped when more than half of the triangles it closes break
  by more than ``max_cycle_error_deg``);
- a loop pair that closes no consistent triangle is dropped too: the window holds each
  keyframe's neighbours, so a true revisit verifies with several of them and the triangles
  (a, b, b') agree, while a pair matched to repeated texture stands alone.

Kept loop pairs stay in their window's matches, so they merge tracks across the loop (bundle
adjustment closes it) and become view-graph edges (rotation averaging spreads the drift over
the loop instead of leaving a seam).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from glob3r_ns.rotation_averaging import RotationAveragingConfig, RotationAveragingResult, average_rotations
from glob3r_ns.types import PairMatches, ViewGraph, WindowPrediction
from glob3r_ns.view_graph import initial_rotations, rotation_cycle_filter

__all__ = [
    "LoopConfig",
    "LoopReport",
    "average_rotations_with_loops",
    "filter_loop_predictions",
    "loop_pairs",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoopConfig:
    """Settings of loop association (sequential plans)."""

    enabled: bool = True
    """Look for loops (revisits) with retrieval over the keyframes."""
    similarity_threshold: float = 0.5
    """Smallest similarity of two keyframes' global descriptors for a loop window (paper: 0.5),
    relative to the median similarity of consecutive keyframes (``retrieval.
    calibrated_similarity``: 0.5 = half as similar as neighbouring keyframes)."""
    min_gap: int | None = None
    """Fewest positions in the sequence between two images for their pair to be a loop pair
    (None: the window size, so no sequential window holds both)."""
    max_per_keyframe: int = 2
    """Most loop candidates per keyframe (the most similar ones)."""
    neighbours: int = 1
    """Keyframes on either side of each candidate keyframe added to its loop window."""
    near_pairs: int = 2
    """Besides the keyframes, each loop window holds the frames of this many most similar pairs
    (by global descriptor) among the frames near its two keyframes (``near_radius``): keyframes
    are sparse, so the keyframes of a revisit can be a wide baseline apart while some of their
    neighbouring frames nearly coincide (0: keyframes only)."""
    near_radius: int | None = None
    """Positions on either side of each loop keyframe searched for ``near_pairs`` (None: the
    window stride, the frames that shared a window with the keyframe)."""
    max_cycle_error_deg: float = 5.0
    """Triangle closure threshold for loop pairs."""
    pose_graph_pass: bool = False
    """Rotation averaging in three passes when loop pairs were kept
    (``average_rotations_with_loops``) instead of one robust pass over all edges. Off by
    default: measured so far only on synthetic graphs (it closes a 30-degree drift that the
    single robust pass leaves open), not yet on the real sets."""


@dataclass(frozen=True)
class LoopReport:
    """What loop association found: candidate windows, verified loop pairs, kept loop pairs
    (i < j)."""

    num_windows: int
    verified: list[tuple[int, int]]
    kept: list[tuple[int, int]]


def _key(m: PairMatches) -> tuple[int, int]:
    return (m.i, m.j) if m.i < m.j else (m.j, m.i)


def _rotation(m: PairMatches) -> np.ndarray:
    """R_ba of the pair oriented a < b."""
    return np.asarray(m.R_ji) if m.i < m.j else np.asarray(m.R_ji).T


def loop_pairs(matches: list[PairMatches], position: np.ndarray, min_gap: int) -> set[tuple[int, int]]:
    """Keys (a < b) of the pairs of ``matches`` more than ``min_gap`` apart in ``position``."""
    return {_key(m) for m in matches if abs(int(position[m.i]) - int(position[m.j])) > min_gap}


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def filter_loop_predictions(
    sequential: list[WindowPrediction],
    loops: list[WindowPrediction],
    position: np.ndarray,
    min_gap: int,
    max_cycle_error_deg: float = 5.0,
) -> tuple[list[WindowPrediction], LoopReport]:
    """The loop windows' predictions without the loop pairs that fail the outlier checks
    (module docstring), and a report. Pairs of a loop window that are not loop pairs (both
    images near each other) are kept as they are."""
    rotations: dict[tuple[int, int], np.ndarray] = {}
    inliers: dict[tuple[int, int], int] = {}
    for p in list(sequential) + list(loops):
        for m in p.matches:
            k = _key(m)
            if k not in rotations or m.num_inliers > inliers[k]:
                rotations[k], inliers[k] = _rotation(m), m.num_inliers
    candidates = loop_pairs([m for p in loops for m in p.matches], position, min_gap)
    candidates -= loop_pairs([m for p in sequential for m in p.matches], position, min_gap)
    if not candidates:
        return list(loops), LoopReport(len(loops), [], [])
    dropped = rotation_cycle_filter(
        rotations, max_cycle_error_deg, keep_connected=False, candidates=set(candidates)
    )
    alive = {k: R for k, R in rotations.items() if k not in dropped}
    adj: dict[int, set[int]] = {}
    for a, b in alive:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)

    def rel(x: int, y: int) -> np.ndarray:  # cam_y_from_cam_x
        return alive[(x, y)] if x < y else alive[(y, x)].T

    for a, b in sorted(candidates - dropped):
        consistent = any(
            _angle_deg(rel(c, b) @ rel(a, c) @ rel(a, b).T) <= max_cycle_error_deg for c in adj[a] & adj[b]
        )
        if not consistent:
            dropped.add((a, b))
    kept = sorted(candidates - dropped)
    logger.info("loops: %d windows, %d loop pairs verified, %d kept", len(loops), len(candidates), len(kept))
    out = [replace(p, matches=[m for m in p.matches if _key(m) not in dropped]) for p in loops]
    return out, LoopReport(len(loops), sorted(candidates), kept)


def average_rotations_with_loops(
    graph: ViewGraph,
    loop_keys: set[tuple[int, int]],
    config: RotationAveragingConfig | None = None,
) -> RotationAveragingResult:
    """Rotation averaging that lets verified loop edges redistribute a large drift.

    A single robust pass treats the few loop edges of a long drifting sequence as outliers: the
    accumulated drift (tens of degrees) sits on them, far beyond the kernel, and the L1 stage
    prefers to leave the whole error on the small set of loop edges rather than spread it over
    the many sequential edges. So, as a pose-graph pass before the robust one:
    1. robust averaging on the sequential edges alone (their outliers are found there);
    2. least squares over the sequential inliers and the loop edges (they passed the triangle
       checks), from pass 1: the drift is spread along the loop;
    3. robust IRLS over all edges from pass 2 (no L1 stage, which would re-open the loop).
    Falls back to the single robust pass when the sequential edges alone do not connect the
    graph. On a synthetic 100-view loop it closes a 30-degree drift to about 2 degrees (the
    single pass leaves 29); a 60-degree drift stays open.
    """
    config = RotationAveragingConfig() if config is None else config
    seq_edges = [e for e in graph.edges if (e.i, e.j) not in loop_keys]
    seq_graph = replace(graph, edges=seq_edges)
    if not loop_keys or len(seq_edges) == len(graph.edges):
        return average_rotations(graph, initial_rotations(graph), config)
    nodes = np.flatnonzero(graph.component)
    ei = np.array([e.i for e in seq_edges], dtype=np.int64)
    ej = np.array([e.j for e in seq_edges], dtype=np.int64)
    adjacency = sp.csr_matrix((np.ones(ei.size), (ei, ej)), shape=(graph.num_images,) * 2)
    labels = connected_components(adjacency, directed=False)[1]
    if np.unique(labels[nodes]).size > 1:  # the sequence alone is not connected: no drift to spread
        return average_rotations(graph, initial_rotations(graph), config)
    first = average_rotations(seq_graph, initial_rotations(seq_graph), config)
    inlier = {(e.i, e.j) for e, ok in zip(seq_edges, first.inlier, strict=True) if ok}
    ls_graph = replace(
        graph, edges=[e for e in graph.edges if (e.i, e.j) in inlier or (e.i, e.j) in loop_keys]
    )
    least_squares = replace(config, l1_iterations=0, kernel_scale_deg=1e4, outlier_threshold_deg=1e4)
    second = average_rotations(ls_graph, first.rotations, least_squares, gauge=first.gauge)
    return average_rotations(graph, second.rotations, replace(config, l1_iterations=0), gauge=first.gauge)
