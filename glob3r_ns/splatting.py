"""Gaussian-splatting pieces of ``glob3r-splatfacto``: a rasteriser switch, its plain-PyTorch
reference, and the depth losses.

- ``rasterize``: gsplat's ``rasterization`` (fused CUDA kernels) when the Gaussians are on a CUDA
  device, else ``rasterize_reference`` on the same arguments. Both return what
  ``gsplat.rasterization`` returns for ``packed=False``: ``(render (C, H, W, D), alpha
  (C, H, W, 1), meta)`` with ``meta["means2d"]`` (C, N, 2), ``meta["radii"]`` (C, N),
  ``meta["width"]``, ``meta["height"]``, ``meta["n_cameras"]`` (what gsplat's densification
  strategy reads).
- ``rasterize_reference``: the same image formation in plain PyTorch, autograd for the backward
  pass, on any device. gsplat's own ``_rasterization`` is not usable on a CPU (it calls the CUDA
  tile intersection and ``rasterize_to_indices_in_range`` kernels, and nerfacc); this one reuses
  gsplat's PyTorch projection and spherical harmonics (``gsplat.cuda._torch_impl``) and composites
  per 16 x 16 tile exactly as the CUDA kernel does: a Gaussian enters the tiles its 3-sigma box
  touches, sorted front to back; alpha = min(0.999, opacity * exp(-power)), skipped where
  power < 0 or alpha < 1/255; a pixel stops before the Gaussian that would bring its
  transmittance to 1e-4 or below. Memory is O(pixels per tile x Gaussians per tile) per tile:
  meant for small images (tests, CPU benchmarks), not for full-size training.
- ``confidence_weighted_depth_loss``: ``confidence * |rendered - target|`` summed over the pixels
  with a valid target, divided by the number of pixels of the image (or by the sum of the
  confidences: the mean error over the supervised pixels); zero-confidence pixels carry no weight.
- ``normal_smoothness_loss``: edge-aware smoothness of the normals of the rendered depth map.

Conventions (gsplat's): ``viewmats`` (C, 4, 4) world-to-camera, OpenCV axes (x right, y down,
z forward); ``Ks`` (C, 3, 3) pixel intrinsics with the pixel centre at +0.5; depth = camera z.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "DepthLossType",
    "DepthNormalizer",
    "RenderMode",
    "confidence_weighted_depth_loss",
    "log_linear_weight",
    "normal_smoothness_loss",
    "rasterize",
    "rasterize_reference",
]

RenderMode = Literal["RGB", "D", "ED", "RGB+D", "RGB+ED"]

_ALPHA_MIN = 1.0 / 255.0  # gsplat's kernel skips fainter contributions
_ALPHA_MAX = 0.999
_T_MIN = 1e-4  # a pixel is done once its transmittance would fall to this


def rasterize(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    sh_degree: int | None = None,
    render_mode: RenderMode = "RGB",
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    absgrad: bool = False,
    backend: Literal["auto", "cuda", "reference"] = "auto",
) -> tuple[Tensor, Tensor, dict]:
    """Render Gaussians with gsplat's CUDA rasteriser or the PyTorch reference (same contract).

    means (N, 3), quats (N, 4) unnormalised wxyz, scales (N, 3) activated, opacities (N,) in
    [0, 1], colors (N, K, 3) SH coefficients when ``sh_degree`` is set else (N, 3) RGB.
    backend: "auto" = CUDA when ``means`` is on a CUDA device, else the reference.
    """
    if backend == "auto":
        backend = "cuda" if means.is_cuda else "reference"
    if backend == "cuda":
        if not means.is_cuda:
            raise ValueError("The CUDA rasteriser needs the Gaussians on a CUDA device; use backend='reference'")
        from gsplat.rendering import rasterization

        return rasterization(
            means=means,
            quats=quats,
            scales=scales,
            opacities=opacities,
            colors=colors,
            viewmats=viewmats,
            Ks=Ks,
            width=width,
            height=height,
            packed=False,
            near_plane=near_plane,
            far_plane=far_plane,
            render_mode=render_mode,
            sh_degree=sh_degree,
            sparse_grad=False,
            absgrad=absgrad,
            rasterize_mode=rasterize_mode,
        )
    if absgrad:
        raise ValueError("absgrad needs gsplat's CUDA rasteriser (use_absgrad=False on the CPU)")
    return rasterize_reference(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near_plane,
        far_plane=far_plane,
        sh_degree=sh_degree,
        render_mode=render_mode,
        rasterize_mode=rasterize_mode,
    )


def rasterize_reference(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    viewmats: Tensor,
    Ks: Tensor,
    width: int,
    height: int,
    *,
    near_plane: float = 0.01,
    far_plane: float = 1e10,
    eps2d: float = 0.3,
    sh_degree: int | None = None,
    render_mode: RenderMode = "RGB",
    rasterize_mode: Literal["classic", "antialiased"] = "classic",
    tile_size: int = 16,
) -> tuple[Tensor, Tensor, dict]:
    """Plain-PyTorch rasterisation with gsplat's semantics (see the module docstring)."""
    from gsplat.cuda._torch_impl import (
        _fully_fused_projection,
        _quat_scale_to_covar_preci,
        _spherical_harmonics,
    )

    N, C = means.shape[0], viewmats.shape[0]
    if means.shape != (N, 3) or quats.shape != (N, 4) or scales.shape != (N, 3) or opacities.shape != (N,):
        raise ValueError(
            f"Expected means (N, 3), quats (N, 4), scales (N, 3), opacities (N,); got {tuple(means.shape)}, "
            f"{tuple(quats.shape)}, {tuple(scales.shape)}, {tuple(opacities.shape)}"
        )
    if viewmats.shape != (C, 4, 4) or Ks.shape != (C, 3, 3):
        raise ValueError(f"Expected viewmats (C, 4, 4) and Ks (C, 3, 3); got {tuple(viewmats.shape)}, {tuple(Ks.shape)}")
    if render_mode not in ("RGB", "D", "ED", "RGB+D", "RGB+ED"):
        raise ValueError(f"Unknown render_mode {render_mode!r}")

    covars, _ = _quat_scale_to_covar_preci(quats, scales, True, False, triu=False)
    radii, means2d, depths, conics, compensations = _fully_fused_projection(
        means,
        covars,
        viewmats,
        Ks,
        width,
        height,
        eps2d=eps2d,
        near_plane=near_plane,
        far_plane=far_plane,
        calc_compensations=rasterize_mode == "antialiased",
    )  # (C, N) int, (C, N, 2), (C, N), (C, N, 3), (C, N) | None
    opac = opacities[None].expand(C, N)
    if compensations is not None:
        opac = opac * compensations

    if sh_degree is None:
        feats = colors if colors.dim() == 3 else colors[None].expand(C, N, -1)  # (C, N, D)
    else:
        camtoworlds = torch.inverse(viewmats)
        dirs = means[None] - camtoworlds[:, None, :3, 3]  # (C, N, 3)
        shs = colors if colors.dim() == 4 else colors[None].expand(C, -1, -1, -1)
        feats = _spherical_harmonics(sh_degree, dirs, shs)
        feats = torch.clamp_min(feats + 0.5, 0.0)  # gsplat's convention (Inria's kernels)
        feats = feats * (radii > 0)[..., None]

    if render_mode in ("RGB+D", "RGB+ED"):
        feats = torch.cat([feats, depths[..., None]], -1)
    elif render_mode in ("D", "ED"):
        feats = depths[..., None]

    renders, alphas = [], []
    for c in range(C):
        r, a = _composite(
            means2d[c], conics[c], opac[c], feats[c], depths[c], radii[c], width, height, tile_size
        )
        renders.append(r)
        alphas.append(a)
    render = torch.stack(renders)  # (C, H, W, D)
    alpha = torch.stack(alphas)  # (C, H, W, 1)
    if render_mode in ("ED", "RGB+ED"):
        render = torch.cat([render[..., :-1], render[..., -1:] / alpha.clamp(min=1e-10)], -1)

    meta = {
        "camera_ids": None,
        "gaussian_ids": None,
        "radii": radii,
        "means2d": means2d,
        "depths": depths,
        "conics": conics,
        "opacities": opac,
        "width": width,
        "height": height,
        "tile_size": tile_size,
        "n_cameras": C,
    }
    return render, alpha, meta


def _composite(
    means2d: Tensor,  # (N, 2)
    conics: Tensor,  # (N, 3) upper triangle of the inverse 2D covariance
    opacities: Tensor,  # (N,)
    feats: Tensor,  # (N, D)
    depths: Tensor,  # (N,)
    radii: Tensor,  # (N,) int, 0 = culled
    width: int,
    height: int,
    tile_size: int,
) -> tuple[Tensor, Tensor]:
    """Front-to-back alpha compositing of one camera, tile by tile: ((H, W, D), (H, W, 1))."""
    device, D = means2d.device, feats.shape[-1]
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    order = torch.argsort(depths.detach())
    order = order[radii[order] > 0]
    m = means2d.detach()[order]
    r = radii[order].to(m.dtype)
    # the tile range of each Gaussian, as gsplat's isect_tiles computes it
    tmin = torch.floor((m - r[:, None]) / tile_size).long()
    tmax = torch.ceil((m + r[:, None]) / tile_size).long()
    tmin[:, 0].clamp_(0, tiles_x)
    tmin[:, 1].clamp_(0, tiles_y)
    tmax[:, 0].clamp_(0, tiles_x)
    tmax[:, 1].clamp_(0, tiles_y)

    row_blocks = []
    for ty in range(tiles_y):
        y0, y1 = ty * tile_size, min((ty + 1) * tile_size, height)
        blocks = []
        for tx in range(tiles_x):
            x0, x1 = tx * tile_size, min((tx + 1) * tile_size, width)
            hit = (tmin[:, 0] <= tx) & (tmax[:, 0] > tx) & (tmin[:, 1] <= ty) & (tmax[:, 1] > ty)
            ids = order[hit]  # front to back
            if ids.numel() == 0:
                blocks.append(feats.new_zeros(y1 - y0, x1 - x0, D + 1))
                continue
            ys, xs = torch.meshgrid(
                torch.arange(y0, y1, device=device, dtype=feats.dtype) + 0.5,
                torch.arange(x0, x1, device=device, dtype=feats.dtype) + 0.5,
                indexing="ij",
            )
            pix = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)  # (P, 2)
            delta = pix[:, None, :] - means2d[ids][None]  # (P, M, 2)
            co = conics[ids]
            power = 0.5 * (co[:, 0] * delta[..., 0] ** 2 + co[:, 2] * delta[..., 1] ** 2) + (
                co[:, 1] * delta[..., 0] * delta[..., 1]
            )
            a = torch.clamp_max(opacities[ids] * torch.exp(-power), _ALPHA_MAX)
            a = torch.where((power >= 0) & (a >= _ALPHA_MIN), a, torch.zeros_like(a))
            through = torch.cumprod(1.0 - a, dim=1)  # transmittance after each Gaussian
            before = torch.cat([torch.ones_like(through[:, :1]), through[:, :-1]], 1)
            w = a * before * (through.detach() > _T_MIN)  # (P, M)
            out = torch.cat([w @ feats[ids], w.sum(1, keepdim=True)], -1)  # (P, D + 1)
            blocks.append(out.reshape(y1 - y0, x1 - x0, D + 1))
        row_blocks.append(torch.cat(blocks, 1))
    image = torch.cat(row_blocks, 0)  # (H, W, D + 1)
    return image[..., :D], image[..., D:]


DepthLossType = Literal["absolute", "relative", "inverse"]
"""absolute: |D - D*| (scene units); relative: |D - D*| / D* (unitless); inverse: |1/D - 1/D*|
(1 / scene units), the form of the official 3DGS depth regularisation (Kerbl et al. 2024)."""

DepthNormalizer = Literal["pixels", "confidence"]
"""pixels: divide by the image's pixel count (each pixel's pull the same in every view);
confidence: divide by the sum of the confidences (the mean error over the supervised pixels)."""


def confidence_weighted_depth_loss(
    depth: Tensor,
    target: Tensor,
    confidence: Tensor,
    min_confidence: float = 0.0,
    kind: DepthLossType = "absolute",
    normalize: DepthNormalizer = "confidence",
    huber: float | None = None,
) -> Tensor:
    """sum(c * r) / n over pixels with target > 0 and c > min_confidence, the residual r by
    ``kind``, n by ``normalize``: "confidence" sum(c), the confidence-weighted mean residual (an
    error measure); "pixels" the number of elements of ``depth`` (a loss whose gradient on a pixel
    does not depend on how many other pixels of the image have depth: with sum(c), a view where
    1 % of the pixels have depth would pull each of them 100x as hard as a fully covered view
    pulls its pixels; nerfstudio's depth losses also average over all rays, masked ones as 0).

    - "absolute": r = |depth - target| (scene units);
    - "relative": r = |depth - target| / target (unitless: the same for any scale of the scene,
      and each pixel weighted as the depth's error, which grows with depth);
    - "inverse": r = |1 / depth - 1 / target| (1 / scene units; near surfaces weigh more, as in
      disparity). ``depth`` is floored at 0.01 * target in the division, so pixels that render
      (almost) nothing give a bounded residual and no gradient instead of an infinite one.

    huber: a relative depth tolerance h (None: none): the residual r is penalised as
    r^2 / (2 t) below t and r - t / 2 above (Huber), t being h as that kind measures it: h * target
    ("absolute"), h ("relative"), h / target ("inverse", to first order). Within the tolerance the
    pull is proportional to the residual instead of the full weight of an absolute value: a depth
    target known to about h is not enforced more closely than that.

    depth, target, confidence: (H, W, 1) (or any equal shape); target 0 = no depth. Returns a
    scalar (0 with no supervised pixel). Pixels of zero confidence contribute nothing, and to
    "confidence"'s normaliser nothing either.
    """
    if depth.shape != target.shape or target.shape != confidence.shape:
        raise ValueError(
            f"depth {tuple(depth.shape)}, target {tuple(target.shape)} and confidence "
            f"{tuple(confidence.shape)} must have one shape"
        )
    if kind not in ("absolute", "relative", "inverse"):
        raise ValueError(f"Unknown depth loss kind {kind!r}: use absolute, relative or inverse")
    if normalize not in ("pixels", "confidence"):
        raise ValueError(f"Unknown depth loss normaliser {normalize!r}: use pixels or confidence")
    weight = confidence * ((target > 0) & (confidence > min_confidence))
    total = weight.sum()
    if total <= 0:
        return depth.sum() * 0.0
    safe_target = torch.where(weight > 0, target, torch.ones_like(target))
    if kind == "inverse":
        inv = 1.0 / torch.maximum(depth, 0.01 * safe_target)
        residual = torch.where(weight > 0, (inv - 1.0 / safe_target).abs(), torch.zeros_like(depth))
    else:
        residual = torch.where(weight > 0, (depth - target).abs(), torch.zeros_like(depth))
        if kind == "relative":
            residual = residual / safe_target
    if huber is not None:
        if huber <= 0:
            raise ValueError(f"huber must be > 0 (a relative depth tolerance), got {huber}")
        t = huber * (safe_target if kind == "absolute" else 1.0 / safe_target if kind == "inverse" else 1.0)
        t = torch.as_tensor(t, dtype=residual.dtype, device=residual.device)
        residual = torch.where(residual < t, residual * residual / (2.0 * t), residual - 0.5 * t)
    return (weight * residual).sum() / (total if normalize == "confidence" else depth.numel())


def log_linear_weight(step: int, initial: float, final: float | None, steps: int, start: int = 0) -> float:
    """Weight at ``step`` of a log-linear (exponential) decay from ``initial`` at step 0 to
    ``final`` at step ``steps``, held at ``final`` after: exp((1 - t) ln(initial) + t ln(final)),
    t = min(step / steps, 1) (the schedule of the official 3DGS depth regularisation, there
    1.0 -> 0.01 over training). ``final`` None: the constant ``initial``; an ``initial`` of 0
    gives 0 (term off). Before step ``start`` the weight is 0 (the decay still counts from 0)."""
    if step < start:
        return 0.0
    if final is None or initial == 0.0:
        return float(initial)
    if initial < 0 or final <= 0 or steps <= 0:
        raise ValueError(f"log-linear weight needs initial >= 0, final > 0, steps > 0 (got {initial}, {final}, {steps})")
    t = min(max(step / steps, 0.0), 1.0)
    return math.exp((1.0 - t) * math.log(initial) + t * math.log(final))


def normal_smoothness_loss(depth: Tensor, K: Tensor, image: Tensor | None = None) -> Tensor:
    """Edge-aware smoothness of the normals of a depth map.

    depth (H, W, 1) camera z; K (3, 3); image (H, W, 3) in [0, 1] or None. The normals come from
    the cross product of the finite differences of the back-projected points; the loss is the
    mean of ``(1 - cos)`` between horizontal / vertical neighbour normals, weighted by
    ``exp(-10 * |image gradient|)`` so that image edges may keep creases.
    """
    H, W = depth.shape[:2]
    ys, xs = torch.meshgrid(
        torch.arange(H, device=depth.device, dtype=depth.dtype) + 0.5,
        torch.arange(W, device=depth.device, dtype=depth.dtype) + 0.5,
        indexing="ij",
    )
    z = depth[..., 0]
    pts = torch.stack([(xs - K[0, 2]) / K[0, 0] * z, (ys - K[1, 2]) / K[1, 1] * z, z], -1)  # (H, W, 3)
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]
    dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    normals = F.normalize(torch.cross(dx, dy, dim=-1), dim=-1)  # (H-2, W-2, 3)
    cos_x = (normals[:, 1:] * normals[:, :-1]).sum(-1)
    cos_y = (normals[1:] * normals[:-1]).sum(-1)
    if image is None:
        wx, wy = torch.ones_like(cos_x), torch.ones_like(cos_y)
    else:
        img = image[1:-1, 1:-1]
        wx = torch.exp(-10.0 * (img[:, 1:] - img[:, :-1]).abs().mean(-1))
        wy = torch.exp(-10.0 * (img[1:] - img[:-1]).abs().mean(-1))
    return 0.5 * ((wx * (1 - cos_x)).mean() + (wy * (1 - cos_y)).mean())
