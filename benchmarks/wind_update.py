"""Per-frame cost of the wind update: rewriting the shared grid, one thread per node,
16 B-spline taps in each of two time slices (:meth:`lightfall.shot.wind.Wind.update`, one launch;
:meth:`~lightfall.shot.wind.Wind.advance`, two launches with the clock kept on the device).

The paper's figure to compare with (Xie & Miyata 2013, Sect. 6.1): "the consumed time per
timestep: a 2D grid, 100 x 100, required 8 ms; a 3D grid, 100 x 100 x 100, required 1,363 ms"
on a 2013 CPU. Our target on one H100: <= 0.05 ms per frame for 256^2.

Each size is timed twice per device:

- ``wind_update.<n>``: ``Wind.update(t)`` (one launch) then ``wp.synchronize_device``, per frame
  (Python launch overhead and the synchronisation included: an upper bound of a frame's cost);
- ``wind_update_graph.<n>`` (CUDA only): the frame's two launches (``Wind.advance(dt)``, the
  device clock) captured once in a CUDA graph, then ``wp.capture_launch`` + ``wp.synchronize_device``
  per frame.

Values are milliseconds per frame: ``value`` is the median, with ``min``, ``median`` and ``max``.
Run ``python benchmarks/wind_update.py [--device cuda:0] [--sizes 128 256 512] [--repeat 200]``.
"""

from __future__ import annotations

import argparse
import statistics
import time


def _stats(name: str, samples_ms: list[float]) -> dict:
    med = statistics.median(samples_ms)
    return {"name": name, "metric": "ms_per_frame", "value": med, "min": min(samples_ms), "median": med,
            "max": max(samples_ms)}


def run(device, sizes=(128, 256, 512), repeat: int = 100, warmup: int = 5) -> list[dict]:
    """Time the wind update on ``device`` for square grids of ``sizes`` nodes per side;
    ``repeat`` timed frames each (after ``warmup``). Returns one dict per size and mode."""
    import warp as wp

    from lightfall.shot.wind import Wind, WindSettings

    wp.init()
    device = wp.get_device(device)
    dt = 1.0 / 24.0
    results = []
    for n in sizes:
        wind = Wind(WindSettings(speed=3.0, reference_height=2.0, direction=30.0, cells=int(n)), device)
        for k in range(warmup):
            wind.update(k * dt)
        wp.synchronize_device(device)
        samples = []
        for k in range(repeat):
            t0 = time.perf_counter()
            wind.update((warmup + k) * dt)
            wp.synchronize_device(device)
            samples.append((time.perf_counter() - t0) * 1e3)
        results.append(_stats(f"wind_update.{n}", samples))
        if device.is_cuda:
            with wp.ScopedCapture(device=device) as capture:
                wind.advance(dt)
            graph = capture.graph
            for _ in range(warmup):
                wp.capture_launch(graph)
            wp.synchronize_device(device)
            samples = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                wp.capture_launch(graph)
                wp.synchronize_device(device)
                samples.append((time.perf_counter() - t0) * 1e3)
            results.append(_stats(f"wind_update_graph.{n}", samples))
        del wind
    return results


def main(argv=None) -> int:
    import warp as wp

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default=None, help="Warp device (default: Warp's preferred device)")
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 512])
    p.add_argument("--repeat", type=int, default=100)
    args = p.parse_args(argv)
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = args.device or str(wp.get_preferred_device())
    for r in run(device, sizes=tuple(args.sizes), repeat=args.repeat):
        print(f"{r['name']}.{r['metric']} {r['value']:.6g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
