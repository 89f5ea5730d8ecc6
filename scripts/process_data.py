"""`ns-process-data glob3r`: images or a video in, the dataset `ns-process-data images` writes out.

    ns-process-data glob3r --data IMAGES_OR_VIDEO --output-dir OUT [options]
    ns-process-data glob3r --output-dir OUT      # the embedded synthetic scene, scored against truth
    glob3r-process-data {images,video,...,glob3r} ...   # nerfstudio's subcommands plus ours

How `ns-process-data glob3r` exists at all: nerfstudio 1.1.5 builds ns-process-data from a fixed
tyro Union (no plugin hook). glob3r-ns therefore declares a console script with the same name,
``ns-process-data = glob3r_ns.scripts.process_data:entrypoint``, whose entrypoint is nerfstudio's
own union with ``glob3r`` added, so every native subcommand keeps working. glob3r-ns depends on
nerfstudio, so pip and uv install nerfstudio first and write our script last: ours wins.
Reinstalling nerfstudio afterwards restores nerfstudio's script (then ``glob3r-process-data
glob3r`` still works, and reinstalling glob3r-ns brings the subcommand back); uninstalling
glob3r-ns removes the script file (reinstall nerfstudio to get its own back).

What a run does, in order, touching nothing before every input check has passed:
1. checks the input (exists, has images / decodes as a video, no duplicate files) and the output
   folder (``glob3r_ns.output_dir.check_output_dir``: not a file, not the input or inside it,
   writable) and fails with one line on stderr naming the fix and exit code 1;
2. locks OUT (``OUT/.glob3r.lock``; a second run into it refuses) and checks that every path it
   may replace holds only files an earlier run of ours wrote (``OUT/.glob3r-manifest.json``);
3. builds everything in a staging folder ``OUT/.glob3r-tmp-*``: ``images/`` (copies renamed
   ``frame_00001.ext`` like nerfstudio, EXIF orientation applied, or frames sampled from the
   video), ``images_2/4/8``, then the reconstruction and its export (``glob3r_ns.export``);
4. moves our outputs into OUT, removing transforms.json first and writing it last, so a killed
   run never leaves a transforms.json that points at a mix of old and new files. Files in OUT
   that are not ours are never touched.

Sequence or unordered set is decided on the user's original file names (before the renaming),
as ``glob3r-ns reconstruct`` decides it. Messages name the user's files, never the staging copy.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro
from glob3r_ns.scripts.cli import (
    EXIT_ERROR,
    EXIT_LOW_REGISTRATION,
    EXIT_OK,
    demo_status,
    error,
    process_data_entrypoint,
)
from glob3r_ns.scripts.console import (
    CONSOLE,
    camera_summary,
    global_frames_note,
    make_progress,
    pose_error_table,
    stage_time_table,
)
from rich.markup import escape

from glob3r_ns.export import copy_image_upright, export_reconstruction, write_downscales
from glob3r_ns.output_dir import OutputDirError, OutputSession, check_output_dir
from glob3r_ns.pipeline import PipelineConfig
from glob3r_ns.synthetic import SyntheticConfig
from glob3r_ns.types import CameraModel

__all__ = ["ProcessDataError", "ProcessGlob3r", "commands", "entrypoint", "glob3r_entrypoint"]

logger = logging.getLogger(__name__)

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".mts")
CAMERA_TYPES = {"perspective": CameraModel.OPENCV, "pinhole": CameraModel.PINHOLE}
CAMERA_TYPES["simple_pinhole"] = CameraModel.SIMPLE_PINHOLE


class ProcessDataError(ValueError):
    """A problem with the user's input; the message is one line that says what to do."""


# ----------------------------------------------------------------------------- input checks


def _outputs(num_downscales: int, images: bool) -> tuple[list[str], list[str]]:
    """(paths this run may write, stale paths of ours it removes), relative to OUT."""
    n = max(num_downscales, 0)
    writes = ["transforms.json", "sparse_pc.ply", "dense_pc.ply", "sparse/0", "depth", "confidence"]
    writes += ["depth_npy", "undistorted"]
    writes += [f"depths_{2**k}" for k in range(1, n + 1)]
    stale = [f"depths_{2**k}" for k in range(n + 1, 8)]
    if images:
        writes += ["images"] + [f"images_{2**k}" for k in range(1, n + 1)]
        stale += [f"images_{2**k}" for k in range(n + 1, 8)]
    return writes, stale


def check_inputs(
    data: Path,
    output_dir: Path,
    skip_image_processing: bool,
    num_downscales: int = 3,
    num_frames_target: int = 300,
) -> Literal["images", "video"]:
    """Validate ``--data`` and ``--output-dir`` before anything is written; returns the input kind."""
    from glob3r_ns.image_io import check_no_duplicates, find_images

    if not data.exists():
        raise ProcessDataError(f"--data {data} does not exist; pass a folder of images or a video file")
    if data.is_file():
        if data.suffix.lower() not in VIDEO_EXTENSIONS:
            raise ProcessDataError(
                f"--data {data} is a file but not a video ({', '.join(VIDEO_EXTENSIONS)}); "
                "pass a folder of images or a video file"
            )
        if skip_image_processing:
            raise ProcessDataError(
                "--skip-image-processing reuses a folder of images, not a video; drop the flag to extract frames"
            )
        if num_frames_target < 2:
            raise ProcessDataError(
                f"--num-frames-target {num_frames_target}: structure from motion needs at least 2 frames; "
                "pass --num-frames-target 2 or more (default 300)"
            )
        kind: Literal["images", "video"] = "video"
    else:
        if not find_images(data):
            raise ProcessDataError(
                f"--data {data} holds no images (looked for .jpg .jpeg .png .tif .tiff .bmp .webp directly "
                "in it); pass the folder that contains the images"
            )
        kind = "images"
    writes, _ = _outputs(num_downscales, images=not skip_image_processing)
    allowed = [output_dir / "images"] if skip_image_processing else []
    try:
        check_output_dir(output_dir, "--output-dir", [("--data", data)], writes, allowed)
    except OutputDirError as err:
        if (output_dir / "images").exists() and _same(data, output_dir / "images"):
            raise ProcessDataError(
                f"{err} (or add --skip-image-processing to reuse OUT/images as it is)"
            ) from err
        raise
    if kind == "images":
        try:
            check_no_duplicates(find_images(data), data)
        except ValueError as err:
            raise ProcessDataError(str(err)) from err
    if kind == "video":
        _probe_video(data)
    return kind


def _same(a: Path, b: Path) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _probe_video(path: Path) -> None:
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        ok = cap.isOpened() and cap.read()[0]
    finally:
        cap.release()
    if not ok:
        raise ProcessDataError(
            f"could not decode the video {path}; check the file plays, or convert it to frames "
            f"(ffmpeg -i {path.name} frames/%05d.png) and pass the frames folder as --data"
        )


# ----------------------------------------------------------------------------- frames


def extract_video_frames(video: Path, image_dir: Path, num_frames_target: int, progress=None) -> list[Path]:
    """Write about ``num_frames_target`` evenly spaced frames as ``frame_00001.png ...`` (1-based,
    nerfstudio's video naming); returns their paths in order."""
    import cv2

    cap = cv2.VideoCapture(str(video))
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if total <= 0:  # unknown length: read it once to count
        while cap.grab():
            total += 1
        cap.release()
        cap = cv2.VideoCapture(str(video))
    keep = set(
        np.unique(np.round(np.linspace(0, total - 1, min(num_frames_target, total))).astype(int)).tolist()
    )
    task = progress.add_task("video frames", total=len(keep)) if progress is not None else None
    out: list[Path] = []
    try:
        for index in range(total):
            if index not in keep:
                if not cap.grab():
                    break
                continue
            ok, frame = cap.read()
            if not ok:
                break
            path = image_dir / f"frame_{len(out) + 1:05d}.png"
            if not cv2.imwrite(str(path), frame):
                raise OSError(f"could not write {path}")
            out.append(path)
            if task is not None:
                progress.advance(task)
    finally:
        cap.release()
    if len(out) < 2:
        raise ProcessDataError(
            f"only {len(out)} frame(s) could be decoded from {video}; check the video file"
        )
    return out


def copy_input_images(sources: list[Path], image_dir: Path, progress=None) -> dict[str, str]:
    """Copy ``sources`` to ``image_dir/frame_00001<ext>, ...`` in order (nerfstudio's naming);
    returns {source name: new name}."""
    task = progress.add_task("copy images", total=len(sources)) if progress is not None else None
    renamed, bad = {}, []
    for k, src in enumerate(sources):
        name = f"frame_{k + 1:05d}{src.suffix}"
        try:
            copy_image_upright(src, image_dir / name)
        except (OSError, SyntaxError, ValueError) as err:  # Pillow: UnidentifiedImageError, bad EXIF
            if isinstance(err, OSError) and err.filename is not None and Path(err.filename) != src:
                raise  # writing the copy failed: not the user's file
            bad.append(f"{src.name} ({err})")
        renamed[src.name] = name
        if task is not None:
            progress.advance(task)
    if bad:
        raise ProcessDataError(
            f"{len(bad)} of {len(sources)} files in {sources[0].parent} cannot be decoded: {'; '.join(bad)}. "
            "Remove or re-export them."
        )
    return renamed


def user_message(text: str, copies: Path, data: Path, renamed: dict[str, str]) -> str:
    """``text`` with the staging copies (``copies/frame_00005.jpg``) named as the user's files
    (``data/0004.jpg``): messages must name files the user can find."""
    original = {new: old for old, new in renamed.items()}
    for folder in {str(copies), str(copies.resolve())}:
        text = re.sub(
            re.escape(folder) + r"/(frame_\d{5}\.\w+)",
            lambda m: str(data / original.get(m.group(1), m.group(1))),
            text,
        )
        text = text.replace(folder, str(data))
    return user_names(text, original)


def ns_options(text: str) -> str:
    """``text`` with the pipeline's options as ``glob3r-ns reconstruct`` spells them
    (``--pipeline.window-mode``) spelled as this command does (``--window-mode``)."""
    return text.replace("--pipeline.", "--")


class _NsOptions(logging.Filter):
    """Log records with ``ns_options`` applied to their message."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.msg, record.args = ns_options(record.getMessage()), ()
        return True


def user_names(text: str, original: dict[str, str]) -> str:
    """``text`` with the copies' names (``frame_00005.jpg``) replaced by the user's (``original``:
    copy name -> user's name)."""
    if not original:
        return text
    return re.sub(r"\bframe_\d{5}\.\w+", lambda m: original.get(m.group(0), m.group(0)), text)


# ----------------------------------------------------------------------------- the command


def _with_device(config, device: str):
    """A copy of a (nested) frozen dataclass config with every ``device: str`` field set."""
    if not dataclasses.is_dataclass(config):
        return config
    changes = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.name == "device" and isinstance(value, str):
            changes[f.name] = device
        elif dataclasses.is_dataclass(value):
            changes[f.name] = _with_device(value, device)
    return dataclasses.replace(config, **changes)


@dataclass
class ProcessGlob3r:
    """Glob3R global structure from motion: poses, intrinsics, sparse points and depth for a folder
    of images or a video, written like `ns-process-data images` writes it (images/, images_2/4/8,
    transforms.json, sparse_pc.ply, sparse/0 COLMAP model, depth/ and confidence/ when the frontend
    gives depth). Without --data the embedded synthetic scene is processed and scored."""

    output_dir: Path
    """Path to the output directory (created if missing; only our own outputs in it are replaced)."""
    data: Path | None = None
    """Path to the data, either a video file or a directory of images. Without it, a synthetic
    scene with known cameras is rendered, processed and its pose error printed."""
    num_downscales: int = 3
    """Number of times to downscale the images. Downscales by 2 each time. For example a value of 3
    will downscale the images by 2x, 4x, and 8x."""
    skip_image_processing: bool = False
    """If True, skips copying and downscaling of images and reconstructs --data in place; the
    frames of transforms.json then name images/<original name> (pass --data OUT/images)."""
    matching_method: Literal["sequential", "exhaustive"] | None = None
    """ns-process-data's name for --window-mode: sequential windows over a sequence, or every pair
    of an unordered set. When given it overrides --window-mode."""
    camera_type: Literal["perspective", "pinhole", "simple_pinhole"] | None = None
    """ns-process-data's camera type: perspective = OPENCV (k1, k2, p1, p2), pinhole = PINHOLE,
    simple_pinhole = SIMPLE_PINHOLE. When given it overrides --camera-model."""
    num_frames_target: int = 300
    """Target number of frames to use per video, results may not be exact."""
    gpu: bool = True
    """If True, use the GPU when CUDA is available (frontend and bundle adjustment); else the CPU."""
    depth_scale_to_integer_factor: float = 1000.0
    """Depth PNG value per scene unit; nerfstudio's default depth_unit_scale_factor 1e-3 reads 1000."""
    min_registered_fraction: float = 0.5
    """Exit with status 3 (outputs still written) when fewer than this fraction of the images
    are registered."""
    rotation_only: bool = False
    """When the camera only rotated (detected and warned about in any case), write a
    rotation-only result: every camera at the same centre, points on the unit sphere, focal
    length from the homographies; never a made-up baseline."""
    verbose: bool = False
    """If True, print extra logging."""
    pipeline: Annotated[PipelineConfig, tyro.conf.arg(name="")] = field(default_factory=PipelineConfig)
    """Reconstruction settings (frontend, windows, keyframes, intrinsics, camera model, ...)."""
    synthetic: SyntheticConfig = field(default_factory=SyntheticConfig)
    """The embedded synthetic scene (used only without --data)."""

    def pipeline_config(
        self, kind: Literal["images", "video"], original_names: Sequence[str] | None = None
    ) -> PipelineConfig:
        """The pipeline config with the ns-process-data style options applied.

        original_names: the user's file names; with ``--ordered auto`` they decide sequence or
        set (the copies are renamed frame_00001..., which always look like a sequence)."""
        import torch

        from glob3r_ns.image_io import detect_ordered

        cfg = self.pipeline
        if kind == "video":
            cfg = dataclasses.replace(cfg, ordered="yes")
        elif cfg.ordered == "auto" and original_names is not None:
            guess = detect_ordered(list(original_names))
            logger.info("--data treated as %s: %s", "a sequence" if guess.ordered else "a set", guess.reason)
            cfg = dataclasses.replace(cfg, ordered="yes" if guess.ordered else "no")
        if self.matching_method is not None:
            cfg = dataclasses.replace(cfg, window_mode=self.matching_method)
        if self.camera_type is not None:
            cfg = dataclasses.replace(cfg, camera_model=CAMERA_TYPES[self.camera_type])
        device = "cuda" if (self.gpu and torch.cuda.is_available()) else "cpu"
        return _with_device(cfg, device)

    def main(self) -> int:
        """Run the command; the exit status (raises ProcessDataError on bad input; see ``_run``)."""
        logging.basicConfig(level=logging.INFO if self.verbose else logging.WARNING, format="%(message)s")
        for handler in logging.getLogger().handlers:  # the pipeline's log lines name its options too
            if not any(isinstance(f, _NsOptions) for f in handler.filters):
                handler.addFilter(_NsOptions())
        if self.data is None:
            return demo_status(self._demo(), "ns-process-data glob3r")
        result, _export, _renamed = self.run(self.data)
        return EXIT_OK if self._enough(result) else EXIT_LOW_REGISTRATION

    def _enough(self, result) -> bool:
        rec = result.reconstruction
        return rec.num_registered >= self.min_registered_fraction * len(rec.names)

    def run(self, data: Path):
        """Process ``data`` into ``self.output_dir``; returns (PipelineResult, ExportResult, renamed)."""
        from glob3r_ns.image_io import ImageLoadError, find_images, unread_subfolders_message
        from glob3r_ns.pipeline import ReconstructionError, reconstruct
        from glob3r_ns.rotation_only import PureRotationError, handle_pure_rotation

        data, output_dir = Path(data), Path(self.output_dir)
        kind = check_inputs(
            data, output_dir, self.skip_image_processing, self.num_downscales, self.num_frames_target
        )
        sources = find_images(data) if kind == "images" else []
        unread = unread_subfolders_message(data, len(sources)) if sources and not self.skip_image_processing else ""
        if unread:  # the images are staged in OUT/images: the loader sees only those
            logger.warning(unread)
        names = [p.relative_to(data).as_posix() for p in sources] if not self.skip_image_processing else None
        config = self.pipeline_config(kind, names if kind == "images" else None)
        writes, stale = _outputs(self.num_downscales, images=not self.skip_image_processing)
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        renamed: dict[str, str] = {}
        with OutputSession(output_dir, "--output-dir", writes, stale) as session:
            staging = session.staging
            with make_progress() as progress:
                t0 = time.perf_counter()
                if self.skip_image_processing:
                    image_dir = data
                else:
                    image_dir = staging / "images"
                    image_dir.mkdir()
                    if kind == "video":
                        extract_video_frames(data, image_dir, self.num_frames_target, progress)
                    else:
                        renamed = copy_input_images(sources, image_dir, progress)
                    timings["copy images"] = time.perf_counter() - t0
                    t0 = time.perf_counter()
                    write_downscales(image_dir, staging, "images", self.num_downscales)
                    timings["downscale images"] = time.perf_counter() - t0
                try:
                    result = reconstruct(image_dir, None, config, progress)
                    result = handle_pure_rotation(result, self.rotation_only, "--rotation-only", CONSOLE)
                except (ImageLoadError, ReconstructionError, PureRotationError) as err:
                    if kind == "video":
                        message = str(err).replace(str(image_dir), f"the frames of {data}")
                    else:
                        message = user_message(str(err), image_dir, data, renamed)
                    raise ProcessDataError(ns_options(message)) from err
                timings.update(result.timings)
                t0 = time.perf_counter()
                export = export_reconstruction(
                    result.reconstruction,
                    result.images,
                    staging,
                    depth=result.reconstruction.dense,
                    num_downscales=self.num_downscales,
                    copy_images=False,
                    depth_scale_to_integer_factor=self.depth_scale_to_integer_factor,
                )
                session.commit()
                timings["export"] = time.perf_counter() - t0
        if self.skip_image_processing and data.resolve() != (output_dir / "images").resolve():
            CONSOLE.print(
                f"[yellow]--skip-image-processing: transforms.json names images/<name>; copy the images of "
                f"{data} to {output_dir / 'images'} before training[/yellow]"
            )
        export = dataclasses.replace(export, output_dir=output_dir)
        self._summary(result, export, timings, time.perf_counter() - t_start, renamed)
        return result, export, renamed

    def _summary(
        self, result, export, timings: dict[str, float], total_s: float, renamed: dict[str, str]
    ) -> None:
        rec = result.reconstruction
        n = len(rec.names)
        colour = "green" if rec.num_registered == n else "yellow"
        CONSOLE.rule("[bold green]ns-process-data glob3r: done")
        CONSOLE.print(
            f"[bold {colour}]Registered {rec.num_registered} of {n} images[/bold {colour}]; "
            f"{export.num_points} points; mean reprojection error {export.mean_reprojection_error:.3f} px "
            f"(full resolution); windows: {result.plan.mode} ({len(result.plan.windows)})"
            + global_frames_note(result)
        )
        CONSOLE.print(camera_summary(result))
        original = {new: old for old, new in renamed.items()}  # the user's names of the copies
        if export.unregistered:
            names = ", ".join(original.get(n, n) for n in export.unregistered)
            CONSOLE.print(f"[yellow]Not registered (left out of transforms.json):[/yellow] {escape(names)}")
        for warning in result.warnings:
            # warnings name images by their copies' names (frame_00005.jpg): name the user's
            CONSOLE.print(f"[yellow]Warning:[/yellow] {escape(ns_options(user_names(warning, original)))}")
        if export.skipped_depth:
            names = ", ".join(original.get(n, n) for n in export.skipped_depth)
            CONSOLE.print(f"[yellow]No dense depth (written as invalid):[/yellow] {escape(names)}")
        CONSOLE.print(stage_time_table(timings, total_s))
        out = export.output_dir
        depth = ", depth/ + confidence/" if export.depth_dir is not None else ""
        CONSOLE.print(
            f"Outputs in [bold]{out}[/bold]: transforms.json, images/ (+{self.num_downscales} downscales), "
            f"sparse_pc.ply, sparse/0 (COLMAP){depth}"
        )
        CONSOLE.print(f"Next: [bold]ns-train nerfacto --data {out}[/bold]")
        if export.depth_dir is not None:
            CONSOLE.print(f"  or: [bold]ns-train depth-nerfacto --data {out} glob3r-data[/bold]")
        if not self._enough(result):
            error(
                f"registered {rec.num_registered} of {n} images, fewer than --min-registered-fraction "
                f"{self.min_registered_fraction:g}; outputs written, exit status 3"
            )

    def _demo(self):
        """Render, process and score the embedded synthetic scene; returns its PoseMetrics."""
        from glob3r_ns.evaluation.ground_truth import load_ground_truth
        from glob3r_ns.evaluation.metrics import pose_metrics
        from glob3r_ns.synthetic import render_scene, write_scene

        synth = self.synthetic
        CONSOLE.print(
            f"[bold]No --data given: rendering the embedded synthetic scene[/bold] ({synth.num_images} images, "
            f"{synth.width}x{synth.height}, trajectory {synth.trajectory})"
        )
        with tempfile.TemporaryDirectory(prefix="glob3r_synthetic_") as tmp:
            image_dir = write_scene(render_scene(synth), Path(tmp))
            result, _export, renamed = self.run(image_dir)
            gt = load_ground_truth(Path(tmp) / "transforms.json")
        rec = result.reconstruction
        original = {new: old for old, new in renamed.items()}
        names = [original[n] for n in rec.names]
        focal = rec.cameras.params[rec.camera_of_image, 0] / result.images.scales
        m = pose_metrics(names, rec.poses, gt, focal_pred=focal)
        CONSOLE.print(pose_error_table(m))
        return m


# ----------------------------------------------------------------------------- entry points


def _import_nerfstudio_commands():
    """nerfstudio's ``Commands`` union, or None when it cannot be imported.

    nerfstudio's process_data module imports open3d at the top (for metashape); where open3d's
    native library cannot load (e.g. libusb missing) that import fails for every subcommand. We
    then stand in a module that raises the original error only when open3d is actually used, so
    the subcommands that do not need it (and ours) still work.
    """
    try:
        import open3d  # noqa: F401
    except (ImportError, OSError) as err:
        import types

        message = f"open3d could not be loaded ({err}); this subcommand needs it"

        class _Missing(types.ModuleType):
            def __getattr__(self, name):
                raise ImportError(message)

        sys.modules["open3d"] = _Missing("open3d")
    try:
        from nerfstudio.scripts import process_data as ns_process_data
    except Exception as err:  # noqa: BLE001 - any failure: fall back to our subcommand alone
        logger.warning("nerfstudio's ns-process-data subcommands are unavailable: %s", err)
        return None
    return ns_process_data.Commands


def commands():
    """The tyro union: nerfstudio's process-data subcommands plus ``glob3r``."""
    from typing import Union

    ours = Annotated[ProcessGlob3r, tyro.conf.subcommand(name="glob3r")]
    native = _import_nerfstudio_commands()
    return ours if native is None else Union[native, ours]  # noqa: UP007 - tyro needs typing.Union


def _run(cmd) -> int:
    """Run a parsed command; expected failures are one ``error:`` line on stderr and status 1."""
    from glob3r_ns.image_io import ImageLoadError

    try:
        code = cmd.main()
    except (ProcessDataError, OutputDirError, ImageLoadError) as err:
        error(str(err))
        return EXIT_ERROR
    except (RuntimeError, ValueError, FileNotFoundError, PermissionError) as err:
        error(str(err))  # nerfstudio's subcommands raise these for bad input
        return EXIT_ERROR
    return EXIT_OK if code is None else int(code)


def cli_main(argv: Sequence[str]) -> int:
    """Parse ``argv`` with tyro and run it; ``glob3r ...`` is parsed without nerfstudio's union."""
    tyro.extras.set_accent_color("bright_yellow")
    argv = list(argv)
    if argv and argv[0] == "glob3r":
        return _run(tyro.cli(ProcessGlob3r, args=argv[1:], prog="ns-process-data glob3r"))
    return _run(tyro.cli(commands(), args=argv))


def entrypoint() -> None:
    """Console scripts ``ns-process-data`` and ``glob3r-process-data``: nerfstudio's subcommands and
    ``glob3r`` (path checks before torch is imported: ``cli``). Errors exit with status 1."""
    process_data_entrypoint()


def glob3r_entrypoint() -> None:
    """Only our subcommand's options (``python -m glob3r_ns.scripts.process_data``)."""
    process_data_entrypoint(["glob3r", *sys.argv[1:]])


if __name__ == "__main__":
    entrypoint()
