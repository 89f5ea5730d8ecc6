"""Bounded memory for long sequences: arrays kept on disk beyond a small in-memory LRU.

``SpillStore`` maps keys to small records of numpy arrays (a dict name -> array). At most
``resident`` records are held in memory; the least recently used one beyond that is written once
to ``<folder>/<key>.npz`` (uncompressed) and read back when it is used again, equal bit for bit
to what was stored (callers treat records as read-only). ``resident=None`` keeps
everything in memory (no folder is created). The folder is a temporary one, removed when the
store is garbage-collected (or at interpreter exit).

``SpilledImages`` is the image list of an ``ImageSet`` built on it: a read-only sequence of
(H, W, 3) uint8 arrays whose shapes are known without reading the files (``shapes``).

Used by ``image_io.load_image_set`` (working-resolution images) and by the classical frontend
(its per-image features), so that a sequence of any length holds about ``resident`` images and
feature sets at a time: the window in use, and what retrieval and loop windows touched last.
"""

from __future__ import annotations

import shutil
import tempfile
import weakref
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

__all__ = ["SpillStore", "SpilledImages"]


class SpillStore:
    """key -> dict of arrays, at most ``resident`` in memory (module docstring)."""

    def __init__(self, resident: int | None, prefix: str = "glob3r_spill_") -> None:
        if resident is not None and resident < 1:
            raise ValueError(f"resident must be at least 1 (or None: no limit), got {resident}")
        self.resident = resident
        self._prefix = prefix
        self._memory: OrderedDict[object, dict[str, np.ndarray]] = OrderedDict()
        self._on_disk: set = set()
        self._folder: Path | None = None
        self.reads = 0
        """Records read back from disk so far (a measure of thrashing)."""

    def _path(self, key) -> Path:
        if self._folder is None:
            self._folder = Path(tempfile.mkdtemp(prefix=self._prefix))
            weakref.finalize(self, shutil.rmtree, self._folder, True)
        return self._folder / f"{key}.npz"

    def __contains__(self, key) -> bool:
        return key in self._memory or key in self._on_disk

    def __len__(self) -> int:
        return len(self._memory.keys() | self._on_disk)

    def put(self, key, record: dict[str, np.ndarray]) -> None:
        """Keep ``record`` (its arrays are held, not copied: callers do not modify them)."""
        self._memory[key] = dict(record)
        self._memory.move_to_end(key)
        self._on_disk.discard(key)
        self._evict()

    def get(self, key) -> dict[str, np.ndarray]:
        """The record of ``key`` (KeyError when absent)."""
        if key in self._memory:
            self._memory.move_to_end(key)
            return self._memory[key]
        if key not in self._on_disk:
            raise KeyError(key)
        with np.load(self._path(key), allow_pickle=False) as z:
            record = {name: z[name] for name in z.files}
        self.reads += 1
        self._memory[key] = record
        self._evict()
        return record

    def _evict(self) -> None:
        if self.resident is None:
            return
        while len(self._memory) > self.resident:
            key, record = self._memory.popitem(last=False)
            if key not in self._on_disk:
                with open(self._path(key), "wb") as fh:
                    np.savez(fh, **record)
                self._on_disk.add(key)


class SpilledImages(Sequence):
    """Read-only sequence of (H, W, 3) uint8 images backed by a ``SpillStore``.

    shapes: (H, W, 3) of every image, known without reading it back.
    """

    def __init__(self, resident: int | None) -> None:
        self._store = SpillStore(resident, prefix="glob3r_images_")
        self.shapes: list[tuple[int, ...]] = []

    def append(self, image: np.ndarray) -> None:
        image = np.array(image, copy=True) if image.flags.writeable else image
        image.setflags(write=False)
        self._store.put(len(self.shapes), {"image": image})
        self.shapes.append(tuple(image.shape))

    def __len__(self) -> int:
        return len(self.shapes)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        image = self._store.get(i)["image"]
        image.setflags(write=False)  # stage values are read-only (also once read back)
        return image

    def __iter__(self) -> Iterator[np.ndarray]:
        for i in range(len(self)):
            yield self[i]


def image_shape(images: Sequence[np.ndarray], i: int) -> tuple[int, ...]:
    """Shape of ``images[i]`` without reading a spilled image back."""
    shapes = getattr(images, "shapes", None)
    return tuple(shapes[i]) if shapes is not None else tuple(images[i].shape)
