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

Several cameras (``calibrate_across_cameras``). A photo collection has many cameras (a camera per
image size: zoomed internet photos, portrait and landscape shots of one phone), most with one or
two images and so with no pair of their own. A pair between two cameras constrains both focals
through the same cost with ``E = K_j(f_j)^T F K_i(f_i)`` (GLOMAP's view-graph calibration
optimises that cost over every camera). Here each camera that its own pairs do not determine gets
a 1-D search of its focal with the other cameras' focals held at their current values (block
coordinate descent on the joint cost, each step a global search on the grid, so that a start at
the prior several times off the truth is no local trap), sweeping until no focal moves, then one
joint least-squares step; a camera is determined when two of its pairs fit its focal and doubling
or halving it raises their cost (the contrast test above), and when only the focals' common scale
is flat (the degeneracy above) their ratios are kept and none is determined.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.optimize import minimize_scalar

__all__ = [
    "calibrate_across_cameras",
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
) -> tuple[float, bool]:
    """Focal length in pixels of one camera shared by all pairs, and whether the pairs determine
    it (``focal_is_determined``; else the focal is the prior).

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
        return prior_factor * float(max(width, height)), False
    F, w = F[useful], w[useful]

    def total(v: float) -> float:
        return focal_cost(np.exp(v), F, w, width, height, cap)

    costs = (w[:, None] * np.minimum(C[useful], cap)).sum(0) / max(np.sum(w), 1e-300)  # = total on the grid
    k = int(np.argmin(costs))
    lo, hi = log_f[max(k - 1, 0)], log_f[min(k + 1, grid - 1)]
    res = minimize_scalar(total, bounds=(lo, hi), method="bounded", options={"xatol": 1e-6})
    best = float(res.x) if res.fun <= costs[k] else float(log_f[k])
    return float(np.exp(best)), True


def _cross_cost(
    f_i: np.ndarray, f_j: np.ndarray, F: np.ndarray, size_i: np.ndarray, size_j: np.ndarray
) -> np.ndarray:
    """(P,) uncapped cost of pairs F (P, 3, 3) whose two images have focals f_i, f_j (P,) pixels
    and sizes size_i, size_j (P, 2) (principal points at the centres): ``_pair_costs`` with a
    camera on each side."""
    P = F.shape[0]
    Ki = np.zeros((P, 3, 3))
    Kj = np.zeros((P, 3, 3))
    Ki[:, 0, 0] = Ki[:, 1, 1] = f_i
    Kj[:, 0, 0] = Kj[:, 1, 1] = f_j
    Ki[:, :2, 2], Kj[:, :2, 2] = size_i / 2.0, size_j / 2.0
    Ki[:, 2, 2] = Kj[:, 2, 2] = 1.0
    E = np.einsum("pji,pjk,pkl->pil", Kj, F, Ki)  # K_j^T F K_i
    sv = np.linalg.svd(E, compute_uv=False)
    return (sv[:, 0] - sv[:, 1]) / np.maximum(sv[:, 0] + sv[:, 1], 1e-300)


def calibrate_across_cameras(
    focals: np.ndarray,
    determined: np.ndarray,
    sizes: np.ndarray,
    cams_i: np.ndarray,
    cams_j: np.ndarray,
    F_list: Sequence[np.ndarray],
    weights: Sequence[float] | np.ndarray | None = None,
    min_factor: float = 0.3,
    max_factor: float = 5.0,
    grid: int = 120,
    cap: float = 0.5,
    min_pairs: int = 2,
    max_sweeps: int = 10,
) -> tuple[np.ndarray, np.ndarray]:
    """Focals of the cameras that their own pairs do not determine, from the pairs between
    cameras (module docstring).

    focals: (C,) start focal of every camera in pixels (the determined ones stay as they are);
    determined: (C,) bool, the focal is already determined (e.g. by ``estimate_shared_focal``);
    sizes: (C, 2) width, height per camera (principal point at the centre); cams_i / cams_j (P,):
    the cameras of the two images of each pair; F_list: P matrices with ``x_j^T F x_i = 0`` in
    pixels; weights: (P,) (e.g. inlier counts) or None; min_factor / max_factor / grid: the
    search grid (``estimate_shared_focal``'s); min_pairs: pairs a camera's focal must fit (cost
    below ``FIT_MAX``): one pair between two cameras gives two equations (Kruppa's), a second
    one over-determines the focal and can refute the first.

    Tests, after the search: a camera is determined when its pairs fit it and doubling or halving
    its focal alone raises the mean capped cost of its pairs by more than ``CONTRAST``
    (``estimate_shared_focal``'s test of one pair). A camera that fails goes back to its start and
    its pairs leave the search, which is run again without them. When, with no camera determined
    beforehand, doubling or halving every focal together raises the cost by no more than that, the
    pairs determine the focals' ratios only (the known degeneracy: optical axes that meet in one
    point, as around an object or a building, or nearly coincide, as in forward motion): the
    focals keep those ratios with their geometric mean at the start's, and none is determined.

    Returns the (C,) focals and the (C,) bool determined flags.
    """
    focals = np.asarray(focals, dtype=np.float64).copy()
    start = focals.copy()
    found = np.asarray(determined, dtype=bool).copy()
    if len(F_list) == 0:
        return focals, found
    sizes = np.asarray(sizes, dtype=np.float64).reshape(-1, 2)
    cams_i, cams_j = np.asarray(cams_i, dtype=np.int64), np.asarray(cams_j, dtype=np.int64)
    F = np.asarray(F_list, dtype=np.float64).reshape(-1, 3, 3)
    F = F / np.linalg.norm(F, axis=(1, 2), keepdims=True)
    w = np.ones(F.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    if not (cams_i.shape == cams_j.shape == w.shape == (F.shape[0],)):
        raise ValueError(f"cams_i, cams_j and weights must have shape ({F.shape[0]},)")
    any_fixed = bool(found.any())
    active = np.ones(F.shape[0], dtype=bool)  # pairs still in the search

    def cost(x: np.ndarray, cams: list[int], sel: np.ndarray) -> np.ndarray:
        """(len(sel),) cost of pairs ``sel`` with ``cams``' log focals at x, the others as they are."""
        f = focals.copy()
        f[cams] = np.exp(x)
        return _cross_cost(f[cams_i[sel]], f[cams_j[sel]], F[sel], sizes[cams_i[sel]], sizes[cams_j[sel]])

    def pairs_of(cams: list[int]) -> np.ndarray:
        return np.flatnonzero(active & (np.isin(cams_i, cams) | np.isin(cams_j, cams)))

    def mean_capped(x: np.ndarray, cams: list[int], sel: np.ndarray) -> float:
        return float((w[sel] * np.minimum(cost(x, cams, sel), cap)).sum() / max(float(w[sel].sum()), 1e-300))

    def grid_costs(c: int, sel: np.ndarray, log_f: np.ndarray) -> np.ndarray:
        """(G,) ``mean_capped`` of pairs ``sel`` with camera c's log focal at each of ``log_f``,
        in one batch of G x len(sel) pairs."""
        G, P = log_f.shape[0], sel.shape[0]
        f = np.broadcast_to(np.exp(log_f)[:, None], (G, P))
        f_i = np.where(cams_i[sel] == c, f, focals[cams_i[sel]]).ravel()
        f_j = np.where(cams_j[sel] == c, f, focals[cams_j[sel]]).ravel()
        tile = np.tile(sel, G)
        r = _cross_cost(f_i, f_j, F[tile], sizes[cams_i[tile]], sizes[cams_j[tile]]).reshape(G, P)
        return (w[sel] * np.minimum(r, cap)).sum(1) / max(float(w[sel].sum()), 1e-300)

    def descend(cams: list[int]) -> None:
        """Block coordinate descent of the capped joint cost, a global 1-D grid search per camera."""
        for _ in range(max_sweeps):
            moved = 0.0
            for c in cams:
                sel = pairs_of([c])
                log_f = _log_grid(int(sizes[c, 0]), int(sizes[c, 1]), min_factor, max_factor, grid)
                costs = grid_costs(c, sel, log_f)
                g = int(np.argmin(costs))
                lo, hi = log_f[max(g - 1, 0)], log_f[min(g + 1, grid - 1)]
                res = minimize_scalar(
                    lambda v, c=c, sel=sel: mean_capped(np.array([v]), [c], sel),
                    bounds=(lo, hi), method="bounded", options={"xatol": 1e-6},
                )
                best = float(res.x) if res.fun <= costs[g] else float(log_f[g])
                moved = max(moved, abs(best - np.log(focals[c])))
                focals[c] = float(np.exp(best))
            if moved < 1e-4:
                return

    def polish(cams: list[int]) -> None:
        """Joint least squares of the costs of the pairs under the cap: coordinate descent crawls
        along a valley (the focals' common scale) that the joint step crosses."""
        from scipy.optimize import least_squares
        from scipy.sparse import lil_matrix

        sel = pairs_of(cams)
        x0 = np.log(focals[cams])
        sel = sel[cost(x0, cams, sel) < cap]
        if sel.shape[0] == 0:
            return
        col = {c: k for k, c in enumerate(cams)}
        pattern = lil_matrix((sel.shape[0], len(cams)), dtype=np.int8)
        for row, p in enumerate(sel):
            for c in (int(cams_i[p]), int(cams_j[p])):
                if c in col:
                    pattern[row, col[c]] = 1
        sw = np.sqrt(w[sel] / w[sel].sum())
        # one camera: a dense Jacobian (SciPy's sparse trust-region step needs two variables and
        # fails with an IndexError on one)
        res = least_squares(
            lambda x: sw * cost(x, cams, sel), x0, jac_sparsity=pattern if len(cams) > 1 else None,
            loss="soft_l1", f_scale=FIT_MAX,
            xtol=1e-10, ftol=1e-12, gtol=1e-12, max_nfev=200,
        )
        every = pairs_of(cams)
        if np.all(np.isfinite(res.x)) and mean_capped(res.x, cams, every) <= mean_capped(x0, cams, every):
            focals[cams] = np.exp(res.x)

    def rise(cams: list[int], v: np.ndarray) -> float:
        """How much doubling or halving ``cams``' focals along v raises their pairs' mean capped cost."""
        sel = pairs_of(cams)
        x0 = np.log(focals[cams])
        base = mean_capped(x0, cams, sel)
        return min(mean_capped(x0 + np.log(2.0) * v, cams, sel), mean_capped(x0 - np.log(2.0) * v, cams, sel)) - base

    def fits(c: int) -> bool:
        sel = pairs_of([c])
        return int((cost(np.log(focals[[c]]), [c], sel) < FIT_MAX).sum()) >= min_pairs

    free = [int(c) for c in np.flatnonzero(~found) if pairs_of([int(c)]).shape[0] > 0]
    # the cameras with the most pair weight to determined cameras first: their start is the best
    free.sort(key=lambda c: -float(w[((cams_i == c) & found[cams_j]) | ((cams_j == c) & found[cams_i])].sum()))
    while free:
        descend(free)
        polish(free)
        rejected = [c for c in free if not fits(c) or rise([c], np.ones(1)) <= CONTRAST]
        for c in rejected:
            focals[c] = start[c]
            active &= (cams_i != c) & (cams_j != c)
        free = [c for c in free if c not in rejected]
        if rejected:
            continue
        if not any_fixed and rise(free, np.ones(len(free))) <= CONTRAST:
            # only the ratios are determined: keep them, around the start's geometric mean
            focals[free] *= float(np.exp(np.mean(np.log(start[free]) - np.log(focals[free]))))
            break
        found[free] = True
        break
    return focals, found
