"""Independent pieces of one stage on the CPUs OpenCV is allowed (`cv2.getNumThreads()`):
the heavy work in them (OpenCV, numpy's matrix products, Open3D's ray casts) releases
Python's lock, so threads share the cores. A batch worker that holds OpenCV to one
thread runs them one after the other."""
from __future__ import annotations

import ctypes
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable

import cv2

M_ARENA_MAX = -8  # glibc's mallopt parameter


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


def one_heap() -> None:
    """Have every thread allocate from glibc's main heap (mallopt M_ARENA_MAX = 1): a
    thread's own arena keeps what it freed, so a stage's peak memory adds up over its
    threads. Measured, `reconstruct` of 33 views of 1024²: peak 0.77 -> 0.69 GiB, no
    slower. Where the C library is not glibc, nothing changes."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(M_ARENA_MAX, 1)
    except (OSError, AttributeError):
        pass
