"""Train the Glob3R matching head on a frozen Pi3X backbone.

    python -m glob3r_ns.scripts.train_matching_head --sequences DATA/seq1 DATA/seq2 \
        --pi3x-checkpoint model.safetensors --output runs/coarse --train.stage coarse
    python -m glob3r_ns.scripts.train_matching_head ... --output runs/refine --init runs/coarse/last.pt \
        --train.stage refine --train.lr 5e-5 --max-frames 24

Each sequence folder holds images/, depths/ (.npy z-depth, 0 invalid) and cameras.npz (K,
cam_from_world), see ``glob3r_ns.training.dataset``. Checkpoints go to OUTPUT/last.pt (resumed
when present); OUTPUT/head.pt is the head alone, what the frontend's --matching-checkpoint reads.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import torch
import tyro
from rich.console import Console

from glob3r_ns.models.checkpoint import CheckpointError, load_matching_head, load_pi3x, save_matching_head
from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig
from glob3r_ns.training.dataset import WindowDataset, folder_source
from glob3r_ns.training.trainer import TrainConfig, train_matching_head

__all__ = ["TrainMatchingHead", "entrypoint"]

console = Console()


@dataclass
class TrainMatchingHead:
    """Train the matching head on sequences with depth and poses."""

    sequences: list[Path]
    """Sequence folders (images/, depths/, cameras.npz)."""
    output: Path = Path("runs/matching_head")
    """Folder for checkpoints (last.pt to resume, head.pt for the frontend)."""
    pi3x_checkpoint: str = "yyfz233/Pi3X"
    """Pi3X weights: file, folder or Hugging Face repo id."""
    allow_download: bool = False
    """Download the Pi3X checkpoint when it is not local."""
    init: Path | None = None
    """Start from this matching-head checkpoint (e.g. the coarse stage for the refine stage)."""
    windows: int = 100_000
    """Windows in one pass over the data (the sampler draws them at random)."""
    min_frames: int = 2
    """Fewest frames per window."""
    max_frames: int = 48
    """Most frames per window (paper: 48 coarse, 24 refine)."""
    pixel_limit: int = 255_000
    """Pixel budget of the resized frames."""
    augment: bool = True
    """Colour jitter, random grayscale and Gaussian blur of the input frames."""
    device: str = "cuda" if torch.cuda.is_available() else "cpu"
    """Torch device."""
    train: TrainConfig = field(default_factory=TrainConfig)
    """Optimisation settings."""

    def main(self) -> int:
        logging.basicConfig(level=logging.INFO)
        try:
            backbone = load_pi3x(self.pi3x_checkpoint, self.device, self.allow_download)
            head = (
                load_matching_head(self.init, self.device)
                if self.init
                else MatchingHead(MatchingHeadConfig())
            )
            sources = [folder_source(p) for p in self.sequences]
        except (CheckpointError, FileNotFoundError, ValueError) as err:
            console.print(f"[red]error:[/red] {err}")
            return 1
        data = WindowDataset(
            sources, self.windows, self.min_frames, self.max_frames, pixel_limit=self.pixel_limit
        )

        def progress(step: int, loss: float) -> None:
            if step % 50 == 0 or step == self.train.steps:
                console.print(f"step {step}/{self.train.steps}  loss {loss:.4f}")

        result = train_matching_head(backbone, head, data, self.train, self.output, self.device, progress)
        path = save_matching_head(head, self.output / "head.pt")
        console.print(f"done: {len(result.losses)} steps; head written to {path}")
        return 0


def entrypoint() -> None:
    """Command-line entry point."""
    raise SystemExit(tyro.cli(TrainMatchingHead).main())


if __name__ == "__main__":
    entrypoint()
