"""Host threads for the set-up's independent blocks of array work (numpy releases the GIL in its
array loops and FFTs): how many cores this process may use, and one way to run the blocks."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor


def available_cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


#: Most threads the set-up gives one pool of blocks (the bodies' numbers, the wind's slices):
#: its blocks hold the GIL between numpy's loops, so that more threads contend for it (and with
#: the wind's pool beside them) instead of computing. On a 16-core GPU host at 10^6 bodies the
#: set-up took 0.86-0.88 s with a thread a core, 0.74-0.76 s with 4 (and 4 for the wind), 1.1 s
#: with 2 and 1.45 s with one (docs/performance.md, Set-up).
SETUP_THREADS = 4


def setup_workers(jobs: int) -> int:
    """Threads for ``jobs`` independent blocks of the set-up: one a core this process may use, at
    most :data:`SETUP_THREADS` and ``jobs``."""
    return max(1, min(available_cores(), SETUP_THREADS, jobs))


def run_all(fn, args: list, workers: int, name: str) -> None:
    """``fn(*a)`` for each ``a`` of ``args``, on ``workers`` threads (in order on this one when
    ``workers`` <= 1); the first error or signal cancels the calls not begun and is raised."""
    if workers <= 1:
        for a in args:
            fn(*a)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix=name) as pool:
        futures = [pool.submit(fn, *a) for a in args]
        try:
            for f in futures:
                f.result()
        except BaseException:
            for f in futures:
                f.cancel()
            raise


#: Fewest cores on which :func:`run_beside` runs its two calls at once: the foreground's own
#: blocks already take every core, so on fewer (or on a loaded machine, where a thread that
#: holds the GIL is preempted and stalls the other) they run in turn.
BESIDE_MIN_CORES = 4


def run_beside(background, foreground):
    """``background()`` on a thread of its own while ``foreground()`` runs on this one (in turn,
    background first, on fewer than :data:`BESIDE_MIN_CORES` cores); returns (background's
    result, foreground's). An error of either is raised: once both have ended when they run at
    once, at once when in turn."""
    if available_cores() < BESIDE_MIN_CORES:
        return background(), foreground()
    with ThreadPoolExecutor(1, thread_name_prefix="lightfall-beside") as pool:
        future = pool.submit(background)
        value = foreground()
        return future.result(), value
