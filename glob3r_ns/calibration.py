"""Self-calibration of a shared focal length from fundamental matrices.

For the right calibration K, E = K^T F K is an essential matrix: its two non-zero singular values
are equal. The cost of a focal f is the weighted sum over pairs of (s1 - s2) / (s1 + s2) of the
singular values of E(f) (the cost GLOMAP uses for its view-graph calibration), each term capped
at ``cap`` so that a few wrong F matrices cannot dominate. We search f on a log-spaced grid over
``[min_factor, max_factor] * max(width, height)`` and refine the best grid value with a bounded
1-D minimisation. The principal point is the image centre (w / 2, h / 2 in the +0.5 pixel
convention, where the top-left pixel centre is (0.5, 0.5)); pixels are square.

A weak prior ``prior_weight * log(f / f_prior)^2`` (f_prior = ``prior_factor * max(w, h)``, COLMAP's
1.2) is added to the cost. It matters only where the data do not constrain f: when the optical
axes of a pair meet in one point (a turntable / orbit around an object, e.g. nerf_synthetic),
E(f) has equal singular values for *every* f, so the data term is flat and noise alone would
pick f; the prior then keeps f near the usual field of view instead of a bound of the search.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = ["calibration_matrix", "estimate_shared_focal", "focal_cost"]


def calibration_matrix(f: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with focal ``f``, square pixels, principal point at the image centre."""
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def focal_cost(
    f: float, F: np.ndarray, weights: np.ndarray, width: int, height: int, cap: float = 0.5
) -> float:
    """Weighted self-calibration cost of focal ``f`` for (P, 3, 3) fundamental matrices F."""
    K = calibration_matrix(f, width, height)
    E = np.einsum("ji,pjk,kl->pil", K, F, K)  # K^T F K
    s = np.linalg.svd(E, compute_uv=False)
    r = (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)
    return float(np.sum(weights * np.minimum(r, cap)) / max(np.sum(weights), 1e-300))


def estimate_shared_focal(
    F_list: Sequence[np.ndarray],
    weights: Sequence[float] | np.ndarray | None,
    width: int,
    height: int,
    min_factor: float = 0.3,
    max_factor: float = 5.0,
    grid: int = 120,
    cap: float = 0.5,
    prior_factor: float = 1.2,
    prior_weight: float = 0.02,
) -> float:
    """Focal length in pixels of one camera shared by all pairs.

    F_list: fundamental matrices (3, 3) between images of that camera, ``x_j^T F x_i = 0`` in
        pixels (+0.5 convention); any scale.
    weights: per-pair weights (e.g. inlier counts), or None for equal weights.
    width, height: image size in pixels (principal point fixed at the centre).
    prior_factor, prior_weight: the weak focal prior (see module docstring); weight 0 disables it.
    Raises ValueError when F_list is empty (no pair to calibrate from).
    """
    if len(F_list) == 0:
        raise ValueError("estimate_shared_focal needs at least one fundamental matrix")
    F = np.asarray(F_list, dtype=np.float64).reshape(-1, 3, 3)
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)
    w = np.ones(F.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (F.shape[0],):
        raise ValueError(f"weights must have shape ({F.shape[0]},), got {w.shape}")
    scale = float(max(width, height))
    log_f = np.linspace(np.log(min_factor * scale), np.log(max_factor * scale), grid)
    log_prior = np.log(prior_factor * scale)

    def total(v: float) -> float:
        return focal_cost(np.exp(v), F, w, width, height, cap) + prior_weight * (v - log_prior) ** 2

    costs = np.array([total(v) for v in log_f])
    k = int(np.argmin(costs))
    lo, hi = log_f[max(k - 1, 0)], log_f[min(k + 1, grid - 1)]
    res = minimize_scalar(
        total,
        bounds=(lo, hi),
        method="bounded",
        options={"xatol": 1e-6},
    )
    best = float(res.x) if res.fun <= costs[k] else float(log_f[k])
    return float(np.exp(best))
