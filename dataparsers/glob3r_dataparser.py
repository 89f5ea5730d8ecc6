"""The ``glob3r-data`` dataparser: nerfstudio's own parser, plus what our export adds.

It reads the folder ``ns-process-data glob3r`` writes (``glob3r_ns.export``) and gives the same
cameras, in the same order and coordinates, as nerfstudio's ``nerfstudio-data`` parser does on
that folder (same orientation, centring and scaling code, same downscale-folder choice). On top:

- depth confidence maps (``confidence/``) as ``metadata["depth_confidence_filenames"]``,
  16-bit PNGs holding ``confidence * 65535`` at full image resolution;
- the depth unit written by the export (``depth_unit_scale_factor`` in transforms.json) unless
  one is given on the command line;
- the sparse points of ``sparse_pc.ply`` read without open3d (splatfacto initialisation);
- the Tanks-and-Temples evaluation split (``--eval-mode tnt``): every input image, registered or
  not, sorted by name (natural order, as ``glob3r_ns.evaluation.splits``); test = ``[4::8]``, train = the rest. Unregistered train images are
  dropped (there is nothing to train on); unregistered test images are kept with the identity
  pose ``cam_from_world = I`` of the reconstruction's world, so that they are penalised by the
  evaluation instead of silently skipped. ``metadata["registered"]`` marks them.

Poses in transforms.json are camera-to-world with OpenGL camera axes (nerfstudio's convention);
this parser converts nothing itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from nerfstudio.cameras import camera_utils
from nerfstudio.cameras.cameras import CAMERA_MODEL_TO_TYPE, Cameras, CameraType
from nerfstudio.data.dataparsers.base_dataparser import DataparserOutputs
from nerfstudio.data.dataparsers.nerfstudio_dataparser import Nerfstudio, NerfstudioDataParserConfig
from nerfstudio.data.scene_box import SceneBox
from nerfstudio.data.utils.dataparsers_utils import (
    get_train_eval_split_all,
    get_train_eval_split_filename,
    get_train_eval_split_fraction,
    get_train_eval_split_interval,
)
from nerfstudio.plugins.registry_dataparser import DataParserSpecification
from nerfstudio.utils.io import load_from_json

from glob3r_ns.evaluation.splits import split_train_test
from glob3r_ns.export import camera_to_world_opengl

__all__ = [
    "Glob3rDataParser",
    "Glob3rDataParserConfig",
    "glob3r_dataparser",
    "read_ascii_ply",
    "tanks_and_temples_split",
]

_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "h", "w")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")


def tanks_and_temples_split(names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) indices into ``names``: sorted by name (naturally, as
    ``glob3r_ns.evaluation.splits`` does), test = every 8th from index 4, train = the rest."""
    split = split_train_test(names)
    position = {n: k for k, n in enumerate(names)}
    test = np.array(sorted(position[n] for n in split.test), dtype=np.int64)
    train = np.array(sorted(position[n] for n in split.train), dtype=np.int64)
    return train, test


def read_ascii_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) float32 positions and (P, 3) uint8 colours of an ASCII PLY with x y z red green blue."""
    with open(path, encoding="utf-8") as f:
        header = []
        for line in f:
            header.append(line.strip())
            if line.strip() == "end_header":
                break
        if "format ascii 1.0" not in header:
            raise ValueError(f"{path} is not an ASCII PLY; re-export it with ns-process-data glob3r")
        count = next(int(h.split()[2]) for h in header if h.startswith("element vertex"))
        rows = np.loadtxt(f, dtype=np.float64, ndmin=2, max_rows=count) if count else np.zeros((0, 6))
    return rows[:, :3].astype(np.float32), rows[:, 3:6].astype(np.uint8)


@dataclass
class Glob3rDataParserConfig(NerfstudioDataParserConfig):
    """glob3r-data: nerfstudio-data plus depth confidence, our depth units and the T&T split."""

    _target: type = field(default_factory=lambda: Glob3rDataParser)
    """target class to instantiate"""
    eval_mode: Literal["fraction", "filename", "interval", "all", "tnt"] = "fraction"
    """How to split train and eval: nerfstudio's fraction/filename/interval/all (registered images
    only), or tnt: all input images sorted by name, test = [4::8] (unregistered test images get an
    identity pose), train = the other registered images."""
    depth_unit_scale_factor: float | None = None
    """Scales depth PNG values to scene units; default: the value the export wrote to
    transforms.json (1e-3 when absent)."""
    load_3D_points: bool = True
    """Load sparse_pc.ply as metadata points3D_xyz / points3D_rgb (splatfacto initialisation)."""
    load_confidence: bool = True
    """Put the depth confidence maps in metadata["depth_confidence_filenames"] when present."""
    min_depth_confidence: float = 0.0
    """glob3r-depth-nerfacto sets depth invalid where the confidence is below this (0: keep all
    exported depth; the export already dropped pixels below the pipeline's threshold)."""


@dataclass
class Glob3rDataParser(Nerfstudio):
    """Reads ``ns-process-data glob3r`` output (see the module docstring)."""

    config: Glob3rDataParserConfig
    downscale_factor: int | None = None

    def _generate_dataparser_outputs(self, split: str = "train") -> DataparserOutputs:
        cfg = self.config
        if not cfg.data.exists():
            raise FileNotFoundError(
                f"Data directory {cfg.data} does not exist; run ns-process-data glob3r first"
            )
        if cfg.data.suffix == ".json":
            meta, data_dir = load_from_json(cfg.data), cfg.data.parent
        else:
            meta, data_dir = load_from_json(cfg.data / "transforms.json"), cfg.data

        entries = [dict(f, _registered=True) for f in meta["frames"]]
        if cfg.eval_mode == "tnt":
            entries += [dict(f, _registered=False) for f in meta.get("unregistered_frames", [])]
        if not any(e["_registered"] for e in entries):
            raise ValueError(f"{data_dir / 'transforms.json'} has no registered frames")
        fnames = [self._get_fname(Path(e["file_path"]), data_dir) for e in entries]
        order = np.argsort(fnames, kind="stable")  # nerfstudio sorts frames by file name
        entries = [entries[i] for i in order]
        fnames = [fnames[i] for i in order]
        registered = np.array([e["_registered"] for e in entries], dtype=bool)

        indices = self._split_indices(split, meta, data_dir, fnames, registered)

        # Poses: orientation, centre and scale come from the registered cameras only, exactly as
        # nerfstudio-data computes them from its frames.
        placeholder = camera_to_world_opengl(np.eye(3), np.zeros(3))  # cam_from_world = I
        poses = np.stack(
            [np.array(e["transform_matrix"]) if e["_registered"] else placeholder for e in entries]
        )
        poses = torch.from_numpy(poses.astype(np.float32))
        orientation = meta.get("orientation_override", cfg.orientation_method)
        reg_idx = torch.from_numpy(np.flatnonzero(registered))
        _, transform = camera_utils.auto_orient_and_center_poses(
            poses[reg_idx], method=orientation, center_method=cfg.center_method
        )
        poses = transform @ poses
        scale_factor = 1.0
        if cfg.auto_scale_poses:
            scale_factor /= float(torch.max(torch.abs(poses[reg_idx, :3, 3])))
        scale_factor *= cfg.scale_factor
        poses[:, :3, 3] *= scale_factor

        idx = torch.tensor(indices, dtype=torch.long)
        cameras = Cameras(
            camera_to_worlds=poses[idx, :3, :4],
            camera_type=CAMERA_MODEL_TO_TYPE[meta["camera_model"]]
            if "camera_model" in meta
            else CameraType.PERSPECTIVE,
            distortion_params=self._distortion(meta, entries)[idx],
            **{k: v for k, v in self._intrinsics(meta, entries, idx).items()},
        )
        assert self.downscale_factor is not None
        cameras.rescale_output_resolution(scaling_factor=1.0 / self.downscale_factor)

        applied = torch.eye(4, dtype=transform.dtype)
        if "applied_transform" in meta:
            applied[:3] = torch.tensor(meta["applied_transform"], dtype=transform.dtype)
        dataparser_transform = transform @ applied
        if "applied_scale" in meta:
            scale_factor *= float(meta["applied_scale"])

        metadata = {
            "depth_filenames": self._depth_files(entries, data_dir, indices),
            "depth_full_filenames": self._depth_full_files(entries, data_dir, indices),
            "depth_unit_scale_factor": cfg.depth_unit_scale_factor
            if cfg.depth_unit_scale_factor is not None
            else float(meta.get("depth_unit_scale_factor", 1e-3)),
            "mask_color": cfg.mask_color,
            "depth_confidence_filenames": self._confidence_files(entries, data_dir, indices),
            "min_depth_confidence": cfg.min_depth_confidence,
            "registered": torch.from_numpy(registered[indices]),
        }
        if cfg.load_3D_points and "ply_file_path" in meta:
            xyz, rgb = read_ascii_ply(data_dir / meta["ply_file_path"])
            if xyz.shape[0] > 0:
                pts = torch.from_numpy(xyz)
                pts = torch.cat([pts, torch.ones_like(pts[:, :1])], -1) @ transform.T
                metadata["points3D_xyz"] = pts * scale_factor
                metadata["points3D_rgb"] = torch.from_numpy(rgb)

        aabb = cfg.scene_scale
        return DataparserOutputs(
            image_filenames=[fnames[i] for i in indices],
            cameras=cameras,
            scene_box=SceneBox(aabb=torch.tensor([[-aabb] * 3, [aabb] * 3], dtype=torch.float32)),
            dataparser_scale=scale_factor,
            dataparser_transform=dataparser_transform,
            metadata=metadata,
        )

    # ------------------------------------------------------------------------------ helpers

    def _split_indices(
        self, split: str, meta: dict, data_dir: Path, fnames: list[Path], registered: np.ndarray
    ) -> np.ndarray:
        """Indices (into the sorted entries) of ``split``."""
        cfg = self.config
        if split not in ("train", "val", "test"):
            raise ValueError(f"Unknown dataparser split {split}")
        if cfg.eval_mode == "tnt":
            train, test = tanks_and_temples_split([f.name for f in fnames])
            return train[registered[train]] if split == "train" else test
        # nerfstudio's modes, on the registered frames (the only entries in these modes)
        if f"{split}_filenames" in meta:
            wanted = {self._get_fname(Path(x), data_dir) for x in meta[f"{split}_filenames"]}
            missing = wanted.difference(fnames)
            if missing:
                raise RuntimeError(f"Some filenames for split {split} were not found: {missing}.")
            return np.array([i for i, f in enumerate(fnames) if f in wanted], dtype=np.int64)
        if any(f"{s}_filenames" in meta for s in ("train", "val", "test")):
            raise RuntimeError(f"The dataset's list of filenames for split {split} is missing.")
        if cfg.eval_mode == "fraction":
            train, test = get_train_eval_split_fraction(fnames, cfg.train_split_fraction)
        elif cfg.eval_mode == "filename":
            train, test = get_train_eval_split_filename(fnames)
        elif cfg.eval_mode == "interval":
            train, test = get_train_eval_split_interval(fnames, cfg.eval_interval)
        else:
            train, test = get_train_eval_split_all(fnames)
        return np.asarray(train if split == "train" else test, dtype=np.int64)

    @staticmethod
    def _intrinsics(meta: dict, entries: list[dict], idx: torch.Tensor) -> dict:
        """fx, fy, cx, cy, height, width: shared floats from the top level, else per frame."""
        out = {}
        for key, name in zip(_INTRINSIC_KEYS, ("fx", "fy", "cx", "cy", "height", "width"), strict=True):
            integer = key in ("h", "w")
            if key in meta:
                out[name] = int(meta[key]) if integer else float(meta[key])
                continue
            missing = [e["file_path"] for e in entries if key not in e]
            if missing:
                raise KeyError(f"transforms.json has no {key!r} at the top level nor for {missing[0]}")
            dtype = torch.int32 if integer else torch.float32
            out[name] = torch.tensor([e[key] for e in entries], dtype=dtype)[idx]
        return out

    @staticmethod
    def _distortion(meta: dict, entries: list[dict]) -> torch.Tensor:
        """(N, 6) nerfstudio distortion parameters, shared or per frame."""

        def params(d: dict) -> torch.Tensor:
            if "distortion_params" in d:
                return torch.tensor(d["distortion_params"], dtype=torch.float32)
            return camera_utils.get_distortion_params(**{k: float(d.get(k, 0.0)) for k in _DISTORTION_KEYS})

        if "distortion_params" in meta or any(k in meta for k in _DISTORTION_KEYS):
            return params(meta)[None].repeat(len(entries), 1)
        return torch.stack([params(e) for e in entries])

    def _depth_files(self, entries: list[dict], data_dir: Path, indices: np.ndarray) -> list[Path] | None:
        have = [("depth_file_path" in e) for e in entries]
        if not any(have):
            return None
        if not all(have):
            raise ValueError("depth_file_path must be given for every frame or for none (transforms.json)")
        return [
            self._get_fname(Path(entries[i]["depth_file_path"]), data_dir, downsample_folder_prefix="depths_")
            for i in indices
        ]

    def _depth_full_files(self, entries: list[dict], data_dir: Path, indices: np.ndarray) -> list[Path] | None:
        """The full-resolution depth maps (``depth_file_path`` itself, not its ``depths_N`` copy)."""
        if not all("depth_file_path" in e for e in entries):
            return None
        return [data_dir / entries[i]["depth_file_path"] for i in indices]

    def _confidence_files(
        self, entries: list[dict], data_dir: Path, indices: np.ndarray
    ) -> list[Path] | None:
        if not self.config.load_confidence or not all("depth_confidence_file_path" in e for e in entries):
            return None
        return [data_dir / entries[i]["depth_confidence_file_path"] for i in indices]


glob3r_dataparser = DataParserSpecification(
    config=Glob3rDataParserConfig(),
    description="Glob3R output (ns-process-data glob3r): cameras, depth + confidence, sparse points, T&T split",
)
