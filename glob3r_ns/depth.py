"""Dense depth: rescale a frontend's prior depth maps to the optimised reconstruction.

After bundle adjustment the sparse tracks give reliable depths at their pixels. For each image
with a prior depth map we estimate one scale factor between prior and sparse depths with
RANSAC (one sample fixes a scale hypothesis), refine it on the inliers, and return the rescaled
depth (the paper's "Dense Reconstruction"). Depth is z-depth in the camera frame (OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from glob3r_ns.types import DenseDepth, FramePrior, Reconstruction

__all__ = ["DepthAlignConfig", "ScaleFit", "align_dense_depth", "fit_depth_scale"]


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


def align_dense_depth(
    recon: Reconstruction, priors: dict[int, FramePrior], config: DepthAlignConfig = DepthAlignConfig()
) -> DenseDepth | None:
    """Rescaled depth maps for every registered image with a prior depth; None if there are none.

    priors: image index -> FramePrior with ``depth`` (H, W) at working resolution.
    """
    depth_out: dict[int, np.ndarray] = {}
    conf_out: dict[int, np.ndarray] = {}
    tr = recon.tracks
    for i, prior in priors.items():
        if prior.depth is None or not recon.poses.registered[i]:
            continue
        obs = tr.image_ids == i
        if not np.any(obs):
            continue
        X = recon.points[tr.point_ids[obs]]
        z = (X @ recon.poses.R[i].T + recon.poses.t[i])[:, 2]
        conf = prior.depth_confidence if prior.depth_confidence is not None else np.ones_like(prior.depth)
        dprior = np.where(conf >= config.min_confidence, prior.depth, 0.0)
        fit = fit_depth_scale(_sample_bilinear(dprior, tr.uv[obs]), z, config)
        if fit is None:
            continue
        depth_out[i] = (dprior * fit.scale).astype(np.float32)
        conf_out[i] = np.where(dprior > 0, conf, 0.0).astype(np.float32)
    if not depth_out:
        return None
    return DenseDepth(depth_out, conf_out)
