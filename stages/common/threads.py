"""Running numpy work on every core: the cores this process may use, and one call per
part in threads (numpy's ufuncs, ``take`` and BLAS release the GIL, so work split into
parts that each stay in cache scales with the cores without numba's import)."""

from __future__ import annotations

import os
from functools import lru_cache


def cores(cap: int = 8) -> int:
    """The cores this process may use (its CPU affinity, read once), at most ``cap``."""
    return max(1, min(cap, _affinity()))


@lru_cache(maxsize=1)
def _affinity() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def in_threads(fn, parts: list) -> None:
    """``fn(part)`` for each part, the first in this thread and each other in a thread of
    its own; waits for all, then re-raises the first exception any of them raised."""
    import threading

    errors = []

    def guarded(part):
        try:
            fn(part)
        except BaseException as e:  # re-raised in the caller's thread
            errors.append(e)

    threads = [threading.Thread(target=guarded, args=(p,), daemon=True) for p in parts[1:]]
    for t in threads:
        t.start()
    if parts:
        guarded(parts[0])
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def ranges(n: int, min_size: int = 1, cap: int = 8) -> list[tuple[int, int]]:
    """``[0, n)`` cut into one contiguous ``(start, stop)`` per core, each at least
    ``min_size`` long (fewer parts when ``n`` is small; one, possibly empty, at least).

    >>> ranges(10, 4, cap=2)
    [(0, 5), (5, 10)]
    >>> ranges(5, 4, cap=2)
    [(0, 5)]
    """
    parts = max(1, min(cores(cap), n // max(1, min_size)))
    cuts = [n * p // parts for p in range(parts + 1)]
    return list(zip(cuts[:-1], cuts[1:]))


def split_among_cores(items: list, cap: int = 8) -> list[list]:
    """``items`` dealt round-robin into one list per core (fewer when there are fewer items)."""
    n = min(len(items), cores(cap))
    return [items[t::n] for t in range(n)]


class Scratch:
    """Work arrays reused by one thread from call to call: :meth:`get` returns an
    uninitialised array of the shape asked, a view of a buffer kept by name that grows when
    too small. A fresh batch-sized array costs its page faults on first touch (the kernel
    zeroes each page), several times the arithmetic of a light kernel. Not thread-safe:
    one per thread (``threading.local``)."""

    def __init__(self):
        self._buffers: dict = {}

    def get(self, name: str, shape: tuple, dtype):
        import numpy as np

        dtype = np.dtype(dtype)
        size = int(np.prod(shape, dtype=np.int64))
        buf = self._buffers.get(name)
        if buf is None or buf.dtype != dtype or buf.size < size:
            buf = self._buffers[name] = np.empty(max(size, 1), dtype)
        return buf[:size].reshape(shape)


def work_array(scratch: Scratch | None, name: str, shape: tuple, dtype):
    """``scratch.get(name, shape, dtype)``, or a new uninitialised array without a scratch."""
    if scratch is None:
        import numpy as np

        return np.empty(shape, dtype)
    return scratch.get(name, shape, dtype)
