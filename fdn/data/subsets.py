"""Evenly spaced subsets: how every "at most N" option of fdn picks its items.

``fdn eval --max-frames``, the pictures of an evaluation, held-out validation
(``train.val_frames``), data.max_snippets and the benchmarks' fixed batches all take
``k`` of ``n`` items at the rounded positions of ``linspace(0, n - 1, k)``: the first
and the last item always, the rest evenly between, the same indices on every machine.
"""

from __future__ import annotations

from typing import Sequence, TypeVar

import numpy as np

__all__ = ["evenly_spaced", "evenly_spaced_items"]

T = TypeVar("T")


def evenly_spaced(n: int, k: int) -> list[int]:
    """``k`` evenly spaced indices of range(n) (all of them when k <= 0 or k >= n)."""
    if k <= 0 or k >= n:
        return list(range(n))
    return [int(i) for i in np.linspace(0, n - 1, k).round()]


def evenly_spaced_items(items: Sequence[T], k: int) -> list[T]:
    """At most ``k`` of ``items`` (0 = all), at :func:`evenly_spaced` positions."""
    return [items[i] for i in evenly_spaced(len(items), k)]
