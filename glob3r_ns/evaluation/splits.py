"""Train / test split of the ACE0 / Tanks-and-Temples PSNR protocol.

Images are sorted by name, the test set is every 8th image starting at index 4 (``[4::8]``)
and the rest is the training set. Names are sorted *naturally* (digit runs compare as
numbers), so ``frame_2.jpg`` comes before ``frame_10.jpg``; for zero-padded names (the ACE0 and
``ns-process-data`` layouts) this is the same order as plain string sorting.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass

__all__ = ["Split", "natural_key", "sort_names", "split_train_test"]

_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> tuple:
    """Sort key that compares digit runs numerically: ``a2 < a10``; ties broken by the raw name."""
    parts = _DIGITS.split(name)
    key = tuple((0, int(p), "") if p.isdigit() else (1, 0, p.lower()) for p in parts if p != "")
    return key + ((2, 0, name),)


def sort_names(names: Iterable[str]) -> list[str]:
    """Names in natural order (see module docstring)."""
    return sorted(names, key=natural_key)


@dataclass(frozen=True)
class Split:
    """Names of the training and test images, each in natural order."""

    train: list[str]
    test: list[str]


def split_train_test(names: Iterable[str], test_start: int = 4, test_every: int = 8) -> Split:
    """Sort ``names`` naturally; test = ``sorted[test_start::test_every]``, train = the rest.

    Raises ValueError for duplicate names (the split would be ambiguous).
    """
    ordered = sort_names(names)
    if len(set(ordered)) != len(ordered):
        raise ValueError("image names must be unique to split them; found duplicates")
    test_idx = set(range(test_start, len(ordered), test_every))
    test = [n for k, n in enumerate(ordered) if k in test_idx]
    train = [n for k, n in enumerate(ordered) if k not in test_idx]
    return Split(train=train, test=test)
