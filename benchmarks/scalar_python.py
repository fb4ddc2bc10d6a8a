"""Baseline: the per-body scalar approach the paper measured (one body at a time; its figure:
under 3 ms per frame per body on a 3.2 GHz i7), as a Python loop over bodies, each body
advanced on its own by the NumPy reference step (arrays of one element, so the cost is the
scalar Python path, not vectorisation). Small N only."""

from __future__ import annotations

import time

import numpy as np

PAPER_MS_PER_BODY_FRAME = 3.0


def run(n_values=(100,), frames: int = 10, repeat: int = 3, database=None) -> list[dict]:
    from benchmarks.advance import population_arrays
    from lightfall.reference import NumpyStepper
    from lightfall.database import load_database
    from lightfall.primitives import MotionParams

    database = database or load_database()
    results = []
    for n in n_values:
        n = int(n)
        arrays = population_arrays(n)
        steppers = []
        for i in range(n):
            one = {k: v[i:i + 1] for k, v in arrays.items()}
            one.update(database=database, params=MotionParams(), seed=1, body_id=np.array([i]))
            steppers.append(NumpyStepper(one, fps=60.0))
        for s in steppers:
            s.step()
        rates = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            for _ in range(frames):
                for s in steppers:
                    s.step()
            rates.append(n * frames / (time.perf_counter() - t0))
        rates.sort()
        med = rates[len(rates) // 2]
        results.append({"name": f"scalar_python.{n}", "metric": "body_steps_per_s", "value": med, "min": rates[0],
                        "median": med, "max": rates[-1], "n": n, "baseline": True,
                        "note": f"{1e3 / med:.3g} ms per body-frame; paper: < {PAPER_MS_PER_BODY_FRAME:g} ms "
                                f"({1e3 / PAPER_MS_PER_BODY_FRAME:.3g} body-frames/s) on a 3.2 GHz i7"})
    return results
