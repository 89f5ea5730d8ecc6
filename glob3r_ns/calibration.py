"""Self-calibration of a shared focal length from fundamental matrices.

For the right calibration K, E = K^T F K is an essential matrix: its two non-zero singular values
are equal. The cost of a focal f is the weighted sum over pairs of (s1 - s2) / (s1 + s2) of the
singular values of E(f) (the cost GLOMAP uses for its view-graph calibration), each term capped
at ``cap`` so that a few wrong F matrices cannot dominate. We search f on a log-spaced grid over
``[min_factor, max_factor] * max(width, height)`` and refine the best grid value with a bounded
1-D minimisation. The principal point is the image centre (w / 2, h / 2 in the +0.5 pixel
convention, where the top-left pixel centre is (0.5, 0.5)); pixels are square.

Degenerate pairs. When the optical axes of a pair meet in one point (a turntable or an orbit
around an object, e.g. nerf_synthetic), E(f) has equal singular values for *every* f: the pair
says nothing about the focal, and its noise alone would pick one (measured on a synthetic orbit:
140 px for a true 280). So each pair is first tested on its own: it is *informative* when its
cost has a clear minimum (below ``fit_max``) that rises by more than ``contrast`` at half and at
twice that focal. Only informative pairs enter the shared estimate, and when too few pairs are
informative (fewer than ``min_informative`` or ``min_informative_fraction`` of them) the focal is
unobservable from pairs: we return COLMAP's prior ``prior_factor * max(w, h)`` and let bundle
adjustment, which sees all views at once, free it (measured: from 1.2 * max on the synthetic
orbit BA converges to the true focal within 0.01 %). ``focal_is_determined`` tells the caller
which case it is: forward motion (the epipoles near the image centre, the optical axes nearly
coincide) is degenerate in the same way, and there bundle adjustment does not determine the focal
either; ``intrinsics.select_intrinsics`` then tries focal hypotheses and frees the focal only when
the data pin it down.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = [
    "calibration_matrix",
    "estimate_shared_focal",
    "focal_cost",
    "focal_is_determined",
    "informative_pairs",
]


def calibration_matrix(f: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with focal ``f``, square pixels, principal point at the image centre."""
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _pair_costs(f: float, F: np.ndarray, width: int, height: int) -> np.ndarray:
    """(P,) uncapped (s1 - s2) / (s1 + s2) of K(f)^T F K(f) for (P, 3, 3) F."""
    K = calibration_matrix(f, width, height)
    E = np.einsum("ji,pjk,kl->pil", K, F, K)  # K^T F K
    s = np.linalg.svd(E, compute_uv=False)
    return (s[:, 0] - s[:, 1]) / np.maximum(s[:, 0] + s[:, 1], 1e-300)


def focal_cost(
    f: float, F: np.ndarray, weights: np.ndarray, width: int, height: int, cap: float = 0.5
) -> float:
    """Weighted self-calibration cost of focal ``f`` for (P, 3, 3) fundamental matrices F."""
    r = _pair_costs(f, F, width, height)
    return float(np.sum(weights * np.minimum(r, cap)) / max(np.sum(weights), 1e-300))


FIT_MAX = 0.02
"""An informative pair's own cost minimum is below this."""
CONTRAST = 0.01
"""...and its cost rises by more than this at half and at twice that focal."""


def _log_grid(width: int, height: int, min_factor: float, max_factor: float, grid: int) -> np.ndarray:
    """(G,) log-spaced focal search grid (natural log of pixels)."""
    scale = float(max(width, height))
    return np.linspace(np.log(min_factor * scale), np.log(max_factor * scale), grid)


def _cost_matrix(F: np.ndarray, width: int, height: int, log_f: np.ndarray) -> np.ndarray:
    """(P, G) uncapped cost of every pair at every grid focal."""
    return np.stack([_pair_costs(np.exp(v), F, width, height) for v in log_f], 1)


def _informative(
    C: np.ndarray, log_f: np.ndarray, F: np.ndarray, width: int, height: int, fit_max: float, contrast: float
) -> np.ndarray:
    """(P,) bool from the (P, G) cost matrix ``C`` of pairs ``F`` on grid ``log_f``."""
    grid = log_f.shape[0]
    best = np.argmin(C, 1)
    inside = (best > 0) & (best < grid - 1)  # a minimum at the search bound is no minimum
    rows = np.arange(F.shape[0])
    c_best = C[rows, best]
    f_best = np.exp(log_f[best])
    half = np.array([_pair_costs(f / 2.0, F[p : p + 1], width, height)[0] for p, f in enumerate(f_best)])
    double = np.array([_pair_costs(f * 2.0, F[p : p + 1], width, height)[0] for p, f in enumerate(f_best)])
    rise = np.minimum(half, double) - c_best
    return inside & (c_best < fit_max) & (rise > contrast)


def informative_pairs(
    F: np.ndarray,
    width: int,
    height: int,
    min_factor: float = 0.3,
    max_factor: float = 5.0,
    grid: int = 120,
    fit_max: float = FIT_MAX,
    contrast: float = CONTRAST,
) -> np.ndarray:
    """(P,) bool: pairs whose own cost pins the focal down (see module docstring).

    F: (P, 3, 3) fundamental matrices normalised to unit Frobenius norm.
    """
    log_f = _log_grid(width, height, min_factor, max_factor, grid)
    return _informative(_cost_matrix(F, width, height, log_f), log_f, F, width, height, fit_max, contrast)


def _enough(useful: np.ndarray, min_informative: int, min_informative_fraction: float) -> bool:
    return bool(useful.sum() >= max(min_informative, min_informative_fraction * useful.shape[0]))


def focal_is_determined(
    F_list: Sequence[np.ndarray],
    width: int,
    height: int,
    min_factor: float = 0.3,
    max_factor: float = 5.0,
    grid: int = 120,
    min_informative: int = 3,
    min_informative_fraction: float = 0.2,
) -> bool:
    """Whether ``estimate_shared_focal`` would estimate the focal from these pairs (enough of them
    are informative) rather than return its prior. False for no pair."""
    if len(F_list) == 0:
        return False
    F = np.asarray(F_list, dtype=np.float64).reshape(-1, 3, 3)
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)
    useful = informative_pairs(F, width, height, min_factor, max_factor, grid)
    return _enough(useful, min_informative, min_informative_fraction)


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
    min_informative: int = 3,
    min_informative_fraction: float = 0.2,
) -> float:
    """Focal length in pixels of one camera shared by all pairs.

    F_list: fundamental matrices (3, 3) between images of that camera, ``x_j^T F x_i = 0`` in
        pixels (+0.5 convention); any scale.
    weights: per-pair weights (e.g. inlier counts), or None for equal weights.
    width, height: image size in pixels (principal point fixed at the centre).
    prior_factor: the focal returned (times max(width, height)) when the pairs do not determine it.
    min_informative, min_informative_fraction: how many informative pairs are needed.
    Raises ValueError when F_list is empty (no pair to calibrate from).
    """
    if len(F_list) == 0:
        raise ValueError("estimate_shared_focal needs at least one fundamental matrix")
    F = np.asarray(F_list, dtype=np.float64).reshape(-1, 3, 3)
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)
    w = np.ones(F.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (F.shape[0],):
        raise ValueError(f"weights must have shape ({F.shape[0]},), got {w.shape}")
    log_f = _log_grid(width, height, min_factor, max_factor, grid)
    C = _cost_matrix(F, width, height, log_f)  # computed once: informativeness and the shared cost
    useful = _informative(C, log_f, F, width, height, FIT_MAX, CONTRAST)
    if not _enough(useful, min_informative, min_informative_fraction):
        return prior_factor * float(max(width, height))
    F, w = F[useful], w[useful]

    def total(v: float) -> float:
        return focal_cost(np.exp(v), F, w, width, height, cap)

    costs = (w[:, None] * np.minimum(C[useful], cap)).sum(0) / max(np.sum(w), 1e-300)  # = total on the grid
    k = int(np.argmin(costs))
    lo, hi = log_f[max(k - 1, 0)], log_f[min(k + 1, grid - 1)]
    res = minimize_scalar(total, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    best = float(res.x) if res.fun <= costs[k] else float(log_f[k])
    return float(np.exp(best))
