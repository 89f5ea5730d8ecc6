"""The novel-view PSNR protocol of ACE0 / the Tanks-and-Temples benchmark, with Nerfacto.

Poses are good when a NeRF trained on them renders held-out views well. Given the output of
any method (a ``transforms.json`` dataset such as ours or ``ns-process-data images``, or a
COLMAP model plus its images), this module:

1. lists *all* input images, sorted by name (``splits``), test = ``[4::8]``, train = the rest;
2. takes every pose (train and test) from the method's reconstruction; a test image the
   method did not register gets the identity pose (``cam_from_world = I`` in the method's
   world), so it is penalised, never dropped; unregistered training images are left out of
   training (there is no pose to train them with);
3. writes a temporary nerfstudio dataset (images downscaled to longest side 640, intrinsics
   scaled to match, explicit ``train_filenames`` / ``test_filenames``) - the user's data is
   never modified;
4. trains Nerfacto with the camera optimiser off (30k iterations by default) in-process
   through nerfstudio's ``Trainer``, without viewer and without downloading anything;
5. renders each test image and scores it as ``ns-eval`` does (``NerfactoModel.
   get_image_metrics_and_images``: PSNR, SSIM, and LPIPS only when its AlexNet weights are
   already on disk); the scene's metric is the mean over test images.

Pose normalisation: nerfstudio's dataparser would orient, centre and scale the poses using all
frames, so an identity pose of a failed test image would move the scene box. We instead fit
nerfstudio's own ``auto_orient_and_center_poses`` ("up", "poses") and its auto-scale (largest
absolute camera coordinate = 1) on the *registered training* cameras, apply that similarity to
every camera, and tell the dataparser to leave poses alone. When every image is registered
this is what ``ns-train nerfacto`` does, up to the test cameras' share in the mean.

The nerfstudio glue (trainer config, offline model, checkpoints) is in ``nerfacto``.

Conventions converted here: ``cam_from_world`` OpenCV (project) -> camera-to-world OpenGL
(nerfstudio): invert, then flip the camera y and z axes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from glob3r_ns.evaluation.ground_truth import (
    IMAGE_EXTENSIONS,
    OPENGL_TO_OPENCV,
    GroundTruth,
    load_colmap_model,
    load_transforms_json,
)
from glob3r_ns.evaluation.nerfacto import (
    final_checkpoint,
    load_nerfstudio_checkpoint,
    nerfacto_trainer_config,
    quiet_nerfstudio,
    resolve_device,
    set_seed,
)
from glob3r_ns.evaluation.splits import Split, sort_names, split_train_test
from glob3r_ns.types import Poses

__all__ = [
    "ImageScore",
    "PosedImages",
    "PsnrConfig",
    "PsnrResult",
    "load_posed_images",
    "posed_images_from_poses",
    "run_psnr",
    "write_protocol_dataset",
]

logger = logging.getLogger(__name__)

PROTOCOL_VERSION = 1


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class PsnrConfig:
    """Settings of the PSNR protocol (defaults: the paper's; ``PsnrConfig.tiny()`` for CPU tests)."""

    iterations: int = 30000
    """Nerfacto training iterations (the protocol uses nerfstudio's default, 30k)."""
    max_image_size: int = 640
    """Images are downscaled (never upscaled) so that their longest side is at most this."""
    test_start: int = 4
    """First test image in name order."""
    test_every: int = 8
    """Every this many images after ``test_start`` is a test image."""
    num_rays_per_batch: int = 4096
    """Training rays per iteration (nerfacto default 4096)."""
    eval_num_rays_per_chunk: int = 1 << 15
    """Rays rendered at once when evaluating (memory, not results)."""
    num_levels: int = 16
    """Hash-grid levels of the Nerfacto field."""
    log2_hashmap_size: int = 19
    """log2 of the hash table size per level."""
    max_res: int = 2048
    """Finest hash-grid resolution."""
    hidden_dim: int = 64
    """Width of the density / colour MLPs."""
    num_proposal_samples_per_ray: tuple[int, ...] = (256, 96)
    """Samples per ray of each proposal network stage."""
    num_nerf_samples_per_ray: int = 48
    """Samples per ray of the final field."""
    proposal_log2_hashmap_size: int = 17
    """log2 hash table size of both proposal networks."""
    seed: int = 42
    """Seed of python, numpy and torch (nerfstudio's default machine seed)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Where to train: 'auto' uses CUDA when available."""
    lpips: Literal["auto", "off"] = "auto"
    """'auto': report LPIPS when torchvision's AlexNet weights are on disk (nothing is downloaded)."""
    keep_training_outputs: bool = True
    """Keep the protocol dataset and the Nerfacto checkpoint under the output folder (reused on re-runs)."""

    @staticmethod
    def tiny(iterations: int = 300) -> PsnrConfig:
        """A few-minute CPU setting for tests: 256 rays, a small hash grid, few samples."""
        return PsnrConfig(
            iterations=iterations,
            num_rays_per_batch=256,
            eval_num_rays_per_chunk=4096,
            num_levels=8,
            log2_hashmap_size=15,
            max_res=256,
            hidden_dim=32,
            num_proposal_samples_per_ray=(64, 32),
            num_nerf_samples_per_ray=24,
            proposal_log2_hashmap_size=14,
            device="cpu",
        )


# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class PosedImages:
    """Every input image of a scene with the method's cameras.

    names: (N,) file names relative to ``image_dir``, natural order (the protocol's order).
    poses: ``cam_from_world`` OpenCV, R (N, 3, 3), t (N, 3), registered (N,).
    params: (N, 8) OpenCV-layout intrinsics in pixels of ``sizes``; unregistered images carry
        the camera of a registered image (rescaled to their size).
    sizes: (N, 2) ``(width, height)`` the intrinsics refer to.
    """

    image_dir: Path
    names: list[str]
    poses: Poses
    params: np.ndarray
    sizes: np.ndarray


def _list_images(image_dir: Path) -> list[str]:
    if not image_dir.is_dir():
        raise FileNotFoundError(f"{image_dir}: image folder not found; pass the folder of the scene's images")
    names = [
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    ]
    if not names:
        raise ValueError(f"{image_dir}: no images in this folder")
    return sort_names(names)


def _read_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def posed_images_from_poses(
    image_dir: Path, names: list[str], poses: Poses, params: np.ndarray, sizes: np.ndarray
) -> PosedImages:
    """Build ``PosedImages`` for every image in ``image_dir`` from a method's cameras.

    names: (M,) images the method knows (relative paths or basenames); poses / params (M, 8) /
        sizes (M, 2) per name. Images of the folder missing from ``names`` are unregistered.
    """
    image_dir = Path(image_dir)
    all_names = _list_images(image_dir)
    by_base = {Path(n).name: k for k, n in enumerate(names)}
    if len(by_base) != len(names):
        raise ValueError("image basenames of the method's cameras must be unique")
    n = len(all_names)
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    registered = np.zeros(n, dtype=bool)
    out_params = np.zeros((n, 8))
    out_sizes = np.zeros((n, 2), dtype=np.int64)
    known = np.zeros(n, dtype=bool)
    for row, name in enumerate(all_names):
        k = by_base.get(Path(name).name)
        if k is None:
            continue
        known[row] = True
        out_params[row] = params[k]
        out_sizes[row] = sizes[k]
        if bool(poses.registered[k]):
            R[row], t[row], registered[row] = poses.R[k], poses.t[k], True
    if not registered.any():
        raise ValueError(
            f"{image_dir}: none of its images is registered in the method's output (names are matched "
            "by basename); pass the image folder the method was run on"
        )
    ref = int(np.flatnonzero(registered)[0])
    for row in np.flatnonzero(~known):
        w, h = _read_size(image_dir / all_names[row])
        s = np.array([w / out_sizes[ref, 0], h / out_sizes[ref, 1]])
        p = out_params[ref].copy()
        p[[0, 2]] *= s[0]
        p[[1, 3]] *= s[1]
        out_params[row], out_sizes[row] = p, (w, h)
    return PosedImages(image_dir, all_names, Poses(R=R, t=t, registered=registered), out_params, out_sizes)


def _from_ground_truth_like(cams: GroundTruth, image_dir: Path) -> PosedImages:
    if cams.cameras is None:
        raise ValueError(
            f"{cams.source}: the method's output has no intrinsics (fl_x / fl_y), needed for NeRF"
        )
    return posed_images_from_poses(image_dir, cams.names, cams.poses, cams.cameras.params, cams.cameras.sizes)


def load_posed_images(dataset: Path, image_dir: Path | None = None) -> PosedImages:
    """Read a method's output as ``PosedImages``.

    dataset: a ``transforms.json`` (or a folder holding one; camera-to-world OpenGL, as ours and
        ``ns-process-data`` write), or a COLMAP model folder (itself, ``sparse/0`` or ``sparse``).
    image_dir: the folder of *all* the scene's images, registered or not. Default: for
        transforms.json, the folder of its frames' images (``images/`` of an ns-process-data
        output); for a COLMAP model, ``images/`` beside ``sparse/``.
    """
    dataset = Path(dataset)
    json_path = None
    if dataset.is_file() and dataset.suffix.lower() == ".json":
        json_path = dataset
    elif dataset.is_dir() and (dataset / "transforms.json").exists():
        json_path = dataset / "transforms.json"
    if json_path is not None:
        cams = load_transforms_json(json_path)
        if image_dir is None:
            frames = json.loads(json_path.read_text())["frames"]
            image_dir = (json_path.parent / frames[0]["file_path"]).parent
        return _from_ground_truth_like(cams, Path(image_dir))
    if dataset.is_dir():
        cams = load_colmap_model(dataset)
        if image_dir is None:
            for cand in (dataset / "images", dataset.parent / "images", dataset.parent.parent / "images"):
                if cand.is_dir():
                    image_dir = cand
                    break
        if image_dir is None:
            raise FileNotFoundError(
                f"{dataset}: pass the folder of the images this COLMAP model was made from"
            )
        return _from_ground_truth_like(cams, Path(image_dir))
    raise FileNotFoundError(
        f"{dataset}: expected a transforms.json, a folder with one, or a COLMAP model folder"
    )


# --------------------------------------------------------------------------- protocol dataset


def _c2w_opengl(poses: Poses) -> np.ndarray:
    """(N, 4, 4) camera-to-world with OpenGL camera axes from cam_from_world OpenCV."""
    n = poses.R.shape[0]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    Rc = np.swapaxes(poses.R, 1, 2)
    c2w[:, :3, :3] = Rc @ OPENGL_TO_OPENCV  # flip camera y, z: OpenCV -> OpenGL
    c2w[:, :3, 3] = -np.einsum("nij,nj->ni", Rc, poses.t)
    return c2w


def _normalisation(c2w_train: np.ndarray) -> tuple[np.ndarray, float]:
    """nerfstudio's orient ('up') + centre ('poses') transform (3, 4) and auto-scale, from train cameras."""
    import torch
    from nerfstudio.cameras.camera_utils import auto_orient_and_center_poses

    poses = torch.from_numpy(c2w_train).float()  # (N, 4, 4)
    oriented, transform = auto_orient_and_center_poses(poses, method="up", center_method="poses")
    scale = float(1.0 / max(float(torch.max(torch.abs(oriented[:, :3, 3]))), 1e-12))
    return transform.double().numpy(), scale


def _out_name(name: str) -> str:
    """Flat PNG name of an input image (folders joined with '__'; PNG is lossless)."""
    return str(Path(name).with_suffix(".png")).replace("/", "__")


def write_protocol_dataset(
    posed: PosedImages, split: Split, out_dir: Path, max_image_size: int = 640
) -> dict:
    """Write ``out_dir/images/*.png`` (downscaled) and ``out_dir/transforms.json`` for the protocol.

    Contains the registered training images and *all* test images (identity pose where
    unregistered); ``train_filenames`` / ``val_filenames`` / ``test_filenames`` fix the split.
    Returns a summary dict (counts, scale) that is also stored as ``out_dir/protocol.json``.
    """
    out_dir = Path(out_dir)
    (out_dir / "images").mkdir(parents=True, exist_ok=True)
    row = {n: k for k, n in enumerate(posed.names)}
    train_rows = [row[n] for n in split.train if posed.poses.registered[row[n]]]
    test_rows = [row[n] for n in split.test]
    if not train_rows:
        raise ValueError(f"{posed.image_dir}: no training image is registered; nothing to train a NeRF on")
    c2w = _c2w_opengl(posed.poses)
    transform, scale = _normalisation(c2w[train_rows])
    c2w_n = np.einsum("ij,njk->nik", transform, c2w)  # (N, 3, 4)
    c2w_n[:, :3, 3] *= scale
    frames, train_files, test_files = [], [], []
    for r in train_rows + test_rows:
        name = posed.names[r]
        src = posed.image_dir / name
        image = cv2.imread(str(src), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise ValueError(f"{src}: cannot read this image")
        h, w = image.shape[:2]
        s = min(1.0, max_image_size / max(w, h))
        new_w, new_h = max(1, round(w * s)), max(1, round(h * s))
        if (new_w, new_h) != (w, h):
            image = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_AREA)
        file_path = f"images/{_out_name(name)}"
        cv2.imwrite(str(out_dir / file_path), image)
        # intrinsics refer to posed.sizes; pixel centres at +0.5, so scaling by the size ratio is exact
        sx, sy = new_w / posed.sizes[r, 0], new_h / posed.sizes[r, 1]
        fx, fy, cx, cy, k1, k2, p1, p2 = (float(v) for v in posed.params[r])
        m = np.eye(4)
        m[:3, :4] = c2w_n[r]
        frames.append(
            {
                "file_path": file_path,
                "transform_matrix": m.tolist(),
                "fl_x": fx * sx,
                "fl_y": fy * sy,
                "cx": cx * sx,
                "cy": cy * sy,
                "w": new_w,
                "h": new_h,
                "k1": k1,
                "k2": k2,
                "p1": p1,
                "p2": p2,
            }
        )
        (train_files if r in train_rows else test_files).append(file_path)
    meta = {
        "camera_model": "OPENCV",
        "frames": frames,
        "train_filenames": train_files,
        "val_filenames": test_files,
        "test_filenames": test_files,
    }
    (out_dir / "transforms.json").write_text(json.dumps(meta, indent=1))
    summary = {
        "num_images": len(posed.names),
        "num_train": len(split.train),
        "num_train_registered": len(train_rows),
        "num_test": len(test_rows),
        "num_test_registered": int(sum(bool(posed.poses.registered[r]) for r in test_rows)),
        "test_names": [posed.names[r] for r in test_rows],
        "normalisation_scale": scale,
    }
    (out_dir / "protocol.json").write_text(json.dumps(summary, indent=1))
    return summary


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ImageScore:
    """Metrics of one rendered test image (lpips None when not computed)."""

    name: str
    registered: bool
    psnr: float
    ssim: float
    lpips: float | None = None


@dataclass(frozen=True)
class PsnrResult:
    """The protocol's outcome for one scene.

    psnr / ssim / lpips: means over all test images (lpips None without local weights).
    images: per test image scores, in name order.
    """

    scene: str
    psnr: float
    ssim: float
    lpips: float | None
    images: list[ImageScore]
    num_images: int
    num_train: int
    num_train_registered: int
    num_test: int
    num_test_registered: int
    iterations: int
    train_seconds: float
    eval_seconds: float
    config: dict
    protocol_key: str = ""

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["protocol_version"] = PROTOCOL_VERSION
        return d

    @staticmethod
    def from_dict(d: dict) -> PsnrResult:
        d = {k: v for k, v in d.items() if k != "protocol_version"}
        d["images"] = [ImageScore(**s) for s in d["images"]]
        return PsnrResult(**d)


def _protocol_key(posed: PosedImages, cfg_dict: dict) -> str:
    """Hash of everything a result depends on: image names and folder, cameras, settings."""
    h = hashlib.sha256()
    h.update(
        json.dumps(
            {"v": PROTOCOL_VERSION, "dir": str(posed.image_dir), "names": posed.names, "config": cfg_dict},
            sort_keys=True,
        ).encode()
    )
    for a in (posed.poses.R, posed.poses.t, posed.poses.registered, posed.params, posed.sizes):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _config_dict(config: PsnrConfig) -> dict:
    d = dataclasses.asdict(config)
    d.pop("keep_training_outputs")
    d["num_proposal_samples_per_ray"] = list(d["num_proposal_samples_per_ray"])
    return d


def run_psnr(
    posed: PosedImages,
    output_dir: Path,
    config: PsnrConfig = PsnrConfig(),
    scene: str | None = None,
    progress=None,
) -> PsnrResult:
    """Run the protocol on one scene; writes ``output_dir/psnr.json`` and returns its content.

    Reuses a finished ``psnr.json``, and a finished Nerfacto checkpoint under
    ``output_dir/nerfacto`` (evaluation only), when they were made from the same cameras and
    settings (a hash of both is stored with them), so an interrupted benchmark resumes.
    progress: optional callable ``progress(message: str)`` for status lines.
    """
    import torch

    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    scene = scene or posed.image_dir.parent.name or posed.image_dir.name
    result_path = output_dir / "psnr.json"
    cfg_dict = _config_dict(config)
    key = _protocol_key(posed, cfg_dict)
    if result_path.exists():
        previous = json.loads(result_path.read_text())
        if previous.get("protocol_key") == key:
            logger.info("%s: reusing %s", scene, result_path)
            return PsnrResult.from_dict(previous)

    split = split_train_test(posed.names, config.test_start, config.test_every)
    if not split.test:
        raise ValueError(f"{posed.image_dir}: {len(posed.names)} images give no test image for [4::8]")
    data_dir = output_dir / "protocol_data"
    if data_dir.exists():
        shutil.rmtree(data_dir)
    summary = write_protocol_dataset(posed, split, data_dir, config.max_image_size)
    trainer_config = nerfacto_trainer_config(data_dir, output_dir, config)

    set_seed(config.seed)
    key_path = output_dir / "nerfacto" / "protocol_key.json"
    stored = json.loads(key_path.read_text()) if key_path.exists() else {}
    ckpt = final_checkpoint(trainer_config)
    with quiet_nerfstudio():
        if ckpt is not None and stored.get("key") == key:
            # a finished training of exactly these cameras and settings: only evaluate it
            train_seconds = float(stored["train_seconds"])
            if progress:
                progress(f"{scene}: reusing {ckpt}")
        else:
            if progress:
                progress(f"{scene}: training Nerfacto for {config.iterations} iterations")
            t0 = time.perf_counter()
            trainer = trainer_config.setup(local_rank=0, world_size=1)
            trainer.setup(test_mode="test")
            trainer.train()
            train_seconds = time.perf_counter() - t0
            del trainer
            ckpt = final_checkpoint(trainer_config)
            if ckpt is None:
                raise RuntimeError(
                    f"{scene}: Nerfacto finished without a checkpoint in {trainer_config.get_checkpoint_dir()}"
                )
            key_path.write_text(json.dumps({"key": key, "train_seconds": train_seconds}))
        logger.info("%s: trained in %.1f s", scene, train_seconds)
        # evaluate as ns-eval does: a freshly built pipeline with the final checkpoint loaded (its
        # training-time state such as the proposal-weight annealing is not carried over)
        pipeline = trainer_config.pipeline.setup(device=resolve_device(config.device), test_mode="test")
        state = load_nerfstudio_checkpoint(ckpt)
        pipeline.load_pipeline(state["pipeline"], state["step"])

    t0 = time.perf_counter()
    dataset = pipeline.datamanager.eval_dataset
    names_by_file = {f"images/{_out_name(n)}": n for n in summary["test_names"]}
    registered = {n: bool(posed.poses.registered[posed.names.index(n)]) for n in summary["test_names"]}
    scores = []
    pipeline.eval()
    with quiet_nerfstudio(), torch.no_grad():
        for camera, batch in pipeline.datamanager.fixed_indices_eval_dataloader:
            outputs = pipeline.model.get_outputs_for_camera(camera=camera)
            metrics, _ = pipeline.model.get_image_metrics_and_images(outputs, batch)
            file_name = dataset.image_filenames[int(batch["image_idx"])]
            name = names_by_file[f"images/{Path(file_name).name}"]
            lp = metrics.get("lpips")
            logger.info("%s: rendered %s, PSNR %.2f", scene, file_name, metrics["psnr"])
            scores.append(
                ImageScore(
                    name=name,
                    registered=registered[name],
                    psnr=float(metrics["psnr"]),
                    ssim=float(metrics["ssim"]),
                    lpips=None if lp is None or math.isnan(lp) else float(lp),
                )
            )
    eval_seconds = time.perf_counter() - t0
    scores.sort(key=lambda s: summary["test_names"].index(s.name))
    if len(scores) != summary["num_test"]:
        raise RuntimeError(f"{scene}: rendered {len(scores)} test images, expected {summary['num_test']}")
    lpips_values = [s.lpips for s in scores if s.lpips is not None]
    result = PsnrResult(
        scene=scene,
        psnr=float(np.mean([s.psnr for s in scores])),
        ssim=float(np.mean([s.ssim for s in scores])),
        lpips=float(np.mean(lpips_values)) if len(lpips_values) == len(scores) else None,
        images=scores,
        num_images=summary["num_images"],
        num_train=summary["num_train"],
        num_train_registered=summary["num_train_registered"],
        num_test=summary["num_test"],
        num_test_registered=summary["num_test_registered"],
        iterations=config.iterations,
        train_seconds=train_seconds,
        eval_seconds=eval_seconds,
        config=cfg_dict,
        protocol_key=key,
    )
    result_path.write_text(json.dumps(result.to_dict(), indent=1))
    if not config.keep_training_outputs:
        shutil.rmtree(data_dir, ignore_errors=True)
        shutil.rmtree(output_dir / "nerfacto", ignore_errors=True)
    return result
