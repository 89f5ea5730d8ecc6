"""Bounded memory: spilled images and features equal the in-memory ones, with few held."""

from __future__ import annotations

import numpy as np
import pytest

from glob3r_ns.frontends.classical import ClassicalFrontend, ClassicalFrontendConfig
from glob3r_ns.image_io import load_image_set
from glob3r_ns.spill import SpilledImages, SpillStore
from glob3r_ns.synthetic import SyntheticConfig, render_scene, write_scene
from glob3r_ns.types import Window


def test_spill_store_keeps_few_in_memory_and_returns_what_was_stored():
    rng = np.random.default_rng(0)
    records = {k: {"a": rng.normal(size=(7, 3)), "b": rng.integers(0, 9, 5)} for k in range(6)}
    store = SpillStore(2)
    for k, r in records.items():
        store.put(k, r)
        assert len(store._memory) <= 2
    assert len(store) == 6 and 3 in store and 6 not in store
    for k in (0, 5, 1, 0):
        got = store.get(k)
        np.testing.assert_array_equal(got["a"], records[k]["a"])
        np.testing.assert_array_equal(got["b"], records[k]["b"])
        assert len(store._memory) <= 2
    assert store.reads >= 2  # 0 and 1 came back from disk
    with pytest.raises(KeyError):
        store.get(6)
    with pytest.raises(ValueError):
        SpillStore(0)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("spill")
    write_scene(render_scene(SyntheticConfig(num_images=6, width=160, height=120, seed=2)), out)
    return out / "images"


def test_spilled_image_set_equals_the_in_memory_one(folder):
    full = load_image_set(folder, None, True)
    spilled = load_image_set(folder, None, True, max_resident=2)
    assert isinstance(spilled.images, SpilledImages) and not isinstance(full.images, SpilledImages)
    assert len(spilled.images) == len(full.images) == 6
    for i in (0, 5, 2, 0, 4):
        np.testing.assert_array_equal(spilled.images[i], full.images[i])
        assert not spilled.images[i].flags.writeable
        assert spilled.size(i) == full.size(i)
    assert len(spilled.images._store._memory) <= 2
    np.testing.assert_array_equal(spilled.original_sizes, full.original_sizes)
    assert spilled.images[-1].shape == full.images[-1].shape
    assert len(spilled.images[1:3]) == 2


def test_frontend_with_spilled_features_predicts_the_same(folder):
    images = load_image_set(folder, None, True)
    window = Window(0, tuple(range(len(images))))
    ref = ClassicalFrontend(ClassicalFrontendConfig(max_resident_features=None)).predict(images, window)
    small = ClassicalFrontend(ClassicalFrontendConfig(max_resident_features=2))
    got = small.predict(images, window)
    assert small._features.reads > 0  # features did come back from disk
    assert got.keyframes == ref.keyframes
    assert [(m.i, m.j) for m in got.matches] == [(m.i, m.j) for m in ref.matches]
    assert len(ref.matches) >= 3
    for a, b in zip(got.matches, ref.matches, strict=True):
        np.testing.assert_array_equal(a.kp_i, b.kp_i)
        np.testing.assert_array_equal(a.uv_j, b.uv_j)
        np.testing.assert_allclose(a.R_ji, b.R_ji, atol=1e-12)


def test_local_executor_keeps_features_spilled_and_retrieval_reads_them_per_image(folder):
    # with the local executor a shared handle is the value itself: none may be kept, or the spill
    # limit frees nothing (800 frames held ~2.5 GB of features before a window ran)
    from glob3r_ns.executor import LocalExecutor
    from glob3r_ns.pipeline import _local_descriptors
    from glob3r_ns.retrieval import RetrievalConfig, global_descriptors

    images = load_image_set(folder, None, True)
    window = Window(0, tuple(range(len(images))))
    ref = ClassicalFrontend(ClassicalFrontendConfig(max_resident_features=None)).predict(images, window)
    small = ClassicalFrontend(ClassicalFrontendConfig(max_resident_features=2), LocalExecutor())
    descriptors = _local_descriptors(small, images)
    assert len(small._features._memory) <= 2 and not small._shared_features and not small._shared_images
    in_memory = [ClassicalFrontend().features(images, i).desc.numpy() for i in range(len(images))]
    assert len(descriptors) == len(in_memory)
    for a, b in zip(descriptors, in_memory, strict=True):
        np.testing.assert_array_equal(a, b)
    cfg = RetrievalConfig(train_descriptors=500)
    np.testing.assert_array_equal(global_descriptors(descriptors, cfg), global_descriptors(in_memory, cfg))
    got = small.predict(images, window)
    assert len(small._features._memory) <= 2 and not small._shared_features
    assert [(m.i, m.j) for m in got.matches] == [(m.i, m.j) for m in ref.matches]
    for a, b in zip(got.matches, ref.matches, strict=True):
        np.testing.assert_array_equal(a.uv_j, b.uv_j)
