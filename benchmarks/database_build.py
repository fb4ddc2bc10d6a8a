"""Time to build the default trajectory database from scratch (no cache)."""

from __future__ import annotations

import time


def run(device="cpu", repeat: int = 2) -> list[dict]:
    from lightfall.physics.database import DatabaseParams, build_database

    build_database(DatabaseParams(), device=device)  # compiles the RK4 kernels
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        build_database(DatabaseParams(), device=device)
        times.append(time.perf_counter() - t0)
    times.sort()
    return [{"name": "database_build", "metric": "s", "value": times[len(times) // 2], "min": times[0],
             "median": times[len(times) // 2], "max": times[-1]}]
