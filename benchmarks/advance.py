"""Throughput of the advance kernel (lightfall.kernels.motion.advance_kernel): body-steps/s.

A synthetic population of mixed regimes (k uniform in 1..6, sizes of leaves, coins and paper)
released high enough not to land while timed. Each figure is the median over ``repeat``
timings of ``frames`` frames after ``warmup_frames`` that compile the kernel and let the bodies
leave their release state: after 30 frames at 60 fps 12 % of the bodies of regimes 2-4 are
still in SD and most of regimes 5-6 still planar (grouped by regime, 82 % of warps then hold
both planar and Eq. 7 bodies); after 300 frames nearly all are in their main regime (8 %; the
steady state of a long shot). The GPU cases warm up 300 frames (a third of a second), the CPU
ones 30 (no warps there); ``graph`` replays each frame as one CUDA graph (GPU only);
``options`` the Simulator's :class:`lightfall.simulation.types.LaunchOptions` (default: the defaults);
``group_bodies=False`` keeps the bodies in their given (mixed) order on a GPU, where they are
grouped by regime by default (names ``*_ungrouped``); ``fps`` other than 60 changes the step,
and so how many bodies splice per step.
"""

from __future__ import annotations

import time

import numpy as np
import warp as wp

#: Bytes the advance kernel's common step (lightfall.kernels.motion.flying_step: no splice,
#: released, not landed, its splice offset turned out) reads and writes per body-step: the
#: tables (database, Markov) stay in the L2 cache. A frame's last substep also writes the
#: outputs. What it reads of the body's constants is one 16 B record (lightfall.kernels.motion.BodyMotion:
#: U, Omega, drift, bank; the amplitude and lean factors, BodyVariety, only at a splice and in
#: wind), read whole; so are the segment (SegmentRecord, 32 B) and the splice record (SpliceRecord, 32 B:
#: the origin and the velocity mismatch; the orientation offset, OffsetRecord, only in the
#: offset's window, about 30 % of the steps); the outline (half size and kind, 9 B) is read only within
#: MotionConstants.reach_bound of the ground (the benchmark's bodies fly far above it).
BYTES_READ = {"flags": 4, "body_motion": 16, "segment_time": 4, "segment": 32, "splice": 32}
BYTES_WRITTEN = {"position": 12, "orientation": 16, "segment_time": 4}
#: The outputs of a frame's last substep (both instantaneous, from the state: nothing more is read).
BYTES_OUTPUT = {"velocity": 12, "angular_velocity": 12}
#: In wind: the step's start position read (the wind's sample point), the drifting origin written
#: (its splice record, read anyway, written back whole; the grid stays in the L2
#: cache), the followed wind read and written (its response lag's state), the lean factors read.
BYTES_WIND = {"position": 12, "splice": 32, "wind_velocity": 24, "body_variety": 16}


def bytes_per_step(substeps: int = 1, wind: bool = False) -> float:
    """DRAM bytes per body-step with ``substeps`` steps per frame (outputs on the last)."""
    return (sum(BYTES_READ.values()) + sum(BYTES_WRITTEN.values()) + sum(BYTES_OUTPUT.values()) / substeps
            + (sum(BYTES_WIND.values()) if wind else 0))


def population_arrays(n: int, seed: int = 1) -> dict:
    """The benchmark's bodies as :func:`lightfall.simulation.simulator.build_model` keyword arguments:
    mixed regimes and sizes, released high enough not to land while timed."""
    rng = np.random.default_rng(seed)
    return dict(speed=rng.uniform(0.15, 1.5, n), chord=rng.uniform(0.01, 0.06, n), regime=rng.integers(1, 7, n),
                release_position=np.column_stack([rng.uniform(-50, 50, n), rng.uniform(-50, 50, n), np.full(n, 1.0e5)]))


def population(n: int, database, device, seed: int = 1, group_bodies: bool | None = None):
    from lightfall.simulation.simulator import build_model

    return build_model(**population_arrays(n, seed), database=database, seed=seed, device=device,
                       group_bodies=group_bodies)


def _time_frames(sim, frames: int) -> float:
    wp.synchronize_device(sim.device)
    t0 = time.perf_counter()
    for _ in range(frames):
        sim.step()
    wp.synchronize_device(sim.device)
    return time.perf_counter() - t0


def run(device="cpu", n_values=(1_000, 10_000, 100_000, 1_000_000), repeat: int = 3, frames: int = 20,
        substeps: int = 1, wind: bool = False, graph: bool = True, database=None, warmup_frames: int = 30,
        fps: float = 60.0, options=None, group_bodies: bool | None = None,
        prefix: str = "advance") -> list[dict]:
    from lightfall.physics.database import load_database
    from lightfall.simulation.simulator import Simulator
    from lightfall.simulation.types import LaunchOptions

    options = LaunchOptions() if options is None else options

    device = wp.get_device(device)
    database = database or load_database()
    results = []
    for n in n_values:
        n = int(n)
        model = population(n, database, device, group_bodies=group_bodies)
        wind_obj = None
        if wind:
            from lightfall.shot.wind import Wind, WindSettings

            wind_obj = Wind(WindSettings(speed=5.0, reference_height=10.0, cells=128, seed=2), device)
        sim = Simulator(model, fps=fps, substeps=substeps, wind=wind_obj, noise_amplitude=0.3 if wind else 0.0,
                        use_graph=graph and device.is_cuda, options=options)
        _time_frames(sim, warmup_frames)
        times = [_time_frames(sim, frames) for _ in range(repeat)]
        rates = sorted(n * frames * substeps / t for t in times)
        ungrouped = group_bodies is False and device.is_cuda
        name = (f"{prefix}{'_wind' if wind else ''}{'_graph' if graph and device.is_cuda else ''}"
                f"{'_ungrouped' if ungrouped else ''}"
                f"{'' if fps == 60.0 else f'_fps{fps:g}'}{'' if substeps == 1 else f'_substeps{substeps}'}.{n}")
        results.append({"name": name, "metric": "body_steps_per_s", "value": rates[len(rates) // 2],
                        "min": rates[0], "median": rates[len(rates) // 2], "max": rates[-1],
                        "n": n, "substeps": substeps, "bytes_per_step": bytes_per_step(substeps, wind),
                        "grouped": model.body_order is not None, "fast_math": options.fast_math,
                        "max_registers": options.max_registers, "block_dim": options.block_dim,
                        "overlap": options.overlap})
        del sim, model
    return results


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--wind", action="store_true")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    for r in run(args.device, wind=args.wind):
        print(f"{r['name']}.{r['metric']} {r['value']:.4g}")
