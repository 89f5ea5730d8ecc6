"""`glob3r-ns reconstruct`: images in, nerfstudio dataset (poses, points, COLMAP model) out.

glob3r-ns reconstruct --images DIR --output OUT [options]
glob3r-ns reconstruct --output OUT        # the embedded synthetic scene, scored against truth
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Literal

import tyro
from glob3r_ns.scripts.cli import (
    EXIT_ERROR,
    EXIT_LOW_REGISTRATION,
    EXIT_OK,
    demo_status,
    error,
    reconstruct_entrypoint,
)
from glob3r_ns.scripts.console import CONSOLE as console
from glob3r_ns.scripts.console import (
    camera_summary,
    global_frames_note,
    make_progress,
    pose_error_table,
    stage_time_table,
)

from glob3r_ns.image_io import ImageLoadError
from glob3r_ns.output_dir import OutputDirError, OutputSession, check_output_dir
from glob3r_ns.pipeline import PipelineConfig, PipelineResult, ReconstructionError, reconstruct
from glob3r_ns.synthetic import SyntheticConfig

__all__ = [
    "RECONSTRUCT_OUTPUTS",
    "Reconstruct",
    "cli_main",
    "entrypoint",
    "print_summary",
    "run_and_report",
]

RECONSTRUCT_OUTPUTS = (
    "transforms.json",
    "sparse_pc.ply",
    "dense_pc.ply",
    "sparse/0",
    "images",
    "depth",
    "confidence",
    "depth_npy",
    "undistorted",
)
"""What ``glob3r-ns reconstruct`` writes into --output (relative paths)."""
_STALE_OUTPUTS = tuple(f"{d}_{2**k}" for d in ("images", "depths") for k in range(1, 8))
"""Downscales an ns-process-data glob3r run may have left in the same folder: ours are removed
(they would not match the new images/), anybody else's are kept."""


@dataclass
class Reconstruct:
    """Estimate camera poses, intrinsics and sparse points of a folder of images."""

    output: Path = Path("outputs/glob3r")
    """Folder to write transforms.json, sparse_pc.ply, sparse/0 and images/ into (created if
    needed; only files an earlier glob3r run wrote are replaced)."""
    images: Path | None = None
    """Folder of input images. Without it, a synthetic scene with known cameras is rendered,
    reconstructed and scored (the embedded default)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """Pipeline settings."""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    """The embedded synthetic scene (used only without --images)."""
    depth: bool = True
    """Dense depth (multi-view stereo or the frontend's aligned depth): depth/, confidence/,
    depth_npy/, dense_pc.ply; --no-depth skips it (and --pipeline.no-depth)."""
    min_registered_fraction: float = 0.5
    """Exit with status 3 (outputs still written) when fewer than this fraction of the images
    are registered."""
    rotation_only: bool = False
    """When the camera only rotated (detected and warned about in any case), write a
    rotation-only result: every camera at the same centre, points on the unit sphere, focal
    length from the homographies; never a made-up baseline."""
    verbose: bool = False
    """Log every stage's details."""
    executor: Literal["local", "ray"] | None = None
    """Where the per-window frontend jobs and the per-frame dense depth run: local (this
    process) or ray (Ray tasks; pip install glob3r-ns[ray]). Same as --pipeline.executor."""
    ray_address: str | None = None
    """With --executor ray: 'auto' for the cluster of `ray start --head`, or ray://HOST:10001;
    without it a local Ray runtime is started for the run. Same as --pipeline.ray-address."""
    resume: bool = False
    """Keep each finished window's frontend output in <output>/.glob3r_cache and reuse it, so a
    killed run started again with the same command resumes after its last finished window
    (entries of changed images or options are not used). Same as --pipeline.cache-dir."""

    def main(self) -> int:
        logging.basicConfig(level=logging.DEBUG if self.verbose else logging.WARNING, format="%(message)s")
        if not self.depth:
            self.pipeline = dataclasses.replace(self.pipeline, depth=False)
        if self.executor is not None:
            self.pipeline = dataclasses.replace(self.pipeline, executor=self.executor)
        if self.ray_address is not None:
            self.pipeline = dataclasses.replace(self.pipeline, ray_address=self.ray_address)
        if self.images is None:
            return self._demo()
        config = self.pipeline
        if self.resume and config.cache_dir is None:
            config = replace(config, cache_dir=self.output / ".glob3r_cache")
        result = run_and_report(
            self.images, self.output, config, self.min_registered_fraction, self.rotation_only
        )
        if result is None:
            return EXIT_ERROR
        return EXIT_OK if _enough_registered(result, self.min_registered_fraction) else EXIT_LOW_REGISTRATION

    def _demo(self) -> int:
        from glob3r_ns.evaluation.ground_truth import load_ground_truth
        from glob3r_ns.evaluation.metrics import pose_metrics
        from glob3r_ns.synthetic import render_scene, write_scene

        console.print(
            "[bold]No --images given: rendering the embedded synthetic scene[/bold] "
            f"({self.synthetic.num_images} images, {self.synthetic.width}x{self.synthetic.height}, "
            f"trajectory {self.synthetic.trajectory})"
        )
        try:
            check_output_dir(self.output, "--output")
        except OutputDirError as err:
            error(str(err))
            return EXIT_ERROR
        with tempfile.TemporaryDirectory(prefix="glob3r_synthetic_") as tmp:
            image_dir = write_scene(render_scene(self.synthetic), Path(tmp))  # returns tmp/images
            result = run_and_report(
                image_dir, self.output, self.pipeline, self.min_registered_fraction, self.rotation_only
            )
            if result is None:
                return EXIT_ERROR
            gt = load_ground_truth(Path(tmp) / "transforms.json")
        rec = result.reconstruction
        m = pose_metrics(
            rec.names,
            rec.poses,
            gt,
            focal_pred=rec.cameras.params[rec.camera_of_image, 0] / result.images.scales,
        )
        console.print(pose_error_table(m))
        return demo_status(m, "glob3r-ns reconstruct")


def _enough_registered(result: PipelineResult, fraction: float) -> bool:
    rec = result.reconstruction
    return rec.num_registered >= fraction * len(rec.names)


def run_and_report(
    images: Path,
    output: Path | None,
    config: PipelineConfig,
    min_registered_fraction: float = 0.5,
    rotation_only: bool = False,
) -> PipelineResult | None:
    """Check, reconstruct, export through ``OutputSession`` (lock, staging, manifest) and print
    the summary; None (message printed on stderr) on a user-facing error."""
    from glob3r_ns.executor import ExecutorUnavailable, TaskError
    from glob3r_ns.export import export_reconstruction
    from glob3r_ns.image_io import check_no_duplicates, find_images
    from glob3r_ns.rotation_only import PureRotationError, handle_pure_rotation

    t0 = time.perf_counter()
    images = Path(images)
    try:
        if not find_images(images):
            raise ImageLoadError(
                f"--images {images} holds no images; pass the folder that contains the images"
            )
        check_no_duplicates(find_images(images), images)
        session = None
        if output is not None:
            inputs = [("--images", images)]
            check_output_dir(output, "--output", inputs, replaced=RECONSTRUCT_OUTPUTS)
            session = OutputSession(output, "--output", RECONSTRUCT_OUTPUTS, stale=_STALE_OUTPUTS)
        with session if session is not None else contextlib.nullcontext():
            with make_progress() as progress:
                result = reconstruct(images, None, config, progress)
            result = handle_pure_rotation(result, rotation_only, "--rotation-only", console)
            if session is not None:
                t_export = time.perf_counter()
                export = export_reconstruction(
                    result.reconstruction, result.images, session.staging, depth=result.reconstruction.dense
                )
                session.commit()
                export = _moved(export, session.staging, Path(output))
                timings = {**result.timings, "export": time.perf_counter() - t_export}
                result = dataclasses.replace(result, export=export, timings=timings)
    except (
        ImageLoadError,
        ReconstructionError,
        OutputDirError,
        PureRotationError,
        TaskError,
        ExecutorUnavailable,
    ) as err:
        error(str(err))
        return None
    print_summary(result, time.perf_counter() - t0, min_registered_fraction)
    return result


def _moved(export, staging: Path, output: Path):
    """The ExportResult with its paths in ``output`` instead of the staging folder."""

    moved = {
        f.name: output / Path(value).relative_to(staging)
        for f in dataclasses.fields(export)
        if isinstance(value := getattr(export, f.name), Path) and Path(value).is_relative_to(staging)
    }
    return dataclasses.replace(export, **moved)


def print_summary(result: PipelineResult, total_s: float, min_registered_fraction: float = 0.5) -> None:
    """Images registered, reprojection error, time per stage, where the outputs are."""
    rec = result.reconstruction
    enough = _enough_registered(result, min_registered_fraction)
    colour = "green" if rec.num_registered == len(rec.names) else "yellow" if enough else "red"
    console.print(
        f"[bold {colour}]Registered {rec.num_registered} of {len(rec.names)} images[/bold {colour}]; "
        f"{rec.points.shape[0]} points, {rec.tracks.num_observations} observations, "
        f"mean reprojection error {result.mean_reprojection_error:.3f} px (working resolution); "
        f"windows: {result.plan.mode} ({len(result.plan.windows)})"
        + (f"; loops: {len(result.loops.kept)} loop pairs kept" if result.loops and result.loops.kept else "")
        + global_frames_note(result)
    )
    console.print(camera_summary(result))
    if result.dropped_images:
        console.print(f"[yellow]Not registered:[/yellow] {', '.join(result.dropped_images)}")
    dense = rec.dense
    if dense is not None and dense.skipped:
        skipped = [rec.names[i] for i in dense.skipped if rec.poses.registered[i]]
        if skipped:
            console.print(f"[yellow]No dense depth:[/yellow] {', '.join(skipped)}")
    for warning in result.warnings:
        console.print(f"[yellow]Warning:[/yellow] {warning}")
    console.print(stage_time_table(result.timings, total_s))
    console.print(f"peak memory {result.peak_memory_mb:.0f} MB")
    if result.export is not None:
        out = result.export.output_dir
        console.print(f"Outputs in [bold]{out}[/bold]: transforms.json, sparse_pc.ply, sparse/0, images/")
        console.print(f"Next: [bold]ns-train nerfacto --data {out}[/bold]")
    if not enough:
        error(
            f"registered {rec.num_registered} of {len(rec.names)} images, fewer than "
            f"--min-registered-fraction {min_registered_fraction:g}; outputs written, exit status 3"
        )


def cli_main(argv: Sequence[str]) -> int:
    """Parse ``argv`` (``reconstruct ...``) with tyro and run the command; the exit status."""
    tyro.extras.set_accent_color("bright_yellow")
    cmd = tyro.extras.subcommand_cli_from_dict(
        {"reconstruct": Reconstruct}, prog="glob3r-ns", args=list(argv)
    )
    return cmd.main()


def entrypoint() -> None:
    """Console script `glob3r-ns` (argument and path checks before torch is imported: ``cli``)."""
    reconstruct_entrypoint()


if __name__ == "__main__":
    entrypoint()
