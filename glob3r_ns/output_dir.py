"""The output folder of our commands: checked before any work, locked, written through staging.

Both ``ns-process-data glob3r`` and ``glob3r-ns reconstruct`` write through ``OutputSession``:

1. ``check_output_dir`` (before any heavy import or work): the folder is not a file, not an
   input folder, not inside one, no input is inside a folder this run replaces, and it can be
   written (probed with a hidden file).
2. ``OutputSession.__enter__``: creates OUT, takes the lock ``OUT/.glob3r.lock`` (an ``flock``
   on a file holding the owner's pid and host: a second run refuses and names the pid; a lock
   left by a killed run holds no ``flock`` and is taken over, with a log line), checks that every
   path the run may replace holds only files we wrote, then removes staging folders of killed
   runs (only under the lock, so never another live run's) and makes a fresh staging folder
   ``OUT/.glob3r-tmp-*``.
3. ``commit``: moves our outputs from staging into OUT. transforms.json is removed first and
   moved in last; a manifest ``OUT/.glob3r-manifest.json`` lists every file we wrote, so a rerun
   replaces (or removes, when this run does not write it) only what the manifest names. A file
   or folder that is not ours where we must write is an error naming it; anything else in OUT
   is never touched.
4. ``__exit__``: removes the staging folder, OUT itself if this run created it and it is still
   empty, and the lock.

Files and folders are created with the user's umask (0644 / 0755 under umask 022):
``tempfile.mkstemp`` / ``mkdtemp`` create 0600 / 0700, so ``mkdtemp`` and ``make_public`` here
set the umask's mode on what we create.

Only the standard library is imported here, so the commands can run these checks before they
import torch.
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import shutil
import socket
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Self

__all__ = [
    "LOCK_NAME",
    "MANIFEST_NAME",
    "STAGING_PREFIX",
    "OutputDirError",
    "OutputSession",
    "check_output_dir",
    "default_mode",
    "inside",
    "make_public",
    "mkdtemp",
    "mkstemp",
]

logger = logging.getLogger(__name__)

LOCK_NAME = ".glob3r.lock"
MANIFEST_NAME = ".glob3r-manifest.json"
STAGING_PREFIX = ".glob3r-tmp-"


class OutputDirError(ValueError):
    """The output folder cannot be used; the message names the path and the option to change."""


# ----------------------------------------------------------------------------- permissions


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # read once at import (os.umask can only be read by setting it)


def default_mode(is_dir: bool) -> int:
    """The mode ``open`` / ``mkdir`` give a new file / folder under the process umask."""
    return (0o777 if is_dir else 0o666) & ~_UMASK


def make_public(path: Path) -> None:
    """Give ``path`` (made by mkstemp / mkdtemp: 0600 / 0700) the mode of a normal new file."""
    os.chmod(path, default_mode(Path(path).is_dir()))


def mkdtemp(prefix: str = STAGING_PREFIX, dir: Path | None = None) -> Path:
    """``tempfile.mkdtemp`` with the umask's folder mode (0755 under umask 022), as a Path."""
    path = Path(tempfile.mkdtemp(prefix=prefix, dir=dir))
    make_public(path)
    return path


def mkstemp(prefix: str = STAGING_PREFIX, suffix: str = "", dir: Path | None = None) -> tuple[int, Path]:
    """``tempfile.mkstemp`` with the umask's file mode (0644 under umask 022): (fd, path)."""
    fd, name = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=dir)
    os.fchmod(fd, default_mode(False))
    return fd, Path(name)


# ----------------------------------------------------------------------------- checks


def inside(child: Path, parent: Path) -> bool:
    """Whether ``child`` is ``parent`` or below it (symlinks resolved)."""
    child, parent = Path(child).resolve(), Path(parent).resolve()
    return child == parent or parent in child.parents


def check_output_dir(
    output_dir: Path,
    option: str,
    inputs: Sequence[tuple[str, Path]] = (),
    replaced: Iterable[str] = (),
    allowed_inputs: Iterable[Path] = (),
) -> None:
    """Raise OutputDirError unless ``output_dir`` can take this run's outputs; touches nothing.

    option: the command's option naming the folder (``--output-dir``), for the messages.
    inputs: (option, path) of every input folder or file (``("--data", Path("scans"))``).
    replaced: paths relative to OUT this run may replace (``images``, ``sparse/0``, ...): an
        input inside one of them would be deleted.
    allowed_inputs: inputs that may lie inside a replaced path (``--skip-image-processing``
        reads OUT/images and leaves it as it is).
    """
    output_dir = Path(output_dir)
    if output_dir.exists() and not output_dir.is_dir():
        raise OutputDirError(f"{option} {output_dir} is a file; pass a folder (it is created if missing)")
    allowed = [Path(p).resolve() for p in allowed_inputs]
    for name, path in inputs:
        path = Path(path)
        if not path.exists():
            continue  # the input check names it
        folder = path if path.is_dir() else path.parent
        if output_dir.resolve() == folder.resolve() and path.is_dir():
            raise OutputDirError(
                f"{option} {output_dir} is the input folder ({name} {path}); choose another folder, "
                f"e.g. {option} {_sibling(path)}"
            )
        if path.is_dir() and inside(output_dir, path):
            raise OutputDirError(
                f"{option} {output_dir} is inside the input folder {path} ({name}); choose a folder "
                f"outside it, e.g. {option} {_sibling(path)}"
            )
        if path.resolve() in allowed:
            continue
        for rel in replaced:
            if inside(path, output_dir / rel):
                raise OutputDirError(
                    f"{name} {path} is inside {output_dir / rel}, which this run replaces; move the "
                    f"input elsewhere or choose another {option}"
                )
    _check_writable(output_dir, option)


def _sibling(path: Path) -> Path:
    path = Path(path).resolve()
    return path.parent / (path.name + "_glob3r")


def _check_writable(output_dir: Path, option: str) -> None:
    probe = Path(output_dir)
    while not probe.exists():
        probe = probe.parent
    where = f"{output_dir}" if probe == Path(output_dir) else f"{output_dir} ({probe} is not writable)"
    message = f"cannot write to {where}; choose a {option} you can write to (or fix its permissions)"
    if not os.access(probe, os.W_OK | os.X_OK):
        raise OutputDirError(message)
    try:  # permissions can lie (root, read-only mounts): try it with a hidden file, removed at once
        fd, name = tempfile.mkstemp(prefix=STAGING_PREFIX, dir=probe)
        os.close(fd)
        os.unlink(name)
    except OSError as err:
        raise OutputDirError(message) from err


# ----------------------------------------------------------------------------- lock


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class _Lock:
    """``OUT/.glob3r.lock``: an exclusive ``flock`` on a file that holds "pid host"."""

    def __init__(self, output_dir: Path, option: str) -> None:
        self.path = Path(output_dir) / LOCK_NAME
        self.option = option
        self.fd: int | None = None

    def acquire(self) -> None:
        for _ in range(10):
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, default_mode(False))
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as err:
                os.close(fd)
                if err.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                owner = self._owner()
                raise OutputDirError(
                    f"{self.path.parent} is in use by another glob3r run ({owner}, lock file {self.path}); "
                    f"wait for it to finish or choose another {self.option}"
                ) from None
            # The holder may have removed the file between our open and flock: lock the live file.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            previous = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
            if previous:
                pid = previous[0]
                logger.warning(
                    "taking over the stale lock %s of pid %s (that run was killed)", self.path, pid
                )
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {socket.gethostname()}\n".encode(), 0)
            self.fd = fd
            return
        raise OutputDirError(f"could not lock {self.path}; another run keeps replacing it")

    def _owner(self) -> str:
        try:
            parts = self.path.read_text(encoding="utf-8").split()
        except OSError:
            parts = []
        if not parts:
            return "pid unknown"
        host = parts[1] if len(parts) > 1 else "?"
        return f"pid {parts[0]} on {host}"

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # before closing: nobody can lock the old file then
        finally:
            os.close(self.fd)
            self.fd = None


# ----------------------------------------------------------------------------- manifest


def _files_under(path: Path, root: Path) -> list[str]:
    """Relative (to ``root``) posix paths of every file / link under ``path`` (or ``path`` itself)."""
    if path.is_symlink() or not path.is_dir():
        return [path.relative_to(root).as_posix()]
    out = []
    for p in sorted(path.rglob("*")):
        if p.is_symlink() or not p.is_dir():
            out.append(p.relative_to(root).as_posix())
    return out


def read_manifest(output_dir: Path) -> set[str]:
    """Files (relative posix paths) an earlier run recorded as written by us; empty if none."""
    path = Path(output_dir) / MANIFEST_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return {str(f) for f in data["files"]}
    except FileNotFoundError:
        return set()
    except (OSError, ValueError, KeyError, TypeError):
        logger.warning("%s is unreadable; treating every output in %s as the user's", path, output_dir)
        return set()


def _write_manifest(output_dir: Path, files: Iterable[str]) -> None:
    path = Path(output_dir) / MANIFEST_NAME
    fd, tmp = mkstemp(dir=output_dir)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump({"written_by": "glob3r-ns", "files": sorted(set(files))}, f, indent=0)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _foreign(output_dir: Path, rel: str, ours: set[str]) -> Path | None:
    """The first file at or under ``OUT/rel`` that no run of ours wrote, or None."""
    target = Path(output_dir) / rel
    if not (target.exists() or target.is_symlink()):
        return None
    if target.is_dir() and not target.is_symlink() and not any(target.iterdir()):
        return None  # an empty folder holds nothing to lose
    for f in _files_under(target, Path(output_dir)):
        if f not in ours:
            return Path(output_dir) / f
    return None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# ----------------------------------------------------------------------------- session


class OutputSession:
    """Lock, staging folder and commit of one run into ``output_dir`` (a context manager).

    writes: every path (relative to OUT) this run may write (``transforms.json``, ``images``,
        ``images_2``, ``sparse/0``, ...). Before any work each must be absent or hold only files
        of the manifest (else OutputDirError naming the file); at ``commit`` those in staging
        replace OUT's, and those not in staging are removed from OUT if they are ours.
    stale: paths an earlier run of ours may have written and this one does not (``images_8``
        after a run with fewer downscales): removed at commit when they are ours, else left alone.
    """

    def __init__(
        self, output_dir: Path, option: str, writes: Sequence[str], stale: Sequence[str] = ()
    ) -> None:
        self.output_dir = Path(output_dir)
        self.option = option
        self.writes = list(dict.fromkeys(writes))
        self.outputs = self.writes + [s for s in dict.fromkeys(stale) if s not in set(self.writes)]
        self.staging: Path | None = None
        self._lock = _Lock(self.output_dir, option)
        self._created = False

    def __enter__(self) -> Self:
        self._created = not self.output_dir.exists()
        self.output_dir.mkdir(parents=True, exist_ok=True)
        try:
            self._lock.acquire()
            self.check_ours()
            for stale in self.output_dir.glob(STAGING_PREFIX + "*"):  # left by a killed run
                _remove(stale)
            self.staging = mkdtemp(dir=self.output_dir)
        except BaseException:
            self._cleanup()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self._cleanup()

    def _cleanup(self) -> None:
        try:
            if self.staging is not None:
                shutil.rmtree(self.staging, ignore_errors=True)
                self.staging = None
        finally:
            self._lock.release()
            if self._created and self.output_dir.is_dir() and not any(self.output_dir.iterdir()):
                self.output_dir.rmdir()

    def check_ours(self, paths: Iterable[str] | None = None) -> None:
        """Raise OutputDirError naming the first file not ours in ``paths`` (default: ``writes``)."""
        ours = read_manifest(self.output_dir)
        for rel in self.writes if paths is None else paths:
            bad = _foreign(self.output_dir, rel, ours)
            if bad is not None:
                raise OutputDirError(
                    f"{bad} was not written by glob3r and this run replaces {self.output_dir / rel}; "
                    f"move it out of {self.output_dir} or choose another {self.option}"
                )

    def commit(self) -> None:
        """Move the staged outputs into OUT (transforms.json last) and record them in the manifest."""
        assert self.staging is not None, "commit inside the with block"
        out, staging = self.output_dir, self.staging
        staged = [rel for rel in self.outputs if (staging / rel).exists()]
        self.check_ours(staged)  # the user may have added files while we worked
        ours = read_manifest(out)
        new_files = [f for rel in staged for f in _files_under(staging / rel, staging)]
        # Record first (union of old and new): a run killed while moving leaves files the
        # manifest names, never our files that a rerun would take for the user's.
        _write_manifest(out, ours | set(new_files))
        (out / "transforms.json").unlink(missing_ok=True)
        for rel in self.outputs:
            if rel == "transforms.json":
                continue
            target, source = out / rel, staging / rel
            if source.exists():
                target.parent.mkdir(parents=True, exist_ok=True)
                if target.exists() or target.is_symlink():
                    trash = mkdtemp(dir=out) / "old"
                    os.replace(target, trash)
                    os.replace(source, target)
                    shutil.rmtree(trash.parent, ignore_errors=True)
                else:
                    os.replace(source, target)
            elif (
                (target.exists() or target.is_symlink())
                and any(f == rel or f.startswith(rel + "/") for f in ours)
                and _foreign(out, rel, ours) is None
            ):
                _remove(target)  # ours from an earlier run that this one does not write
        if (staging / "transforms.json").exists():
            os.replace(staging / "transforms.json", out / "transforms.json")
        kept = {f for f in ours if not any(f == rel or f.startswith(rel + "/") for rel in self.outputs)}
        _write_manifest(out, kept | set(new_files))
