"""Dense depth (multi-view stereo after BA): accuracy, consistency with held-out points, time.

    .venv/bin/python benchmarks/bench_depth.py [--sets herzjesu fountain ...] [--size 512] [--threads 2]

1. Synthetic scene (exact depth): our pipeline on the rendered images, then MVS. Depth is compared
   with the exact depth after the similarity (Umeyama on camera centres) that maps our world to
   the scene's; "before alignment" is the MVS depth as computed (scene units of our BA), "after"
   is it times the per-frame RANSAC scale against the sparse BA depths (``fit_depth_scale``).
   Printed: median relative error and share within 5 % of the confident pixels, and the
   confident share of the pixels that see a surface.
2. Every posed real set: sparse reconstruction (``--no-depth``), then MVS with one point in five
   held out of the depth stage (no view selection, depth range or scale check uses it); printed:
   median relative error of the confident depth at the held-out observations against their BA
   depth, and the share of held-out observations that got a confident depth.
   On the sets with calibrated cameras (dtu: robot arm; the Strecha sets) also: the confident depth
   at every track observation against the surface triangulated from our tracks with the
   calibrated cameras (``gt_surface``), our depth scaled by the similarity between the two worlds.
3. Time: the sparse reconstruction and the dense depth of each set (dense time includes the
   consistency check), and seconds per frame; the target is herzjesu (25 images at 512 px):
   dense no longer than sparse. Both run in this process with the same torch and OpenCV thread
   count (2 by default, as ``bench_reconstruct.py``; bundle adjustment uses its own
   ``BAConfig.num_threads``, 1, in both settings).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
from bench_reconstruct import discover_sets  # benchmarks/ is this script's folder (sys.path[0])

SETS = {name: str(folder.relative_to(DATA)) for name, folder in discover_sets(DATA).items()}
"""Every posed set of ../shared/data (a folder with a ground-truth transforms.json), discovered."""
ALIASES = {
    "herzjesu": "strecha_herz_jesus_p25_x4",
    "fountain": "strecha_fountain_p11_x4",
    "entry": "strecha_entry_p10",
    "tum": "tum_fr3_long_office",
    "dtu": "dtu_scan65",
    "lego": "nerf_synthetic_lego",
    "kitti": "kitti_short_straight",
    "rpy": "tum_fr1_rpy",
}
"""Short names accepted by --sets."""
CALIBRATED_PREFIXES = ("dtu_", "strecha_")
"""Sets whose ground truth is a calibration, not SfM (data README): DTU's robot arm, Strecha's."""


def _stats(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    rel = np.abs(pred - gt) / gt
    return float(np.median(rel)), float(np.mean(rel < 0.05))


def synthetic(size: int) -> None:
    import tempfile

    from glob3r_ns.depth import DepthAlignConfig, _sample_nearest, fit_depth_scale, sparse_depths
    from glob3r_ns.geometry import umeyama
    from glob3r_ns.pipeline import PipelineConfig, reconstruct
    from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

    scene = render_scene(SyntheticConfig(width=size, height=size * 3 // 4))
    with tempfile.TemporaryDirectory() as tmp:
        image_dir = write_scene(scene, Path(tmp))
        t0 = time.perf_counter()
        res = reconstruct(image_dir, None, PipelineConfig())
        total = time.perf_counter() - t0
    rec = res.reconstruction
    reg = np.flatnonzero(rec.poses.registered)
    s, _, _ = umeyama(rec.poses.centers[reg], scene.poses.centers[reg])
    rows = {"before": ([], []), "after": ([], [])}
    confident = surface = 0
    for i, d in rec.dense.depth.items():
        gt, c = scene.depths[i], rec.dense.confidence[i]
        ok = (gt > 0) & (c > 0) & (d > 0)
        confident += ok.sum()
        surface += (gt > 0).sum()
        uv, z = sparse_depths(rec, i)
        fit = fit_depth_scale(_sample_nearest(d, uv), z, DepthAlignConfig())
        k = fit.scale if fit is not None else np.nan
        for key, f in (("before", 1.0), ("after", k)):
            rows[key][0].append(s * f * d[ok])
            rows[key][1].append(gt[ok])
    print(f"synthetic {size}x{size * 3 // 4}, {len(scene.images)} views (our poses; {total:.1f} s end to end, "
          f"dense depth {res.timings.get('dense depth', float('nan')):.1f} s):")
    for key, (p, g) in rows.items():
        med, within = _stats(np.concatenate(p), np.concatenate(g))
        print(f"  {key:6s} alignment: median rel error {100 * med:.3f} %, within 5 % {100 * within:.1f} %, "
              f"confident {100 * confident / surface:.1f} % of surface pixels")
    print(f"  frames without depth: {sorted(rec.dense.skipped)}")


def triangulate_gt(res, gt) -> tuple[np.ndarray, np.ndarray]:
    """Our tracks triangulated with the calibrated cameras ``gt`` (``GroundTruth``, zero
    distortion, OpenCV pixel convention): linear (DLT) multi-view triangulation of every track
    seen in >= 3 images, kept when its largest reprojection error in the calibrated cameras is
    under 1 px and it lies in front of all of them. Returns ((P, 3) GT-world points, (P,) bool
    kept), index-aligned with ``res.reconstruction.points``."""
    rec, tr = res.reconstruction, res.reconstruction.tracks
    row = gt.index()
    gt_of = np.array([row.get(Path(n).name, -1) for n in rec.names])
    P = np.zeros((len(rec.names), 3, 4))
    for i, k in enumerate(gt_of):
        if k >= 0:
            fx, fy, cx, cy = gt.cameras.params[k, :4]
            P[i] = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]]) @ np.c_[gt.poses.R[k], gt.poses.t[k]]
    # our uv: working-resolution pixels, centres at +0.5 -> original pixels, centres at 0
    uv = tr.uv / res.images.scales[tr.image_ids][:, None] - 0.5
    X = np.zeros((tr.num_points, 3))
    kept = np.zeros(tr.num_points, bool)
    order = np.argsort(tr.point_ids, kind="stable")
    starts = np.searchsorted(tr.point_ids[order], np.arange(tr.num_points + 1))
    for p in range(tr.num_points):
        obs = order[starts[p] : starts[p + 1]]
        obs = obs[gt_of[tr.image_ids[obs]] >= 0]
        if obs.size < 3:
            continue
        Pm, u = P[tr.image_ids[obs]], uv[obs]
        A = np.concatenate([u[:, :1] * Pm[:, 2] - Pm[:, 0], u[:, 1:] * Pm[:, 2] - Pm[:, 1]])
        Xh = np.linalg.svd(A)[2][-1]
        if abs(Xh[3]) < 1e-12:
            continue
        Xp = Xh[:3] / Xh[3]
        proj = Pm @ np.r_[Xp, 1.0]
        if np.any(proj[:, 2] <= 0):
            continue
        err = np.linalg.norm(proj[:, :2] / proj[:, 2:] - u, axis=1)
        X[p], kept[p] = Xp, bool(err.max() < 1.0)
    return X, kept


def gt_surface(res, dense, gt) -> str:
    """Our dense depth against the surface triangulated with the calibrated cameras, at every
    observation of a kept track: our depth times the scale of the similarity (Umeyama on camera
    centres) from our world to the calibrated one, against the calibrated camera's z-depth of the
    calibrated triangulation."""
    from glob3r_ns.depth import _sample_nearest
    from glob3r_ns.geometry import umeyama

    rec, tr = res.reconstruction, res.reconstruction.tracks
    row = gt.index()
    gt_of = np.array([row.get(Path(n).name, -1) for n in rec.names])
    both = np.flatnonzero(rec.poses.registered & (gt_of >= 0))
    s, _, _ = umeyama(rec.poses.centers[both], gt.poses.centers[gt_of[both]])
    X, kept = triangulate_gt(res, gt)
    rel, n_obs = [], 0
    for i, d in dense.depth.items():
        if gt_of[i] < 0:
            continue
        obs = np.flatnonzero((tr.image_ids == i) & kept[tr.point_ids])
        n_obs += obs.size
        z_gt = (X[tr.point_ids[obs]] @ gt.poses.R[gt_of[i]].T + gt.poses.t[gt_of[i]])[:, 2]
        dz = s * _sample_nearest(d, tr.uv[obs])
        ok = dz > 0
        rel.append(np.abs(dz[ok] - z_gt[ok]) / z_gt[ok])
    rel = np.concatenate(rel) if rel else np.zeros(0)
    return (f"against the calibrated cameras' triangulation ({int(kept.sum())} tracks): median rel error "
            f"{100 * np.median(rel):.2f} % (within 5 %: {100 * np.mean(rel < 0.05):.1f} %), confident at "
            f"{100 * rel.size / max(n_obs, 1):.1f} % of {n_obs} obs")


def real(name: str, folder: str, size: int) -> None:
    from glob3r_ns.depth import _sample_nearest, sparse_depths
    from glob3r_ns.mvs import MVSConfig, compute_mvs
    from glob3r_ns.pipeline import PipelineConfig, reconstruct

    t0 = time.perf_counter()
    res = reconstruct(DATA / folder, None, PipelineConfig(max_image_size=size, depth=False))
    t_sparse = time.perf_counter() - t0
    rec = res.reconstruction
    tr = rec.tracks
    held = (tr.point_ids % 5) == 0
    fit_tracks = replace(tr, image_ids=tr.image_ids[~held], point_ids=tr.point_ids[~held], uv=tr.uv[~held],
                         confidence=tr.confidence[~held])
    held_tracks = replace(tr, image_ids=tr.image_ids[held], point_ids=tr.point_ids[held], uv=tr.uv[held],
                          confidence=tr.confidence[held])
    t0 = time.perf_counter()
    dense = compute_mvs(res.images.images, rec.cameras, rec.camera_of_image, rec.poses, rec.points, fit_tracks,
                        MVSConfig())
    t_dense = time.perf_counter() - t0
    rel, n_obs = [], 0
    for i, d in dense.depth.items():
        uv, z = sparse_depths(rec, i, held_tracks)
        n_obs += z.size
        dz = _sample_nearest(d, uv)
        ok = dz > 0
        rel.append(np.abs(dz[ok] - z[ok]) / z[ok])
    rel = np.concatenate(rel) if rel else np.zeros(0)
    n = len(dense.depth)
    h, w = res.images.images[0].shape[:2]
    print(f"{name:9s} {rec.num_registered:3d}/{len(rec.names):3d} reg, {w}x{h}: held-out median rel error "
          f"{100 * np.median(rel):.2f} % (within 5 %: {100 * np.mean(rel < 0.05):.1f} %), confident at "
          f"{100 * rel.size / max(n_obs, 1):.1f} % of {n_obs} held-out obs; sparse {t_sparse:.1f} s, dense "
          f"{t_dense:.1f} s ({t_dense / max(n, 1):.2f} s/frame, ratio dense/sparse {t_dense / t_sparse:.2f}); "
          f"no depth: {len(dense.skipped)}", flush=True)
    gt_file = DATA / folder.split("/")[0] / "transforms.json"
    if name.startswith(CALIBRATED_PREFIXES) and gt_file.is_file():  # calibrated cameras, not SfM
        from glob3r_ns.evaluation.ground_truth import load_transforms_json

        print(f"{'':9s} {gt_surface(res, dense, load_transforms_json(gt_file))}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads, sparse and dense alike")
    ap.add_argument("--no-synthetic", action="store_true")
    args = ap.parse_args()
    import cv2

    # The sparse stage runs OpenCV (SIFT, matching) besides torch: without this, OpenCV used every
    # core in the sparse stage while torch was held to --threads in the dense one.
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}, OpenCV threads {cv2.getNumThreads()}, device cpu")
    if not args.no_synthetic:
        synthetic(320)
    for name in (ALIASES.get(n, n) for n in args.sets):
        if name in SETS and (DATA / SETS[name]).is_dir():
            real(name, SETS[name], args.size)
        else:
            print(f"{name}: not a posed set under {DATA}, skipped")


if __name__ == "__main__":
    main()
