"""Pi3X: permutation-equivariant feed-forward multi-view geometry (our implementation).

Architecture (from the public Pi3X description; names chosen so the official checkpoint
``yyfz233/Pi3X`` / ``model.safetensors`` loads with strict key matching, see
``glob3r_ns.models.checkpoint``):

- ``encoder``: DINOv2 ViT-L/14 with 4 registers, applied per frame.
- ``decoder``: 36 RoPE blocks (dim 1024, 16 heads, q/k LayerNorm, LayerScale). Each frame's
  tokens are prefixed with 5 learned ``register_token``; even blocks attend within a frame,
  odd blocks across all frames of the window (global). The outputs of the last two blocks are
  concatenated into (B*N, 5 + h*w, 2048) geometry tokens.
- heads on the geometry tokens (run in float32 with autocast disabled):
  ``point_decoder`` + ``point_head`` (xy and log-depth per pixel; local points are
  ``(x z, y z, z)`` with ``z = exp(min(log z, 15)) > 0``), ``conf_decoder`` + ``conf_head``
  (confidence logits), ``camera_decoder`` + ``camera_head`` (camera-to-world pose, rotation
  from a 9-D output projected to SO(3)), ``metric_token`` + ``metric_decoder`` + ``metric_head``
  (one log metric scale per window).

Outputs are camera-to-world poses in OpenCV axes (x right, y down, z forward) in an arbitrary
window frame, local points in each camera's frame and world points, all multiplied by the
metric scale. The frontend converts poses to ``cam_from_world``.

The optional conditioning branches of Pi3X (depth encoder, ray embedding, pose-injection blocks)
are not built: the model without them is what Pi3X runs when no conditions are given, and their
checkpoint entries are skipped by name on load.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from glob3r_ns.models.dinov2 import DinoV2, DinoV2Config
from glob3r_ns.models.layers import Block
from glob3r_ns.models.pi3x_heads import CameraHead, ContextDecoder, ConvHead, TokenDecoder
from glob3r_ns.models.rope import RoPE2D, patch_positions

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "Pi3X", "Pi3XConfig", "Pi3XOutput"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class Pi3XConfig:
    """Sizes of Pi3X (defaults: the published model)."""

    encoder: DinoV2Config = field(default_factory=DinoV2Config)
    """Image encoder; its width must equal ``decoder_dim``."""
    decoder_dim: int = 1024
    """Width of the alternating frame/global decoder."""
    decoder_depth: int = 36
    """Number of decoder blocks (even: frame-wise, odd: global)."""
    decoder_heads: int = 16
    """Attention heads in the decoder."""
    num_registers: int = 5
    """Register tokens prepended to each frame in the decoder."""
    head_dim: int = 1024
    """Width of the point / camera / confidence token decoders."""
    head_heads: int = 16
    """Attention heads of those decoders."""
    head_depth: int = 5
    """Blocks in each head decoder."""
    camera_dim: int = 512
    """Width of the camera head."""
    metric_dim: int = 512
    """Width of the metric-scale cross-attention decoder."""
    metric_heads: int = 8
    """Attention heads of the metric decoder."""
    conv_upsample: tuple[int, ...] = (256, 128, 64)
    """Channels of the three x2 up-sampling stages of the point and confidence heads."""
    conv_last: int = 32
    """Channels before the final 1x1 convolution of those heads."""
    rope_base: float = 100.0
    """RoPE frequency base."""
    encoder_return_layers: tuple[int, ...] = (4, 11, 17)
    """Encoder blocks whose normalised patch tokens are returned for the matching head's DPT."""

    @staticmethod
    def tiny() -> Pi3XConfig:
        """A small random-weight configuration for tests (same structure, dims 32)."""
        return Pi3XConfig(
            encoder=DinoV2Config(dim=32, depth=3, num_heads=2, pos_grid=4, num_registers=4),
            decoder_dim=32,
            decoder_depth=4,
            decoder_heads=2,
            head_dim=32,
            head_heads=2,
            head_depth=1,
            camera_dim=16,
            metric_dim=16,
            metric_heads=2,
            conv_upsample=(32, 16, 16),
            conv_last=8,
            encoder_return_layers=(0, 1, 2),
        )


@dataclass(frozen=True)
class Pi3XOutput:
    """What one Pi3X pass returns for B windows of N frames at (H, W) (multiples of 14).

    camera_from_world is NOT here on purpose: ``camera_poses`` are camera-to-world.
    camera_poses: (B, N, 4, 4) float32 camera-to-world, OpenCV axes, metric translation.
    local_points: (B, N, H, W, 3) float32 points in each camera frame (z > 0), metric.
    points: (B, N, H, W, 3) float32 world points, metric.
    conf: (B, N, H, W) float32 confidence logits (sigmoid gives the confidence).
    metric: (B,) float32 metric scale that was applied.
    tokens: (B*N, R + h*w, 2 * decoder_dim) geometry tokens (registers first) for the matching head.
    encoder_layers: normalised encoder patch tokens, each (B*N, h*w, encoder dim).
    grid: (h, w) patch grid.
    """

    camera_poses: Tensor
    local_points: Tensor
    points: Tensor
    conf: Tensor
    metric: Tensor
    tokens: Tensor
    encoder_layers: tuple[Tensor, ...]
    grid: tuple[int, int]


class Pi3X(nn.Module):
    """Pi3X. ``forward(images (B, N, 3, H, W) in [0, 1])`` -> ``Pi3XOutput``."""

    def __init__(self, config: Pi3XConfig = Pi3XConfig()) -> None:
        super().__init__()
        c = config
        if c.encoder.dim != c.decoder_dim:
            raise ValueError("Pi3X feeds encoder tokens straight into the decoder: dims must match")
        self.config = config
        self.patch_size = c.encoder.patch_size
        self.encoder = DinoV2(c.encoder)
        self.rope = RoPE2D(c.rope_base)
        self.decoder = nn.ModuleList(
            [
                Block(c.decoder_dim, c.decoder_heads, init_values=0.01, qk_norm=True, rope=self.rope)
                for _ in range(c.decoder_depth)
            ]
        )
        self.register_token = nn.Parameter(torch.zeros(1, 1, c.num_registers, c.decoder_dim))
        two_c = 2 * c.decoder_dim
        self.point_decoder = TokenDecoder(
            two_c, c.head_dim, c.decoder_dim, c.head_heads, c.head_depth, self.rope
        )
        self.point_head = ConvHead(c.decoder_dim, (2, 1), c.conv_upsample, 2, c.conv_last, self.patch_size)
        self.camera_decoder = TokenDecoder(
            two_c, c.head_dim, c.camera_dim, c.head_heads, c.head_depth, self.rope
        )
        self.camera_head = CameraHead(c.camera_dim)
        self.metric_token = nn.Parameter(
            torch.zeros(1, 1, two_c)
        )  # zero init: weights come from the checkpoint
        self.metric_decoder = ContextDecoder(
            two_c, c.metric_dim, c.metric_dim, c.metric_heads, c.head_depth, self.rope
        )
        self.metric_head = nn.Linear(c.metric_dim, 1)
        self.conf_decoder = TokenDecoder(
            two_c, c.head_dim, c.decoder_dim, c.head_heads, c.head_depth, self.rope
        )
        self.conf_head = ConvHead(c.decoder_dim, (1,), c.conv_upsample, 2, c.conv_last, self.patch_size)
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def normalize(self, images: Tensor) -> Tensor:
        """(..., 3, H, W) in [0, 1] -> ImageNet-normalised."""
        return (images - self.image_mean) / self.image_std

    def decode(self, tokens: Tensor, B: int, N: int, grid: tuple[int, int]) -> tuple[Tensor, Tensor]:
        """Encoder tokens (B*N, h*w, C) -> geometry tokens (B*N, R + h*w, 2C) and positions."""
        R = self.config.num_registers
        x = torch.cat(
            [self.register_token.expand(B, N, -1, -1).reshape(B * N, R, -1).to(tokens.dtype), tokens], 1
        )
        T = x.shape[1]
        pos = patch_positions(B * N, grid[0], grid[1], R, x.device)
        pos_global = pos.reshape(B, N * T, 2)
        penultimate = x
        for i, block in enumerate(self.decoder):
            if i % 2 == 0:  # frame-wise attention
                x = block(x.reshape(B * N, T, -1), pos)
            else:  # global attention over all frames of a window
                x = block(x.reshape(B, N * T, -1), pos_global)
            if i == len(self.decoder) - 2:
                penultimate = x.reshape(B * N, T, -1)
        return torch.cat([penultimate, x.reshape(B * N, T, -1)], dim=-1), pos

    def forward(self, images: Tensor) -> Pi3XOutput:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, N, 3, H, W), got {tuple(images.shape)}")
        B, N, _, H, W = images.shape
        p = self.patch_size
        if H < p or W < p or H % p or W % p:
            raise ValueError(f"image size {H}x{W} must be a positive multiple of the patch size {p}")
        grid = (H // p, W // p)
        x = self.normalize(images.reshape(B * N, 3, H, W))
        enc = self.encoder(x, return_layers=self.config.encoder_return_layers)
        tokens, pos = self.decode(enc.patch_tokens, B, N, grid)
        return self._heads(tokens, pos, enc.intermediate, B, N, grid)

    def _heads(
        self,
        tokens: Tensor,
        pos: Tensor,
        encoder_layers: tuple[Tensor, ...],
        B: int,
        N: int,
        grid: tuple[int, int],
    ) -> Pi3XOutput:
        R = self.config.num_registers
        h, w = grid
        H, W = h * self.patch_size, w * self.patch_size
        T = tokens.shape[1]
        point_tok = self.point_decoder(tokens, pos)
        camera_tok = self.camera_decoder(tokens, pos)
        pos_global = pos.reshape(B, N * T, 2)
        metric_tok = self.metric_decoder(
            self.metric_token.expand(B, -1, -1).to(tokens.dtype),
            tokens.reshape(B, N * T, -1),
            pos_global[:, :1],
            pos_global,
        )
        conf_tok = self.conf_decoder(tokens, pos)
        dev = tokens.device.type
        autocast_on = dev in ("cuda", "cpu") and torch.is_autocast_enabled(dev)
        autocast_off = torch.autocast(device_type=dev, enabled=False) if autocast_on else nullcontext()
        with autocast_off:  # heads in float32
            xy, log_z = self.point_head(point_tok[:, R:].float(), h, w)
            z = torch.exp(log_z.clamp(max=15.0))  # (B*N, 1, H, W), depth > 0
            local = torch.cat([xy * z, z], dim=1).permute(0, 2, 3, 1).reshape(B, N, H, W, 3)
            poses = self.camera_head(camera_tok[:, R:].float()).reshape(B, N, 4, 4)
            metric = self.metric_head(metric_tok.float()).reshape(B).exp()
            conf = self.conf_head(conf_tok[:, R:].float(), h, w)[0].reshape(B, N, H, W)
            world = (
                torch.einsum("bnij,bnhwj->bnhwi", poses[..., :3, :3], local) + poses[:, :, None, None, :3, 3]
            )
            scale = metric.view(B, 1, 1, 1, 1)
            poses = torch.cat([poses[..., :3, :3], poses[..., :3, 3:] * metric.view(B, 1, 1, 1)], dim=-1)
            poses = torch.cat([poses, poses.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(B, N, 1, 4)], dim=-2)
        return Pi3XOutput(poses, local * scale, world * scale, conf, metric, tokens, encoder_layers, grid)
