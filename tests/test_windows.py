"""Window plans and the coverage keyframe rule."""

from __future__ import annotations

import numpy as np
import pytest

from glob3r_ns.windows import plan_windows, pseudo_order, select_keyframes


def _covered(plan, n):
    return sorted({f for w in plan.windows for f in w.frames}) == list(range(n))


@pytest.mark.parametrize("n", [1, 5, 20, 21, 25, 37, 100])
def test_sequential_windows_cover_and_overlap(n):
    plan = plan_windows(n, ordered=True, size=20)
    assert plan.mode == "sequential" and plan.stride == 10
    assert _covered(plan, n)
    for k, w in enumerate(plan.windows):
        assert w.index == k
        assert len(w.frames) == min(20, n)
        assert list(w.frames) == list(range(w.frames[0], w.frames[0] + len(w.frames)))
    for a, b in zip(plan.windows[:-1], plan.windows[1:]):
        assert len(set(a.frames) & set(b.frames)) >= 10  # stride 10: at least size - stride shared
    assert plan.windows[-1].frames[-1] == n - 1


def test_sequential_exact_starts_and_custom_stride():
    plan = plan_windows(25, ordered=True, size=10, stride=5)
    assert [w.frames[0] for w in plan.windows] == [0, 5, 10, 15]
    plan = plan_windows(26, ordered=True, size=10, stride=5)
    assert [w.frames[0] for w in plan.windows] == [0, 5, 10, 15, 16]  # tail window ends on frame 25


def test_auto_mode():
    assert plan_windows(40, ordered=False).mode == "exhaustive"
    ex = plan_windows(40, ordered=False)
    assert len(ex.windows) == 1 and ex.windows[0].frames == tuple(range(40))
    assert plan_windows(40, ordered=True).mode == "sequential"
    big = plan_windows(200, ordered=False, max_exhaustive=80)
    assert big.mode == "sequential" and _covered(big, 200)
    assert plan_windows(10, ordered=True, mode="exhaustive").mode == "exhaustive"


def test_invalid_arguments():
    with pytest.raises(ValueError):
        plan_windows(10, True, mode="bogus")
    with pytest.raises(ValueError):
        plan_windows(10, True, size=10, stride=11)
    with pytest.raises(ValueError):
        plan_windows(0, True)


def test_pseudo_order_follows_similarity():
    # points on a line, shuffled: the greedy chain from image 0 (at one end) walks along the line
    rng = np.random.default_rng(0)
    pos = rng.permutation(12)
    pos[np.argmin(pos)], pos[0] = pos[0], pos[np.argmin(pos)]  # image 0 at the start of the line
    ang = pos * 0.1
    desc = np.stack([np.cos(ang), np.sin(ang)], 1)
    order = pseudo_order(desc)
    assert sorted(order) == list(range(12))
    assert list(pos[order]) == list(range(12))
    plan = plan_windows(12, ordered=False, mode="sequential", size=4, descriptors=desc)
    assert plan.windows[0].frames == tuple(order[:4])


def _fake_coverage(seen_by):
    """coverage(f, keys) = max over keyframes of a fixed table seen_by[f][k]."""

    def cov(f, keys):
        return max((seen_by.get(f, {}).get(k, 0.0) for k in keys), default=0.0)

    return cov


def test_keyframe_rule():
    # frames 0..5: 1, 2 well covered by 0; 3 poorly (becomes key); 4, 5 covered by 3
    table = {1: {0: 0.9}, 2: {0: 0.5}, 3: {0: 0.1}, 4: {3: 0.6}, 5: {3: 0.3, 0: 0.05}}
    keys = select_keyframes(range(6), _fake_coverage(table), threshold=0.2)
    assert keys == (0, 3)
    # a higher threshold makes frame 5 (0.3) a keyframe too
    assert select_keyframes(range(6), _fake_coverage(table), threshold=0.4) == (0, 3, 5)


def test_keyframe_rule_reuses_previous_and_fills_overlap():
    table = {f: {10: 0.9} for f in range(10, 20)}
    # previous keyframe 10 is in the window: no "first frame" keyframe needed beyond it
    assert select_keyframes(range(10, 20), _fake_coverage(table), previous_keyframes=(0, 10)) == (10,)
    # with overlap frames 15..19 and no keyframe there, the least covered overlap frame is added
    table[17] = {10: 0.4}
    keys = select_keyframes(
        range(10, 20), _fake_coverage(table), previous_keyframes=(10,), overlap_frames=range(15, 20)
    )
    assert keys == (10, 17)
    # first frame becomes the keyframe when no previous keyframe lies in the window
    assert select_keyframes(range(3, 6), lambda f, k: 1.0, previous_keyframes=(0,)) == (3,)
