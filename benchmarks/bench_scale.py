"""Long sequences and loops: a closed synthetic orbit at several lengths, and tum_fr1_rpy.

    .venv/bin/python benchmarks/bench_scale.py [--frames 100 400 800] [--size 320 240]
        [--rpy] [--colmap] [--work /tmp/glob3r_scale]

Synthetic: the 'ring' scene filmed by one closed 360-degree orbit of N frames (consecutive
frames 360 / N degrees apart; the last frame is next to the first, so the loop must close).
Rendered once per N into ``--work`` (reused by later runs), then reconstructed with default
options but dense depth off (poses are measured here; COLMAP computes no depth either) in a
fresh subprocess, so that time and peak RSS are per run. Reported: registered,
AUC@30, the first-to-last-frame error (relative rotation and translation direction between
frame 0 and frame N-1, in degrees: a seam shows here), seconds per frame, peak RSS, loops
(windows / verified loop pairs / kept), the frames the global stages solved (``global``: all, or
``PipelineConfig.max_global_images`` of a longer sequence), and the growth ratio of the time per frame against
the shortest run. ``--resume-frames N`` kills a run of the N-frame orbit (SIGKILL once half of its windows are
cached), resumes it, and prints the largest pose difference against an uninterrupted run and
the resumed run's frontend time against the uninterrupted run's share of the windows left.
``--rpy`` adds ``../shared/data/tum_fr1_rpy`` (238 frames, many revisits),
with COLMAP incremental on the same images in the same run when ``--colmap`` is given.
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


def _render(folder: Path, n: int, width: int, height: int) -> Path:
    from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

    if not (folder / "transforms.json").exists():
        cfg = SyntheticConfig(
            num_images=n, width=width, height=height, arc_deg=360.0, scene="ring", supersample=1
        )
        write_scene(render_scene(cfg), folder)
    return folder / "images"


def _worker(
    method: str, image_dir: Path, pose_graph_pass: bool = False, cache_dir: Path | None = None
) -> dict:
    import resource

    import torch

    torch.set_num_threads(2)
    t0 = time.perf_counter()
    loops = global_frames = None
    if method == "ours":
        from glob3r_ns.loops import LoopConfig
        from glob3r_ns.pipeline import PipelineConfig, reconstruct

        cfg = PipelineConfig(
            loops=LoopConfig(pose_graph_pass=pose_graph_pass), cache_dir=cache_dir, depth=False
        )
        res = reconstruct(image_dir, None, cfg)
        rec = res.reconstruction
        names, poses, stages = rec.names, rec.poses, res.timings
        focal = (rec.cameras.params[rec.camera_of_image, 0] / res.images.scales).tolist()
        if res.loops is not None:
            loops = [res.loops.num_windows, len(res.loops.verified), len(res.loops.kept)]
        global_frames = res.global_frames
    else:
        from glob3r_ns.evaluation.colmap_baseline import run_colmap

        with tempfile.TemporaryDirectory() as tmp:
            r = run_colmap(image_dir, Path(tmp), "incremental")
        names, poses, stages = r.names, r.poses, r.timings
        focal = r.cameras.params[r.camera_of_image, 0].tolist()
    return {
        "focal": focal,
        "names": list(names),
        "R": poses.R.tolist(),
        "t": poses.t.tolist(),
        "registered": poses.registered.tolist(),
        "seconds": time.perf_counter() - t0,
        "stages": stages,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "loops": loops,
        "global_frames": global_frames,
    }


def _command(method: str, image_dir: Path, pose_graph_pass: bool, cache_dir: Path | None) -> list[str]:
    extra = ["--pose-graph-pass"] if pose_graph_pass else []
    extra += ["--cache-dir", str(cache_dir)] if cache_dir is not None else []
    return [sys.executable, __file__, "--worker", method, "--image-dir", str(image_dir), *extra]


def _run(method: str, image_dir: Path, pose_graph_pass: bool = False, cache_dir: Path | None = None) -> dict:
    out = subprocess.run(
        _command(method, image_dir, pose_graph_pass, cache_dir), capture_output=True, text=True, check=False
    )
    if out.returncode != 0:
        raise RuntimeError(f"{method} on {image_dir} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _score(r: dict, gt_path: Path) -> dict:
    from glob3r_ns.evaluation.ground_truth import load_ground_truth
    from glob3r_ns.evaluation.metrics import pairwise_errors, pose_metrics
    from glob3r_ns.types import Poses

    gt = load_ground_truth(gt_path)
    poses = Poses(np.array(r["R"]), np.array(r["t"]), np.array(r["registered"], dtype=bool))
    m = pose_metrics(r["names"], poses, gt, focal_pred=np.array(r["focal"]))
    e = pairwise_errors(r["names"], poses, gt)
    last = int(np.flatnonzero((e.i == 0) & (e.j == len(gt) - 1))[0])
    n = len(r["names"])
    return {
        "registered": f"{m.num_registered}/{m.num_images}",
        "auc30": m.auc30,
        "auc5": m.auc5,
        "focal_error": m.focal_error,
        "first_last_rot_deg": float(e.rotation_deg[last]),
        "first_last_trans_deg": float(e.translation_deg[last]),
        "sec_per_frame": r["seconds"] / n,
        "seconds": r["seconds"],
        "peak_mb": r["peak_mb"],
        "loops": r["loops"],
        "global_frames": r.get("global_frames"),
        "stages": r["stages"],
    }


def _frontend_seconds(r: dict) -> float:
    return sum(
        v for k, v in r["stages"].items() if k.startswith("frontend") or k in ("retrieval", "loop windows")
    )


def _resume(image_dir: Path, work: Path, pose_graph_pass: bool) -> None:
    """Kill a run (SIGKILL) once half of its sequential windows are cached, resume it, and compare
    with an uninterrupted run: pose difference and the resumed run's frontend time against the
    uninterrupted one's share of the windows that were left."""
    import shutil
    import signal

    for name in ("resume_full", "resume_killed"):
        shutil.rmtree(work / name, ignore_errors=True)
    full = _run("ours", image_dir, pose_graph_pass, work / "resume_full")
    total = len(list((work / "resume_full").glob("*.pkl")))
    killed_dir = work / "resume_killed"
    proc = subprocess.Popen(
        _command("ours", image_dir, pose_graph_pass, killed_dir),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    while proc.poll() is None and len(list(killed_dir.glob("*.pkl"))) < total // 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = len(list(killed_dir.glob("*.pkl")))
    resumed = _run("ours", image_dir, pose_graph_pass, killed_dir)
    diff = max(float(np.abs(np.array(full[k]) - np.array(resumed[k])).max()) for k in ("R", "t"))
    same_reg = full["registered"] == resumed["registered"]
    expected = _frontend_seconds(full) * (total - done) / max(total, 1)
    print(
        f"resume: killed with {done}/{total} windows cached; poses max |diff| {diff:.2e} "
        f"(registered equal: {same_reg}); frontend+retrieval s: uninterrupted {_frontend_seconds(full):.1f}, "
        f"resumed {_frontend_seconds(resumed):.1f}, its share of the windows left {expected:.1f} "
        f"(ratio {_frontend_seconds(resumed) / max(expected, 1e-9):.2f}); total s {full['seconds']:.1f} -> "
        f"{resumed['seconds']:.1f}",
        flush=True,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", nargs="*", type=int, default=[100, 400, 800])
    ap.add_argument("--size", nargs=2, type=int, default=[320, 240], metavar=("W", "H"))
    ap.add_argument("--rpy", action="store_true", help="also run ../shared/data/tum_fr1_rpy")
    ap.add_argument("--colmap", action="store_true", help="run COLMAP incremental on tum_fr1_rpy too")
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "glob3r_scale")
    ap.add_argument("--json", type=Path, help="also write all rows to this JSON file")
    ap.add_argument("--pose-graph-pass", action="store_true", help="LoopConfig.pose_graph_pass on")
    ap.add_argument(
        "--resume-frames", type=int, help="also kill and resume a run of the orbit of this many frames"
    )
    ap.add_argument("--cache-dir", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--worker", choices=("ours", "colmap"), help=argparse.SUPPRESS)
    ap.add_argument("--image-dir", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.image_dir, args.pose_graph_pass, args.cache_dir)))
        return
    w, h = args.size
    header = (
        f"{'run':<22}{'reg':>9}{'AUC@30':>8}{'AUC@5':>7}{'1st-last R/t deg':>18}"
        f"{'focal%':>8}{'s/frame':>9}{'MB':>7}{'global':>8}  loops (windows/verified/kept)"
    )
    print(header)
    print("-" * len(header))
    rows = []

    def show(name: str, row: dict) -> None:
        rows.append({"run": name, **row})
        fl = f"{row['first_last_rot_deg']:.2f}/{row['first_last_trans_deg']:.2f}"
        print(
            f"{name:<22}{row['registered']:>9}{row['auc30']:>8.3f}{row['auc5']:>7.3f}{fl:>18}"
            f"{100 * row['focal_error']:>8.2f}{row['sec_per_frame']:>9.2f}{row['peak_mb']:>7.0f}{row['global_frames'] or 'all':>8}  {row['loops'] or '-'}",
            flush=True,
        )

    for n in args.frames:
        folder = args.work / f"ring_{n}_{w}x{h}"
        image_dir = _render(folder, n, w, h)
        show(f"orbit {n}", _score(_run("ours", image_dir, args.pose_graph_pass), folder / "transforms.json"))
    synthetic = [r for r in rows if r["run"].startswith("orbit")]
    if len(synthetic) > 1:
        base = synthetic[0]
        growth = [f"{r['run']}: {r['sec_per_frame'] / base['sec_per_frame']:.2f}" for r in synthetic[1:]]
        print(f"time per frame against {base['run']} | " + " | ".join(growth))
    if args.resume_frames:
        folder = args.work / f"ring_{args.resume_frames}_{w}x{h}"
        _resume(_render(folder, args.resume_frames, w, h), args.work, args.pose_graph_pass)
    if args.rpy:
        folder = DATA / "tum_fr1_rpy"
        if not folder.is_dir():
            sys.exit(f"no {folder}: --rpy needs ../shared/data beside the repository")
        for method in ("ours", "colmap") if args.colmap else ("ours",):
            show(
                f"tum_fr1_rpy {method}",
                _score(_run(method, folder / "images", args.pose_graph_pass), folder / "transforms.json"),
            )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
