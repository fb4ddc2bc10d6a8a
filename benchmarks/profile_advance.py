"""The advance kernel under a profiler: ``python -m benchmarks.profile_advance N`` builds the
bench population of N bodies, warms it up (``--warmup`` frames, 300) and advances ``--frames``
more frames without a CUDA graph, so that a profiler (``ncu -k regex:advance --launch-skip
...``) sees each launch of ``advance_bodies`` by name. ``--mixed`` keeps the bodies ungrouped;
``--precise`` and ``--max-registers`` pick the kernel variant
(:class:`lightfall.simulation.types.LaunchOptions`). Prints the share of bodies that spliced per step and
of warps (32 consecutive slots) that hold both planar and Eq. 7 bodies."""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile_advance")
    ap.add_argument("n", type=int)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=300, help="frames before the profiled ones (as the GPU benchmarks)")
    ap.add_argument("--mixed", action="store_true", help="keep the bodies in their mixed order (not grouped)")
    ap.add_argument("--precise", action="store_true", help="IEEE float32 arithmetic (no CUDA fast math)")
    ap.add_argument("--max-registers", type=int, default=0, help="register cap per thread (0: none)")
    ap.add_argument("--split", default=None, help="LaunchOptions.split (default: the device's)")
    ap.add_argument("--device", default="cuda:0")
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    from benchmarks.advance import population
    from lightfall.physics.database import load_database
    from lightfall.simulation.simulator import Simulator
    from lightfall.simulation.types import LaunchOptions

    device = wp.get_device(args.device)
    sim = Simulator(population(args.n, load_database(), device, group_bodies=not args.mixed), fps=60.0, use_graph=False,
                    options=LaunchOptions(fast_math=not args.precise, max_registers=args.max_registers,
                                          split=args.split))
    sim.run(args.warmup)
    before = sim.state.values("segment_count").astype(np.int64)
    sim.run(args.frames)
    spliced = (sim.state.values("segment_count") - before) / args.frames
    # warps of 32 consecutive slots that hold both planar (PT, TC, PF) and Eq. 7 (SD, TH, PS)
    # bodies: those run both branches of the still-air path
    state = sim.state.markov_state()
    m = len(state) // 32 * 32
    planar = ((state >= 2) & (state <= 4))[:m].reshape(-1, 32)
    mixed_warps = (planar.any(axis=1) & ~planar.all(axis=1)).mean()
    print(f"profile_advance: {args.n} bodies, {'mixed' if args.mixed else 'grouped'}: {spliced.mean():.4f} splices per body-step, "
          f"{(spliced > 0).mean():.4f} of bodies spliced at least once in {args.frames} frames, "
          f"{mixed_warps:.4f} of warps hold planar and Eq. 7 bodies")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
