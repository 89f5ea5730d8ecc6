"""Run several reconstruction methods on the same image folder and score them side by side.

Methods are looked up in a registry (name -> function ``(image_dir, work_dir) -> MethodOutput``);
the default one holds ours (``glob3r``, through ``glob3r_ns.pipeline.reconstruct``, imported on
use) and the COLMAP anchors (``colmap-incremental``, ``colmap-global``). Every method returns its
cameras for the image files as they are on disk, so pose metrics, focal error and the PSNR
protocol treat all methods the same way.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glob3r_ns.evaluation.ground_truth import GroundTruth
from glob3r_ns.evaluation.metrics import (
    Alignment,
    PairErrors,
    PoseMetrics,
    align_centers,
    pairwise_errors,
    pose_metrics,
)
from glob3r_ns.types import Poses

__all__ = [
    "ComparedMethod",
    "MethodFn",
    "MethodOutput",
    "compare_methods",
    "default_registry",
    "focal_in_ground_truth_pixels",
    "load_method_output",
    "run_colmap_method",
    "run_glob3r",
    "save_method_output",
    "score",
]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class MethodOutput:
    """Cameras one method estimated for an image folder.

    names: (N,) image paths relative to the image folder.
    poses: ``cam_from_world`` OpenCV, R (N, 3, 3), t (N, 3), registered (N,).
    params: (N, 8) OpenCV-layout intrinsics per image, in pixels of the image *files*.
    sizes: (N, 2) ``(width, height)`` of the image files.
    seconds: wall-clock time of the whole run. timings: per-stage seconds (method specific).
    output_dir: where the method wrote its outputs (None if nowhere).
    """

    method: str
    names: list[str]
    poses: Poses
    params: np.ndarray
    sizes: np.ndarray
    seconds: float
    timings: dict[str, float]
    output_dir: Path | None = None

    @property
    def num_registered(self) -> int:
        return int(self.poses.registered.sum())


MethodFn = Callable[[Path, Path], MethodOutput]


def save_method_output(output: MethodOutput, path: Path) -> Path:
    """Store a ``MethodOutput`` as ``.npz`` (arrays) so a benchmark can resume without re-running."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {
        "method": output.method,
        "names": output.names,
        "seconds": output.seconds,
        "timings": output.timings,
        "output_dir": None if output.output_dir is None else str(output.output_dir),
    }
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(
        tmp,
        R=output.poses.R,
        t=output.poses.t,
        registered=output.poses.registered,
        params=output.params,
        sizes=output.sizes,
        meta=np.array(json.dumps(meta)),
    )
    tmp.replace(path)  # atomic: an interrupted run never leaves a half-written file
    return path


def load_method_output(path: Path) -> MethodOutput:
    """Read what ``save_method_output`` wrote."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        poses = Poses(R=z["R"], t=z["t"], registered=z["registered"].astype(bool))
        params, sizes = z["params"], z["sizes"]
    return MethodOutput(
        method=meta["method"],
        names=list(meta["names"]),
        poses=poses,
        params=params,
        sizes=sizes,
        seconds=float(meta["seconds"]),
        timings={k: float(v) for k, v in meta["timings"].items()},
        output_dir=None if meta["output_dir"] is None else Path(meta["output_dir"]),
    )


def run_glob3r(image_dir: Path, work_dir: Path, config=None) -> MethodOutput:
    """Ours: ``glob3r_ns.pipeline.reconstruct`` with ``config`` (default ``PipelineConfig()``),
    exported to ``work_dir``. Intrinsics are rescaled from working to file resolution."""
    from glob3r_ns.pipeline import PipelineConfig, reconstruct

    config = PipelineConfig() if config is None else config
    t0 = time.perf_counter()
    result = reconstruct(Path(image_dir), Path(work_dir), config)
    seconds = time.perf_counter() - t0
    recon, images = result.reconstruction, result.images
    params = recon.cameras.params[recon.camera_of_image].copy()
    scales = np.asarray(images.scales, dtype=np.float64)  # working / original, same on both axes
    params[:, :4] /= scales[:, None]
    return MethodOutput(
        method="glob3r",
        names=list(recon.names),
        poses=recon.poses,
        params=params,
        sizes=np.asarray(images.original_sizes),
        seconds=seconds,
        timings=dict(result.timings),
        output_dir=Path(work_dir),
    )


def run_colmap_method(mapper: str) -> MethodFn:
    """A registry entry running ``colmap_baseline.run_colmap`` with ``mapper``."""

    def run(image_dir: Path, work_dir: Path) -> MethodOutput:
        from glob3r_ns.evaluation.colmap_baseline import run_colmap

        t0 = time.perf_counter()
        r = run_colmap(Path(image_dir), Path(work_dir), mapper=mapper)
        seconds = time.perf_counter() - t0
        n = len(r.names)
        return MethodOutput(
            method=f"colmap-{mapper}",
            names=r.names,
            poses=r.poses,
            params=np.repeat(r.cameras.params, n, axis=0),
            sizes=np.repeat(r.cameras.sizes, n, axis=0),
            seconds=seconds,
            timings=dict(r.timings),
            output_dir=r.model_dir,
        )

    return run


def default_registry() -> dict[str, MethodFn]:
    """Method name -> runner: ours and the two COLMAP anchors."""
    return {
        "glob3r": run_glob3r,
        "colmap-incremental": run_colmap_method("incremental"),
        "colmap-global": run_colmap_method("global"),
    }


@dataclass(frozen=True)
class ComparedMethod:
    """One method's output with its scores (metrics / errors / alignment None without ground truth;
    psnr None unless the PSNR protocol was run)."""

    output: MethodOutput
    metrics: PoseMetrics | None
    errors: PairErrors | None
    alignment: Alignment | None
    psnr: object | None = None  # psnr.PsnrResult


def focal_in_ground_truth_pixels(output: MethodOutput, gt: GroundTruth) -> np.ndarray | None:
    """(N,) predicted focal lengths (mean of fx, fy) rescaled to the ground truth's image widths
    (for images the ground truth lacks, the file resolution); None without GT intrinsics."""
    if gt.cameras is None:
        return None
    focal = 0.5 * (output.params[:, 0] + output.params[:, 1])
    row = gt.index()
    scale = np.ones(len(output.names))
    for k, name in enumerate(output.names):
        r = row.get(Path(name).name)
        if r is not None and output.sizes[k, 0] > 0:
            scale[k] = gt.cameras.sizes[r, 0] / output.sizes[k, 0]
    return focal * scale


def score(output: MethodOutput, gt: GroundTruth | None) -> ComparedMethod:
    """Pose metrics of one method's output against ``gt`` (nothing when gt is None)."""
    if gt is None:
        return ComparedMethod(output, None, None, None)
    metrics = pose_metrics(
        output.names, output.poses, gt, focal_pred=focal_in_ground_truth_pixels(output, gt)
    )
    errors = pairwise_errors(output.names, output.poses, gt)
    alignment = align_centers(output.names, output.poses, gt)
    return ComparedMethod(output, metrics, errors, alignment)


def compare_methods(
    image_dir: Path,
    work_dir: Path,
    gt: GroundTruth | None,
    methods: Sequence[str] = ("glob3r", "colmap-incremental", "colmap-global"),
    registry: Mapping[str, MethodFn] | None = None,
    psnr_config=None,
    progress: Callable[[str], None] | None = None,
) -> list[ComparedMethod]:
    """Run ``methods`` on ``image_dir`` (each in ``work_dir/<method>``, cameras kept in
    ``work_dir/<method>/cameras.npz``) and score them.

    gt: ground truth for pose metrics, or None (then only times, and PSNR if asked).
    psnr_config: a ``psnr.PsnrConfig`` to also run the PSNR protocol per method (in
        ``work_dir/<method>/psnr``), or None.
    A method that raises is logged and left out of the result, so one failure does not lose
    the others.
    """
    registry = default_registry() if registry is None else registry
    unknown = [m for m in methods if m not in registry]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known: {sorted(registry)}")
    results = []
    for name in methods:
        if progress:
            progress(f"running {name} on {image_dir}")
        method_dir = Path(work_dir) / name
        try:
            output = registry[name](Path(image_dir), method_dir / "reconstruction")
        except Exception:  # one method failing must not lose the others
            logger.exception("%s failed on %s", name, image_dir)
            continue
        save_method_output(output, method_dir / "cameras.npz")
        compared = score(output, gt)
        if psnr_config is not None:
            from dataclasses import replace

            from glob3r_ns.evaluation.psnr import posed_images_from_poses, run_psnr

            if progress:
                progress(f"PSNR protocol for {name}")
            try:
                posed = posed_images_from_poses(
                    image_dir, output.names, output.poses, output.params, output.sizes
                )
                result = run_psnr(posed, method_dir / "psnr", psnr_config, scene=name)
            except ValueError as exc:  # e.g. nothing registered: no NeRF to train
                logger.error("PSNR protocol for %s skipped: %s", name, exc)
            else:
                compared = replace(compared, psnr=result)
        results.append(compared)
    return results
