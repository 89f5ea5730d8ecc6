"""Benchmark our bundle adjustment against Ceres (pycolmap.BundleAdjuster) on the same problems.

Same cameras (SIMPLE_RADIAL, shared), points, observations, robust loss, refined parameters
(focal + k1, principal point fixed), gauge fixing of the same kind (one pose + one translation
coordinate held; COLMAP's TWO_CAMS_FROM_WORLD may pick other images, the cost is gauge-invariant),
stopping tolerances (function 1e-6, parameter 1e-8, gradient 1e-10, 100 iterations) and thread
count, and the same stopping rule (the function tolerance is tested on every step computed,
accepted or not, in both). Both times are whole calls from the problem to the result: Ceres' is
building the problem (``create_default_bundle_adjuster``) and ``solve()``, printed beside
``solve()`` alone; ours is the whole ``bundle_adjust`` call (its set-up and conversions included).
Each solver runs ``--repeats`` times, alternating with the other on the same problem. Two times
are reported for each: the *cold* first call on the problem (for ours: no buffers kept from an
earlier call: the kept-buffer cache is cleared before it), and
the fastest (*warm*) of the repeats (the machine's speed drifts by tens of percent over minutes;
alternating and taking the minimum keeps that ratio fair). Prints a table and one line of median
ratios, cold and warm.

    python benchmarks/bench_ba.py                       # CPU, 20..500 cameras
    python benchmarks/bench_ba.py --sizes 20 50 --threads 1
    python benchmarks/bench_ba.py --device cuda --sizes 200   # CPU vs CUDA check of our solver
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from glob3r_ns import bundle_adjustment
from glob3r_ns.bundle_adjustment import BAConfig, bundle_adjust
from tests.test_bundle_adjustment import make_scene, perturb

LOSSES = {
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "huber": pycolmap.LossFunctionType.HUBER,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
    "trivial": pycolmap.LossFunctionType.TRIVIAL,
}


def to_colmap(poses, cameras, points, tracks) -> pycolmap.Reconstruction:
    """A pycolmap reconstruction holding exactly our problem (one SIMPLE_RADIAL camera)."""
    rec = pycolmap.Reconstruction()
    fx, _, cx, cy, k1 = cameras.params[0, :5]
    w, h = cameras.sizes[0]
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="SIMPLE_RADIAL", width=int(w), height=int(h), params=[fx, cx, cy, k1], camera_id=1
        )
    )
    order = np.argsort(tracks.image_ids, kind="stable")
    idx_in_image = np.empty(tracks.num_observations, np.int64)
    for i in range(poses.R.shape[0]):
        obs = order[tracks.image_ids[order] == i]
        idx_in_image[obs] = np.arange(obs.shape[0])
        image = pycolmap.Image(name=f"{i:05d}", keypoints=tracks.uv[obs], camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(np.concatenate([poses.R[i], poses.t[i][:, None]], 1))
        )
    by_point = np.argsort(tracks.point_ids, kind="stable")
    starts = np.searchsorted(tracks.point_ids[by_point], np.arange(tracks.num_points + 1))
    for p in range(tracks.num_points):
        obs = by_point[starts[p] : starts[p + 1]]
        track = pycolmap.Track()
        for o in obs:
            track.add_element(int(tracks.image_ids[o]) + 1, int(idx_in_image[o]))
        rec.add_point3D(points[p], track)
    return rec


def run_ceres(rec: pycolmap.Reconstruction, cfg: BAConfig, threads: int):
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = cfg.refine_focal
    options.refine_principal_point = cfg.refine_principal_point
    options.refine_extra_params = cfg.refine_distortion
    options.print_summary = False
    options.ceres.loss_function_type = LOSSES[cfg.loss]
    options.ceres.loss_function_scale = cfg.loss_scale_px
    so = options.ceres.solver_options
    so.max_num_iterations = cfg.max_iterations
    so.function_tolerance = cfg.function_tolerance
    so.gradient_tolerance = cfg.gradient_tolerance
    so.parameter_tolerance = cfg.parameter_tolerance
    so.num_threads = threads
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    t0 = time.perf_counter()
    adjuster = pycolmap.create_default_bundle_adjuster(options, config, rec)  # builds the ceres::Problem
    t1 = time.perf_counter()
    summary = adjuster.solve()
    t2 = time.perf_counter()
    cs = summary.ceres_summary
    its = cs.num_successful_steps + cs.num_unsuccessful_steps
    return t2 - t0, t2 - t1, cs.final_cost, cs.initial_cost, its


def run_ours(poses, cameras, cam_of_image, points, tracks, cfg: BAConfig):
    t0 = time.perf_counter()
    res = bundle_adjust(poses, cameras, cam_of_image, points, tracks, cfg)
    if cfg.device.startswith("cuda"):
        torch.cuda.synchronize()
    return time.perf_counter() - t0, res


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[20, 50, 100, 200, 500])
    parser.add_argument("--points-per-image", type=int, default=60)
    parser.add_argument("--views-per-point", type=int, default=8)
    parser.add_argument("--noise-px", type=float, default=0.5)
    parser.add_argument("--loss", default="cauchy", choices=list(LOSSES))
    parser.add_argument("--loss-scale", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=1, help="threads for both Ceres and torch")
    parser.add_argument("--device", default="cpu", help="'cuda': compare our solver on CPU and CUDA")
    parser.add_argument(
        "--repeats", type=int, default=3, help="alternating runs of each solver (fastest kept)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = BAConfig(loss=args.loss, loss_scale_px=args.loss_scale, num_threads=args.threads)

    if args.device != "cpu":
        print(
            f"{'cams':>5} {'obs':>8} {'cpu s':>8} {'cpu cost':>12} {'cuda s':>8} {'cuda cost':>12} {'max |dX|':>9}"
        )
        for n in args.sizes:
            scene = make_scene(
                n, args.points_per_image, args.views_per_point, args.noise_px, k1=-0.05, seed=n
            )
            start = perturb(scene, seed=n + 1)
            t_cpu, r_cpu = run_ours(*start[:2], scene.camera_of_image, start[2], scene.tracks, cfg)
            gpu_cfg = BAConfig(loss=args.loss, loss_scale_px=args.loss_scale, device=args.device)
            run_ours(*start[:2], scene.camera_of_image, start[2], scene.tracks, gpu_cfg)  # warm-up
            t_gpu, r_gpu = run_ours(*start[:2], scene.camera_of_image, start[2], scene.tracks, gpu_cfg)
            dX = np.abs(r_cpu.points - r_gpu.points).max()
            print(
                f"{n:5d} {scene.tracks.num_observations:8d} {t_cpu:8.3f} {r_cpu.final_cost:12.4f} "
                f"{t_gpu:8.3f} {r_gpu.final_cost:12.4f} {dX:9.2e}"
            )
        return

    header = (
        f"{'cams':>5} {'points':>7} {'obs':>8} {'ceres cold':>10} {'warm':>7} {'solve':>7} {'ceres cost':>12} "
        f"{'it':>3} {'ours cold':>9} {'warm':>7} {'ours cost':>12} {'it':>3} {'cost ratio':>10} "
        f"{'cold ratio':>10} {'warm ratio':>10}"
    )
    print(header)
    cost_ratios, time_ratios, solve_ratios, cold_ratios = [], [], [], []
    for n in args.sizes:
        scene = make_scene(n, args.points_per_image, args.views_per_point, args.noise_px, k1=-0.05, seed=n)
        poses, cameras, points = perturb(scene, seed=n + 1)
        t_c = t_s = t_o = float("inf")
        cold_c = cold_o = None
        for _ in range(max(1, args.repeats)):
            rec = to_colmap(poses, cameras, points, scene.tracks)  # Ceres refines it in place
            t, ts, cost_c, init_c, it_c = run_ceres(rec, cfg, args.threads)
            cold_c = t if cold_c is None else cold_c
            t_c, t_s = min(t_c, t), min(t_s, ts)
            if cold_o is None:
                bundle_adjustment._workspace_cache.clear()  # cold: no buffers kept from an earlier call
            t, res = run_ours(poses, cameras, scene.camera_of_image, points, scene.tracks, cfg)
            cold_o = t if cold_o is None else cold_o
            t_o = min(t_o, t)
        if abs(init_c - res.initial_cost) > 1e-6 * init_c:
            print(f"warning: initial costs differ (ceres {init_c:.6g}, ours {res.initial_cost:.6g})")
        cost_ratios.append(res.final_cost / cost_c)
        time_ratios.append(t_o / t_c)
        solve_ratios.append(t_o / t_s)
        cold_ratios.append(cold_o / cold_c)
        print(
            f"{n:5d} {scene.tracks.num_points:7d} {scene.tracks.num_observations:8d} {cold_c:10.3f} {t_c:7.3f} "
            f"{t_s:7.3f} {cost_c:12.4f} {it_c:3d} {cold_o:9.3f} {t_o:7.3f} {res.final_cost:12.4f} "
            f"{res.iterations:3d} {cost_ratios[-1]:10.5f} {cold_ratios[-1]:10.3f} {time_ratios[-1]:10.3f}"
        )
    print(
        f"ours/ceres: final cost ratio median {np.median(cost_ratios):.5f} (max {max(cost_ratios):.5f}), "
        f"cold (first call) time ratio median {np.median(cold_ratios):.3f} (max {max(cold_ratios):.3f}), "
        f"warm (fastest of {max(1, args.repeats)} alternating runs) median {np.median(time_ratios):.3f} "
        f"(max {max(time_ratios):.3f}; against Ceres' solve() alone {np.median(solve_ratios):.3f}, "
        f"max {max(solve_ratios):.3f}), threads={args.threads}"
    )


if __name__ == "__main__":
    main()
