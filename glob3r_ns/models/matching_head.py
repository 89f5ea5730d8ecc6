"""The Glob3R dense matching head on top of frozen Pi3X geometry tokens.

Pipeline for a (reference a, target b) pair, following the paper's supplement:

1. ``match_decoder``: 5 RoPE attention blocks turn the 2C geometry tokens of every frame into
   C-dimensional matching tokens Z (frame-wise attention, register tokens dropped after).
2. Patch similarity ``S = cos(z^a_n, z^b_m) / tau`` (tau = 0.1), rows = reference patches.
3. Match embedding: a row-wise softmax of S aggregates the Fourier embeddings
   ``[cos(2 pi omega W x), sin(2 pi omega W x)]`` (fixed Gaussian W) of the *target* patch
   coordinates, so that each reference patch carries where in b it lands.
4. ``proj``: linear map of [Z^a (+) match embedding] to C.
5. ``dpt``: DPT head (scratch 256, widths [256, 512, 1024, 1024]) on three encoder layers of the
   reference frame and the pair feature, decoded at stride 4 to a coarse warp and a
   confidence logit.
6. ``refiners``: residual refinement at strides 4, 2, 1 with fine features (192 / 48 / 12
   channels) and local correlation windows [7, 3, 0].

Direction: every warp is defined on the reference frame's pixel grid and holds normalised
coordinates in the target frame (see ``glob3r_ns.models.refinement``), which is what track
sampling from keyframes needs and what the ground truth (reference depth projected into the
target) supervises. The supplement's text names the two sides inconsistently; this is the
reading under which its similarity, ground truth and refinement equations agree.

Several references are handled by batching (reference, target) pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from glob3r_ns.models.dpt import DPTHead
from glob3r_ns.models.pi3x import IMAGENET_MEAN, IMAGENET_STD
from glob3r_ns.models.pi3x_heads import TokenDecoder
from glob3r_ns.models.refinement import FineEncoder, Refiner, level_grid
from glob3r_ns.models.rope import RoPE2D, patch_positions

__all__ = ["MatchFeatures", "MatchOutput", "MatchingHead", "MatchingHeadConfig"]


@dataclass(frozen=True)
class MatchingHeadConfig:
    """Sizes of the matching head (defaults: the paper's, on Pi3X with C = 1024)."""

    token_dim: int = 2048
    """Width 2C of the Pi3X geometry tokens."""
    dim: int = 1024
    """Width C of the matching tokens."""
    num_heads: int = 16
    """Attention heads of the matching decoder."""
    depth: int = 5
    """Attention blocks of the matching decoder."""
    num_registers: int = 5
    """Register tokens at the start of each frame's geometry tokens (dropped)."""
    encoder_dim: int = 1024
    """Width of the encoder layers fed to the DPT head."""
    temperature: float = 0.1
    """Softmax temperature of the patch cosine similarity."""
    fourier_omega: float = 1.0
    """omega in cos(2 pi omega W x) of the Fourier embedding."""
    fourier_std: float = 1.0
    """Standard deviation of the fixed Gaussian W (coordinates are in [-1, 1]); not given in the paper."""
    dpt_widths: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    """Reassemble widths of the DPT head at strides 4, 8, 16, 32."""
    dpt_scratch: int = 256
    """Fusion width of the DPT head."""
    dpt_hidden: int = 128
    """Width of the DPT output convolution."""
    fine_channels: tuple[int, int, int] = (192, 48, 12)
    """Fine feature channels at strides 4, 2, 1."""
    refine_hidden: tuple[int, int, int] = (256, 128, 64)
    """Hidden widths of the refiners at strides 4, 2, 1."""
    refine_blocks: tuple[int, int, int] = (4, 4, 2)
    """Convolution blocks of the refiners at strides 4, 2, 1."""
    corr_windows: tuple[int, int, int] = (7, 3, 0)
    """Local correlation windows at strides 4, 2, 1 (0: none)."""
    patch_size: int = 14
    """Pi3X patch size."""
    rope_base: float = 100.0
    """RoPE frequency base of the matching decoder."""
    seed: int = 0
    """Seed of the fixed Fourier matrix W (stored in checkpoints as a buffer)."""

    @staticmethod
    def tiny(token_dim: int = 64, encoder_dim: int = 32) -> MatchingHeadConfig:
        """Small configuration for tests, matching ``Pi3XConfig.tiny()``."""
        return MatchingHeadConfig(
            token_dim=token_dim,
            dim=32,
            num_heads=2,
            depth=2,
            encoder_dim=encoder_dim,
            dpt_widths=(16, 16, 32, 32),
            dpt_scratch=16,
            dpt_hidden=16,
            fine_channels=(16, 8, 4),
            refine_hidden=(16, 16, 8),
            refine_blocks=(1, 1, 1),
        )


@dataclass(frozen=True)
class MatchFeatures:
    """Per-frame inputs of the matching head for N frames at (H, W).

    z: (N, h*w, C) matching tokens; encoder: three (N, h*w, E) encoder layers; fine: fine features
    (phi_4, phi_2, phi_1), each (N, c_s, H_s, W_s); grid: (h, w); image_size: (H, W).
    """

    z: Tensor
    encoder: tuple[Tensor, ...]
    fine: tuple[Tensor, Tensor, Tensor]
    grid: tuple[int, int]
    image_size: tuple[int, int]


@dataclass(frozen=True)
class MatchOutput:
    """Warps for P (reference, target) pairs, defined on the reference grid.

    similarity: (P, h*w, h*w) logits cos / tau (rows: reference patches, columns: target patches).
    warps: (coarse, stride 4, stride 2, stride 1), each (P, 2, H_s, W_s) normalised target coords.
    conf_logits: same levels, each (P, 1, H_s, W_s); sigmoid gives the confidence.
    """

    similarity: Tensor
    warps: tuple[Tensor, ...]
    conf_logits: tuple[Tensor, ...]

    @property
    def warp(self) -> Tensor:
        """(P, 2, H, W) final full-resolution warp."""
        return self.warps[-1]

    @property
    def confidence(self) -> Tensor:
        """(P, 1, H, W) final confidence in [0, 1]."""
        return torch.sigmoid(self.conf_logits[-1])


def _fourier_matrix(dim: int, std: float, seed: int) -> Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(dim // 2, 2, generator=gen, device="cpu") * std


class MatchingHead(nn.Module):
    """Glob3R matching head. Use ``features`` once per window, then ``match`` for pairs."""

    def __init__(self, config: MatchingHeadConfig = MatchingHeadConfig()) -> None:
        super().__init__()
        c = config
        if c.dim % 2:
            raise ValueError("matching dim must be even (cos and sin halves)")
        self.config = config
        self.rope = RoPE2D(c.rope_base)
        self.match_decoder = TokenDecoder(c.token_dim, c.dim, c.dim, c.num_heads, c.depth, self.rope)
        self.register_buffer("fourier_W", _fourier_matrix(c.dim, c.fourier_std, c.seed))
        self.proj = nn.Linear(2 * c.dim, c.dim)
        self.dpt = DPTHead((c.encoder_dim,) * 3 + (c.dim,), 3, c.dpt_widths, c.dpt_scratch, c.dpt_hidden)
        self.fine = FineEncoder(c.fine_channels)
        self.refiners = nn.ModuleList(
            [
                Refiner(c.fine_channels[i], c.refine_hidden[i], c.refine_blocks[i], c.corr_windows[i])
                for i in range(3)
            ]
        )
        self.register_buffer("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def fourier(self, coords: Tensor) -> Tensor:
        """(..., 2) normalised coordinates -> (..., C) Fourier embedding."""
        proj = 2 * math.pi * self.config.fourier_omega * coords @ self.fourier_W.to(coords.dtype).T
        return torch.cat([proj.cos(), proj.sin()], dim=-1)

    def features(
        self, tokens: Tensor, encoder_layers: tuple[Tensor, ...], images: Tensor, grid: tuple[int, int]
    ) -> MatchFeatures:
        """tokens: (N, R + h*w, 2C) Pi3X geometry tokens; encoder_layers: three (N, h*w, E);
        images: (N, 3, H, W) in [0, 1]."""
        if len(encoder_layers) != 3:
            raise ValueError(f"the DPT head needs 3 encoder layers, got {len(encoder_layers)}")
        N = tokens.shape[0]
        R = self.config.num_registers
        pos = patch_positions(N, grid[0], grid[1], R, tokens.device)
        z = self.match_decoder(tokens, pos)[:, R:]
        fine = self.fine((images - self.image_mean) / self.image_std)
        return MatchFeatures(z, tuple(encoder_layers), fine, grid, (images.shape[-2], images.shape[-1]))

    def match(self, feats: MatchFeatures, ref: Tensor, tgt: Tensor, refine: bool = True) -> MatchOutput:
        """Warps for pairs (ref[p] -> tgt[p]); ref, tgt: (P,) int64 frame indices into ``feats``."""
        h, w = feats.grid
        za = F.normalize(feats.z[ref].float(), dim=-1)
        zb = F.normalize(feats.z[tgt].float(), dim=-1)
        sim = za @ zb.transpose(1, 2) / self.config.temperature  # (P, hw_ref, hw_tgt)
        tgt_xy = level_grid(h, w, sim.device).permute(1, 2, 0).reshape(h * w, 2)
        embed = torch.softmax(sim, dim=-1) @ self.fourier(tgt_xy)  # (P, hw, C)
        pair = self.proj(torch.cat([feats.z[ref], embed.to(feats.z.dtype)], dim=-1))
        dpt_in = [e[ref] for e in feats.encoder] + [pair]
        out = self.dpt(dpt_in, feats.grid, feats.image_size)
        warp, logit = out[:, :2].float(), out[:, 2:3].float()
        warps, logits = [warp], [logit]
        if refine:
            for level, refiner in enumerate(self.refiners):
                fa, fb = feats.fine[level][ref], feats.fine[level][tgt]
                size = fa.shape[-2:]
                if warp.shape[-2:] != size:
                    warp = F.interpolate(warp, size=size, mode="bilinear", align_corners=False)
                    logit = F.interpolate(logit, size=size, mode="bilinear", align_corners=False)
                warp, logit = refiner(fa.float(), fb.float(), warp, logit)
                warps.append(warp)
                logits.append(logit)
        return MatchOutput(sim, tuple(warps), tuple(logits))

    def forward(
        self,
        tokens: Tensor,
        encoder_layers: tuple[Tensor, ...],
        images: Tensor,
        grid: tuple[int, int],
        refs: Tensor,
        refine: bool = True,
    ) -> MatchOutput:
        """Warps from each reference in ``refs`` (R,) to every frame of the window.

        Returns pairs ordered reference-major: pair ``r * N + j`` is refs[r] -> frame j.
        """
        N = tokens.shape[0]
        feats = self.features(tokens, encoder_layers, images, grid)
        ref = refs.repeat_interleave(N)
        tgt = torch.arange(N, device=refs.device).repeat(refs.shape[0])
        return self.match(feats, ref, tgt, refine)
