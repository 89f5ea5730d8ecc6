"""Nerfacto for the PSNR protocol, in-process and offline.

- ``nerfacto_trainer_config``: the ``TrainerConfig`` of ``ns-train nerfacto`` with the protocol's
  overrides (camera optimiser off, fixed split, poses used as written, no viewer, no evaluation
  during training) and the model sizes of a ``PsnrConfig``.
- An ``OfflineNerfactoModel`` that builds torchmetrics' LPIPS only when its AlexNet weights are
  already on disk: stock Nerfacto downloads them when the model is built, which fails offline.
- ``load_nerfstudio_checkpoint``: nerfstudio checkpoints are pickles that torch >= 2.6 refuses
  with its default ``weights_only=True``.
"""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from glob3r_ns.evaluation.psnr import PsnrConfig

__all__ = [
    "final_checkpoint",
    "load_nerfstudio_checkpoint",
    "lpips_weights_available",
    "nerfacto_trainer_config",
    "quiet_nerfstudio",
    "resolve_device",
    "set_seed",
]


def lpips_weights_available() -> bool:
    """Whether torchvision's AlexNet weights (used by torchmetrics' LPIPS) are already on disk."""
    import torch
    from torchvision.models import AlexNet_Weights

    name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
    return (Path(torch.hub.get_dir()) / "checkpoints" / name).exists()


class _NoLpips:
    """Stands in for torchmetrics' LPIPS while Nerfacto is built (its constructor downloads AlexNet)."""

    def __init__(self, *args, **kwargs) -> None:
        pass

    def __call__(self, *args, **kwargs):
        import torch

        return torch.tensor(float("nan"))


def _offline_nerfacto_classes():
    """Nerfacto model/config classes that never download LPIPS weights (created on first use)."""
    global _OFFLINE_CLASSES
    if _OFFLINE_CLASSES is not None:
        return _OFFLINE_CLASSES
    import torchmetrics.image.lpip as lpip_module
    from nerfstudio.models.nerfacto import NerfactoModel, NerfactoModelConfig

    class OfflineNerfactoModel(NerfactoModel):
        """Nerfacto whose LPIPS exists only when its weights are on disk; metrics as ns-eval."""

        config: OfflineNerfactoModelConfig

        def populate_modules(self) -> None:
            if self.config.use_lpips:
                super().populate_modules()
                return
            original = lpip_module.LearnedPerceptualImagePatchSimilarity
            lpip_module.LearnedPerceptualImagePatchSimilarity = _NoLpips
            try:
                super().populate_modules()
            finally:
                lpip_module.LearnedPerceptualImagePatchSimilarity = original

        def get_image_metrics_and_images(self, outputs, batch):
            metrics, images = super().get_image_metrics_and_images(outputs, batch)
            if not self.config.use_lpips:
                metrics.pop("lpips", None)
            return metrics, images

    @dataclass
    class OfflineNerfactoModelConfig(NerfactoModelConfig):
        """NerfactoModelConfig plus whether to build LPIPS."""

        _target: type = field(default_factory=lambda: OfflineNerfactoModel)
        use_lpips: bool = False
        """Build torchmetrics' LPIPS (needs AlexNet weights on disk)."""

    _OFFLINE_CLASSES = (OfflineNerfactoModel, OfflineNerfactoModelConfig)
    return _OFFLINE_CLASSES


_OFFLINE_CLASSES = None


def resolve_device(device: str) -> str:
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def nerfacto_trainer_config(data_dir: Path, output_dir: Path, config: PsnrConfig):
    """nerfstudio ``TrainerConfig`` of the protocol: ``ns-train nerfacto`` with our overrides.

    Overrides: camera optimiser off; split from the dataset's filename lists; poses used as
    written (orientation / centring / scaling done by ``write_protocol_dataset``); no viewer;
    no evaluation during training; in-process data loading; the model sizes of ``config``.
    """
    from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
    from nerfstudio.configs.base_config import ViewerConfig
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
    from nerfstudio.engine.optimizers import AdamOptimizerConfig
    from nerfstudio.engine.schedulers import ExponentialDecaySchedulerConfig
    from nerfstudio.engine.trainer import TrainerConfig
    from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig

    _, OfflineConfig = _offline_nerfacto_classes()
    device = resolve_device(config.device)
    # The values of nerfstudio 1.1.5's method_configs["nerfacto"], built here rather than imported:
    # importing method_configs loads every installed nerfstudio plugin, and one broken plugin
    # would break the benchmark. Differences are the protocol's overrides listed above.
    model = OfflineConfig(
        eval_num_rays_per_chunk=1 << 15,
        average_init_density=0.01,
        camera_optimizer=CameraOptimizerConfig(mode="off"),
    )
    trainer = TrainerConfig(
        method_name="nerfacto",
        steps_per_eval_batch=500,
        steps_per_save=2000,
        max_num_iterations=30000,
        mixed_precision=True,
        pipeline=VanillaPipelineConfig(model=model),
        optimizers={
            "proposal_networks": {
                "optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=0.0001, max_steps=200000),
            },
            "fields": {
                "optimizer": AdamOptimizerConfig(lr=1e-2, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=0.0001, max_steps=200000),
            },
            "camera_opt": {
                "optimizer": AdamOptimizerConfig(lr=1e-3, eps=1e-15),
                "scheduler": ExponentialDecaySchedulerConfig(lr_final=1e-4, max_steps=5000),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 15),
    )
    model.num_levels = config.num_levels
    model.log2_hashmap_size = config.log2_hashmap_size
    model.max_res = config.max_res
    model.hidden_dim = config.hidden_dim
    model.hidden_dim_color = config.hidden_dim
    model.num_proposal_samples_per_ray = tuple(config.num_proposal_samples_per_ray)
    model.num_nerf_samples_per_ray = config.num_nerf_samples_per_ray
    model.proposal_net_args_list = [
        {**args, "log2_hashmap_size": config.proposal_log2_hashmap_size}
        for args in model.proposal_net_args_list
    ]
    model.eval_num_rays_per_chunk = config.eval_num_rays_per_chunk
    model.use_lpips = config.lpips == "auto" and lpips_weights_available()
    if device == "cpu":
        model.implementation = "torch"
    trainer.pipeline.datamanager = VanillaDataManagerConfig(
        dataparser=NerfstudioDataParserConfig(
            orientation_method="none", center_method="none", auto_scale_poses=False, load_3D_points=False
        ),
        train_num_rays_per_batch=config.num_rays_per_batch,
        eval_num_rays_per_batch=config.num_rays_per_batch,
    )
    trainer.data = Path(data_dir)
    trainer.pipeline.datamanager.data = Path(data_dir)
    trainer.output_dir = Path(output_dir)
    trainer.experiment_name = "nerfacto"
    trainer.timestamp = "protocol"
    trainer.max_num_iterations = config.iterations
    trainer.steps_per_save = config.iterations
    never = config.iterations + 1
    trainer.steps_per_eval_batch = never
    trainer.steps_per_eval_image = never
    trainer.steps_per_eval_all_images = never
    trainer.vis = "tensorboard"  # not the viewer (no server); no eval iterations run (see `never`)
    trainer.viewer.quit_on_train_completion = True
    trainer.machine.device_type = device
    trainer.machine.seed = config.seed
    trainer.mixed_precision = device == "cuda"
    trainer.logging.local_writer.enable = False
    trainer.logging.profiler = "none"
    return trainer


def load_nerfstudio_checkpoint(path: Path, map_location: str = "cpu") -> dict:
    """Load a nerfstudio ``.ckpt`` with torch >= 2.6 (whose default ``weights_only=True`` rejects
    them). Only load checkpoints you made yourself: they are pickles."""
    import torch

    return torch.load(Path(path), map_location=map_location, weights_only=False)


def set_seed(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@contextlib.contextmanager
def quiet_nerfstudio() -> Iterator[None]:
    """Silence nerfstudio's console output (library code does not print)."""
    from nerfstudio.utils.rich_utils import CONSOLE

    previous = CONSOLE.quiet
    CONSOLE.quiet = True
    try:
        yield
    finally:
        CONSOLE.quiet = previous


def final_checkpoint(trainer_config) -> Path | None:
    ckpt_dir = trainer_config.get_checkpoint_dir()
    path = ckpt_dir / f"step-{trainer_config.max_num_iterations - 1:09d}.ckpt"
    return path if path.exists() else None
