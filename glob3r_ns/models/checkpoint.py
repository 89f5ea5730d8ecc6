"""Finding and loading checkpoints with strict key matching and actionable errors.

Nothing here downloads unless asked: ``resolve_checkpoint`` tries a local path first, then the
local Hugging Face cache, and only then (``allow_download=True``) the network through
``huggingface_hub``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

if TYPE_CHECKING:  # the model modules import nothing from here; avoid a cycle at run time
    from glob3r_ns.models.matching_head import MatchingHead
    from glob3r_ns.models.pi3x import Pi3X

__all__ = [
    "PI3X_CONSTANT_BUFFERS",
    "PI3X_FILENAME",
    "PI3X_OPTIONAL_PREFIXES",
    "PI3X_REPO",
    "CheckpointError",
    "KeyReport",
    "compare_state_dict",
    "load_matching_head",
    "load_pi3x",
    "load_strict",
    "read_state_dict",
    "resolve_checkpoint",
    "save_matching_head",
]

logger = logging.getLogger(__name__)

PI3X_REPO = "yyfz233/Pi3X"
PI3X_FILENAME = "model.safetensors"
# Conditioning branches of the official Pi3X (depth / ray / pose injection). The model is used
# without conditions, so these entries are skipped by name (and only these).
PI3X_OPTIONAL_PREFIXES = ("depth_encoder.", "depth_emb", "ray_embed.", "pose_inject_blk.")
# Buffers that are constants of the architecture: absent from a checkpoint they keep their value.
PI3X_CONSTANT_BUFFERS = ("image_mean", "image_std")


class CheckpointError(RuntimeError):
    """A checkpoint is missing or does not fit the model."""


@dataclass(frozen=True)
class KeyReport:
    """Differences between a model's state dict and a checkpoint (sorted key names)."""

    missing: list[str]
    unexpected: list[str]
    wrong_shape: list[tuple[str, tuple[int, ...], tuple[int, ...]]]  # (key, model shape, file shape)
    skipped: list[str]

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.wrong_shape)

    def describe(self, limit: int = 5) -> str:
        parts = []
        if self.missing:
            parts.append(f"{len(self.missing)} missing (first: {', '.join(self.missing[:limit])})")
        if self.unexpected:
            parts.append(f"{len(self.unexpected)} unexpected (first: {', '.join(self.unexpected[:limit])})")
        if self.wrong_shape:
            s = ", ".join(f"{k} model {list(a)} vs file {list(b)}" for k, a, b in self.wrong_shape[:limit])
            parts.append(f"{len(self.wrong_shape)} with wrong shape (first: {s})")
        return "; ".join(parts) if parts else "all keys match"


def resolve_checkpoint(
    source: str | Path, filename: str = PI3X_FILENAME, allow_download: bool = False
) -> Path:
    """Local file for ``source``: a file, a folder holding ``filename``, or a Hugging Face repo id.

    Raises ``CheckpointError`` naming what was tried and how to fix it.
    """
    path = Path(source).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        if (path / filename).is_file():
            return path / filename
        raise CheckpointError(f"folder {path} has no {filename}; pass the checkpoint file itself")
    text = str(source)
    looks_like_repo = text.count("/") == 1 and not text.startswith((".", "/", "~")) and not path.suffix
    url = f"https://huggingface.co/{text}/resolve/main/{filename}" if looks_like_repo else None
    if not looks_like_repo:
        raise CheckpointError(
            f"checkpoint {path} does not exist; pass the path of a downloaded checkpoint file"
        )
    try:
        from huggingface_hub import hf_hub_download
    except ImportError as err:  # pragma: no cover - huggingface_hub is a dependency
        raise CheckpointError(
            f"{text} is not a local file and huggingface_hub is not installed; download {url} and pass its path"
        ) from err
    try:
        return Path(hf_hub_download(repo_id=text, filename=filename, local_files_only=True))
    except Exception as cache_err:
        if not allow_download:
            raise CheckpointError(
                f"{text}/{filename} is not a local file nor in the Hugging Face cache, and downloading is off "
                f"({type(cache_err).__name__}). Download {url} and pass its path, or allow downloading."
            ) from cache_err
    try:
        return Path(hf_hub_download(repo_id=text, filename=filename))
    except Exception as err:
        raise CheckpointError(
            f"could not download {text}/{filename} ({type(err).__name__}: {err}). On a machine with network, "
            f"download {url} and pass the local path."
        ) from err


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Tensors of a ``.safetensors`` file or a torch ``.pt/.pth`` file (CPU)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path), device="cpu")
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        obj = obj["model"]
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path} does not hold a state dict")
    return obj


def compare_state_dict(
    model: nn.Module,
    state: dict[str, Tensor],
    optional_prefixes: tuple[str, ...] = (),
    constant_buffers: tuple[str, ...] = (),
) -> KeyReport:
    """Compare names and shapes of ``state`` with ``model.state_dict()`` (works on the meta device)."""
    own = model.state_dict()
    skipped = sorted(k for k in state if k not in own and k.startswith(optional_prefixes))
    missing = sorted(k for k in own if k not in state and k not in constant_buffers)
    unexpected = sorted(k for k in state if k not in own and not k.startswith(optional_prefixes))
    wrong = sorted(
        (k, tuple(own[k].shape), tuple(state[k].shape))
        for k in own
        if k in state and tuple(own[k].shape) != tuple(state[k].shape)
    )
    return KeyReport(missing, unexpected, wrong, skipped)


def load_strict(
    model: nn.Module,
    state: dict[str, Tensor],
    source: str = "checkpoint",
    optional_prefixes: tuple[str, ...] = (),
    constant_buffers: tuple[str, ...] = (),
) -> KeyReport:
    """Load ``state`` into ``model`` after checking every name and shape; raise on any mismatch.

    Only keys starting with ``optional_prefixes`` may be extra and only ``constant_buffers`` may
    be absent. Models on the meta device get the checkpoint tensors assigned.
    """
    report = compare_state_dict(model, state, optional_prefixes, constant_buffers)
    if not report.ok:
        raise CheckpointError(f"{source} does not fit {type(model).__name__}: {report.describe()}")
    if report.skipped:
        logger.info("%s: skipped %d optional entries (%s...)", source, len(report.skipped), report.skipped[0])
    keep = {k: v for k, v in state.items() if k not in set(report.skipped)}
    on_meta = any(p.is_meta for p in model.parameters())
    missing_consts = [k for k in constant_buffers if k not in keep]
    own = model.state_dict()
    for k in missing_consts:
        if k in own:
            keep[k] = own[k]
    model.load_state_dict(keep, strict=True, assign=on_meta)
    return report


def load_pi3x(source: str | Path, device: str | torch.device = "cpu", allow_download: bool = False) -> Pi3X:
    """The full-size Pi3X with the official weights from ``source`` (file, folder or HF repo id).

    The model is built on the meta device and the checkpoint tensors are assigned, so no second
    copy of the weights is made. Raises ``CheckpointError`` on a missing file or wrong keys.
    """
    from glob3r_ns.models.pi3x import IMAGENET_MEAN, IMAGENET_STD, Pi3X

    path = resolve_checkpoint(source, PI3X_FILENAME, allow_download)
    state = dict(read_state_dict(path))
    # Architecture constants; filled in when a checkpoint does not store them.
    state.setdefault("image_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
    state.setdefault("image_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
    with torch.device("meta"):
        model = Pi3X()
    load_strict(model, state, str(path), PI3X_OPTIONAL_PREFIXES, PI3X_CONSTANT_BUFFERS)
    if any(b.is_meta for b in model.buffers()):
        raise CheckpointError(f"{path}: some buffers were not initialised")
    return model.to(device).eval()


def save_matching_head(head: MatchingHead, path: str | Path) -> Path:
    """Write ``{"model": state_dict, "head_config": dict}`` (what ``load_matching_head`` reads)."""
    from dataclasses import asdict

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": head.state_dict(), "head_config": asdict(head.config)}, path)
    return path


def load_matching_head(path: str | Path, device: str | torch.device = "cpu") -> MatchingHead:
    """A ``MatchingHead`` from a checkpoint written by the trainer or ``save_matching_head``."""
    from glob3r_ns.models.matching_head import MatchingHead, MatchingHeadConfig

    path = Path(path).expanduser()
    if not path.is_file():
        raise CheckpointError(
            f"matching-head checkpoint {path} does not exist; train one with scripts/train_matching_head.py "
            "or use the Pi3X priors + classical tracks mode, which needs only the Pi3X checkpoint"
        )
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(obj, dict) or "model" not in obj or "head_config" not in obj:
        raise CheckpointError(f"{path} is not a matching-head checkpoint (needs 'model' and 'head_config')")
    config = MatchingHeadConfig(
        **{k: tuple(v) if isinstance(v, list) else v for k, v in obj["head_config"].items()}
    )
    head = MatchingHead(config)
    load_strict(head, obj["model"], str(path))
    return head.to(device).eval()
