"""Throughput of the NumPy reference (lightfall/reference.py): body-steps/s of
:meth:`NumpyStepper.step` on the host, the CPU baseline the Warp kernel is compared against.

The population is the one of :mod:`benchmarks.advance` (mixed regimes, released high enough
not to land while timed), so the figures line up with ``advance.<n>``. Each figure is the
median over ``repeat`` timings of ``frames`` frames after ``warmup_frames`` frames that let
every body reach its steady state (segments spliced at their natural rate).
"""

from __future__ import annotations

import time

import numpy as np


def population_inputs(n: int, database, seed: int = 1) -> dict:
    """The keyword arguments of :func:`benchmarks.advance.population` (same bodies)."""
    from benchmarks.advance import population_arrays

    return dict(population_arrays(n, seed), database=database, seed=seed)


def _default_frames(n: int) -> int:
    return int(max(3, min(20, 2_000_000 // max(n, 1))))


def run(n_values=(1e3, 1e4, 1e5, 1e6), repeat: int = 3, frames: int | None = None, substeps: int = 1,
        warmup_frames: int = 10, fps: float = 60.0, database=None) -> list[dict]:
    from lightfall.reference import NumpyStepper

    if database is None:
        from lightfall.database import load_database

        database = load_database()
    results = []
    for n in n_values:
        n = int(n)
        f = frames or _default_frames(n)
        stepper = NumpyStepper(population_inputs(n, database), fps=fps, substeps=substeps)
        stepper.run(warmup_frames)
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            stepper.run(f)
            times.append(time.perf_counter() - t0)
        rates = sorted(n * f * substeps / t for t in times)
        med = rates[len(rates) // 2]
        results.append({"name": f"numpy_step.{n}", "metric": "body_steps_per_s", "value": med, "min": rates[0],
                        "median": med, "max": rates[-1], "n": n, "substeps": substeps, "frames": f, "baseline": True})
        del stepper
    return results


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=float, nargs="+", default=[1e3, 1e4, 1e5, 1e6])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--frames", type=int, default=None)
    args = ap.parse_args()
    for r in run(n_values=args.n, repeat=args.repeat, frames=args.frames):
        print(f"{r['name']}.{r['metric']} {r['value']:.4g}", flush=True)
