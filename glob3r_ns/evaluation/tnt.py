"""The Tanks-and-Temples novel-view benchmark over the scenes a user has downloaded.

Layout: ``ROOT/<Scene>/`` per scene, holding the scene's image sequence (as ACE0 distributes
it) either directly or in one subfolder (``images/``, ``rgb/``, ...). For each scene and each
method this runs the reconstruction, stores its cameras (``<out>/<scene>/<method>/cameras.npz``)
and runs the PSNR protocol (``.../psnr/psnr.json``). Every step that has finished is reused, so
the benchmark resumes scene by scene after an interruption. It ends in a scene x method PSNR
table with the average (``<out>/tnt_psnr.md`` and ``tnt_psnr.json``), like the paper's.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from glob3r_ns.evaluation.compare import (
    MethodFn,
    default_registry,
    load_method_output,
    save_method_output,
)
from glob3r_ns.evaluation.ground_truth import IMAGE_EXTENSIONS
from glob3r_ns.evaluation.psnr import PsnrConfig, posed_images_from_poses, run_psnr
from glob3r_ns.evaluation.report import psnr_scene_table
from glob3r_ns.evaluation.splits import natural_key

__all__ = ["TNT_SCENES", "TntResult", "find_scenes", "run_tnt"]

logger = logging.getLogger(__name__)

# The 19 scenes of the paper's T&T table, in its order.
TNT_SCENES: tuple[str, ...] = (
    "Auditorium",
    "Ballroom",
    "Barn",
    "Caterpillar",
    "Church",
    "Courthouse",
    "Courtroom",
    "Family",
    "Francis",
    "Horse",
    "Ignatius",
    "Lighthouse",
    "Meetingroom",
    "Museum",
    "Palace",
    "Playground",
    "Temple",
    "Train",
    "Truck",
)


def _has_images(folder: Path) -> bool:
    return any(p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS for p in folder.iterdir())


def _scene_images(scene_dir: Path) -> Path | None:
    """The folder of a scene's images: the scene folder itself, a preferred subfolder, or its only
    subfolder with images."""
    if _has_images(scene_dir):
        return scene_dir
    for name in ("images", "rgb", "color", "frames"):
        if (scene_dir / name).is_dir() and _has_images(scene_dir / name):
            return scene_dir / name
    subs = [d for d in sorted(scene_dir.iterdir()) if d.is_dir() and _has_images(d)]
    return subs[0] if len(subs) == 1 else None


def find_scenes(root: Path, scenes: Sequence[str] | None = None) -> dict[str, Path]:
    """Scene name -> image folder for every scene folder under ``root`` that holds images.

    Order: the paper's scene order first (names matched case-insensitively), then the rest
    naturally sorted. ``scenes`` restricts to those names (an unknown name raises).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: Tanks-and-Temples root folder not found")
    found = {}
    for d in root.iterdir():
        if d.is_dir():
            images = _scene_images(d)
            if images is not None:
                found[d.name] = images
    if scenes is not None:
        missing = [s for s in scenes if s not in found]
        if missing:
            raise ValueError(f"{root}: scenes {missing} not found (have: {sorted(found)})")
        found = {s: found[s] for s in scenes}
    if not found:
        raise ValueError(f"{root}: no scene folders with images (expected ROOT/<Scene>/[images/]*.jpg)")
    paper = {s.lower(): k for k, s in enumerate(TNT_SCENES)}
    order = sorted(
        found, key=lambda s: (0, paper[s.lower()], ()) if s.lower() in paper else (1, 0, natural_key(s))
    )
    return {s: found[s] for s in order}


@dataclass(frozen=True)
class TntResult:
    """psnr: scene -> method -> mean test PSNR (None where the method failed); table: Markdown."""

    psnr: dict[str, dict[str, float | None]]
    table: str
    table_path: Path


def run_tnt(
    root: Path,
    output_dir: Path,
    methods: Sequence[str] = ("glob3r", "colmap-incremental", "colmap-global"),
    scenes: Sequence[str] | None = None,
    psnr_config: PsnrConfig | None = None,
    registry: Mapping[str, MethodFn] | None = None,
    progress: Callable[[str], None] | None = None,
) -> TntResult:
    """Reconstruct and score every (scene, method); resumable; writes the PSNR table.

    psnr_config: the protocol's settings (default ``PsnrConfig()``, the paper's).

    A method that fails on a scene is logged, recorded as failed (``failed.txt`` with the
    reason, skipped on re-runs; delete the file to retry) and shown as '-' in the table.
    """
    registry = default_registry() if registry is None else registry
    psnr_config = PsnrConfig() if psnr_config is None else psnr_config
    unknown = [m for m in methods if m not in registry]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {sorted(registry)}")
    output_dir = Path(output_dir)
    found = find_scenes(root, scenes)
    table: dict[str, dict[str, float | None]] = {}
    for scene, image_dir in found.items():
        table[scene] = {}
        for method in methods:
            method_dir = output_dir / scene / method
            failed = method_dir / "failed.txt"
            if failed.exists():
                logger.warning(
                    "%s / %s: failed before (%s); delete %s to retry",
                    scene,
                    method,
                    failed.read_text().strip(),
                    failed,
                )
                table[scene][method] = None
                continue
            try:
                cameras = method_dir / "cameras.npz"
                if cameras.exists():
                    output = load_method_output(cameras)
                else:
                    if progress:
                        progress(f"{scene}: reconstructing with {method}")
                    output = registry[method](image_dir, method_dir / "reconstruction")
                    save_method_output(output, cameras)
                posed = posed_images_from_poses(
                    image_dir, output.names, output.poses, output.params, output.sizes
                )
                if progress:
                    progress(f"{scene}: PSNR protocol for {method}")
                result = run_psnr(posed, method_dir / "psnr", psnr_config, scene=scene, progress=progress)
                table[scene][method] = result.psnr
            except Exception as exc:  # one scene failing must not stop the benchmark
                logger.exception("%s / %s failed", scene, method)
                method_dir.mkdir(parents=True, exist_ok=True)
                failed.write_text(f"{type(exc).__name__}: {exc}\n")
                table[scene][method] = None
        _write_table(output_dir, table, methods)
    text, path = _write_table(output_dir, table, methods)
    return TntResult(psnr=table, table=text, table_path=path)


def _write_table(output_dir: Path, table: dict, methods: Sequence[str]) -> tuple[str, Path]:
    output_dir.mkdir(parents=True, exist_ok=True)
    text = psnr_scene_table(table, methods)
    path = output_dir / "tnt_psnr.md"
    path.write_text("# Tanks and Temples: test-view PSNR (Nerfacto, [4::8] split)\n\n" + text + "\n")
    (output_dir / "tnt_psnr.json").write_text(json.dumps(table, indent=1))
    return text, path
