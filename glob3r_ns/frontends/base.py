"""The frontend protocol: the only pluggable stage.

A frontend turns the images of one window into a ``WindowPrediction``: the window's keyframes,
verified keyframe -> frame correspondences with relative poses, and optionally per-frame
priors (pose in the window, intrinsics, depth and its confidence).

The pipeline calls ``predict`` once per window, in window order, passing the keyframes chosen
so far (global image indices), so a frontend can keep at least one keyframe in each window
overlap and reuse per-image work (features) across windows.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from glob3r_ns.types import ImageSet, Window, WindowPrediction

__all__ = ["Frontend"]


@runtime_checkable
class Frontend(Protocol):
    """One window of images in, one ``WindowPrediction`` out."""

    name: str

    def predict(
        self, images: ImageSet, window: Window, previous_keyframes: tuple[int, ...]
    ) -> WindowPrediction:
        """Keyframes, matches and priors for ``window``.

        images: the whole input (frames are addressed by global index ``window.frames``).
        previous_keyframes: keyframes chosen in earlier windows (global indices, sorted).
        Returns a prediction whose ``matches`` all have ``i`` in ``keyframes`` and ``j`` in
        ``window.frames``; image ids are global.
        """
        ...
