"""Local executor against Ray with 2 workers: frontend stage time, whole-run time, overhead.

    .venv/bin/python benchmarks/bench_ray.py [--sets orbit400 tum_fr1_rpy] [--workers 2]
        [--depth] [--work /tmp/glob3r_ray] [--json out.json]

Sets: ``orbitN`` (``orbit400`` by default), the synthetic 'ring' scene filmed by a closed
360-degree orbit of N frames at 320x240 (rendered once into ``--work``, as in
``bench_scale.py``), and any set of ../shared/data by name (``tum_fr1_rpy``: 238 frames; its
``images/`` or ``rgb/`` folder). Each set is reconstructed twice with default
options, ``--executor local`` and ``--executor ray`` (a local Ray runtime of ``--workers`` CPUs
started for the run), each in a fresh subprocess. Dense depth is off unless ``--depth``.

Printed per set and executor: the frontend stage (retrieval, whose feature extraction is the
frontend's, plus the windows and loop windows), the Ray start (runtime and worker warm-up,
part of the run), the whole run, the ratio local / ray of both, the largest pose difference
between the two runs, and the Ray tasks: how many, and the overhead per task (the wall time of
a batch of empty tasks through the same executor, times the workers: the worker time a task
costs beyond its work) as a share of the frontend stage (tasks x overhead / (workers x stage)).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FRONTEND_STAGES = ("retrieval", "frontend (classical)", "loop windows")


def _render_orbit(folder: Path, n: int) -> Path:
    from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene

    if not (folder / "transforms.json").exists():
        cfg = SyntheticConfig(num_images=n, arc_deg=360.0, scene="ring", width=320, height=240, supersample=1)
        write_scene(render_scene(cfg), folder)
    return folder / "images"


def _noop(x):
    return x


def _worker(executor: str, image_dir: Path, workers: int, depth: bool) -> dict:
    from dataclasses import replace

    import torch

    from glob3r_ns.executor import make_executor
    from glob3r_ns.pipeline import PipelineConfig, load_images, run_pipeline

    torch.set_num_threads(workers)
    t0 = time.perf_counter()
    cfg = replace(PipelineConfig(), depth=depth, executor=executor, ray_num_cpus=workers)
    images = load_images(image_dir, cfg)
    t_load = time.perf_counter() - t0
    t1 = time.perf_counter()
    ex = make_executor(cfg.executor, cfg.ray_address, cfg.ray_num_cpus)
    t_start = time.perf_counter() - t1
    try:
        res = run_pipeline(images, cfg, executor=ex)
        stats = dataclasses.replace(ex.stats)  # before the empty tasks below
        noop = None
        if executor == "ray":
            n = 200
            t2 = time.perf_counter()
            ex.map(_noop, list(range(n)), batch=1)
            noop = (time.perf_counter() - t2) / n * ex.num_workers
    finally:
        ex.close()
    poses = res.reconstruction.poses
    return {
        "seconds": time.perf_counter() - t0,
        "load": t_load,
        "start": t_start,
        "stages": res.timings,
        "tasks": stats.tasks,
        "items": stats.items,
        "task_seconds": stats.task_seconds,
        "noop_task_seconds": noop,
        "R": poses.R.tolist(),
        "t": poses.t.tolist(),
        "registered": poses.registered.tolist(),
    }


def _run(executor: str, image_dir: Path, workers: int, depth: bool) -> dict:
    cmd = [sys.executable, __file__, "--worker", executor, "--image-dir", str(image_dir)]
    cmd += ["--workers", str(workers)] + (["--depth"] if depth else [])
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{executor} run on {image_dir} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="+", default=["orbit400", "tum_fr1_rpy"])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--depth", action="store_true")
    ap.add_argument("--work", type=Path, default=Path("/tmp/glob3r_ray"))
    ap.add_argument("--json", type=Path, help="also write every run's numbers here")
    ap.add_argument("--worker", choices=["local", "ray"], help=argparse.SUPPRESS)
    ap.add_argument("--image-dir", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(_worker(args.worker, args.image_dir, args.workers, args.depth)))
        return
    import numpy as np

    rows, runs = [], {}
    header = (
        f"{'set':<14}{'front loc':>10}{'front ray':>10}{'ratio':>7}{'run loc':>9}{'run ray':>9}{'ratio':>7}"
        f"{'ray start':>10}{'tasks':>7}{'ms/task':>8}{'overhead':>9}{'max dpose':>11}"
    )
    for name in args.sets:
        if name.startswith("orbit") and name[5:].isdigit():
            n = int(name[5:])
            image_dir = _render_orbit(args.work / f"ring_{n}_320x240", n)
        else:
            image_dir = next((DATA / name / d for d in ("images", "rgb") if (DATA / name / d).is_dir()), None)
            if image_dir is None:
                print(f"{name}: not found under {DATA}, skipped")
                continue
        local = _run("local", image_dir, args.workers, args.depth)
        ray = _run("ray", image_dir, args.workers, args.depth)
        front = {
            k: sum(r["stages"].get(s, 0.0) for s in FRONTEND_STAGES) for k, r in (("l", local), ("r", ray))
        }
        same_reg = local["registered"] == ray["registered"]
        diff = float(
            max(
                np.abs(np.array(local["R"]) - np.array(ray["R"])).max(),
                np.abs(np.array(local["t"]) - np.array(ray["t"])).max(),
            )
        )
        per_task = ray["noop_task_seconds"]
        share = ray["tasks"] * per_task / (args.workers * front["r"])
        runs[name] = {"local": local, "ray": ray}
        if args.json is not None:
            args.json.write_text(json.dumps(runs))
        rows.append(
            (
                name,
                front["l"],
                front["r"],
                local["seconds"],
                ray["seconds"],
                ray["start"],
                ray["tasks"],
                per_task,
                share,
                diff,
                same_reg,
            )
        )
        print(f"{header}\n{_row(rows[-1])}", flush=True)  # each set as soon as it is done
    print(f"\nlocal vs Ray ({args.workers} workers), dense depth {'on' if args.depth else 'off'}; seconds")
    print(header)
    for row in rows:
        print(_row(row))


def _row(row) -> str:
    name, fl, fr, sl, sr, start, tasks, per_task, share, diff, same_reg = row
    return (
        f"{name:<14}{fl:>10.1f}{fr:>10.1f}{fl / fr:>7.2f}{sl:>9.1f}{sr:>9.1f}{sl / sr:>7.2f}"
        f"{start:>10.1f}{tasks:>7d}{1000 * per_task:>8.1f}{100 * share:>8.1f}%{diff:>11.2g}"
        + ("" if same_reg else "  (registered sets differ)")
    )


if __name__ == "__main__":
    main()
