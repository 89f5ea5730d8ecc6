"""Training loop for the matching head on a frozen Pi3X backbone.

One window per step (frame 0 is the reference, all other frames are targets), gradient
accumulation, AdamW, a cosine learning-rate schedule with linear warm-up, and checkpoints that
can be resumed. The backbone runs under ``torch.no_grad`` in eval mode; only the head trains.
``stage`` chooses what trains: "coarse" (matching decoder, projection, DPT; NLL + coarse
losses), "refine" (fine encoder and refiners; refinement losses) or "joint".
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from glob3r_ns.models.matching_head import MatchingHead, MatchOutput
from glob3r_ns.models.pi3x import Pi3X
from glob3r_ns.training.dataset import WindowSample
from glob3r_ns.training.losses import LossConfig, LossTerms, matching_loss

__all__ = ["TrainConfig", "TrainResult", "cosine_with_warmup", "head_parameters", "train_matching_head"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper: peak 1e-4 coarse / 5e-5 refine, 2k warm-up, 32k steps)."""

    steps: int = 32_000
    """Optimizer steps."""
    lr: float = 1e-4
    """Peak learning rate."""
    warmup: int = 2_000
    """Linear warm-up steps."""
    min_lr_ratio: float = 0.0
    """Final learning rate as a fraction of the peak."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    grad_accum: int = 2
    """Windows per optimizer step."""
    grad_clip: float = 1.0
    """Gradient norm clip (0: off)."""
    stage: Literal["coarse", "refine", "joint"] = "coarse"
    """Which part of the head trains."""
    checkpoint_every: int = 1_000
    """Save a checkpoint every this many steps (and at the end)."""
    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights."""


@dataclass(frozen=True)
class TrainResult:
    """Loss of each optimizer step and the last checkpoint written."""

    losses: list[float]
    checkpoint: Path | None


def cosine_with_warmup(step: int, total: int, warmup: int, min_ratio: float = 0.0) -> float:
    """Learning-rate multiplier: linear 0 -> 1 over ``warmup`` steps, then cosine 1 -> ``min_ratio``."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def head_parameters(head: MatchingHead, stage: str) -> list[nn.Parameter]:
    """Parameters trained in ``stage``."""
    refine = list(head.fine.parameters()) + list(head.refiners.parameters())
    coarse = (
        list(head.match_decoder.parameters()) + list(head.proj.parameters()) + list(head.dpt.parameters())
    )
    return {"coarse": coarse, "refine": refine, "joint": coarse + refine}[stage]


def _window_loss(
    backbone: Pi3X, head: MatchingHead, sample: WindowSample, config: TrainConfig, device: torch.device
) -> LossTerms:
    images = sample.images.to(device)
    N = images.shape[0]
    with torch.no_grad():
        out = backbone(images[None])
    refine = config.stage != "coarse"
    feats = head.features(out.tokens, out.encoder_layers, images, out.grid)
    ref = torch.zeros(N - 1, dtype=torch.long, device=device)
    tgt = torch.arange(1, N, device=device)
    pred: MatchOutput = head.match(feats, ref, tgt, refine=refine)
    if config.stage == "refine":  # supervise the refinement stages only
        pred = MatchOutput(pred.similarity, pred.warps[1:], pred.conf_logits[1:])
    return matching_loss(
        pred,
        sample.depth.to(device),
        sample.K.to(device),
        sample.cam_from_world.to(device),
        ref,
        tgt,
        out.grid,
        config.loss,
        use_nll=config.stage != "refine",
    )


def _save(
    path: Path, head: MatchingHead, opt: torch.optim.Optimizer, sched, step: int, config: TrainConfig
) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "model": head.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "step": step,
            "head_config": asdict(head.config),
            "train_config": asdict(config),
        },
        tmp,
    )
    tmp.replace(path)


def train_matching_head(
    backbone: Pi3X,
    head: MatchingHead,
    dataset,
    config: TrainConfig,
    checkpoint_dir: Path | None = None,
    device: torch.device | str = "cpu",
    progress: Callable[[int, float], None] | None = None,
) -> TrainResult:
    """Train ``head`` on windows of ``dataset`` (indexable, items ``WindowSample``).

    Resumes from ``checkpoint_dir/last.pt`` when present. ``progress(step, loss)`` is called
    after each optimizer step. Returns the per-step losses.
    """
    device = torch.device(device)
    backbone.to(device).eval().requires_grad_(False)
    head.to(device).train()
    params = head_parameters(head, config.stage)
    head.requires_grad_(False)
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: cosine_with_warmup(s, config.steps, config.warmup, config.min_lr_ratio)
    )
    step = 0
    last = checkpoint_dir / "last.pt" if checkpoint_dir else None
    if last is not None and last.is_file():
        state = torch.load(last, map_location=device, weights_only=False)
        head.load_state_dict(state["model"], strict=True)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step = int(state["step"])
        logger.info("resumed from %s at step %d", last, step)
    losses: list[float] = []
    item = step * config.grad_accum
    while step < config.steps:
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for _ in range(config.grad_accum):
            terms = _window_loss(backbone, head, dataset[item % len(dataset)], config, device)
            (terms.total / config.grad_accum).backward()
            total += float(terms.total.detach()) / config.grad_accum
            item += 1
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        opt.step()
        sched.step()
        step += 1
        losses.append(total)
        if progress is not None:
            progress(step, total)
        if last is not None and (step % config.checkpoint_every == 0 or step == config.steps):
            _save(last, head, opt, sched, step, config)
    return TrainResult(losses, last)
