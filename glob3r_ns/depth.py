"""Dense depth in the reconstruction's units, from every frontend.

After bundle adjustment the sparse tracks give reliable depths at their pixels. For each image
with a prior depth map (learned frontends) we estimate one scale factor between prior and sparse
depths with RANSAC (one sample fixes a scale hypothesis), refine it on the inliers, and return
the rescaled depth (the paper's "Dense Reconstruction"). Without priors (the classical frontend)
``dense_depth`` runs multi-view stereo from the optimised cameras (``glob3r_ns.mvs``), whose depth
is in scene units by construction; the same RANSAC fit then *checks* that (scale 1 within
``max_scale_deviation``). Either way a frame whose scale cannot be fitted or checked gets no
depth and is listed in ``DenseDepth.skipped``: never a depth in the wrong units. Depth is z-depth
in the camera frame (OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glob3r_ns.types import DenseDepth, FramePrior, Reconstruction

__all__ = [
    "DepthAlignConfig",
    "ScaleFit",
    "align_dense_depth",
    "check_depth_scale",
    "dense_depth",
    "fit_depth_scale",
    "keyframe_scale_sources",
    "sparse_depths",
]


@dataclass(frozen=True)
class DepthAlignConfig:
    """How prior depth maps are scaled to the reconstruction."""

    ransac_iterations: int = 200
    """RANSAC hypotheses per image (each from one sparse sample)."""
    inlier_relative_error: float = 0.05
    """A sparse depth is an inlier when |s * prior - sparse| < this * sparse."""
    min_inliers: int = 10
    """Images with fewer inlier samples get no dense depth."""
    min_confidence: float = 0.1
    """Prior pixels with depth confidence below this are invalid (paper: 0.1)."""
    seed: int = 0
    """Random seed of the RANSAC sampling."""
    max_scale_deviation: float = 0.02
    """Depth that is already in scene units (multi-view stereo) passes the check when its fitted
    scale is within 1 +- this; otherwise the frame gets no depth."""


@dataclass(frozen=True)
class ScaleFit:
    """scale: factor mapping prior depth to reconstruction depth; inliers: (M,) bool."""

    scale: float
    inliers: np.ndarray


def _sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample of (H, W) at pixel coords (M, 2) with centres at +0.5."""
    h, w = img.shape
    x = np.clip(uv[:, 0] - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = x - x0, y - y0
    top = img[y0, x0] * (1 - ax) + img[y0, x1] * ax
    bottom = img[y1, x0] * (1 - ax) + img[y1, x1] * ax
    return top * (1 - ay) + bottom * ay


def fit_depth_scale(prior: np.ndarray, sparse: np.ndarray, config: DepthAlignConfig) -> ScaleFit | None:
    """Robust scale s with s * prior ~= sparse for (M,) positive depth samples, or None."""
    valid = (prior > 0) & (sparse > 0) & np.isfinite(prior) & np.isfinite(sparse)
    if valid.sum() < config.min_inliers:
        return None
    ratios = sparse[valid] / prior[valid]
    rng = np.random.default_rng(config.seed)
    candidates = ratios[rng.integers(0, ratios.shape[0], size=config.ransac_iterations)]
    # residual of every sample under every hypothesis: (H, M)
    err = np.abs(candidates[:, None] * prior[valid][None] - sparse[valid][None]) / sparse[valid][None]
    counts = (err < config.inlier_relative_error).sum(1)
    best = int(np.argmax(counts))
    inl = err[best] < config.inlier_relative_error
    if inl.sum() < config.min_inliers:
        return None
    # least squares on inliers in relative error: minimise sum ((s p - z) / z)^2
    p, z = prior[valid][inl], sparse[valid][inl]
    scale = float(np.sum(p / z) / np.sum((p / z) ** 2))
    inliers = np.zeros(prior.shape[0], dtype=bool)
    inliers[np.flatnonzero(valid)[inl]] = True
    return ScaleFit(scale, inliers)


def _sample_nearest(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Nearest-pixel sample of (H, W) at (M, 2) pixels (+0.5 centres): no blending with the 0 of
    invalid neighbours."""
    h, w = img.shape
    x = np.clip(np.floor(uv[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.floor(uv[:, 1]).astype(int), 0, h - 1)
    return img[y, x]


def sparse_depths(recon: Reconstruction, i: int, tracks=None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 2) pixels and (M,) BA z-depths of image i's track observations (``tracks``: a subset
    of ``recon.tracks`` with the same point ids, default all)."""
    tr = recon.tracks if tracks is None else tracks
    obs = tr.image_ids == i
    X = recon.points[tr.point_ids[obs]]
    return tr.uv[obs], (X @ recon.poses.R[i].T + recon.poses.t[i])[:, 2]


def check_depth_scale(
    recon: Reconstruction, dense: DenseDepth, config: DepthAlignConfig = DepthAlignConfig()
) -> tuple[DenseDepth, dict[int, float]]:
    """Keep the frames of ``dense`` (depth meant to be in scene units already) whose RANSAC scale
    against the BA depths at track pixels is 1 within ``config.max_scale_deviation``.

    Returns the kept depth (failures added to ``skipped``) and the fitted scale of every frame
    that could be fitted."""
    depth, conf, skipped = {}, {}, dict(dense.skipped)
    scales: dict[int, float] = {}
    for i, d in dense.depth.items():
        uv, z = sparse_depths(recon, i)
        fit = fit_depth_scale(_sample_nearest(d, uv), z, config) if z.size else None
        if fit is None:
            skipped[i] = (
                f"fewer than {config.min_inliers} sparse points agree with the dense depth (scale unchecked)"
            )
            continue
        scales[i] = fit.scale
        if abs(fit.scale - 1.0) > config.max_scale_deviation:
            skipped[i] = f"dense depth scale {fit.scale:.3f} against the sparse points (expected 1)"
            continue
        depth[i], conf[i] = d, dense.confidence[i]
    return DenseDepth(depth, conf, skipped=dict(sorted(skipped.items()))), scales


def dense_depth(
    recon: Reconstruction,
    images: list[np.ndarray],
    priors: dict[int, FramePrior],
    align: DepthAlignConfig = DepthAlignConfig(),
    mvs=None,
    scale_from: dict[int, int] | None = None,
    executor=None,
    on_done=None,
    names: list[str] | None = None,
) -> DenseDepth | None:
    """Dense depth and confidence of every registered image, in scene units.

    images: (H, W, 3) uint8 at working resolution. priors: a learned frontend's depth per image
    (may be empty). With priors: RANSAC-aligned prior depth (``scale_from``: frames inheriting
    their keyframe's scale, see ``align_dense_depth``), confidence from the multi-view
    consistency check; without: multi-view stereo (``mvs``: an ``MVSConfig``), its scale checked,
    one frame per job of ``executor`` (None: here; ``mvs.compute_mvs``); on_done(k): k more
    frames done; names: image names (errors).
    """
    from glob3r_ns.mvs import MVSConfig, compute_mvs, prior_confidence

    mvs = MVSConfig() if mvs is None else mvs
    args = (images, recon.cameras, recon.camera_of_image, recon.poses, recon.points, recon.tracks)
    if priors:
        aligned = align_dense_depth(recon, priors, align, scale_from)
        if aligned is None:
            return None
        dense = prior_confidence(aligned, *args, mvs)
    else:
        maps = compute_mvs(*args, mvs, executor=executor, on_done=on_done, names=names)
        dense, _ = check_depth_scale(recon, maps, align)
    return dense


def keyframe_scale_sources(predictions) -> dict[int, int]:
    """frame -> the keyframe whose depth scale it inherits (the paper fits one scale per
    keyframe): the nearest keyframe of the window the frame's prior depth comes from, when that
    keyframe's prior comes from the same window (a window's priors share one scale). Priors are
    taken as ``pipeline`` merges them: a later window's prior of a frame replaces an earlier one.

    predictions: the frontend's ``WindowPrediction`` list, in window order."""
    source: dict[int, int] = {}
    for w, pred in enumerate(predictions):
        for f, fp in pred.priors.items():
            if fp.depth is not None:
                source[f] = w
    out: dict[int, int] = {}
    for f, w in source.items():
        keys = [k for k in predictions[w].keyframes if source.get(k) == w]
        if keys and f not in keys:
            out[f] = min(keys, key=lambda k: (abs(k - f), k))
    return out


def align_dense_depth(
    recon: Reconstruction,
    priors: dict[int, FramePrior],
    config: DepthAlignConfig = DepthAlignConfig(),
    scale_from: dict[int, int] | None = None,
) -> DenseDepth | None:
    """Rescaled depth maps for every registered image with a prior depth; None if there are none.

    priors: image index -> FramePrior with ``depth`` (H, W) at working resolution.
    scale_from: frame -> keyframe whose RANSAC scale the frame inherits (the paper: one scale per
    keyframe, ``keyframe_scale_sources``); a frame whose keyframe got no scale, and every frame
    not in ``scale_from``, fits its own scale.
    """
    depth_out: dict[int, np.ndarray] = {}
    conf_out: dict[int, np.ndarray] = {}
    skipped: dict[int, str] = {}
    tr = recon.tracks
    scale_from = scale_from or {}
    scales: dict[int, float] = {}
    # keyframes (and frames without one) first, so that their scales exist when inherited
    order = sorted(priors, key=lambda i: (i in scale_from, i))
    for i in order:
        prior = priors[i]
        if prior.depth is None or not recon.poses.registered[i]:
            continue
        conf = prior.depth_confidence if prior.depth_confidence is not None else np.ones_like(prior.depth)
        dprior = np.where(conf >= config.min_confidence, prior.depth, 0.0)
        scale = scales.get(scale_from[i]) if i in scale_from else None
        if scale is None:
            obs = tr.image_ids == i
            if not np.any(obs):
                skipped[i] = "no sparse point to fit the prior's scale"
                continue
            X = recon.points[tr.point_ids[obs]]
            z = (X @ recon.poses.R[i].T + recon.poses.t[i])[:, 2]
            fit = fit_depth_scale(_sample_bilinear(dprior, tr.uv[obs]), z, config)
            if fit is None:
                skipped[i] = f"fewer than {config.min_inliers} sparse points agree with the prior (no scale)"
                continue
            scale = fit.scale
        scales[i] = scale
        depth_out[i] = (dprior * scale).astype(np.float32)
        conf_out[i] = np.where(dprior > 0, conf, 0.0).astype(np.float32)
    if not depth_out:
        return None
    return DenseDepth(depth_out, conf_out, skipped=dict(sorted(skipped.items())))
