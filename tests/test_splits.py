"""The [4::8] split of the PSNR protocol on naturally sorted names."""

import random

import pytest

from glob3r_ns.evaluation.splits import natural_key, sort_names, split_train_test


def test_split_indices_zero_padded():
    names = [f"frame_{i:05d}.jpg" for i in range(1, 41)]
    random.Random(0).shuffle(names)
    split = split_train_test(names)
    expected_test = [f"frame_{i:05d}.jpg" for i in range(1, 41)][4::8]
    assert split.test == expected_test
    assert len(split.train) == 40 - len(expected_test)
    assert set(split.train) | set(split.test) == set(names)
    assert not set(split.train) & set(split.test)


def test_split_not_zero_padded_follows_numbers():
    # plain string sorting would put img10 before img2; the protocol's order is numeric
    names = [f"img{i}.png" for i in range(30)]
    random.Random(1).shuffle(names)
    split = split_train_test(names)
    assert split.test == ["img4.png", "img12.png", "img20.png", "img28.png"]
    assert split.train[:5] == ["img0.png", "img1.png", "img2.png", "img3.png", "img5.png"]


def test_natural_sort_matches_string_sort_for_padded_names():
    names = [f"{i:06d}.png" for i in range(0, 300, 7)]
    assert sort_names(reversed(names)) == sorted(names)
    assert natural_key("a2.png") < natural_key("a10.png")
    assert sort_names(["b1", "a10", "a9"]) == ["a9", "a10", "b1"]


def test_small_sets_and_duplicates():
    assert split_train_test([f"{i}.png" for i in range(4)]).test == []
    assert split_train_test([f"{i}.png" for i in range(5)]).test == ["4.png"]
    with pytest.raises(ValueError, match="unique"):
        split_train_test(["a.png", "a.png"])
