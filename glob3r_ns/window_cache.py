"""Per-window frontend output cached on disk, so that a killed run resumes where it stopped.

One file per window, ``<folder>/<key>.pkl``, holding the window's ``WindowPrediction`` and the
frontend state it added (``Frontend.cache_state``: e.g. the classical frontend's verified pair
geometries, which later windows' self-calibration reads). The key is a SHA-256 of everything
the window's output depends on:

- the content (SHA-1 of the working-resolution pixels, shape included) of each image of the
  window, in window order, and their camera indices;
- the known intrinsics, if any, and whether the set is ordered;
- the earlier keyframes that lie inside the window (the only part of ``previous_keyframes``
  the keyframe rule reads);
- the frontend's name and its config (``repr`` of the frozen dataclass), and ``VERSION``.

The set's global descriptors for retrieval (``retrieval.global_descriptors``) are kept beside the
windows, in ``<folder>/descriptors-<key>.npy``, keyed by every image's content hash (in order),
the frontend's name and config (whose local features they pool) and the retrieval config; a
resumed run then skips the pass over every image that computes them.

So a changed image invalidates exactly the windows that hold it (and any later window whose
inherited keyframes change because of it), and a changed option invalidates every window.
Files are written to a temporary name and renamed, so a kill mid-write leaves no half entry;
an unreadable entry counts as missing. A rerun with the same inputs reads the finished
windows, restores their frontend state in window order, and computes only the others: the
result equals an uninterrupted run's.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pickle
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from glob3r_ns.types import ImageSet, Window, WindowPrediction

__all__ = ["VERSION", "WindowCache"]

logger = logging.getLogger(__name__)

VERSION = "1"
"""Bumped when the stored layout or a frontend's output for the same inputs changes."""


def _image_hash(image: np.ndarray) -> str:
    h = hashlib.sha1(str(image.shape).encode())
    h.update(np.ascontiguousarray(image).tobytes())
    return h.hexdigest()


@dataclass
class WindowCache:
    """Window outputs of one image set and frontend under ``folder``.

    hits / misses: window indices read from / not found in the cache during this run.
    """

    folder: Path
    images: ImageSet
    frontend_name: str
    frontend_config: object
    hits: list[int] = field(default_factory=list)
    misses: list[int] = field(default_factory=list)
    _hashes: dict[int, str] = field(default_factory=dict)
    _state_seen: dict[str, set] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        self.folder.mkdir(parents=True, exist_ok=True)

    def image_hash(self, i: int) -> str:
        if i not in self._hashes:
            self._hashes[i] = _image_hash(self.images.images[i])
        return self._hashes[i]

    def key(self, window: Window, previous_keyframes: tuple[int, ...]) -> str:
        """Hex key of ``window`` given the keyframes chosen before it (module docstring)."""
        h = hashlib.sha256(f"glob3r window cache {VERSION}\n".encode())
        h.update(f"{self.frontend_name}\n{self.frontend_config!r}\n".encode())
        h.update(f"ordered={self.images.ordered}\n".encode())
        known = self.images.known_cameras
        if known is not None:
            h.update(np.ascontiguousarray(known.params).tobytes())
        frames = tuple(window.frames)
        inside = sorted(set(previous_keyframes) & set(frames))
        h.update(f"frames={frames}\nprevious={inside}\n".encode())
        for f in frames:
            h.update(f"{self.image_hash(f)} {int(self.images.camera_of_image[f])}\n".encode())
        return h.hexdigest()

    def _path(self, key: str) -> Path:
        return self.folder / f"{key}.pkl"

    def load(self, window: Window, previous_keyframes: tuple[int, ...]):
        """(prediction, frontend state delta) of a finished window, or None."""
        path = self._path(self.key(window, previous_keyframes))
        try:
            with open(path, "rb") as fh:
                entry = pickle.load(fh)  # our own files (see the module docstring)
            pred: WindowPrediction = entry["prediction"]
            state = entry["state"]
        except FileNotFoundError:
            self.misses.append(window.index)
            return None
        except (OSError, EOFError, pickle.UnpicklingError, AttributeError, KeyError, TypeError) as err:
            # a truncated or foreign file: recompute
            logger.warning("window cache entry %s unreadable (%s); recomputing", path.name, err)
            self.misses.append(window.index)
            return None
        self.hits.append(window.index)
        return pred, state

    def store(
        self, window: Window, previous_keyframes: tuple[int, ...], pred: WindowPrediction, state
    ) -> None:
        """Write ``pred`` and the frontend state delta ``state`` atomically."""
        path = self._path(self.key(window, previous_keyframes))
        fd, tmp = tempfile.mkstemp(prefix=".tmp_", dir=self.folder)
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump({"prediction": pred, "state": state}, fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def descriptors_key(self, retrieval_config: object) -> str:
        """Hex key of the set's global descriptors (module docstring)."""
        h = hashlib.sha256(f"glob3r retrieval cache {VERSION}\n".encode())
        h.update(f"{self.frontend_name}\n{self.frontend_config!r}\n{retrieval_config!r}\n".encode())
        for i in range(len(self.images)):
            h.update(f"{self.image_hash(i)}\n".encode())
        return h.hexdigest()

    def load_descriptors(self, retrieval_config: object) -> np.ndarray | None:
        """(N, E) global descriptors stored by an earlier run with the same inputs, or None."""
        path = self.folder / f"descriptors-{self.descriptors_key(retrieval_config)}.npy"
        try:
            d = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            return None
        except (OSError, ValueError, EOFError) as err:
            logger.warning("retrieval cache entry %s unreadable (%s); recomputing", path.name, err)
            return None
        if d.ndim != 2 or d.shape[0] != len(self.images):
            return None
        return d

    def store_descriptors(self, retrieval_config: object, descriptors: np.ndarray) -> None:
        """Write the (N, E) global descriptors atomically."""
        path = self.folder / f"descriptors-{self.descriptors_key(retrieval_config)}.npy"
        fd, tmp = tempfile.mkstemp(prefix=".tmp_", suffix=".npy", dir=self.folder)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.save(fh, np.asarray(descriptors), allow_pickle=False)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def state_delta(self, state: dict[str, dict] | None) -> dict[str, dict] | None:
        """The entries of a frontend's ``cache_state()`` (name -> dict that only grows) not yet
        handed out by an earlier call or restored with ``mark_restored``, in insertion order."""
        if state is None:
            return None
        out: dict[str, dict] = {}
        for name, entries in state.items():
            seen = self._state_seen.setdefault(name, set())
            out[name] = {k: v for k, v in entries.items() if k not in seen}
            seen.update(out[name])
        return out

    def mark_restored(self, delta: dict[str, dict] | None) -> None:
        """Record that ``delta`` was restored into the frontend (so it is not stored again)."""
        for name, entries in (delta or {}).items():
            self._state_seen.setdefault(name, set()).update(entries)
