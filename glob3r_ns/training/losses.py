"""The three matching losses of the supplement and the per-level ground truth they use.

- patch NLL on the coarse similarity: for every reference patch whose centre has a positive
  label, -log softmax(S_n:)[m*], with m* the target patch containing the ground-truth warp;
- generalised Charbonnier ``(|r|^2 + eps^2)^(alpha / 2)`` on the warp residual r (in pixels of
  the level) over positive-label pixels, on the coarse warp and every refinement stage;
- binary cross-entropy of the confidence over masked pixels (label as target), every level.

Per target: L = l_nll * NLL + l_warp * sum_levels warp + l_conf * sum_levels conf; the window
loss sums over targets, as in the paper. alpha, eps and the weights are not given in the paper;
the defaults are ours.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from glob3r_ns.models.matching_head import MatchOutput
from glob3r_ns.training.warp_gt import grid_queries, relative_pose, warp_targets

__all__ = ["LevelTargets", "LossConfig", "LossTerms", "build_targets", "charbonnier", "matching_loss"]


@dataclass(frozen=True)
class LossConfig:
    """Weights and shapes of the matching losses."""

    rel_depth_threshold: float = 0.05
    """tau_z of the depth-consistency label."""
    alpha: float = 0.5
    """Robustness exponent of the generalised Charbonnier loss."""
    eps: float = 1.0
    """Charbonnier epsilon in level pixels."""
    w_nll: float = 1.0
    """Weight of the patch NLL loss."""
    w_warp: float = 1.0
    """Weight of the warp loss (per level)."""
    w_conf: float = 1.0
    """Weight of the confidence loss (per level)."""


@dataclass(frozen=True)
class LevelTargets:
    """Ground truth on one (h, w) grid for P pairs: warp (P, 2, h, w) normalised, label/mask (P, h, w)."""

    warp: Tensor
    label: Tensor
    mask: Tensor


@dataclass(frozen=True)
class LossTerms:
    """Scalar losses (already weighted and summed over targets) and their total."""

    total: Tensor
    nll: Tensor
    warp: Tensor
    conf: Tensor


def build_targets(
    depth: Tensor,
    K: Tensor,
    cam_from_world: Tensor,
    ref: Tensor,
    tgt: Tensor,
    size: tuple[int, int],
    rel: float,
) -> LevelTargets:
    """Ground truth for pairs (ref[p] -> tgt[p]) on an h x w grid over the images.

    depth: (N, H, W); K: (N, 3, 3); cam_from_world: (N, 4, 4).
    """
    _N, H, W = depth.shape
    h, w = size
    queries = grid_queries(H, W, h, w, depth.device)
    warps, labels, masks = [], [], []
    for a, b in zip(ref.tolist(), tgt.tolist()):
        gt = warp_targets(
            depth[a], depth[b], K[a], K[b], relative_pose(cam_from_world[a], cam_from_world[b]), queries, rel
        )
        warps.append(gt.warp.T.reshape(2, h, w))
        labels.append(gt.label.reshape(h, w))
        masks.append(gt.mask.reshape(h, w))
    return LevelTargets(torch.stack(warps), torch.stack(labels), torch.stack(masks))


def charbonnier(residual: Tensor, alpha: float, eps: float) -> Tensor:
    """(|r|^2 + eps^2)^(alpha / 2) over the last dimension of ``residual``."""
    return (residual.pow(2).sum(-1) + eps**2).pow(alpha / 2)


def _per_pair_mean(values: Tensor, select: Tensor) -> Tensor:
    """(P, ...) values averaged over ``select`` per pair (0 where nothing is selected) -> (P,)."""
    sel = select.float().flatten(1)
    return (values.flatten(1) * sel).sum(1) / sel.sum(1).clamp(min=1.0)


def matching_loss(
    out: MatchOutput,
    depth: Tensor,
    K: Tensor,
    cam_from_world: Tensor,
    ref: Tensor,
    tgt: Tensor,
    grid: tuple[int, int],
    config: LossConfig = LossConfig(),
    use_nll: bool = True,
) -> LossTerms:
    """Loss of a ``MatchOutput`` for pairs (ref, tgt) given depth (N, H, W), K and poses of the frames."""
    rel = config.rel_depth_threshold
    zero = out.warps[0].new_zeros(())
    nll = zero
    if use_nll:
        h, w = grid
        gt = build_targets(depth, K, cam_from_world, ref, tgt, (h, w), rel)
        # target patch containing the ground-truth warp
        col = ((gt.warp[:, 0] + 1) * 0.5 * w).floor().clamp(0, w - 1).long()
        row = ((gt.warp[:, 1] + 1) * 0.5 * h).floor().clamp(0, h - 1).long()
        index = (row * w + col).flatten(1)  # (P, hw)
        logp = torch.log_softmax(out.similarity.float(), dim=-1)
        picked = logp.gather(-1, index[..., None])[..., 0]
        nll = config.w_nll * (-_per_pair_mean(picked, gt.label.flatten(1))).sum()
    warp_loss, conf_loss = zero, zero
    cache: dict[tuple[int, int], LevelTargets] = {}
    for warp, logit in zip(out.warps, out.conf_logits):
        size = (warp.shape[-2], warp.shape[-1])
        if size not in cache:
            cache[size] = build_targets(depth, K, cam_from_world, ref, tgt, size, rel)
        gt = cache[size]
        scale = warp.new_tensor([size[1] / 2.0, size[0] / 2.0]).view(1, 2, 1, 1)
        residual = ((warp - gt.warp) * scale).permute(0, 2, 3, 1)
        warp_loss = (
            warp_loss + _per_pair_mean(charbonnier(residual, config.alpha, config.eps), gt.label).sum()
        )
        bce = F.binary_cross_entropy_with_logits(logit[:, 0], gt.label.float(), reduction="none")
        conf_loss = conf_loss + _per_pair_mean(bce, gt.mask).sum()
    warp_loss, conf_loss = config.w_warp * warp_loss, config.w_conf * conf_loss
    return LossTerms(nll + warp_loss + conf_loss, nll, warp_loss, conf_loss)
