"""`glob3r-eval`: pose benchmarks, the novel-view PSNR protocol, comparisons with COLMAP.

glob3r-eval poses   --prediction OUT/transforms.json --ground-truth GT   # pose metrics
glob3r-eval psnr    --data OUT [OUT2 ...] --output-dir EVAL                # Nerfacto PSNR per scene
glob3r-eval compare --images DIR --ground-truth GT --output-dir CMP       # ours vs COLMAP, report
glob3r-eval tnt     --root TNT --output-dir EVAL                          # the T&T table
"""

from __future__ import annotations

import json
import logging
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import tyro
from rich.console import Console

from glob3r_ns.evaluation.psnr import PsnrConfig

__all__ = ["CompareCommand", "PosesCommand", "PsnrCommand", "TntCommand", "entrypoint"]

console = Console()

Method = Literal["glob3r", "colmap-incremental", "colmap-global"]


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING, format="%(levelname)s %(message)s"
    )


def _set_threads(num_threads: int | None) -> None:
    """Torch CPU threads; on a shared or small machine 1 is often much faster than oversubscribing."""
    if num_threads is not None:
        import torch

        torch.set_num_threads(num_threads)


def _quiet_colmap() -> None:
    """COLMAP's glog lines are noise in a benchmark table; keep warnings and errors."""
    try:
        import pycolmap

        pycolmap.logging.minloglevel = 1
    except (ImportError, AttributeError):
        pass


@dataclass
class PosesCommand:
    """Score a reconstruction's poses against ground truth (RRA/RTA, AUC, ATE, focal error)."""

    prediction: Path
    """The method's output: transforms.json (or its folder) or a COLMAP model folder."""
    ground_truth: Path
    """transforms.json, TUM groundtruth.txt, KITTI poses .txt or a COLMAP model."""
    gt_image_names: Path | None = None
    """For TUM / KITTI ground truth: a folder whose image names the poses belong to (TUM: names
    are timestamps; KITTI: one image per pose line, in order)."""
    json_out: Path | None = None
    """Also write the metrics to this JSON file."""
    verbose: bool = False
    """Log details."""

    def main(self) -> int:
        from glob3r_ns.evaluation.ground_truth import load_ground_truth
        from glob3r_ns.evaluation.metrics import pose_metrics
        from glob3r_ns.evaluation.splits import sort_names

        _setup_logging(self.verbose)
        names = None
        if self.gt_image_names is not None:
            from glob3r_ns.evaluation.colmap_baseline import list_images

            names = sort_names(list_images(self.gt_image_names))
        if not self.prediction.exists():
            _error(
                f"--prediction {self.prediction}: prediction not found (pass the method's transforms.json, its folder or a COLMAP model)"
            )
            return 1
        if not self.ground_truth.exists():
            _error(f"--ground-truth {self.ground_truth}: ground truth not found")
            return 1
        try:
            gt = load_ground_truth(self.ground_truth, image_names=names)
            pred = load_ground_truth(self.prediction)  # the same readers parse a method's output
        except json.JSONDecodeError as err:
            _error(f"{_json_file(err, self.prediction, self.ground_truth)}")
            return 1
        except (ValueError, FileNotFoundError) as err:
            _error(str(err))
            return 1
        matched = {Path(n).name for n in pred.names} & set(gt.names)
        if not matched:
            _error(
                f"no image name of --prediction {self.prediction} ({len(pred.names)} images, e.g. "
                f"{Path(pred.names[0]).name if pred.names else '-'}) matches one of --ground-truth "
                f"{self.ground_truth} ({len(gt.names)} images, e.g. {gt.names[0] if gt.names else '-'}); "
                "poses are matched by file name: score the prediction against the ground truth of the same images"
            )
            return 1
        focal = None
        if pred.cameras is not None and gt.cameras is not None:
            row = pred.index()
            focal_pred = pred.focals.copy()
            for name, r in gt.index().items():
                if name in row:  # rescale to the ground truth's image width
                    focal_pred[row[name]] *= gt.cameras.sizes[r, 0] / pred.cameras.sizes[row[name], 0]
            focal = focal_pred
        m = pose_metrics(pred.names, pred.poses, gt, focal_pred=focal)
        rows = [(k, v) for k, v in m.to_dict().items()]
        _print_table("| metric | value |\n|---|---|\n" + "\n".join(f"| {k} | {_num(v)} |" for k, v in rows))
        if self.json_out is not None:
            self.json_out.parent.mkdir(parents=True, exist_ok=True)
            self.json_out.write_text(json.dumps({k: _json_num(v) for k, v in rows}, indent=1))
        return 0


def _error(message: str) -> None:
    """One ``error:`` line on stderr."""
    sys.stderr.write(f"error: {message}\n")


def _json_file(err: json.JSONDecodeError, *candidates: Path) -> str:
    """A message naming the JSON file ``err`` came from (``candidates``: what the user passed)."""
    for c in candidates:
        f = c / "transforms.json" if c.is_dir() else c
        if f.suffix.lower() == ".json" and f.is_file():
            try:
                json.loads(f.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                return (
                    f"{f} is not valid JSON ({err.msg} at line {err.lineno}, column {err.colno}); the file "
                    "may be truncated: rerun the command that wrote it"
                )
            except (OSError, UnicodeDecodeError):
                continue
    return f"invalid JSON ({err}); check the files passed"


def _print_table(markdown: str) -> None:
    """Print a Markdown table as text: readable in a terminal, pasteable, never squeezed."""
    console.print(markdown, markup=False, highlight=False, soft_wrap=True)


def _images_scene_name(images: Path) -> str:
    """Name of the scene an image folder belongs to (the parent of images/, rgb/, ...)."""
    images = Path(images).resolve()
    return images.parent.name if images.name in ("images", "rgb", "color", "frames") else images.name


def _num(v) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.4f}"
    return str(v)


def _json_num(v):
    return None if isinstance(v, float) and math.isnan(v) else v


@dataclass
class PsnrCommand:
    """Train Nerfacto on each dataset's training views and report test-view PSNR ([4::8] split)."""

    data: tuple[Path, ...]
    """One or more method outputs: transforms.json (or its folder) or COLMAP model folders."""
    output_dir: Path = Path("outputs/glob3r_eval/psnr")
    """Writes <output-dir>/<scene>/psnr.json per scene and psnr_table.md over scenes."""
    images: Path | None = None
    """Folder of all the scene's images (registered or not) when only one dataset is given.
    Default: the folder of the dataset's images (images/ of an ns-process-data output)."""
    protocol: PsnrConfig = field(default_factory=PsnrConfig)
    """The protocol's settings."""
    tiny: bool = False
    """Start from the few-minute CPU setting (PsnrConfig.tiny()) instead of the paper's; --protocol.*
    values given explicitly (differing from the paper's defaults) still apply."""
    num_threads: int | None = None
    """Torch CPU threads for Nerfacto (default: torch's choice; 1 avoids oversubscribing a busy CPU)."""
    verbose: bool = False
    """Log details."""

    def main(self) -> int:
        from glob3r_ns.evaluation.psnr import load_posed_images, run_psnr

        _setup_logging(self.verbose)
        _set_threads(self.num_threads)
        if self.images is not None and len(self.data) != 1:
            console.print("[red]--images can only be given with a single --data[/red]")
            return 2
        config = _with_tiny_defaults(self.protocol) if self.tiny else self.protocol
        lines = [
            "| scene | PSNR | SSIM | LPIPS | test registered | train registered |",
            "|---|---|---|---|---|---|",
        ]
        psnrs = []
        for data in self.data:
            posed = load_posed_images(data, self.images)
            scene = _scene_name(data)
            result = run_psnr(posed, self.output_dir / scene, config, scene=scene, progress=console.log)
            psnrs.append(result.psnr)
            lines.append(
                f"| {scene} | {result.psnr:.2f} | {result.ssim:.3f} | "
                f"{'-' if result.lpips is None else f'{result.lpips:.3f}'} | "
                f"{result.num_test_registered}/{result.num_test} | {result.num_train_registered}/{result.num_train} |"
            )
        if len(psnrs) > 1:
            lines.append(f"| Avg. | {sum(psnrs) / len(psnrs):.2f} | | | | |")
        text = "\n".join(lines)
        self.output_dir.mkdir(parents=True, exist_ok=True)
        (self.output_dir / "psnr_table.md").write_text(text + "\n")
        _print_table(text)
        return 0


def _with_tiny_defaults(config: PsnrConfig) -> PsnrConfig:
    """PsnrConfig.tiny() overridden by every field of ``config`` that differs from the paper default."""
    import dataclasses

    paper, tiny = PsnrConfig(), PsnrConfig.tiny()
    changed = {
        f.name: getattr(config, f.name)
        for f in dataclasses.fields(PsnrConfig)
        if getattr(config, f.name) != getattr(paper, f.name)
    }
    return dataclasses.replace(tiny, **changed)


def _scene_name(data: Path) -> str:
    data = Path(data).resolve()
    if data.is_file():
        data = data.parent
    while data.name in ("0", "sparse") and data.parent != data:
        data = data.parent
    return data.name


@dataclass
class CompareCommand:
    """Run ours and the COLMAP anchors on the same images; one table and a report."""

    images: Path
    """Folder of input images."""
    output_dir: Path = Path("outputs/glob3r_eval/compare")
    """Each method's outputs go to <output-dir>/<method>/; report.md and plots to <output-dir>/."""
    ground_truth: Path | None = None
    """transforms.json / TUM / KITTI / COLMAP model to score poses against (optional)."""
    methods: tuple[Method, ...] = ("glob3r", "colmap-incremental", "colmap-global")
    """Methods to run, in table order."""
    reference: Method = "colmap-incremental"
    """Method whose wall time the time ratios are relative to."""
    psnr: bool = False
    """Also run the PSNR protocol per method (Nerfacto training: slow on CPU)."""
    protocol: PsnrConfig = field(default_factory=PsnrConfig)
    """PSNR protocol settings (with --psnr)."""
    num_threads: int | None = None
    """Torch CPU threads for Nerfacto (default: torch's choice; 1 avoids oversubscribing a busy CPU)."""
    verbose: bool = False
    """Log details."""

    def main(self) -> int:
        from glob3r_ns.evaluation.compare import compare_methods
        from glob3r_ns.evaluation.ground_truth import load_ground_truth
        from glob3r_ns.evaluation.report import pose_table, write_report

        _setup_logging(self.verbose)
        _set_threads(self.num_threads)
        _quiet_colmap()
        gt = None
        if self.ground_truth is not None:
            from glob3r_ns.evaluation.colmap_baseline import list_images

            gt = load_ground_truth(self.ground_truth, image_names=list_images(self.images))
        results = compare_methods(
            self.images,
            self.output_dir,
            gt,
            self.methods,
            psnr_config=self.protocol if self.psnr else None,
            progress=console.log,
        )
        if not results:
            _error("every method failed; see the log above")
            return 1
        reference = self.reference if any(r.output.method == self.reference for r in results) else None
        _print_table(pose_table(results, reference))
        path = write_report(self.output_dir, _images_scene_name(self.images), results, gt, reference)
        console.print(f"report: {path}")
        failed = [m for m in self.methods if not any(r.output.method == m for r in results)]
        if failed:
            _error(f"{', '.join(failed)} failed (left out of the table; see the log above)")
            return 1
        return 0


@dataclass
class TntCommand:
    """The Tanks-and-Temples PSNR benchmark over ROOT/<Scene>/ image sequences (resumable)."""

    root: Path
    """Folder with one subfolder of images per scene (as ACE0 distributes them)."""
    output_dir: Path = Path("outputs/glob3r_eval/tnt")
    """Per scene and method results, and tnt_psnr.md / tnt_psnr.json."""
    methods: tuple[Method, ...] = ("glob3r", "colmap-incremental", "colmap-global")
    """Methods to run (table columns)."""
    scenes: tuple[str, ...] | None = None
    """Only these scene folders (default: all found)."""
    protocol: PsnrConfig = field(default_factory=PsnrConfig)
    """PSNR protocol settings."""
    num_threads: int | None = None
    """Torch CPU threads for Nerfacto (default: torch's choice; 1 avoids oversubscribing a busy CPU)."""
    verbose: bool = False
    """Log details."""

    def main(self) -> int:
        from glob3r_ns.evaluation.tnt import run_tnt

        _setup_logging(self.verbose)
        _set_threads(self.num_threads)
        _quiet_colmap()
        result = run_tnt(
            self.root, self.output_dir, self.methods, self.scenes, self.protocol, progress=console.log
        )
        _print_table(result.table)
        console.print(f"table: {result.table_path}")
        return 0


def entrypoint() -> None:
    """Console script `glob3r-eval`."""
    tyro.extras.set_accent_color("bright_yellow")
    cmd = tyro.extras.subcommand_cli_from_dict(
        {"poses": PosesCommand, "psnr": PsnrCommand, "compare": CompareCommand, "tnt": TntCommand},
        prog="glob3r-eval",
    )
    try:
        sys.exit(cmd.main())
    except KeyboardInterrupt:
        sys.stderr.write("\ninterrupted\n")
        sys.exit(130)


if __name__ == "__main__":
    entrypoint()
