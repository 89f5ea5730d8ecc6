"""Terminal output shared by our commands: one console, nerfstudio-style progress, summary tables."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

__all__ = ["CONSOLE", "camera_summary", "make_progress", "pose_error_table", "stage_time_table"]

CONSOLE = Console(width=120)


def make_progress() -> Progress:
    """The rich progress display of our commands (one task per pipeline stage)."""
    return Progress(
        SpinnerColumn(),
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        console=CONSOLE,
        transient=False,
    )


def pose_error_table(m) -> Table:
    """A one-row table of ``evaluation.metrics.PoseMetrics`` against known cameras."""
    table = Table(title="Pose error against the known cameras")
    for col in ("registered", "RRA@1", "RTA@1", "AUC@5", "AUC@30", "ATE / extent", "focal error"):
        table.add_column(col, justify="right")
    table.add_row(
        f"{m.num_registered}/{m.num_images}",
        f"{m.rra1:.3f}",
        f"{m.rta1:.3f}",
        f"{m.auc5:.3f}",
        f"{m.auc30:.3f}",
        f"{m.ate_rmse_relative:.2e}",
        f"{100 * m.focal_error:.2f} %",
    )
    return table


def stage_time_table(timings: dict[str, float], total_s: float) -> Table:
    """Seconds per stage, in stage order, and the total."""
    table = Table(title="Time per stage")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    for name, sec in timings.items():
        table.add_row(name, f"{sec:.2f}")
    table.add_row("[bold]total[/bold]", f"[bold]{total_s:.2f}[/bold]")
    return table


def camera_summary(result) -> str:
    """One line on the cameras of a ``pipeline.PipelineResult``: how many, their focal lengths in
    pixels of the original files, and where the start came from (given, EXIF, the image pairs)."""
    import numpy as np

    rec, images = result.reconstruction, result.images
    used = np.unique(rec.camera_of_image[rec.poses.registered]) if rec.poses.registered.any() else []
    scale = {int(c): float(images.scales[np.flatnonzero(images.camera_of_image == c)[0]]) for c in used}
    focals = [float(rec.cameras.params[c, 0]) / scale[int(c)] for c in used]
    if not focals:
        return "cameras: none registered"
    if images.known_cameras is not None:
        source = "given"
    elif images.focal_priors is not None and np.isfinite(images.focal_priors).any():
        source = f"EXIF for {int(np.isfinite(images.focal_priors[used]).sum())} of {len(focals)}, else the image pairs"
    else:
        source = "self-calibrated from the image pairs"
    if images.known_cameras is None:
        from_pairs = getattr(result, "focal_from_pairs", None)
        exif = np.zeros(rec.cameras.num_cameras, dtype=bool)
        if images.focal_priors is not None:
            exif = np.isfinite(images.focal_priors)
        # the pairs' F did not pin the focal down (forward motion, orbits) and no EXIF focal was
        # the start: it started from the best of the focal hypotheses around 1.2 x the longer side
        guessed = None if from_pairs is None else ~np.asarray(from_pairs, dtype=bool)[used] & ~exif[used]
        if guessed is not None and guessed.any():
            source = ("the best focal hypothesis (the image pairs do not determine it)" if guessed.all()
                      else source + ", else the best focal hypothesis")
        freed = getattr(result, "intrinsics_freed", ())
        source += "; then " + ("refined" if "focal" in freed else "held: the data do not determine it")
        if "focal" in freed and "distortion" not in freed and rec.cameras.model.value not in ("SIMPLE_PINHOLE", "PINHOLE"):
            source += ", the distortion held: the data do not determine it"
    span = f"{focals[0]:.1f} px" if len(focals) == 1 else f"{min(focals):.1f}-{max(focals):.1f} px"
    k1 = rec.cameras.params[used, 4]  # (C, 8) OpenCV layout: k1 is 0 for a model without it
    return (
        f"{len(focals)} camera{'s' if len(focals) > 1 else ''} ({rec.cameras.model.value}): focal {span}"
        f" (original resolution; start: {source}), k1 {np.min(k1):+.3f}"
        + (f" to {np.max(k1):+.3f}" if len(focals) > 1 else "")
    )


def global_frames_note(result) -> str:
    """'; global stages on X of N frames (...)' where a long sequence solved them on a subset."""
    if getattr(result, "global_frames", None) is None:
        return ""
    n = len(result.reconstruction.names)
    return f"; global stages on {result.global_frames} of {n} frames, the rest registered from their tracks"
