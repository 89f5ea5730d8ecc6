"""Does depth supervision help Gaussian splatting in a sparse-view setting? (issue 12)

    .venv/bin/python benchmarks/bench_splat.py --data OUT1 OUT2 ... [--steps 150] [--downscale 8]
    .venv/bin/python benchmarks/bench_splat.py --synthetic            # code path, exact depth

Each OUT is what ``ns-process-data glob3r --data IMAGES --output-dir OUT`` writes (our poses).
Protocol: frames sorted by name, test views ``[4::8]``, 8 training views spread over the
others; images at 1/``downscale`` (OUT/images_N); ``glob3r-splatfacto`` trained on the CPU with
the PyTorch reference rasteriser, once with the depth loss (``--depth-mult``) and once without
(``depth_loss_mult 0``), same seed, same seed points; prints the test-view PSNR of both and the
difference.

Depth: the depth maps of OUT (``depth/`` + ``confidence/``: ``ns-process-data glob3r`` with
dense depth on). When OUT has none, ``--sparse-depth`` (the default) supervises with the depth
of our own sparse points at the pixels that observe them (from ``OUT/sparse/0``, confidence 1
there and 0 elsewhere, DS-NeRF style); the table says which source each set used. Nothing is
written into OUT: the run's transforms, split and depth live in a temporary folder that links
OUT's image folders.

``--synthetic`` runs the same code on a small rendered scene whose depth is exact
(``glob3r_ns.synthetic``), as a check of the benchmark itself.

Timings are not reported: the shared machine is loaded and this measures quality only.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _sparse_depth(out: Path, work: Path, downscale: int, meta: dict) -> None:
    """Write the depth of OUT/sparse/0's points at the training resolution (mm) where glob3r-data
    looks for it at that downscale (work/depths_N/STEM.png, or work/depth/ at N = 1) and
    work/confidence_sparse/STEM.png; add the paths to ``meta``."""
    import cv2
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    by_name = {im.name: im for im in rec.images.values()}
    depth_dir = work / (f"depths_{downscale}" if downscale > 1 else "depth")
    depth_dir.mkdir()
    (work / "confidence_sparse").mkdir()
    for frame in meta["frames"]:
        name = Path(frame["file_path"]).name
        im = by_name[name]
        w = int(frame.get("w", meta.get("w")))
        h = int(frame.get("h", meta.get("h")))
        ws, hs = w // downscale, h // downscale
        depth = np.zeros((hs, ws), np.float64)
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        R, t = pose.rotation.matrix(), pose.translation
        for p in im.points2D:
            if not p.has_point3D():
                continue
            z = (R @ rec.points3D[p.point3D_id].xyz + t)[2]
            u, v = int(p.xy[0] / downscale), int(p.xy[1] / downscale)
            if z > 0 and 0 <= u < ws and 0 <= v < hs and (depth[v, u] == 0 or z < depth[v, u]):
                depth[v, u] = z
        stem = Path(name).stem + ".png"
        cv2.imwrite(str(depth_dir / stem), np.clip(np.round(depth * 1000), 0, 65535).astype(np.uint16))
        cv2.imwrite(str(work / "confidence_sparse" / stem), ((depth > 0) * 65535).astype(np.uint16))
        frame["depth_file_path"] = f"depth/{stem}"
        frame["depth_confidence_file_path"] = f"confidence_sparse/{stem}"
    meta["depth_unit_scale_factor"] = 1e-3


def prepare(out: Path, work: Path, downscale: int, num_train: int, sparse_depth: bool) -> tuple[Path, str]:
    """work/transforms_split.json (+ links to OUT's files) for the sparse-view protocol;
    returns (its path, the depth source)."""
    from glob3r_ns.evaluation.splat import sparse_view_split, write_split_transforms

    work.mkdir(parents=True)
    for entry in out.iterdir():
        if entry.name != "transforms.json" and not entry.name.startswith("transforms_"):
            (work / entry.name).symlink_to(entry.resolve())
    meta = json.loads((out / "transforms.json").read_text())
    has_depth = all("depth_file_path" in f for f in meta["frames"])
    if has_depth:
        source = "dataset (depth/ + confidence/)"
    elif sparse_depth:
        _sparse_depth(out, work, downscale, meta)
        source = "sparse points (sparse/0)"
    else:
        raise SystemExit(f"{out} has no depth; run ns-process-data glob3r with depth on, or pass --sparse-depth")
    (work / "transforms.json").write_text(json.dumps(meta))
    train, test = sparse_view_split([f["file_path"] for f in meta["frames"]], num_train)
    return write_split_transforms(work, train, test), source


def run_pair(split_json: Path, args) -> tuple[float, float]:
    """Mean test-view PSNR with and without the depth loss."""
    from glob3r_ns.evaluation.splat import splatfacto_config, test_view_psnr, train_splatfacto

    psnr = []
    for mult in (args.depth_mult, 0.0):
        cfg = splatfacto_config(
            split_json,
            depth_loss_mult=mult,
            steps=args.steps,
            max_init_points=args.max_points,
            seed=args.seed,
        )
        cfg.pipeline.datamanager.dataparser.downscale_factor = args.downscale
        run = train_splatfacto(cfg)
        psnr.append(float(np.mean(test_view_psnr(run.pipeline))))
    return psnr[0], psnr[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="*", default=[], help="ns-process-data glob3r outputs")
    parser.add_argument("--synthetic", action="store_true", help="a rendered scene with exact depth")
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--downscale", type=int, default=8, help="train on OUT/images_N")
    parser.add_argument("--num-train", type=int, default=8)
    parser.add_argument("--depth-mult", type=float, default=0.1)
    parser.add_argument("--max-points", type=int, default=1500, help="seed points kept")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sparse-depth", action=argparse.BooleanOptionalAction, default=True)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(2)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_splat_") as tmp:
        sets: list[tuple[str, Path, int]] = [(p.name, p, args.downscale) for p in args.data]
        if args.synthetic:
            from glob3r_ns.evaluation.splat import export_synthetic
            from glob3r_ns.synthetic import SyntheticConfig, render_scene

            scene = render_scene(SyntheticConfig(num_images=13, width=96, height=64, seed=3, supersample=1))
            sets.append(("synthetic", export_synthetic(scene, Path(tmp) / "synthetic"), 1))
        for name, out, downscale in sets:
            a = argparse.Namespace(**{**vars(args), "downscale": downscale})
            split_json, source = prepare(out, Path(tmp) / f"work_{name}", downscale, args.num_train, args.sparse_depth)
            with_d, without = run_pair(split_json, a)
            rows.append((name, source, with_d, without))
            print(f"{name:28s} depth: {source:32s} PSNR with {with_d:6.2f}  without {without:6.2f}  "
                  f"diff {with_d - without:+.2f} dB", flush=True)
    print(f"\nglob3r-splatfacto, {args.num_train} train views, test [4::8], {args.steps} steps, CPU reference rasteriser")
    print(f"{'set':28s} {'depth source':32s} {'with':>7s} {'without':>7s} {'diff':>7s}")
    for name, source, a, b in rows:
        print(f"{name:28s} {source:32s} {a:7.2f} {b:7.2f} {a - b:+7.2f}")
    if rows:
        diffs = [a - b for _, _, a, b in rows]
        print(f"mean difference (with - without depth loss): {np.mean(diffs):+.2f} dB; worst {min(diffs):+.2f} dB")


if __name__ == "__main__":
    main()
