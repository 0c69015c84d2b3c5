"""Independent pieces of one stage on the CPUs OpenCV is allowed (`cv2.getNumThreads()`):
the heavy work in them (OpenCV, numpy's matrix products, Open3D's ray casts) releases
Python's lock, so threads share the cores. A batch worker that holds OpenCV to one
thread runs them one after the other."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable

import cv2


def threads() -> int:
    """The CPUs a stage may use: OpenCV's thread count, at least one."""
    return max(1, cv2.getNumThreads())


def in_groups(items: list) -> list[list]:
    """`items` in consecutive groups of `threads()`: work on a group at a time keeps only
    that many results in memory."""
    size = threads()
    return [items[i:i + size] for i in range(0, len(items), size)]


def in_parallel(work: Callable, items: Iterable) -> list:
    """[work(item) for item in items], in threads when more than one CPU is allowed."""
    items = list(items)
    count = min(threads(), len(items))
    if count <= 1:
        return [work(item) for item in items]
    with ThreadPoolExecutor(count) as pool:
        return list(pool.map(work, items))
