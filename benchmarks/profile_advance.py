"""The advance kernel under a profiler: ``python -m benchmarks.profile_advance N`` builds the
bench population of N bodies, warms it up (``--warmup`` frames, 300) and advances ``--frames``
more frames without a CUDA graph, so that a profiler (``ncu -k regex:advance --launch-skip
...``) sees each launch of ``advance_bodies`` by name. ``--mixed`` keeps the bodies ungrouped;
``--precise`` and ``--max-registers`` pick the kernel variant
(:class:`lightfall.simulation.types.LaunchOptions`). Prints the share of bodies that spliced per step and
of warps (32 consecutive slots) that hold both planar and Eq. 7 bodies.

``--terrain T`` profiles the shot instead: benchmarks/shot.py's window (its bodies released 0.5
to 6 m above a height-field terrain of about T triangles, 24 fps; ``--volume`` adds its wind
volume, ``--terrain 0 --volume`` the volume alone), after ``--warmup`` frames (2 there).
``--timing`` also prints each kernel's GPU time over the profiled frames and their wall time
(``wp.timing_begin``: CUDA activity timing, no profiler needed): where a step's time goes.
``--outline-points off`` is a diagnostic: a settle's rest pose is pushed out by its reference
point only, not by each outline point (lightfall.kernels.landing.push_out_from; OUTLINE_SAMPLES
set to 0 before the kernels build): what those twelve queries a settle cost the launches that
make them. Its poses are not the product's."""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.profile_advance")
    ap.add_argument("n", type=int)
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=300, help="frames before the profiled ones (as the GPU benchmarks)")
    ap.add_argument("--mixed", action="store_true", help="keep the bodies in their mixed order (not grouped)")
    ap.add_argument("--precise", action="store_true", help="IEEE float32 arithmetic (no CUDA fast math)")
    ap.add_argument("--max-registers", type=int, default=None,
                    help="register cap per thread (0: none; default: each kernel's, LaunchOptions.max_registers None)")
    ap.add_argument("--rest-max-registers", type=int, default=None,
                    help="register cap of the later launches (LaunchOptions.rest_max_registers; default: the first's)")
    ap.add_argument("--near-max-registers", type=int, default=None,
                    help="register cap of a shot's launch of the steps near a mesh (LaunchOptions.near_max_registers; "
                         "default: NEAR_REGISTER_CAP, or the later launches' where their caps are given)")
    ap.add_argument("--lineinfo", action="store_true",
                    help="build the kernels with line information (wp.config.lineinfo): a profiler's stalls by "
                         "source line")
    ap.add_argument("--split", default=None, help="LaunchOptions.split (default: the device's)")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--terrain", type=int, default=None, help="the shot's window over a terrain of this many triangles")
    ap.add_argument("--volume", action="store_true", help="the shot's window in its wind volume")
    ap.add_argument("--timing", action="store_true", help="each kernel's GPU time over the profiled frames")
    ap.add_argument("--sort-near", choices=("on", "off"), default=None,
                    help="sort the steps near a mesh by place (LaunchOptions.sort_near; default: on a GPU)")
    ap.add_argument("--overlap", type=int, default=1,
                    help="body ranges whose splices run beside the range before's step (LaunchOptions.overlap)")
    ap.add_argument("--bvh", default=None, help="the terrain's BVH, CONSTRUCTOR[:LEAF] (benchmarks.shot --bvh)")
    ap.add_argument("--triangle-grid", choices=("on", "off"), default="on",
                    help="on (the default, as users get it): the terrain's nearest surface from its triangles by cell "
                         "(ColliderSet.use_triangle_grids, the kernels built with landing.TRIANGLE_GRIDS); off: its BVH's")
    ap.add_argument("--outline-points", choices=("on", "off"), default="on",
                    help="off: a settle's rest pose pushed out by its reference point only (a diagnostic)")
    args = ap.parse_args(argv)
    if args.outline_points == "off":
        import lightfall.kernels.landing as landing

        landing.OUTLINE_SAMPLES = wp.constant(0)  # read by push_out when its module is built
    wp.config.log_level = wp.LOG_WARNING
    if args.lineinfo:
        wp.config.lineinfo = True
    from benchmarks.advance import population
    from lightfall.kernels.flags import BodyFlags
    from lightfall.physics.database import load_database
    from lightfall.simulation.simulator import Simulator
    from lightfall.simulation.types import LaunchOptions

    device = wp.get_device(args.device)
    options = LaunchOptions(fast_math=not args.precise, max_registers=args.max_registers, split=args.split,
                            rest_max_registers=args.rest_max_registers, near_max_registers=args.near_max_registers,
                            overlap=args.overlap,
                            sort_near=None if args.sort_near is None else args.sort_near == "on")
    if args.terrain is not None or args.volume:
        from benchmarks.shot import bvh_options, make_simulator, terrain, triangle_grids, wind_volume
        from lightfall.shot.colliders import ColliderSet

        colliders = None
        if args.terrain:
            colliders = ColliderSet(floor=-2.0, **triangle_grids(args.triangle_grid), **bvh_options(args.bvh))
            colliders.add(*terrain(args.terrain), device=device, terrain=True)
        sim = make_simulator(args.n, load_database(), device, colliders=colliders,
                             volume=wind_volume(device) if args.volume else None, options=options)
        sim.use_graph = False
        warmup = 2 if args.warmup == 300 else args.warmup
    else:
        sim = Simulator(population(args.n, load_database(), device, group_bodies=not args.mixed), fps=60.0,
                        use_graph=False, options=options)
        warmup = args.warmup
    sim.run(warmup)
    before = sim.state.values("segment_count").astype(np.int64)
    if args.timing:
        wp.synchronize_device(device)
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        t0 = time.perf_counter()
    sim.run(args.frames)
    if args.timing:
        wp.synchronize_device(device)
        wall = time.perf_counter() - t0
        kernels = {}
        for r in wp.timing_end():
            n, total = kernels.get(r.name, (0, 0.0))
            kernels[r.name] = (n + 1, total + r.elapsed)
        for name, (n, total) in sorted(kernels.items(), key=lambda kv: -kv[1][1]):
            print(f"profile_advance timing: {name}: {n} launches, {total / args.frames:.4f} ms a frame")
        print(f"profile_advance timing: wall {1e3 * wall / args.frames:.4f} ms a frame, kernels "
              f"{sum(t for _, t in kernels.values()) / args.frames:.4f} ms a frame")
    spliced = (sim.state.values("segment_count") - before) / args.frames
    if args.timing and sim._queues:
        # what each queued launch takes a step: its two counts (lightfall.kernels.motion.enqueue:
        # the steps near a mesh or settling, the rest), frame by frame over as many more frames
        counts, ahead, written, spans, resting = [], [], [], [], []
        for _ in range(args.frames):
            before = sim.state.position.numpy().copy()  # (on the CPU numpy() is a view)
            flags_before = sim.state.flags.numpy().copy()
            sim.run(1)
            # the settles that came to rest in the step (their rest push-out's last queries)
            rests = ((flags_before & BodyFlags.SETTLING) != 0) & ((sim.state.flags.numpy() & BodyFlags.LANDED) != 0)
            counts.append([queued.numpy().reshape(-1, 2).sum(axis=0) for _, queued in sim._queues])
            if sim._ahead is not None:  # the split "ahead": the splices queued for the next step's start
                ahead.append(sim._ahead[2][False][1].numpy().sum())  # (planar and rose)
            # the steps near a mesh the near launch wrote (-1 - i in their places at a CPU range's end)
            queue, queued = (x.numpy() for x in sim._queues[sim._queue_takes[-1][0]])
            written.append(sum(int((queue[b - queued[2 * k + 1]:b] < 0).sum()) for k, (_, b) in enumerate(sim._ranges)))
            # how far apart (m, horizontally, at the frame's start: the shot benchmark's one step)
            # the 32 bodies a warp of the near launch takes are: apart, each descends the BVH on
            # a path of its own
            for k, (a, b) in enumerate(sim._ranges):
                near = queue[b - queued[2 * k + 1]:b][::-1]  # in the order the near launch takes them
                near = a + np.where(near < 0, -1 - near, near)  # (-1 - i: the near launch wrote body i)
                m = len(near) // 32 * 32
                if m:
                    spans.extend(np.ptp(before[near[:m], :2].reshape(-1, 32, 2), axis=1).max(axis=1).tolist())
                    resting.extend(rests[near[:m]].reshape(-1, 32).any(axis=1).tolist())
        for k, c in enumerate(np.mean(counts, axis=0)):
            print(f"profile_advance timing: queue {k + 1}: {c[0] + c[1]:.0f} bodies a step, {c[1]:.0f} of them near a mesh")
        if any(written):
            print(f"profile_advance timing: near a mesh, written by the near launch: {np.mean(written):.0f} bodies a step")
        if spans:
            print(f"profile_advance timing: near a mesh, a warp's 32 bodies apart by {np.median(spans):.2f} m "
                  f"(median of {len(spans)} warps; the wider of x, y)")
        if resting:
            print(f"profile_advance timing: near a mesh, {np.mean(resting):.3f} of the near launch's warps hold a settle "
                  f"coming to rest")
        if ahead:
            print(f"profile_advance timing: splices ahead: {np.mean(ahead):.0f} bodies a step")
    # warps of 32 consecutive slots that hold both planar (PT, TC, PF) and Eq. 7 (SD, TH, PS)
    # bodies: those run both branches of the still-air path
    state = sim.state.markov_state()
    m = len(state) // 32 * 32
    planar = ((state >= 2) & (state <= 4))[:m].reshape(-1, 32)
    mixed_warps = (planar.any(axis=1) & ~planar.all(axis=1)).mean()
    flags = sim.state.flags.numpy()
    landed, settling = (flags & BodyFlags.LANDED) != 0, (flags & BodyFlags.SETTLING) != 0
    print(f"profile_advance: {landed.mean():.4f} of bodies landed, {settling.mean():.4f} settling at the end")
    print(f"profile_advance: {args.n} bodies, {'mixed' if args.mixed else 'grouped'}: {spliced.mean():.4f} splices per body-step, "
          f"{(spliced > 0).mean():.4f} of bodies spliced at least once in {args.frames} frames, "
          f"{mixed_warps:.4f} of warps hold planar and Eq. 7 bodies")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
