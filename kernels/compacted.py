"""The GPU's advance in one launch, the splicing bodies of each block compacted into dense warps.

In the single launch of :func:`lightfall.kernels.motion.advance_bodies` nearly every warp
runs the long splice path for the one or few of its 32 bodies whose segment ends in the step
(about 16 % of bodies a step at 60 fps: a warp has none in 0.84^32 = 0.4 % of steps). Here each
thread first takes the common step of its body (the deferring variant, which stops where a
splice would begin); the block then lists its splicing bodies in order (a prefix sum over the
block, scattered into shared memory) and its first threads take the full step of one listed
body each, so that the splice path runs in ceil(m / 32) warps of the block for its m splicing
bodies. Those bodies' state was read by this block a moment before (in the L1 / L2 caches),
not scattered over the arrays as a global queue leaves them.

A separate module from :mod:`lightfall.kernels.motion`: the block-wide tile operations need
the launch's real block width, which Warp's CPU backend only honours with
``wp.config.enable_cpu_blocks`` (the CPU takes the single launch). The same Warp functions as
the other launches, so results are bit-identical to theirs on the CPU; on a GPU the kernels are
compiled apart (other FMA contractions) and agree within float32 rounding.
"""

import os

import warp as wp

from lightfall.kernels.motion import (
    ADVANCE_CUDA_OPTIONS,
    ADVANCE_FAST_MATH,
    Bodies,
    Database,
    Launch,
    MotionConstants,
    WindInput,
    advance_body_defer,
    advance_body_full,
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


@wp.kernel(**ADVANCE_CUDA_OPTIONS)
def advance_compacted(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                      body_count: int):
    """Advance every body by one step (``launch``), launched tiled over ceil(N / COMPACT_BLOCK)
    blocks of COMPACT_BLOCK threads: the common step of each body, then the full step of the
    block's splicing bodies in its first threads."""
    block, lane = wp.tid()
    i = block * COMPACT_BLOCK + lane
    splice = int(0)
    if i < body_count:
        splice = advance_body_defer(i, bodies, db, consts, wind, launch)
    # the block's splicing bodies, listed in order: thread j takes the j-th (or none: -1)
    position = wp.untile(wp.tile_scan_inclusive(wp.tile(splice))) - splice
    listed = wp.tile_full(shape=COMPACT_BLOCK, value=-1, dtype=int, storage="shared")
    wp.tile_scatter_masked(listed, position, i, splice != 0)
    j = wp.untile(listed)
    if j >= 0:
        advance_body_full(j, bodies, db, consts, wind, launch)
