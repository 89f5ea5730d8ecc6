"""Per-window cache: a killed run resumes to the same result; changed inputs invalidate."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.image_io import load_image_set
from glob3r_ns.pipeline import PipelineConfig, run_pipeline
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    folder = tmp_path_factory.mktemp("seq")
    write_scene(render_scene(SyntheticConfig(num_images=12, width=240, height=180, seed=5)), folder)
    return load_image_set(folder / "images", None, True)


_CONFIG = PipelineConfig(window_size=5, window_stride=2, depth=False)  # poses only: fast


class _Killed(RuntimeError):
    pass


_PREDICT = ClassicalFrontend.predict


def _record_predict(monkeypatch, calls: list[int], kill_after: int | None = None):
    """Count frontend windows (their indices); raise after ``kill_after`` windows."""

    def predict(self, images, window, previous_keyframes=()):
        if kill_after is not None and len(calls) >= kill_after:
            raise _Killed("simulated kill")
        calls.append(window.index)
        return _PREDICT(self, images, window, previous_keyframes)

    monkeypatch.setattr(ClassicalFrontend, "predict", predict)


def _poses(result):
    p = result.reconstruction.poses
    return p.R, p.t, p.registered


def test_resume_after_a_kill_equals_an_uninterrupted_run(sequence, tmp_path, monkeypatch):
    reference = run_pipeline(sequence, _CONFIG)
    num_windows = len(reference.plan.windows)
    assert num_windows >= 4
    cfg = replace(_CONFIG, cache_dir=tmp_path / "cache")
    calls: list[int] = []
    _record_predict(monkeypatch, calls, kill_after=2)
    with pytest.raises(_Killed):
        run_pipeline(sequence, cfg)
    assert len(list(Path(cfg.cache_dir).glob("*.pkl"))) == 2
    calls.clear()
    _record_predict(monkeypatch, calls)
    from glob3r_ns import pipeline

    def no_retrieval(*args, **kwargs):
        raise AssertionError("the resumed run recomputed the retrieval descriptors")

    monkeypatch.setattr(pipeline, "global_descriptors", no_retrieval)
    resumed = run_pipeline(sequence, cfg)
    assert calls[:1] == [2] and 0 not in calls and 1 not in calls  # only the windows left were computed
    for a, b in zip(_poses(reference), _poses(resumed), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    calls.clear()
    again = run_pipeline(sequence, cfg)
    assert calls == []  # everything from the cache
    np.testing.assert_allclose(_poses(again)[1], _poses(reference)[1], atol=1e-6)


def test_changed_image_or_option_invalidates(sequence, tmp_path, monkeypatch):
    cfg = replace(_CONFIG, cache_dir=tmp_path / "cache")
    first = run_pipeline(sequence, cfg)
    windows = first.plan.windows
    changed = len(sequence) - 1  # the last frame: only the windows that hold it must rerun
    img = sequence.images[changed].copy()
    img[:40, :40] = 255 - img[:40, :40]
    edited = replace(sequence, images=[*sequence.images[:changed], img])
    calls: list[int] = []
    _record_predict(monkeypatch, calls)
    run_pipeline(edited, cfg)
    assert len(list(Path(cfg.cache_dir).glob("descriptors-*.npy"))) == 2  # retrieval redone too
    sequential_calls = {c for c in calls if c < len(windows)}
    assert sequential_calls == {w.index for w in windows if changed in w.frames}
    calls.clear()
    other = replace(cfg, frontend=ClassicalFrontendConfig(ratio=0.8))
    run_pipeline(edited, other)
    assert {c for c in calls if c < len(windows)} == {w.index for w in windows}
