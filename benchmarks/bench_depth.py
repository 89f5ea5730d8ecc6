"""Dense depth (multi-view stereo after BA): accuracy, consistency with held-out points, time.

    .venv/bin/python benchmarks/bench_depth.py [--sets herzjesu fountain ...] [--size 512] [--threads 1]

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
3. Time: the sparse reconstruction and the dense depth of each set (dense time includes the
   consistency check), and seconds per frame; the target is herzjesu (25 images at 512 px):
   dense no longer than sparse. Both run in this process with the same torch thread count.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SETS = {
    "herzjesu": "strecha_herz_jesus_p25_x4/images",
    "fountain": "strecha_fountain_p11_x4/images",
    "entry": "strecha_entry_p10/images",
    "tum": "tum_fr3_long_office/rgb",
    "dtu": "dtu_scan65/images",
    "lego": "nerf_synthetic_lego/train",
    "kitti": "kitti_short_straight/images",
    "rpy": "tum_fr1_rpy/images",
}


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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sets", nargs="*", default=list(SETS))
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-synthetic", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch threads {args.threads}, device cpu")
    if not args.no_synthetic:
        synthetic(320)
    for name in args.sets:
        if (DATA / SETS[name]).is_dir():
            real(name, SETS[name], args.size)
        else:
            print(f"{name}: {DATA / SETS[name]} missing, skipped")


if __name__ == "__main__":
    main()
