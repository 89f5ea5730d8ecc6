"""Dense depth alignment: RANSAC scale of prior depth to sparse BA depths."""

import numpy as np

from glob3r_ns.depth import DepthAlignConfig, fit_depth_scale


def test_scale_recovered_with_outliers():
    rng = np.random.default_rng(0)
    true = rng.uniform(1.0, 10.0, 500)
    prior = true / 3.7 * (1 + 0.005 * rng.standard_normal(500))
    sparse = true.copy()
    bad = rng.random(500) < 0.3
    sparse[bad] *= rng.uniform(0.2, 3.0, bad.sum())
    fit = fit_depth_scale(prior, sparse, DepthAlignConfig())
    assert fit is not None
    assert abs(fit.scale - 3.7) / 3.7 < 0.005
    # most injected outliers are rejected, most clean samples kept
    assert fit.inliers[~bad].mean() > 0.95
    assert fit.inliers[bad].mean() < 0.15


def test_too_few_samples_gives_none():
    assert fit_depth_scale(np.ones(3), np.ones(3), DepthAlignConfig(min_inliers=10)) is None
    # invalid (zero) prior depths do not count
    prior = np.zeros(50)
    assert fit_depth_scale(prior, np.ones(50), DepthAlignConfig()) is None
