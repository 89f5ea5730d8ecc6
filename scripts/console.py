"""Terminal output shared by our commands: one console, nerfstudio-style progress, summary tables."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

__all__ = ["CONSOLE", "make_progress", "pose_error_table", "stage_time_table"]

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
