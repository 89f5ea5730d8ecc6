"""The classical anchors: COLMAP incremental mapping and COLMAP's global mapper (GLOMAP).

Both run through pycolmap on the same inputs as our pipeline: SIFT features, exhaustive
matching with geometric verification, then ``incremental_mapping`` or ``global_mapping``, with
one camera shared by all images whose focal length is unknown (COLMAP starts from
1.2 x max(width, height) and refines it in bundle adjustment). When mapping produces several
models, the one with the most registered images is the result; images outside it are
unregistered.

Poses come out as ``cam_from_world`` with OpenCV axes (COLMAP's own convention, no conversion)
and intrinsics at the resolution of the image files (SIFT may run on a downscaled copy,
``max_image_size``, but COLMAP keeps keypoints and cameras in original pixels).
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from glob3r_ns.evaluation.ground_truth import IMAGE_EXTENSIONS, colmap_camera_to_opencv
from glob3r_ns.evaluation.splits import sort_names
from glob3r_ns.types import CameraModel, Cameras, Poses

__all__ = ["MAPPERS", "ColmapResult", "list_images", "run_colmap"]

logger = logging.getLogger(__name__)

Mapper = Literal["incremental", "global"]
MAPPERS: tuple[str, ...] = ("incremental", "global")


@dataclass(frozen=True)
class ColmapResult:
    """One COLMAP reconstruction of an image folder.

    names: (N,) every input image, relative to ``image_dir``, in natural order.
    poses: ``cam_from_world`` OpenCV, R (N, 3, 3), t (N, 3), registered (N,) (identity rows for
        unregistered images).
    cameras: the registered images' cameras (one with ``single_camera``), OpenCV-layout params at the
        image files' resolution.
    camera_of_image: (N,) int index into cameras (all 0 with one shared camera; unregistered 0).
    num_registered: images in the chosen model.
    timings: seconds of "extraction", "matching", "mapping" and "total" (their sum).
    model_dir: folder of the chosen model (COLMAP binary format), or None if mapping failed.
    mapper: "incremental" or "global".
    """

    names: list[str]
    poses: Poses
    cameras: Cameras
    camera_of_image: np.ndarray
    num_registered: int
    timings: dict[str, float]
    model_dir: Path | None
    mapper: str = "incremental"
    num_models: int = field(default=0)

    @property
    def focal(self) -> float:
        """Mean of fx and fy of the shared camera, pixels of the image files."""
        return float(0.5 * (self.cameras.params[0, 0] + self.cameras.params[0, 1]))


def list_images(image_dir: Path) -> list[str]:
    """Image files under ``image_dir`` (recursively), relative paths in natural order."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise FileNotFoundError(f"{image_dir}: image folder not found")
    names = [
        p.relative_to(image_dir).as_posix()
        for p in image_dir.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
    ]
    if not names:
        raise ValueError(f"{image_dir}: no images ({', '.join(IMAGE_EXTENSIONS)}) in this folder")
    return sort_names(names)


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:
        return im.size


def run_colmap(
    image_dir: Path,
    work_dir: Path,
    mapper: Mapper = "incremental",
    max_image_size: int = 3200,
    camera_model: str = "SIMPLE_RADIAL",
    max_num_features: int = 8192,
    num_threads: int = -1,
    image_names: list[str] | None = None,
    single_camera: bool = True,
) -> ColmapResult:
    """Reconstruct ``image_dir`` with pycolmap; SIFT + exhaustive matching + ``mapper``.

    work_dir: scratch folder (``database.db`` and ``sparse/<k>`` models); an earlier database
        and models there are removed so that timings are of a fresh run.
    mapper: "incremental" (``pycolmap.incremental_mapping``) or "global" (``global_mapping``).
    max_image_size: SIFT runs on images downscaled to this longest side (COLMAP default 3200).
    camera_model: COLMAP model of the single shared camera (focal length unknown).
    max_num_features: SIFT features per image (COLMAP default 8192).
    num_threads: CPU threads (-1 = all).
    image_names: a subset of the folder (relative paths); default every image in it.
    single_camera: one camera for every image (the benchmarks' posed sets); False: COLMAP's
        ``CameraMode.AUTO`` (a camera per image size and EXIF focal, as for a photo collection),
        and the result's cameras are those of the registered images (``camera_of_image``).
    """
    import pycolmap

    if mapper not in MAPPERS:
        raise ValueError(f"mapper must be one of {MAPPERS}, got {mapper!r}")
    image_dir = Path(image_dir)
    work_dir = Path(work_dir)
    names = sort_names(image_names) if image_names is not None else list_images(image_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    database = work_dir / "database.db"
    sparse = work_dir / "sparse"
    if database.exists():
        database.unlink()
    if sparse.exists():
        shutil.rmtree(sparse)
    sparse.mkdir()

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = int(max_image_size)
    extraction.num_threads = int(num_threads)
    extraction.sift.max_num_features = int(max_num_features)
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = int(num_threads)

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE if single_camera else pycolmap.CameraMode.AUTO,
        reader_options=reader,
        extraction_options=extraction,
    )
    timings["extraction"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pycolmap.match_exhaustive(database, matching_options=matching)
    timings["matching"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if mapper == "incremental":
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = int(num_threads)
        models = pycolmap.incremental_mapping(database, image_dir, sparse, options=options)
    else:
        options = pycolmap.GlobalPipelineOptions()
        options.num_threads = int(num_threads)
        models = pycolmap.global_mapping(database, image_dir, sparse, options=options)
    timings["mapping"] = time.perf_counter() - t0
    timings["total"] = timings["extraction"] + timings["matching"] + timings["mapping"]

    n = len(names)
    R = np.tile(np.eye(3), (n, 1, 1))
    t = np.zeros((n, 3))
    registered = np.zeros(n, dtype=bool)
    model_dir = None
    if models:
        best = max(models, key=lambda k: models[k].num_reg_images())
        rec = models[best]
        model_dir = sparse / str(best)
        if not (model_dir / "images.bin").exists():
            model_dir.mkdir(parents=True, exist_ok=True)
            rec.write(model_dir)
        row_of = {name: k for k, name in enumerate(names)}
        camera_ids: list[int] = []
        camera_of_image = np.zeros(n, dtype=np.int64)
        for image_id in rec.reg_image_ids():
            image = rec.image(image_id)
            k = row_of.get(image.name)
            if k is None:
                continue
            pose = image.cam_from_world()
            R[k] = np.asarray(pose.rotation.matrix(), dtype=np.float64)
            t[k] = np.asarray(pose.translation, dtype=np.float64)
            registered[k] = True
            if image.camera_id not in camera_ids:
                camera_ids.append(image.camera_id)
            camera_of_image[k] = camera_ids.index(image.camera_id)
        cams = [rec.camera(c) for c in camera_ids]
        params = np.stack([colmap_camera_to_opencv(c) for c in cams])
        sizes = np.array([[c.width, c.height] for c in cams])
    else:
        logger.warning("%s: COLMAP %s mapping registered no image", image_dir, mapper)
        w, h = _image_size(image_dir / names[0])
        f = 1.2 * max(w, h)  # COLMAP's initial focal guess
        params = np.array([[f, f, w / 2, h / 2, 0, 0, 0, 0]], dtype=np.float64)
        sizes = np.array([[w, h]])
        camera_of_image = np.zeros(n, dtype=np.int64)
    try:
        model_enum = CameraModel(camera_model)
    except ValueError:
        model_enum = CameraModel.OPENCV
    return ColmapResult(
        names=names,
        poses=Poses(R=R, t=t, registered=registered),
        cameras=Cameras(params=params, sizes=sizes, model=model_enum),
        camera_of_image=camera_of_image,
        num_registered=int(registered.sum()),
        timings=timings,
        model_dir=model_dir,
        mapper=mapper,
        num_models=len(models) if models else 0,
    )
