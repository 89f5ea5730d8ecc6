"""Method configs registered with nerfstudio (entry points ``nerfstudio.method_configs``).

- ``glob3r-nerfacto``: nerfstudio's ``nerfacto`` reading our output with ``glob3r-data``, and
  safe offline: nerfacto builds torchmetrics' LPIPS, which downloads AlexNet weights when the
  model is built. When those weights are not already in torch's hub cache the LPIPS metric is
  reported as NaN (with a warning) instead of failing the run; PSNR and SSIM are unaffected.
- ``glob3r-depth-nerfacto``: ``glob3r-nerfacto`` plus nerfstudio depth-nerfacto's depth loss
  (DS-NeRF by default) and its depth fields, on a dataset that also sets depth pixels invalid
  where our confidence map is below ``--pipeline.datamanager.dataparser.min-depth-confidence``
  (0 by default: the export already dropped low-confidence depth). Unlike nerfstudio's
  ``depth-nerfacto``, whose model and optimisers differ from nerfacto's in more than the loss
  (``_build_depth_nerfacto``), the two methods differ only by the depth supervision.

Everything else (steps, optimisers, ray counts, the camera optimizer) is nerfstudio's own
nerfacto config, copied at registration time, so these methods follow nerfstudio's.

The specifications build their configs lazily: nerfstudio loads our entry point while its own
``method_configs`` module is being imported, and importing that module from here at import time
would make the two imports circular.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
from glob3r_ns.dataparsers.glob3r_dataparser import Glob3rDataParserConfig
from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManager, VanillaDataManagerConfig
from nerfstudio.data.datasets.depth_dataset import DepthDataset
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.models.depth_nerfacto import DepthNerfactoModel, DepthNerfactoModelConfig
from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig
from nerfstudio.plugins.types import MethodSpecification

from glob3r_ns.export import CONFIDENCE_SCALE

__all__ = [
    "Glob3rDepthDataset",
    "LazyMethodSpecification",
    "OfflineDepthNerfactoModelConfig",
    "OfflineNerfactoModelConfig",
    "glob3r_depth_nerfacto",
    "glob3r_nerfacto",
    "lpips_weights_cached",
]

logger = logging.getLogger(__name__)


# ----------------------------------------------------------------------------- offline LPIPS


def lpips_weights_cached() -> bool:
    """Whether torchvision's AlexNet weights (what torchmetrics' LPIPS loads) are in torch's hub cache."""
    from torchvision.models import AlexNet_Weights

    name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
    return (Path(torch.hub.get_dir()) / "checkpoints" / name).is_file()


class _LpipsUnavailable(torch.nn.Module):
    """Stands in for LPIPS when its weights are not on this machine: the metric is NaN."""

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.tensor(float("nan"), device=a.device)


@contextmanager
def _lpips_offline() -> Iterator[None]:
    """While nerfacto builds its modules, swap LPIPS for a NaN metric if it would download weights."""
    if lpips_weights_cached():
        yield
        return
    import torchmetrics.image.lpip as lpip_module

    logger.warning(
        "LPIPS weights (torchvision AlexNet) are not in %s; the lpips metric will be NaN. "
        "Put alexnet-owt-7be5be79.pth there to get it.",
        Path(torch.hub.get_dir()) / "checkpoints",
    )
    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = lambda *args, **kwargs: _LpipsUnavailable()
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original


class OfflineNerfactoModel(NerfactoModel):
    """Nerfacto whose construction never downloads LPIPS weights."""

    def populate_modules(self):
        with _lpips_offline():
            super().populate_modules()


class OfflineDepthNerfactoModel(DepthNerfactoModel):
    """Depth-nerfacto whose construction never downloads LPIPS weights."""

    def populate_modules(self):
        with _lpips_offline():
            super().populate_modules()


@dataclass
class OfflineNerfactoModelConfig(NerfactoModelConfig):
    """nerfacto, offline-safe (LPIPS is NaN when its weights are absent)."""

    _target: type = field(default_factory=lambda: OfflineNerfactoModel)


@dataclass
class OfflineDepthNerfactoModelConfig(DepthNerfactoModelConfig):
    """depth-nerfacto, offline-safe (LPIPS is NaN when its weights are absent)."""

    _target: type = field(default_factory=lambda: OfflineDepthNerfactoModel)


# ----------------------------------------------------------------------------- depth + confidence


class Glob3rDepthDataset(DepthDataset):
    """DepthDataset that also zeroes (invalidates) depth where our confidence is below the
    dataparser's ``min_depth_confidence``. Confidence maps: 16-bit PNG, value / 65535."""

    def get_metadata(self, data: dict) -> dict:
        out = super().get_metadata(data)
        files = self.metadata.get("depth_confidence_filenames")
        threshold = float(self.metadata.get("min_depth_confidence", 0.0))
        if files is None or threshold <= 0.0:
            return out
        depth = out["depth_image"]  # (H, W, 1)
        raw = cv2.imread(str(files[data["image_idx"]]), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise FileNotFoundError(f"Could not read confidence map {files[data['image_idx']]}")
        conf = cv2.resize(
            raw.astype(np.float32) / CONFIDENCE_SCALE, (depth.shape[1], depth.shape[0]), cv2.INTER_NEAREST
        )
        keep = torch.from_numpy(conf >= threshold)[..., None]
        return {**out, "depth_image": depth * keep}


# ----------------------------------------------------------------------------- registration


def _retyped(config, new_type):
    """``config``'s field values in an instance of the subclass ``new_type``."""
    values = {
        f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.init and f.name != "_target"
    }
    return new_type(**values)


def _build_nerfacto() -> TrainerConfig:
    from nerfstudio.configs.method_configs import method_configs

    cfg = copy.deepcopy(method_configs["nerfacto"])
    cfg.method_name = "glob3r-nerfacto"
    cfg.pipeline.datamanager.dataparser = Glob3rDataParserConfig()
    cfg.pipeline.model = _retyped(cfg.pipeline.model, OfflineNerfactoModelConfig)
    return cfg


def _build_depth_nerfacto() -> TrainerConfig:
    """``glob3r-nerfacto`` plus nerfstudio depth-nerfacto's depth loss, and nothing else.

    nerfstudio 1.1.5's ``depth-nerfacto`` is not nerfacto plus a loss: its model keeps
    ``average_init_density`` 1.0 where nerfacto starts at 0.01, and its optimisers have no
    learning-rate schedule. Those two alone moved test-view PSNR by more than the depth loss
    did in our sparse-view benchmark, so here the depth method is built from nerfacto's config
    (model, optimisers, ray counts) with depth-nerfacto's depth fields and its depth dataset
    (single-process ``VanillaDataManager``, as nerfstudio's depth-nerfacto)."""
    from nerfstudio.configs.method_configs import method_configs

    cfg = copy.deepcopy(method_configs["nerfacto"])
    depth = method_configs["depth-nerfacto"].pipeline.model
    cfg.method_name = "glob3r-depth-nerfacto"
    dm = cfg.pipeline.datamanager
    cfg.pipeline.datamanager = VanillaDataManagerConfig(
        _target=VanillaDataManager[Glob3rDepthDataset],
        dataparser=Glob3rDataParserConfig(),
        train_num_rays_per_batch=dm.train_num_rays_per_batch,
        eval_num_rays_per_batch=dm.eval_num_rays_per_batch,
    )
    model = _retyped(cfg.pipeline.model, OfflineDepthNerfactoModelConfig)
    for f in dataclasses.fields(DepthNerfactoModelConfig):
        if f.init and f.name != "_target" and f.name not in {g.name for g in dataclasses.fields(NerfactoModelConfig)}:
            setattr(model, f.name, copy.deepcopy(getattr(depth, f.name)))
    cfg.pipeline.model = model
    return cfg


class LazyMethodSpecification(MethodSpecification):
    """A MethodSpecification whose ``config`` is built on first access (see the module docstring)."""

    def __init__(self, build: Callable[[], TrainerConfig], description: str) -> None:
        self._build: Callable[[], TrainerConfig] = build
        self._config: TrainerConfig | None = None
        self.description = description

    @property
    def config(self) -> TrainerConfig:  # type: ignore[override]
        if self._config is None:
            self._config = self._build()
        return self._config

    def __repr__(self) -> str:
        return f"LazyMethodSpecification({self.description!r})"


glob3r_nerfacto = LazyMethodSpecification(
    _build_nerfacto, "nerfacto on glob3r-data output; works offline (LPIPS NaN without its weights)"
)
glob3r_depth_nerfacto = LazyMethodSpecification(
    _build_depth_nerfacto,
    "depth-nerfacto on glob3r-data output with depth confidence; works offline (LPIPS NaN without its weights)",
)
