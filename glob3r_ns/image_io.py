"""Load a folder of images into an ``ImageSet`` (the pipeline's first stage).

What it does, in order, for every file (inputs on disk are only read, never modified):

1. find images: files directly in ``root`` (not in subfolders unless ``recursive=True``) whose
   extension is one of ``SUPPORTED_EXTENSIONS`` (case-insensitive); hidden files (``.name``,
   e.g. macOS ``._img.jpg`` forks) are ignored. Names are sorted naturally (``img2 < img10``).
2. decode with Pillow and apply the EXIF orientation (``ImageOps.exif_transpose``), so sizes and
   pixels are those of the upright picture.
3. convert to 8-bit RGB: grayscale is replicated to three channels; 16-bit grayscale (``I;16``/
   ``I`` modes) is scaled by 255/65535 (a fixed factor, the same for every image, so brightness
   stays consistent across views) and 16-bit RGB is reduced by Pillow to its high byte; float
   images are taken to lie in [0, 1]; palette and CMYK images are converted; images with alpha (RGBA, LA,
   palette transparency) are composited over ``background`` (white by default, as nerfstudio's
   blender dataparser does for nerf_synthetic): ``rgb * a + background * (1 - a)``.
4. resize so the longer side is at most ``max_size`` (area interpolation, never upscaled). The
   factor ``scales[i] = new_long_side / original_long_side`` is kept per image; intrinsics passed
   in ``known_intrinsics`` are scaled per axis by ``new_width / width`` and
   ``new_height / height`` (pixel centres at +0.5, so a pixel coordinate scales as ``u * s``).

Cameras: images whose original (EXIF-upright) sizes and EXIF focal lengths (``exif_focal_px``,
to 0.1 px; absent counts as one value) are equal share one camera; others get different cameras,
numbered by first appearance in name order. (So a portrait and a landscape photo from the same
device count as two cameras, and so do two zoom settings.) A camera's EXIF focal is kept as
``ImageSet.focal_priors``, the start of its self-calibration (COLMAP's prior focal length).

Sequence detection (``ordered=None``): see ``detect_ordered``; the rule is deliberately
conservative, because treating a set as a sequence loses pairs while the reverse only costs time.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from .spill import SpilledImages
from .types import CameraModel, Cameras, ImageSet

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "ImageLoadError",
    "OrderGuess",
    "check_no_duplicates",
    "detect_ordered",
    "duplicate_files",
    "exif_focal_px",
    "find_images",
    "load_image",
    "load_image_set",
    "natural_key",
    "unread_subfolders_message",
]

log = logging.getLogger(__name__)

SUPPORTED_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
"""File extensions (lower case) that ``find_images`` picks up."""

_MIN_IMAGES = 2  # structure from motion needs at least two views


class ImageLoadError(ValueError):
    """The input images cannot be used; the message names the files and says what to do."""


# --------------------------------------------------------------------------------------------
# Finding and sorting


def natural_key(name: str) -> tuple:
    """Sort key that orders digit runs by value: ``img2 < img10``, ``a/x1 < a/x2 < b/x1``.

    Text runs compare case-insensitively; the name itself breaks ties so the order is total.
    """
    parts = re.split(r"(\d+)", name.casefold())
    key = tuple((0, int(p), len(p)) if p.isdigit() else (1, p, 0) for p in parts if p != "")
    return key, name


def find_images(root: Path, recursive: bool = False) -> list[Path]:
    """Image files under ``root`` (see module docstring), naturally sorted by relative path.

    Raises ImageLoadError when ``root`` is missing or not a folder. Returns an empty list when
    the folder holds no images (``load_image_set`` turns that into an error with hints).
    """
    root = Path(root)
    if not root.exists():
        raise ImageLoadError(f"Image folder {root} does not exist; pass the folder that holds the images.")
    if not root.is_dir():
        raise ImageLoadError(f"{root} is a file, not a folder; pass the folder that holds the images.")
    candidates = root.rglob("*") if recursive else root.iterdir()
    found = [
        p
        for p in candidates
        if p.is_file()
        and p.suffix.lower() in SUPPORTED_EXTENSIONS
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
    ]
    return sorted(found, key=lambda p: natural_key(p.relative_to(root).as_posix()))


def duplicate_files(paths: Sequence[Path]) -> list[list[Path]]:
    """Groups (two or more) of byte-identical files among ``paths``, in input order.

    Only files of equal size are hashed, so a set without duplicates costs one ``stat`` each.
    """
    import hashlib

    by_size: dict[int, list[Path]] = {}
    for p in paths:
        by_size.setdefault(Path(p).stat().st_size, []).append(Path(p))
    groups: dict[str, list[Path]] = {}
    for same in by_size.values():
        if len(same) < 2:
            continue
        for p in same:
            digest = hashlib.sha256()
            with open(p, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    digest.update(block)
            groups.setdefault(digest.hexdigest(), []).append(p)
    order = {p: k for k, p in enumerate(paths)}
    found = [sorted(g, key=order.__getitem__) for g in groups.values() if len(g) > 1]
    return sorted(found, key=lambda g: order[g[0]])


def check_no_duplicates(paths: Sequence[Path], root: Path) -> None:
    """Raise ImageLoadError naming the identical files among ``paths`` (relative to ``root``):
    two copies of one image are one view, with no baseline between them."""
    groups = duplicate_files(paths)
    if not groups:
        return
    listing = "; ".join(" = ".join(Path(p).relative_to(root).as_posix() for p in g) for g in groups[:5])
    more = f" (and {len(groups) - 5} more groups)" if len(groups) > 5 else ""
    raise ImageLoadError(
        f"{sum(len(g) for g in groups)} files in {root} are duplicates (identical files): {listing}{more}; "
        "keep one file of each group (two copies of a photo are one view, with no baseline between them)"
    )


# --------------------------------------------------------------------------------------------
# Sequence detection


@dataclass(frozen=True)
class OrderGuess:
    """Whether names look like frames of a sequence, and why (for the pipeline to print)."""

    ordered: bool
    reason: str


# stem = prefix + number + suffix; the number is the last run of digits, optionally with a
# fractional part (timestamps such as TUM's 1341847980.722988).
_NUMBERED = re.compile(r"^(?P<prefix>.*?)(?P<num>\d+(?:\.\d+)?)(?P<suffix>\D*)$")


def detect_ordered(names: Sequence[str]) -> OrderGuess:
    """Guess whether ``names`` (naturally sorted) are frames of a sequence.

    Ordered only when every file stem is ``prefix + number + suffix`` with the same prefix,
    suffix and extension for all files, the numbers are distinct, and they are either
    zero-padded to one common width (``frame_00001``, ``000123``, ``00``..``24``) or
    timestamps with a fractional part (``1341847980.722988``). Names with several numbers
    around one common text (TUM's ``0038_1305031233.325798``: index and timestamp) are ordered
    when one of them is such a counter and none decreases from name to name (``_fields_ordered``).
    Unpadded counters such as
    nerf_synthetic's ``r_0 .. r_99`` or internet photo ids with varying parts are treated as an
    unordered set: such names are as often view ids as frame numbers.
    """
    if len(names) < 2:
        return OrderGuess(False, "fewer than two images")
    prefixes, suffixes, nums, exts = set(), set(), [], set()
    for name in names:
        path = Path(name)
        m = _NUMBERED.match(path.with_suffix("").as_posix())
        if m is None:
            return OrderGuess(False, f"'{name}' has no frame number")
        prefixes.add(m["prefix"])
        suffixes.add(m["suffix"])
        exts.add(path.suffix.lower())
        nums.append(m["num"])
    if len(exts) > 1:
        return OrderGuess(False, "names do not share one prefix/suffix around a frame number")
    if len(prefixes) > 1 or len(suffixes) > 1:
        return _fields_ordered(names)
    if len({float(n) for n in nums}) < len(nums):
        return OrderGuess(False, "frame numbers repeat")
    pattern = f"{next(iter(prefixes))}<n>{next(iter(suffixes))}"
    kind = _counter(nums)
    if kind is not None:
        return OrderGuess(True, f"names are {kind} ({pattern})")
    return OrderGuess(False, f"numbers in {pattern} are not zero-padded frame numbers or timestamps")


_FIELD = re.compile(r"\d+(?:\.\d+)?")


def _counter(nums: Sequence[str]) -> str | None:
    """What the numbers ``nums`` (strings, one per name) are when they count frames: distinct and
    either timestamps with a fractional part or zero-padded to one common width; else None."""
    if len({float(n) for n in nums}) < len(nums):
        return None
    if all("." in n for n in nums):
        return "timestamps"
    widths = {len(n) for n in nums}
    if "." not in "".join(nums) and len(widths) == 1 and widths.pop() >= 2 and any(n[0] == "0" for n in nums):
        return "zero-padded frame numbers"
    return None


def _fields_ordered(names: Sequence[str]) -> OrderGuess:
    """Names with several numbers around one common text (``0038_1305031233.325798``: a frame
    index and a timestamp): ordered when one number counts frames (``_counter``) and, in name
    order, no number ever decreases. Photo ids (``02928139_3448003521``) fail the second test."""
    skeletons, fields = set(), []
    for name in names:
        stem = Path(name).with_suffix("").as_posix()
        skeletons.add(tuple(_FIELD.split(stem)))
        fields.append(_FIELD.findall(stem))
    if len(skeletons) > 1 or not fields[0]:
        return OrderGuess(False, "names do not share one prefix/suffix around a frame number")
    columns = list(zip(*fields, strict=True))
    pattern = "<n>".join(next(iter(skeletons)))
    if any(np.any(np.diff([float(v) for v in col]) < 0) for col in columns):
        return OrderGuess(False, f"the numbers in {pattern} do not all increase from name to name")
    for col in columns:
        kind = _counter(col)
        if kind is not None:
            return OrderGuess(True, f"names hold {kind} ({pattern}), and no number in them decreases")
    return OrderGuess(False, f"no number in {pattern} is a zero-padded frame number or a timestamp")


# --------------------------------------------------------------------------------------------
# Decoding one image


def _to_rgb8(im: Image.Image, background: tuple[int, int, int]) -> np.ndarray:
    """Pillow image of any common mode -> (H, W, 3) uint8 RGB (conversions in module docstring)."""
    mode = im.mode
    if mode in ("I;16", "I;16B", "I;16L", "I;16N", "I"):
        a = np.asarray(im).astype(np.float64)
        gray = np.clip(np.round(a * (255.0 / 65535.0)), 0, 255).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    if mode == "F":
        a = np.asarray(im).astype(np.float64)
        gray = np.clip(np.round(np.nan_to_num(a) * 255.0), 0, 255).astype(np.uint8)
        return np.repeat(gray[..., None], 3, axis=2)
    has_alpha = mode in ("RGBA", "LA", "PA", "La", "RGBa") or "transparency" in im.info
    if has_alpha:
        rgba = np.asarray(im.convert("RGBA"))
        # exact integer form of round(rgb * a / 255 + bg * (1 - a / 255)); fits in uint16
        alpha = rgba[..., 3:4].astype(np.uint16)
        bg = np.asarray(background, dtype=np.uint16)
        out = rgba[..., :3].astype(np.uint16) * alpha + bg * (255 - alpha) + 127
        return (out // 255).astype(np.uint8)
    if mode != "RGB":
        im = im.convert("RGB")
    return np.ascontiguousarray(np.asarray(im, dtype=np.uint8))


def load_image(path: Path, background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Decode one file into an upright (H, W, 3) uint8 RGB array at full resolution.

    Raises ImageLoadError naming the file when Pillow cannot decode it.
    """
    try:
        with Image.open(path) as im:
            im.load()
            im = ImageOps.exif_transpose(im)
            return _to_rgb8(im, background)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise ImageLoadError(f"Cannot decode image {path}: {e}") from e


def _resize(img: np.ndarray, max_size: int | None) -> np.ndarray:
    """Area-resize (H, W, 3) so max(H, W) <= max_size; unchanged when already small enough."""
    h, w = img.shape[:2]
    if max_size is None or max(h, w) <= max_size:
        return img
    s = max_size / max(h, w)
    new_w, new_h = max(1, round(w * s)), max(1, round(h * s))
    return cv2.resize(img, (new_w, new_h), interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------------------------
# Intrinsics


def _params_from(known) -> np.ndarray:
    """(8,) OpenCV params from an array-like of 3 (f, cx, cy), 4 (fx, fy, cx, cy) or 8 values."""
    p = np.asarray(known, dtype=np.float64).ravel()
    if p.shape[0] == 3:
        p = np.array([p[0], p[0], p[1], p[2]])
    if p.shape[0] == 4:
        p = np.concatenate([p, np.zeros(4)])
    if p.shape[0] != 8:
        raise ImageLoadError(
            f"known_intrinsics must be Cameras or 3 (f, cx, cy), 4 (fx, fy, cx, cy) or 8 OpenCV values "
            f"[fx, fy, cx, cy, k1, k2, p1, p2]; got {p.shape[0]} values"
        )
    return p


def _known_cameras(
    known,
    names: list[str],
    orig_sizes: np.ndarray,
    work_sizes: np.ndarray,
    camera_of_image: np.ndarray,
) -> Cameras:
    """Scale user intrinsics (pixels of the original files) to working resolution, per camera."""
    num_cams = int(camera_of_image.max()) + 1
    first = [int(np.flatnonzero(camera_of_image == c)[0]) for c in range(num_cams)]
    params = np.zeros((num_cams, 8))
    model = CameraModel.OPENCV
    if isinstance(known, Cameras):
        model = known.model
        for c, i in enumerate(first):
            match = np.flatnonzero(np.all(known.sizes == orig_sizes[i], axis=1))
            if match.shape[0] == 0:
                have = ", ".join(str(tuple(int(v) for v in s)) for s in known.sizes)
                raise ImageLoadError(
                    f"known_intrinsics has no camera of size {tuple(int(v) for v in orig_sizes[i])} "
                    f"(width, height) for {names[i]} (it has {have}); give intrinsics in pixels of the "
                    "original files, one camera per distinct image size"
                )
            params[c] = known.params[match[0]]
    else:
        if num_cams > 1:
            sizes = ", ".join(str(tuple(orig_sizes[i])) for i in first)
            raise ImageLoadError(
                f"One set of known_intrinsics was given but the images have {num_cams} sizes ({sizes}); "
                "pass Cameras with one camera per size"
            )
        params[0] = _params_from(known)
        n_values = np.asarray(known).size
        model = {3: CameraModel.SIMPLE_PINHOLE, 4: CameraModel.PINHOLE}.get(n_values, CameraModel.OPENCV)
    for c, i in enumerate(first):
        sx = work_sizes[i, 0] / orig_sizes[i, 0]
        sy = work_sizes[i, 1] / orig_sizes[i, 1]
        params[c, [0, 2]] *= sx  # u_work = u_orig * sx with pixel centres at +0.5
        params[c, [1, 3]] *= sy
    return Cameras(
        params=params, sizes=np.stack([work_sizes[i] for i in first]).astype(np.int64), model=model
    )


def exif_focal_px(path: Path) -> float | None:
    """Focal length in pixels of the upright original file from EXIF, or None when absent.

    Uses ``FocalLengthIn35mmFilm`` (f_px = f35 / 36 mm * long side), else ``FocalLength`` with
    ``FocalPlaneXResolution`` / ``FocalPlaneResolutionUnit`` (sensor pixels per inch/cm/mm).
    Multiply by ``ImageSet.scales[i]`` for working resolution.
    """
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            w, h = im.size
    except (UnidentifiedImageError, OSError, ValueError):
        return None
    sub = exif.get_ifd(0x8769)  # Exif IFD, where the focal tags live
    tags = {**dict(exif), **dict(sub)}
    f35 = tags.get(0xA405)  # FocalLengthIn35mmFilm
    if f35 and float(f35) > 0:
        return float(f35) / 36.0 * max(w, h)
    f_mm, xres, unit = tags.get(0x920A), tags.get(0xA20E), tags.get(0xA210, 2)
    if f_mm and xres and float(f_mm) > 0 and float(xres) > 0:
        mm_per_unit = {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit))
        if mm_per_unit is not None:
            # resolution is given for the sensor's native orientation; focal in px is the same
            return float(f_mm) * float(xres) / mm_per_unit
    return None


# --------------------------------------------------------------------------------------------
# The stage


def load_image_set(
    root: Path,
    max_size: int | None = 1024,
    ordered: bool | None = None,
    known_intrinsics=None,
    *,
    recursive: bool = False,
    background: tuple[int, int, int] = (255, 255, 255),
    skip_corrupt: bool = False,
    max_resident: int | None = None,
) -> ImageSet:
    """Load every image in ``root`` (see module docstring for formats, order and cameras).

    max_size: longer side at working resolution (None keeps the original size).
    ordered: True/False forces sequence/set; None guesses with ``detect_ordered``.
    known_intrinsics: None (estimate later), ``Cameras`` with sizes and params in pixels of the
        original files (matched to images by size), or one array-like of 3/4/8 values
        ([f, cx, cy], [fx, fy, cx, cy] or OpenCV [fx, fy, cx, cy, k1, k2, p1, p2]) for all
        images (model SIMPLE_PINHOLE, PINHOLE or OPENCV by count). Returned as
        ``ImageSet.known_cameras`` at working resolution.
    recursive: also search subfolders (names are then relative paths such as ``a/img1.png``).
    background: RGB colour that transparent pixels are composited over.
    skip_corrupt: drop files that cannot be decoded (with a warning) instead of failing, as long
        as at least two images remain.
    max_resident: for sets of more images than this, ``ImageSet.images`` is a
        ``spill.SpilledImages``: each image is decoded once, and its working-resolution copy
        kept on disk beyond the ``max_resident`` most recently used (None: all in memory).

    Raises ImageLoadError for a missing or empty folder, undecodable files (all named), or
    fewer than two usable images.
    """
    root = Path(root)
    if max_size is not None and max_size < 1:
        raise ImageLoadError(f"max_size must be a positive number of pixels or None, got {max_size}")
    paths = find_images(root, recursive=recursive)
    if not paths:
        raise ImageLoadError(_empty_message(root, recursive))
    unread = "" if recursive else unread_subfolders_message(root, len(paths))
    if unread:
        log.warning(unread)

    names, orig_sizes, exif_focals, bad = [], [], [], []
    spill = max_resident is not None and len(paths) > max_resident
    images = SpilledImages(max_resident) if spill else []
    for p in paths:
        try:
            full = load_image(p, background)
        except ImageLoadError as e:
            bad.append((p.relative_to(root).as_posix(), str(e.__cause__ or e)))
            continue
        names.append(p.relative_to(root).as_posix())
        orig_sizes.append((full.shape[1], full.shape[0]))
        exif_focals.append(exif_focal_px(p))
        images.append(_resize(full, max_size))

    if bad:
        listing = "; ".join(f"{n} ({why})" for n, why in bad)
        if not skip_corrupt:
            raise ImageLoadError(
                f"{len(bad)} of {len(paths)} files in {root} cannot be decoded: {listing}. "
                "Remove or re-export them."
            )
        if len(names) >= _MIN_IMAGES:
            log.warning("Skipping %d undecodable files in %s: %s", len(bad), root, listing)
        else:
            raise ImageLoadError(
                f"Only {len(names)} of {len(paths)} files in {root} can be decoded (undecodable: {listing}); "
                "structure from motion needs at least 2 images."
            )
    if len(names) < _MIN_IMAGES:
        raise ImageLoadError(
            f"Only one image ({names[0]}) in {root}; structure from motion needs at least 2 overlapping "
            "images of the scene."
        )

    orig = np.asarray(orig_sizes, dtype=np.int64)
    work = np.asarray([(sh[1], sh[0]) for sh in (images.shapes if spill else (im.shape for im in images))])
    work = work.astype(np.int64)
    scales = work.max(axis=1) / orig.max(axis=1)
    camera_ids: dict[tuple, int] = {}
    keys = [(int(s[0]), int(s[1]), None if f is None else round(f, 1)) for s, f in zip(orig, exif_focals, strict=True)]
    camera_of_image = np.asarray([camera_ids.setdefault(k, len(camera_ids)) for k in keys], dtype=np.int64)
    focal_priors = None
    if any(f is not None for f in exif_focals):
        focal_priors = np.full(len(camera_ids), np.nan)
        for (_, _, f), c in camera_ids.items():
            if f is not None:
                first = int(np.flatnonzero(camera_of_image == c)[0])
                focal_priors[c] = exif_focals[first] * scales[first]
        log.info(
            "Focal lengths from EXIF for %d of %d camera(s) of %s (the start of their calibration)",
            int(np.isfinite(focal_priors).sum()), len(camera_ids), root,
        )

    if ordered is None:
        guess = detect_ordered(names)
        ordered = guess.ordered
        log.info(
            "Input %s treated as %s: %s", root, "a sequence" if ordered else "an unordered set", guess.reason
        )

    known = None
    if known_intrinsics is not None:
        known = _known_cameras(known_intrinsics, names, orig, work, camera_of_image)

    if not spill:  # (spilled images are read-only already)
        for im in images:
            im.setflags(write=False)  # stage values are read-only by convention; make it so
    return ImageSet(
        root=root,
        names=names,
        images=images,
        original_sizes=orig,
        scales=scales.astype(np.float64),
        ordered=bool(ordered),
        camera_of_image=camera_of_image,
        known_cameras=known,
        focal_priors=focal_priors,
    )


def _subfolder_images(root: Path) -> str:
    """The subfolders of ``root`` that hold images, with their image counts ("a/ (3), b/ (5)"),
    or "" when none does."""
    sub: dict[str, int] = {}
    for p in find_images(root, recursive=True):
        parts = p.relative_to(root).parts
        if len(parts) > 1:
            sub[parts[0]] = sub.get(parts[0], 0) + 1
    return ", ".join(f"{k}/ ({v})" for k, v in sorted(sub.items(), key=lambda kv: natural_key(kv[0])))


def unread_subfolders_message(root: Path, num_read: int) -> str:
    """The warning for a folder whose subfolders hold images that a non-recursive search does
    not read (beside the ``num_read`` of the folder itself), or "" when none does."""
    where = _subfolder_images(root)
    if not where:
        return ""
    return (f"Images in subfolders of {root} are not read, only the {num_read} in the folder itself: "
            f"{where}; pass a subfolder to reconstruct its images")


def _empty_message(root: Path, recursive: bool) -> str:
    exts = ", ".join(SUPPORTED_EXTENSIONS)
    msg = f"No images in {root} (supported extensions: {exts})."
    where = "" if recursive else _subfolder_images(root)
    if where:
        msg += f" Subfolders hold images: {where}; pass one of them, or search recursively."
    return msg
