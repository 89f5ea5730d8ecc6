"""Ours against COLMAP (incremental and global mapping, through pycolmap) on the posed real sets.

    .venv/bin/python benchmarks/bench_reconstruct.py [--sets tum fountain ...] [--methods ...]

Every method runs in a fresh subprocess on the same images (so wall time and peak memory are
per run), uncalibrated with one shared camera of unknown focal. Scores: registration, AUC@30
(max of relative-rotation and translation-direction error over all pairs, unregistered images
counting as failures), RRA@1, RTA@1. Ends with one line of ratios against COLMAP measured in
the same run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SETS = {
    "tum": ("tum_fr3_long_office", "rgb"),
    "fountain": ("strecha_fountain_p11_x4", "images"),
    "herzjesu": ("strecha_herz_jesus_p25_x4", "images"),
    "lego": ("nerf_synthetic_lego", "train"),
    "kitti": ("kitti_short_straight", "images"),
    "rpy": ("tum_fr1_rpy", "images"),
}
DEFAULT_SETS = ("tum", "fountain", "herzjesu", "lego")
METHODS = ("ours", "colmap", "glomap")


def _worker(method: str, image_dir: Path) -> dict:
    """Run one method in this process; return poses, focal and seconds as JSON-able values."""
    import resource

    import torch

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    if method == "ours":
        from glob3r_ns.pipeline import reconstruct

        res = reconstruct(image_dir, None)
        rec = res.reconstruction
        names, poses = rec.names, rec.poses
        focal = (rec.cameras.params[rec.camera_of_image, 0] / res.images.scales).tolist()
        stages = res.timings
        loops = (
            None
            if res.loops is None
            else [res.loops.num_windows, len(res.loops.verified), len(res.loops.kept)]
        )
    else:
        from glob3r_ns.evaluation.colmap_baseline import run_colmap

        with tempfile.TemporaryDirectory() as tmp:
            r = run_colmap(image_dir, Path(tmp), "incremental" if method == "colmap" else "global")
        names, poses = r.names, r.poses
        focal = r.cameras.params[r.camera_of_image, 0].tolist()
        stages = r.timings
        loops = None
    seconds = time.perf_counter() - t0
    return {
        "names": list(names),
        "R": poses.R.tolist(),
        "t": poses.t.tolist(),
        "registered": poses.registered.tolist(),
        "focal": focal,
        "seconds": seconds,
        "stages": stages,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "loops": loops,
    }


def _run(method: str, image_dir: Path) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--worker", method, "--image-dir", str(image_dir)],
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        raise RuntimeError(f"{method} on {image_dir} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=list(DEFAULT_SETS), choices=list(SETS))
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    ap.add_argument("--image-dir", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help="also write all rows to this JSON file")
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.image_dir)))
        return

    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.evaluation.metrics import pose_metrics
    from glob3r_ns.types import Poses

    if not DATA.is_dir():
        sys.exit(f"no data folder at {DATA}: this benchmark needs ../shared/data beside the repository")
    rows = []
    header = f"{'set':<10}{'method':<8}{'reg':>7}{'AUC@30':>8}{'AUC@5':>7}{'RRA@1':>7}{'RTA@1':>7}{'focal%':>8}{'sec':>8}{'MB':>7}  loops (windows/verified/kept)"
    print(header)
    print("-" * len(header))
    for key in args.sets:
        folder, sub = SETS[key]
        gt = load_ground_truth(DATA / folder / "transforms.json")
        for method in args.methods:
            r = _run(method, DATA / folder / sub)
            poses = Poses(np.array(r["R"]), np.array(r["t"]), np.array(r["registered"], dtype=bool))
            m = pose_metrics(r["names"], poses, gt, focal_pred=np.array(r["focal"]))
            row = {
                "set": key,
                "method": method,
                "seconds": r["seconds"],
                "peak_mb": r["peak_mb"],
                "stages": r["stages"],
                "loops": r.get("loops"),
                **{
                    k: getattr(m, k)
                    for k in ("num_registered", "num_images", "auc30", "auc5", "rra1", "rta1", "focal_error")
                },
            }
            rows.append(row)
            print(
                f"{key:<10}{method:<8}{m.num_registered:>3}/{m.num_images:<3}{m.auc30:>8.3f}{m.auc5:>7.3f}"
                f"{m.rra1:>7.3f}{m.rta1:>7.3f}{100 * m.focal_error:>8.2f}{r['seconds']:>8.1f}{r['peak_mb']:>7.0f}  {r.get('loops') or '-'}",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    ratios = []
    for key in args.sets:
        by = {r["method"]: r for r in rows if r["set"] == key}
        if "ours" not in by:
            continue
        best = max((by[m]["auc30"] for m in ("colmap", "glomap") if m in by), default=float("nan"))
        t_ratio = by["ours"]["seconds"] / by["colmap"]["seconds"] if "colmap" in by else float("nan")
        ratios.append(
            f"{key}: AUC@30 ours/best-COLMAP {by['ours']['auc30'] / best:.3f}, time ours/COLMAP {t_ratio:.2f}"
        )
    print("ratios | " + " | ".join(ratios))


if __name__ == "__main__":
    main()
