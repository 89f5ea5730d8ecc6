"""Windows over the input images and the keyframe rule inside a window.

Two plans:
- ``sequential``: sliding windows of ``size`` frames shifted by ``stride`` (consecutive windows
  overlap by ``size - stride`` frames); the last window is moved back so it ends on the last frame,
  so every frame is covered and every window is full (when there are enough frames).
- ``exhaustive``: one window holding every image; the frontend matches every pair.

Unordered sets larger than ``max_exhaustive`` get sequential windows over a *pseudo-order*: a
greedy nearest-neighbour chain through global image descriptors (``retrieval.global_descriptors``:
VLAD over the set's own RootSIFT), starting from image 0 and always stepping to the most similar
image not yet visited. Without descriptors the index order is used.

Loop windows (``plan_loop_windows``, paper supplement "loop association"): after the sequential
windows have chosen their keyframes, each pair of keyframes that are far apart in the plan's
order but whose global descriptors are similar (cosine similarity at least a threshold, the
paper's 0.5) gives one extra window holding both keyframes and their neighbouring keyframes, so
that the frontend matches the two places like any window. Both functions are pure: descriptors
and indices in, a plan out.

The keyframe rule is the paper's coverage idea and is independent of the frontend: a frame
becomes a keyframe when less than ``threshold`` of it is seen from the keyframes chosen so far.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from glob3r_ns.types import Window, WindowPlan

__all__ = ["plan_loop_windows", "plan_order", "plan_windows", "pseudo_order", "select_keyframes"]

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
    descriptors: optional (N, D) unit global descriptors used for the pseudo-order of large
        unordered sets (``retrieval.global_descriptors``); without them the index order is used.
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


def plan_order(plan: WindowPlan, num_images: int) -> np.ndarray:
    """(N,) position of each image in the order the plan's windows walk (first window first;
    frames of no window get -1)."""
    pos = np.full(num_images, -1, dtype=np.int64)
    k = 0
    for w in plan.windows:
        for f in w.frames:
            if pos[f] < 0:
                pos[f] = k
                k += 1
    return pos


def plan_loop_windows(
    keyframes: Sequence[int],
    similarity: np.ndarray,
    position: np.ndarray,
    threshold: float = 0.5,
    min_gap: int = 20,
    max_per_keyframe: int = 2,
    neighbours: int = 1,
    first_index: int = 0,
    near_radius: int = 0,
    near_pairs: int = 0,
) -> list[Window]:
    """Extra windows joining similar keyframes that are far apart in the sequence.

    keyframes: global indices of the sequential pass's keyframes.
    similarity: (N, N) cosine similarity of the global descriptors of all N images.
    position: (N,) position of each image in the sequence (``plan_order``).
    A keyframe pair (a, b) is a candidate when ``similarity[a, b] >= threshold`` and the two
    are more than ``min_gap`` positions apart (so no sequential window holds both); each
    keyframe keeps its ``max_per_keyframe`` most similar candidates. A candidate whose two
    keyframes both lie within ``neighbours`` keyframes of an already chosen pair's is covered by
    that pair's window and skipped (most similar pairs are chosen first). Each window holds a
    and b and up to ``neighbours`` keyframes on either side of each (in sequence order), so
    that its cross pairs close triangles with the sequential pairs (what the outlier checks
    need). Windows are numbered from ``first_index``, in order of decreasing similarity.

    Keyframes are sparse (one per strong change of view), so the two keyframes of a revisit can
    be far apart in viewpoint even where the path passes close to itself. With ``near_pairs`` >
    0 each window also gets the ``near_pairs`` most similar pairs (x, y) of any frames within
    ``near_radius`` positions of a and of b (x near a, y near b, more than ``min_gap`` apart, no
    frame in two of them): the best-overlapping views of the revisit, which need not be
    keyframes.
    """
    keys = sorted({int(k) for k in keyframes}, key=lambda k: position[k])
    if len(keys) < 2:
        return []
    kf = np.asarray(keys)
    S = np.asarray(similarity)[np.ix_(kf, kf)]
    pos = np.asarray(position)[kf]
    ok = (np.abs(pos[:, None] - pos[None, :]) > min_gap) & (S >= threshold)
    candidates: list[tuple[float, int, int]] = []
    for r in range(len(keys)):
        cols = np.flatnonzero(ok[r])
        for c in cols[np.argsort(-S[r, cols], kind="stable")][:max_per_keyframe]:
            a, b = min(r, int(c)), max(r, int(c))
            candidates.append((float(S[a, b]), a, b))
    windows: list[Window] = []
    picked: list[tuple[int, int]] = []
    position = np.asarray(position)
    by_position = np.argsort(np.where(position >= 0, position, np.iinfo(np.int64).max), kind="stable")
    by_position = by_position[: int((position >= 0).sum())]  # image of each position

    def near(k: int) -> np.ndarray:
        p = int(position[k])
        return by_position[max(0, p - near_radius) : p + near_radius + 1]

    def best_near_pairs(a: int, b: int) -> set[int]:
        if near_pairs <= 0:
            return set()
        xs, ys = near(a), near(b)
        S_near = np.asarray(similarity)[np.ix_(xs, ys)]
        far = np.abs(position[xs][:, None] - position[ys][None, :]) > min_gap
        used: set[int] = set()
        out: set[int] = set()
        chosen = 0
        for flat in np.argsort(-np.where(far, S_near, -np.inf), axis=None, kind="stable"):
            r, c = divmod(int(flat), len(ys))
            if not far[r, c] or chosen >= near_pairs:
                break
            x, y = int(xs[r]), int(ys[c])
            if x in used or y in used:
                continue
            used |= {x, y}
            out |= {x, y}
            chosen += 1
        return out

    def side(r: int) -> range:
        return range(max(0, r - neighbours), min(len(keys), r + neighbours + 1))

    for _, a, b in sorted(set(candidates), key=lambda x: (-x[0], x[1], x[2])):
        if any(abs(a - pa) <= neighbours and abs(b - pb) <= neighbours for pa, pb in picked):
            continue
        picked.append((a, b))
        frames = {keys[x] for x in side(a)} | {keys[x] for x in side(b)} | best_near_pairs(keys[a], keys[b])
        frames = sorted(frames, key=lambda k: position[k])
        windows.append(Window(first_index + len(windows), tuple(frames)))
    return windows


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
