"""The simulator: per-body constants -> :class:`~lightfall.simulation.types.Model`, then ``step()`` per
frame, each frame ``substeps`` steps of the advance kernels
(:func:`lightfall.kernels.motion.advance_kernel`: one launch, or the split step's launches;
captured as one CUDA graph on a GPU). Host code here only allocates and launches.
"""

from __future__ import annotations

import math
import warnings
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import warp as wp

from lightfall.errors import LightfallError
from lightfall.kernels import motion as kmotion
from lightfall.kernels.flags import MOTION_COUNT, BodyFlags, Motion
from lightfall.kernels.landing import Outline
from lightfall.kernels.transient import Jet
from lightfall.physics import markov
from lightfall.physics.primitives import MotionParams
from lightfall.scene.pile import MovingColliders, PileState
from lightfall.shot.colliders import ColliderSet
from lightfall.shot.wind import WindVolume
from lightfall.simulation.types import (
    AHEAD_REGISTER_CAP,
    AHEAD_SPLICE_REGISTER_CAP,
    MODEL_BODY_FIELDS,
    QUEUED_REGISTERS,
    UNCAPPED_REGISTERS,
    LaunchOptions,
    Model,
    State,
    queued_launch,
)
from lightfall.streams import FIRST_FREE_STREAM, for_blocks, uniform
from lightfall.threads import available_cores

#: Most threads per block of the uncapped advance kernel's shot variant (meshes, a wind volume):
#: about 204 registers a thread (benchmarks/kernel_build.py), 256 x 208 within 65536.
SHOT_BLOCK_DIM = 256


@dataclass
class NearSort:
    """What sorts the steps near a mesh before their launch (LaunchOptions.sort_near;
    :meth:`Simulator._sort_near`, lightfall.kernels.motion.near_cells / near_scatter)."""

    launch: int  # the near launch's index among the step's later launches
    origin: wp.vec2  # m: the grid's corner (the meshes' box's lower x, y)
    inv_cell: float  # cells a metre
    counts: wp.array  # (NEAR_SORT_CELLS x ranges,) int32: the bodies of each key
    starts: wp.array  # (NEAR_SORT_CELLS x ranges,) int32: their exclusive prefix sum
    body: wp.array  # (N,) int32: the near steps' bodies as queued, a range's from its first slot
    rank: wp.array  # (N,) int32: each one's rank among its key's
    temp: list  # uint8 arrays: each range's prefix sum's storage on a GPU (empty on the CPU)
    block: int  # threads per block of the sort's launches
    threads: int  # threads of each (each takes every threads-th near step)


def database_arrays(db) -> dict:
    """The fields of the kernels' :class:`~lightfall.kernels.motion.Database` on the host (numpy)
    from a :class:`lightfall.physics.database.TrajectoryDatabase` (or any object with its fields): each
    sample one 32-byte record (s, z, ds, dz, theta, dtheta, 0, 0), the classes grouped by
    (kind, side) in their order (class_group_start: group 2 kind + (side > 0)), so that the
    search tree scans only the classes it may take."""
    records = np.zeros((len(db.sample_theta), 8), dtype=np.float32)
    records[:, 0:2] = np.asarray(db.sample_pos).reshape(-1, 2)
    records[:, 2:4] = np.asarray(db.sample_vel).reshape(-1, 2)
    records[:, 4] = np.asarray(db.sample_theta).reshape(-1)
    records[:, 5] = np.asarray(db.sample_omega).reshape(-1)
    kind = np.asarray(db.class_kind, dtype=np.int64)
    side = np.asarray(db.class_side, dtype=np.int64)
    group = 2 * kind + (side > 0)
    order = np.argsort(group, kind="stable")
    start = np.asarray(db.class_member_start)
    members = [np.asarray(db.class_members[start[c]:start[c + 1]]) for c in order]
    return dict(
        samples_per_segment=int(db.samples_per_segment),
        segment_count=int(len(db.segment_duration)),
        class_count=int(len(db.class_centroid)),
        samples=records,
        segment_scale=np.column_stack([db.segment_duration, db.segment_descent_rate]).astype(np.float32),
        segment_kind=np.asarray(db.segment_kind).astype(np.int32),
        segment_mirror=np.asarray(db.segment_mirror).astype(np.int32),
        class_member_start=np.concatenate([[0], np.cumsum([len(m) for m in members])]).astype(np.int32),
        class_members=np.concatenate(members).astype(np.int32),
        class_centroid=np.asarray(db.class_centroid)[order].astype(np.float32),
        class_kind=kind[order].astype(np.int32),
        class_side=side[order].astype(np.int32),
        class_group_start=np.searchsorted(group[order], np.arange(5)).astype(np.int32),
    )


def device_database(db, device) -> kmotion.Database:
    """The kernels' view of a :class:`lightfall.physics.database.TrajectoryDatabase` on ``device``, the
    one device copy of it (:func:`database_arrays`)."""
    d = kmotion.Database()
    for name, value in database_arrays(db).items():
        if isinstance(value, np.ndarray):
            dtype = {"samples": kmotion.SampleRecord, "segment_scale": wp.vec2, "class_centroid": wp.vec2}.get(name, wp.int32)
            value = wp.array(np.ascontiguousarray(value), dtype=dtype, device=device)
        setattr(d, name, value)
    return d


def check_database(db) -> None:
    """Refuse a database the search tree cannot use: a class without segments, or no class of
    some (kind, side)."""
    sizes = np.diff(np.asarray(db.class_member_start))
    if np.any(sizes <= 0):
        raise LightfallError(f"database: class {int(np.argmax(sizes <= 0))} has no segment; rebuild the database")
    for kind in (0, 1):
        for side in (-1, 1):
            if not np.any((db.class_kind == kind) & (db.class_side == side)):
                raise LightfallError(f"database: no class of kind {kind} and side {side}; rebuild the database")


def body_inputs(*, speed, omega=None, chord=None, regime, release_time=None, release_position=None, body_id=None,
                half_size=None, outline=None, params: MotionParams = MotionParams()) -> dict:
    """:func:`build_model`'s per-body arguments checked and broadcast to N bodies, in the order
    given: ``speed`` (N,) m/s, ``omega`` (N,) rad/s (from ``chord`` when not given), ``regime``
    (N,) int32, ``release_time`` (N,) s, ``release_position`` (N, 3) m (float64), ``body_id``,
    ``half_size`` (N, 2) m (default 0: a point), ``outline`` (N,)
    :class:`lightfall.kernels.landing.Outline` (default box)."""
    speed = np.asarray(speed, dtype=np.float64).reshape(-1)
    n = len(speed)
    if n == 0:
        raise LightfallError("bodies: none; at least one body is required")
    if omega is None:
        if chord is None:
            raise LightfallError("bodies: give omega or chord")
        omega = params.c_omega * speed / np.asarray(chord, dtype=np.float64).reshape(-1)
    omega = np.broadcast_to(np.asarray(omega, dtype=np.float64), (n,))
    regime = np.broadcast_to(np.asarray(regime, dtype=np.int32), (n,))
    if not (np.all(np.isfinite(speed)) and np.all(speed > 0) and np.all(np.isfinite(omega)) and np.all(omega > 0)):
        raise LightfallError("bodies: speed and omega must be finite and > 0")
    if regime.min() < min(Motion) or regime.max() > max(Motion):
        raise LightfallError(f"bodies: regime {int(regime.min())}..{int(regime.max())} must be in "
                             f"{int(min(Motion))}..{int(max(Motion))} (a Motion)")
    release_time = np.zeros(n) if release_time is None else np.broadcast_to(np.asarray(release_time, float), (n,))
    release_position = (np.zeros((n, 3)) if release_position is None
                        else np.broadcast_to(np.asarray(release_position, float), (n, 3)))
    body_id = np.arange(n) if body_id is None else np.asarray(body_id).reshape(-1)
    half_size = np.zeros((n, 2)) if half_size is None else np.broadcast_to(np.asarray(half_size, float), (n, 2))
    if not np.all(np.isfinite(half_size) & (half_size >= 0)):
        raise LightfallError(f"bodies: half_size {half_size.min()}..{half_size.max()} is not allowed; "
                             "allowed: finite and >= 0 (m)")
    outline = (np.zeros(n, dtype=np.int64) if outline is None
               else np.broadcast_to(np.asarray(outline, dtype=np.int64), (n,)))
    kinds = [int(k) for k in Outline]
    if not np.all(np.isin(outline, kinds)):
        raise LightfallError(f"bodies: outline {sorted(set(np.unique(outline).tolist()) - set(kinds))} is not allowed; "
                             f"allowed: {', '.join(f'{int(k)} ({k.name.lower()})' for k in Outline)}")
    return dict(speed=speed, omega=omega, regime=regime, release_time=release_time, release_position=release_position,
                body_id=body_id, half_size=half_size, outline=outline)


def pack_bodies(inputs: dict) -> dict:
    """The Model's per-body arrays on the host from :func:`body_inputs`: ``body_<name>`` in the
    dtypes of :data:`lightfall.simulation.types.MODEL_BODY_FIELDS` (float32, int32; positions
    (N, 3); the motion and variety records NumPy structured arrays of
    lightfall.kernels.motion.BodyMotion, BodyVariety)."""
    n = len(inputs["speed"])
    # the body's factors (amplitude, bank, lean, lean axis; body_variety), each in its record
    variety = np.broadcast_to(inputs["variety"] if "variety" in inputs else np.float32([1.0, 1.0, 1.0, 0.0]), (n, 4))
    motion = np.zeros(n, dtype=kmotion.BodyMotion.numpy_dtype())
    motion["speed"] = inputs["speed"]
    motion["omega"] = inputs["omega"]
    motion["drift"] = inputs["drift"] if "drift" in inputs else 0.0
    motion["bank"] = variety[:, 1]
    factors = np.zeros(n, dtype=kmotion.BodyVariety.numpy_dtype())
    factors["amplitude"], factors["lean"], factors["lean_axis"] = variety[:, 0], variety[:, 2], variety[:, 3]
    return dict(
        body_id=inputs["body_id"].astype(np.int32),
        body_motion=motion,
        body_variety=factors,
        body_regime=inputs["regime"].astype(np.int32),
        body_release_time=inputs["release_time"].astype(np.float32),
        body_release_position=inputs["release_position"].astype(np.float32),
        body_half_size=inputs["half_size"].astype(np.float32),
        body_outline=inputs["outline"].astype(np.uint8),
        body_episode=(inputs["episode"] if "episode" in inputs
                      else np.zeros((len(inputs["speed"]), 2))).astype(np.float32),
    )


#: The population hash streams (lightfall.scene.population) of the per-body variety draws: two
#: uniforms per normal (Box-Muller), six normals.
VARIETY_STREAM = FIRST_FREE_STREAM


def kernel_seed(seed: int) -> int:
    """The scene's 64-bit seed folded to the 31 bits the kernels' ``wp.rand_init`` takes: every
    bit counts (seeds s and s + 2^31 differ), and seeds below 2^31 stay as they are."""
    s = int(seed) & 0xFFFFFFFFFFFFFFFF
    return (s ^ (s >> 31) ^ (s >> 62)) & 0x7FFFFFFF


def body_variety(inputs: dict, *, seed: int, params: MotionParams) -> dict:
    """``inputs`` (:func:`body_inputs`) with every body's own motion drawn from (scene seed,
    body id) only: U times a log-normal factor of sigma ``speed_sigma`` (``tumbling_speed_sigma``
    for main regimes PT and TC), Omega times that and
    one of ``omega_sigma`` (mean-1 factors, exp(sigma n - sigma^2 / 2)), and ``variety`` (N, 4)
    float32: the amplitude, bank and wind lean (W) factors and the lean axis offset (rad,
    normal of sigma ``lean_axis_sigma``), and ``drift`` (N,) m/s, the flutter's signed drift
    speed (U times ``flutter_drift_sigma`` times a normal); all sigmas 0 leave U and Omega as
    they are and give (1, 1, 1, 0) and no drift. Computed in blocks of bodies on the cores
    this process may use (:func:`lightfall.streams.for_blocks`)."""
    ids = np.asarray(inputs["body_id"]).astype(np.int64)
    n = len(ids)
    seed = kernel_seed(seed)
    tumbling = np.isin(inputs["regime"], (2, 3))
    out = dict(inputs, speed=np.empty(n), omega=np.empty(n), variety=np.empty((n, 4), dtype=np.float32),
               drift=np.empty(n))

    def block(a, b):
        out["speed"][a:b], out["omega"][a:b], out["variety"][a:b], out["drift"][a:b] = _variety_block(
            ids[a:b], tumbling[a:b], inputs["speed"][a:b], inputs["omega"][a:b], seed=seed, params=params)

    for_blocks(block, n)
    return out


def _variety_block(ids, tumbling, speed, omega, *, seed: int, params: MotionParams):
    """:func:`body_variety` of some bodies (ids (n,), the folded ``seed``): their speed, omega,
    variety and drift."""
    n = len(ids)

    def normal(j):
        u1 = uniform(seed, ids, VARIETY_STREAM + 2 * j)
        u2 = uniform(seed, ids, VARIETY_STREAM + 2 * j + 1)
        return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * np.pi * u2)

    def lognormal(sigma, draw):
        return np.exp(sigma * draw - 0.5 * sigma * sigma)

    def factor(j, sigma):
        return lognormal(sigma, normal(j)) if sigma else np.ones(n)

    f_speed = np.ones(n)  # one normal, each body's factor of its own sigma
    sigmas = ((tumbling, params.tumbling_speed_sigma), (~tumbling, params.speed_sigma))
    if any(sigma for _, sigma in sigmas):
        draw = normal(0)
        for rows, sigma in sigmas:
            if sigma:
                f_speed[rows] = lognormal(sigma, draw[rows])
    speed = speed * f_speed
    omega = omega * f_speed * factor(1, params.omega_sigma)
    variety = np.column_stack([
        factor(2, params.amplitude_sigma), factor(3, params.bank_sigma), factor(4, params.lean_sigma),
        params.lean_axis_sigma * normal(5) if params.lean_axis_sigma else np.zeros(n),
    ]).astype(np.float32)
    drift = speed * params.flutter_drift_sigma * normal(6) if params.flutter_drift_sigma else np.zeros(n)
    return speed, omega, variety, drift


def constant_values(*, seed: int = 0, matrix=None, initial=None, params: MotionParams = MotionParams()) -> dict:
    """The fields of the kernels' :class:`~lightfall.kernels.motion.MotionConstants` on the
    host: ``seed`` (int), the Markov tables (``matrix``: an M x M upper-triangular stochastic
    matrix restricted to <= k per regime, or the name of a built-in chain, ``"regime"`` (the
    default: each regime's own chain) or ``"paper"`` (Table 1), see :func:`lightfall.physics.markov.chains`;
    ``initial``: over L1..LM, default SD; M = MOTION_COUNT) as float32 cumulative tables, the
    deviations c_i by the motion's value (float32, 0 unused) and ``params``' scalars (SI units)."""
    per_regime = markov.chains("regime" if matrix is None else matrix)
    p0 = markov.validate_initial(markov.DEFAULT_INITIAL if initial is None else initial)
    trans, init = markov.cdf_tables(per_regime, p0)
    dev = np.zeros(MOTION_COUNT + 1, dtype=np.float32)
    for m in Motion:
        dev[m] = params.deviation[m.name]
    return dict(
        seed=kernel_seed(seed),
        markov_cdf=trans.reshape(-1).astype(np.float32),
        initial_cdf=init.reshape(-1).astype(np.float32),
        deviation=dev,
        helical_epsilon=params.helical_epsilon,
        helical_k=params.helical_k,
        blend_fraction=params.blend_fraction,
        chaos_sigma=params.chaos_sigma,
        chaos_min=params.chaos_min,
        chaos_max=params.chaos_max,
        chaos_tumble_probability=params.chaos_tumble_probability,
        ground_height=params.ground_height,
        gravity=params.gravity,
        segment_rate_sigma=params.segment_rate_sigma,
        segment_amplitude_sigma=params.segment_amplitude_sigma,
        helical_rate=params.helical_rate,
        plane_walk=params.plane_walk,
        release_tilt=params.release_tilt,
        bank_limit_tan=float(np.tan(params.bank_limit)),
        bank_wobble=params.bank_wobble,
        glide_tilt=params.glide_tilt,
        settle_time=params.settle_time,
        settle_slide=params.settle_slide,
        settle_spin=params.settle_spin,
        settle_spin_max=params.settle_spin_max,
        transient=int(params.transient),
        transient_handover=params.transient_handover,
    )


def build_model(*, speed, omega=None, chord=None, regime, release_time=None, release_position=None, body_id=None,
                half_size=None, outline=None, seed: int = 0, database, matrix=None, initial=None, params: MotionParams = MotionParams(),
                device="cpu", group_bodies: bool | None = None, release_orientation=None, release_velocity=None,
                release_spin=None, jets=(), episode=None) -> Model:
    """A :class:`Model` from per-body arrays (SI units).

    ``speed`` U (N,) m/s; either ``omega`` (N,) rad/s or ``chord`` L (N,) m, with
    Omega = C_Omega U / L; ``regime`` main regime k (N,) 1..6; ``release_time`` (N,) s (default
    0); ``release_position`` (N, 3) m z-up (default origin); ``body_id`` (N,) global ids (default
    0..N-1); ``matrix`` a 6 x 6 upper-triangular stochastic matrix or a built-in chain's name
    (``"regime"``, the default, or ``"paper"``: :func:`lightfall.physics.markov.chains`);
    ``initial`` the initial distribution over L1..L6 (default SD); ``half_size`` (N, 2) m the
    outline's half extents along body x and y (default 0: a point) and ``outline`` (N,) its
    kind, :class:`lightfall.kernels.landing.Outline` (default box), for the ground contact.
    ``group_bodies`` (default: on
    a GPU) stores the bodies grouped by main regime, then release time (:func:`group_order`), so that a
    warp's 32 bodies mostly run the same primitive's code and are released together; the
    Model's ``body_order`` maps its slots back, and the Simulator's frames come in the order
    given here. A body's path depends only on its id, never on its slot.
    ``release_orientation`` (N, 4) xyzw (optional; NaN rows: the motion's own) is the pose a
    body is released in (a source instance's, a surface's), turning out into its motion's.
    ``release_velocity`` (N, 3) m/s and ``release_spin`` (N, 3) rad/s (optional; default at
    rest) are what a body starts its release transient with (lightfall.scene.launch), ``jets`` the
    carrier air's round jets (lightfall.scene.launch.JetConfig, in SI units, z up);
    ``episode`` (N, 2) the intermittent bodies' episode end probabilities (p_F, p_T)
    (:func:`lightfall.physics.regimes.intermittent`; default none: every body follows its chain)."""
    device = wp.get_device(device)
    b = body_inputs(speed=speed, omega=omega, chord=chord, regime=regime, release_time=release_time,
                    release_position=release_position, body_id=body_id, half_size=half_size, outline=outline,
                    params=params)
    if episode is not None:
        b["episode"] = np.broadcast_to(np.asarray(episode, dtype=np.float64), (len(b["speed"]), 2))
    b = body_variety(b, seed=seed, params=params)
    n = len(b["speed"])
    order = None
    if device.is_cuda if group_bodies is None else group_bodies:
        order = group_order(b["regime"], b["release_time"], b["release_position"])
    values = constant_values(seed=seed, matrix=matrix, initial=initial, params=params)
    check_database(database)
    pose = None
    if release_orientation is not None:
        q = np.broadcast_to(np.asarray(release_orientation, dtype=np.float64), (n, 4))
        given = np.all(np.isfinite(q), axis=1)
        if given.any():
            norm = np.linalg.norm(np.where(given[:, None], q, 0.0), axis=1)
            if np.any(given & ~(norm > 0.5)):
                raise LightfallError("bodies: release_orientation has a row that is not a unit quaternion (x, y, z, w)")
            q = np.where(given[:, None], q / np.where(norm > 0, norm, 1.0)[:, None], 0.0)
            q = q if order is None else q[order]
            pose = wp.array(np.ascontiguousarray(q, dtype=np.float32), dtype=wp.quat, device=device)

    c = kmotion.MotionConstants()
    for name, value in values.items():
        setattr(c, name, wp.array(value, dtype=float, device=device) if isinstance(value, np.ndarray) else value)
    # an outline reaches at most a + b below its reference point, a pile's body touches down at
    # most half a metre higher (thickness <= 1 m): beyond that the common step reads no outline
    reach = np.abs(np.asarray(b["half_size"], dtype=np.float64)).sum(axis=1) if n else np.zeros(1)
    c.reach_bound = float(reach.max()) + 1.0
    c.jets = kernel_jets(jets, device)
    # the intermittent bodies' episodes: without any, a splice reads no episode probabilities
    c.episodes = int("episode" in b and bool(np.any(np.asarray(b["episode"]) != 0)))
    moving = {}
    for name, a in (("velocity", release_velocity), ("spin", release_spin)):
        if a is not None:
            a = np.broadcast_to(np.asarray(a, dtype=np.float32), (n, 3))
            moving[name] = wp.array(np.ascontiguousarray(a if order is None else a[order]), dtype=wp.vec3,
                                    device=device)
    fields = {name: wp.array(np.ascontiguousarray(a), dtype=MODEL_BODY_FIELDS[name], device=device)
              for name, a in pack_bodies(b).items()}
    if order is not None:  # the slots' order, gathered on the device
        slots = wp.array(order, dtype=wp.int64, device=device)
        for name, a in fields.items():
            out = wp.empty_like(a)
            wp.launch(kmotion.gather_rows, dim=n, inputs=[a, slots], outputs=[out], device=device)
            fields[name] = out
    db = device_database(database, device)
    c.fixed_class = wp.zeros(4, dtype=wp.int32, device=device)
    wp.launch(kmotion.fixed_classes, dim=4, inputs=[db, c], outputs=[c.fixed_class], device=device)
    return Model(
        body_count=n, device=device,
        **fields,
        database=db,
        constants=c,
        host_database=database,
        body_order=order,
        body_release_orientation=pose,
        body_release_velocity=moving.get("velocity"),
        body_release_spin=moving.get("spin"),
    )


#: Release-time buckets of :func:`group_order`: with the 6 regimes, a 16-bit key.
GROUP_TIME_BUCKETS = 65536 // 6
#: The finest release-time bucket of :func:`group_order` (s): one step at 240 steps a second.
GROUP_TIME_QUANTUM = 1.0 / 240.0


#: Bits of :func:`release_cells`'s grid an axis (x, y, z): 64 x 64 x 16 cells over the release
#: points' box, a 16-bit key.
GROUP_CELL_BITS = (6, 6, 4)


def body_ranges(n: int, parts: int, align: int = 1) -> list[tuple[int, int]]:
    """``n`` bodies in at most ``parts`` contiguous ranges (a, b) of about the same size, every
    bound but the last a multiple of ``align`` (a warp's 32 bodies on a GPU), none empty."""
    bounds = (np.linspace(0, n, parts + 1) // align * align).astype(int)
    bounds[-1] = n
    bounds = np.unique(bounds)
    return list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))


def _spread_tables(bits: tuple) -> list[np.ndarray]:
    """Each axis's cell index -> its bits' places in the Z-order key: level by level from the
    lowest, x, y, z at each level an axis has."""
    places, k = [[] for _ in bits], 0
    for level in range(max(bits)):
        for axis, n in enumerate(bits):
            if level < n:
                places[axis].append(k)
                k += 1
    return [np.array([sum(((c >> b) & 1) << place for b, place in enumerate(places[axis]))
                      for c in range(1 << bits[axis])], dtype=np.uint16) for axis in range(len(bits))]


_SPREAD = _spread_tables(GROUP_CELL_BITS)


def release_cells(position: np.ndarray) -> np.ndarray:
    """Each release point's (N, 3 m) cell of a grid over the points' bounding box
    (GROUP_CELL_BITS), in Z order (N,) uint16: points near each other mostly get near keys, the
    horizontal finer than the vertical (where bodies land and what lies under them)."""
    p = np.asarray(position, dtype=np.float64)
    key = np.zeros(len(p), dtype=np.uint16)
    for axis in range(3 if len(p) else 0):
        x = p[:, axis]
        lo, hi = float(x.min()), float(x.max())
        if hi > lo:
            top = (1 << GROUP_CELL_BITS[axis]) - 1
            span = hi - lo
            if not np.isfinite(span):
                # a box wider than a float's largest: halved, which nothing then overflows
                f = (x / 2 - lo / 2) / (hi / 2 - lo / 2) * (top + 1)
            elif not np.isfinite((top + 1) / span):
                # a box narrower than a float's reciprocal (subnormal extents): each point's
                # fraction of it first, in [0, 1]
                f = (x - lo) / span * (top + 1)
            else:
                f = (x - lo) * ((top + 1) / span)
            cell = np.clip(f, 0, top).astype(np.int32)
            key |= _SPREAD[axis][cell]
    return key


def group_order(regime: np.ndarray, release_time: np.ndarray, release_position=None) -> np.ndarray | None:
    """The slots' order of bodies grouped (the GPU's default, :func:`build_model`): by main
    regime (1..6), then by release time in buckets of GROUP_TIME_QUANTUM s (coarser where the
    releases span more than GROUP_TIME_BUCKETS of them), ties by the release point's cell
    (``release_position`` (N, 3) m, :func:`release_cells`; none given: all one cell), then by
    index; None where that is the given order. Bodies released in the same step share a warp
    (its release path), and mostly bodies released near each other: they reach a terrain or a
    collider about together and where its BVH has the same nodes, and read the same wind cells.
    Two stable sorts of 16-bit keys, so that each is NumPy's radix sort (10^6 bodies in tens of
    ms, against a stable sort of the float times)."""
    n = len(regime)
    t = np.asarray(release_time, dtype=np.float64)
    t0 = float(t.min()) if n else 0.0
    span = float(t.max()) - t0 if n else 0.0
    quantum = max(GROUP_TIME_QUANTUM, span / (GROUP_TIME_BUCKETS - 1))
    bucket = np.minimum((t - t0) / quantum, GROUP_TIME_BUCKETS - 1).astype(np.int32)
    key = ((np.asarray(regime).astype(np.int32) - 1) * GROUP_TIME_BUCKETS + bucket).astype(np.uint16)
    order = np.arange(n, dtype=np.int64)
    if release_position is not None:
        order = np.argsort(release_cells(release_position), kind="stable").astype(np.int64)
    order = order[np.argsort(key[order], kind="stable")]
    return None if np.all(order == np.arange(n)) else order


def kernel_jets(jets, device) -> wp.array:
    """The kernels' array of :class:`~lightfall.kernels.transient.Jet` from ``jets``
    (lightfall.scene.launch.JetConfig: origin and direction z up, speed m/s, diameter m, start and
    duration s; may be empty)."""
    out = []
    for j in jets:
        k = Jet()
        k.origin = wp.vec3(*[float(x) for x in j.origin])
        d = np.asarray(j.direction, dtype=np.float64)
        k.direction = wp.vec3(*[float(x) for x in d / np.linalg.norm(d)])
        k.speed, k.diameter, k.start = float(j.speed), float(j.diameter), float(j.start)
        k.end = float(j.start + j.duration) if j.duration is not None else 3.0e38
        out.append(k)
    return wp.array(out, dtype=Jet, device=device) if out else wp.empty(0, dtype=Jet, device=device)


def _still_air(device) -> kmotion.WindInput:
    w = kmotion.WindInput()
    w.enabled = 0
    w.grid = wp.zeros((1, 1), dtype=wp.vec3, device=device)
    w.grid_now = w.grid
    w.origin = wp.vec2(0.0, 0.0)
    w.cell_size = 1.0
    w.reference_height = 1.0
    w.z0 = 0.3
    w.mean_speed = 0.0
    w.noise_amplitude = 0.0
    w.response_time = 0.0
    w.drag_lag = 0.0
    return w


def wind_input(wind, noise_amplitude: float = 0.0, response_time: float = 0.0) -> kmotion.WindInput:
    """The kernel's view of a :class:`lightfall.shot.wind.Wind` (its grid is shared, not copied)."""
    w = kmotion.WindInput()
    w.enabled = 1
    w.grid = wind.grid
    w.grid_now = wp.clone(wind.grid)
    w.origin = wp.vec2(*[float(x) for x in wind.origin])
    w.cell_size = float(wind.cell_size)
    w.reference_height = float(wind.reference_height)
    w.z0 = float(wind.z0)
    w.mean_speed = float(wind.mean_speed)
    w.noise_amplitude = float(noise_amplitude)
    w.response_time = float(response_time)
    w.drag_lag = 0.0
    return w


@dataclass
class FrameArrays:
    """One frame on the host (numpy), SI units, z up."""

    time: float  # s
    position: np.ndarray  # (N, 3) float32, m
    orientation: np.ndarray  # (N, 4) float32, quaternion (x, y, z, w)
    velocity: np.ndarray  # (N, 3) float32, m/s
    angular_velocity: np.ndarray  # (N, 3) float32, rad/s
    released: np.ndarray  # (N,) bool
    landed: np.ndarray  # (N,) bool
    motion: np.ndarray  # (N,) int8, primitive motion 1..6
    #: True: position, orientation and the rates are in a USD stage's axes and units (prepared on
    #: the device for the writer, lightfall.output.device), with orientation_h (N, 4) float16 and
    #: extent (E, 2, 3) float32 of each instancer.
    stage: bool = False
    orientation_h: np.ndarray | None = None
    extent: np.ndarray | None = None


class Simulator:
    """Advances every body of a :class:`Model`, one frame per :meth:`step`.

    ``fps`` frames per second; ``substeps`` kernel steps per frame; ``wind`` an optional
    :class:`lightfall.shot.wind.Wind` holding time 0 when given: the kernels blend linearly in time
    between the grids of each frame's start and end, then the wind advances one frame;
    ``noise_amplitude`` W (rad) of Eq. 19; ``response_time`` (s) of the optional lag of bodies
    behind the wind (0: the paper's instant response). ``use_graph`` captures each frame's
    launches as a CUDA graph (GPU only; default on there). ``cpu_threads`` (CPU only; default:
    the cores this process may use) splits the bodies into that many contiguous ranges, each
    launched from its own thread (Warp's CPU launches run one thread each and release the GIL);
    every body is computed the same way whatever the split, so results are bit-identical.
    ``options`` (keyword only) how the GPU builds and launches the advance kernel
    (:class:`~lightfall.simulation.types.LaunchOptions`: fast math, register cap, threads per block; the
    CPU ignores them). ``colliders`` (keyword only) a :class:`lightfall.shot.colliders.ColliderSet`:
    the terrain and collider meshes bodies land on (None: the flat ground only);
    ``wind_volume`` a :class:`lightfall.shot.wind.WindVolume` added to the wind (None: none);
    ``pile`` a :class:`lightfall.scene.pile.PileState`: landed bodies stack, moving colliders push
    them, the wind lifts them again (None: each rests alone; docs/design.md §15). A step is one
    launch over all bodies or, split (LaunchOptions.split), the common step's launch and the
    queued ones after it, on a GPU over LaunchOptions.overlap's ranges of bodies on streams of
    their own.
    Frames come in the order the bodies were given to :func:`build_model`, which may store them
    grouped (``model.body_order``); :attr:`state` is in the model's slots, and
    :meth:`body_values` reads one of its fields in the given order."""

    #: Fewest bodies per CPU thread worth a thread of its own.
    MIN_BODIES_PER_THREAD = 32768
    #: Bodies per launch of the gather of a grouped model's frame into the given order.
    GATHER_CHUNK = 1 << 18

    def __init__(self, model: Model, fps: float = 24.0, substeps: int = 1, wind=None, noise_amplitude: float = 0.0,
                 response_time: float = 0.0, use_graph: bool | None = None, cpu_threads: int | None = None, *,
                 options: LaunchOptions = LaunchOptions(), colliders=None, wind_volume=None, pile=None):
        if not (fps > 0) or substeps < 1:
            raise LightfallError(f"simulator: fps {fps} must be > 0 and substeps {substeps} >= 1")
        if not isinstance(options, LaunchOptions):
            raise LightfallError(f"simulator: options {options!r} is not allowed; allowed: a LaunchOptions")
        self.model = model
        #: Slot of each body in the order given to build_model (N,) int64 (the inverse of
        #: ``model.body_order``), or None when the model keeps that order.
        self.body_slot = None
        if model.body_order is not None:
            self.body_slot = np.empty_like(model.body_order)
            self.body_slot[model.body_order] = np.arange(model.body_count)
        self.device = model.device
        self.fps = float(fps)
        self.substeps = int(substeps)
        self.dt = 1.0 / (self.fps * self.substeps)
        self.wind = wind
        self.wind_input = _still_air(self.device) if wind is None else wind_input(wind, noise_amplitude, response_time)
        self.colliders = colliders
        self._colliders = (colliders or ColliderSet.none()).kernel_view(self.device)
        self.wind_volume = wind_volume
        #: The pile (lightfall.scene.pile.PileState) or None: landed bodies rest alone.
        self.pile = pile
        self._pile_off = PileState.off(self.device) if pile is None else None
        self._thickness = (wp.zeros(model.body_count, dtype=float, device=self.device) if pile is None
                           else pile.thickness)
        self._moving = None  # the moving meshes (lightfall.scene.pile.MovingColliders), brought to each step's time
        if colliders is not None and any(m is not None for m in colliders.motions):
            start = pile.start_frame if pile is not None else self.collider_start_frame
            self._moving = MovingColliders(colliders, self._colliders, start_frame=start, fps=self.fps)
        self._volume = WindVolume.kernel_off(self.device) if wind_volume is None else wind_volume.kernel_view(self.device)
        if wind_volume is not None and wind is None:
            self.wind_input.enabled = 1  # the still-air grid (zero) carries the volume's drift
        if model.constants.transient:
            self.wind_input.drag_lag = 1.0 / model.constants.gravity  # each body's own lag U / g to the wind
        if wind is not None:
            wind.advance(1.0 / self.fps)  # the shared grid holds each frame's end; grid_now its start
        #: The user's meshes or wind volume: the advance kernel's shot variant (else the flat ground's).
        self.shot = colliders is not None or wind_volume is not None
        # the step's kernels, launched one after the other (two: the split step; a shot's is
        # queued or one launch)
        split = options.step_split(self.device.is_cuda, wind is not None, self.shot)
        if self.shot and split == "mark":  # (the marked split is the one launch in a shot)
            split = "none"
        # (the split "ahead" keeps the rest of a step whose splices it committed)
        self.state = State.allocate(model.body_count, self.device, pending=split == "ahead")
        self.frame = 0
        self._ranges = [(0, model.body_count)]
        self._pool = None
        if self.device.is_cpu:
            threads = available_cores() if cpu_threads is None else int(cpu_threads)
            if threads < 1:
                raise LightfallError(f"cpu_threads: {cpu_threads!r} must be >= 1")
            parts = max(1, min(threads, model.body_count // self.MIN_BODIES_PER_THREAD))
            if parts > 1:
                self._ranges = body_ranges(model.body_count, parts)
                self._pool = ThreadPoolExecutor(parts, thread_name_prefix="lightfall-cpu")
                weakref.finalize(self, self._pool.shutdown, wait=False)
        #: LaunchOptions.overlap's streams on a GPU (the splices', at a higher priority, the
        #: common step's, and each range's queued launches' one of its own), else None: every
        #: launch on the device's stream.
        self._streams = None
        if split == "ahead" and options.overlap > 1 and self._pool is None:
            # the splices of one range beside the common step of the range before (on a GPU; the
            # CPU's one thread takes the ranges in turn)
            self._ranges = body_ranges(model.body_count, options.overlap, 32 if self.device.is_cuda else 1)
            if self.device.is_cuda and len(self._ranges) > 1:
                self._streams = (wp.Stream(self.device, priority=-1), wp.Stream(self.device),
                                 [wp.Stream(self.device) for _ in self._ranges])
        # the kernels' view of all bodies and of each range (a CPU thread's, or
        # LaunchOptions.overlap's; views of the State)
        self._all_bodies = self._bodies(0, model.body_count)
        self._range_bodies = [self._bodies(a, b) for a, b in self._ranges]
        if pile is not None:  # the pile's records made now: none allocated inside a graph's capture
            for a in sorted({0, *(a for a, _ in self._ranges)}):
                pile.view(a)
        self.use_graph = self.device.is_cuda if use_graph is None else bool(use_graph and self.device.is_cuda)
        #: How the GPU builds and launches the advance kernel (fixed at construction).
        self.options = options
        cap = options.register_cap(self.shot)
        uncapped = not cap or not options.rest_register_cap(self.shot)  # a launch of the step uncapped
        if self.shot and self.device.is_cuda and uncapped and options.block_dim > SHOT_BLOCK_DIM:
            raise LightfallError(f"options.block_dim: {options.block_dim} is not allowed with colliders or a wind "
                                 f"volume and no register cap; allowed: at most {SHOT_BLOCK_DIM} (the shot kernel "
                                 "takes about 204 registers a thread), or a max_registers cap")
        parts = kmotion.SPLIT_PARTS[split]
        if colliders is not None and len(colliders.meshes) > 0 and parts[-1] in kmotion.NEAR_PARTS:
            # the steps near a mesh in a launch of their own before the rest's
            parts = parts[:-1] + (kmotion.NEAR_PARTS[parts[-1]], parts[-1])
        if wind is not None or wind_volume is not None:
            # the common step's kernel with the wind's code, which samples a wind volume too
            # (without either: the smaller one)
            parts = tuple(part + "_wind" if part in kmotion.WIND_PARTS else part for part in parts)
        #: The split "ahead": its first launch (the splices committed ahead, over the bodies the
        #: step before queued for it), (threads per block, threads) of it, and its queue and
        #: count a range, the frames' and the motion samples' probe's (sample_ahead: other
        #: steps, other splices due); else None.
        self._ahead = None
        rest_cap = options.rest_register_cap(self.shot)
        near_cap = options.near_register_cap(self.shot)

        def part_cap(part: str) -> int:
            # a later launch's cap: the steps near a mesh their own, the others the rest's
            return near_cap if part.startswith("near") else rest_cap

        def queue_threads(part: str, cap: int) -> tuple[int, int]:
            # (threads per block, threads) of a launch over a queue (its kernel's registers, or the cap)
            registers = QUEUED_REGISTERS.get(part, UNCAPPED_REGISTERS)
            return queued_launch(min(registers, cap or registers), options.block_dim,
                                 self.device.sm_count if self.device.is_cuda else 1)

        def queue() -> tuple[wp.array, wp.array]:
            # a queue of body indices and its two counts a range
            return (wp.zeros(model.body_count, dtype=wp.int32, device=self.device),
                    wp.zeros(2 * max(len(self._ranges), 1), dtype=wp.int32, device=self.device))

        if parts[0] == "ahead":
            splice_cap = rest_cap
            if options.rest_max_registers is None:
                splice_cap = AHEAD_SPLICE_REGISTER_CAP  # the splices' kernel (flat ground and shot)
            self._ahead = (kmotion.advance_kernel(options.fast_math, splice_cap, self.shot, "ahead"),
                           queue_threads("ahead", splice_cap), {probe: queue() for probe in (False, True)})
            parts = parts[1:]
            if options.max_registers is None and wind is None and wind_volume is None:
                cap = AHEAD_REGISTER_CAP  # its common kernel in still air (flat ground or shot), where spliced bodies end their steps too
        self._advance = [kmotion.advance_kernel(options.fast_math, cap if k == 0 else part_cap(part), self.shot, part)
                         for k, part in enumerate(parts)]
        # a queued split's queues of body indices and their two counts a range (the steps
        # near a mesh from the range's end, the rest from its start: lightfall.kernels.motion.enqueue):
        # the first launch's, and with the splices apart the second's; each later launch takes
        # one (and the splices' fills the next: _queue_takes)
        self._queues = []
        self._queue_threads = []
        self._queue_takes = []
        if parts[-1] in ("queued", "queued_ahead"):
            for part in parts[1:]:
                m = self._queue_takes[-1][-1] if self._queue_takes else 0
                self._queue_takes.append((m, m + 1) if part.startswith("spliced") else (m,))
            self._queues = [queue() for _ in range(self._queue_takes[-1][-1] + 1)]
            #: (threads per block, threads) of each queued launch: as many threads as a GPU's
            #: multiprocessors hold at once at the kernel's registers (each thread then takes
            #: every stride-th queued body); the CPU counts as one multiprocessor, which runs the
            #: same loop.
            self._queue_threads = [queue_threads(part, part_cap(part)) for part in parts[1:]]
        #: The near launch's place among the later launches and what sorts its queue by place
        #: (LaunchOptions.sort_near: _sort_near), else None.
        self._near_sort = None
        near = [n for n, part in enumerate(parts[1:]) if part.startswith("near")]
        if near and options.sorts_near(self.device.is_cuda):
            self._near_sort = self._near_sorter(near[0], model.body_count, queue_threads("near_sort", 0))
        self._graph = None
        self._staging = None  # reused host buffers of frame_to_host (pinned on a GPU)
        self._gathered = None  # reused device buffers of a frame in the model's order
        self._slot_array = None
        self._probe = None  # the copy of the state that sample_ahead advances
        #: Frames advanced so far (1,) int32, on the device: the kernels' clock.
        self.clock = wp.zeros(1, dtype=wp.int32, device=self.device)
        # every body begins on its CPU thread's range (on a GPU in one launch), as it steps
        begin = [(wp.launch, kmotion.begin_bodies, b - a, self._release(a, b), bodies)
                 for (a, b), bodies in zip(self._ranges, self._range_bodies)]
        if self._pool is None:
            for launch, kernel, dim, release, bodies in begin:
                launch(kernel, dim=dim, device=self.device, inputs=[bodies, release, model.database, model.constants])
        else:
            for f in [self._pool.submit(launch, kernel, dim=dim, device=self.device,
                                        inputs=[bodies, release, model.database, model.constants])
                      for launch, kernel, dim, release, bodies in begin]:
                f.result()

    def _near_sorter(self, n: int, body_count: int, threads: tuple[int, int]) -> "NearSort":
        """What :meth:`_sort_near` sorts with: a grid of NEAR_SORT_SIDE cells a side over the
        box of the meshes, its counts and their starts a range, the kept bodies and ranks,
        its launches' (threads per block, threads)."""
        lower = np.min([lo[:2] for lo, _ in self.colliders.boxes], axis=0)
        upper = np.max([hi[:2] for _, hi in self.colliders.boxes], axis=0)
        extent = max(float(np.max(upper - lower)), 1.0e-3)
        cells = kmotion.NEAR_SORT_CELLS * max(len(self._ranges), 1)
        return NearSort(
            launch=n, origin=wp.vec2(float(lower[0]), float(lower[1])), inv_cell=kmotion.NEAR_SORT_SIDE / extent,
            counts=wp.zeros(cells, dtype=wp.int32, device=self.device),
            starts=wp.zeros(cells, dtype=wp.int32, device=self.device),
            body=wp.zeros(body_count, dtype=wp.int32, device=self.device),
            rank=wp.zeros(body_count, dtype=wp.int32, device=self.device),
            temp=[wp.empty(wp.utils.array_scan_temp_storage_size(kmotion.NEAR_SORT_CELLS, wp.int32, self.device),
                           dtype=wp.uint8, device=self.device) for _ in self._ranges],
            block=threads[0], threads=threads[1])

    def _sort_near(self, k: int, a: int, b: int, bodies, queue: tuple) -> None:
        """The steps near a mesh in range ``k`` (bodies a .. b-1; ``queue``, the near
        launch's queue and its counts) sorted by kind and place (a counting sort:
        lightfall.kernels.motion.near_cells, a prefix sum, near_scatter)."""
        ns, m = self._near_sort, kmotion.NEAR_SORT_CELLS
        count, start = ns.counts[k * m:(k + 1) * m], ns.starts[k * m:(k + 1) * m]
        count.zero_()
        stride = max(min(b - a, ns.threads), 1)
        inputs = [bodies, *queue, ns.origin, ns.inv_cell]
        wp.launch(kmotion.near_cells, dim=stride, device=self.device,
                  inputs=inputs + [count, ns.body[a:b], ns.rank[a:b], stride], block_dim=ns.block)
        wp.utils.array_scan(count, start, inclusive=False, temp_storage=ns.temp[k])
        wp.launch(kmotion.near_scatter, dim=stride, device=self.device,
                  inputs=inputs + [start, ns.body[a:b], ns.rank[a:b], stride], block_dim=ns.block)

    def _release(self, a: int, b: int) -> kmotion.Release:
        """The kernels' :class:`~lightfall.kernels.motion.Release` of the bodies a .. b-1 (views;
        the optional arrays, which may be shorter than the bodies, cut to the rows they have)."""
        m = self.model

        def rows(arr, dtype, none: int = 0):
            if arr is None:
                return wp.zeros(none, dtype=dtype, device=self.device)
            n = arr.shape[0]
            return arr if (a, b) == (0, m.body_count) else arr[min(a, n):min(b, n)]

        release = kmotion.Release()
        release.body_id, release.regime = rows(m.body_id, wp.int32), rows(m.body_regime, wp.int32)
        release.position = rows(m.body_release_position, wp.vec3)
        release.orientation = rows(m.body_release_orientation, wp.quat, 1)  # (a zero row: none)
        release.velocity = rows(m.body_release_velocity, wp.vec3)
        release.spin = rows(m.body_release_spin, wp.vec3)
        return release

    @property
    def time(self) -> float:
        """Simulated time (s) at the end of the last frame."""
        return self.frame / self.fps

    def _launch_frame(self) -> None:
        if self.pile is not None:
            self.pile.build()
        for k in range(self.substeps):
            self._launch_substep(k)
            if self.pile is not None:
                self.pile.commit()
        wp.launch(kmotion.tick, dim=1, device=self.device, inputs=[self.clock])
        if self.wind is not None:
            # the frame's end becomes the next frame's start; the shared grid moves on a frame
            wp.copy(self.wind_input.grid_now, self.wind.grid)
            self.wind.advance(1.0 / self.fps)  # device clock: graph-safe

    def _bodies(self, a: int, b: int, state: State | None = None) -> kmotion.Bodies:
        """The kernels' view of the bodies a .. b-1 (views of the per-body arrays; of ``state``,
        default :attr:`state`)."""
        m, s = self.model, state or self.state
        whole = a == 0 and b == m.body_count
        bodies = kmotion.Bodies()
        for name in kmotion.Bodies.vars:  # the Model's body_<name> arrays, else the State's <name>
            if name == "thickness":  # the pile's (its contact half a thickness above the ground), else 0
                arr = self._thickness
            else:
                arr = getattr(m, f"body_{name}") if hasattr(m, f"body_{name}") else getattr(s, name)
            setattr(bodies, name, arr if whole or arr.shape[0] == 0 else arr[a:b])  # (no rows: unused)
        return bodies

    def _advance_inputs(self, substep: int, bodies: kmotion.Bodies, substeps: int | None = None,
                        write_output: bool | None = None, first: int = 0, probe: bool = False) -> list:
        """The advance kernels' inputs for one substep (of ``substeps`` a frame, default the
        simulator's; the output rates written on the frame's last one unless ``write_output``)
        of the bodies from slot ``first`` (``probe``: sample_ahead's, which leaves the pile alone)."""
        m = self.model
        substeps = self.substeps if substeps is None else substeps
        launch = kmotion.Launch()
        launch.clock, launch.substep, launch.substeps = self.clock, int(substep), int(substeps)
        launch.dt = float(1.0 / (self.fps * substeps)) if substeps != self.substeps else float(self.dt)
        launch.write_output = int(substep == substeps - 1 if write_output is None else write_output)
        pile = self._pile_off
        if self.pile is not None:
            pile = self.pile.view(first, probe)
        inputs = [bodies, m.database, m.constants, self.wind_input, launch, pile]
        return inputs + [self._colliders, self._volume] if self.shot else inputs

    def _launch_substep(self, substep: int, substeps: int | None = None, write_output: bool | None = None,
                        probe: bool = False) -> None:
        whole, parts = (self._probe_all, self._probe_ranges) if probe else (self._all_bodies, self._range_bodies)
        if self._moving is not None:
            self._moving.launch(self.clock, substep, self.substeps if substeps is None else substeps)
        if len(self._ranges) == 1:
            self._launch_advance(0, 0, self.model.body_count,
                                 self._advance_inputs(substep, whole, substeps, write_output, 0, probe), probe)
            return
        inputs = [self._advance_inputs(substep, bodies, substeps, write_output, a, probe)
                  for (a, _), bodies in zip(self._ranges, parts)]
        if self._streams is not None:
            self._launch_overlapped(inputs, probe)
        elif self._pool is None:  # (LaunchOptions.overlap on the CPU's one thread: the ranges in turn)
            for k, (a, b) in enumerate(self._ranges):
                self._launch_advance(k, a, b, inputs[k], probe)
        else:
            for f in [self._pool.submit(self._launch_advance, k, a, b, inputs[k], probe)
                      for k, (a, b) in enumerate(self._ranges)]:
                f.result()

    def _launch_overlapped(self, inputs: list, probe: bool) -> None:
        """The step over LaunchOptions.overlap's ranges (``inputs`` each one's) on streams
        forked from the device's and joined to it again: each range's splices on the first
        (:meth:`_launch_splices`), its common step on the second once they are done
        (:meth:`_launch_advance`), its queued launches (the steps near a mesh, the rest:
        latency-bound, whatever their count) on one of the range's own after that
        (:meth:`_launch_queued`), so that the next ranges' splices and common steps and the
        other ranges' queued launches run beside them. In a frame's capture the chains become
        branches of its graph."""
        main = wp.get_stream(self.device)
        splices, steps, queued = self._streams
        for stream in (splices, steps, *queued):
            stream.wait_stream(main)
        for k, (a, b) in enumerate(self._ranges):
            with wp.ScopedStream(splices, sync_enter=False):
                ahead = self._launch_splices(k, a, b, inputs[k], probe)
            steps.wait_stream(splices)
            with wp.ScopedStream(steps, sync_enter=False):
                self._launch_advance(k, a, b, inputs[k], probe, ahead)
        for stream in (splices, steps, *queued):
            main.wait_stream(stream)

    def _launch_splices(self, k: int, a: int, b: int, inputs: list, probe: bool) -> list:
        """The split "ahead"'s first launch over the bodies a .. b-1 (range ``k``): the splices
        the step before queued, committed; its queue and count zeroed for the step's launches
        to queue the next ones. Returns the queue's views the later launches take."""
        kernel, (block, threads), ahead_queues = self._ahead
        queue, count = ahead_queues[probe]
        ahead = [queue[a:b], count[2 * k:2 * k + 2]]
        stride = max(min(b - a, threads), 1)
        wp.launch(kernel, dim=stride, device=self.device, inputs=inputs + ahead + [stride], block_dim=block)
        ahead[1].zero_()
        return ahead

    def _launch_advance(self, k: int, a: int, b: int, inputs: list, probe: bool = False,
                        ahead: list | None = None) -> None:
        """The step's kernels over the bodies a .. b-1 (range ``k``; ``probe``: a step of
        sample_ahead's), one after the other; under the split "ahead" its splices first, unless
        ``ahead`` (:meth:`_launch_splices`'s views) says they were launched already."""
        if not self._queues:
            for kernel in self._advance:
                wp.launch(kernel, dim=b - a, device=self.device, inputs=inputs, block_dim=self.options.block_dim)
            return
        queues = [(queue[a:b], queued[2 * k:2 * k + 2]) for queue, queued in self._queues]
        for _, queued in queues:
            queued.zero_()
        if ahead is None:
            ahead = [] if self._ahead is None else self._launch_splices(k, a, b, inputs, probe)
        wp.launch(self._advance[0], dim=b - a, device=self.device, inputs=inputs + list(queues[0]) + ahead,
                  block_dim=self.options.block_dim)
        if self._streams is not None and len(self._advance) > 1:
            # (LaunchOptions.overlap: the queued launches on the range's own stream, beside the
            # next ranges' common steps and the other ranges' queued launches)
            self._streams[2][k].wait_stream(self._streams[1])
            with wp.ScopedStream(self._streams[2][k], sync_enter=False):
                self._launch_queued(k, a, b, inputs, queues, ahead)
            return
        self._launch_queued(k, a, b, inputs, queues, ahead)

    def _launch_queued(self, k: int, a: int, b: int, inputs: list, queues: list, ahead: list) -> None:
        """The step's later launches over range ``k`` (bodies a .. b-1): each takes the queue the
        one before it filled (the splices' fills the next), the near launch's sorted first."""
        for n, kernel in enumerate(self._advance[1:]):
            if self._near_sort is not None and n == self._near_sort.launch:
                self._sort_near(k, a, b, inputs[0], queues[self._queue_takes[n][0]])
            block, threads = self._queue_threads[n]
            stride = max(min(b - a, threads), 1)
            wp.launch(kernel, dim=stride, device=self.device,
                      inputs=inputs + [x for m in self._queue_takes[n] for x in queues[m]] + [stride] + ahead,
                      block_dim=block)

    #: USD time code of frame 0 for moving colliders without a pile.
    collider_start_frame = 1.0

    #: Steps per frame of the sub-frame probe: quarter frames at least (the shutter's offsets).
    PROBE_DIVISIONS = 4

    def sample_ahead(self, fractions, prep=None) -> list["FrameArrays"]:
        """The bodies simulated on from the current frame to the times frame + f for each
        fraction ``f`` in ``fractions`` (increasing, in (0, 1), multiples of 1 / 4), without
        moving the simulation: a copy of the state advances in steps of 1 / (M fps),
        M = lcm(4, substeps) (the simulator's own steps where substeps is a multiple of 4), the
        wind blended in time between the frame's grids as in the frame's own steps, the rates
        output at each f. The frames come in the order given to build_model (prepared for a
        stage by ``prep``, a :class:`lightfall.output.device.DeviceFrames`, when given)."""
        m = math.lcm(self.PROBE_DIVISIONS, self.substeps)
        steps = [round(f * m) for f in fractions]
        if any(not (0 < k < m) or abs(k - f * m) > 1e-9 for k, f in zip(steps, fractions)) or steps != sorted(steps):
            raise LightfallError(f"sample_ahead: fractions {list(fractions)} must increase inside (0, 1) in "
                                 f"multiples of 1/{self.PROBE_DIVISIONS}")
        if self._probe is None:
            self._probe = State.allocate(self.model.body_count, self.device, pending=self._ahead is not None)
            self._probe_all = self._bodies(0, self.model.body_count, self._probe)
            self._probe_ranges = [self._bodies(a, b, self._probe) for a, b in self._ranges]
        for name, a in vars(self.state).items():
            wp.copy(getattr(self._probe, name), a)
        if self._ahead is not None:
            self._ahead[2][True][1].zero_()  # (the probe's steps find their own splices due)
        out, done = [], 0
        for k in steps:
            for j in range(done, k):
                self._launch_substep(j, m, write_output=j == k - 1, probe=True)
            done = k
            if prep is not None:
                frame = self._stage_frame(prep.frame(self._probe, copy=True))
            else:
                host = self._host_arrays(pinned=False)
                self._copy_frame(host, self._probe)
                wp.synchronize_device(self.device)
                frame = self._frame({name: a.numpy() for name, a in host.items()})
            frame.time = (self.frame + k / m) / self.fps
            out.append(frame)
        return out

    def step(self) -> None:
        """Advance one frame (``substeps`` kernel steps)."""
        first = self.use_graph and self._graph is None
        if first:
            try:
                with wp.ScopedCapture(device=self.device) as capture:
                    self._launch_frame()
                self._graph = capture.graph
            except RuntimeError as e:  # a capture records and runs nothing: the frame is still to step
                self._no_graphs(e)
        if self.use_graph:
            try:
                wp.capture_launch(self._graph)
            except RuntimeError as e:
                if not first:
                    raise
                # the first launch instantiates the graph; one the driver refuses ran nothing
                self._no_graphs(e)
        if not self.use_graph:
            self._launch_frame()
        self.frame += 1

    def _no_graphs(self, error: Exception) -> None:
        warnings.warn(f"lightfall: a frame could not be captured as a CUDA graph ({error}); "
                      "stepping without graphs", RuntimeWarning, stacklevel=3)
        self.use_graph, self._graph = False, None

    def run(self, frames: int) -> None:
        for _ in range(frames):
            self.step()

    #: The State fields a frame copies to the host.
    FRAME_FIELDS = ("position", "orientation", "velocity", "angular_velocity", "flags")

    def _copy_frame(self, host: dict, state: State | None = None) -> None:
        """Copy :attr:`FRAME_FIELDS` of ``state`` (default :attr:`state`) into the host arrays
        ``host`` (name -> wp.array), in the order the bodies were given: a grouped model's frame
        is gathered on the device in chunks of :attr:`GATHER_CHUNK` bodies (fixed scratch
        memory, whatever the count)."""
        s = state or self.state
        fields = {name: getattr(s, name) for name in self.FRAME_FIELDS}
        if self.body_slot is None:
            for name, a in fields.items():
                wp.copy(host[name], a)
            return
        n = self.model.body_count
        if self._gathered is None:
            chunk = min(n, self.GATHER_CHUNK)
            self._gathered = {name: wp.empty(chunk, dtype=a.dtype, device=self.device) for name, a in fields.items()}
            self._slot_array = wp.array(self.body_slot.astype(np.int32), dtype=wp.int32, device=self.device)
        chunk = self._gathered["position"].shape[0]  # the scratch's size, whatever GATHER_CHUNK is now
        for j0 in range(0, n, chunk):
            m = min(chunk, n - j0)
            wp.launch(kmotion.gather_frame, dim=m, device=self.device, inputs=[self._slot_array, j0, *fields.values()],
                      outputs=list(self._gathered.values()))
            for name, a in self._gathered.items():
                wp.copy(host[name], a, dest_offset=j0, src_offset=0, count=m)

    def _host_arrays(self, pinned: bool) -> dict:
        s = self.state
        return {name: wp.empty(getattr(s, name).shape, dtype=getattr(s, name).dtype, device="cpu", pinned=pinned)
                for name in self.FRAME_FIELDS}

    def frame_to_host(self, prep=None) -> FrameArrays:
        """The current frame in host buffers that the next call overwrites (pinned memory on a
        GPU, so the device-to-host copies run at the link's speed, not through pageable
        staging): for a loop that consumes each frame before the next, as the run loop's
        writer does (it copies them into USD arrays or its shared-memory ring). Position,
        orientation and velocities are views of those buffers; keep a frame with
        :meth:`frame_arrays` instead. Bodies in the order given to build_model. With ``prep`` (a
        :class:`lightfall.output.device.DeviceFrames`) the frame is prepared for a stage on the
        device and copied from there (FrameArrays.stage)."""
        if prep is not None:
            return self._stage_frame(prep.frame(self.state, copy=False))
        if self._staging is None:
            self._staging = self._host_arrays(pinned=self.device.is_cuda)
        self._copy_frame(self._staging)
        wp.synchronize_device(self.device)
        return self._frame({name: a.numpy() for name, a in self._staging.items()})

    def frame_arrays(self) -> FrameArrays:
        """The current frame, copied to the host (never a view of device memory, which on the
        CPU backend ``numpy()`` would return). Bodies in the order given to build_model."""
        host = self._host_arrays(pinned=False)
        self._copy_frame(host)
        wp.synchronize_device(self.device)
        return self._frame({name: a.numpy() for name, a in host.items()})

    def body_values(self, name: str) -> np.ndarray:
        """A copy of the :class:`State` field ``name`` (or a field of its segment record:
        State.values) on the host, bodies in the order given to build_model (:attr:`state`
        holds them in the model's slots)."""
        a = self.state.values(name)
        return a.copy() if self.body_slot is None else a[self.body_slot]

    def _stage_frame(self, host: dict) -> FrameArrays:
        """FrameArrays of a frame prepared for a stage (lightfall.output.device.DeviceFrames)."""
        frame = self._frame(host)
        frame.stage, frame.orientation_h, frame.extent = True, host["orientation_h"], host["extent"]
        return frame

    def _frame(self, host: dict) -> FrameArrays:
        """FrameArrays of the host copies of :attr:`FRAME_FIELDS` (flags decoded)."""
        flags = host["flags"]
        return FrameArrays(time=self.time, position=host["position"], orientation=host["orientation"],
                           velocity=host["velocity"], angular_velocity=host["angular_velocity"],
                           released=(flags & BodyFlags.RELEASED) != 0, landed=(flags & BodyFlags.LANDED) != 0,
                           motion=(flags & BodyFlags.STATE_MASK).astype(np.int8))
