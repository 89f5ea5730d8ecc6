"""Console-script entry points: the checks a call can fail on before torch is imported.

``glob3r-ns``, ``ns-process-data`` and ``glob3r-process-data`` start here. This module imports
only the standard library and ``glob3r_ns.output_dir``, so that ``glob3r-ns --help``, a missing
input or an unusable output folder answer in well under a second; only then is the command's
module (torch, nerfstudio, tyro) imported and the arguments parsed in full.

Exit status of every command (README "Exit codes"):
    0    done
    1    an error with the input, the output folder or the reconstruction (one line on stderr)
    2    a bad command line (unknown option, bad value)
    3    ran and wrote its outputs, but registered fewer images than --min-registered-fraction
    4    the demo (no --images / --data) ran, but its pose error is over the documented bound
    130  interrupted (Ctrl-C): temporary files removed, the previous outputs left as they were
    143  terminated (SIGTERM, e.g. ``kill`` or a job scheduler): the same clean-up as Ctrl-C

``glob3r-ns reconstruct --help`` and ``ns-process-data glob3r --help`` print the snapshot that
``help_text`` keeps in ``scripts/help/`` (tyro's own text, rendered once); the snapshot's option
names and choices also let a misspelt option or a bad choice fail here, before torch.
"""

from __future__ import annotations

import difflib
import importlib.util
import os
import re
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = [
    "DEMO_MAX_FOCAL_ERROR",
    "DEMO_MIN_AUC30",
    "EXIT_DEMO_POSE_ERROR",
    "EXIT_ERROR",
    "EXIT_INTERRUPTED",
    "EXIT_LOW_REGISTRATION",
    "EXIT_OK",
    "EXIT_TERMINATED",
    "EXIT_USAGE",
    "demo_status",
    "error",
    "process_data_entrypoint",
    "reconstruct_entrypoint",
    "run_guarded",
]

EXIT_OK = 0
EXIT_ERROR = 1
EXIT_USAGE = 2
EXIT_LOW_REGISTRATION = 3
EXIT_DEMO_POSE_ERROR = 4
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143

_IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")  # image_io's list
_VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".mts")


DEMO_MIN_AUC30 = 0.9
"""A demo (no --images / --data) exits with status 4 when AUC@30 of its poses is below this ..."""
DEMO_MAX_FOCAL_ERROR = 0.05
"""... or its focal length is off by more than this fraction (README "Exit codes")."""


def demo_status(metrics, command: str) -> int:
    """Exit status of a demo from its ``evaluation.metrics.PoseMetrics``: 0, or 4 with a line on
    stderr when the pose error is over the bound."""
    if metrics.auc30 >= DEMO_MIN_AUC30 and metrics.focal_error <= DEMO_MAX_FOCAL_ERROR:
        return EXIT_OK
    error(
        f"{command} demo: pose error over its bound (AUC@30 {metrics.auc30:.3f}, needs >= {DEMO_MIN_AUC30}; "
        f"focal error {100 * metrics.focal_error:.1f} %, needs <= {100 * DEMO_MAX_FOCAL_ERROR:.0f} %); "
        "exit status 4"
    )
    return EXIT_DEMO_POSE_ERROR


def error(message: str) -> None:
    """One ``error: ...`` line on stderr."""
    sys.stderr.write(f"error: {message}\n")
    sys.stderr.flush()


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is so that the same clean-up as Ctrl-C runs."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated


def run_guarded(main: Callable[[], int]) -> None:
    """Run ``main`` and exit with its status; Ctrl-C is one line on stderr and status 130, SIGTERM
    the same with status 143 (the commands remove their temporary files on the way out); a closed
    pipe (``| head``) ends quietly."""
    try:
        signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread (a caller embedding us): leave its handlers alone
        pass
    try:
        code = main()
    except Terminated:
        sys.stderr.write("\nterminated: temporary files removed, earlier outputs left as they were\n")
        sys.stderr.flush()
        code = EXIT_TERMINATED
    except KeyboardInterrupt:
        sys.stderr.write("\ninterrupted: temporary files removed, earlier outputs left as they were\n")
        sys.stderr.flush()
        code = EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader went away; point stdout at /dev/null so the interpreter's final flush is
        # quiet too (the Python docs' recipe for SIGPIPE).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        code = EXIT_OK
    sys.exit(code)


def _option(argv: Sequence[str], name: str) -> str | None:
    """The value of ``--name VALUE`` / ``--name=VALUE`` in ``argv`` (the last one wins), or None.
    tyro also accepts underscores for dashes."""
    value = None
    names = {name, name.replace("-", "_")}
    for k, arg in enumerate(argv):
        key, eq, val = arg.partition("=")
        if key in names:
            if eq:
                value = val
            elif k + 1 < len(argv) and not argv[k + 1].startswith("--"):
                value = argv[k + 1]
    return value


def _has_images(folder: Path) -> bool:
    try:
        return any(
            p.suffix.lower() in _IMAGE_EXTENSIONS and not p.name.startswith(".") and p.is_file()
            for p in folder.iterdir()
        )
    except OSError:
        return False


def _precheck(argv: Sequence[str], input_option: str, output_option: str, allow_video: bool) -> str | None:
    """The first error the paths in ``argv`` make certain, or None (checked again after parsing)."""
    from glob3r_ns.output_dir import OutputDirError, check_output_dir

    raw_in, raw_out = _option(argv, input_option), _option(argv, output_option)
    if raw_in is not None:
        path = Path(raw_in)
        what = "a folder of images or a video file" if allow_video else "the folder that holds the images"
        if not path.exists():
            return f"{input_option} {path} does not exist; pass {what}"
        if path.is_file() and not (allow_video and path.suffix.lower() in _VIDEO_EXTENSIONS):
            kind = f"a video ({', '.join(_VIDEO_EXTENSIONS)})" if allow_video else "a folder"
            return f"{input_option} {path} is a file but not {kind}; pass {what}"
        if path.is_dir() and not _has_images(path):
            return (
                f"{input_option} {path} holds no images (looked for {' '.join(_IMAGE_EXTENSIONS)} directly "
                "in it); pass the folder that contains the images"
            )
    executor = _option(argv, "--executor") or _option(argv, "--pipeline.executor")
    if executor == "ray" and importlib.util.find_spec("ray") is None:
        return "--executor ray needs Ray: pip install 'glob3r-ns[ray]' (or run with --executor local)"
    if raw_out is not None:
        inputs = [(input_option, Path(raw_in))] if raw_in is not None else []
        try:
            # Only the cases that hold whatever else the options say: a replaced-input check
            # depends on --skip-image-processing and is left to the command.
            check_output_dir(Path(raw_out), output_option, inputs)
        except OutputDirError as err:
            return str(err)
    return None


# ----------------------------------------------------------------------------- help snapshots

_HELP_DIR = Path(__file__).resolve().parent / "help"  # written by help_text.py
_OPTION_LINE = re.compile(r"^\u2502 (-{1,2}[\w.-]+(?:, -{1,2}[\w.-]+)*)(?: (\S+))?")
_CHOICES = re.compile(r"^\{([^{}|]*)\}$")


def _help_snapshot(name: str) -> str | None:
    """The kept ``--help`` text of a command (``help_text.COMMANDS``), or None when absent."""
    try:
        return (_HELP_DIR / name).read_text(encoding="utf-8")
    except OSError:
        return None


def _snapshot_options(text: str) -> dict[str, tuple[str, ...] | None]:
    """Option name -> its choices (None: any value) from a help snapshot's option lines."""
    options: dict[str, tuple[str, ...] | None] = {}
    for line in text.splitlines():
        m = _OPTION_LINE.match(line)
        if m is None:
            continue
        choices = _CHOICES.match(m.group(2) or "")
        for name in m.group(1).split(", "):
            options[name] = tuple(choices.group(1).split(",")) if choices else None
    return options


def _check_options(argv: Sequence[str], text: str, skip: tuple[str, ...], help_call: str) -> str | None:
    """The first option of ``argv`` the snapshot ``text`` does not know, or the first choice it
    does not allow, as a message; None when every option checks. Options under ``skip`` (a
    subcommand's own, listed only in its help) and everything after a subcommand selector
    (``pipeline.frontend:pi3x``) are left to tyro."""
    options = _snapshot_options(text)
    for k, arg in enumerate(argv):
        if not arg.startswith("-"):
            if ":" in arg:
                break
            continue
        raw, eq, value = arg.partition("=")
        key = raw[:2] + raw[2:].replace("_", "-")  # tyro takes underscores for dashes
        if key.startswith(skip):
            continue
        if key not in options:
            close = difflib.get_close_matches(key, list(options), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            return f"unknown option {raw}{hint}; see {help_call}"
        choices = options[key]
        if choices is not None:
            value = value if eq else (argv[k + 1] if k + 1 < len(argv) else "")
            if value not in choices:
                return f"{raw} {value!r} is not one of {', '.join(choices)}; see {help_call}"
    return None


# ----------------------------------------------------------------------------- glob3r-ns

_RECONSTRUCT_HELP = """\
usage: glob3r-ns [-h] {reconstruct}

Glob3R global structure from motion for Nerfstudio.

subcommands:
  reconstruct   Estimate camera poses, intrinsics and sparse points of a folder of images
                (glob3r-ns reconstruct --images DIR --output OUT; see glob3r-ns reconstruct --help).
"""


def reconstruct_entrypoint(argv: Sequence[str] | None = None) -> None:
    """Console script ``glob3r-ns``."""
    argv = list(sys.argv[1:] if argv is None else argv)

    def main() -> int:
        if not argv or argv[0] in ("-h", "--help"):
            sys.stdout.write(_RECONSTRUCT_HELP)
            return EXIT_OK if argv else EXIT_USAGE
        if argv[0] != "reconstruct":
            error(f"unknown subcommand {argv[0]!r}; the subcommand is reconstruct (glob3r-ns --help)")
            return EXIT_USAGE
        rest = argv[1:]
        snapshot = _help_snapshot("glob3r-ns-reconstruct.txt")
        if rest in (["-h"], ["--help"]) and snapshot is not None:
            sys.stdout.write(snapshot)
            return EXIT_OK
        if "-h" not in rest and "--help" not in rest:
            # Without the snapshot (a broken install) tyro checks the options, after its imports.
            problem = (
                None
                if snapshot is None
                else _check_options(rest, snapshot, ("--pipeline.frontend.",), "glob3r-ns reconstruct --help")
            )
            if problem is not None:
                error(problem)
                return EXIT_USAGE
            problem = _precheck(rest, "--images", "--output", allow_video=False)
            if problem is not None:
                error(problem)
                return EXIT_ERROR
        from glob3r_ns.scripts.reconstruct import cli_main

        return cli_main(argv)

    run_guarded(main)


# ----------------------------------------------------------------------------- ns-process-data


def process_data_entrypoint(argv: Sequence[str] | None = None) -> None:
    """Console scripts ``ns-process-data`` and ``glob3r-process-data``: nerfstudio's subcommands
    and ``glob3r``. ``glob3r`` alone is parsed without importing nerfstudio's subcommands."""
    argv = list(sys.argv[1:] if argv is None else argv)

    def main() -> int:
        snapshot = _help_snapshot("ns-process-data-glob3r.txt") if argv[:1] == ["glob3r"] else None
        if argv[1:] in (["-h"], ["--help"]) and snapshot is not None:
            sys.stdout.write(snapshot)
            return EXIT_OK
        if argv and argv[0] == "glob3r" and "-h" not in argv and "--help" not in argv:
            if snapshot is not None:
                problem = _check_options(argv[1:], snapshot, ("--frontend.",), "ns-process-data glob3r --help")
                if problem is not None:
                    error(problem)
                    return EXIT_USAGE
            problem = _precheck(argv[1:], "--data", "--output-dir", allow_video=True)
            frames = _option(argv[1:], "--num-frames-target")
            if problem is None and frames is not None and frames.lstrip("-").isdigit() and int(frames) < 2:
                problem = (
                    f"--num-frames-target {frames}: structure from motion needs at least 2 frames; "
                    "pass --num-frames-target 2 or more (default 300)"
                )
            if problem is not None:
                error(problem)
                return EXIT_ERROR
        from glob3r_ns.scripts.process_data import cli_main

        return cli_main(argv)

    run_guarded(main)


if __name__ == "__main__":  # python -m glob3r_ns.scripts.cli {glob3r-ns|ns-process-data} ARGS...
    _which = sys.argv[1] if len(sys.argv) > 1 else ""
    if _which == "ns-process-data":
        process_data_entrypoint(sys.argv[2:])
    elif _which == "glob3r-ns":
        reconstruct_entrypoint(sys.argv[2:])
    else:
        error("usage: python -m glob3r_ns.scripts.cli {glob3r-ns|ns-process-data} ARGS...")
        sys.exit(EXIT_USAGE)
