"""Train and score ``glob3r-splatfacto`` in-process (tests, ``benchmarks/bench_splat.py``).

- ``export_synthetic``: an ``ns-process-data glob3r``-style folder from a rendered synthetic
  scene with its exact cameras, exact depth (confidence 1 on surfaces, 0 on sky) and optionally
  a ``dense_pc.ply`` back-projected from that depth; written by ``glob3r_ns.export``.
- ``sparse_view_split``: the sparse-view protocol: test = ``[4::8]`` of all frames sorted by name,
  train = ``num_train`` frames spread evenly over the others.
- ``write_split_transforms``: a copy of OUT/transforms.json with that split as filename lists
  (``glob3r-data`` reads ``train/val/test_filenames``), beside the original.
- ``splatfacto_config``: the ``glob3r-splatfacto`` TrainerConfig with small-size overrides.
- ``train_splatfacto``: nerfstudio's training step (callbacks, optimisers, schedulers) in a plain
  loop, no viewer, no writer; returns the pipeline and the per-step losses and metrics.
- ``test_view_psnr``: mean PSNR of the model over the pipeline's eval images.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "SplatRun",
    "export_synthetic",
    "sparse_view_split",
    "splatfacto_config",
    "test_view_psnr",
    "train_splatfacto",
    "train_view_depth_error",
    "write_split_transforms",
]


def export_synthetic(
    scene, out: Path, *, num_points: int = 400, dense_points: int = 0, seed: int = 0, num_downscales: int = 0
) -> Path:
    """Export ``scene`` (``glob3r_ns.synthetic.SyntheticScene``) to ``out`` as our export does.

    Sparse points: ``num_points`` pixels per view with a surface, back-projected with the exact
    depth (one observation each). Depth: the exact z-depth, confidence 1 where a surface is seen
    and 0 on the sky. ``dense_points`` > 0 also writes ``out/dense_pc.ply`` (binary) with that
    many points back-projected from the depth of all views. ``num_downscales``: also the images_2 ..
    and depths_2 .. copies. Returns ``out``.
    """
    import cv2

    from glob3r_ns.export import APPLIED_TRANSFORM, export_reconstruction
    from glob3r_ns.types import DenseDepth, ImageSet, Reconstruction, Tracks

    out = Path(out)
    rng = np.random.default_rng(seed)
    src = out.parent / (out.name + "_src")
    src.mkdir(parents=True, exist_ok=True)
    n = len(scene.names)
    for name, img in zip(scene.names, scene.images, strict=True):
        cv2.imwrite(str(src / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    w, h = (int(v) for v in scene.cameras.sizes[0])

    def backproject(i: int, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ys, xs = np.nonzero(scene.depths[i] > 0)
        pick = rng.choice(ys.shape[0], size=min(count, ys.shape[0]), replace=False)
        uv = np.stack([xs[pick], ys[pick]], -1) + 0.5
        X = scene.world_points(i, uv)
        ok = np.all(np.isfinite(X), 1)
        return X[ok], uv[ok], scene.images[i][ys[pick][ok], xs[pick][ok]]

    pts, cols, img_ids, uvs = [], [], [], []
    for i in range(n):
        X, uv, c = backproject(i, num_points)
        pts.append(X)
        cols.append(c)
        uvs.append(uv)
        img_ids.append(np.full(X.shape[0], i))
    points = np.concatenate(pts)
    tracks = Tracks(
        image_ids=np.concatenate(img_ids).astype(np.int64),
        point_ids=np.arange(points.shape[0], dtype=np.int64),
        uv=np.concatenate(uvs),
        confidence=np.ones(points.shape[0]),
        num_points=points.shape[0],
    )
    dense = DenseDepth(
        depth={i: scene.depths[i].astype(np.float32) for i in range(n)},
        confidence={i: (scene.depths[i] > 0).astype(np.float32) for i in range(n)},
    )
    recon = Reconstruction(
        names=list(scene.names),
        poses=scene.poses,
        cameras=scene.cameras,
        camera_of_image=np.zeros(n, dtype=np.int64),
        points=points,
        colors=np.concatenate(cols).astype(np.uint8),
        tracks=tracks,
        reprojection_error=np.zeros(points.shape[0]),
        dense=dense,
    )
    images = ImageSet(
        root=src,
        names=list(scene.names),
        images=list(scene.images),
        original_sizes=np.tile(np.array([w, h]), (n, 1)),
        scales=np.ones(n),
        ordered=True,
        camera_of_image=np.zeros(n, dtype=np.int64),
    )
    export_reconstruction(recon, images, out, num_downscales=num_downscales)
    if dense_points > 0:
        per_view = max(1, dense_points // n)
        dpts, dcols = zip(*[backproject(i, per_view)[::2] for i in range(n)], strict=True)
        xyz = np.concatenate(dpts) @ APPLIED_TRANSFORM[:, :3].T + APPLIED_TRANSFORM[:, 3]
        write_binary_ply(out / "dense_pc.ply", xyz, np.concatenate(dcols))
    return out


def write_binary_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY: float x y z, uchar red green blue."""
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rows = np.empty(xyz.shape[0], dtype=dtype)
    rows["x"], rows["y"], rows["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rows["red"], rows["green"], rows["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
    header = (
        f"ply\nformat binary_little_endian 1.0\nelement vertex {xyz.shape[0]}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(rows.tobytes())


def sparse_view_split(file_paths: list[str], num_train: int = 8) -> tuple[list[str], list[str]]:
    """(train, test) file paths: test = ``[4::8]`` of the paths sorted by name, train =
    ``num_train`` of the others, evenly spaced (all of them when fewer)."""
    from glob3r_ns.evaluation.splits import split_train_test

    by_name = {Path(p).name: p for p in file_paths}
    split = split_train_test(list(by_name))
    test = [by_name[n] for n in split.test]
    rest = [by_name[n] for n in split.train]
    if len(rest) > num_train:
        rest = [rest[int(k)] for k in np.round(np.linspace(0, len(rest) - 1, num_train)).astype(int)]
    return rest, test


def write_split_transforms(out: Path, train: list[str], test: list[str], name: str = "transforms_split.json") -> Path:
    """Copy of ``out/transforms.json`` with ``train/val/test_filenames`` (frames outside both
    lists are dropped). Returns its path (pass it as the dataparser's data)."""
    meta = json.loads((Path(out) / "transforms.json").read_text())
    keep = set(train) | set(test)
    meta["frames"] = [f for f in meta["frames"] if f["file_path"] in keep]
    meta.pop("unregistered_frames", None)
    meta["train_filenames"] = list(train)
    meta["val_filenames"] = list(test)
    meta["test_filenames"] = list(test)
    path = Path(out) / name
    path.write_text(json.dumps(meta, indent=2))
    return path


def splatfacto_config(
    data: Path,
    *,
    depth_loss_mult: float = 0.1,
    steps: int = 300,
    max_init_points: int | None = 2000,
    sh_degree: int = 1,
    device: str = "cpu",
    seed: int = 0,
):
    """``glob3r-splatfacto``'s TrainerConfig for small CPU runs: full-resolution images from the
    first step (no coarse-to-fine), SH degree ``sh_degree``, camera optimiser off, densification
    as splatfacto's (it starts at step 500), at most ``max_init_points`` seed points."""
    from glob3r_ns.configs.splatfacto import _build_splatfacto

    cfg = _build_splatfacto()
    cfg.data = Path(data)
    dp = cfg.pipeline.datamanager.dataparser
    dp.data = Path(data)
    dp.max_init_points = max_init_points
    dm = cfg.pipeline.datamanager
    dm.data = Path(data)
    dm.cache_images = "gpu"  # "to the pipeline's device" (pinned CPU memory needs CUDA)
    model = cfg.pipeline.model
    model.depth_loss_mult = depth_loss_mult
    model.depth_loss_decay_steps = steps  # a decaying depth weight spans the run
    model.num_downscales = 0
    model.sh_degree = sh_degree
    model.sh_degree_interval = max(1, steps // (sh_degree + 1))
    model.camera_optimizer.mode = "off"
    model.background_color = "black"
    model.use_absgrad = device != "cpu"
    cfg.max_num_iterations = steps
    cfg.machine.device_type = device
    cfg.machine.seed = seed
    return cfg


@dataclass
class SplatRun:
    """pipeline: the trained pipeline; losses / metrics: one dict of floats per step."""

    pipeline: object
    losses: list[dict] = field(default_factory=list)
    metrics: list[dict] = field(default_factory=list)


def train_splatfacto(cfg, steps: int | None = None, before=None) -> SplatRun:
    """Train ``cfg`` (a TrainerConfig) for ``steps`` (default ``cfg.max_num_iterations``) with
    nerfstudio's own step: before-iteration callbacks, zeroed gradients, the summed loss dict,
    optimiser and scheduler steps, after-iteration callbacks (densification). ``before``: called
    with the pipeline once it is built, before the first step (e.g. to measure the start)."""
    import torch
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation
    from nerfstudio.engine.optimizers import Optimizers

    from glob3r_ns.evaluation.nerfacto import quiet_nerfstudio, set_seed

    steps = cfg.max_num_iterations if steps is None else steps
    device = cfg.machine.device_type
    set_seed(cfg.machine.seed)
    with quiet_nerfstudio():
        pipeline = cfg.pipeline.setup(device=device, test_mode="val")
        pipeline.train()
        optimizers = Optimizers(cfg.optimizers, pipeline.get_param_groups())
        callbacks = pipeline.get_training_callbacks(
            TrainingCallbackAttributes(optimizers=optimizers, grad_scaler=None, pipeline=pipeline, trainer=None)
        )
        run = SplatRun(pipeline)
        if before is not None:
            before(pipeline)
        for step in range(steps):
            for cb in callbacks:
                cb.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
            optimizers.zero_grad_all()
            _, loss_dict, metrics = pipeline.get_train_loss_dict(step=step)
            loss = torch.stack([v for v in loss_dict.values()]).sum()
            loss.backward()
            optimizers.optimizer_step_all()
            optimizers.scheduler_step_all(step)
            for cb in callbacks:
                cb.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
            run.losses.append({k: float(v.detach()) for k, v in loss_dict.items()})
            run.metrics.append({k: float(torch.as_tensor(v).detach()) for k, v in metrics.items() if torch.as_tensor(v).numel() == 1})
    return run


def test_view_psnr(pipeline) -> list[float]:
    """PSNR (dB) of each eval image of ``pipeline`` (rendered at full eval resolution)."""
    import torch

    from glob3r_ns.evaluation.nerfacto import quiet_nerfstudio

    dm, model = pipeline.datamanager, pipeline.model
    out = []
    model.eval()
    with quiet_nerfstudio(), torch.no_grad():
        for i in range(len(dm.eval_dataset)):
            batch = dict(dm.cached_eval[i])  # first: caching undistorts and updates the cameras
            camera = dm.eval_dataset.cameras[i : i + 1].to(model.device)
            batch["image"] = batch["image"].to(model.device)
            outputs = model.get_outputs_for_camera(camera)
            metrics, _ = model.get_image_metrics_and_images(outputs, batch)
            out.append(float(metrics["psnr"]))
    model.train()
    return out


test_view_psnr.__test__ = False


def train_view_depth_error(pipeline) -> float:
    """Mean over the train views of the confidence-weighted |rendered depth - depth map| (scene
    units), rendered at full resolution without gradients."""
    import torch

    from glob3r_ns.splatting import confidence_weighted_depth_loss

    dm, model = pipeline.datamanager, pipeline.model
    errors = []
    model.eval()
    with torch.no_grad():
        for i in range(len(dm.train_dataset)):
            packed = dm.cached_train[i]["depth_image"].to(model.device)  # first: caching undistorts
            camera = dm.train_dataset.cameras[i : i + 1].to(model.device)
            outputs = model.get_outputs_for_camera(camera)
            errors.append(
                float(confidence_weighted_depth_loss(outputs["expected_depth"], packed[..., :1], packed[..., 1:2]))
            )
    model.train()
    return float(np.mean(errors))  # not a pytest test despite its name
