"""Windows over the input images and the keyframe rule inside a window.

Two plans:
- ``sequential``: sliding windows of ``size`` frames shifted by ``stride`` (consecutive windows
  overlap by ``size - stride`` frames); the last window is moved back so it ends on the last frame,
  so every frame is covered and every window is full (when there are enough frames).
- ``exhaustive``: one window holding every image; the frontend matches every pair.

Unordered sets larger than ``max_exhaustive`` get sequential windows over a *pseudo-order*: a
greedy nearest-neighbour chain through global image descriptors (``global_descriptors``: a joint
HSV colour histogram plus a coarse grey-level layout, both L2-normalised), starting from image 0
and always stepping to the most similar image not yet visited. Without descriptors the index
order is used.

The keyframe rule is the paper's coverage idea and is independent of the frontend: a frame
becomes a keyframe when less than ``threshold`` of it is seen from the keyframes chosen so far.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

from glob3r_ns.types import Window, WindowPlan

__all__ = ["global_descriptors", "plan_windows", "pseudo_order", "select_keyframes"]

_MODES = ("auto", "sequential", "exhaustive")


def _sliding(order: Sequence[int], size: int, stride: int) -> list[tuple[int, ...]]:
    n = len(order)
    if n <= size:
        return [tuple(order)]
    starts = list(range(0, n - size + 1, stride))
    if starts[-1] + size < n:  # tail: one more window ending on the last frame
        starts.append(n - size)
    return [tuple(order[s : s + size]) for s in starts]


def pseudo_order(descriptors: np.ndarray) -> list[int]:
    """Greedy nearest-neighbour chain through (N, D) L2-normalised descriptors, starting at 0.

    Returns a permutation of ``range(N)`` in which consecutive images are similar.
    """
    d = np.asarray(descriptors, dtype=np.float64)
    n = d.shape[0]
    sim = d @ d.T
    visited = np.zeros(n, dtype=bool)
    order = [0]
    visited[0] = True
    for _ in range(n - 1):
        s = np.where(visited, -np.inf, sim[order[-1]])
        nxt = int(np.argmax(s))
        order.append(nxt)
        visited[nxt] = True
    return order


def global_descriptors(images: Sequence[np.ndarray], bins: int = 8, layout: int = 8) -> np.ndarray:
    """(N, bins**3 + layout**2) L2-normalised global descriptors of (H, W, 3) uint8 RGB images.

    A joint HSV colour histogram (square-rooted, Hellinger-style) concatenated with a
    ``layout x layout`` zero-mean grey thumbnail; cheap and good enough to chain overlapping views.
    """
    out = []
    for img in images:
        small = cv2.resize(img, (128, 128), interpolation=cv2.INTER_AREA)
        hsv = cv2.cvtColor(small, cv2.COLOR_RGB2HSV)
        hist = cv2.calcHist([hsv], [0, 1, 2], None, [bins] * 3, [0, 180, 0, 256, 0, 256]).ravel()
        hist = np.sqrt(hist / max(hist.sum(), 1.0))
        grey = cv2.resize(cv2.cvtColor(small, cv2.COLOR_RGB2GRAY), (layout, layout), cv2.INTER_AREA)
        grey = grey.astype(np.float64).ravel()
        grey -= grey.mean()
        grey /= max(np.linalg.norm(grey), 1e-9)
        v = np.concatenate([hist, grey])
        out.append(v / max(np.linalg.norm(v), 1e-12))
    return np.asarray(out, dtype=np.float64)


def plan_windows(
    num_images: int,
    ordered: bool,
    mode: str = "auto",
    size: int = 20,
    stride: int | None = None,
    max_exhaustive: int = 80,
    descriptors: np.ndarray | None = None,
) -> WindowPlan:
    """Group ``num_images`` images into windows.

    ordered: the input is a sequence (video / numbered frames).
    mode: "sequential", "exhaustive", or "auto" (sequential for ordered input; exhaustive for
        unordered input of at most ``max_exhaustive`` images, else sequential over a pseudo-order).
    size, stride: window length and shift (stride defaults to ``size // 2``).
    descriptors: optional (N, D) global descriptors used for the pseudo-order of large unordered
        sets (``global_descriptors``); without them the index order is used.
    Returns a ``WindowPlan``; ``plan.mode`` is the resolved mode ("sequential" or "exhaustive").
    """
    if mode not in _MODES:
        raise ValueError(f"window mode must be one of {_MODES}, got {mode!r}")
    if num_images < 1:
        raise ValueError("plan_windows needs at least one image")
    if size < 2:
        raise ValueError(f"window size must be at least 2, got {size}")
    stride = size // 2 if stride is None else stride
    if not 1 <= stride <= size:
        raise ValueError(f"window stride must be in [1, size={size}], got {stride}")
    if mode == "auto":
        mode = "sequential" if ordered or num_images > max_exhaustive else "exhaustive"
    if mode == "exhaustive":
        return WindowPlan("exhaustive", [Window(0, tuple(range(num_images)))], num_images, num_images)
    order: list[int] = list(range(num_images))
    if not ordered and descriptors is not None:
        if descriptors.shape[0] != num_images:
            raise ValueError(f"descriptors must have {num_images} rows, got {descriptors.shape[0]}")
        order = pseudo_order(descriptors)
    windows = [Window(k, frames) for k, frames in enumerate(_sliding(order, size, stride))]
    return WindowPlan("sequential", windows, size, stride)


def select_keyframes(
    frames: Sequence[int],
    coverage: Callable[[int, Sequence[int]], float],
    threshold: float = 0.2,
    previous_keyframes: Sequence[int] = (),
    overlap_frames: Sequence[int] = (),
) -> tuple[int, ...]:
    """Keyframes of one window by the coverage rule.

    frames: the window's frames (global indices) in sequence order.
    coverage(frame, keyframes): fraction in [0, 1] of ``frame`` seen from ``keyframes``.
    previous_keyframes: keyframes of earlier windows; those inside ``frames`` are kept.
    overlap_frames: frames shared with the next window; if none of them ends up a keyframe, the
        least covered one is added, so consecutive windows always share a keyframe.
    Returns the window's keyframes (global indices, sorted).
    """
    in_window = set(frames)
    keys = [f for f in frames if f in set(previous_keyframes)]
    if not keys and frames:
        keys.append(frames[0])
    seen: dict[int, float] = {}
    for f in frames:
        if f in keys:
            continue
        c = float(coverage(f, tuple(keys)))
        seen[f] = c
        if c < threshold:
            keys.append(f)
    overlap = [f for f in overlap_frames if f in in_window]
    if overlap and not set(overlap) & set(keys):
        scores = {f: seen.get(f, float(coverage(f, tuple(keys)))) for f in overlap}
        keys.append(min(overlap, key=lambda f: (scores[f], f)))
    return tuple(sorted(keys))
