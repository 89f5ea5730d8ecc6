"""Ours against COLMAP (incremental and global mapping, through pycolmap) on every posed real set.

    .venv/bin/python benchmarks/bench_reconstruct.py [--sets tum_fr3_long_office ...] [--methods ...]
        [--json ROWS.json] [--poses DIR]

Sets are discovered from ``../shared/data``: every folder with a ground-truth ``transforms.json``;
its images are the folder its frames' ``file_path`` point into. Methods: ``ours`` (default
``window_mode="auto"``, which prints its choice), ``ours-sequential`` and ``ours-exhaustive``
(the two explicit modes), ``colmap`` (incremental mapping) and ``glomap`` (COLMAP's global
mapper).

Fairness: every method runs in a fresh subprocess on the same image files, uncalibrated with one
shared camera of unknown focal, with 2 CPU threads. The clock starts after the method's imports
(the COLMAP workers never import torch, so their time and peak memory do not include it; ours are
charged for nothing before reading the first image either). Feature budgets: ours 2000 SIFT
features per image on a copy of at most 512 px (with the opt-in fine observations,
``ClassicalFrontendConfig`` ``fine_*``, also up to 1000 features finer than that copy holds at
working resolution for the final refinement), COLMAP 8192 SIFT features at up to 3200 px with
exhaustive matching (its defaults). Bytecode: our package is compiled before the workers start,
as an installed package is (pip compiles on install, Python on a first import unless
PYTHONDONTWRITEBYTECODE is set, as it is on our machines); otherwise every worker would compile
the modules it imports lazily inside its timed run (``make setup`` compiles the environment's).
Dense depth is not computed for ours here (COLMAP computes none either).

Scores: registration, AUC@30 and AUC@5 (max of relative-rotation and translation-direction error
over all pairs, unregistered images counting as failures), RRA@1, RTA@1, focal error, and for ours
the focal's formal standard deviation (``intrinsics.focal_uncertainty``: the profile of our final
adjustment's cost, computed after the clock stops and after peak memory is read; "flat" where the
data do not fix the focal to 16 %): a focal error within a few sigma of COLMAP's is a tie. Ends with
ratios against COLMAP measured in the same run, and flags a mode that collapses (AUC@30 below 0.9
of the better COLMAP) without the run itself saying so (exit status or warnings).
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
OURS = {"ours": "auto", "ours-sequential": "sequential", "ours-exhaustive": "exhaustive"}
METHODS = (*OURS, "colmap", "glomap")


def discover_sets(data: Path = DATA) -> dict[str, Path]:
    """set name -> image folder, for every folder of ``data`` with a ground-truth transforms.json."""
    sets: dict[str, Path] = {}
    if not data.is_dir():
        return sets
    for folder in sorted(p for p in data.iterdir() if p.is_dir()):
        gt = folder / "transforms.json"
        if not gt.is_file():
            continue
        frames = json.loads(gt.read_text()).get("frames", [])
        if not frames:
            continue
        sets[folder.name] = folder / Path(frames[0]["file_path"]).parent
    return sets


def _worker(method: str, image_dir: Path) -> dict:
    """Run one method in this process; return poses, focal and seconds as JSON-able values."""
    import resource

    info: dict = {}
    if method in OURS:
        import torch

        from glob3r_ns.pipeline import PipelineConfig, reconstruct

        torch.set_num_threads(2)
        config = PipelineConfig(window_mode=OURS[method], depth=False)  # poses only, as COLMAP
        t0 = time.perf_counter()
        res = reconstruct(image_dir, None, config)
        seconds = time.perf_counter() - t0
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        rec = res.reconstruction
        names, poses = rec.names, rec.poses
        focal = (rec.cameras.params[rec.camera_of_image, 0] / res.images.scales).tolist()
        stages = res.timings
        info["mode"] = res.plan.mode
        if res.loops is not None:  # loop windows planned, long-range pairs verified, kept as edges
            info["loops"] = [res.loops.num_windows, len(res.loops.verified), len(res.loops.kept)]
        if getattr(res, "warnings", None):
            info["warnings"] = list(res.warnings)
        info["diagnostics"] = {k: float(v) for k, v in res.diagnostics.items()}
        # how well the data fix the focal (after the clock: not part of the run's time)
        from glob3r_ns.intrinsics import focal_uncertainty

        if rec.num_registered >= 2:
            sigma = focal_uncertainty(rec.poses, rec.cameras, rec.camera_of_image, rec.points, rec.tracks,
                                      config.refinement.ba)
            if not np.isnan(sigma):  # NaN: no finite cost to profile; inf (flat) is written as None
                info["focal_sigma"] = None if np.isinf(sigma) else sigma
    else:
        from glob3r_ns.evaluation.colmap_baseline import run_colmap

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            r = run_colmap(image_dir, Path(tmp), "incremental" if method == "colmap" else "global", num_threads=2)
            seconds = time.perf_counter() - t0
        peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        names, poses = r.names, r.poses
        focal = r.cameras.params[r.camera_of_image, 0].tolist()
        stages = r.timings
    return {
        "names": list(names),
        "R": poses.R.tolist(),
        "t": poses.t.tolist(),
        "registered": poses.registered.tolist(),
        "focal": focal,
        "seconds": seconds,
        "stages": stages,
        "peak_mb": peak_mb,
        **info,
    }


def run_worker(script: str, method: str, image_dir: Path, timeout: float | None) -> dict:
    """``script --worker method --image-dir image_dir`` in a fresh process: the JSON its worker
    prints last, or {"error": ...} when it fails or times out (also used by bench_unposed.py)."""
    try:
        out = subprocess.run(
            [sys.executable, script, "--worker", method, "--image-dir", str(image_dir)],
            capture_output=True,
            text=True,
            check=False,
            timeout=timeout,
        )
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    if out.returncode != 0:
        tail = out.stderr.strip().splitlines()[-1:] or ["(no message)"]
        return {"error": f"exit {out.returncode}: {tail[0][:200]}", "stderr": out.stderr[-3000:]}
    return json.loads(out.stdout.strip().splitlines()[-1])


def check_sets(available: dict[str, Path], requested: list[str], kind: str) -> None:
    """Exit with a message naming the folder when there is no set of this ``kind`` ("posed",
    "unposed") or a requested one is not among them."""
    if not available:
        sys.exit(f"no {kind} set under {DATA}: this benchmark needs ../shared/data beside the repository")
    unknown = [s for s in requested if s not in available]
    if unknown:
        sys.exit(f"unknown set(s) {unknown}; {kind} sets under {DATA}: {', '.join(available)}")


def main() -> None:
    sets = discover_sets()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", nargs="+", default=list(sets), help=f"default: every posed set ({', '.join(sets)})")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per run before it counts as failed")
    ap.add_argument("--worker", choices=METHODS, help=argparse.SUPPRESS)
    ap.add_argument("--image-dir", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--json", type=Path, help="also write all rows to this JSON file")
    ap.add_argument("--poses", type=Path, help="also write each run's poses to DIR/SET__METHOD.json "
                    "(names, world-to-camera R and t, registered, focal in pixels of the set's images)")
    ap.add_argument("--from-json", type=Path, help="only print the ratios of rows a run wrote with --json")
    args = ap.parse_args()
    if args.from_json:
        rows = json.loads(args.from_json.read_text())
        print_ratios(rows, list(dict.fromkeys(r["set"] for r in rows)))
        return
    if args.worker:
        print(json.dumps(_worker(args.worker, args.image_dir)))
        return
    check_sets(sets, args.sets, "posed")
    import compileall

    # bytecode as an installed package has it (the docstring's "Bytecode"), before any worker
    compileall.compile_dir(Path(__file__).resolve().parents[1] / "glob3r_ns", quiet=1)

    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.evaluation.metrics import pose_metrics
    from glob3r_ns.types import Poses

    rows = []
    header = (
        f"{'set':<26}{'method':<16}{'mode':<11}{'reg':>8}{'AUC@30':>8}{'AUC@5':>7}{'RRA@1':>7}{'RTA@1':>7}"
        f"{'focal%':>8}{'+-sig%':>8}{'sec':>8}{'MB':>7}  loops (windows/verified/kept)"
    )
    print(header)
    print("-" * len(header), flush=True)
    for key in args.sets:
        image_dir = sets[key]
        gt = load_ground_truth(DATA / key / "transforms.json")
        for method in args.methods:
            r = run_worker(__file__, method, image_dir, args.timeout)
            if "error" in r:
                rows.append({"set": key, "method": method, "error": r["error"], "auc30": 0.0})
                print(f"{key:<26}{method:<16}FAILED: {r['error']}", flush=True)
                continue
            if args.poses:
                args.poses.mkdir(parents=True, exist_ok=True)
                keep = ("names", "R", "t", "registered", "focal")
                (args.poses / f"{key}__{method}.json").write_text(json.dumps({k: r[k] for k in keep}))
            poses = Poses(np.array(r["R"]), np.array(r["t"]), np.array(r["registered"], dtype=bool))
            m = pose_metrics(r["names"], poses, gt, focal_pred=np.array(r["focal"]))
            row = {
                "set": key,
                "method": method,
                "seconds": r["seconds"],
                "peak_mb": r["peak_mb"],
                "stages": r["stages"],
                **{k: r[k] for k in ("mode", "loops", "warnings", "diagnostics", "focal_sigma") if k in r},
                **{
                    k: getattr(m, k)
                    for k in ("num_registered", "num_images", "auc30", "auc5", "rra1", "rta1", "focal_error")
                },
            }
            rows.append(row)
            loops = "/".join(map(str, r["loops"])) if "loops" in r else ""
            sig = "" if "focal_sigma" not in r else ("flat" if r["focal_sigma"] is None else f"{100 * r['focal_sigma']:.2f}")
            print(
                f"{key:<26}{method:<16}{r.get('mode', ''):<11}{m.num_registered:>4}/{m.num_images:<3}"
                f"{m.auc30:>8.3f}{m.auc5:>7.3f}{m.rra1:>7.3f}{m.rta1:>7.3f}{100 * m.focal_error:>8.2f}{sig:>8}"
                f"{r['seconds']:>8.1f}{r['peak_mb']:>7.0f}  {loops}",
                flush=True,
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print_ratios(rows, args.sets)


def _auc_ratio(auc: float, best: float) -> str:
    """auc / best to three decimals; "inf" where COLMAP's AUC@30 is 0 (e.g. it registered 2 of 51)."""
    return f"{auc / best:.3f}" if best > 0 else ("inf" if auc > 0 else "nan")


def print_ratios(rows: list[dict], sets: list[str]) -> None:
    """The per-set ratios against COLMAP measured in the same run (rows: as ``--json`` writes)."""
    print()
    for key in sets:
        by = {r["method"]: r for r in rows if r["set"] == key}
        if not by:
            continue
        best = max((by[m]["auc30"] for m in ("colmap", "glomap") if m in by), default=float("nan"))
        parts = []
        for method in OURS:
            if method not in by or not np.isfinite(best):  # no COLMAP method in this run: no ratio
                continue
            auc = by[method]["auc30"]
            flag = ""
            said = [w for w in by[method].get("warnings", []) if not w.startswith("intrinsics:")]
            if auc < 0.9 * best and not said and "error" not in by[method]:
                flag = " COLLAPSED SILENTLY"
            parts.append(f"{method} AUC@30/best-COLMAP {_auc_ratio(auc, best)}{flag}")
        explicit = [by[m]["auc30"] for m in ("ours-sequential", "ours-exhaustive") if m in by]
        if "ours" in by and explicit:
            parts.append(f"auto - better explicit mode {by['ours']['auc30'] - max(explicit):+.3f}")
        if "ours" in by and "colmap" in by and "seconds" in by["ours"] and "seconds" in by["colmap"]:
            parts.append(f"time ours/COLMAP {by['ours']['seconds'] / by['colmap']['seconds']:.2f}")
        if "ours" in by and "focal_error" in by["ours"]:
            colmap_focal = [by[m]["focal_error"] for m in ("colmap", "glomap") if "focal_error" in by.get(m, {})]
            if colmap_focal:
                sigma = by["ours"].get("focal_sigma", float("nan"))
                sig = "flat" if sigma is None else f"{100 * sigma:.2f}%"
                parts.append(
                    f"focal err ours {100 * by['ours']['focal_error']:.2f}% (sigma {sig}) / COLMAP {100 * min(colmap_focal):.2f}%"
                )
        if parts:
            print(f"ratios {key} | " + " | ".join(parts))


if __name__ == "__main__":
    main()
