"""DINOv2 vision transformer with register tokens (the Pi3X image encoder).

Parameter names follow the public DINOv2 architecture (``patch_embed.proj``, ``cls_token``,
``pos_embed``, ``register_tokens``, ``blocks.{i}``, ``norm``) so its checkpoints load strictly.
Token order inside the encoder: [cls, registers, patches (row-major)]. The learned position
embedding is defined on a square grid (37 x 37 for ViT-L/14 at 518 px) and resized bicubically
(with antialiasing, no offset, as for the register variants) to the input's patch grid.
The mask token of the pretraining objective is not part of the model (Pi3X deletes it).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from glob3r_ns.models.layers import Block

__all__ = ["DinoV2", "DinoV2Config", "EncoderOutput", "PatchEmbed"]


@dataclass(frozen=True)
class DinoV2Config:
    """Size of the encoder (defaults: ViT-L/14 with 4 registers)."""

    dim: int = 1024
    """Token width."""
    depth: int = 24
    """Number of transformer blocks."""
    num_heads: int = 16
    """Attention heads per block."""
    patch_size: int = 14
    """Side of a square patch in pixels."""
    pos_grid: int = 37
    """Side of the square grid the learned position embedding is stored on (518 / 14)."""
    num_registers: int = 4
    """Register tokens after the class token."""
    layerscale_init: float = 1.0
    """Initial LayerScale value (only matters for training from scratch)."""
    in_chans: int = 3
    """Input channels."""


@dataclass(frozen=True)
class EncoderOutput:
    """patch_tokens: (B, h*w, dim) final-normalised patch tokens; intermediate: normalised patch
    tokens after each block listed in ``return_layers`` (same shapes)."""

    patch_tokens: Tensor
    intermediate: tuple[Tensor, ...]


class PatchEmbed(nn.Module):
    """(B, C, H, W) image -> (B, H/p * W/p, dim) tokens with a strided convolution."""

    def __init__(self, patch_size: int, in_chans: int, dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        p = self.patch_size
        if x.shape[-2] % p or x.shape[-1] % p:
            raise ValueError(f"image size {tuple(x.shape[-2:])} is not a multiple of the patch size {p}")
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """DINOv2 ViT encoder. ``forward(images (B, 3, H, W) normalised)`` -> ``EncoderOutput``."""

    def __init__(self, config: DinoV2Config = DinoV2Config()) -> None:
        super().__init__()
        self.config = config
        c = config
        self.patch_embed = PatchEmbed(c.patch_size, c.in_chans, c.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, c.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + c.pos_grid**2, c.dim))
        self.register_tokens = (
            nn.Parameter(torch.zeros(1, c.num_registers, c.dim)) if c.num_registers else None
        )
        self.blocks = nn.ModuleList(
            [Block(c.dim, c.num_heads, init_values=c.layerscale_init) for _ in range(c.depth)]
        )
        self.norm = nn.LayerNorm(c.dim, eps=1e-6)

    def position_embedding(self, grid_h: int, grid_w: int) -> Tensor:
        """(1, 1 + grid_h * grid_w, dim) class + patch position embedding for a patch grid."""
        g = self.config.pos_grid
        if grid_h == g and grid_w == g:
            return self.pos_embed
        dtype = self.pos_embed.dtype
        pos = self.pos_embed.float()
        patch = pos[:, 1:].reshape(1, g, g, -1).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(grid_h, grid_w), mode="bicubic", antialias=True)
        patch = patch.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, -1)
        return torch.cat([pos[:, :1], patch], dim=1).to(dtype)

    def forward(self, images: Tensor, return_layers: tuple[int, ...] = ()) -> EncoderOutput:
        B, _, H, W = images.shape
        p = self.config.patch_size
        x = self.patch_embed(images)
        x = torch.cat([self.cls_token.expand(B, -1, -1), x], dim=1)
        x = x + self.position_embedding(H // p, W // p).to(x.dtype)
        if self.register_tokens is not None:
            x = torch.cat([x[:, :1], self.register_tokens.expand(B, -1, -1).to(x.dtype), x[:, 1:]], dim=1)
        start = 1 + self.config.num_registers
        intermediate = []
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i in return_layers:
                intermediate.append(self.norm(x)[:, start:])
        return EncoderOutput(self.norm(x)[:, start:], tuple(intermediate))
