"""Tables and a small Markdown + PNG report of compared methods.

- ``pose_table``: one Markdown table of pose metrics, wall times and time ratios against a
  reference method (and PSNR / SSIM when the protocol ran).
- ``plot_trajectories``: camera centres seen from above (the plane of the two main directions
  of the ground-truth centres), each method Sim(3)-aligned to the ground truth.
- ``plot_error_histograms``: per-pair rotation and translation-direction errors per method.
- ``psnr_scene_table``: scene x method PSNR with the average, like the paper's T&T table.
- ``write_report``: ``report.md`` with the table and both plots, plus ``results.json``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from glob3r_ns.evaluation.compare import ComparedMethod
from glob3r_ns.evaluation.ground_truth import GroundTruth

__all__ = ["plot_error_histograms", "plot_trajectories", "pose_table", "psnr_scene_table", "write_report"]


def _fmt(v: float | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def _reference_seconds(results: Sequence[ComparedMethod], reference: str | None) -> tuple[str, float] | None:
    names = [r.output.method for r in results]
    if reference is None:
        reference = next(
            (m for m in ("colmap-incremental", "colmap-global") if m in names), names[0] if names else None
        )
    for r in results:
        if r.output.method == reference:
            return reference, r.output.seconds
    return None


def pose_table(results: Sequence[ComparedMethod], reference: str | None = None) -> str:
    """Markdown table: one row per method.

    reference: method whose wall time is 1.0 in the "time / ref" column (default COLMAP
    incremental when present, else the first method). Fractions are in [0, 1], angles in
    degrees, ATE in ground-truth units and relative to the scene extent.
    """
    ref = _reference_seconds(results, reference)
    with_psnr = any(r.psnr is not None for r in results)
    header = [
        "method",
        "registered",
        "RRA@1",
        "RRA@5",
        "RRA@15",
        "RTA@1",
        "RTA@5",
        "RTA@15",
        "AUC@5",
        "AUC@30",
        "ATE",
        "ATE rel",
        "focal err",
        "time s",
        f"time / {ref[0]}" if ref else "time ratio",
    ]
    if with_psnr:
        header += ["PSNR", "SSIM"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    for r in results:
        m = r.metrics
        out = r.output
        n_total = m.num_images if m is not None else len(out.names)
        n_reg = m.num_registered if m is not None else out.num_registered
        row = [out.method, f"{n_reg}/{n_total}"]
        if m is not None:
            row += [_fmt(v) for v in (m.rra1, m.rra5, m.rra15, m.rta1, m.rta5, m.rta15, m.auc5, m.auc30)]
            row += [_fmt(m.ate_rmse, 4), _fmt(m.ate_rmse_relative, 4), _fmt(m.focal_error, 4)]
        else:
            row += ["-"] * 11
        row.append(f"{out.seconds:.1f}")
        row.append(f"{out.seconds / ref[1]:.2f}" if ref and ref[1] > 0 else "-")
        if with_psnr:
            p = r.psnr
            row += [_fmt(p.psnr, 2), _fmt(p.ssim, 3)] if p is not None else ["-", "-"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _top_down_basis(centers: np.ndarray) -> np.ndarray:
    """(2, 3) the two main directions of the ground-truth centres (top-down view axes)."""
    c = centers - centers.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return vt[:2]


def plot_trajectories(results: Sequence[ComparedMethod], gt: GroundTruth, path: Path) -> Path:
    """Top-down camera centres per method (aligned by Sim(3)) over the ground truth; PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    basis = _top_down_basis(gt.centers)
    origin = gt.centers.mean(0)
    gt_xy = (gt.centers - origin) @ basis.T
    n = max(1, len(results))
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.2), squeeze=False)
    for ax, r in zip(axes[0], results):
        ax.plot(gt_xy[:, 0], gt_xy[:, 1], "-", color="0.75", lw=1, zorder=1)
        ax.scatter(gt_xy[:, 0], gt_xy[:, 1], s=18, c="0.45", label="ground truth", zorder=2)
        a = r.alignment
        if a is not None:
            xy = (a.centers_aligned - origin) @ basis.T
            ref = gt_xy[a.rows]
            for p, q in zip(xy, ref):
                ax.plot([p[0], q[0]], [p[1], q[1]], "-", color="tab:red", lw=0.8, zorder=3)
            ax.scatter(xy[:, 0], xy[:, 1], s=14, c="tab:blue", label="estimate (aligned)", zorder=4)
            missing = np.setdiff1d(np.arange(len(gt)), a.rows)
        else:
            missing = np.arange(len(gt))
        if missing.size:
            ax.scatter(
                gt_xy[missing, 0], gt_xy[missing, 1], s=40, marker="x", c="tab:red", label="unregistered"
            )
        m = r.metrics
        title = r.output.method
        if m is not None:
            title += f"\nAUC@30 {m.auc30:.3f}  ATE {m.ate_rmse_relative * 100:.2f}% of extent"
        ax.set_title(title, fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=7)
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_error_histograms(results: Sequence[ComparedMethod], path: Path, max_deg: float = 30.0) -> Path:
    """Histograms of per-pair rotation and translation-direction errors on a log axis from 0.01
    degrees (smaller errors land in the first bin) to ``max_deg``, with a last bin for larger
    errors and failed pairs; PNG at ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    low = 0.01
    edges = np.concatenate([np.geomspace(low, max_deg, 31), [max_deg * 2.0]])
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, key, label in zip(
        axes, ("rotation_deg", "translation_deg"), ("rotation error", "translation direction error")
    ):
        for r in results:
            if r.errors is None:
                continue
            e = np.clip(getattr(r.errors, key), low, max_deg * 1.5)  # inf / large -> overflow bin
            ax.hist(e, bins=edges, histtype="step", lw=1.4, label=r.output.method)
        ax.set_xscale("log")
        ax.axvspan(max_deg, max_deg * 2.0, color="0.9", zorder=0)
        ax.set_xlabel(f"{label} per pair [deg] (shaded: > {max_deg:g} or unregistered)", fontsize=8)
        ax.set_ylabel("pairs", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def psnr_scene_table(
    psnr: Mapping[str, Mapping[str, float | None]], methods: Sequence[str] | None = None
) -> str:
    """Markdown table of PSNR, one row per scene and one column per method, best in bold, and an
    ``Avg.`` row over the scenes every listed method finished (others marked '-').

    psnr: scene -> method -> PSNR (None / missing = not run or failed).
    """
    scenes = list(psnr)
    if methods is None:
        methods = sorted({m for s in scenes for m in psnr[s]})
    lines = ["| scene | " + " | ".join(methods) + " |", "|---|" + "|".join("---" for _ in methods) + "|"]

    def row(label: str, values: list[float | None]) -> str:
        finite = [v for v in values if v is not None]
        best = max(finite) if finite else None
        cells = []
        for v in values:
            if v is None:
                cells.append("-")
            elif best is not None and v == best and len(finite) > 1:
                cells.append(f"**{v:.2f}**")
            else:
                cells.append(f"{v:.2f}")
        return f"| {label} | " + " | ".join(cells) + " |"

    complete = []
    for s in scenes:
        values = [psnr[s].get(m) for m in methods]
        lines.append(row(s, values))
        if all(v is not None for v in values):
            complete.append(values)
    if complete:
        avg = list(np.mean(np.asarray(complete, dtype=np.float64), axis=0))
        label = "Avg." if len(complete) == len(scenes) else f"Avg. ({len(complete)} of {len(scenes)} scenes)"
        lines.append(row(label, [float(v) for v in avg]))
    return "\n".join(lines)


def _results_json(scene: str, results: Sequence[ComparedMethod]) -> dict:
    out = {"scene": scene, "methods": {}}
    for r in results:
        entry = {
            "seconds": r.output.seconds,
            "timings": r.output.timings,
            "num_registered": r.output.num_registered,
            "num_images": len(r.output.names),
        }
        if r.metrics is not None:
            entry["pose_metrics"] = {
                k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in r.metrics.to_dict().items()
            }
        if r.psnr is not None:
            entry["psnr"] = {"psnr": r.psnr.psnr, "ssim": r.psnr.ssim, "lpips": r.psnr.lpips}
        out["methods"][r.output.method] = entry
    return out


def write_report(
    out_dir: Path,
    scene: str,
    results: Sequence[ComparedMethod],
    gt: GroundTruth | None = None,
    reference: str | None = None,
) -> Path:
    """Write ``out_dir/report.md`` (table + plots), ``trajectories.png``, ``pair_errors.png`` (when
    ground truth is given) and ``results.json``; returns the path of report.md."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = [f"# {scene}", "", pose_table(results, reference), ""]
    if gt is not None and results:
        plot_trajectories(results, gt, out_dir / "trajectories.png")
        plot_error_histograms(results, out_dir / "pair_errors.png")
        parts += [
            "## Camera centres (top-down, Sim(3)-aligned to ground truth)",
            "",
            "![trajectories](trajectories.png)",
            "",
            "## Per-pair errors",
            "",
            "![pair errors](pair_errors.png)",
            "",
        ]
    parts += [
        (
            "RRA/RTA@k: share of image pairs with relative rotation / translation-direction error below k degrees; "
            "AUC@k: area under the recall curve of max(rotation, translation) error up to k degrees; "
            "unregistered images count as failed pairs. ATE: RMSE of Sim(3)-aligned camera centres "
            "(ground-truth units; rel = divided by the largest distance between ground-truth cameras). "
            "Times are wall-clock seconds on this machine."
        ),
        "",
    ]
    path = out_dir / "report.md"
    path.write_text("\n".join(parts))
    (out_dir / "results.json").write_text(json.dumps(_results_json(scene, results), indent=1))
    return path
