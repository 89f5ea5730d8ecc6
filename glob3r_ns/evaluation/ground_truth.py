"""Ground-truth cameras for pose evaluation, from the formats people have.

Every loader returns a ``GroundTruth``: image basenames, ``cam_from_world`` poses with OpenCV
camera axes (x right, y down, z forward; the project's convention) and, where the format has
them, per-image intrinsics. Conversions happen here and nowhere else:

- nerfstudio ``transforms.json``: ``transform_matrix`` is camera-to-world with OpenGL axes
  (x right, y up, z back) -> flip the y and z camera axes, then invert.
- TUM RGB-D ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw``, camera-to-world of the
  optical frame (OpenCV axes) -> invert. Images are associated to poses by timestamp.
- KITTI odometry ``poses/XX.txt``: one 3x4 camera-to-world matrix (row-major, 12 numbers) per
  line, OpenCV axes (left camera) -> invert.
- COLMAP model (``cameras/images.{bin,txt}``): already ``cam_from_world`` OpenCV.

Frames are identified by the image file's basename (``rgb/0001.png`` -> ``0001.png``), which is
how predictions are matched to ground truth.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glob3r_ns.evaluation.splits import natural_key
from glob3r_ns.types import CameraModel, Cameras, Poses

__all__ = [
    "OPENGL_TO_OPENCV",
    "GroundTruth",
    "colmap_camera_to_opencv",
    "load_colmap_model",
    "load_ground_truth",
    "load_kitti",
    "load_transforms_json",
    "load_tum",
]

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

# Right-multiplying a camera-to-world rotation by this flips its y and z camera axes, turning
# OpenGL camera axes (nerfstudio, Blender) into OpenCV axes and back (it is its own inverse).
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class GroundTruth:
    """Reference cameras of one scene.

    names: (N,) image basenames in natural order; unique.
    poses: ``cam_from_world`` OpenCV poses, ``poses.R`` (N, 3, 3), ``poses.t`` (N, 3), all registered.
    cameras: one camera per image (``cameras.num_cameras == N``; intrinsics in pixels of the
        ground-truth image size, OpenCV layout), or None when the format has no intrinsics.
    source: the file or folder it was read from.
    """

    names: list[str]
    poses: Poses
    cameras: Cameras | None
    source: Path

    def __post_init__(self) -> None:
        n = len(self.names)
        if len(set(self.names)) != n:
            raise ValueError(f"{self.source}: ground truth has duplicate image basenames")
        if self.poses.R.shape != (n, 3, 3) or self.poses.t.shape != (n, 3):
            raise ValueError(f"{self.source}: {n} names but poses of shape {self.poses.R.shape}")
        if self.cameras is not None and self.cameras.num_cameras != n:
            raise ValueError(f"{self.source}: {n} names but {self.cameras.num_cameras} cameras")

    def __len__(self) -> int:
        return len(self.names)

    def index(self) -> dict[str, int]:
        """Basename -> row."""
        return {n: k for k, n in enumerate(self.names)}

    @property
    def centers(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates."""
        return self.poses.centers

    @property
    def focals(self) -> np.ndarray | None:
        """(N,) mean of fx and fy of each image in pixels, or None without intrinsics."""
        if self.cameras is None:
            return None
        return 0.5 * (self.cameras.params[:, 0] + self.cameras.params[:, 1])


def _basename(path: str) -> str:
    return Path(path).name


def _make(
    names: list[str],
    c2w_R: np.ndarray,
    c2w_t: np.ndarray,
    params: np.ndarray | None,
    sizes: np.ndarray | None,
    source: Path,
) -> GroundTruth:
    """Build a GroundTruth from camera-to-world OpenCV (R, centre), sorting rows by name."""
    order = sorted(range(len(names)), key=lambda k: natural_key(names[k]))
    names = [names[k] for k in order]
    Rc = np.asarray(c2w_R, dtype=np.float64)[order]
    c = np.asarray(c2w_t, dtype=np.float64)[order]
    R = np.swapaxes(Rc, 1, 2)
    t = -np.einsum("nij,nj->ni", R, c)
    poses = Poses(R=R, t=t, registered=np.ones(len(names), dtype=bool))
    cameras = None
    if params is not None:
        model = CameraModel.OPENCV if np.any(params[:, 4:]) else CameraModel.PINHOLE
        cameras = Cameras(
            params=np.asarray(params, dtype=np.float64)[order],
            sizes=np.asarray(sizes, dtype=np.int64)[order],
            model=model,
        )
    return GroundTruth(names=names, poses=poses, cameras=cameras, source=source)


# --------------------------------------------------------------------------- transforms.json


def _frame_intrinsics(meta: dict, frame: dict, root: Path) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV params (8,) and size (2,) of one frame; per-frame keys override top-level keys."""

    def get(key: str):
        return frame.get(key, meta.get(key))

    w, h = get("w"), get("h")
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        if w is None:
            w, h = _image_size(root / frame["file_path"])
        fx = 0.5 * float(w) / np.tan(0.5 * float(get("camera_angle_x")))
    if fx is None:
        return None
    fy = fx if fy is None else fy
    if w is None or h is None:
        w, h = _image_size(root / frame["file_path"])
    cx = get("cx") if get("cx") is not None else 0.5 * float(w)
    cy = get("cy") if get("cy") is not None else 0.5 * float(h)
    dist = [float(get(k) or 0.0) for k in ("k1", "k2", "p1", "p2")]
    params = np.array([fx, fy, cx, cy, *dist], dtype=np.float64)
    return params, np.array([int(w), int(h)])


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    for candidate in (path, path.with_suffix(".png")):
        if candidate.exists():
            with Image.open(candidate) as im:
                return im.size
    raise FileNotFoundError(
        f"{path}: needed to read the image size because transforms.json has no 'w'/'h'; "
        "add 'w' and 'h' to the file or put the image there"
    )


def load_transforms_json(path: Path) -> GroundTruth:
    """Read a nerfstudio / Blender ``transforms.json`` (camera-to-world, OpenGL axes).

    Intrinsics come from ``fl_x/fl_y/cx/cy/w/h/k1/k2/p1/p2`` (per frame or top level) or from
    ``camera_angle_x``; when neither is present, ``cameras`` is None.
    """
    path = Path(path)
    meta = json.loads(path.read_text())
    frames = meta.get("frames")
    if not frames:
        raise ValueError(f"{path}: no 'frames' in this transforms.json")
    names, Rs, cs, params, sizes = [], [], [], [], []
    for frame in frames:
        names.append(_basename(frame["file_path"]))
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if c2w.shape not in ((4, 4), (3, 4)):
            raise ValueError(f"{path}: transform_matrix of {frame['file_path']} has shape {c2w.shape}")
        Rs.append(c2w[:3, :3] @ OPENGL_TO_OPENCV)  # OpenGL -> OpenCV camera axes
        cs.append(c2w[:3, 3])
        intr = _frame_intrinsics(meta, frame, path.parent)
        params.append(None if intr is None else intr[0])
        sizes.append(None if intr is None else intr[1])
    has_intr = all(p is not None for p in params)
    return _make(
        names,
        np.stack(Rs),
        np.stack(cs),
        np.stack(params) if has_intr else None,
        np.stack(sizes) if has_intr else None,
        path,
    )


# --------------------------------------------------------------------------- TUM


def _quat_to_R(q_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (x, y, z, w) -> (N, 3, 3) rotations."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def _read_table(path: Path) -> np.ndarray:
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        rows.append([float(v) for v in line.replace(",", " ").split()])
    if not rows:
        raise ValueError(f"{path}: no data rows")
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"{path}: rows have different numbers of columns")
    return np.asarray(rows, dtype=np.float64)


def _timestamp(name: str) -> float | None:
    stem = Path(name).stem
    try:
        return float(stem)
    except ValueError:
        return None


def _tum_image_names(path: Path) -> list[str]:
    """Image names beside a TUM groundtruth file: rgb.txt, else an rgb/ folder."""
    folder = path.parent
    rgb_txt = folder / "rgb.txt"
    if rgb_txt.exists():
        names = []
        for line in rgb_txt.read_text().splitlines():
            if line.strip() and not line.startswith("#"):
                names.append(line.split()[1])
        return names
    rgb_dir = folder / "rgb"
    if rgb_dir.is_dir():
        return [p.name for p in rgb_dir.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS]
    raise FileNotFoundError(
        f"{path}: cannot tell which images these poses belong to; pass image_names, or put rgb.txt "
        "or an rgb/ folder next to it (images named by their timestamp, as TUM distributes them)"
    )


def load_tum(
    path: Path, image_names: Sequence[str] | None = None, max_time_difference: float = 0.02
) -> GroundTruth:
    """Read a TUM RGB-D trajectory and associate images to poses by timestamp.

    path: ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``, camera-to-world, OpenCV axes).
    image_names: images named ``<timestamp>.<ext>`` (any folder prefix); default: ``rgb.txt`` or
        ``rgb/`` beside ``path``.
    max_time_difference: seconds; each image takes the nearest pose in time, and images with no
        pose this close are left out of the ground truth (logged). No interpolation.
    """
    path = Path(path)
    table = _read_table(path)
    if table.shape[1] != 8:
        raise ValueError(f"{path}: TUM format needs 8 columns (t tx ty tz qx qy qz qw), got {table.shape[1]}")
    order = np.argsort(table[:, 0])
    table = table[order]
    stamps = table[:, 0]
    names_in = list(image_names) if image_names is not None else _tum_image_names(path)
    names, rows = [], []
    skipped = 0
    for name in names_in:
        ts = _timestamp(name)
        if ts is None:
            raise ValueError(f"{name}: TUM image names must be timestamps (e.g. 1341847980.722988.png)")
        k = int(np.searchsorted(stamps, ts))
        cand = [c for c in (k - 1, k) if 0 <= c < len(stamps)]
        best = min(cand, key=lambda c: abs(stamps[c] - ts))
        if abs(stamps[best] - ts) > max_time_difference:
            skipped += 1
            continue
        names.append(_basename(name))
        rows.append(best)
    if skipped:
        logger.info(
            "%s: %d images have no pose within %.3f s and are not evaluated",
            path,
            skipped,
            max_time_difference,
        )
    if not rows:
        raise ValueError(f"{path}: no image is within {max_time_difference} s of a ground-truth pose")
    sel = table[rows]
    return _make(names, _quat_to_R(sel[:, 4:8]), sel[:, 1:4], None, None, path)


# --------------------------------------------------------------------------- KITTI


def load_kitti(path: Path, image_names: Sequence[str] | None = None) -> GroundTruth:
    """Read KITTI odometry poses (one row-major 3x4 camera-to-world per line, OpenCV axes).

    image_names: one per line of the file, in order; default ``000000.png, 000001.png, ...`` as
    in KITTI's ``image_2/``. The poses are of the left camera; for ``image_2`` they differ by a
    fixed offset of a few centimetres, which RRA/RTA hardly see.
    """
    path = Path(path)
    table = _read_table(path)
    if table.shape[1] != 12:
        raise ValueError(f"{path}: KITTI poses need 12 numbers per line, got {table.shape[1]}")
    n = table.shape[0]
    names = [f"{i:06d}.png" for i in range(n)] if image_names is None else [_basename(s) for s in image_names]
    if len(names) != n:
        raise ValueError(f"{path}: {n} poses but {len(names)} image names")
    m = table.reshape(n, 3, 4)
    return _make(names, m[:, :, :3], m[:, :, 3], None, None, path)


# --------------------------------------------------------------------------- COLMAP


def colmap_camera_to_opencv(camera) -> np.ndarray:
    """(8,) OpenCV-layout params ``[fx, fy, cx, cy, k1, k2, p1, p2]`` of a pycolmap camera.

    Supports SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL and OPENCV; other models raise.
    """
    p = np.asarray(camera.params, dtype=np.float64)
    model = camera.model.name if hasattr(camera.model, "name") else str(camera.model)
    if model == "SIMPLE_PINHOLE":
        return np.array([p[0], p[0], p[1], p[2], 0, 0, 0, 0], dtype=np.float64)
    if model == "PINHOLE":
        return np.array([p[0], p[1], p[2], p[3], 0, 0, 0, 0], dtype=np.float64)
    if model == "SIMPLE_RADIAL":
        return np.array([p[0], p[0], p[1], p[2], p[3], 0, 0, 0], dtype=np.float64)
    if model == "RADIAL":
        return np.array([p[0], p[0], p[1], p[2], p[3], p[4], 0, 0], dtype=np.float64)
    if model == "OPENCV":
        return p[:8].copy()
    raise ValueError(
        f"COLMAP camera model {model} is not supported; use one of the pinhole/radial/OPENCV models"
    )


def _colmap_model_dir(path: Path) -> Path | None:
    for cand in (path, path / "sparse" / "0", path / "sparse", path / "0"):
        if (cand / "images.bin").exists() or (cand / "images.txt").exists():
            return cand
    return None


def load_colmap_model(path: Path) -> GroundTruth:
    """Read the registered images of a COLMAP model (``path`` or ``path/sparse/0``)."""
    import pycolmap

    model_dir = _colmap_model_dir(Path(path))
    if model_dir is None:
        raise FileNotFoundError(f"{path}: no COLMAP model (images.bin / images.txt) here or in sparse/0")
    rec = pycolmap.Reconstruction(str(model_dir))
    names, Rs, cs, params, sizes = [], [], [], [], []
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        pose = image.cam_from_world()
        R = np.asarray(pose.rotation.matrix(), dtype=np.float64)
        t = np.asarray(pose.translation, dtype=np.float64)
        names.append(_basename(image.name))
        Rs.append(R.T)
        cs.append(-R.T @ t)
        cam = rec.camera(image.camera_id)
        params.append(colmap_camera_to_opencv(cam))
        sizes.append(np.array([cam.width, cam.height]))
    if not names:
        raise ValueError(f"{model_dir}: the COLMAP model has no registered image")
    return _make(names, np.stack(Rs), np.stack(cs), np.stack(params), np.stack(sizes), model_dir)


# --------------------------------------------------------------------------- dispatch


def load_ground_truth(
    path: Path, image_names: Sequence[str] | None = None, max_time_difference: float = 0.02
) -> GroundTruth:
    """Load ground truth from any supported format, chosen from what ``path`` is.

    - a ``.json`` file: nerfstudio / Blender ``transforms.json``;
    - a folder with ``transforms.json``: that file; a folder with a COLMAP model (itself or
      ``sparse/0``): the model;
    - a text file with 8 columns: TUM trajectory (``image_names`` or rgb.txt / rgb/ beside it,
      associated by timestamp within ``max_time_difference`` seconds);
    - a text file with 12 columns: KITTI poses (``image_names`` in line order, default
      ``000000.png ...``).
    Returns names (basenames), ``cam_from_world`` OpenCV poses and per-image intrinsics if known.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: ground truth not found")
    if path.is_dir():
        if (path / "transforms.json").exists():
            return load_transforms_json(path / "transforms.json")
        if _colmap_model_dir(path) is not None:
            return load_colmap_model(path)
        raise ValueError(f"{path}: folder has neither transforms.json nor a COLMAP model")
    if path.suffix.lower() == ".json":
        return load_transforms_json(path)
    if path.name in ("images.bin", "images.txt", "cameras.bin", "cameras.txt"):
        return load_colmap_model(path.parent)
    cols = _read_table(path).shape[1]
    if cols == 8:
        return load_tum(path, image_names, max_time_difference)
    if cols == 12:
        return load_kitti(path, image_names)
    raise ValueError(
        f"{path}: unknown ground-truth format ({cols} columns); expected transforms.json, a COLMAP "
        "model, TUM (8 columns) or KITTI (12 columns)"
    )
