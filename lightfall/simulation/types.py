"""The simulator's data: a static :class:`Model` and a changing :class:`State`, structures of
Warp arrays (shapes with N = body_count), and the GPU launch's :class:`LaunchOptions`. The
shared wind grid is :class:`lightfall.shot.wind.Wind`; the bits of ``State.flags`` are
:class:`lightfall.kernels.flags.BodyFlags`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp
from pydantic import field_validator, model_validator

from lightfall.kernels.flags import BodyFlags
from lightfall.kernels.motion import (BodyMotion, BodyVariety, Database, MotionConstants, OffsetRecord, PendingRecord, SegmentRecord,
                                      SpliceRecord)
from lightfall.validation import config_dataclass, fail

#: dtypes of the Model's per-body arrays (for memory estimates).
MODEL_BODY_FIELDS = {
    "body_id": wp.int32, "body_motion": BodyMotion, "body_variety": BodyVariety, "body_regime": wp.int32,
    "body_release_time": wp.float32, "body_release_position": wp.vec3, "body_half_size": wp.vec2,
    "body_outline": wp.uint8,
    "body_episode": wp.vec2,  # intermittent regimes (lightfall.physics.regimes)
}


@dataclass
class Model:
    """What does not change during a run. Per-body arrays are in the model's slots (see
    ``body_order``)."""

    #: Number of bodies N.
    body_count: int
    #: Warp device the arrays live on.
    device: object
    #: Global body id (N,) int32: seeds the body's random stream (scene seed, body id).
    body_id: wp.array
    #: What every step reads of the body's own constants (N,) lightfall.kernels.motion.BodyMotion,
    #: 16 B a body, one record (:meth:`values` reads one field): speed (float32, m/s: the
    #: terminal descent speed U, Eq. 3), omega (float32, rad/s: the angular frequency
    #: Omega = C_Omega U / L), drift (float32, m/s, signed: in PF segments the body drifts at
    #: this speed along its plane of flutter, + along the plane's azimuth, so that its zigzag is
    #: not symmetric about a vertical line; 0 with variety off) and bank (float32: its bank
    #: factor in TH and PS, dimensionless; 1 with variety off).
    body_motion: wp.array
    #: The rest of the body's own factors (N,) lightfall.kernels.motion.BodyVariety, 16 B a body,
    #: read by a splice and in the wind (:meth:`values` reads one field): amplitude (glide
    #: length, Eq. 7's A_e) and lean (on the wind's lean W, Eq. 19), dimensionless, and
    #: lean_axis (rad: the lean axis' turn about z); (1, 1, 0) with variety off
    #: (lightfall.simulation.simulator.body_variety).
    body_variety: wp.array
    #: Main regime k (N,) int32, 1..6 (phase diagram or override).
    body_regime: wp.array
    #: Release time (N,) float32, s.
    body_release_time: wp.array
    #: Release position (N,) vec3, m (z up).
    body_release_position: wp.array
    #: Outline half extents (N,) vec2, m: half the body's extent along body x (the length) and
    #: body y (the chord) of its flat outline (thickness neglected), for the ground contact at
    #: its lowest point (lightfall.kernels.landing); (0, 0): a point, the reference point.
    body_half_size: wp.array
    #: Outline kind (N,) uint8, :class:`lightfall.kernels.landing.Outline`: 0 a box (rectangle;
    #: the bounding box of an outline not known to be round), 1 an ellipse (disk, ellipse, leaf).
    body_outline: wp.array
    #: The packed trajectory database and the Markov tables, as the kernels receive them.
    database: Database
    constants: MotionConstants
    #: Keeps the host-side database (lightfall.physics.database.TrajectoryDatabase) for reference.
    host_database: object = None
    #: Slot i holds the body given at index ``body_order[i]`` to build_model (N,) int64 (host),
    #: or None when the bodies keep the order they were given in.
    body_order: object = None
    #: Release orientation (N,) quat (x, y, z, w) a body starts in (from a USD source), a zero
    #: row for the motion's own; None: every body's own (build_model's release_orientation).
    body_release_orientation: object = None
    #: Release velocity (N,) vec3, m/s, and angular velocity (N,) vec3, rad/s, world frame, a
    #: body starts its transient with (lightfall.kernels.transient; lightfall.scene.launch); None: at rest.
    body_release_velocity: object = None
    body_release_spin: object = None
    #: Intermittent regimes (lightfall.physics.regimes, docs/design.md §19): (p_F, p_T) (N,) vec2, the
    #: probabilities, dimensionless, that a flutter / tumble episode ends at a segment boundary;
    #: (0, 0) for a body that follows its main regime's chain.
    body_episode: object = None

    def values(self, name: str) -> np.ndarray:
        """Per-body field ``name`` on the host, bodies in the model's slots: a ``body_<name>``
        array, or a field of the motion record (:attr:`body_motion`: speed, omega, drift, bank)
        or the variety record (:attr:`body_variety`: amplitude, lean, lean_axis)."""
        for record, dtype in (("body_motion", BodyMotion), ("body_variety", BodyVariety)):
            if name in dtype.vars:
                return np.ascontiguousarray(getattr(self, record).numpy()[name])
        return getattr(self, f"body_{name}").numpy()


@dataclass
class State:
    """What changes every step. Each body reads and writes only its own entries."""

    #: Position (N,) vec3, m (z up).
    position: wp.array
    #: Orientation (N,) quat (x, y, z, w), body frame: span x, chord y, broadside normal z.
    orientation: wp.array
    #: Velocity (N,) vec3, m/s, written on each frame's last substep.
    velocity: wp.array
    #: Angular velocity (N,) vec3, rad/s, world frame, written on each frame's last substep:
    #: the orientation's instantaneous rate at the frame time (as the velocity is).
    angular_velocity: wp.array
    #: Segment time tau = Omega t since the segment began (N,) float32, dimensionless.
    segment_time: wp.array
    #: The segment record (N,) lightfall.kernels.motion.SegmentRecord, 32 B a body: what only a
    #: splice, a release or a restart writes, side by side (:meth:`values` reads one field):
    #: segment_index (int32, the trajectory-database segment; -1 in Eq. 7 motions SD, TH, PS),
    #: segment_count (int32, segments completed since release: one Markov step each), rng
    #: (uint32, the PCG state, seeded by (scene seed, body id)), plane_azimuth (float32, rad:
    #: planar phi; Eq. 7's phase psi0 at the segment start), segment_angle (vec2, rad: tilt base
    #: and decaying offset (planar); (heading, 0) in Eq. 7 motions), amplitude (float32, m: r l
    #: for planar segments, A_e for Eq. 7 motions) and segment_rate (float32, dimensionless: the
    #: segment's Omega over the body's, its own rate (lightfall.physics.primitives.MotionParams:
    #: segment_rate_sigma, helical_rate); 1 with both off).
    segment: wp.array
    #: Where the segment started and the last splice's velocity mismatch (N,)
    #: lightfall.kernels.motion.SpliceRecord, 32 B a body (:meth:`values` reads one field):
    #: segment_origin (vec3, m, z up: the position less the still-air offset of the segment's
    #: path at the segment time and the displacement of the splice blend; where a segment ends,
    #: the next one starts; the wind's drift moves it) and blend_velocity (vec3, m/s: the
    #: splice's velocity mismatch still blending out, Sect. 5.3).
    splice: wp.array
    #: The last splice's orientation offset (N,) lightfall.kernels.motion.OffsetRecord, 32 B a
    #: body, which a flying step reads only while the flags' slerp bit is set (:meth:`values`
    #: reads one field):
    #: splice_orientation (quat, body frame: the orientation at the last splice or the release
    #: relative to the new segment's own at its start, its angle shrinking to 0 over the blend
    #: window; docs/design.md §19) and splice_rate (vec3, rad per unit tau, body frame: the
    #: offset's initial rate r1, the offset rotation vector being (r0 + r1 tau)(1 - S), r0 that
    #: of splice_orientation, so that the angular velocity is continuous at the splice);
    #: rest_next (int32) only a settle's (below).
    splice_offset: wp.array
    #: Within a step of the split "ahead" only (lightfall.simulation.types.LaunchOptions.split;
    #: the flags' ahead bit): the rest of a step whose splices were committed at its start (N,)
    #: lightfall.kernels.motion.PendingRecord, 32 B a body: shift (vec3, m: the new segment's
    #: origin relative to the stored one), tau (float32: the new segment's time at the step's
    #: end), left (float32, s: the step's part after its last splice), omega (float32, rad/s)
    #: and ell (float32, m: the new segment's Omega and length scale), spliced (int32: segments
    #: ended in the step). Nothing between steps; no rows under another split.
    pending: wp.array
    #: Wind velocity the body follows (N,) vec3, m/s (used with a response time > 0).
    wind_velocity: wp.array
    #: Bit field (N,) int32: Markov state (bits 0-2), glide side (3), landed (4), released (5),
    #: orientation slerp (6), main regime (8-10); see lightfall.kernels.flags.
    flags: wp.array
    # While a body settles on the ground (the flags' settling bit; lightfall.kernels.landing)
    # its flight fields hold the settle instead, so that a body's state stays at its size: the
    # splice record's segment_origin the reference point's position at contact (m; z unused), blend_velocity
    # (v_x, v_y (m/s), yaw rate (rad/s)) the settle starts with, the offset record's
    # splice_orientation the orientation at contact, segment_time the time since contact (s, not tau), and with
    # collider meshes the segment record's segment_angle the contact plane's packed normal and
    # the offset record's splice_rate and rest_next how far the rest pose's push-out has come
    # (the point so far, m, and lightfall.kernels.landing.PushProgress.next).

    @classmethod
    def allocate(cls, body_count: int, device, pending: bool = False) -> "State":
        """A zeroed State of ``body_count`` bodies (``pending``: with its :attr:`pending` rows,
        the split "ahead"'s; else none)."""
        def z(dtype, rows=body_count):
            return wp.zeros(rows, dtype=dtype, device=device)

        return cls(
            position=z(wp.vec3), orientation=z(wp.quat), velocity=z(wp.vec3), angular_velocity=z(wp.vec3),
            segment_time=z(float), segment=z(SegmentRecord), splice=z(SpliceRecord), splice_offset=z(OffsetRecord),
            pending=z(PendingRecord, body_count if pending else 0), wind_velocity=z(wp.vec3),
            flags=z(wp.int32),
        )

    def values(self, name: str) -> np.ndarray:
        """Field ``name`` on the host, bodies in the model's slots: a State array, or a field of
        the segment record (:attr:`segment`) or the splice records (:attr:`splice`,
        :attr:`splice_offset`)."""
        for record, dtype in (("segment", SegmentRecord), ("splice", SpliceRecord), ("splice_offset", OffsetRecord)):
            if name in dtype.vars:
                return np.ascontiguousarray(getattr(self, record).numpy()[name])
        return getattr(self, name).numpy()

    # The helpers below read the bodies in the model's slots (Simulator.body_values reads a
    # field in the order given to build_model).

    def markov_state(self) -> np.ndarray:
        """Current primitive motion per body (N,) int, 1..6."""
        return self.flags.numpy() & BodyFlags.STATE_MASK

    def landed(self) -> np.ndarray:
        return (self.flags.numpy() & BodyFlags.LANDED) != 0

    def released(self) -> np.ndarray:
        return (self.flags.numpy() & BodyFlags.RELEASED) != 0

    def side(self) -> np.ndarray:
        return np.where((self.flags.numpy() & BodyFlags.SIDE) != 0, 1, -1)


#: Threads per block a GPU launch may have: powers of two from one warp to CUDA's limit.
BLOCK_DIMS = tuple(1 << b for b in range(5, 11))
#: Registers of one multiprocessor (sm_70 .. sm_90): a block's threads x registers must fit.
REGISTERS_PER_MULTIPROCESSOR = 65536
#: Registers per thread taken for an uncapped advance kernel when checking a block's size: the
#: most a thread may have on sm_90, which the step's uncapped rest path takes (255,
#: benchmarks/results/kernel-build-issue36.md).
UNCAPPED_REGISTERS = 255
#: Registers per thread of each queued launch's kernel, uncapped, on sm_90 (NVRTC, fast math;
#: docs/performance.md, "What the kernels compile to"): the splices' kernel in still air and in
#: the grid's wind, the larger of the flat ground's and the shot's (120 / 124; 156 / 160: the
#: shot's samples a wind volume too), the rest's at the compiler's limit, the split "ahead"'s
#: splices committed (110 / 108: its queue in two parts, planar and rose), a shot's steps near a mesh (lightfall.kernels.motion.near_step, with a
#: terrain's triangles by cell compiled in: 154 in still air, 157 in wind; under "ahead" 163 / 179), and the two small launches that sort
#: the steps near a mesh (lightfall.kernels.motion.near_cells, near_scatter: a few loads and an
#: atomic, taken as 32). They size the queued launches (:func:`queued_launch`), which loop over
#: a queue whose length only the device knows.
QUEUED_REGISTERS = {"spliced": 124, "spliced_wind": 160, "queued": UNCAPPED_REGISTERS, "ahead": 110,
                    "near": 154, "near_wind": 157, "near_ahead": 163, "near_ahead_wind": 179, "near_sort": 32}


def queued_launch(registers: int, block_dim: int, multiprocessors: int) -> tuple[int, int]:
    """(threads per block, threads) of a launch that loops over a queue: as many threads as the
    ``multiprocessors`` hold at once at ``registers`` a thread (allocated in steps of 8), in
    blocks of ``block_dim`` or, where a smaller block fits more threads, the smallest power of
    two down to 64 that fits the most (160 registers: 3 blocks of 128, not 1 of 256)."""
    registers = -(-int(registers) // 8) * 8
    best = (0, block_dim)
    block = block_dim
    while block >= min(64, block_dim):
        resident = REGISTERS_PER_MULTIPROCESSOR // (registers * block) * block
        if resident > best[0]:
            best = (resident, block)
        block //= 2
    resident, block = best
    return block, max(resident, block) * max(int(multiprocessors), 1)


#: The register cap each advance variant is built with by default (False: the flat ground's,
#: True: the shot's): none, the compiler's choice (docs/performance.md, "Register cap"): the
#: split step's common kernel takes 69 registers on its own, and a cap on the rest spills.
DEFAULT_REGISTER_CAPS = {False: 0, True: 0}
#: LaunchOptions.split by default over the flat ground (False: the CPU, True: a GPU): the GPU
#: commits the splices due ahead, runs the common step as a kernel of its own, then the rest
#: over a queue (docs/performance.md, "Splices ahead": 1.14x "queue" at 4·10⁶ bodies on an
#: H200, which was 2.2x the one launch on an H100); the CPU's threads gain nothing from a
#: second launch there.
DEFAULT_SPLITS = {False: "none", True: "ahead"}
#: LaunchOptions.split by default in a shot (meshes or a wind volume; False: the CPU, True: a
#: GPU): the common step (a body clear of every mesh: a 72-register kernel beside the shot's 255
#: with its query stacks) apart, on the CPU too, where the one launch runs every body through
#: the shot's whole step (over the shot benchmark's terrain, volume and neither, 20 000 bodies,
#: the CPU takes 1.3-1.5x the one launch's body-steps a second under "queue":
#: benchmarks/results/cpu-shot-splits.md); on a GPU the splices ahead too (over the shot
#: benchmark's cases on an H200 "ahead" took 1.3-1.6x "queue"'s body-steps a second, with a
#: terrain, a wind volume or neither: docs/performance.md, "Splices ahead").
DEFAULT_SHOT_SPLITS = {False: "queue", True: "ahead"}
#: LaunchOptions.split by default on a GPU in the grid's wind over the flat ground: the splices
#: committed ahead, as in still air (on an H200 at 4·10⁶ bodies 4.55·10⁹ body-steps/s against
#: 4.19·10⁹ for "splice", the default before, and 3.97·10⁹ for "queue": docs/performance.md,
#: "The splices' cap and the wind's split").
DEFAULT_WIND_SPLIT = "ahead"
#: The register cap of the split "ahead"'s common kernel in still air (the flat ground or a shot
#: without a wind volume) where LaunchOptions.max_registers is None: uncapped it takes 90
#: registers on sm_90 over the flat ground (two blocks of 256 threads a multiprocessor), at 80
#: three and no local memory (benchmarks/kernel_build.py; docs/performance.md, "Splices ahead");
#: a shot's 84 (five blocks of 128), at 80 six with 8 B of local memory: on an H200 its kernel
#: took 0.100 against 0.111 ms a frame over the shot benchmark's 10^6-triangle terrain
#: (docs/performance.md, "The warp stores and the shot's cap, timed"). In wind (122, two blocks
#: either way), with a volume, and the other launches uncapped.
AHEAD_REGISTER_CAP = 80
#: The register cap of the split "ahead"'s first launch (the splices committed ahead) where
#: LaunchOptions.rest_max_registers is None: uncapped it took 104 registers on sm_90 (18 warps
#: a multiprocessor in blocks of 64; 110 since its queue comes in two parts), at 96 twenty with
#: 8 B of local memory; the step at 4·10⁶ bodies on an H200 8.49·10⁹ body-steps/s against
#: 8.09·10⁹ uncapped (80: 8.17, 64: 7.78·10⁹; docs/performance.md, "The splices' cap and the
#: wind's split"). A shot's variant of the kernel (108 registers uncapped) compiles to the same
#: 96 and 8 B at the cap and takes it too.
AHEAD_SPLICE_REGISTER_CAP = 96
#: The register cap of a shot's launch of the steps near a mesh where
#: LaunchOptions.near_max_registers and rest_max_registers are None: uncapped it takes 163
#: registers on sm_90 (three blocks of 128 a multiprocessor; 179 in wind, 320 threads) and
#: 320 B of local memory (the BVH's stacks), at 128 four, with 464-480 B of local memory; on an H200 the shot benchmark over a
#: 10^6-triangle terrain took 1.5 % more body-steps a second with it, with a wind volume 3.1 %
#: (docs/performance.md, "The near launch's cap").
NEAR_REGISTER_CAP = 128
#: The ways of LaunchOptions.split.
SPLITS = ("none", "mark", "queue", "splice", "ahead")
#: Most body ranges of LaunchOptions.overlap (each range a few launches of a frame's graph).
MAX_OVERLAP = 16


@config_dataclass("options.")
class LaunchOptions:
    """How the GPU builds and launches the advance kernel
    (:func:`lightfall.kernels.motion.advance_kernel`). Each (fast math, register cap) pair is a
    kernel module of its own, built on first use. The CPU backend ignores the first three, and
    no option changes a result. benchmarks/advance_tuning.py times the choices side by side
    (docs/performance.md has the figures) and benchmarks/kernel_build.py shows what each
    compiles to."""

    #: CUDA fast math (hardware sin, cos, exp, log, approximate division and square root,
    #: denormals flushed); False for IEEE float32 arithmetic (slower: longer code).
    fast_math: bool = True
    #: Register cap per thread (CUDA ``__maxnreg__``), 0 for none (the compiler's choice); a cap
    #: below what the step needs spills to local memory. None (the default): each variant's
    #: measured best, :data:`DEFAULT_REGISTER_CAPS` (docs/performance.md, "Register cap").
    max_registers: int | None = None
    #: Threads per block of the advance launch: 32, 64, 128, 256, 512 or 1024, with block_dim
    #: x registers (max_registers, or 128 uncapped; allocated in steps of 8) at most a
    #: multiprocessor's 65536 (a launch over a queue takes at most as many, fewer where that
    #: fits more threads: :func:`queued_launch`). 128 by default: on an H200 at 4·10⁶ bodies the
    #: step took 1.6-1.9 % more body-steps a second than at 256 at two revisions (docs/performance.md,
    #: "The splices' cap and the wind's split"), the same resident threads in smaller steps.
    block_dim: int = 128
    #: The step as two or three launches (lightfall.kernels.motion.SPLIT_PARTS): the common step (a
    #: flying body whose step ends inside its segment) in a kernel of its own, small enough to
    #: run at a high occupancy, then every other step (splices, the release, transients,
    #: landing, settles, piles) in a second: ``"mark"`` over every body (those
    #: the first marked in their flags), ``"queue"`` over the bodies the first queued,
    #: ``"splice"`` three launches: the queued flying bodies' splices in a kernel of their own
    #: (half the rest's registers), the rest queued again; ``"ahead"`` three launches: the
    #: splices the step before found due committed first (lightfall.kernels.motion.splice_ahead:
    #: the splicing bodies read and write only their records), then the common step over every
    #: body, the spliced ones among them, writing every flying body's step in order, then the
    #: rest queued; ``"none"`` one launch, the common step first; None: the device's default
    #: (:data:`DEFAULT_SPLITS`; in a shot :data:`DEFAULT_SHOT_SPLITS`; on a GPU in the grid's
    #: wind over the flat ground :data:`DEFAULT_WIND_SPLIT`). Same results every way (also on the CPU, which honours it);
    #: in a shot (meshes or a wind volume) the common step is a body clear of every mesh,
    #: ``"mark"`` takes one launch, and with meshes a queued split launches the steps near a
    #: mesh apart before the rest (lightfall.kernels.motion.NEAR_PARTS).
    split: str | None = None
    #: Register cap of a split step's later launches (the rare steps), 0 for none; None: the
    #: first launch's (:meth:`register_cap`).
    rest_max_registers: int | None = None
    #: Register cap of a shot's launch of the steps near a mesh (a queued split with meshes:
    #: lightfall.kernels.motion.NEAR_PARTS), 0 for none; None: the later launches' where
    #: ``max_registers`` or ``rest_max_registers`` is given, else :data:`NEAR_REGISTER_CAP`
    #: (:meth:`near_register_cap`). Its launch takes as many threads, in blocks of its own size,
    #: as the multiprocessors hold at that cap, each looping over the queue.
    near_max_registers: int | None = None
    #: In a shot with meshes under a queued split: the steps near a mesh sorted by where the
    #: bodies are (a 64 x 64 grid over the meshes' box, in Z order) before their launch, so that a
    #: warp's 32 BVH queries read mostly the same nodes (lightfall.kernels.motion.near_cells);
    #: None: on a GPU, whose common step queues them in the order its warps happen to run (the
    #: CPU's threads queue them in their bodies' order already). No result changes.
    sort_near: bool | None = None
    #: On a GPU under the split ``"ahead"``: the bodies in this many contiguous ranges (1 to
    #: :data:`MAX_OVERLAP`), every range's splices (a latency-bound kernel) launched on one stream,
    #: each range's common step (memory-bound) on a second once its splices are done, and its
    #: queued launches (near sort, near launch, rest) on a stream of the range's own, so that one
    #: range's splices run beside the range before's common step (a frame's CUDA graph then holds
    #: K + 2 chains, joined at each step's end; docs/design.md §13, "Splices beside the common
    #: step"). 1: one range, each launch after the one before, the default: on an H200 at
    #: 4·10⁶ bodies K = 2, 4, 8 were 3, 12 and 21 % slower than 1 (docs/performance.md). The
    #: CPU takes its ranges from its threads (``cpu_threads``); with one thread it takes these
    #: ranges in turn. No result changes.
    overlap: int = 1

    def sorts_near(self, cuda: bool) -> bool:
        """Whether the steps near a mesh are sorted (``sort_near``, or for None on a GPU)."""
        return bool(cuda) if self.sort_near is None else self.sort_near

    @field_validator("overlap", mode="before")
    @classmethod
    def _overlap(cls, value):
        if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_OVERLAP:
            raise fail(f"{value!r} is not allowed; allowed: a whole number 1..{MAX_OVERLAP} (1: one range)")
        return value

    @field_validator("sort_near", mode="before")
    @classmethod
    def _sort_near(cls, value):
        if value is not None and not isinstance(value, bool):
            raise fail(f"{value!r} is not allowed; allowed: True, False or None (on a GPU)")
        return value

    @field_validator("split", mode="before")
    @classmethod
    def _split(cls, value):
        if value is not None and value not in SPLITS:
            raise fail(f"{value!r} is not allowed; allowed: {', '.join(map(repr, SPLITS))}")
        return value

    @field_validator("fast_math", mode="before")
    @classmethod
    def _flag(cls, value):
        if not isinstance(value, bool):
            raise fail(f"{value!r} is not allowed; allowed: True or False")
        return value

    @field_validator("max_registers", "rest_max_registers", "near_max_registers", mode="before")
    @classmethod
    def _cap(cls, value):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255):
            raise fail(f"{value!r} is not allowed; allowed: a whole number 0..255 (0: no cap), or None (the "
                       "measured default)")
        return value

    def register_cap(self, shot: bool) -> int:
        """The cap the advance kernel is built with: ``max_registers``, or for None the
        variant's default (:data:`DEFAULT_REGISTER_CAPS`; ``shot``: the variant with meshes or a
        wind volume)."""
        return DEFAULT_REGISTER_CAPS[bool(shot)] if self.max_registers is None else self.max_registers

    def step_split(self, cuda: bool, wind: bool = False, shot: bool = False) -> str:
        """The split the step takes on a GPU (``cuda``) or the CPU, in the grid's ``wind`` or
        not, in a ``shot`` or over the flat ground: ``split``, or for None
        :data:`DEFAULT_SPLITS`'s (:data:`DEFAULT_SHOT_SPLITS`'s in a shot,
        :data:`DEFAULT_WIND_SPLIT` on a GPU in wind over the flat ground)."""
        if self.split is not None:
            return self.split
        if shot:
            return DEFAULT_SHOT_SPLITS[bool(cuda)]
        if cuda and wind:
            return DEFAULT_WIND_SPLIT
        return DEFAULT_SPLITS[bool(cuda)]

    def rest_register_cap(self, shot: bool) -> int:
        """The cap of a split step's second launch: ``rest_max_registers``, or for None
        :meth:`register_cap`'s."""
        return self.register_cap(shot) if self.rest_max_registers is None else self.rest_max_registers

    def near_register_cap(self, shot: bool) -> int:
        """The cap of a shot's launch of the steps near a mesh: ``near_max_registers``, or for
        None the later launches' (:meth:`rest_register_cap`) where ``max_registers`` or
        ``rest_max_registers`` is given, else :data:`NEAR_REGISTER_CAP`."""
        if self.near_max_registers is not None:
            return self.near_max_registers
        if self.max_registers is None and self.rest_max_registers is None:
            return NEAR_REGISTER_CAP
        return self.rest_register_cap(shot)

    @field_validator("block_dim", mode="before")
    @classmethod
    def _block(cls, value):
        if isinstance(value, bool) or value not in BLOCK_DIMS:
            raise fail(f"{value!r} is not allowed; allowed: {', '.join(map(str, BLOCK_DIMS))}")
        return value

    @model_validator(mode="after")
    def _fits(self):
        # every launch of the step takes block_dim: the largest of its caps decides (None: as if
        # uncapped; the rest's None: the first's)
        # (the near launch's cap not among them: its launch sizes its own blocks, queued_launch)
        caps = [self.max_registers] + ([] if self.rest_max_registers is None else [self.rest_max_registers])
        registers = max(-(-(cap or UNCAPPED_REGISTERS) // 8) * 8 for cap in caps)
        fits = [b for b in BLOCK_DIMS if b * registers <= REGISTERS_PER_MULTIPROCESSOR]
        if self.block_dim not in fits:
            given = f"max_registers {self.max_registers}" + (
                "" if self.rest_max_registers is None else f" and rest_max_registers {self.rest_max_registers}")
            raise fail(f"{self.block_dim} is not allowed with {given}; allowed: "
                       f"{', '.join(map(str, fits))} (block_dim x {registers} registers at most "
                       f"{REGISTERS_PER_MULTIPROCESSOR})", at="block_dim")
        return self
