"""``glob3r-splatfacto``: nerfstudio 1.1.5's splatfacto on ``glob3r-data`` with depth supervision.

What it adds to splatfacto (everything else, steps, learning rates, densification, is
splatfacto's own config, copied at registration):

- **Depth loss**: ``depth_loss_mult * sum(c |D - D*|) / sum(c)`` between the rendered expected
  depth D (gsplat render mode "RGB+ED") and the exported depth D*, weighted by the exported
  confidence c (``confidence/``, value / 65535; 1 where a depth map has no confidence map).
  Pixels of zero confidence or without depth contribute nothing. ``depth_loss_type``
  "relative" divides each residual by D* (unitless), "inverse" compares 1/D with 1/D* (the
  official 3DGS depth regularisation's form). The weight is constant by default;
  ``depth_loss_mult_final`` makes it decay log-linearly to that value over
  ``depth_loss_decay_steps`` (that regularisation's schedule), ``depth_loss_start_step`` turns it
  on only from that step (README: what each measured). Optional edge-aware smoothness of the
  normals of the rendered depth (``normal_smoothness_mult``, 0 by default).
  ``depth_loss_densifies`` False renders the expected depth in a pass of its own: splatfacto's
  densification reads the 2D-mean gradient of the colour pass, so it then follows the colour loss
  alone while the depth terms' gradient still reaches every parameter (two rasterisations a step).
- **Initialisation from the dense points**: ``OUT/dense_pc.ply`` when it exists (the MVS
  output, in the coordinates of ``sparse_pc.ply``) plus the points of ``sparse_pc.ply`` that lie
  far from every dense point (``far_from``: the regions where the dense depth has no confident
  pixel, which dense seeds alone leave empty), else ``sparse_pc.ply`` as splatfacto does
  (``--pipeline.datamanager.dataparser.init-points dense`` keeps the dense points only,
  ``sparse`` forces the sparse points);
  ``max_init_points`` caps the count, the kept points chosen by ``init_subsample`` (``voxel``:
  one per cell of a grid sized to the cap, spread over space; ``random``: a fixed-seed subset).
- **Any device**: the rasteriser is ``glob3r_ns.splatting.rasterize``: gsplat's CUDA kernels on a
  GPU, the plain-PyTorch reference on the CPU (small images only: tests, CPU benchmarks); the
  model code is the same. Stock splatfacto 1.1.5 cannot run on a CPU (it calls ``.cuda()``).
- **Offline**: LPIPS (torchmetrics, AlexNet weights) is NaN when its weights are not on disk,
  as in ``glob3r-nerfacto``; nothing is downloaded when the model is built.

Depth in the batch: ``batch["depth_image"]`` is (H, W, 2) = (z-depth in scene units, confidence).
The two share one tensor because nerfstudio's full-image datamanager crops exactly that key to
the undistorted image's region; ``Glob3rSplatDataset`` undistorts both maps with the image's
own undistortion (nearest neighbour) before that crop, so depth pixels stay aligned with image
pixels when the camera has distortion.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch
from glob3r_ns.configs.method_configs import LazyMethodSpecification, _lpips_offline, _retyped
from glob3r_ns.dataparsers.glob3r_dataparser import Glob3rDataParser, Glob3rDataParserConfig, read_ascii_ply
from nerfstudio.cameras.cameras import Cameras, CameraType
from nerfstudio.data.datamanagers.full_images_datamanager import FullImageDatamanager
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.datasets.base_dataset import InputDataset
from nerfstudio.data.utils.data_utils import get_depth_image_from_path
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.models.splatfacto import RGB2SH, SplatfactoModel, SplatfactoModelConfig

from glob3r_ns.export import CONFIDENCE_SCALE
from glob3r_ns.splatting import (
    confidence_weighted_depth_loss,
    log_linear_weight,
    normal_smoothness_loss,
    rasterize,
)

__all__ = [
    "Glob3rSplatDataParser",
    "Glob3rSplatDataParserConfig",
    "Glob3rSplatDataset",
    "Glob3rSplatfactoModel",
    "Glob3rSplatfactoModelConfig",
    "far_from",
    "glob3r_splatfacto",
    "read_ply_points",
    "voxel_subsample",
]

logger = logging.getLogger(__name__)

DENSE_PLY = "dense_pc.ply"


# ----------------------------------------------------------------------------- points


_PLY_TYPES = {
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "uchar": "u1", "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "u2", "uint16": "u2",
    "short": "i2", "int16": "i2", "uint": "u4", "uint32": "u4", "int": "i4", "int32": "i4",
}  # fmt: skip


def read_ply_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float32 positions and (P, 3) uint8 colours (grey 128 when absent) of a PLY point
    cloud, ASCII or binary little-endian, vertex properties x y z [red green blue] among others."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise ValueError(f"{path} is not a PLY file")
        fmt, count, props, in_vertex = "", 0, [], False
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words:
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                in_vertex = words[1] == "vertex"
                if in_vertex:
                    count = int(words[2])
            elif words[0] == "property" and in_vertex:
                if words[1] == "list":
                    raise ValueError(f"{path}: list properties in the vertex element are not supported")
                props.append((words[2], _PLY_TYPES[words[1]]))
        names = [p[0] for p in props]
        if not {"x", "y", "z"}.issubset(names):
            raise ValueError(f"{path}: vertices have no x, y, z")
        if fmt == "ascii":
            xyz, rgb = read_ascii_ply(path) if {"red", "green", "blue"}.issubset(names) else (None, None)
            if xyz is not None and names[:6] == ["x", "y", "z", "red", "green", "blue"]:
                return xyz, rgb
            rows = np.loadtxt(f, dtype=np.float64, ndmin=2, max_rows=count) if count else np.zeros((0, len(names)))
            data = {n: rows[:, k] for k, n in enumerate(names)}
        elif fmt == "binary_little_endian":
            dtype = np.dtype([(n, "<" + t) for n, t in props])
            data = np.frombuffer(f.read(dtype.itemsize * count), dtype=dtype, count=count)
        else:
            raise ValueError(f"{path}: PLY format {fmt!r} is not supported (ascii or binary_little_endian)")
    xyz = np.stack([data["x"], data["y"], data["z"]], -1).astype(np.float32)
    if {"red", "green", "blue"}.issubset(names):
        rgb = np.stack([data["red"], data["green"], data["blue"]], -1).astype(np.uint8)
    else:
        rgb = np.full((xyz.shape[0], 3), 128, np.uint8)
    return xyz, rgb


def voxel_subsample(xyz: np.ndarray, max_points: int, iterations: int = 20) -> np.ndarray:
    """Indices of at most ``max_points`` of the (P, 3) points ``xyz`` spread evenly over space:
    one point per cell of a cubic voxel grid (the point nearest its cell's mean), the cell size
    the smallest (found by bisection) whose occupied cells number at most ``max_points``.

    A random subset follows the points' density (surfaces seen close up and by many views carry
    most of a dense cloud); this keeps every occupied region and thins only the dense ones.
    Returns sorted int64 indices (all of them when P <= max_points)."""
    n = xyz.shape[0]
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    if max_points <= 0:
        return np.zeros(0, dtype=np.int64)
    pts = xyz.astype(np.float64)
    lo_corner = pts.min(0)

    def cells(size: float) -> np.ndarray:
        ijk = np.floor((pts - lo_corner) / size).astype(np.int64)
        dims = ijk.max(0) + 1
        return np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2], return_inverse=True)[1].ravel()

    lo, hi = 0.0, float(np.ptp(pts, 0).max()) * 1.001 + 1e-12  # one cell holds everything at hi
    best = cells(hi)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        inverse = cells(mid)
        if inverse.max() + 1 <= max_points:
            hi, best = mid, inverse
        else:
            lo = mid
    count = best.max() + 1
    centroid = np.zeros((count, 3))
    np.add.at(centroid, best, pts)
    centroid /= np.bincount(best, minlength=count)[:, None]
    dist = np.linalg.norm(pts - centroid[best], axis=1)
    order = np.lexsort((dist, best))  # by cell, nearest to the cell's mean first
    first = np.ones(n, dtype=bool)
    first[1:] = best[order][1:] != best[order][:-1]
    return np.sort(order[first]).astype(np.int64)


def far_from(points: np.ndarray, cloud: np.ndarray, factor: float = 2.0) -> np.ndarray:
    """(P,) bool: which of the (P, 3) ``points`` lie farther than ``factor`` times the cloud's own
    spacing (median over its points of the mean distance to their 3 nearest neighbours) from
    every point of the (Q, 3) ``cloud``. Unitless: the threshold follows the cloud's density."""
    from scipy.spatial import cKDTree

    if points.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    if cloud.shape[0] < 4:
        return np.ones(points.shape[0], dtype=bool)
    tree = cKDTree(cloud)
    spacing = float(np.median(tree.query(cloud, k=4)[0][:, 1:].mean(1)))
    return tree.query(points)[0] > factor * spacing


# ----------------------------------------------------------------------------- dataparser


@dataclass
class Glob3rSplatDataParserConfig(Glob3rDataParserConfig):
    """glob3r-data whose seed points are the dense points (dense_pc.ply) when they exist."""

    _target: type = field(default_factory=lambda: Glob3rSplatDataParser)
    init_points: Literal["dense+sparse", "dense", "sparse"] = "dense+sparse"
    """Seeds when dense_pc.ply exists (else sparse_pc.ply): dense+sparse: the dense points plus
    the sparse points far from every kept dense point (``far_from``: regions the dense depth
    left without confident pixels); dense: the dense points only; sparse: sparse_pc.ply."""
    max_init_points: int | None = None
    """Keep at most this many seed points (chosen by ``init_subsample``); None keeps all."""
    init_subsample: Literal["voxel", "random"] = "random"
    """How ``max_init_points`` are chosen: one per voxel of a grid sized to fit the count
    (``voxel_subsample``: spread over space), or a fixed-seed random subset (follows density)."""
    depth_resample: Literal["area", "nearest"] = "nearest"
    """How the depth target of a downscaled image (``--downscale-factor``) is made. "area": from
    the full-resolution ``depth/`` and ``confidence/`` maps, per pixel the confidence-weighted mean
    depth over its footprint, and as its confidence the footprint's mean confidence (pixels
    without depth count 0), as the image itself is downscaled by area: at an occlusion edge the
    pixel's colour blends two surfaces, and so does the rendered expected depth. "nearest": the
    ``depths_N`` map (one full-resolution pixel's depth per pixel: nerfstudio's depth datasets).
    Splatfacto's resolution schedule downscales the target the same way (block means or a sample)."""


@dataclass
class Glob3rSplatDataParser(Glob3rDataParser):
    """``Glob3rDataParser`` plus dense seed points (see ``Glob3rSplatDataParserConfig``)."""

    config: Glob3rSplatDataParserConfig

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        out = super()._generate_dataparser_outputs(split)
        cfg = self.config
        data_dir = cfg.data.parent if cfg.data.suffix == ".json" else cfg.data
        dense = data_dir / DENSE_PLY
        meta = out.metadata
        meta["depth_resample"] = cfg.depth_resample
        cap = cfg.max_init_points
        if cfg.load_3D_points and cfg.init_points != "sparse" and dense.is_file():
            xyz, rgb = read_ply_points(dense)
            if xyz.shape[0] > 0:
                transforms = cfg.data if cfg.data.suffix == ".json" else data_dir / "transforms.json"
                xyz, rgb = self._to_parser_frame(xyz, out, transforms), torch.from_numpy(rgb)
                xyz, rgb = self._subset(xyz, rgb, cap)
                source = DENSE_PLY
                if cfg.init_points == "dense+sparse" and "points3D_xyz" in meta:
                    far = far_from(meta["points3D_xyz"].numpy(), xyz.numpy())
                    extra_xyz, extra_rgb = meta["points3D_xyz"][far], meta["points3D_rgb"][far]
                    if cap is not None:
                        extra_xyz, extra_rgb = self._subset(extra_xyz, extra_rgb, cap)
                        xyz, rgb = self._subset(xyz, rgb, cap - extra_xyz.shape[0])
                    xyz, rgb = torch.cat([xyz, extra_xyz]), torch.cat([rgb, extra_rgb])
                    source = f"{DENSE_PLY} + {extra_xyz.shape[0]} points of sparse_pc.ply"
                meta["points3D_xyz"], meta["points3D_rgb"], meta["points3D_source"] = xyz, rgb, source
                return out
        if "points3D_xyz" in meta:
            meta["points3D_source"] = "sparse_pc.ply"
            meta["points3D_xyz"], meta["points3D_rgb"] = self._subset(meta["points3D_xyz"], meta["points3D_rgb"], cap)
        return out

    def _subset(self, xyz: torch.Tensor, rgb: torch.Tensor, count: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        """At most ``count`` of the points (all with None), chosen by ``init_subsample``."""
        n = xyz.shape[0]
        if count is None or n <= count:
            return xyz, rgb
        if self.config.init_subsample == "voxel":
            keep = torch.from_numpy(voxel_subsample(xyz.numpy(), count))
        else:
            keep = torch.from_numpy(np.random.default_rng(0).permutation(n)[:count])
        return xyz[keep], rgb[keep]

    @staticmethod
    def _to_parser_frame(xyz: np.ndarray, out: DataparserOutputs, transforms: Path) -> torch.Tensor:
        """Points in transforms.json coordinates -> the parser's (oriented, centred, scaled) frame,
        the transform the parent applies to sparse_pc.ply (``dataparser_transform`` less the
        export's ``applied_transform``, then ``dataparser_scale``)."""
        from nerfstudio.utils.io import load_from_json

        meta = load_from_json(transforms)
        applied = torch.eye(4)
        if "applied_transform" in meta:
            applied[:3] = torch.tensor(meta["applied_transform"], dtype=torch.float32)
        full = torch.eye(4)
        full[:3] = out.dataparser_transform.float()
        transform = (full @ torch.linalg.inv(applied))[:3]
        pts = torch.from_numpy(xyz)
        pts = torch.cat([pts, torch.ones_like(pts[:, :1])], -1) @ transform.T
        return pts * out.dataparser_scale


# ----------------------------------------------------------------------------- dataset


class Glob3rSplatDataset(InputDataset):
    """Images plus ``depth_image`` (H, W, 2): z-depth in the parser's scene units (0 = none) and
    its confidence in [0, 1], both undistorted like the image (see the module docstring)."""

    exclude_batch_keys_from_device = InputDataset.exclude_batch_keys_from_device + ["depth_image"]

    def __init__(self, dataparser_outputs: DataparserOutputs, scale_factor: float = 1.0):
        super().__init__(dataparser_outputs, scale_factor)
        self.depth_filenames = self.metadata.get("depth_filenames")
        self.full_depth_filenames = self.metadata.get("depth_full_filenames")
        self.confidence_filenames = self.metadata.get("depth_confidence_filenames")
        self.depth_unit_scale_factor = float(self.metadata.get("depth_unit_scale_factor", 1e-3))
        self.depth_resample = self.metadata.get("depth_resample", "nearest")

    def _confidence(self, i: int) -> np.ndarray:
        raw = cv2.imread(str(self.confidence_filenames[i]), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FileNotFoundError(f"Could not read confidence map {self.confidence_filenames[i]}")
        return raw.astype(np.float32) / CONFIDENCE_SCALE

    def get_metadata(self, data: dict) -> dict:
        if self.depth_filenames is None:
            return {}
        i = data["image_idx"]
        camera = self._dataparser_outputs.cameras[i]
        height, width = int(camera.height), int(camera.width)
        scale = self.depth_unit_scale_factor * self._dataparser_outputs.dataparser_scale
        if self.depth_resample == "area" and self.full_depth_filenames is not None:
            full = self.full_depth_filenames[i]
            d_full = get_depth_image_from_path(full, *_size_of(full), scale)[..., 0].numpy()
            c_full = self._confidence(i) if self.confidence_filenames is not None else np.ones_like(d_full)
            if c_full.shape != d_full.shape:
                c_full = cv2.resize(c_full, d_full.shape[::-1], interpolation=cv2.INTER_NEAREST)
            depth, conf = area_depth_target(d_full, c_full, (height, width))
        else:
            depth = get_depth_image_from_path(self.depth_filenames[i], height, width, scale)[..., 0].numpy()
            if self.confidence_filenames is not None:
                conf = cv2.resize(self._confidence(i), (width, height), interpolation=cv2.INTER_NEAREST)
            else:
                conf = (depth > 0).astype(np.float32)
        packed = np.stack([depth, conf * (depth > 0)], -1).astype(np.float32)
        packed = _undistort_like_image(packed, camera)
        return {"depth_image": torch.from_numpy(packed)}


def _size_of(path: Path) -> tuple[int, int]:
    """(height, width) of a depth map file (PNG or .npy), without decoding it twice."""
    if path.suffix == ".npy":
        return tuple(np.load(path, mmap_mode="r").shape[:2])  # type: ignore[return-value]
    from PIL import Image

    with Image.open(path) as im:
        return im.height, im.width


def area_depth_target(depth: np.ndarray, confidence: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(depth, confidence) (h, w) at ``size`` = (h, w) from full-resolution maps (H, W) by area:
    with weights c * (depth > 0), the weighted mean depth over each pixel's footprint and the
    footprint's mean weight as its confidence (0 without depth). The same maps when the size is
    already theirs. Footprints as OpenCV's INTER_AREA (the image downscale of the export; for an
    integer factor, block means, as splatfacto's resolution schedule downscales the image)."""
    h, w = size
    weight = (confidence * (depth > 0)).astype(np.float32)
    if depth.shape == (h, w):
        return np.where(weight > 0, depth, 0.0).astype(np.float32), weight
    num = cv2.resize(weight * depth.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(weight, (w, h), interpolation=cv2.INTER_AREA)
    ok = den > 1e-6
    return np.where(ok, num / np.where(ok, den, 1.0), 0.0).astype(np.float32), np.where(ok, den, 0.0).astype(np.float32)


def _undistort_like_image(maps: np.ndarray, camera: Cameras) -> np.ndarray:
    """(H, W, C) maps resampled (nearest) onto the undistorted image nerfstudio's full-image
    datamanager makes for ``camera`` (same OpenCV call and new camera matrix, before its crop)."""
    params = camera.distortion_params
    if params is None or torch.all(params == 0) or camera.camera_type.item() != CameraType.PERSPECTIVE.value:
        return maps
    d = params.numpy()
    dist = np.array([d[0], d[1], d[4], d[5], d[2], d[3], 0, 0])  # OpenCV order, as nerfstudio's
    K = camera.get_intrinsics_matrices().numpy().copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    size = (maps.shape[1], maps.shape[0])
    new_k, _ = cv2.getOptimalNewCameraMatrix(K, dist, size, 0)
    map_x, map_y = cv2.initUndistortRectifyMap(K, dist, None, new_k, size, cv2.CV_32FC1)
    return cv2.remap(maps, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# ----------------------------------------------------------------------------- model


@dataclass
class Glob3rSplatfactoModelConfig(SplatfactoModelConfig):
    """splatfacto plus the confidence-weighted depth loss, on any device, offline."""

    _target: type = field(default_factory=lambda: Glob3rSplatfactoModel)
    depth_loss_mult: float = 0.1
    """Weight of the confidence-weighted L1 depth loss at step 0 (0 = plain splatfacto)."""
    depth_loss_mult_final: float | None = None
    """Weight at step ``depth_loss_decay_steps``: the weight decays log-linearly from
    ``depth_loss_mult`` to this and stays there (the official 3DGS depth regularisation's schedule:
    geometry early, colour late); None = the constant ``depth_loss_mult``."""
    depth_loss_decay_steps: int = 30000
    """Steps of the decay (splatfacto trains 30000; set it to ``--max-num-iterations``)."""
    depth_loss_start_step: int = 0
    """Steps before this carry no depth loss (e.g. ``warmup_length``: the loss then acts only once
    densification starts)."""
    depth_loss_type: Literal["absolute", "relative", "inverse"] = "absolute"
    """absolute: |D - D*| in scene units; relative: |D - D*| / D* (unitless); inverse:
    |1/D - 1/D*| in 1 / scene units (the official 3DGS depth regularisation's form, there on
    blended inverse depth; here the inverse of the expected depth)."""
    depth_loss_normalize: Literal["pixels", "confidence"] = "confidence"
    """pixels: sum(c r) over the image's pixel count, so a pixel's pull does not depend on how many
    other pixels of its view have depth; confidence: sum(c r) / sum(c), the mean over the pixels with
    depth (a view with depth on 1 % of its pixels pulls each of them 100x as hard)."""
    min_depth_confidence: float = 0.0
    """Pixels of confidence at or below this carry no depth loss."""
    depth_loss_tolerance: float | None = None
    """A relative depth tolerance for the depth loss (Huber, ``confidence_weighted_depth_loss``'s
    ``huber``): a residual under tolerance * D* is penalised quadratically, so the loss pulls in
    proportion to it instead of with its full weight; above, as before. The stereo depth is
    consistent between views to ``MVSConfig.consistency_depth`` (1 %); None: no tolerance."""
    depth_loss_densifies: bool = True
    """Whether the depth terms' gradient enters densification. Splatfacto splits and clones the
    Gaussians whose 2D means gathered a large gradient; rendered in the colour's pass (True), the
    expected depth adds its gradient to that statistic, so the depth loss also decides where
    Gaussians are added. False renders the expected depth in a pass of its own, whose 2D means
    densification does not read: its gradient still reaches every parameter, densification follows
    the colour loss alone, and each training step rasterises twice."""
    normal_smoothness_mult: float = 0.0
    """Weight of the edge-aware smoothness of the rendered depth's normals (0 = off)."""
    rasterizer: Literal["auto", "cuda", "reference"] = "auto"
    """auto: gsplat's CUDA kernels on a GPU, the PyTorch reference on the CPU."""


def _viewmat(camera_to_world: torch.Tensor) -> torch.Tensor:
    """(C, 3, 4) nerfstudio camera-to-world (OpenGL axes) -> (C, 4, 4) gsplat world-to-camera
    (OpenCV axes); splatfacto's ``get_viewmat`` without torch.compile."""
    R = camera_to_world[:, :3, :3] * torch.tensor([1.0, -1.0, -1.0], device=camera_to_world.device)
    T = camera_to_world[:, :3, 3:4]
    R_inv = R.transpose(1, 2)
    out = torch.zeros(R.shape[0], 4, 4, device=R.device, dtype=R.dtype)
    out[:, 3, 3] = 1.0
    out[:, :3, :3] = R_inv
    out[:, :3, 3:4] = -torch.bmm(R_inv, T)
    return out


class Glob3rSplatfactoModel(SplatfactoModel):
    """Splatfacto with depth supervision, device-agnostic (see the module docstring)."""

    config: Glob3rSplatfactoModelConfig

    def populate_modules(self) -> None:
        # Splatfacto 1.1.5 puts seed colours on .cuda(): seed with positions only, set colours here.
        colours = None
        if self.seed_points is not None and not self.config.random_init and self.seed_points[1].shape[0] > 0:
            colours = self.seed_points[1].float() / 255.0
            self.seed_points = (self.seed_points[0], self.seed_points[1][:0])
        with _lpips_offline():
            super().populate_modules()
        if colours is not None:
            if self.config.sh_degree > 0:
                dc = RGB2SH(colours)
            else:
                dc = torch.logit(colours, eps=1e-10)
            self.gauss_params["features_dc"] = torch.nn.Parameter(dc)
        self._warned_absgrad = False

    def _backend(self) -> str:
        if self.config.rasterizer != "auto":
            return self.config.rasterizer
        return "cuda" if self.means.is_cuda else "reference"

    def get_outputs(self, camera: Cameras) -> dict[str, torch.Tensor | list]:
        """Splatfacto 1.1.5's ``get_outputs`` with ``glob3r_ns.splatting.rasterize``, intrinsics on
        the model's device, and the expected depth also in training when a depth term is on."""
        if not isinstance(camera, Cameras):
            raise TypeError("get_outputs needs a Cameras object")
        if self.training:
            if camera.shape[0] != 1:
                raise ValueError("Only one camera at a time")
            c2w = self.camera_optimizer.apply_to_camera(camera)
        else:
            c2w = camera.camera_to_worlds
        crop_ids = None
        if self.crop_box is not None and not self.training:
            crop_ids = self.crop_box.within(self.means).squeeze()
            if crop_ids.sum() == 0:
                return self.get_empty_outputs(int(camera.width.item()), int(camera.height.item()), self.background_color)
        sel = (lambda t: t[crop_ids]) if crop_ids is not None else (lambda t: t)
        colors = torch.cat((sel(self.features_dc)[:, None, :], sel(self.features_rest)), dim=1)

        scale_fac = self._get_downscale_factor()
        camera.rescale_output_resolution(1 / scale_fac)
        viewmat = _viewmat(c2w)
        K = camera.get_intrinsics_matrices().to(self.device)
        W, H = int(camera.width.item()), int(camera.height.item())
        self.last_size = (H, W)
        camera.rescale_output_resolution(scale_fac)

        if self.config.rasterize_mode not in ("antialiased", "classic"):
            raise ValueError(f"Unknown rasterize_mode {self.config.rasterize_mode!r}")
        wants_depth = self.config.depth_loss_mult > 0 or self.config.normal_smoothness_mult > 0
        render_mode = (
            "RGB+ED" if (self.config.output_depth_during_training or wants_depth or not self.training) else "RGB"
        )
        if self.config.sh_degree > 0:
            sh_degree = min(self.step // self.config.sh_degree_interval, self.config.sh_degree)
        else:
            colors = torch.sigmoid(colors).squeeze(1)
            sh_degree = None

        backend = self._backend()
        if backend == "reference" and self.strategy.absgrad:
            if not self._warned_absgrad:
                logger.warning("The reference rasteriser has no absgrad: densification uses the plain 2D gradient")
                self._warned_absgrad = True
            self.strategy.absgrad = False
        means, quats = sel(self.means), sel(self.quats)
        scales, opacities = torch.exp(sel(self.scales)), torch.sigmoid(sel(self.opacities)).squeeze(-1)
        own_pass = self.training and wants_depth and not self.config.depth_loss_densifies
        render, alpha, self.info = rasterize(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmat,
            K,
            W,
            H,
            sh_degree=sh_degree,
            render_mode="RGB" if own_pass else render_mode,
            rasterize_mode=self.config.rasterize_mode,
            absgrad=self.strategy.absgrad,
            backend=backend,
        )
        if own_pass:
            # the expected depth from a pass of its own: densification reads the 2D means of
            # ``self.info`` (the colour pass) only (its colours are unused in "ED" mode)
            depth, _, _ = rasterize(
                means, quats, scales, opacities, torch.zeros_like(means), viewmat, K, W, H,
                render_mode="ED", rasterize_mode=self.config.rasterize_mode, backend=backend,
            )
            render = torch.cat([render, depth], -1)
        if self.training:
            self.strategy.step_pre_backward(self.gauss_params, self.optimizers, self.strategy_state, self.step, self.info)
        background = self._get_background_color()
        rgb = torch.clamp(render[..., :3] + (1 - alpha) * background, 0.0, 1.0)
        if self.config.use_bilateral_grid and self.training and (camera.metadata or {}).get("cam_idx") is not None:
            rgb = self._apply_bilateral_grid(rgb, camera.metadata["cam_idx"], H, W)
        out = {"rgb": rgb.squeeze(0), "accumulation": alpha.squeeze(0), "background": background}
        if render_mode == "RGB+ED":
            expected = render[..., 3:4]
            out["expected_depth"] = expected.squeeze(0)  # raw, for the losses
            out["depth"] = torch.where(alpha > 0, expected, expected.detach().max()).squeeze(0)
            self._last_K = K[0]  # (3, 3) of this render, for the normal term (not an output image)
        else:
            out["depth"] = None
        if background.shape[0] == 3 and not self.training:
            out["background"] = background.expand(H, W, 3)
        return out

    def _depth_target(self, batch: dict, shape: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """(depth, confidence), each (H, W, 1) at the rendered size: under splatfacto's resolution
        schedule (factor d) downscaled as the dataset made the target, d x d block means
        (``area_depth_target``) for "area", a sample per block for "nearest"."""
        if "depth_image" not in batch:
            raise ValueError(
                "glob3r-splatfacto's depth loss needs depth maps: run ns-process-data glob3r with depth "
                "(depth/ and confidence/ in OUT), or pass --pipeline.model.depth-loss-mult 0"
            )
        packed = batch["depth_image"]
        d = self._get_downscale_factor()
        if d > 1 and (self.kwargs.get("metadata") or {}).get("depth_resample") == "area":
            h, w = packed.shape[0] // d, packed.shape[1] // d
            blocks = packed[: h * d, : w * d].cpu().numpy()  # whole blocks: INTER_AREA is their mean
            packed = torch.from_numpy(np.stack(area_depth_target(blocks[..., 0], blocks[..., 1], (h, w)), -1))
        elif d > 1:
            packed = packed[d // 2 :: d, d // 2 :: d]
        packed = packed.to(self.device)[: shape[0], : shape[1]]
        if packed.shape[:2] != shape:
            raise ValueError(f"Depth map {tuple(packed.shape[:2])} does not match the render {shape}")
        return packed[..., :1], packed[..., 1:2]

    def depth_loss_weight(self, step: int | None = None) -> float:
        """The depth loss's weight at ``step`` (default: the model's current step)."""
        c = self.config
        return log_linear_weight(self.step if step is None else step, c.depth_loss_mult, c.depth_loss_mult_final,
                                 c.depth_loss_decay_steps, c.depth_loss_start_step)

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> dict[str, torch.Tensor]:
        loss_dict = super().get_loss_dict(outputs, batch, metrics_dict)
        if self.training and self.config.depth_loss_mult > 0:
            target, conf = self._depth_target(batch, tuple(outputs["expected_depth"].shape[:2]))
            loss = confidence_weighted_depth_loss(
                outputs["expected_depth"], target, conf, self.config.min_depth_confidence,
                kind=self.config.depth_loss_type, normalize=self.config.depth_loss_normalize,
                huber=self.config.depth_loss_tolerance,
            )
            loss_dict["depth_loss"] = self.depth_loss_weight() * loss
        if self.training and self.config.normal_smoothness_mult > 0:
            image = self.get_gt_img(batch["image"])[..., :3]
            loss_dict["normal_smoothness"] = self.config.normal_smoothness_mult * normal_smoothness_loss(
                outputs["expected_depth"], self._last_K, image
            )
        return loss_dict

    def get_metrics_dict(self, outputs, batch) -> dict[str, torch.Tensor]:
        metrics = super().get_metrics_dict(outputs, batch)
        if outputs.get("expected_depth") is not None and "depth_image" in batch:
            target, conf = self._depth_target(batch, tuple(outputs["expected_depth"].shape[:2]))
            with torch.no_grad():
                metrics["depth_error"] = confidence_weighted_depth_loss(
                    outputs["expected_depth"], target, conf, self.config.min_depth_confidence
                )
        return metrics

    def get_image_metrics_and_images(self, outputs, batch):
        batch = {k: v for k, v in batch.items() if k != "depth_image"}
        return super().get_image_metrics_and_images(outputs, batch)


# ----------------------------------------------------------------------------- registration


def _build_splatfacto() -> TrainerConfig:
    from nerfstudio.configs.method_configs import method_configs

    cfg = copy.deepcopy(method_configs["splatfacto"])
    cfg.method_name = "glob3r-splatfacto"
    cfg.pipeline.datamanager._target = FullImageDatamanager[Glob3rSplatDataset]
    cfg.pipeline.datamanager.dataparser = Glob3rSplatDataParserConfig()
    cfg.pipeline.model = _retyped(cfg.pipeline.model, Glob3rSplatfactoModelConfig)
    return cfg


glob3r_splatfacto = LazyMethodSpecification(
    _build_splatfacto,
    "splatfacto on glob3r-data with a confidence-weighted depth loss, seeded from dense_pc.ply; "
    "CUDA or (small sizes) CPU; works offline (LPIPS NaN without its weights)",
)
