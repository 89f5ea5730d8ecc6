"""`glob3r-ns reconstruct`: images in, nerfstudio dataset (poses, points, COLMAP model) out.

glob3r-ns reconstruct --images DIR --output OUT [options]
glob3r-ns reconstruct --output OUT        # the embedded synthetic scene, scored against truth
"""

from __future__ import annotations

import logging
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import tyro
from glob3r_ns.scripts.console import CONSOLE as console
from glob3r_ns.scripts.console import make_progress, pose_error_table, stage_time_table

from glob3r_ns.image_io import ImageLoadError
from glob3r_ns.pipeline import PipelineConfig, PipelineResult, ReconstructionError, reconstruct
from glob3r_ns.synthetic import SyntheticConfig

__all__ = ["Reconstruct", "entrypoint", "print_summary", "run_and_report"]


@dataclass
class Reconstruct:
    """Estimate camera poses, intrinsics and sparse points of a folder of images."""

    output: Path = Path("outputs/glob3r")
    """Folder to write transforms.json, sparse_pc.ply and sparse/0 into (created if needed)."""
    images: Path | None = None
    """Folder of input images. Without it, a synthetic scene with known cameras is rendered,
    reconstructed and scored (the embedded default)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Pipeline settings."""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    """The embedded synthetic scene (used only without --images)."""
    verbose: bool = False
    """Log every stage's details."""

    def main(self) -> int:
        logging.basicConfig(level=logging.DEBUG if self.verbose else logging.WARNING, format="%(message)s")
        if self.images is None:
            return self._demo()
        return 0 if run_and_report(self.images, self.output, self.pipeline) is not None else 1

    def _demo(self) -> int:
        from glob3r_ns.evaluation.ground_truth import load_ground_truth
        from glob3r_ns.evaluation.metrics import pose_metrics
        from glob3r_ns.synthetic import render_scene, write_scene

        console.print(
            "[bold]No --images given: rendering the embedded synthetic scene[/bold] "
            f"({self.synthetic.num_images} images, {self.synthetic.width}x{self.synthetic.height}, "
            f"trajectory {self.synthetic.trajectory})"
        )
        with tempfile.TemporaryDirectory(prefix="glob3r_synthetic_") as tmp:
            image_dir = write_scene(render_scene(self.synthetic), Path(tmp))  # returns tmp/images
            result = run_and_report(image_dir, self.output, self.pipeline)
            if result is None:
                return 1
            gt = load_ground_truth(Path(tmp) / "transforms.json")
        rec = result.reconstruction
        m = pose_metrics(
            rec.names,
            rec.poses,
            gt,
            focal_pred=rec.cameras.params[rec.camera_of_image, 0] / result.images.scales,
        )
        console.print(pose_error_table(m))
        return 0


def run_and_report(images: Path, output: Path | None, config: PipelineConfig) -> PipelineResult | None:
    """Run the pipeline with progress bars and print the summary; None (message printed) on a
    user-facing error."""
    t0 = time.perf_counter()
    try:
        with make_progress() as progress:
            result = reconstruct(images, output, config, progress)
    except (ImageLoadError, ReconstructionError) as err:
        console.print(f"[bold red]error:[/bold red] {err}")
        return None
    print_summary(result, time.perf_counter() - t0)
    return result


def print_summary(result: PipelineResult, total_s: float) -> None:
    """Images registered, reprojection error, time per stage, where the outputs are."""
    rec = result.reconstruction
    console.print(
        f"[bold green]Registered {rec.num_registered} of {len(rec.names)} images[/bold green]; "
        f"{rec.points.shape[0]} points, {rec.tracks.num_observations} observations, "
        f"mean reprojection error {result.mean_reprojection_error:.3f} px (working resolution); "
        f"windows: {result.plan.mode} ({len(result.plan.windows)})"
    )
    if result.dropped_images:
        console.print(f"[yellow]Not registered:[/yellow] {', '.join(result.dropped_images)}")
    for warning in result.warnings:
        console.print(f"[yellow]Warning:[/yellow] {warning}")
    console.print(stage_time_table(result.timings, total_s))
    console.print(f"peak memory {result.peak_memory_mb:.0f} MB")
    if result.export is not None:
        out = result.export.output_dir
        console.print(f"Outputs in [bold]{out}[/bold]: transforms.json, sparse_pc.ply, sparse/0")
        console.print(f"Next: [bold]ns-train nerfacto --data {out}[/bold]")


def entrypoint() -> None:
    """Console script `glob3r-ns`."""
    tyro.extras.set_accent_color("bright_yellow")
    cmd = tyro.extras.subcommand_cli_from_dict({"reconstruct": Reconstruct}, prog="glob3r-ns")
    sys.exit(cmd.main())


if __name__ == "__main__":
    entrypoint()
