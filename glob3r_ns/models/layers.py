"""Transformer building blocks shared by the DINOv2 encoder, the Pi3X decoder and the heads.

Module and parameter names (``norm1``, ``attn.qkv``, ``ls1.gamma``, ``mlp.fc1`` ...) follow the
public Pi3X / DINOv2 architectures so that their checkpoints load with strict key matching.
All blocks are pre-norm residual blocks: ``x + ls1(attn(norm1(x)))`` then ``x + ls2(mlp(norm2(x)))``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from glob3r_ns.models.rope import RoPE2D

__all__ = ["Block", "CrossAttention", "CrossOnlyBlock", "LayerScale", "Mlp", "SelfAttention"]


class Mlp(nn.Module):
    """fc1 -> GELU -> fc2 on (..., dim)."""

    def __init__(self, dim: int, hidden: int, bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel learned scale ``x * gamma``."""

    def __init__(self, dim: int, init_value: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_value)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class SelfAttention(nn.Module):
    """Multi-head self-attention on (B, T, dim), optional q/k LayerNorm and 2D RoPE.

    The fused ``qkv`` projection lays out channels as (3, heads, head_dim).
    """

    def __init__(self, dim: int, num_heads: int, qk_norm: bool = False, rope: RoPE2D | None = None) -> None:
        super().__init__()
        if dim % num_heads != 0:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)
        # Default LayerNorm eps (1e-5) on q and k, as in the public architecture.
        self.q_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(head_dim) if qk_norm else nn.Identity()
        self.rope = rope

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        B, T, C = x.shape
        qkv = self.qkv(x).reshape(B, T, 3, self.num_heads, C // self.num_heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, heads, T, head_dim)
        q, k = self.q_norm(q).to(v.dtype), self.k_norm(k).to(v.dtype)
        if self.rope is not None:
            if pos is None:
                raise ValueError("positions are required for RoPE attention")
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, T, C))


class CrossAttention(nn.Module):
    """Multi-head cross-attention: queries (B, T, dim) attend to context (B, S, dim), with 2D RoPE."""

    def __init__(self, dim: int, num_heads: int, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(dim, dim, bias=True)
        self.k_proj = nn.Linear(dim, dim, bias=True)
        self.v_proj = nn.Linear(dim, dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)
        self.rope = rope

    def forward(self, x: Tensor, context: Tensor, qpos: Tensor | None, kpos: Tensor | None) -> Tensor:
        B, T, C = x.shape
        S = context.shape[1]
        h = self.num_heads
        q = self.q_proj(x).reshape(B, T, h, C // h).transpose(1, 2)
        k = self.k_proj(context).reshape(B, S, h, C // h).transpose(1, 2)
        v = self.v_proj(context).reshape(B, S, h, C // h).transpose(1, 2)
        if self.rope is not None:
            q, k = self.rope(q, qpos), self.rope(k, kpos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(B, T, C))


class Block(nn.Module):
    """Pre-norm transformer block (self-attention + MLP), LayerScale when ``init_values`` is set."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        init_values: float | None = None,
        qk_norm: bool = False,
        rope: RoPE2D | None = None,
    ) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = SelfAttention(dim, num_heads, qk_norm=qk_norm, rope=rope)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))


class CrossOnlyBlock(nn.Module):
    """Pre-norm block with cross-attention to a (normalised) context, then an MLP; no self-attention."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, rope: RoPE2D | None = None) -> None:
        super().__init__()
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.norm_y = nn.LayerNorm(dim, eps=1e-6)
        self.cross_attn = CrossAttention(dim, num_heads, rope=rope)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x: Tensor, context: Tensor, xpos: Tensor | None, ypos: Tensor | None) -> Tensor:
        x = x + self.cross_attn(self.norm2(x), self.norm_y(context), xpos, ypos)
        return x + self.mlp(self.norm3(x))
