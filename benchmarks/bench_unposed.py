"""Ours against COLMAP on the sets of ``../shared/data`` that have no ground-truth poses.

    .venv/bin/python benchmarks/bench_unposed.py [--sets vggt_kitchen ...] [--check-reference]

Sets are discovered from ``../shared/data``: every folder without a ``transforms.json`` whose
images are in it, in ``images/`` or in ``mapping/`` (hloc's layout). With no ground truth, the
reference is COLMAP incremental mapping with a camera per image size (``CameraMode.AUTO``, as for
a photo collection; ``run_colmap(single_camera=False)``) run in the same session, and each
registered image of ours gets the median over the other images registered by both of the
rotation difference between our relative rotation and COLMAP's. A reference is only as good as
COLMAP: ``--check-reference`` also runs COLMAP's global mapper and prints the same agreement
between the two COLMAP models (where they agree with each other, a large difference of ours is
ours). Every method runs in a fresh subprocess with 2 threads (the COLMAP worker never imports
torch), the clock started after the imports.

Printed per set: registered counts, the median over images and the largest of those
differences, how many images differ by more than 5 deg, our warnings, and the time ratio.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
METHODS = ("ours", "colmap", "glomap")


def discover_unposed(data: Path = DATA) -> dict[str, Path]:
    """set name -> image folder, for every folder of ``data`` without a ground-truth
    transforms.json that holds images (itself, ``images/`` or ``mapping/``)."""
    from glob3r_ns.image_io import find_images

    sets: dict[str, Path] = {}
    if not data.is_dir():
        return sets
    for folder in sorted(p for p in data.iterdir() if p.is_dir()):
        if (folder / "transforms.json").is_file():
            continue
        for sub in (folder / "images", folder / "mapping", folder):
            if sub.is_dir() and find_images(sub):
                sets[folder.name] = sub
                break
    return sets


def _worker(method: str, image_dir: Path) -> dict:
    import resource

    info: dict = {}
    if method == "ours":
        import torch

        from glob3r_ns.pipeline import PipelineConfig, reconstruct

        torch.set_num_threads(2)
        t0 = time.perf_counter()
        res = reconstruct(image_dir, None, PipelineConfig(depth=False))
        seconds = time.perf_counter() - t0
        names, poses = res.reconstruction.names, res.reconstruction.poses
        info["warnings"] = [w for w in res.warnings if not w.startswith("intrinsics:")]
    else:
        from glob3r_ns.evaluation.colmap_baseline import run_colmap

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            mapper = "incremental" if method == "colmap" else "global"
            r = run_colmap(image_dir, Path(tmp), mapper, num_threads=2, single_camera=False)
            seconds = time.perf_counter() - t0
        names, poses = r.names, r.poses
    return {
        "names": list(names),
        "R": poses.R.tolist(),
        "registered": poses.registered.tolist(),
        "seconds": seconds,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        **info,
    }


def agreement(a: dict, b: dict) -> dict[str, float]:
    """image name -> median over the images both register of the angle (deg) between a's and
    b's relative rotation to it; only images registered by both."""
    from glob3r_ns.geometry import rotation_angle_deg

    rb = {n: np.array(R) for n, R, ok in zip(b["names"], b["R"], b["registered"], strict=True) if ok}
    ra = {n: np.array(R) for n, R, ok in zip(a["names"], a["R"], a["registered"], strict=True) if ok}
    both = [n for n in ra if n in rb]
    out = {}
    for n in both:
        e = [
            float(rotation_angle_deg((ra[n] @ ra[m].T) @ (rb[n] @ rb[m].T).T))
            for m in both
            if m != n
        ]
        if e:
            out[n] = float(np.median(e))
    return out


def main() -> None:
    from bench_reconstruct import check_sets, run_worker  # the sibling benchmark's runner

    sets = discover_unposed()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=list(sets), help=f"default: every unposed set ({', '.join(sets)})")
    ap.add_argument("--check-reference", action="store_true", help="also run COLMAP's global mapper")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    ap.add_argument("--image-dir", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.image_dir)))
        return
    check_sets(sets, args.sets, "unposed")
    methods = ["colmap", "ours"] + (["glomap"] if args.check_reference else [])
    for key in args.sets:
        runs = {m: run_worker(__file__, m, sets[key], args.timeout) for m in methods}
        ref = runs["colmap"]
        if "error" in ref:
            print(f"{key}: COLMAP failed ({ref['error']}): no reference")
            continue
        n = len(ref["names"])
        for m in methods[1:]:
            r = runs[m]
            if "error" in r:
                print(f"{key:<18} {m:<7} FAILED: {r['error']}")
                continue
            d = np.array(list(agreement(r, ref).values()))
            said = len(r.get("warnings", []))
            print(
                f"{key:<18} {m:<7} registered {sum(r['registered'])}/{n} (COLMAP {sum(ref['registered'])}/{n}); "
                f"rotation difference to COLMAP per image: median {np.median(d):.2f} deg, max {d.max():.2f}, "
                f"{int((d > 5).sum())} above 5 deg; warnings {said}; time / COLMAP {r['seconds'] / ref['seconds']:.2f} "
                f"({r['seconds']:.1f} / {ref['seconds']:.1f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
