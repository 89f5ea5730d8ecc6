"""Export: write a reconstruction as the dataset ``ns-process-data images`` would write.

Output folder layout (every path relative to ``output_dir``)::

    transforms.json          nerfstudio cameras (written last, atomically)
    sparse_pc.ply            coloured sparse points, ASCII, in transforms.json coordinates
    sparse/0/{cameras,images,points3D}.bin   COLMAP binary model (plus pycolmap's rigs/frames.bin)
    images/NAME              full-resolution images (copied unless already there)
    images_2/ images_4/ ...  downscales (``num_downscales``; written by ``write_downscales``)
    depth/STEM.png           16-bit depth, ``depth_scale_to_integer_factor`` units per scene unit
    depths_2/ depths_4/ ...  nearest-neighbour downscales of the depth maps
    confidence/STEM.png      16-bit depth confidence, value / 65535 in [0, 1]
    depth_npy/STEM.npy       float32 depth in scene units (same pixels as depth/, 0 = invalid)
    dense_pc.ply             coloured fused dense points (confident pixels), transforms.json coordinates
    undistorted/             when the camera has distortion, what COLMAP's image undistorter writes:
                             images/, sparse/0 (PINHOLE), plus depth/ (PNG), depth_npy/, confidence/
                             resampled onto the undistorted images (for the original 3DGS / gsplat)

Conventions converted here (and nowhere else):
- Our poses are ``cam_from_world`` with OpenCV camera axes. transforms.json holds
  camera-to-world with OpenGL camera axes (y and z flipped) in a world rotated by
  ``applied_transform`` (x, y, z) -> (x, z, -y), exactly what nerfstudio 1.1.5's
  ``colmap_to_json`` does, so every nerfstudio dataparser reads our output as it reads COLMAP's.
  The COLMAP model in ``sparse/0`` stays in the reconstruction's own world, as COLMAP's does.
- Pixel coordinates: the centre of the top-left pixel is (0.5, 0.5) in our values, in COLMAP
  and in nerfstudio (whose cx, cy come straight from COLMAP), so principal points and keypoints
  are copied without a half-pixel shift.
- Resolution: the pipeline works at a reduced resolution; everything written refers to the
  full-resolution files in ``images/``. Intrinsics and keypoints are scaled per axis by
  original size / working size (what a resize of the whole image does to continuous pixel
  coordinates with the +0.5 convention); distortion coefficients are resolution-free.
- Depth: z-depth in scene units (the units of transforms.json), stored as
  ``round(depth * depth_scale_to_integer_factor)`` in a 16-bit PNG, 0 = invalid. With the
  default factor 1000 this is what nerfstudio's ``depth_unit_scale_factor`` default (1e-3)
  reads back. Depth maps are upsampled to full resolution with nearest-neighbour sampling.

Atomicity: files are written to temporary names inside ``output_dir`` and moved into place
with ``os.replace``; folders are built under a temporary name and swapped in; an existing
transforms.json is removed first and the new one is written last, so a killed export leaves
either no transforms.json or a complete, consistent one.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from glob3r_ns.output_dir import mkdtemp, mkstemp
from glob3r_ns.types import CameraModel, DenseDepth, ImageSet, Reconstruction

__all__ = [
    "APPLIED_TRANSFORM",
    "CONFIDENCE_SCALE",
    "ExportResult",
    "camera_to_world_opengl",
    "colmap_params",
    "copy_image_upright",
    "default_image_paths",
    "depth_file_name",
    "export_reconstruction",
    "full_resolution_params",
    "write_downscales",
    "write_undistorted",
]

logger = logging.getLogger(__name__)

APPLIED_TRANSFORM = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0]], dtype=np.float64
)
"""(3, 4) world transform nerfstudio applies to COLMAP worlds: (x, y, z) -> (x, z, -y)."""

CONFIDENCE_SCALE = 65535.0
"""Confidence c in [0, 1] is stored as round(c * CONFIDENCE_SCALE) in a 16-bit PNG."""

_TMP_PREFIX = ".glob3r-tmp-"


@dataclass(frozen=True)
class ExportResult:
    """What ``export_reconstruction`` wrote.

    transforms_path, ply_path: the files; colmap_dir: the COLMAP model folder (``sparse/0``).
    depth_dir, confidence_dir: ``depth/`` and ``confidence/`` or None when no depth was given.
    frame_paths: transforms.json ``file_path`` of each registered image, in frame order.
    unregistered: names (``ImageSet.names``) of images without a pose, left out of the frames.
    applied_transform: (3, 4) the world transform written to transforms.json.
    mean_reprojection_error: mean pixel error of the written observations (full resolution).
    num_points: points written to sparse_pc.ply and points3D.bin.
    dense_ply_path: dense_pc.ply, or None without depth. undistorted_dir: ``undistorted/`` or None
    (pinhole camera, or no images in the output). skipped_depth: names of registered images that
    got no depth (their depth maps are written as all-invalid), with the reason.
    """

    output_dir: Path
    transforms_path: Path
    ply_path: Path
    colmap_dir: Path
    depth_dir: Path | None
    confidence_dir: Path | None
    frame_paths: list[str]
    unregistered: list[str]
    applied_transform: np.ndarray
    mean_reprojection_error: float
    num_points: int
    dense_ply_path: Path | None = None
    undistorted_dir: Path | None = None
    skipped_depth: dict[str, str] | None = None

    @property
    def num_registered(self) -> int:
        return len(self.frame_paths)


# ----------------------------------------------------------------------------- conventions


def camera_to_world_opengl(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) nerfstudio ``transform_matrix`` from a ``cam_from_world`` pose (R (3, 3), t (3,)).

    Inverts the pose, flips the camera's y and z axes (OpenCV -> OpenGL) and applies
    ``APPLIED_TRANSFORM`` to the world, as nerfstudio's ``colmap_to_json`` does.
    """
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    c2w[0:3, 1:3] *= -1.0
    world = np.eye(4)
    world[:3, :] = APPLIED_TRANSFORM
    return world @ c2w


def full_resolution_params(params: np.ndarray, work_size: np.ndarray, full_size: np.ndarray) -> np.ndarray:
    """(8,) OpenCV params at full resolution from (8,) params at working resolution.

    work_size, full_size: (width, height). fx, cx scale by full_w / work_w and fy, cy by
    full_h / work_h (+0.5 pixel-centre convention, so no offset); k1, k2, p1, p2 are unchanged.
    """
    sx = float(full_size[0]) / float(work_size[0])
    sy = float(full_size[1]) / float(work_size[1])
    out = np.asarray(params, dtype=np.float64).copy()
    out[[0, 2]] *= sx
    out[[1, 3]] *= sy
    return out


def colmap_params(params: np.ndarray, model: CameraModel) -> np.ndarray:
    """COLMAP parameter vector of ``model`` from (8,) OpenCV-layout params.

    Tied focal models (SIMPLE_*, RADIAL) take ``fx`` as their single focal length.
    """
    fx, fy, cx, cy, k1, k2, p1, p2 = (float(v) for v in params)
    if model == CameraModel.SIMPLE_PINHOLE:
        return np.array([fx, cx, cy])
    if model == CameraModel.PINHOLE:
        return np.array([fx, fy, cx, cy])
    if model == CameraModel.SIMPLE_RADIAL:
        return np.array([fx, cx, cy, k1])
    if model == CameraModel.RADIAL:
        return np.array([fx, cx, cy, k1, k2])
    if model == CameraModel.OPENCV:
        return np.array([fx, fy, cx, cy, k1, k2, p1, p2])
    raise ValueError(f"Unsupported camera model {model}")


def _intrinsics_json(params: np.ndarray, model: CameraModel, size: tuple[int, int]) -> dict:
    """transforms.json intrinsics, as nerfstudio's ``parse_colmap_camera_params`` writes them:
    every pinhole/radial COLMAP model becomes nerfstudio's "OPENCV" camera model."""
    p = colmap_params(params, model)
    out: dict = {"w": int(size[0]), "h": int(size[1])}
    if model in (CameraModel.SIMPLE_PINHOLE, CameraModel.SIMPLE_RADIAL, CameraModel.RADIAL):
        out.update(fl_x=float(p[0]), fl_y=float(p[0]), cx=float(p[1]), cy=float(p[2]))
        k1 = float(p[3]) if model != CameraModel.SIMPLE_PINHOLE else 0.0
        k2 = float(p[4]) if model == CameraModel.RADIAL else 0.0
        out.update(k1=k1, k2=k2, p1=0.0, p2=0.0)
    elif model == CameraModel.PINHOLE:
        out.update(fl_x=float(p[0]), fl_y=float(p[1]), cx=float(p[2]), cy=float(p[3]))
        out.update(k1=0.0, k2=0.0, p1=0.0, p2=0.0)
    else:
        out.update(fl_x=float(p[0]), fl_y=float(p[1]), cx=float(p[2]), cy=float(p[3]))
        out.update(k1=float(p[4]), k2=float(p[5]), p1=float(p[6]), p2=float(p[7]))
    out["camera_model"] = "OPENCV"
    return out


def depth_file_name(image_name: str) -> str:
    """File name of an image's depth / confidence map: its base name with a .png suffix."""
    return Path(image_name).with_suffix(".png").name


# ----------------------------------------------------------------------------- atomic writes


def _atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file beside ``path``, fsync, then ``os.replace`` it (the file
    gets the umask's mode, 0644 under umask 022, not mkstemp's 0600)."""
    fd, tmp = mkstemp(prefix=_TMP_PREFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _new_tmp_dir(output_dir: Path) -> Path:
    """A temporary folder in ``output_dir`` with the umask's mode (0755, not mkdtemp's 0700)."""
    return mkdtemp(prefix=_TMP_PREFIX, dir=output_dir)


def _swap_dir_in(tmp_dir: Path, final_dir: Path) -> None:
    """Move the finished ``tmp_dir`` to ``final_dir``, replacing an existing folder there."""
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if final_dir.exists():
        old = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX, dir=final_dir.parent)) / "old"
        os.replace(final_dir, old)
    os.replace(tmp_dir, final_dir)
    if old is not None:
        shutil.rmtree(old.parent, ignore_errors=True)


def _remove_stale_tmp(output_dir: Path) -> None:
    """Delete temporary files a killed export left behind (only names with our prefix)."""
    for folder in (output_dir, output_dir / "sparse", output_dir / "images"):
        if folder.is_dir():
            for p in folder.glob(_TMP_PREFIX + "*"):
                if p.is_dir():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)


def _remove_stale_depth(output_dir: Path, num_downscales: int) -> None:
    """Remove depth folders of an earlier export that this one does not write
    (``num_downscales`` -1: no depth at all, so depth/ and confidence/ go too)."""
    stale = [] if num_downscales >= 0 else [output_dir / "depth", output_dir / "confidence", output_dir / "depth_npy"]
    stale += [output_dir / f"depths_{2**k}" for k in range(max(num_downscales, 0) + 1, 8)]
    for folder in stale:
        if folder.is_dir():
            shutil.rmtree(folder)
    if num_downscales < 0:
        (output_dir / "dense_pc.ply").unlink(missing_ok=True)


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image):
        raise OSError(f"Could not write {path}")


# ----------------------------------------------------------------------------- downscales


def write_downscales(
    src: Path, dst_root: Path, folder: str, num_downscales: int, *, nearest: bool = False
) -> list[Path]:
    """Write ``dst_root/{folder}_{2**k}/NAME`` for k = 1..num_downscales from every file in ``src``.

    Sizes are ``(w // 2**k, h // 2**k)``, the sizes nerfstudio's ``rescale_output_resolution``
    gives its cameras. Area averaging for images, nearest-neighbour (``nearest``) for depth
    maps. Each folder is built under a temporary name and swapped in. Returns the folders.
    """
    names = sorted(p.name for p in src.iterdir() if p.is_file() and not p.name.startswith("."))
    out_dirs = []
    for k in range(1, num_downscales + 1):
        factor = 2**k
        tmp = _new_tmp_dir(dst_root)
        try:
            for name in names:
                image = cv2.imread(str(src / name), cv2.IMREAD_UNCHANGED)
                if image is None:
                    raise OSError(f"Could not read {src / name} to downscale it")
                h, w = image.shape[:2]
                size = (max(1, w // factor), max(1, h // factor))
                interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
                _imwrite(tmp / name, cv2.resize(image, size, interpolation=interp))
            final = dst_root / f"{folder}_{factor}"
            _swap_dir_in(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        out_dirs.append(final)
    return out_dirs


# ----------------------------------------------------------------------------- export


def _check_inputs(recon: Reconstruction, images: ImageSet, image_paths: list[str] | None) -> None:
    if list(recon.names) != list(images.names):
        raise ValueError("Reconstruction.names and ImageSet.names differ; export needs the same images")
    if image_paths is not None:
        if len(image_paths) != len(images.names):
            raise ValueError(f"image_paths has {len(image_paths)} entries for {len(images.names)} images")
        if len(set(image_paths)) != len(image_paths):
            raise ValueError("image_paths must be unique")
    n = len(images.names)
    if (
        recon.poses.R.shape != (n, 3, 3)
        or recon.poses.t.shape != (n, 3)
        or recon.camera_of_image.shape != (n,)
    ):
        raise ValueError("Reconstruction poses / camera_of_image do not match the number of images")
    if recon.points.shape[0] != recon.tracks.num_points or recon.colors.shape != recon.points.shape:
        raise ValueError("Reconstruction points, colors and tracks.num_points disagree")


def _full_sizes(recon: Reconstruction, images: ImageSet) -> np.ndarray:
    """(C, 2) full-resolution (width, height) of each camera; all its images must agree."""
    sizes = np.zeros((recon.cameras.num_cameras, 2), dtype=np.int64)
    for c in range(recon.cameras.num_cameras):
        members = np.flatnonzero(recon.camera_of_image == c)
        if members.size == 0:
            # A camera without images: its working size scaled like the first image's.
            sizes[c] = np.round(recon.cameras.sizes[c] / float(images.scales[0])).astype(np.int64)
            continue
        own = images.original_sizes[members]
        if np.any(own != own[0]):
            bad = [images.names[i] for i in members[np.any(own != own[0], axis=1)]][:3]
            raise ValueError(
                f"Images sharing camera {c} have different sizes on disk (e.g. {bad}); "
                "use per-frame intrinsics for mixed image sizes"
            )
        sizes[c] = own[0]
    return sizes


def _full_uv(recon: Reconstruction, images: ImageSet, full_sizes: np.ndarray) -> np.ndarray:
    """(O, 2) observation pixels at full resolution (per-axis scale, +0.5 convention kept)."""
    cam = recon.camera_of_image[recon.tracks.image_ids]
    scale = full_sizes[cam].astype(np.float64) / recon.cameras.sizes[cam].astype(np.float64)
    return recon.tracks.uv * scale


def copy_image_upright(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` byte for byte, unless its EXIF orientation rotates it: then write
    the upright pixels (what the pipeline saw; nerfstudio reads files without EXIF rotation)."""
    from PIL import Image, ImageOps

    with Image.open(src) as im:
        orientation = im.getexif().get(0x0112, 1)
        if orientation in (None, 1):
            shutil.copyfile(src, dst)
            return
        fmt = im.format or "PNG"
        upright = ImageOps.exif_transpose(im)
        upright.save(dst, format=fmt, **({"quality": 95} if fmt == "JPEG" else {}))


def _copy_images(images: ImageSet, image_dir: Path, file_names: list[str]) -> None:
    """Copy the original files into ``image_dir`` (skipping files already there)."""
    image_dir.mkdir(parents=True, exist_ok=True)
    for name, out_name in zip(images.names, file_names, strict=True):
        src, dst = images.root / name, image_dir / out_name
        if dst.exists() and src.exists() and os.path.samefile(src, dst):
            continue
        if not src.is_file():
            raise FileNotFoundError(f"Image {src} is missing; export copies the originals from ImageSet.root")
        fd, tmp = mkstemp(prefix=_TMP_PREFIX, suffix=Path(out_name).suffix, dir=image_dir)
        os.close(fd)
        try:
            copy_image_upright(src, Path(tmp))
            os.replace(tmp, dst)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def default_image_paths(names: list[str]) -> list[str]:
    """File names inside ``images/`` for ``ImageSet.names``: the names themselves, with folder
    separators replaced by "_" for images found in subfolders."""
    out = [Path(n).as_posix().replace("/", "_") for n in names]
    if len(set(out)) != len(out):
        raise ValueError("Image names collide after flattening subfolders; pass image_paths explicitly")
    return out


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    """ASCII PLY with float x, y, z and uint8 red, green, blue (nerfstudio's sparse_pc.ply format)."""
    lines = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(points)}",
        "property float x",
        "property float y",
        "property float z",
        "property uint8 red",
        "property uint8 green",
        "property uint8 blue",
        "end_header",
    ]
    pts = points.astype(np.float32)
    body = [f"{x:8f} {y:8f} {z:8f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(pts, colors.astype(np.uint8))]
    _atomic_write_text(path, "\n".join(lines + body) + "\n")


def _write_colmap(
    tmp_dir: Path,
    recon: Reconstruction,
    file_names: list[str],
    full_params: np.ndarray,
    full_sizes: np.ndarray,
    uv_full: np.ndarray,
) -> float:
    """Write the COLMAP binary model of the registered images into ``tmp_dir``.

    Camera ids are camera index + 1, image ids image index + 1 (the ``colmap_im_id`` of
    transforms.json). Every point is written; observations in unregistered images are dropped.
    Returns the mean reprojection error pycolmap computes for the written model.
    """
    import pycolmap  # imported here: only the export needs it

    rec = pycolmap.Reconstruction()
    for c in range(recon.cameras.num_cameras):
        cam = pycolmap.Camera(
            model=recon.cameras.model.value,
            width=int(full_sizes[c, 0]),
            height=int(full_sizes[c, 1]),
            params=colmap_params(full_params[c], recon.cameras.model),
            camera_id=c + 1,
        )
        rec.add_camera_with_trivial_rig(cam)

    tracks = recon.tracks
    registered = recon.poses.registered
    keep = registered[tracks.image_ids]
    obs_image, obs_point, obs_uv = tracks.image_ids[keep], tracks.point_ids[keep], uv_full[keep]
    order = np.lexsort((obs_point, obs_image))
    obs_image, obs_point, obs_uv = obs_image[order], obs_point[order], obs_uv[order]
    starts = np.searchsorted(obs_image, np.arange(len(file_names) + 1))
    # point2D index of each observation inside its image
    point2d_idx = np.arange(obs_image.shape[0]) - starts[obs_image]

    for i in np.flatnonzero(registered):
        sl = slice(starts[i], starts[i + 1])
        image = pycolmap.Image(
            name=file_names[i],
            keypoints=np.ascontiguousarray(obs_uv[sl], dtype=np.float64).reshape(-1, 2),
            camera_id=int(recon.camera_of_image[i]) + 1,
            image_id=int(i) + 1,
        )
        pose = pycolmap.Rigid3d(np.c_[recon.poses.R[i], recon.poses.t[i]])
        rec.add_image_with_trivial_frame(image, pose)

    by_point = np.argsort(obs_point, kind="stable")
    pstarts = np.searchsorted(obs_point[by_point], np.arange(recon.points.shape[0] + 1))
    for p in range(recon.points.shape[0]):
        idx = by_point[pstarts[p] : pstarts[p + 1]]
        track = pycolmap.Track(
            [pycolmap.TrackElement(int(obs_image[o]) + 1, int(point2d_idx[o])) for o in idx]
        )
        rec.add_point3D(recon.points[p].astype(np.float64), track, recon.colors[p].astype(np.uint8))
    rec.update_point_3d_errors()
    rec.write_binary(str(tmp_dir))
    return float(rec.compute_mean_reprojection_error())


def _write_depth(
    depth: DenseDepth,
    recon: Reconstruction,
    registered: np.ndarray,
    full_sizes: np.ndarray,
    depth_dir: Path,
    conf_dir: Path,
    names: list[str],
    factor: float,
    npy_dir: Path | None = None,
) -> None:
    """16-bit depth and confidence PNGs of every image at full resolution (and float32
    ``STEM.npy`` depth in scene units into ``npy_dir``).

    Images without a depth map, and unregistered images (whose depth is not aligned to the
    reconstruction), get an all-zero (invalid) map: nerfstudio needs depth for every frame or
    for none, and evaluation splits may include unregistered images.
    """
    overflow = 0
    for i in range(len(names)):
        w, h = (int(v) for v in full_sizes[recon.camera_of_image[i]])
        d = depth.depth.get(int(i)) if registered[i] else None
        c = depth.confidence.get(int(i))
        if d is None:
            d_full = np.zeros((h, w), np.float32)
            c_full = np.zeros((h, w), np.float32)
        else:
            d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
            d_full = cv2.resize(d, (w, h), interpolation=cv2.INTER_NEAREST)
            c = np.ones_like(d) if c is None else np.clip(np.nan_to_num(c.astype(np.float32)), 0.0, 1.0)
            c_full = cv2.resize(c, (w, h), interpolation=cv2.INTER_NEAREST)
        if npy_dir is not None:
            np.save(npy_dir / Path(names[i]).with_suffix(".npy").name, d_full.astype(np.float32))
        scaled = np.round(d_full.astype(np.float64) * factor)
        too_far = scaled > 65535
        overflow += int(too_far.sum())
        scaled[too_far] = 0
        _imwrite(depth_dir / names[i], scaled.astype(np.uint16))
        _imwrite(conf_dir / names[i], np.round(c_full * CONFIDENCE_SCALE).astype(np.uint16))
    if overflow:
        logger.warning(
            "%d depth pixels exceed %.1f scene units and were written as invalid (0); lower "
            "depth_scale_to_integer_factor and pass 1/factor as depth_unit_scale_factor to keep them",
            overflow,
            65535 / factor,
        )


def _transforms_dict(
    recon: Reconstruction,
    file_names: list[str],
    full_params: np.ndarray,
    full_sizes: np.ndarray,
    depth_names: list[str] | None,
    depth_factor: float,
    ply_file_name: str,
) -> dict:
    """The content of transforms.json, laid out as nerfstudio's ``colmap_to_json`` lays it out:
    shared intrinsics at the top level for one camera, per-frame intrinsics otherwise; frames of
    registered images in image order. Our own keys, which nerfstudio ignores: ``unregistered_frames``
    (images without a pose, so evaluation splits can still count them) and, with depth,
    ``depth_unit_scale_factor`` and per-frame ``depth_confidence_file_path``."""
    single_camera = recon.cameras.num_cameras == 1
    model = recon.cameras.model

    def entry(i: int) -> dict:
        frame: dict = {"file_path": Path("images", file_names[i]).as_posix()}
        if recon.poses.registered[i]:
            frame["transform_matrix"] = camera_to_world_opengl(recon.poses.R[i], recon.poses.t[i]).tolist()
            frame["colmap_im_id"] = i + 1
        if depth_names is not None:
            frame["depth_file_path"] = Path("depth", depth_names[i]).as_posix()
            frame["depth_confidence_file_path"] = Path("confidence", depth_names[i]).as_posix()
            frame["depth_npy_file_path"] = Path("depth_npy", depth_names[i]).with_suffix(".npy").as_posix()
        if not single_camera:
            c = int(recon.camera_of_image[i])
            frame.update(_intrinsics_json(full_params[c], model, tuple(full_sizes[c])))
        return frame

    out: dict = {}
    if single_camera:
        out.update(_intrinsics_json(full_params[0], model, tuple(full_sizes[0])))
    registered = recon.poses.registered.astype(bool)
    out["frames"] = [entry(int(i)) for i in np.flatnonzero(registered)]
    out["applied_transform"] = APPLIED_TRANSFORM.tolist()
    out["ply_file_path"] = ply_file_name
    out["unregistered_frames"] = [entry(int(i)) for i in np.flatnonzero(~registered)]
    if depth_names is not None:
        out["depth_unit_scale_factor"] = 1.0 / depth_factor
        out["dense_ply_file_path"] = "dense_pc.ply"
    return out


def export_reconstruction(
    recon: Reconstruction,
    images: ImageSet,
    output_dir: Path,
    *,
    image_paths: list[str] | None = None,
    depth: DenseDepth | None = None,
    num_downscales: int = 0,
    copy_images: bool = True,
    depth_scale_to_integer_factor: float = 1000.0,
    ply_file_name: str = "sparse_pc.ply",
) -> ExportResult:
    """Write ``recon`` into ``output_dir`` in the layout and conventions of ``ns-process-data images``.

    recon: the reconstruction (working-resolution intrinsics and pixels).
    images: the images it was computed from (names, original sizes, ``root`` for copying).
    image_paths: file names inside ``output_dir/images`` of each image (index-aligned with
        ``images.names``); default: ``images.names``.
    depth: dense depth to write (default: ``recon.dense``); None and no ``recon.dense`` = no depth.
    num_downscales: also write ``depths_2 .. depths_{2**n}`` (and ``images_2 ..`` when this call
        copies the images), to match the ``images_*`` folders nerfstudio may pick.
    copy_images: copy the original files into ``output_dir/images`` when they are not already
        there (False: the caller has written them).
    depth_scale_to_integer_factor: depth PNG value per scene unit (1 / depth_unit_scale_factor).
    Returns what was written; unregistered images are listed in ``ExportResult.unregistered``.
    """
    _check_inputs(recon, images, image_paths)
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    depth = depth if depth is not None else recon.dense
    file_names = list(image_paths) if image_paths is not None else default_image_paths(list(images.names))
    if any(Path(f).name != f for f in file_names):
        raise ValueError("image_paths must be plain file names inside output_dir/images (no folders)")
    registered = recon.poses.registered.astype(bool)
    if not registered.any():
        raise ValueError("No image is registered; there is nothing to export")

    transforms_path = output_dir / "transforms.json"
    _remove_stale_tmp(output_dir)
    # Remove a previous transforms.json first so that a run killed half-way never leaves an
    # old transforms.json pointing at a mix of old and new files.
    transforms_path.unlink(missing_ok=True)

    full_sizes = _full_sizes(recon, images)
    full_params = np.stack(
        [
            full_resolution_params(recon.cameras.params[c], recon.cameras.sizes[c], full_sizes[c])
            for c in range(recon.cameras.num_cameras)
        ]
    )
    uv_full = _full_uv(recon, images, full_sizes)

    if copy_images:
        _copy_images(images, output_dir / "images", file_names)
        if num_downscales > 0:
            write_downscales(output_dir / "images", output_dir, "images", num_downscales)

    # COLMAP model
    colmap_dir = output_dir / "sparse" / "0"
    colmap_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = _new_tmp_dir(colmap_dir.parent)
    try:
        mean_error = _write_colmap(tmp, recon, file_names, full_params, full_sizes, uv_full)
        _swap_dir_in(tmp, colmap_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    # Sparse point cloud in transforms.json coordinates
    points_ns = recon.points @ APPLIED_TRANSFORM[:, :3].T + APPLIED_TRANSFORM[:, 3]
    ply_path = output_dir / ply_file_name
    _write_ply(ply_path, points_ns, recon.colors)

    # Depth and confidence
    depth_dir = conf_dir = None
    depth_names = [depth_file_name(f) for f in file_names]
    if depth is not None:
        if len(set(depth_names)) != len(depth_names):
            raise ValueError(
                "Two images share a base name (e.g. a.jpg and a.png); their depth maps would collide"
            )
        tmp_d, tmp_c, tmp_n = _new_tmp_dir(output_dir), _new_tmp_dir(output_dir), _new_tmp_dir(output_dir)
        try:
            _write_depth(
                depth,
                recon,
                registered,
                full_sizes,
                tmp_d,
                tmp_c,
                depth_names,
                depth_scale_to_integer_factor,
                npy_dir=tmp_n,
            )
            depth_dir, conf_dir = output_dir / "depth", output_dir / "confidence"
            _swap_dir_in(tmp_d, depth_dir)
            _swap_dir_in(tmp_c, conf_dir)
            _swap_dir_in(tmp_n, output_dir / "depth_npy")
        except BaseException:
            for t in (tmp_d, tmp_c, tmp_n):
                shutil.rmtree(t, ignore_errors=True)
            raise
        if num_downscales > 0:
            write_downscales(depth_dir, output_dir, "depths", num_downscales, nearest=True)
        from glob3r_ns.mvs import fuse_point_cloud

        dense_points, dense_colors = fuse_point_cloud(
            depth, images.images, recon.cameras, recon.camera_of_image, recon.poses
        )
        dense_ply = output_dir / "dense_pc.ply"
        _write_ply(dense_ply, dense_points @ APPLIED_TRANSFORM[:, :3].T + APPLIED_TRANSFORM[:, 3], dense_colors)
    _remove_stale_depth(output_dir, num_downscales if depth_dir is not None else -1)
    undistorted_dir = None
    if np.any(recon.cameras.params[:, 4:8] != 0) and all(
        (output_dir / "images" / file_names[i]).is_file() for i in np.flatnonzero(registered)
    ):
        undistorted_dir = write_undistorted(
            output_dir, depth_names if depth_dir is not None else None, depth_scale_to_integer_factor
        )
    elif (output_dir / "undistorted").is_dir():
        shutil.rmtree(output_dir / "undistorted")

    # transforms.json, last
    out = _transforms_dict(
        recon,
        file_names,
        full_params,
        full_sizes,
        depth_names if depth_dir is not None else None,
        depth_scale_to_integer_factor,
        ply_file_name,
    )
    frames = out["frames"]
    frame_paths = [f["file_path"] for f in frames]
    unregistered = [images.names[i] for i in np.flatnonzero(~registered)]
    _atomic_write_text(transforms_path, json.dumps(out, indent=4))
    logger.info("Wrote %s (%d frames, %d unregistered)", transforms_path, len(frames), len(unregistered))

    return ExportResult(
        output_dir=output_dir,
        transforms_path=transforms_path,
        ply_path=ply_path,
        colmap_dir=colmap_dir,
        depth_dir=depth_dir,
        confidence_dir=conf_dir,
        frame_paths=frame_paths,
        unregistered=unregistered,
        applied_transform=APPLIED_TRANSFORM.copy(),
        mean_reprojection_error=mean_error,
        num_points=int(recon.points.shape[0]),
        dense_ply_path=output_dir / "dense_pc.ply" if depth_dir is not None else None,
        undistorted_dir=undistorted_dir,
        skipped_depth=(
            {images.names[i]: why for i, why in depth.skipped.items() if registered[i]} if depth is not None else None
        ),
    )


def write_undistorted(output_dir: Path, depth_names: list[str] | None, factor: float = 1000.0) -> Path:
    """Write ``output_dir/undistorted`` from ``output_dir/sparse/0`` and ``output_dir/images``, as
    COLMAP's image undistorter does (pycolmap.undistort_images: images/ and a PINHOLE model),
    with the model in ``sparse/0`` (where the original 3DGS trainer and gsplat look) instead of
    ``sparse/``; COLMAP's stereo/ workspace and scripts are left out. With ``depth_names`` the
    depth (``depth_npy/`` float, ``depth/`` PNG) and ``confidence/`` maps are resampled onto the
    undistorted images: each undistorted pixel takes the nearest pixel of the distorted map on the
    same ray (z-depth is unchanged by undistortion). Returns the folder."""
    import pycolmap

    tmp = _new_tmp_dir(output_dir)
    level = pycolmap.logging.minloglevel
    try:
        # COLMAP logs a line per image at INFO on stderr; our stage table reports the export
        pycolmap.logging.minloglevel = max(int(level), int(pycolmap.logging.Level.WARNING.value))
        try:
            pycolmap.undistort_images(str(tmp), str(output_dir / "sparse" / "0"), str(output_dir / "images"))
        finally:
            pycolmap.logging.minloglevel = level
        s0 = tmp / "sparse" / "0"
        s0.mkdir()
        for f in (tmp / "sparse").iterdir():
            if f.is_file():
                os.replace(f, s0 / f.name)
        shutil.rmtree(tmp / "stereo", ignore_errors=True)
        for f in tmp.glob("run-colmap-*.sh"):
            f.unlink()
        if depth_names is not None:
            _undistort_depth(output_dir, tmp, depth_names, factor)
        final = output_dir / "undistorted"
        _swap_dir_in(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _undistort_depth(output_dir: Path, out: Path, depth_names: list[str], factor: float) -> None:
    import pycolmap

    dist_rec = pycolmap.Reconstruction(str(output_dir / "sparse" / "0"))
    und_rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    for sub in ("depth", "depth_npy", "confidence"):
        (out / sub).mkdir()
    by_name = {Path(n).stem: n for n in depth_names}
    for image in und_rec.images.values():
        name = by_name.get(Path(image.name).stem)
        if name is None:
            continue
        src = output_dir / "depth_npy" / Path(name).with_suffix(".npy").name
        d = np.load(src)
        c = cv2.imread(str(output_dir / "confidence" / name), cv2.IMREAD_UNCHANGED)
        cam_u = und_rec.cameras[image.camera_id]
        cam_d = dist_rec.cameras[dist_rec.images[image.image_id].camera_id]
        w, h = int(cam_u.width), int(cam_u.height)
        vv, uu = np.mgrid[0:h, 0:w]
        uv = np.stack([uu.ravel() + 0.5, vv.ravel() + 0.5], 1).astype(np.float64)
        xy = cam_u.cam_from_img(uv)
        uv_d = cam_d.img_from_cam(np.c_[xy, np.ones(len(xy))])
        col, row = np.floor(uv_d[:, 0]).astype(int), np.floor(uv_d[:, 1]).astype(int)
        inside = (col >= 0) & (col < d.shape[1]) & (row >= 0) & (row < d.shape[0])
        du = np.zeros(h * w, np.float32)
        cu = np.zeros(h * w, np.uint16)
        du[inside] = d[row[inside], col[inside]]
        cu[inside] = c[row[inside], col[inside]]
        du, cu = du.reshape(h, w), cu.reshape(h, w)
        np.save(out / "depth_npy" / Path(name).with_suffix(".npy").name, du)
        scaled = np.round(du.astype(np.float64) * factor)
        scaled[scaled > 65535] = 0
        _imwrite(out / "depth" / name, scaled.astype(np.uint16))
        _imwrite(out / "confidence" / name, cu)
