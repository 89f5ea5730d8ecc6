"""Robust rotation averaging on the view graph (Chatterjee & Govindu, "Robust relative rotation
averaging", TPAMI 2018): an L1 stage followed by IRLS with a robust kernel, on the Lie algebra.

Absolute rotations are ``cam_from_world``; an edge (i, j) measures ``R_ji`` with ``R_j = R_ji R_i``.
Rotations are updated on the right, ``R_i <- R_i exp(w_i)`` (a perturbation in world axes), so the
residual of an edge, ``r_ij = log(R_j^T R_ji R_i)``, changes to first order as
``r_ij + w_i - w_j``. The linear system for the updates is the graph's incidence matrix (times the
3x3 identity): every step is one sparse weighted-Laplacian solve with three right-hand sides.
The gauge is fixed by holding one rotation (``w_gauge = 0``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from glob3r_ns.geometry import project_to_so3, so3_exp, so3_log
from glob3r_ns.types import ViewGraph
from glob3r_ns.view_graph import spanning_tree_root

__all__ = ["RotationAveragingConfig", "RotationAveragingResult", "average_rotations", "edge_residuals_deg"]

logger = logging.getLogger(__name__)

# graphs up to this many images solve their Laplacian dense
_DENSE_MAX = 2000


@dataclass(frozen=True)
class RotationAveragingConfig:
    """Settings of the L1 + IRLS rotation averaging."""

    l1_iterations: int = 10
    """Outer relinearisations of the L1 stage (each solves an L1 problem for the updates)."""
    l1_inner_iterations: int = 10
    """IRLS iterations that solve each linearised L1 problem (weights 1 / |residual|)."""
    l1_smoothing_deg: float = 0.5
    """IRLS weights of the L1 stage are 1 / max(|residual|, this): larger values stop edges that
    happen to be fitted exactly (the spanning tree's) from pinning the solution."""
    irls_iterations: int = 30
    """Iterations of the robust IRLS stage that follows the L1 stage."""
    kernel: Literal["geman_mcclure", "cauchy"] = "geman_mcclure"
    """Robust kernel of the IRLS stage."""
    kernel_scale_deg: float = 5.0
    """Scale (sigma) of the robust kernel in degrees; residuals far above it get ~zero weight."""
    outlier_threshold_deg: float = 5.0
    """Edges whose final residual angle exceeds this are reported as outliers."""
    convergence_deg: float = 1e-4
    """Stop a stage once the largest rotation update (degrees) falls below this."""
    min_weight: float = 1e-6
    """Floor on IRLS edge weights (relative), keeps every Laplacian solve well posed."""


@dataclass(frozen=True)
class RotationAveragingResult:
    """Averaged rotations and per-edge diagnostics (edges in ``graph.edges`` order).

    rotations: (N, 3, 3) cam_from_world; identity for images not registered.
    registered: (N,) bool, images of the largest component that stays connected by inlier edges.
    residual_deg: (E,) angle of ``R_j^T R_ji R_i`` for each edge.
    inlier: (E,) bool, ``residual_deg <= outlier_threshold_deg``.
    gauge: the image whose rotation was held fixed.
    """

    rotations: np.ndarray
    registered: np.ndarray
    residual_deg: np.ndarray
    inlier: np.ndarray
    gauge: int

    @property
    def outlier(self) -> np.ndarray:
        """(E,) bool, edges rejected as outliers."""
        return ~self.inlier


def _edge_arrays(graph: ViewGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ei = np.array([e.i for e in graph.edges], dtype=np.int64)
    ej = np.array([e.j for e in graph.edges], dtype=np.int64)
    Rji = np.stack([e.R_ji for e in graph.edges]) if graph.edges else np.zeros((0, 3, 3))
    return ei, ej, Rji


def _residuals(R: np.ndarray, ei: np.ndarray, ej: np.ndarray, Rji: np.ndarray) -> np.ndarray:
    """(E, 3) axis-angle residuals log(R_j^T R_ji R_i) in world axes."""
    return so3_log(np.swapaxes(R[ej], -1, -2) @ Rji @ R[ei])


def edge_residuals_deg(graph: ViewGraph, rotations: np.ndarray) -> np.ndarray:
    """(E,) angle in degrees between each edge's relative rotation and ``R_j R_i^T``."""
    ei, ej, Rji = _edge_arrays(graph)
    return np.degrees(np.linalg.norm(_residuals(rotations, ei, ej, Rji), axis=-1))


class _LaplacianSolver:
    """Weighted least squares min sum_e w_e ||w_i - w_j + r_e||^2 over node updates (gauge held)."""

    def __init__(self, nodes: np.ndarray, gauge: int, ei: np.ndarray, ej: np.ndarray, num_images: int):
        self.nodes = nodes  # images that are unknowns, gauge excluded
        index = -np.ones(num_images, dtype=np.int64)
        index[nodes] = np.arange(nodes.shape[0])
        self.a, self.b = index[ei], index[ej]  # -1 for the gauge
        E, n = ei.shape[0], nodes.shape[0]
        rows = np.concatenate([np.arange(E), np.arange(E)])
        cols = np.concatenate([self.a, self.b])
        vals = np.concatenate([np.ones(E), -np.ones(E)])  # row e: w_i - w_j
        ok = cols >= 0
        self.A = sp.csr_matrix((vals[ok], (rows[ok], cols[ok])), shape=(E, n))
        self.num_images = num_images
        self.gauge = gauge

    def solve(self, residual: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """(E, 3) residuals, (E,) weights -> (N, 3) updates (zero at the gauge and outside)."""
        W = sp.diags(weight)
        L = self.A.T @ W @ self.A
        rhs = np.asarray(-(self.A.T @ (weight[:, None] * residual)))
        if L.shape[0] <= _DENSE_MAX:  # random view graphs fill in: a dense solve is far faster
            x = np.linalg.solve(L.toarray(), rhs)
        else:  # symmetric ordering for the (sequence-like, banded) large graphs
            x = spla.splu(L.tocsc(), permc_spec="MMD_AT_PLUS_A").solve(rhs)
        out = np.zeros((self.num_images, 3))
        out[self.nodes] = x
        return out


def _kernel_weight(angle: np.ndarray, config: RotationAveragingConfig) -> np.ndarray:
    s2 = np.radians(config.kernel_scale_deg) ** 2
    if config.kernel == "geman_mcclure":
        # rho(x) = x^2 / (x^2 + s^2): weight rho'(x) / (2 x) ~ s^2 / (x^2 + s^2)^2 (times s^2)
        return (s2 / (angle**2 + s2)) ** 2
    if config.kernel == "cauchy":
        return 1.0 / (1.0 + angle**2 / s2)
    raise ValueError(f"unknown kernel {config.kernel!r}; use 'geman_mcclure' or 'cauchy'")


def average_rotations(
    graph: ViewGraph,
    initial: np.ndarray,
    config: RotationAveragingConfig = RotationAveragingConfig(),
    gauge: int | None = None,
) -> RotationAveragingResult:
    """Robust global rotations from the relative rotations of ``graph``'s edges.

    graph: view graph (its edges connect ``graph.component``).
    initial: (N, 3, 3) cam_from_world start, e.g. ``view_graph.initial_rotations(graph)``.
    gauge: image whose rotation is held fixed (default: the spanning-tree root).
    """
    N = graph.num_images
    initial = np.asarray(initial, dtype=np.float64)
    if initial.shape != (N, 3, 3):
        raise ValueError(f"initial rotations must be ({N}, 3, 3), got {initial.shape}")
    gauge = spanning_tree_root(graph) if gauge is None else int(gauge)
    if not graph.component[gauge]:
        raise ValueError(f"gauge image {gauge} is not in the view graph's kept component")
    ei, ej, Rji = _edge_arrays(graph)
    R = initial.copy()
    R[~graph.component] = np.eye(3)
    if ei.shape[0] == 0:
        return RotationAveragingResult(R, graph.component.copy(), np.zeros(0), np.zeros(0, bool), gauge)

    nodes = np.flatnonzero(graph.component)
    solver = _LaplacianSolver(nodes[nodes != gauge], gauge, ei, ej, N)
    tol = np.radians(config.convergence_deg)
    delta = np.radians(config.l1_smoothing_deg)

    # Stage 1: L1 averaging. Each outer step solves min_w sum_e ||w_i - w_j + r_e|| by IRLS.
    for it in range(config.l1_iterations):
        r = _residuals(R, ei, ej, Rji)
        w = np.zeros((N, 3))
        for _ in range(config.l1_inner_iterations):
            e = np.linalg.norm(w[ei] - w[ej] + r, axis=-1)
            weight = 1.0 / np.maximum(e, delta)
            weight = np.maximum(weight / weight.max(), config.min_weight)
            w_new = solver.solve(r, weight)
            converged = np.abs(w_new - w).max() < tol
            w = w_new
            if converged:
                break
        R = R @ so3_exp(w)
        step = np.linalg.norm(w, axis=-1).max()
        logger.debug("L1 rotation averaging step %d: max update %.3g deg", it, np.degrees(step))
        if step < tol:
            break

    # Stage 2: IRLS with a robust kernel (relinearised every iteration).
    for it in range(config.irls_iterations):
        r = _residuals(R, ei, ej, Rji)
        weight = _kernel_weight(np.linalg.norm(r, axis=-1), config)
        weight = np.maximum(weight / max(weight.max(), 1e-300), config.min_weight)
        w = solver.solve(r, weight)
        R = R @ so3_exp(w)
        step = np.linalg.norm(w, axis=-1).max()
        logger.debug("IRLS rotation averaging step %d: max update %.3g deg", it, np.degrees(step))
        if step < tol:
            break

    # remove the round-off of many products; the gauge never moved (its update is 0)
    R = project_to_so3(R)
    R[gauge] = initial[gauge]
    residual_deg = np.degrees(np.linalg.norm(_residuals(R, ei, ej, Rji), axis=-1))
    inlier = residual_deg <= config.outlier_threshold_deg

    # images stay registered if they are in the largest part still connected by inlier edges
    adjacency = sp.csr_matrix((np.ones(int(inlier.sum())), (ei[inlier], ej[inlier])), shape=(N, N))
    _, labels = connected_components(adjacency, directed=False)
    sizes = np.bincount(labels[nodes], minlength=labels.max() + 1)
    registered = (
        labels == labels[gauge] if sizes[labels[gauge]] == sizes.max() else labels == np.argmax(sizes)
    )
    registered &= graph.component
    R[~registered] = np.eye(3)
    logger.info(
        "rotation averaging: %d of %d edges inliers (median residual %.2f deg), %d images registered",
        int(inlier.sum()),
        inlier.shape[0],
        float(np.median(residual_deg)),
        int(registered.sum()),
    )
    return RotationAveragingResult(R, registered, residual_deg, inlier, gauge)
