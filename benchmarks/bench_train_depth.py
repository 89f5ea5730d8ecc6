"""Does our dense depth help training? Depth-supervised vs plain, sparse views (issue 12).

    .venv/bin/python benchmarks/bench_train_depth.py --data OUT1 OUT2 ... [--seeds 0 1]
        [--nerf-iters 600] [--splat-steps 300] [--downscale 4] [--splat-downscale 8]
        [--methods nerfacto splatfacto] [--splat-sides shipped no-loss plain]

Each OUT is what ``ns-process-data glob3r --data IMAGES --output-dir OUT`` writes with dense
depth on (our poses, our depth). Protocol (as ``bench_splat.py``): frames sorted by name, test
views ``[4::8]``, 8 training views spread over the others, nerfacto on images at
1/``downscale``, splatfacto at 1/``splat-downscale`` (the CPU reference rasteriser); CPU, tiny
settings; both sides of a pair use the same seed, the same iterations and the same settings:

- nerfacto: ``glob3r-depth-nerfacto`` (``glob3r-nerfacto`` plus nerfstudio depth-nerfacto's
  DS-NeRF ray-termination loss on our depth; nothing else differs, see
  ``configs/method_configs.py``) vs ``glob3r-nerfacto``, both with the small model of
  ``PsnrConfig.tiny``.
- splatfacto: ``glob3r-splatfacto`` as shipped (seeded from ``dense_pc.ply`` plus the sparse points
  far from it, confidence-weighted depth loss) vs the same model without the depth loss (the same seeds, ``depth_loss_mult`` 0):
  the issue's "with vs without the depth loss"; and (``--splat-sides`` with ``plain``, on by
  default) plain splatfacto on the same data (seeded from ``sparse_pc.ply``, no depth loss).
  Densification starts at splatfacto's step 500, so runs of fewer steps keep the seed count
  (at most ``--max-points``, chosen by the dataparser's ``init_subsample``, the same rule on
  every side).

Printed per set and seed: mean test-view PSNR of each side and the differences (shipped - no
depth loss, shipped - plain); then the mean differences per set over seeds, the mean over sets
and the worst set. Timings are not reported (the shared machine is loaded; this measures
quality only).
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def nerfacto_config(split_json: Path, depth: bool, iters: int, seed: int, downscale: int):
    """glob3r-(depth-)nerfacto with PsnrConfig.tiny's model sizes, one-process data manager,
    camera optimiser off."""
    from glob3r_ns.configs.method_configs import glob3r_depth_nerfacto, glob3r_nerfacto
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig

    from glob3r_ns.evaluation.psnr import PsnrConfig

    tiny = PsnrConfig.tiny(iters)
    cfg = copy.deepcopy((glob3r_depth_nerfacto if depth else glob3r_nerfacto).config)
    dm = cfg.pipeline.datamanager
    target = dm._target if type(dm) is VanillaDataManagerConfig else VanillaDataManagerConfig()._target
    parser = dm.dataparser
    parser.data = split_json
    parser.downscale_factor = downscale
    parser.load_3D_points = False
    cfg.pipeline.datamanager = VanillaDataManagerConfig(
        _target=target,
        dataparser=parser,
        data=split_json,
        train_num_rays_per_batch=tiny.num_rays_per_batch,
        eval_num_rays_per_batch=tiny.num_rays_per_batch,
    )
    m = cfg.pipeline.model
    m.camera_optimizer.mode = "off"
    m.implementation = "torch"
    m.eval_num_rays_per_chunk = tiny.eval_num_rays_per_chunk
    m.num_levels, m.log2_hashmap_size, m.max_res = tiny.num_levels, tiny.log2_hashmap_size, tiny.max_res
    m.hidden_dim = m.hidden_dim_color = tiny.hidden_dim
    m.num_proposal_samples_per_ray = tuple(tiny.num_proposal_samples_per_ray)
    m.num_nerf_samples_per_ray = tiny.num_nerf_samples_per_ray
    m.proposal_net_args_list = [
        {**a, "log2_hashmap_size": tiny.proposal_log2_hashmap_size} for a in m.proposal_net_args_list
    ]
    cfg.data = split_json
    cfg.max_num_iterations = iters
    cfg.mixed_precision = False
    cfg.machine.device_type = "cpu"
    cfg.machine.seed = seed
    return cfg


def depth_units_check(out: Path, split_json: Path, downscale: int) -> dict[str, float]:
    """The depth depth-nerfacto is supervised with, against our sparse points, in nerfstudio's frame.

    For every training view: the points of ``OUT/sparse/0`` that it observes, moved by the
    parser's ``dataparser_transform`` and ``dataparser_scale``, their z in the parser's camera,
    and the depth nerfstudio's ``DepthDataset`` (``Glob3rDepthDataset``) loads at the observed
    pixel. Returns the median of depth / z, the median |depth / z - 1|, the fraction within 2 %,
    and the number of points compared (pixels with depth)."""
    import pycolmap
    from glob3r_ns.configs.method_configs import Glob3rDepthDataset
    from glob3r_ns.dataparsers.glob3r_dataparser import Glob3rDataParserConfig

    dpo = Glob3rDataParserConfig(data=split_json, downscale_factor=downscale, load_3D_points=False).setup()
    dpo = dpo.get_dataparser_outputs("train")
    dataset = Glob3rDepthDataset(dpo)
    transform, scale = dpo.dataparser_transform.double().numpy(), dpo.dataparser_scale
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    by_name = {im.name: im for im in rec.images.values()}
    ratios = []
    for k, path in enumerate(dpo.image_filenames):
        depth = dataset.get_metadata({"image_idx": k})["depth_image"][..., 0].numpy()
        c2w = dpo.cameras.camera_to_worlds[k].double().numpy()  # OpenGL axes: the camera looks down -z
        obs = [p for p in by_name[path.name].points2D if p.has_point3D()]
        if not obs:
            continue
        X = np.array([rec.points3D[p.point3D_id].xyz for p in obs]) @ transform[:, :3].T + transform[:, 3]
        z = -((scale * X - c2w[:, 3]) @ c2w[:, :3])[:, 2]
        uv = (np.array([p.xy for p in obs]) / downscale).astype(int)  # pixel centres at +0.5
        inside = (uv[:, 0] < depth.shape[1]) & (uv[:, 1] < depth.shape[0]) & (uv.min(1) >= 0)
        d = depth[uv[inside, 1], uv[inside, 0]]
        ratios.append(d[d > 0] / z[inside][d > 0])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    return {
        "median": float(np.median(r)) if r.size else float("nan"),
        "abs_dev": float(np.median(np.abs(r - 1))) if r.size else float("nan"),
        "within_2pct": float(np.mean(np.abs(r - 1) < 0.02)) if r.size else float("nan"),
        "count": int(r.size),
    }


def eval_psnr(pipeline) -> float:
    """Mean PSNR over the pipeline's eval (test) images, rendered whole, as ns-eval scores."""
    import torch

    from glob3r_ns.evaluation.nerfacto import quiet_nerfstudio

    dm, model = pipeline.datamanager, pipeline.model
    out = []
    model.eval()
    with quiet_nerfstudio(), torch.no_grad():
        for camera, batch in dm.fixed_indices_eval_dataloader:
            outputs = model.get_outputs_for_camera(camera)
            metrics, _ = model.get_image_metrics_and_images(outputs, batch)
            out.append(float(metrics["psnr"]))
    model.train()
    return float(np.mean(out))


def final_losses(run, last: int = 50) -> str:
    """The mean of each loss term over the last ``last`` steps, e.g. 'rgb_loss 0.021 depth_loss 0.004'."""
    tail = run.losses[-last:]
    return " ".join(f"{k} {np.mean([step[k] for step in tail]):.4g}" for k in tail[0]) if tail else ""


def run_nerfacto(split_json: Path, args, seed: int) -> tuple[float, float]:
    from glob3r_ns.evaluation.splat import train_splatfacto  # nerfstudio's step in a plain loop

    psnr = []
    for depth in (True, False):
        cfg = nerfacto_config(split_json, depth, args.nerf_iters, seed, args.downscale)
        if depth:
            cfg.pipeline.model.depth_loss_mult = args.nerf_depth_mult
        run = train_splatfacto(cfg)
        psnr.append(eval_psnr(run.pipeline))
        print(f"  nerfacto {'depth' if depth else 'plain'}: PSNR {psnr[-1]:.2f}; last losses {final_losses(run)}", flush=True)
    return psnr[0], psnr[1]


SPLAT_SIDES = {  # side: (seed points (None: the shipped dataparser's init_points), depth loss on)
    "shipped": (None, True),
    "no-loss": (None, False),
    "plain": ("sparse", False),
}


def _splat_defaults() -> tuple[str, str, str]:
    """glob3r-splatfacto's shipped (depth_loss_type, init_subsample, init_points)."""
    from glob3r_ns.configs.splatfacto import Glob3rSplatDataParserConfig, Glob3rSplatfactoModelConfig

    dp = Glob3rSplatDataParserConfig()
    return Glob3rSplatfactoModelConfig().depth_loss_type, dp.init_subsample, dp.init_points


def _splat_depth_setting(args) -> str:
    """The depth loss of the runs with one, e.g. "inverse, weight 1.0 -> 0.01 (log-linear over 300 steps)"."""
    start = f", off before step {args.splat_depth_start}" if args.splat_depth_start > 0 else ""
    start += f", normalised by {args.splat_depth_normalize}"
    start += "" if args.splat_depth_densifies else ", in its own pass (densification on the colour alone)"
    start += f", target resampled by {args.splat_depth_resample}"
    start += "" if args.splat_depth_tolerance is None else f", Huber within {args.splat_depth_tolerance:g} relative"
    if args.splat_depth_final is None:
        return f"{args.splat_depth_type}, weight {args.splat_depth_mult} (constant){start}"
    return (f"{args.splat_depth_type}, weight {args.splat_depth_mult} -> {args.splat_depth_final} "
            f"(log-linear over {args.splat_steps} steps){start}")


def run_splatfacto(split_json: Path, args, seed: int) -> dict[str, float]:
    """Test-view PSNR of each of ``args.splat_sides``: shipped (dense seeds + depth loss), no-loss
    (dense seeds, no depth loss), plain (sparse seeds, no depth loss); NaN for a side not run."""
    from glob3r_ns.evaluation.splat import splatfacto_config, test_view_psnr, train_splatfacto

    psnr = dict.fromkeys(SPLAT_SIDES, float("nan"))
    for side in args.splat_sides:
        init, depth = SPLAT_SIDES[side]
        mult = args.splat_depth_mult if depth else 0.0
        cfg = splatfacto_config(split_json, depth_loss_mult=mult, steps=args.splat_steps,
                                max_init_points=args.max_points, seed=seed)
        cfg.pipeline.datamanager.dataparser.downscale_factor = args.splat_downscale
        cfg.pipeline.model.depth_loss_type = args.splat_depth_type
        cfg.pipeline.model.depth_loss_mult_final = args.splat_depth_final if depth else None
        cfg.pipeline.model.depth_loss_start_step = args.splat_depth_start
        cfg.pipeline.model.depth_loss_normalize = args.splat_depth_normalize
        cfg.pipeline.model.depth_loss_densifies = args.splat_depth_densifies
        cfg.pipeline.datamanager.dataparser.depth_resample = args.splat_depth_resample
        cfg.pipeline.model.depth_loss_tolerance = args.splat_depth_tolerance
        if init is not None:
            cfg.pipeline.datamanager.dataparser.init_points = init
        init = cfg.pipeline.datamanager.dataparser.init_points
        run = train_splatfacto(cfg)
        psnr[side] = float(np.mean(test_view_psnr(run.pipeline)))
        setting = _splat_depth_setting(args) if depth else "no depth loss"
        print(f"  splatfacto {side}: {init} seeds, {setting}: PSNR {psnr[side]:.2f}; "
              f"{run.pipeline.model.num_points} Gaussians; last losses {final_losses(run)}", flush=True)
    return psnr


def _float_or_none(flag: str | None, default: float | None) -> float | None:
    """An optional-number flag: not given -> the method's ``default``; "none" -> None; else a float."""
    if flag is None:
        return default
    return None if flag.lower() == "none" else float(flag)


def main() -> None:
    from bench_splat import prepare

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", help="ns-process-data glob3r outputs with depth")
    parser.add_argument("--methods", nargs="+", default=["nerfacto", "splatfacto"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--nerf-iters", type=int, default=600)
    parser.add_argument("--splat-steps", type=int, default=300)
    parser.add_argument("--downscale", type=int, default=4, help="nerfacto trains on OUT/images_N")
    parser.add_argument("--splat-downscale", type=int, default=8,
                        help="splatfacto trains on OUT/images_N (the CPU reference rasteriser is slow)")
    parser.add_argument("--num-train", type=int, default=8)
    parser.add_argument("--nerf-depth-mult", type=float, default=None,
                        help="depth-nerfacto's depth_loss_mult (default: the method's)")
    parser.add_argument("--splat-depth-mult", type=float, default=None,
                        help="glob3r-splatfacto's depth_loss_mult (default: the method's)")
    parser.add_argument("--splat-depth-final", default=None,
                        help="glob3r-splatfacto's depth_loss_mult_final (the weight at the last step of a log-linear "
                             "decay; 'none' = constant weight; default: the method's)")
    parser.add_argument("--splat-depth-type", choices=["absolute", "relative", "inverse"], default=None,
                        help="glob3r-splatfacto's depth_loss_type (default: the method's)")
    parser.add_argument("--splat-depth-start", type=int, default=None,
                        help="glob3r-splatfacto's depth_loss_start_step (no depth loss before it; default: the method's)")
    parser.add_argument("--splat-depth-normalize", choices=["pixels", "confidence"], default=None,
                        help="glob3r-splatfacto's depth_loss_normalize (default: the method's)")
    parser.add_argument("--splat-depth-densifies", choices=["yes", "no"], default=None,
                        help="glob3r-splatfacto's depth_loss_densifies: the depth loss's gradient enters "
                             "densification (yes) or the depth is rendered in a pass of its own (no); default: the method's")
    parser.add_argument("--splat-depth-resample", choices=["area", "nearest"], default=None,
                        help="glob3r-data's depth_resample for glob3r-splatfacto: the depth target of a downscaled "
                             "image by area from the full-resolution maps, or the depths_N map (default: the parser's)")
    parser.add_argument("--splat-depth-tolerance", default=None,
                        help="glob3r-splatfacto's depth_loss_tolerance (Huber, relative depth; 'none': none; "
                             "default: the method's)")
    parser.add_argument("--max-points", type=int, default=3000, help="seed points kept (both sides)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--units-only", action="store_true",
                        help="only check the depth's units against the sparse points (no training)")
    parser.add_argument("--splat-sides", nargs="+", choices=list(SPLAT_SIDES), default=list(SPLAT_SIDES),
                        help="splatfacto runs: shipped (dense seeds + depth loss), no-loss (dense seeds), "
                             "plain (sparse seeds, no depth loss)")
    args = parser.parse_args()
    import os

    import torch

    if os.environ.get("BENCH_TRACE"):  # where a slow run spends its time
        import faulthandler

        faulthandler.dump_traceback_later(float(os.environ["BENCH_TRACE"]), repeat=True)

    torch.set_num_threads(args.threads)
    if args.nerf_depth_mult is None:
        from glob3r_ns.configs.method_configs import glob3r_depth_nerfacto

        args.nerf_depth_mult = glob3r_depth_nerfacto.config.pipeline.model.depth_loss_mult
    from glob3r_ns.configs.splatfacto import Glob3rSplatfactoModelConfig

    model = Glob3rSplatfactoModelConfig()  # the method's own settings where no flag is given
    for arg, name in (("splat_depth_mult", "depth_loss_mult"), ("splat_depth_type", "depth_loss_type"),
                      ("splat_depth_start", "depth_loss_start_step"), ("splat_depth_normalize", "depth_loss_normalize")):
        if getattr(args, arg) is None:
            setattr(args, arg, getattr(model, name))
    if args.splat_depth_densifies is None:
        args.splat_depth_densifies = model.depth_loss_densifies
    else:
        args.splat_depth_densifies = args.splat_depth_densifies == "yes"
    if args.splat_depth_resample is None:
        from glob3r_ns.configs.splatfacto import Glob3rSplatDataParserConfig

        args.splat_depth_resample = Glob3rSplatDataParserConfig().depth_resample
    args.splat_depth_tolerance = _float_or_none(args.splat_depth_tolerance, model.depth_loss_tolerance)
    args.splat_depth_final = _float_or_none(args.splat_depth_final, model.depth_loss_mult_final)
    rows: dict[str, dict[str, list]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_train_depth_") as tmp:
        for out in args.data:
            split_json, _source = prepare(out, Path(tmp) / f"work_{out.name}", args.downscale, args.num_train, False)
            res = rows.setdefault(out.name, {"nerfacto": [], "splatfacto": []})
            units = depth_units_check(out, split_json, args.downscale)
            print(f"{out.name:28s} depth / sparse-point z in nerfstudio's frame (train views, 1/{args.downscale}): "
                  f"median {units['median']:.4f}, |ratio - 1| median {units['abs_dev']:.4f}, "
                  f"within 2 % {units['within_2pct']:.2f} ({units['count']} points)", flush=True)
            if args.units_only:
                continue
            for seed in args.seeds:
                if "nerfacto" in args.methods:
                    t0 = time.perf_counter()
                    a, b = run_nerfacto(split_json, args, seed)
                    res["nerfacto"].append((a, b))
                    print(f"{out.name:28s} seed {seed} nerfacto: depth {a:6.2f}  plain {b:6.2f}  diff {a - b:+.2f} dB "
                          f"({time.perf_counter() - t0:.0f} s)", flush=True)
                if "splatfacto" in args.methods:
                    t0 = time.perf_counter()
                    p = run_splatfacto(split_json, args, seed)
                    res["splatfacto"].append((p["shipped"], p["no-loss"], p["plain"]))
                    print(f"{out.name:28s} seed {seed} splatfacto: shipped {p['shipped']:6.2f}  "
                          f"no depth loss {p['no-loss']:6.2f}  plain {p['plain']:6.2f}  "
                          f"shipped - no depth loss {p['shipped'] - p['no-loss']:+.2f} dB  "
                          f"shipped - plain {p['shipped'] - p['plain']:+.2f} dB ({time.perf_counter() - t0:.0f} s)", flush=True)
    if args.units_only:
        return
    print(f"\n{args.num_train} train views, test [4::8], CPU, seeds {args.seeds}; "
          f"nerfacto 1/{args.downscale} images, {args.nerf_iters} it (depth_loss_mult {args.nerf_depth_mult}), "
          f"splatfacto 1/{args.splat_downscale} images, {args.splat_steps} steps, <= {args.max_points} seed points "
          f"init_points {_splat_defaults()[2]!r}, chosen by init_subsample {_splat_defaults()[1]!r}, densification from "
          f"step 500; depth loss {_splat_depth_setting(args)}")
    if "nerfacto" in args.methods:
        diffs = []
        print(f"nerfacto: {'set':28s} {'depth':>7s} {'plain':>7s} {'diff':>7s}")
        for name, res in rows.items():
            r = np.array(res["nerfacto"])
            diffs.append(float(np.mean(r[:, 0] - r[:, 1])))
            print(f"{'':10s}{name:28s} {r[:, 0].mean():7.2f} {r[:, 1].mean():7.2f} {diffs[-1]:+7.2f}")
        print(f"nerfacto: mean difference (depth - plain) {np.mean(diffs):+.2f} dB; worst set {min(diffs):+.2f} dB")
    if "splatfacto" in args.methods:
        loss, plain = [], []
        print(f"splatfacto: {'set':28s} {'shipped':>8s} {'no-loss':>8s} {'plain':>8s} {'-no-loss':>9s} {'-plain':>7s}")
        for name, res in rows.items():
            r = np.array(res["splatfacto"])
            loss.append(float(np.mean(r[:, 0] - r[:, 1])))
            plain.append(float(np.mean(r[:, 0] - r[:, 2])))
            print(f"{'':12s}{name:28s} {r[:, 0].mean():8.2f} {r[:, 1].mean():8.2f} {r[:, 2].mean():8.2f} "
                  f"{loss[-1]:+9.2f} {plain[-1]:+7.2f}")
        for label, d in (("shipped - no depth loss", loss), ("shipped - plain splatfacto", plain)):
            if not np.all(np.isnan(d)):
                print(f"splatfacto: {label}: mean over sets {np.mean(d):+.2f} dB; worst set {min(d):+.2f} dB")


if __name__ == "__main__":
    main()
