"""The GPU's advance in one launch, the splicing bodies of each block compacted into dense warps.

In the single launch of :func:`lightfall.kernels.motion.advance_bodies` nearly every warp
runs the long splice path for the one or few of its 32 bodies whose segment ends in the step
(about 16 % of bodies a step at 60 fps: a warp has none in 0.84^32 = 0.4 % of steps). Here each
thread first tests whether its body's segment ends in this step (:func:`segment_ends`, the
step's own opening test); the block lists its splicing bodies in order (a prefix sum over the
block, scattered into shared memory); then every thread takes the full step of its body if that
does not splice, and once more of the listed body its place names, so that the splice path
runs in ceil(m / 32) warps of the block for its m splicing bodies. Those bodies' state was read
by this block a moment before (in the L1 / L2 caches), not scattered over the arrays as a global
queue leaves them. The step is :func:`lightfall.kernels.motion.advance_body_full` at one call
site (a loop of two passes): the same code as the single launch, so results are bit-identical
to it on the CPU, and a test that guessed wrong would only cost time, never change a result.

A separate module from :mod:`lightfall.kernels.motion`: the block-wide tile operations need
the launch's real block width, which Warp's CPU backend only honours with
``wp.config.enable_cpu_blocks`` (the CPU takes the single launch). On a GPU the kernel is
compiled apart from the others (other FMA contractions) and agrees with them within float32
rounding.

Measured on an H200 (benchmarks/results/h200-be3ce95*.md), it does what it was built for (26
of a warp's 32 threads active against 16, 8 % fewer instructions) yet runs at under half the
single launch's rate: its 137 registers (sm_90, fast math) leave one 256-thread block a
multiprocessor (8 % achieved occupancy), and smaller blocks or a 128-register cap recover only
part of it. So it is not the default (``Simulator(splices="compacted")`` or
LIGHTFALL_CUDA_SPLICES picks it).
"""

import os

import warp as wp

from lightfall.kernels.motion import (
    ADVANCE_CUDA_OPTIONS,
    ADVANCE_FAST_MATH,
    FLAG_LANDED,
    FLAG_RELEASED,
    PI,
    Bodies,
    Database,
    Launch,
    MotionConstants,
    WindInput,
    advance_body_full,
    get_state,
    is_planar,
)

wp.set_module_options({"enable_backward": False})
if ADVANCE_FAST_MATH:
    wp.set_module_options({"fast_math": True})

#: Threads per block of :func:`advance_compacted` (its tiles' size: a compile-time constant),
#: 256 unless the environment's LIGHTFALL_CUDA_COMPACT_BLOCK (a power of two, 32 to 1024) says
#: otherwise at import. ``benchmarks/advance_tuning.py`` measures the choices.
_block = os.environ.get("LIGHTFALL_CUDA_COMPACT_BLOCK", "256").strip() or "256"
if _block not in [str(1 << b) for b in range(5, 11)]:
    raise ValueError(f"LIGHTFALL_CUDA_COMPACT_BLOCK: {_block!r} is not allowed; allowed: 32, 64, 128, 256, 512 or 1024")
COMPACT_BLOCK = int(_block)
wp.set_module_options({"block_dim": COMPACT_BLOCK})


@wp.func
def segment_ends(i: int, bodies: Bodies, db: Database, launch: Launch) -> int:
    """1 if body ``i`` reaches the end of its segment in this step (it will splice), else 0:
    the test that opens the step (landed and not yet released bodies do not move)."""
    flags = bodies.flags[i]
    if (flags & FLAG_LANDED) != 0:
        return 0
    step = launch.dt
    if (flags & FLAG_RELEASED) == 0:
        time_end = float(launch.clock[0] * launch.substeps + launch.substep + 1) * launch.dt
        step = wp.min(launch.dt, time_end - bodies.release_time[i])
        if step <= 0.0:
            return 0
    dur = PI
    if is_planar(get_state(flags)):
        dur = db.segment_scale[bodies.segment_index[i]][0]
    if bodies.segment_time[i] + bodies.omega[i] * step >= dur:
        return 1
    return 0


@wp.kernel(**ADVANCE_CUDA_OPTIONS)
def advance_compacted(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                      body_count: int):
    """Advance every body by one step (``launch``), launched tiled over ceil(N / COMPACT_BLOCK)
    blocks of COMPACT_BLOCK threads: the full step of each body whose segment goes on, then of
    the block's splicing bodies in its first threads (one call site of the step, run twice)."""
    block, lane = wp.tid()
    i = block * COMPACT_BLOCK + lane
    splice = int(0)
    if i < body_count:
        splice = segment_ends(i, bodies, db, launch)
    # the block's splicing bodies, listed in order: thread j takes the j-th (or none: -1)
    position = wp.untile(wp.tile_scan_inclusive(wp.tile(splice))) - splice
    listed = wp.tile_full(shape=COMPACT_BLOCK, value=-1, dtype=int, storage="shared")
    wp.tile_scatter_masked(listed, position, i, splice != 0)
    body = int(-1)
    if i < body_count and splice == 0:
        body = i
    second = wp.untile(listed)
    passes = int(0)
    while passes < 2:  # a loop, not two calls: one copy of the step's code
        if body >= 0:
            advance_body_full(body, bodies, db, consts, wind, launch)
        body = second
        passes += 1
