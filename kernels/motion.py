"""Motion synthesis kernels: every body advanced in parallel (paper Sects. 4.3, 5, 6.2).

One thread per body. A body is always inside one *segment* of a primitive motion:

- planar motions (SD excepted: PT, TC, PF) play a trajectory-database segment in the vertical
  plane of azimuth phi: in-plane offset s -> s (cos phi, sin phi), tilt theta about the
  horizontal axis normal to that plane;
- rose motions (SD, TH, PS) follow Eq. 7, x = A_e cos psi (1 + eps sin k psi), y = A_e sin psi (...),
  z = h - U t with psi = psi0 + spin tau, banking toward the centre, heading along the path.

tau = Omega t is the segment's own time. At every segment boundary (tau >= duration) the body
takes one Markov step (its main regime's chain, lightfall.physics.markov) and the trajectory-search
tree picks the next segment: PF alternates glide sides, PT keeps its side with tumbling
half-turns, TC draws side, kind and scale r at random. Every body has its own motion: the
Model's per-body U, Omega and factors (Model.body_motion, body_variety: amplitude, bank, wind lean), and each
new segment draws its own Omega factor (State.segment's segment_rate; TH and PS also run at
helical_rate), its own amplitude factor and, between planar segments, a turn of the vertical
plane (a random walk of phi); a body is released from a random tilt that turns out into its
first segment (FLAG_SLERP). Splices are C1 in position: the position is the
segment's origin (segment_origin) plus the still-air offset from it at tau; a segment that ends
hands the point where it ended on as the next one's origin less that one's own offset at tau = 0
(continuous by construction; the wind's drift moves the origin), and the velocity jump between
the old segment's end and the new one's start is blended out exponentially (blend_velocity). A
step evaluates the path once per segment it meets (still_eval): the common step at its end, a
splicing step also at the old segment's end. Orientation is continuous: a tilt offset that
decays for planar -> planar splices, and for changes between planar and rose motions a
rotation offset from the new segment's own orientation that turns out about a fixed axis over
the blend window. A frame's angular velocity is the orientation's instantaneous rate, from the
same formulas (never a difference over the step, which would alias rotations of more than pi a
step).

Wind (Sect. 6.2): p1 = p0 + u(p0) dt + (p' - p0), with p0 the step's start and u sampled
bilinearly from the shared grid and scaled to the body's height by Eq. 18; the orientation
turns by W N(t) (Eq. 19) about the horizontal axis normal to the local wind.

Landing (lightfall.kernels.landing): the body touches down when the lowest point of its
outline reaches the ground, found within the step, then settles flat on the side it lands on;
on the user's terrain and colliders the same against each surface's tangent plane
(docs/design.md §13).

Every random draw comes from the body's own PCG state, seeded by (seed, body id), or, for the
Model's per-body factors, from the population's hash of (seed, body id): a body's path does not
depend on the batch it is in or its place in the arrays.

Release transient (lightfall.kernels.transient): a released body first relaxes by drag from
the velocity it is released with, then its first segment starts where it is, like a splice's
(:func:`path_step`: BodyFlags.TRANSIENT).

The step is one kernel, :func:`advance_kernel`, built per set of CUDA options (fast math, a
register cap) and for the flat ground or the user's shot (meshes, a wind volume) in a module of
its own; the flag bits are :mod:`lightfall.kernels.flags`. The common step (a flying body whose
step ends inside its segment: :func:`flying_step`) comes first, every other step
(:func:`advance_rest`) after; on the flat ground the two may also run as two launches
(lightfall.simulation.types.LaunchOptions.split), so that the common step's kernel stays small.
"""

import functools
from typing import Any

import warp as wp

from lightfall.kernels.flags import (
    FLAG_LANDED,
    FLAG_RELEASED,
    FLAG_SETTLING,
    FLAG_SIDE,
    FLAG_SLERP,
    FLAG_STATE_MASK,
    FLAG_TRANSIENT,
    FLAG_DEFERRED,
    FLAG_AHEAD,
    KIND_FLUTTER,
    KIND_TUMBLE,
    MOTION_COUNT,
    MOTION_PF,
    MOTION_PS,
    MOTION_PT,
    MOTION_SD,
    MOTION_TC,
    MOTION_TH,
    REGIME_SHIFT,
)
from lightfall.kernels.landing import (
    RESPONSE_REMOVE,
    RESPONSE_SETTLE,
    Colliders,
    Contact,
    NoColliders,
    QueryColliders,
    SettlePose,
    clear_of_colliders,
    contact_fraction,
    find_contact,
    heading_turn,
    is_steep,
    mesh_count,
    outline_depth,
    outline_support,
    pack_normal,
    PUSH_DONE,
    PushProgress,
    push_out_from,
    rest_push_budget,
    settle_pose,
    settle_pose_on,
    under_shadow,
    unpack_normal,
    wind_exposure,
)
from lightfall.kernels.pile import Hop, PileInput, flying_push, leave_pile, near_moving, pile_settle, resting_step
from lightfall.kernels.regime import episode_next, offset_negligible, offset_pose, offset_rate, offset_window
from lightfall.kernels.transient import Jet, transient_begin, transient_lag, transient_step
from lightfall.kernels.wind import (
    NoVolume,
    VolumeWind,
    height_scale,
    height_scale_slope,
    volume_enabled,
    volume_wind,
    wind_bilinear,
    wind_bilinear_slopes,
    wind_cell,
)

# forward only (no adjoints: nothing differentiates through motion synthesis): smaller, faster code
wp.set_module_options({"enable_backward": False})

PI = wp.constant(3.14159265358979)
#: Most segment boundaries one body crosses in one step (a step longer than that many segments
#: ends the segment it is in at its duration).
MAX_SPLICES_PER_STEP = wp.constant(64)

#: A trajectory-database sample as the kernels read it: (s, z, ds, dz, theta, dtheta, 0, 0).
SampleRecord = wp.types.vector(length=8, dtype=wp.float32)


@wp.struct
class Database:
    """The packed trajectory database (lightfall.physics.database), as the kernels receive it."""

    samples_per_segment: int
    segment_count: int
    class_count: int
    # (T,) one 32-byte record (one memory sector) per sample: (s, z) over the length scale l,
    # d(s, z)/dtau, theta (rad), dtheta/dtau (rad per unit tau), 2 unused
    samples: wp.array(dtype=SampleRecord)
    segment_scale: wp.array(dtype=wp.vec2)  # (S,) (duration in tau, descent rate -dz/dtau)
    segment_kind: wp.array(dtype=wp.int32)  # (S,) 0 flutter, 1 tumble
    segment_mirror: wp.array(dtype=wp.int32)  # (S,) the same glide to the other side
    class_member_start: wp.array(dtype=wp.int32)  # (C+1,)
    class_members: wp.array(dtype=wp.int32)  # (S,)
    class_centroid: wp.array(dtype=wp.vec2)  # (C,)
    class_kind: wp.array(dtype=wp.int32)  # (C,)
    class_side: wp.array(dtype=wp.int32)  # (C,)
    class_group_start: wp.array(dtype=wp.int32)  # (5,) classes of kind k, side s: [2k + (s > 0)] .. [2k + (s > 0) + 1]


@wp.struct
class MotionConstants:
    """Shared constants (lightfall.physics.primitives.MotionParams plus the Markov tables)."""

    seed: int
    markov_cdf: wp.array(dtype=float)  # (M^3,) [k-1][i-1][j-1] cumulative, M = MOTION_COUNT
    initial_cdf: wp.array(dtype=float)  # (M^2,) [k-1][j-1] cumulative
    deviation: wp.array(dtype=float)  # (M + 1,) c_i by the motion's value (0 unused)
    helical_epsilon: float
    helical_k: float
    blend_fraction: float
    chaos_sigma: float
    chaos_min: float
    chaos_max: float
    chaos_tumble_probability: float
    ground_height: float  # m
    reach_bound: float  # m: higher above the ground than this no outline reaches it (the largest a + b, plus 1 m)
    gravity: float  # m/s^2
    segment_rate_sigma: float  # log-normal sigma of a segment's Omega factor
    segment_amplitude_sigma: float  # log-normal sigma of a segment's amplitude factor
    helical_rate: float  # Omega of TH / PS segments over the body's Omega
    plane_walk: float  # rad: sigma of the planar plane azimuth's turn per segment
    release_tilt: float  # rad: largest angle of the random release pose (0: released level)
    bank_limit_tan: float  # tan of the soft bank limit (> 0)
    bank_wobble: float  # relative swing of the bank within a revolution of Eq. 7's path
    glide_tilt: float  # tan of the glide inclination over (sideways speed / fall speed)
    settle_time: float  # s (> 0): from the outline's touchdown to rest
    settle_slide: float  # share of the contact's horizontal velocity the settle starts with
    settle_spin: float  # share of the contact's yaw rate the settle starts with
    settle_spin_max: float  # rad/s: the fastest spin a settle starts with
    # the release transient (lightfall.kernels.transient):
    transient: int  # != 0: released bodies start from their release velocity, relaxing by drag
    transient_handover: float  # the transient ends within this share of U of the steady descent
    episodes: int  # != 0: some body has episode end probabilities (Bodies.episode; else none is read)
    jets: wp.array(dtype=Jet)  # round turbulent jets of the carrier air (may be empty)
    # (4,) the search tree's class for PT gliding to side -1, +1, then PF (:func:`fixed_classes`):
    # their search key never changes, so a splice into them reads it instead of scanning the classes
    fixed_class: wp.array(dtype=wp.int32)


@wp.struct
class WindInput:
    """The shared 2D wind grid (lightfall.shot.wind.Wind) and how bodies ride it."""

    enabled: int
    grid_now: wp.array2d(dtype=wp.vec3)  # m/s at the reference height, at the frame's start
    grid: wp.array2d(dtype=wp.vec3)  # the same at the frame's end (the shared grid)
    origin: wp.vec2  # m
    cell_size: float  # m
    reference_height: float  # h0 (m), Eq. 18
    z0: float  # roughness length (m)
    mean_speed: float  # |U| at h0 (m/s), Eq. 19's normaliser
    noise_amplitude: float  # W (rad), Eq. 19
    response_time: float  # s; 0 = instant response (the paper's model)
    drag_lag: float  # 1/g (s^2/m): each body follows the wind at least with its own drag lag U / g (0: off)


@wp.struct
class SegmentRecord:
    """A body's current segment as a splice leaves it (lightfall.simulation.types.State.segment):
    the fields only a splice, a release or a restart writes, side by side in one 32 B record, so
    that a splicing body, scattered among bodies that do not splice, reads and writes one
    sector of them, not one sector of each of seven arrays (docs/performance.md, "One record
    a splice")."""

    segment_index: wp.int32  # database segment; -1 in rose motions (SD, TH, PS)
    segment_count: wp.int32  # segments completed since release
    rng: wp.uint32  # PCG state
    plane_azimuth: float  # rad: planar phi; Eq. 7's phase psi0 at the segment start
    segment_angle: wp.vec2  # rad: tilt base and decaying offset; (heading, 0) in Eq. 7; a settle's packed normal
    amplitude: float  # m: r l (planar), A_e (Eq. 7)
    segment_rate: float  # dimensionless: the segment's Omega over the body's


@wp.struct
class BodyMotion:
    """What every step reads of a body's own constants (lightfall.simulation.types.Model.body_motion),
    side by side in one 16 B record: a splicing body, scattered among bodies that do not splice,
    reads one sector, not one of each of four arrays (docs/performance.md, "A record a body")."""

    speed: float  # m/s: terminal descent speed U
    omega: float  # rad/s: angular frequency Omega
    drift: float  # m/s: the flutter's signed drift along its plane (PF)
    bank: float  # the body's bank factor (TH, PS: :func:`rose_bank`)


@wp.struct
class BodyVariety:
    """The rest of a body's own factors (lightfall.simulation.types.Model.body_variety), one 16 B
    record: read by a splice (the amplitude) and in the wind (the lean), not by the still-air
    step between splices."""

    amplitude: float  # the body's amplitude factor (glide length, Eq. 7's A_e)
    lean: float  # the body's factor on the wind's lean W (Eq. 19)
    lean_axis: float  # rad: the lean axis' turn about z
    unused: float  # (the record fills 16 B)


@wp.struct
class SpliceRecord:
    """Where a body's segment started and the velocity mismatch of its last splice still
    blending out (lightfall.simulation.types.State.splice), one 32 B record a body: every step
    reads both, a splice, the release, a restart and a touchdown write them (the wind and a push
    move the origin), so that a splicing body, scattered among bodies that do not splice, reads
    and writes one sector, not one of each of two arrays. While a body settles they hold the
    settle (State's note)."""

    segment_origin: wp.vec3  # m: the position less the still-air offset and the blend
    blend_velocity: wp.vec3  # m/s: splice velocity mismatch blending out
    unused: wp.vec2  # (the record fills one 32 B sector)


@wp.struct
class OffsetRecord:
    """The orientation offset of a body's last splice still turning out and its rate
    (lightfall.simulation.types.State.splice_offset), one 32 B record a body: a flying step
    reads it only in the offset's window (FLAG_SLERP); the release, a splice, a restart and the
    transient write it; a settle keeps its contact orientation in it and, on a collider mesh,
    how far its rest pose's push-out has come (:func:`settle_write`)."""

    splice_orientation: wp.quat  # offset at the last splice, (x, y, z, w); a settle's orientation at contact
    splice_rate: wp.vec3  # rad per tau: the splice offset's initial rate r1; a settle's rest point pushed so far (m)
    rest_next: wp.int32  # a settle's PushProgress.next of its rest pose's push-out (0: not begun; unused in flight)


@wp.struct
class PendingRecord:
    """The rest of a step whose splices :func:`splice_ahead` committed at the step's start
    (lightfall.simulation.types.State.pending; FLAG_AHEAD set): what :func:`segment_step`'s
    splices leave in the step beside the records they store, so that the step's own launch
    goes on from them exactly as if it had spliced itself. 32 B a body, one sector."""

    shift: wp.vec3  # m: the new segment's origin relative to the stored one
    tau: float  # the new segment's time at the step's end
    left: float  # s: the part of the step after the last splice
    omega: float  # rad/s: the new segment's Omega, as the splice made it
    ell: float  # m: the new segment's length scale, as the splice made it
    spliced: int  # segments ended in the step


@wp.struct
class Bodies:
    """The per-body arrays a step reads and writes: the Model's, the State's and its outputs
    (lightfall.simulation.types), N = body_count; each body reads and writes only its own entries."""

    # Model:
    motion: wp.array(dtype=BodyMotion)  # (N,) speed, Omega, drift, bank: one 16 B record a body
    variety: wp.array(dtype=BodyVariety)  # (N,) amplitude, lean, lean axis: one 16 B record a body
    release_time: wp.array(dtype=float)  # (N,) s
    half_size: wp.array(dtype=wp.vec2)  # (N,) m: the outline's half extents along body x, y
    outline: wp.array(dtype=wp.uint8)  # (N,) lightfall.kernels.landing.Outline: box or ellipse
    # State in / out:
    position: wp.array(dtype=wp.vec3)  # (N,) m, z up (read only to sample the wind)
    orientation: wp.array(dtype=wp.quat)  # (N,) (x, y, z, w)
    segment_time: wp.array(dtype=float)  # (N,) tau = Omega t since the segment began
    segment: wp.array(dtype=SegmentRecord)  # (N,) what a splice changes, one 32 B record a body
    splice: wp.array(dtype=SpliceRecord)  # (N,) the segment's origin and the velocity mismatch, 32 B a body
    splice_offset: wp.array(dtype=OffsetRecord)  # (N,) the orientation offset and its rate, 32 B a body
    pending: wp.array(dtype=PendingRecord)  # (N,) the rest of a step whose splices were committed ahead
    wind_velocity: wp.array(dtype=wp.vec3)  # (N,) m/s: the wind followed (response time > 0)
    flags: wp.array(dtype=wp.int32)  # (N,) bit field (FLAG_*)
    # State out (on a frame's last substep):
    velocity: wp.array(dtype=wp.vec3)  # (N,) m/s
    angular_velocity: wp.array(dtype=wp.vec3)  # (N,) rad/s
    # intermittent regimes (lightfall.kernels.regime):
    episode: wp.array(dtype=wp.vec2)  # (N,) Model: episode end probabilities (p_F, p_T); (0, 0) none
    # Model (piles, lightfall.kernels.pile):
    thickness: wp.array(dtype=float)  # (N,) m, at most 1: the outline touches down half of it above the ground (0: on it)


@wp.struct
class Launch:
    """One advance launch: where it stands in the frame."""

    clock: wp.array(dtype=wp.int32)  # (1,) frames advanced so far (so a frame's graph replays)
    substep: int  # 0 .. substeps - 1
    substeps: int
    dt: float  # s, the step
    write_output: int  # != 0 on a frame's last substep: velocities written


# ----------------------------------------------------------------------------------------------
# small helpers


@wp.func
def hermite(p0: float, p1: float, m0: float, m1: float, f: float) -> float:
    f2 = f * f
    f3 = f2 * f
    return (2.0 * f3 - 3.0 * f2 + 1.0) * p0 + (f3 - 2.0 * f2 + f) * m0 + (-2.0 * f3 + 3.0 * f2) * p1 + (f3 - f2) * m1


@wp.func
def hermite_slope(p0: float, p1: float, m0: float, m1: float, f: float) -> float:
    f2 = f * f
    return (6.0 * f2 - 6.0 * f) * p0 + (3.0 * f2 - 4.0 * f + 1.0) * m0 + (-6.0 * f2 + 6.0 * f) * p1 + (3.0 * f2 - 2.0 * f) * m1


@wp.func
def smoothstep(x: float) -> float:
    t = wp.clamp(x, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@wp.func
def yaw(angle: float) -> wp.quat:
    return wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), angle)


@wp.func
def get_state(flags: int) -> int:
    return flags & FLAG_STATE_MASK


@wp.func
def get_side(flags: int) -> float:
    if (flags & FLAG_SIDE) != 0:
        return 1.0
    return -1.0


@wp.func
def get_regime(flags: int) -> int:
    return (flags >> REGIME_SHIFT) & FLAG_STATE_MASK  # a Motion, as wide as the state's bits


@wp.func
def is_planar(motion: int) -> bool:
    """Whether ``motion`` plays database segments in a vertical plane (PT, TC, PF); the others
    follow Eq. 7's rose."""
    return motion == MOTION_PT or motion == MOTION_TC or motion == MOTION_PF


@wp.func
def is_helical(motion: int) -> bool:
    """Whether ``motion``'s rose runs at the helical rate (TH, PS)."""
    return motion == MOTION_TH or motion == MOTION_PS


@wp.func
def segment_locate(db: Database, seg: int, tau: float) -> wp.vec3:
    """Where ``tau`` falls in segment ``seg``: (global index of the sample before it, as a
    float; fraction f to the next sample; sample spacing h in tau)."""
    n = db.samples_per_segment
    dur = db.segment_scale[seg][0]
    u = wp.clamp(tau / dur, 0.0, 1.0) * float(n - 1)
    i0 = wp.clamp(int(wp.floor(u)), 0, n - 2)
    return wp.vec3(float(seg * n + i0), u - float(i0), dur / float(n - 1))


@wp.func
def rose_point(psi: float, amplitude: float, eps: float, k: float) -> wp.vec4:
    """Eq. 7's horizontal path at psi: (x, y, dx/dpsi, dy/dpsi) about the centre."""
    c = wp.cos(psi)
    s = wp.sin(psi)
    skp = float(0.0)
    ckp = float(1.0)
    if eps != 0.0:
        skp = wp.sin(k * psi)
        ckp = wp.cos(k * psi)
    r = amplitude * (1.0 + eps * skp)
    dr = amplitude * eps * k * ckp
    return wp.vec4(r * c, r * s, dr * c - r * s, dr * s + r * c)


@wp.func
def rose_turn_rate(psi: float, eps: float, k: float) -> float:
    """d(alpha)/d(psi) of the direction alpha of Eq. 7's tangent: (r^2 + 2 r'^2 - r r'') /
    (r^2 + r'^2) of the polar curve r = A_e (1 + eps sin k psi) (A_e cancels); 1 on a circle."""
    if eps == 0.0:
        return 1.0
    skp = wp.sin(k * psi)
    r = 1.0 + eps * skp
    dr = eps * k * wp.cos(k * psi)
    ddr = -eps * k * k * skp
    d = r * r + dr * dr
    if d < 1.0e-12:
        return 0.0  # a cusp (eps >= 1): the heading is held there
    return (r * r + 2.0 * dr * dr - r * ddr) / d


@wp.func
def rotation_vector(dq: wp.quat) -> wp.vec3:
    """The rotation of ``dq`` as axis times angle (rad), the shorter way round; within 0.1 deg
    of a half-turn, which way round is rounding's choice, so there it turns about the axis
    that points up (a body that tumbled upside down turns over by exactly pi into Eq. 7's
    flat motion: the same way on every device)."""
    if wp.abs(dq[3]) < 1.0e-3:
        if dq[2] < 0.0:
            dq = -dq
    elif dq[3] < 0.0:
        dq = -dq
    vec = wp.vec3(dq[0], dq[1], dq[2])
    s = wp.length(vec)
    if s > 1.0e-12:
        return vec * (2.0 * wp.atan2(s, dq[3]) / s)
    return wp.vec3(0.0, 0.0, 0.0)


@wp.func
def rose_shape(state: int, consts: MotionConstants) -> wp.vec2:
    """(epsilon_e, k) of Eq. 7 for SD, TH, PS (Eq. 8)."""
    if state == MOTION_TH:
        return wp.vec2(consts.helical_epsilon, consts.helical_k)
    return wp.vec2(0.0, 1.0)


@wp.func
def plane_of(phi: float) -> wp.vec4:
    """(cos phi, sin phi, cos phi/2, sin phi/2) of a plane azimuth, from one sincos."""
    c2 = wp.cos(0.5 * phi)
    s2 = wp.sin(0.5 * phi)
    return wp.vec4(1.0 - 2.0 * s2 * s2, 2.0 * s2 * c2, c2, s2)


@wp.func
def planar_orientation(plane: wp.vec4, theta: float) -> wp.quat:
    """Tilt theta about the plane's horizontal normal n = (-sin phi, cos phi, 0), after the yaw
    phi + pi/2 that puts the span (body x) along n and the chord in the plane."""
    h = 0.70710678118654752
    q_yaw = wp.quat(0.0, 0.0, (plane[3] + plane[2]) * h, (plane[2] - plane[3]) * h)
    st = wp.sin(0.5 * theta)
    q_tilt = wp.quat(-plane[1] * st, plane[0] * st, 0.0, wp.cos(0.5 * theta))
    return q_tilt * q_yaw


@wp.func
def half_angle(c: float, sn: float) -> wp.vec2:
    """(cos a/2, sin a/2) of the angle a with cos a = c, sin a = sn (|a| <= pi), without the
    float32 cancellation of sqrt(1 - c) near a = 0."""
    if c >= 0.0:
        ch = wp.sqrt(0.5 * (1.0 + c))
        return wp.vec2(ch, sn / (2.0 * ch))
    sh = wp.sqrt(0.5 * (1.0 - c))
    if sn < 0.0:
        sh = -sh
    return wp.vec2(sn / (2.0 * sh), sh)


@wp.func
def rose_bank(consts: MotionConstants, amp: float, omega: float, ell: float, psi: float, k: float,
             bank: float) -> wp.vec2:
    """tan of Eq. 7's bank angle and its derivative d/dpsi: the centripetal bank A_e Omega^2 / g
    combined with the glide inclination (tan glide_tilt A_e / l, A_e Omega / U the sideways
    speed over the fall speed: hypot of the two), times the body's bank factor, saturating
    softly at the bank limit (L tanh(x / L): bodies and segments keep their own bank) and
    swinging by bank_wobble within the path's rose (1 + w sin k psi)."""
    x = amp * omega * omega / consts.gravity
    if consts.glide_tilt > 0.0:
        glide = consts.glide_tilt * amp / ell
        x = wp.sqrt(x * x + glide * glide)
    lim = consts.bank_limit_tan
    x = lim * wp.tanh(x * bank / lim)
    if consts.bank_wobble == 0.0:
        return wp.vec2(x, 0.0)
    return wp.vec2(x * (1.0 + consts.bank_wobble * wp.sin(k * psi)), x * consts.bank_wobble * k * wp.cos(k * psi))


@wp.func
def rose_orientation(state: int, heading: float, point: wp.vec4, spin: float, amp: float, omega: float,
                    bank_tan: float, consts: MotionConstants) -> wp.quat:
    """Heading along Eq. 7's path (chord along the tangent), banked toward the centre by
    atan(``bank_tan``) (:func:`rose_bank`); steady descent lies flat at a steady heading."""
    if state == MOTION_SD:
        return yaw(heading + 0.5 * PI)
    tx = point[2] * spin
    ty = point[3] * spin
    tl = wp.sqrt(tx * tx + ty * ty)
    if tl < 1.0e-12:
        return yaw(heading + 0.5 * PI)
    tx = tx / tl
    ty = ty / tl
    # yaw Y with cos Y = ty, sin Y = -tx puts body y (the chord) along the tangent
    hy = half_angle(ty, -tx)
    q_yaw = wp.quat(0.0, 0.0, hy[1], hy[0])
    # bank about the tangent, the broadside normal tilting toward the centre
    x = bank_tan
    cb = 1.0 / wp.sqrt(1.0 + x * x)
    hb = half_angle(cb, x * cb)
    sb2 = hb[1]
    # (t x z) . (-point) < 0: turning the normal toward +(t x z) would tilt it away from the centre
    if ty * (-point[0]) - tx * (-point[1]) < 0.0:
        sb2 = -sb2
    q_bank = wp.quat(tx * sb2, ty * sb2, 0.0, hb[0])
    return q_bank * q_yaw


@wp.func
def nearest_class(db: Database, kind: int, side: int, key: wp.vec2) -> int:
    """The class of ``kind`` and ``side`` whose centroid is nearest ``key`` (the first of equals)."""
    g = kind * 2
    if side > 0:
        g = g + 1
    best = int(-1)
    best_d = float(1.0e30)
    for c in range(db.class_group_start[g], db.class_group_start[g + 1]):
        d = wp.length_sq(db.class_centroid[c] - key)
        if d < best_d:
            best_d = d
            best = c
    return best


@wp.func
def search_key(consts: MotionConstants, state: int, side: int, r: float) -> wp.vec2:
    """The trajectory-search tree's key of planar ``state`` gliding to ``side`` (+-1) at in-plane
    scale ``r``: the feature vector (side 2 c_i r, -pi) over the length scale l (Sect. 4.3.1)."""
    return wp.vec2(float(side) * 2.0 * consts.deviation[state] * r, -PI)


@wp.func
def fixed_class_slot(state: int, side: int) -> int:
    """MotionConstants.fixed_class's entry of planar state PT or PF gliding to ``side`` (+-1)."""
    slot = int(0)
    if state == MOTION_PF:
        slot = 2
    if side > 0:
        slot = slot + 1
    return slot


@wp.kernel(enable_backward=False)
def fixed_classes(db: Database, consts: MotionConstants, out: wp.array(dtype=wp.int32)):
    """The search tree's class (Sect. 4.3.1) of PT and PF gliding to either side, whose search key
    (side 2 c_i r, -pi) has r = 1: :func:`nearest_class` of that key, by the function a splice
    called for it before (the same class), into ``out`` at :func:`fixed_class_slot`."""
    k = wp.tid()
    state = MOTION_PT
    kind = KIND_TUMBLE
    if k >= 2:
        state = MOTION_PF
        kind = KIND_FLUTTER
    side = int(-1)
    if k % 2 == 1:
        side = 1
    out[fixed_class_slot(state, side)] = nearest_class(db, kind, side, search_key(consts, state, side, 1.0))


@wp.func
def search_tree_child(db: Database, consts: MotionConstants, state: int, side: int, u0: float, u1: float,
                      u2: float, u3: float) -> wp.vec2:
    """The trajectory-search tree's next child (Sect. 4.3.1) for planar state PT, TC or PF
    gliding to ``side``: (segment id as a float, in-plane scale r). The search key is the
    feature vector (side 2 c_i r, -pi); PT and PF glide by tumbling / fluttering segments, TC
    draws its kind and its Box-Muller scale r; a random member of the nearest class is taken."""
    if state != MOTION_TC:  # PT, PF: r = 1, the same key every splice (MotionConstants.fixed_class)
        return wp.vec2(float(class_member(db, consts.fixed_class[fixed_class_slot(state, side)], u3)), 1.0)
    kind = KIND_FLUTTER
    if u0 < consts.chaos_tumble_probability:
        kind = KIND_TUMBLE
    r = chaos_scale(u1, u2, consts)
    return wp.vec2(float(class_member(db, nearest_class(db, kind, side, search_key(consts, state, side, r)), u3)), r)


@wp.func
def class_member(db: Database, c: int, u: float) -> int:
    """The database segment of class ``c`` taken by the uniform ``u``."""
    m0 = db.class_member_start[c]
    m1 = db.class_member_start[c + 1]
    return db.class_members[m0 + wp.min(int(u * float(m1 - m0)), m1 - m0 - 1)]


@wp.func
def chaos_scale(u1: float, u2: float, consts: MotionConstants) -> float:
    """Box-Muller normal -> log-normal r, clipped to [chaos_min, chaos_max] (Sect. 4.3.3)."""
    n = wp.sqrt(-2.0 * wp.log(u1 + 1.0e-7)) * wp.cos(2.0 * PI * u2)
    return wp.clamp(wp.exp(consts.chaos_sigma * n), consts.chaos_min, consts.chaos_max)


@wp.func
def segment_variety(consts: MotionConstants, state: int, u5: float, u6: float, u7: float, u8: float) -> wp.vec3:
    """A new segment's own (Omega factor, amplitude factor, plane turn in rad) from four
    uniforms: log-normal factors exp(sigma n) (median 1) and a normal turn plane_walk n, the
    Omega factor times helical_rate in TH and PS (a sigma of 0: a factor of exactly 1)."""
    ra = wp.sqrt(-2.0 * wp.log(u5 + 1.0e-7))
    rate = wp.exp(consts.segment_rate_sigma * ra * wp.cos(2.0 * PI * u6))
    amp = wp.exp(consts.segment_amplitude_sigma * ra * wp.sin(2.0 * PI * u6))
    turn = consts.plane_walk * wp.sqrt(-2.0 * wp.log(u7 + 1.0e-7)) * wp.cos(2.0 * PI * u8)
    if is_helical(state):
        rate = rate * consts.helical_rate
    return wp.vec3(rate, amp, turn)


@wp.func
def markov_next(consts: MotionConstants, k: int, state: int, u: float) -> int:
    """The next motion of a body of main regime ``k`` in ``state``, from the uniform ``u`` and
    the chain's cumulative row (never below ``state``, never above ``k``)."""
    base = ((k - 1) * MOTION_COUNT + (state - 1)) * MOTION_COUNT
    nxt = k
    for j in range(MOTION_COUNT):
        if nxt == k and j + 1 >= state and j + 1 <= k:
            if u < consts.markov_cdf[base + j]:
                nxt = j + 1
    return wp.max(nxt, state)


@wp.func
def initial_state(consts: MotionConstants, k: int, u: float) -> int:
    """The first motion of a body of main regime ``k``, from the uniform ``u``."""
    base = (k - 1) * MOTION_COUNT
    s = k
    for j in range(MOTION_COUNT):
        if s == k and j + 1 <= k:
            if u < consts.initial_cdf[base + j]:
                s = j + 1
    return s


# ----------------------------------------------------------------------------------------------
# the body's still-air path inside its current segment, relative to the segment's origin


@wp.struct
class StillPose:
    """The still-air path at one segment time."""

    offset: wp.vec3  # m, from the segment's origin (planar: its start; Eq. 7: the centre at the start height)
    orientation: wp.quat
    velocity: wp.vec3  # m/s (still_eval: when asked for)
    angular_velocity: wp.vec3  # rad/s, world frame, of the orientation (still_eval: when asked for)


@wp.func
def planar_theta(consts: MotionConstants, angle: wp.vec2, theta_seg: float, tau: float) -> float:
    """Segment tilt plus the base, plus the splice offset decaying over the blend window."""
    window = 3.0 * consts.blend_fraction * PI
    return angle[0] + theta_seg + angle[1] * (1.0 - smoothstep(tau / window))


@wp.struct
class Segment:
    """The segment of a primitive motion a body is in: everything its still-air path reads
    (:func:`still_eval`) besides the segment time tau. Stored in the State's segment record
    (:class:`SegmentRecord`: segment_index, plane_azimuth, segment_angle, amplitude and
    segment_rate) and the Markov state and side bits of flags (omega and ell follow from the
    Model's U and Omega and that rate)."""

    motion: int  # Motion (lightfall.kernels.flags) 1..6
    index: int  # database segment (planar motions); -1 on Eq. 7's rose
    phase: float  # rad: the plane azimuth phi (planar), the rose's phase psi0 at the segment start
    angle: wp.vec2  # rad: tilt base and decaying splice offset (planar); (steady heading, 0) on the rose
    amplitude: float  # m: r l (planar), A_e (rose)
    spin: float  # glide side / spin direction, +-1
    ell: float  # m: the length scale U / Omega
    omega: float  # rad/s: the segment's Omega (the body's times the segment's rate)
    bank: float  # the body's bank factor (its motion record's; :func:`rose_bank`)


@wp.struct
class SegmentDraw:
    """The uniforms a new segment is chosen with (:func:`draw_segment`), in the order of the
    body's PCG stream."""

    rng: wp.uint32  # the stream after the draws
    child: wp.vec4  # the search tree's draws (:func:`search_tree_child`: TC's kind, Box-Muller r, member)
    side: float  # TC's random glide side (a release draws it too and skips it: :func:`begin_bodies`)
    variety: wp.vec3  # the segment's own (Omega factor, amplitude factor, plane turn): segment_variety


#: What :func:`still_eval` is asked for besides the offset (bits of its ``want``).
WANT_ORIENTATION = wp.constant(1)
WANT_VELOCITY = wp.constant(2)
WANT_ANGULAR_VELOCITY = wp.constant(4)


@wp.func
def still_eval(db: Database, consts: MotionConstants, g: Segment, tau: float, want: int) -> StillPose:
    """Still-air offset of segment ``g`` at ``tau``, and the orientation, the velocity and the
    angular velocity when asked for (``want``: WANT_* bits), from one database lookup (planar)
    or one point of Eq. 7's rose. The angular velocity is the orientation's own rate: the tilt
    rate about the plane's normal (planar), the turn of the heading along the rose and the
    bank's own rate about the tangent (rose; ``g.bank`` the body's bank factor,
    :func:`rose_bank`)."""
    out = StillPose()
    state = g.motion
    amp = g.amplitude
    ell = g.ell
    omega = g.omega
    angle = g.angle
    if is_planar(state):
        seg = g.index
        loc = segment_locate(db, seg, tau)
        a = int(loc[0])
        f = loc[1]
        h = loc[2]
        ra = db.samples[a]
        rb = db.samples[a + 1]
        pa = wp.vec2(ra[0], ra[1])
        pb = wp.vec2(rb[0], rb[1])
        va = wp.vec2(ra[2], ra[3]) * h
        vb = wp.vec2(rb[2], rb[3]) * h
        s = hermite(pa[0], pb[0], va[0], vb[0], f)
        z = hermite(pa[1], pb[1], va[1], vb[1], f)
        th = hermite(ra[4], rb[4], ra[5] * h, rb[5] * h, f)
        plane = plane_of(g.phase)
        scale_z = ell / db.segment_scale[seg][1]
        out.offset = wp.vec3(s * amp * plane[0], s * amp * plane[1], z * scale_z)
        if (want & WANT_ORIENTATION) != 0:
            out.orientation = planar_orientation(plane, planar_theta(consts, angle, th, tau))
        if (want & WANT_VELOCITY) != 0:
            ds = hermite_slope(pa[0], pb[0], va[0], vb[0], f) * amp * omega / h
            dz = hermite_slope(pa[1], pb[1], va[1], vb[1], f) * scale_z * omega / h
            out.velocity = wp.vec3(ds * plane[0], ds * plane[1], dz)
        if (want & WANT_ANGULAR_VELOCITY) != 0:
            # d theta / d tau: the segment's tilt, and the splice offset decaying (planar_theta)
            dth = hermite_slope(ra[4], rb[4], ra[5] * h, rb[5] * h, f) / h
            window = 3.0 * consts.blend_fraction * PI
            x = tau / window
            if x > 0.0 and x < 1.0:
                dth = dth - angle[1] * 6.0 * x * (1.0 - x) / window
            out.angular_velocity = wp.vec3(-plane[1], plane[0], 0.0) * (dth * omega)
        return out
    spin = g.spin
    shape = rose_shape(state, consts)
    psi = g.phase + spin * tau
    pt = rose_point(psi, amp, shape[0], shape[1])
    out.offset = wp.vec3(pt[0], pt[1], -ell * tau)
    bk = wp.vec2(0.0, 0.0)
    if state != MOTION_SD and (want & (WANT_ORIENTATION | WANT_ANGULAR_VELOCITY)) != 0:
        bk = rose_bank(consts, amp, omega, ell, psi, shape[1], g.bank)
    if (want & WANT_ORIENTATION) != 0:
        out.orientation = rose_orientation(state, angle[0], pt, spin, amp, omega, bk[0], consts)
    out.velocity = wp.vec3(pt[2] * spin, pt[3] * spin, -ell) * omega
    tl = wp.sqrt(pt[2] * pt[2] + pt[3] * pt[3])
    if (want & WANT_ANGULAR_VELOCITY) != 0 and state != MOTION_SD and tl >= 1.0e-12:
        # q = yaw(Y) * bank about body y: the heading Y turns at the rate of the tangent's
        # direction (psi = psi0 + spin tau), the bank about the tangent at its own rate
        out.angular_velocity = wp.vec3(0.0, 0.0, rose_turn_rate(psi, shape[0], shape[1]) * spin * omega)
        if bk[1] != 0.0:
            tx = pt[2] * spin / tl
            ty = pt[3] * spin / tl
            # the bank's sign as in rose_orientation: the normal tilts toward the centre
            sgn = float(1.0)
            if ty * (-pt[0]) - tx * (-pt[1]) < 0.0:
                sgn = -1.0
            rate = sgn * bk[1] * spin * omega / (1.0 + bk[0] * bk[0])
            out.angular_velocity = out.angular_velocity + wp.vec3(tx, ty, 0.0) * rate
    return out


@wp.func
def start_pose(db: Database, consts: MotionConstants, g: Segment) -> StillPose:
    """Offset and velocity at segment ``g``'s start (tau = 0), straight from its first sample or
    the rose's point at its phase (the orientation is not set)."""
    out = StillPose()
    amp = g.amplitude
    omega = g.omega
    if is_planar(g.motion):
        a = g.index * db.samples_per_segment
        r = db.samples[a]
        plane = plane_of(g.phase)
        scale_z = g.ell / db.segment_scale[g.index][1]
        out.offset = wp.vec3(r[0] * amp * plane[0], r[0] * amp * plane[1], r[1] * scale_z)
        out.velocity = wp.vec3(r[2] * amp * plane[0], r[2] * amp * plane[1], r[3] * scale_z) * omega
        return out
    shape = rose_shape(g.motion, consts)
    pt = rose_point(g.phase, amp, shape[0], shape[1])
    out.offset = wp.vec3(pt[0], pt[1], 0.0)
    out.velocity = wp.vec3(pt[2] * g.spin, pt[3] * g.spin, -g.ell) * omega
    return out


@wp.func
def planar_theta_end(db: Database, g: Segment) -> float:
    """The tilt at the end of planar segment ``g`` (the offset has decayed)."""
    n = db.samples_per_segment
    return g.angle[0] + db.samples[g.index * n + n - 1][4]


@wp.func
def draw_segment(consts: MotionConstants, motion: int, rng: wp.uint32) -> SegmentDraw:
    """The draws of a new segment of ``motion`` from the stream ``rng``: four for the search
    tree's child, one for TC's side and four for the segment's own factors
    (:func:`segment_variety`)."""
    d = SegmentDraw()
    u0 = wp.randf(rng)
    u1 = wp.randf(rng)
    u2 = wp.randf(rng)
    u3 = wp.randf(rng)
    d.child = wp.vec4(u0, u1, u2, u3)
    d.side = wp.randf(rng)
    d.variety = segment_variety(consts, motion, wp.randf(rng), wp.randf(rng), wp.randf(rng), wp.randf(rng))
    d.rng = rng
    return d


@wp.func
def start_segment(db: Database, consts: MotionConstants, motion: int, side: int, d: SegmentDraw, omega: float,
                  ell: float, amplitude: float, bank: float) -> Segment:
    """A new segment of ``motion`` gliding / spinning to ``side`` (+-1) at ``omega`` (rad/s, the
    segment's own) and length scale ``ell`` (m), from its draws ``d``: a planar motion's child
    of the trajectory-search tree (Sect. 4.3.1) at in-plane amplitude r l, a rose's amplitude
    A_e = c_i l, times the segment's and the body's amplitude factors. Used by the
    release (:func:`begin_bodies`) and every splice (:func:`splice`), which set the phase and
    the angle (phase 0, angle 0 here)."""
    g = Segment()
    g.motion = motion
    g.spin = float(side)
    g.omega = omega
    g.ell = ell
    g.bank = bank
    g.index = -1
    g.phase = 0.0
    g.angle = wp.vec2(0.0, 0.0)
    if is_planar(motion):
        child = search_tree_child(db, consts, motion, side, d.child[0], d.child[1], d.child[2], d.child[3])
        g.index = int(child[0])
        g.amplitude = ell * child[1]
    else:
        g.amplitude = consts.deviation[motion] * ell
    g.amplitude = g.amplitude * d.variety[1] * amplitude
    return g


@wp.func
def store_segment(g: Segment, i: int, count: int, rng: wp.uint32, rate: float, bodies: Bodies):
    """Body ``i``'s segment record (:class:`SegmentRecord`): segment ``g``'s own fields (the
    Markov state and side are in its flags, omega and ell in its segment rate), ``count``
    segments completed, the PCG state ``rng`` and the segment's rate ``rate``, in one store."""
    r = SegmentRecord()
    r.segment_index = g.index
    r.segment_count = count
    r.rng = rng
    r.plane_azimuth = g.phase
    r.segment_angle = g.angle
    r.amplitude = g.amplitude
    r.segment_rate = rate
    bodies.segment[i] = r


@wp.func
def load_segment(flags: int, omega: float, r: SegmentRecord, m: BodyMotion) -> Segment:
    """A body's current segment from its segment record ``r`` and motion record ``m``
    (``omega``: its Omega times the segment's rate)."""
    g = Segment()
    g.motion = get_state(flags)
    g.index = r.segment_index
    g.phase = r.plane_azimuth
    g.angle = r.segment_angle
    g.amplitude = r.amplitude
    g.spin = get_side(flags)
    g.omega = omega
    g.ell = m.speed / omega
    g.bank = m.bank
    return g


# ----------------------------------------------------------------------------------------------
# kernels


@wp.struct
class Release:
    """What a release reads besides :class:`Bodies` (the Model's, lightfall.simulation.types), N bodies."""

    body_id: wp.array(dtype=wp.int32)  # (N,) global id: the PCG stream's offset
    regime: wp.array(dtype=wp.int32)  # (N,) main regime k, a Motion
    position: wp.array(dtype=wp.vec3)  # (N,) m, z up: the release point
    # (N,) or shorter, (x, y, z, w): a pose to be released in (a zero row, or none: the motion's own)
    orientation: wp.array(dtype=wp.quat)
    # the release transient (lightfall.kernels.transient), (N,) or shorter (the rest at rest):
    velocity: wp.array(dtype=wp.vec3)  # m/s: the velocity a body is released with
    spin: wp.array(dtype=wp.vec3)  # rad/s, world frame: the angular velocity it is released with


@wp.kernel
def begin_bodies(bodies: Bodies, release: Release, db: Database, consts: MotionConstants):
    """Initial state (the State's fields of ``bodies``): draw the plane azimuth, glide side and
    initial Markov state, and start the first segment (:func:`start_segment`, from the same
    draws as a splice's, its own factors included) at the release point (hidden until the
    release time), in a random release pose: a tilt of up to release_tilt
    about a random horizontal axis that turns out into the segment's own orientation over the
    blend window (FLAG_SLERP). A body with a release orientation (a non-zero row of
    ``release.orientation``, which may be shorter than the bodies: the rest have none) starts
    in it and turns out from it the same way."""
    i = wp.tid()
    rng = wp.rand_init(consts.seed, release.body_id[i])
    k = release.regime[i]
    phi = 2.0 * PI * wp.randf(rng)
    side = int(1)
    if wp.randf(rng) < 0.5:
        side = -1
    state = initial_state(consts, k, wp.randf(rng))
    flags = state | (k << REGIME_SHIFT)
    if side > 0:
        flags = flags | FLAG_SIDE
    # the first segment drawn exactly as at a splice, from rest at the release point; the
    # splice's TC side draw (d.side) is skipped here: the side was drawn above, and keeping the
    # draw keeps every later random choice of the body's stream where it has always been
    d = draw_segment(consts, state, rng)
    rng = d.rng
    var = d.variety
    p_release = release.position[i]
    tilt = wp.quat_identity()
    if consts.release_tilt > 0.0:
        a = 2.0 * PI * wp.randf(rng)
        angle_max = consts.release_tilt
        # no lower than the ground: a body released near it tilts at most so far that its
        # outline (half extent r) stays above it, sin(tilt) r <= z - ground
        r = wp.max(bodies.half_size[i][0], bodies.half_size[i][1])
        clearance = p_release[2] - consts.ground_height
        if r * wp.sin(angle_max) > clearance:
            angle_max = wp.asin(wp.clamp(clearance / r, 0.0, 1.0))
        tilt = wp.quat_from_axis_angle(wp.vec3(wp.cos(a), wp.sin(a), 0.0), angle_max * wp.randf(rng))
        flags = flags | FLAG_SLERP
    omega = bodies.motion[i].omega * var[0]
    g = start_segment(db, consts, state, side, d, omega, bodies.motion[i].speed / omega,
                      bodies.variety[i].amplitude, bodies.motion[i].bank)
    g.phase = phi
    if not is_planar(state):
        g.angle = wp.vec2(phi, 0.0)
    start = still_eval(db, consts, g, 0.0, WANT_ORIENTATION | WANT_VELOCITY | WANT_ANGULAR_VELOCITY)
    bodies.position[i] = p_release
    bodies.splice[i].segment_origin = p_release - start.offset  # the blend is 0 at tau = 0
    if i < release.orientation.shape[0]:
        q_release = release.orientation[i]
        if wp.dot(q_release, q_release) > 0.0:
            tilt = wp.quat_inverse(start.orientation) * q_release
            flags = flags | FLAG_SLERP
    bodies.orientation[i] = start.orientation
    if (flags & FLAG_SLERP) != 0:
        bodies.orientation[i] = start.orientation * tilt
    bodies.velocity[i] = wp.vec3(0.0, 0.0, 0.0)
    bodies.angular_velocity[i] = wp.vec3(0.0, 0.0, 0.0)
    bodies.segment_time[i] = 0.0
    store_segment(g, i, 0, rng, var[0], bodies)
    # released from rest: blend from zero velocity to the segment's own
    bodies.splice[i].blend_velocity = -start.velocity - drift_velocity(state, phi, bodies.motion[i].drift)
    bodies.splice_offset[i].splice_orientation = tilt
    r1 = wp.vec3(0.0, 0.0, 0.0)
    if (flags & FLAG_SLERP) != 0:  # from rest in rotation too (kernels/regime.py)
        r1 = offset_rate(start.orientation, start.angular_velocity, wp.vec3(0.0, 0.0, 0.0), rotation_vector(tilt),
                         omega)
    bodies.splice_offset[i].splice_rate = r1
    bodies.flags[i] = flags
    if consts.transient != 0:  # from its release velocity (lightfall.kernels.transient)
        transient_begin(i, release.velocity, release.spin, bodies)


# ----------------------------------------------------------------------------------------------
# the step of one body: release gate, still-air path with the splices it meets, splice
# orientation blend, wind, landing, outputs


@wp.struct
class BodyStep:
    """What one body's step carries from one stage to the next (locals, never stored as such)."""

    flags: int  # State.flags as the step leaves them
    segment: Segment  # the segment the body is in (after the step's splices)
    step: float  # s: the time advanced (the part after the release time in the release step)
    speed: float  # m/s: terminal descent speed U
    rate: float  # the segment's Omega over the body's
    amplitude: float  # the body's amplitude factor (BodyVariety; loaded at the first splice)
    tau: float  # segment time at the step's end
    dur: float  # the segment's duration in tau
    dv: wp.vec3  # m/s: splice velocity mismatch blending out
    shift: wp.vec3  # m: the step's new segment origin relative to the stored one
    rel: wp.vec3  # m: the position at the step's end relative to the stored origin
    count: int  # segments completed since release as the step starts (SegmentRecord.segment_count)
    spliced: int  # segments ended in this step
    rng: wp.uint32  # PCG state (loaded at the first splice)
    q_splice: wp.quat  # orientation offset of a planar <-> rose splice in this step
    new_splice_q: int  # != 0: q_splice was set in this step
    q: wp.quat  # orientation at the step's end
    v_still: wp.vec3  # m/s: still-air velocity at the step's end (for the output)
    w_still: wp.vec3  # rad/s: the orientation's angular velocity there (for the output)
    e1: float  # exp(-tau / b_tau): the blend's factor at the step's end
    u_carry: wp.vec3  # m/s: what carried the path (:func:`carry`): the wind followed, the flutter's drift
    drift: float  # m/s: the body's signed flutter drift (Model.body_motion)
    # intermittent regimes and smooth splices (lightfall.kernels.regime):
    episode: wp.vec2  # the body's episode end probabilities (loaded at the first splice)
    r1: wp.vec3  # rad per tau: the splice offset's initial rate (with q_splice)
    left: float  # s: the part of the step after its last splice (the flutter's drift: carry_drift)
    ahead: int  # != 0: the step's splices were committed ahead (:func:`splice_ahead`): nothing more to store


@wp.func
def step_start(launch: Launch) -> float:
    """The time (s) the launch's step starts at."""
    return float(launch.clock[0] * launch.substeps + launch.substep) * launch.dt


@wp.func
def release_step(i: int, flags: int, bodies: Bodies, launch: Launch) -> float:
    """The time (s) body ``i`` advances in this step: the whole step once released, the part
    after its release time in the step that releases it, -1 before that step."""
    if (flags & FLAG_RELEASED) != 0:
        return launch.dt
    time_end = float(launch.clock[0] * launch.substeps + launch.substep + 1) * launch.dt
    t_rel = bodies.release_time[i]
    if time_end <= t_rel:
        return -1.0
    return wp.min(launch.dt, time_end - t_rel)


@wp.func
def segment_duration(db: Database, g: Segment) -> float:
    """Segment ``g``'s duration in tau: its database segment's (planar), pi (rose)."""
    if is_planar(g.motion):
        return db.segment_scale[g.index][0]
    return PI


@wp.func
def load_step(i: int, flags: int, step: float, bodies: Bodies, db: Database) -> BodyStep:
    """Body ``i``'s segment as the step starts, its segment time moved on by ``step``."""
    s = BodyStep()
    s.flags = flags
    s.step = step
    r = bodies.segment[i]
    m = bodies.motion[i]
    s.rate = r.segment_rate
    s.count = r.segment_count
    omega = m.omega * s.rate
    s.amplitude = 0.0
    s.tau = bodies.segment_time[i] + omega * step
    s.speed = m.speed
    s.segment = load_segment(flags, omega, r, m)
    s.dur = segment_duration(db, s.segment)
    sp = bodies.splice[i]
    s.dv = sp.blend_velocity
    s.drift = m.drift
    s.shift = wp.vec3(0.0, 0.0, 0.0)
    s.rel = wp.vec3(0.0, 0.0, 0.0)
    s.spliced = 0
    s.rng = wp.uint32(0)
    s.q_splice = wp.quat_identity()
    s.new_splice_q = 0
    s.q = wp.quat_identity()
    s.v_still = wp.vec3(0.0, 0.0, 0.0)
    s.w_still = wp.vec3(0.0, 0.0, 0.0)
    s.e1 = 1.0
    s.u_carry = wp.vec3(0.0, 0.0, 0.0)
    s.episode = wp.vec2(0.0, 0.0)
    s.r1 = wp.vec3(0.0, 0.0, 0.0)
    s.left = step
    s.ahead = 0
    if (flags & FLAG_SLERP) != 0:
        o = bodies.splice_offset[i]  # the offset still turning out
        s.q_splice = o.splice_orientation
        s.r1 = o.splice_rate
    return s


@wp.func
def segment_end_pose(s: BodyStep, ev: StillPose, e_t: float) -> BodyStep:
    """The step ends inside the segment: its orientation and rates there (``ev``, the path at
    the step's end; ``e_t`` the blend's factor there)."""
    s.q = ev.orientation
    s.v_still = ev.velocity
    s.w_still = ev.angular_velocity
    s.e1 = e_t
    return s


@wp.func
def segment_step(s: BodyStep, i: int, bodies: Bodies, db: Database, consts: MotionConstants,
                 launch: Launch, splices_only: int) -> BodyStep:
    """The still-air path at the step's end: the segment's origin, its offset there and the
    splice velocity mismatch dv blending out as exp(-tau / b_tau) (its integral); each segment
    that ends in the step splices (:func:`splice`), handing its end point on as the next one's
    origin. Summed relative to the stored origin (shift: the new origin's), which is moved once
    a step: one float32 rounding of the absolute position a step, however many splices (a path
    that does not depend on where it is). With ``splices_only`` != 0 only the splices
    (:func:`splice_ahead`): the path at the step's end is left to the step's own launch."""
    b_tau = consts.blend_fraction * PI  # blend time constant in tau
    for it in range(wp.static(MAX_SPLICES_PER_STEP + 1)):
        ends = s.tau >= s.dur and it < MAX_SPLICES_PER_STEP
        if splices_only != 0 and not ends:
            break  # (splice_ahead: the path at the step's end is the step's own launch's)
        t_eval = s.tau
        want = WANT_ORIENTATION
        if launch.write_output != 0:
            want = WANT_ORIENTATION | WANT_VELOCITY | WANT_ANGULAR_VELOCITY  # the rates only for the frame's output
        if ends:
            t_eval = s.dur
            want = WANT_ORIENTATION | WANT_VELOCITY | WANT_ANGULAR_VELOCITY  # the rate match (kernels/regime.py)
        ev = still_eval(db, consts, s.segment, t_eval, want)
        if ends and (s.flags & FLAG_SLERP) != 0:
            # the old offset may not have turned out yet: the splice starts from the actual pose
            op = offset_pose(ev.orientation, ev.angular_velocity, rotation_vector(s.q_splice), s.r1, t_eval,
                             offset_window(3.0 * b_tau, s.count + s.spliced), s.segment.omega, 1)
            ev.orientation = op.orientation
            ev.angular_velocity = op.angular_velocity
        e_t = wp.exp(-t_eval / b_tau)
        s.rel = s.shift + ev.offset + s.dv * (b_tau / s.segment.omega) * (1.0 - e_t)
        if not ends:
            s = segment_end_pose(s, ev, e_t)
            break
        if s.spliced == 0:
            s.rng = bodies.segment[i].rng
            s.amplitude = bodies.variety[i].amplitude
            if consts.episodes != 0:
                s.episode = bodies.episode[i]
        s = splice(s, ev, e_t, db, consts)
    return s


@wp.func
def splice(s: BodyStep, ev: StillPose, e_t: float, db: Database, consts: MotionConstants) -> BodyStep:
    """The segment ends (``ev``: the path at its end, ``e_t`` the blend's factor there): one
    Markov step, the next segment (:func:`start_segment`; the trajectory-search tree's child,
    Sect. 4.3.1), the orientation offset of a planar <-> rose splice, and the new segment
    started where the old one ended (its own offset and velocity at tau = 0, the velocity
    mismatch left to blend out)."""
    old = s.segment
    s.spliced = s.spliced + 1
    v_actual = ev.velocity + s.dv * e_t + drift_velocity(old.motion, old.phase, s.drift)
    theta_end = float(0.0)
    if is_planar(old.motion):
        theta_end = planar_theta_end(db, old)
    rng = s.rng
    new_state = markov_next(consts, get_regime(s.flags), old.motion, wp.randf(rng))
    if s.episode[0] > 0.0 or s.episode[1] > 0.0:
        new_state = episode_next(s.episode, old.motion, new_state, wp.randf(rng))  # kernels/regime.py
    d = draw_segment(consts, new_state, rng)
    s.rng = d.rng
    var = d.variety
    # the new segment's own Omega (its path scales with l = U / Omega: the descent keeps U)
    rate_old = s.rate
    omega = old.omega
    ell = old.ell
    if var[0] != rate_old:
        omega = omega / rate_old * var[0]
        ell = s.speed / omega
        s.rate = var[0]
    side = int(old.spin)
    if new_state == MOTION_PF:
        side = -side  # PF alternates gl, gr, gl, ...
    elif new_state == MOTION_TC:
        side = 1
        if d.side < 0.5:
            side = -1  # TC: random child
    # PT (and the rose's spin) keep their side; the next-segment functions set FLAG_SLERP when
    # the orientation is to turn out from an offset
    s.flags = s.flags - (s.flags & (FLAG_STATE_MASK | FLAG_SIDE | FLAG_SLERP))
    g = start_segment(db, consts, new_state, side, d, omega, ell, s.amplitude, old.bank)
    if is_planar(new_state):
        s = next_planar_segment(s, g, theta_end, db)
        if is_planar(old.motion) and var[2] != 0.0:
            # the vertical plane turns between segments (a random walk of its azimuth): tumbling
            # and fluttering in 3D; the orientation turns out from the old plane's
            phi = s.segment.phase + var[2]
            s.segment.phase = phi - 2.0 * PI * wp.floor((phi + PI) / (2.0 * PI))
            s.flags = s.flags | FLAG_SLERP
    else:
        s = next_rose_segment(s, g, v_actual, consts)
    s.flags = s.flags | new_state
    if side > 0:
        s.flags = s.flags | FLAG_SIDE
    s.flags = s.flags | FLAG_SLERP  # every splice turns out smoothly (kernels/regime.py)
    if (s.flags & FLAG_SLERP) != 0:
        # the orientation at the splice as an offset from the new segment's own orientation at
        # its start (body frame), turned back to nothing over the blend window
        p_start = still_eval(db, consts, s.segment, 0.0, WANT_ORIENTATION | WANT_ANGULAR_VELOCITY)
        s.q_splice = wp.quat_inverse(p_start.orientation) * ev.orientation
        s.new_splice_q = 1
        # the angular velocity continuous too (kernels/regime.py)
        r0 = rotation_vector(s.q_splice)
        s.r1 = offset_rate(p_start.orientation, p_start.angular_velocity, ev.angular_velocity, r0, s.segment.omega)
        if offset_negligible(r0, s.r1):
            s.flags = s.flags - (s.flags & FLAG_SLERP)  # nothing to turn out (steady descent goes on)
    start = start_pose(db, consts, s.segment)
    # the drift's change (on or off, or turned with the plane) blends out with the rest
    s.dv = v_actual - start.velocity - drift_velocity(new_state, s.segment.phase, s.drift)
    s.shift = s.rel - start.offset
    # the old segment's share of the step drifts as it did (episodes switch PF on and off)
    after = (s.tau - s.dur) / old.omega
    if old.motion == MOTION_PF and s.drift != 0.0:
        s.shift = s.shift + drift_velocity(old.motion, old.phase, s.drift) * (s.left - after)
    s.left = after
    s.tau = s.tau - s.dur
    if s.rate != rate_old:
        s.tau = s.tau * (s.rate / rate_old)  # the step's rest in the new segment's own time
    s.dur = segment_duration(db, s.segment)
    return s


@wp.func
def next_planar_segment(s: BodyStep, g: Segment, theta_end: float, db: Database) -> BodyStep:
    """A splice from ``s.segment`` into planar segment ``g`` (:func:`start_segment`'s child):
    PF -> PF plays the mirrored glide, PT -> PT the same half-turn, the tilt base continuing the
    old segment's end tilt ``theta_end``, the plane kept; from a rose motion the plane is along
    the steady heading (FLAG_SLERP)."""
    old = s.segment
    new_seg = g.index
    if g.motion == old.motion and old.motion == MOTION_PF:
        new_seg = db.segment_mirror[old.index]  # periodic fluttering: the same glide, mirrored
    elif g.motion == old.motion and old.motion == MOTION_PT:
        new_seg = old.index  # periodic tumbling: the same half-turn again
    th0 = db.samples[new_seg * db.samples_per_segment][4]
    angle = wp.vec2(0.0, 0.0)
    if db.segment_kind[new_seg] == KIND_TUMBLE:
        angle = wp.vec2(theta_end - th0, 0.0)
    else:
        base = PI * wp.round((theta_end - th0) / PI)
        angle = wp.vec2(base, theta_end - th0 - base)
    # the tilt base wrapped to [-2 pi, 2 pi) (the same quaternion: its half angle moves by whole
    # turns), so that tumbling does not grow it without bound
    angle = wp.vec2(angle[0] - 4.0 * PI * wp.floor((angle[0] + 2.0 * PI) / (4.0 * PI)), angle[1])
    g.phase = old.phase
    if not is_planar(old.motion):
        # rose (steady descent) -> planar: the plane is along the steady heading
        s.flags = s.flags | FLAG_SLERP
        g.phase = old.angle[0]
        angle = wp.vec2(0.0, 0.0)
    g.angle = angle
    g.index = new_seg
    s.segment = g
    return s


@wp.func
def next_rose_segment(s: BodyStep, g: Segment, v_actual: wp.vec3, consts: MotionConstants) -> BodyStep:
    """A splice from ``s.segment`` into rose segment ``g`` (SD, TH, PS; :func:`start_segment`'s):
    its phase, its steady heading and, for a change of motion, FLAG_SLERP (the orientation
    turns out from an offset)."""
    old = s.segment
    g.phase = old.phase
    g.angle = old.angle
    if is_planar(old.motion):
        s.flags = s.flags | FLAG_SLERP
        heading = old.phase
        # enter the circle moving the way the body moves: the tangent spin (-sin psi0, cos psi0)
        # along the horizontal velocity (or along the old plane from rest)
        vh = wp.vec2(v_actual[0], v_actual[1])
        if wp.length(vh) > 1.0e-6 * s.speed:
            g.phase = wp.atan2(-g.spin * vh[0], g.spin * vh[1])
        else:
            g.phase = old.phase + 0.5 * PI * g.spin
        g.angle = wp.vec2(heading, 0.0)
    elif old.motion == MOTION_SD and g.motion != MOTION_SD:
        # steady descent -> TH / PS: the path starts with its tangent along the chord that
        # steady descent kept level (heading + pi), so that the blend only banks the body (from
        # the phase going on, half of them turned half a turn about a tilted axis)
        phi = old.angle[0] + PI - old.spin * 0.5 * PI
        g.phase = phi - 2.0 * PI * wp.floor((phi + PI) / (2.0 * PI))
        s.flags = s.flags | FLAG_SLERP
    else:
        # the phase goes on; wrapped to [-pi, pi) (the rose repeats every turn for a whole k)
        # so that float32 keeps it exact
        phi = old.phase + old.spin * s.dur
        if consts.helical_k == wp.floor(consts.helical_k):
            phi = phi - 2.0 * PI * wp.floor((phi + PI) / (2.0 * PI))
        g.phase = phi
        if g.motion != old.motion:
            s.flags = s.flags | FLAG_SLERP
    s.segment = g
    return s


@wp.func
def store_splices(s: BodyStep, i: int, bodies: Bodies):
    """The segment the step's splices left body ``i`` in (stored already where they were
    committed ahead)."""
    if s.ahead != 0:
        return
    store_segment(s.segment, i, s.count + s.spliced, s.rng, s.rate, bodies)
    bodies.splice[i].blend_velocity = s.dv
    if s.new_splice_q != 0:
        bodies.splice_offset[i].splice_orientation = s.q_splice
        bodies.splice_offset[i].splice_rate = s.r1


@wp.func
def splice_orientation_blend(s: BodyStep, segments: int, consts: MotionConstants, launch: Launch) -> BodyStep:
    """Planar <-> rose: the segment's own orientation times the splice offset, its angle
    shrinking as 1 - smoothstep over the blend window (a fixed axis: continuous however fast
    the segment's own orientation turns); FLAG_SLERP cleared once the window is over
    (``segments``: the body's segments so far, its splices in this step counted)."""
    if (s.flags & FLAG_SLERP) == 0:
        return s
    b_tau = consts.blend_fraction * PI
    window = offset_window(3.0 * b_tau, segments)  # the release's is longer (kernels/regime.py)
    x = s.tau / window
    if x >= 1.0:
        s.flags = s.flags - (s.flags & FLAG_SLERP)
        return s
    # the offset (r0 + r1 tau)(1 - S) and its rate (kernels/regime.py)
    op = offset_pose(s.q, s.w_still, rotation_vector(s.q_splice), s.r1, s.tau, window, s.segment.omega,
                     launch.write_output)
    s.q = op.orientation
    s.w_still = op.angular_velocity
    return s


@wp.struct
class WindSample:
    """The wind body ``i`` meets in its step (Sect. 6.2), sampled at the step's start p0."""

    u: wp.vec3  # m/s: the wind the body follows (the target, or the lag's state)
    u_grid: wp.vec3  # m/s: the grids' field at the reference height, blended in time
    u_target: wp.vec3  # m/s: u_grid at the body's height (Eq. 18)
    height_scale: float  # Eq. 18's factor at p0
    height: float  # m: p0's height
    grid_now: wp.vec3  # m/s: the field of the frame's start grid (with the slopes: for the tilt's rate)
    grid_next: wp.vec3  # m/s: the same of the frame's end grid
    slopes: wp.mat33  # (., du/dx, du/dy) of the field blended in time, 1/s (for the tilt's rate)
    response_time: float  # s: the body's lag to the wind (0: none)


@wp.func
def wind_sample(i: int, step: float, bodies: Bodies, wind: WindInput, launch: Launch) -> WindSample:
    """The wind at body ``i``'s step start, linear in time between the frame's two grids (a
    streamed linear B-spline through the per-frame control fields: the wind a body feels is
    continuous, so its path is C1), scaled to its height (Eq. 18), followed with the optional
    response lag (its state stored); with the slopes when the tilt's rate is output."""
    out = WindSample()
    p0 = bodies.position[i]  # where the step starts
    cell = wind_cell(wind.grid_now, wind.origin, wind.cell_size, p0)  # both grids' shape
    w_next = float(launch.substep) / float(launch.substeps)
    tilt_rate = wind.mean_speed > 0.0 and wind.noise_amplitude != 0.0 and launch.write_output != 0
    out.grid_now = wp.vec3(0.0)
    out.grid_next = wp.vec3(0.0)
    out.slopes = wp.mat33(0.0)
    if tilt_rate:
        s_now = wind_bilinear_slopes(wind.grid_now, cell, wind.cell_size)
        s_next = wind_bilinear_slopes(wind.grid, cell, wind.cell_size)
        out.grid_now = wp.vec3(s_now[0, 0], s_now[1, 0], s_now[2, 0])
        out.grid_next = wp.vec3(s_next[0, 0], s_next[1, 0], s_next[2, 0])
        out.slopes = s_now * (1.0 - w_next) + s_next * w_next
    else:
        out.grid_now = wind_bilinear(wind.grid_now, cell)
        if w_next > 0.0:
            out.grid_next = wind_bilinear(wind.grid, cell)
    out.u_grid = out.grid_now
    if w_next > 0.0:
        out.u_grid = out.grid_now * (1.0 - w_next) + out.grid_next * w_next
    out.height = p0[2]
    out.height_scale = height_scale(p0[2], wind.reference_height, wind.z0)
    out.u_target = out.u_grid * out.height_scale
    out.u = out.u_target
    out.response_time = transient_lag(wind.response_time, wind.drag_lag, bodies.motion[i].speed)
    if out.response_time > 0.0:
        a = 1.0 - wp.exp(-step / out.response_time)
        out.u = bodies.wind_velocity[i] + (out.u - bodies.wind_velocity[i]) * a
        bodies.wind_velocity[i] = out.u
    return out


@wp.func
def wind_tilt(s: BodyStep, ws: WindSample, wind: WindInput, launch: Launch, v: BodyVariety) -> BodyStep:
    """Eq. 19: the orientation turned by theta = W N(t), N = |u| / |U| (the grid's field over its
    mean: the height factor of Eq. 18 cancels), at most 1 so that W is the largest angle, about
    the horizontal axis normal to the wind; W and the axis the body's own (``v``, its variety
    record: W times its lean factor, the axis turned about z by its lean-axis offset); on a frame's last
    substep the angular velocity of q_noise * q_still: the still-air rate turned with the tilt,
    plus the tilt's own."""
    u = ws.u
    horiz = wp.vec3(u[0], u[1], 0.0)
    hl = wp.length(horiz)
    if hl <= 1.0e-9:
        return s
    ug = wp.length(ws.u_grid)
    lean = wind.noise_amplitude * v.lean  # the body's own W
    theta = lean * wp.min(ug / wind.mean_speed, 1.0)
    h_dir = horiz / hl
    axis = wp.vec3(-h_dir[1], h_dir[0], 0.0)  # z x h_dir
    # the body's own lean axis: z x h_dir turned about z by its offset (a constant turn: the
    # axis' rate below turns with it)
    ca = float(1.0)
    sa = float(0.0)
    if v.lean_axis != 0.0:
        ca = wp.cos(v.lean_axis)
        sa = wp.sin(v.lean_axis)
        axis = wp.vec3(ca * axis[0] - sa * axis[1], sa * axis[0] + ca * axis[1], 0.0)
    q_noise = wp.quat_from_axis_angle(axis, theta)
    s.q = q_noise * s.q
    if launch.write_output == 0:
        return s
    # the rates of the angle and the axis along the body's path: the grids' blend in time and
    # the bilinear field's slopes along the body's velocity, its height through Eq. 18, the lag
    v_body = s.v_still + s.dv * s.e1 + s.u_carry  # the wind and the flutter's drift
    ug_rate = (ws.grid_next - ws.grid_now) / (launch.dt * float(launch.substeps)) + ws.slopes * wp.vec3(
        0.0, v_body[0], v_body[1])
    u_rate = wp.vec3(0.0)
    if ws.response_time > 0.0:
        u_rate = (ws.u_target - u) / ws.response_time  # the lag's ODE
    else:
        u_rate = ug_rate * ws.height_scale + ws.u_grid * (
            height_scale_slope(ws.height, wind.reference_height, wind.z0) * v_body[2])
    theta_rate = float(0.0)
    if ug < wind.mean_speed and ug > 0.0:
        theta_rate = lean * wp.dot(ws.u_grid, ug_rate) / (ug * wind.mean_speed)
    h_rate = wp.vec3(u_rate[0], u_rate[1], 0.0)
    dir_rate = (h_rate - h_dir * wp.dot(h_dir, h_rate)) / hl
    axis_rate = wp.vec3(-dir_rate[1], dir_rate[0], 0.0)
    if v.lean_axis != 0.0:
        axis_rate = wp.vec3(ca * axis_rate[0] - sa * axis_rate[1], sa * axis_rate[0] + ca * axis_rate[1], 0.0)
    s.w_still = (axis * theta_rate + axis_rate * wp.sin(theta)
                 + wp.cross(axis, axis_rate) * (1.0 - wp.cos(theta)) + wp.quat_rotate(q_noise, s.w_still))
    return s


@wp.struct
class SettleStart:
    """Where a settle's step starts from (:func:`settle_write`): flags != 0 when the body settles
    in this step, with the time since contact at the step's end, the contact point, the slide
    (horizontal velocity, yaw rate) and the contact orientation."""

    flags: int
    elapsed: float  # s
    contact: wp.vec3  # m
    slide: wp.vec3  # (m/s, m/s, rad/s)
    q: wp.quat


@wp.func
def finish_step(s: BodyStep, i: int, flags_in: int, bodies: Bodies, consts: MotionConstants, wind: WindInput,
                launch: Launch, colliders: Any) -> SettleStart:
    """Write body ``i``'s step: on a frame's last substep the instantaneous velocity and angular
    velocity at the frame time (never a difference over the step, which would alias rotations
    beyond pi a step): still-air path, splice blend and wind. A body whose lowest outline point
    reaches the ground in the step starts to settle (:func:`touch_down`: returned, for the
    caller's :func:`settle_write`)."""
    origin = bodies.splice[i].segment_origin
    p1 = origin + s.rel
    q = s.q
    flags = s.flags
    moved = int(0)
    half_size = bodies.half_size[i]
    outline = int(bodies.outline[i])
    if mesh_count(colliders) > 0:
        c = find_contact(colliders, bodies.position[i], bodies.orientation[i], p1, q, half_size, outline)
        if c.hit != 0:
            if not is_steep(colliders, c):
                return touch_surface(s, i, flags, p1, q, c, half_size, outline, bodies, consts)
            push = c.normal * (-c.clearance)
            p1 = p1 + push
            s.shift = s.shift + push
            moved = 1
    else:
        clearance = ground_clearance(i, p1, q, half_size, outline, bodies, consts)
        if clearance <= 0.0:
            return touch_down(s, i, flags, p1, q, clearance, half_size, outline, bodies, consts)
    write_flight(s, i, flags_in, origin, p1, moved, bodies, launch)
    return SettleStart()


@wp.func
def ground_clearance(i: int, p1: wp.vec3, q: wp.quat, half_size: wp.vec2, outline: int, bodies: Bodies,
                     consts: MotionConstants) -> float:
    """How far (m) body ``i``'s lowest outline point is above the flat ground at ``p1``, ``q``
    (<= 0: it touches down); a pile's body touches down half its thickness above it."""
    clearance = p1[2] - consts.ground_height - outline_depth(q, half_size, outline)
    if clearance <= 0.5:  # near the ground: a pile's body touches down half its thickness above it
        clearance = clearance - 0.5 * bodies.thickness[i]
    return clearance


@wp.func
def write_flight(s: BodyStep, i: int, flags_in: int, origin: wp.vec3, p1: wp.vec3, moved: int, bodies: Bodies,
                 launch: Launch):
    """Body ``i``'s flying step written: position ``p1``, its segment origin where it moved
    (from the stored ``origin``), orientation, segment time and flags; on a frame's last substep
    the instantaneous velocity and angular velocity at the frame time."""
    flags = s.flags
    if launch.write_output != 0:
        v_out = wp.vec3(0.0, 0.0, 0.0)
        w_out = wp.vec3(0.0, 0.0, 0.0)
        if (flags & FLAG_LANDED) == 0:
            v_out = s.v_still + s.dv * s.e1 + s.u_carry
            w_out = s.w_still
        bodies.velocity[i] = v_out
        bodies.angular_velocity[i] = w_out
    bodies.position[i] = p1
    # the origin moves with a splice, with what carried the path (s.u_carry) or a push out of a collider
    if s.spliced != 0 or moved != 0 or s.u_carry[0] != 0.0 or s.u_carry[1] != 0.0 or s.u_carry[2] != 0.0:
        bodies.splice[i].segment_origin = origin + s.shift
    bodies.orientation[i] = s.q
    bodies.segment_time[i] = s.tau
    if flags != flags_in:
        bodies.flags[i] = flags


@wp.func
def drift_velocity(state: int, phi: float, drift: float) -> wp.vec3:
    """The flutter's drift (m/s): ``drift`` along the plane of azimuth ``phi`` in PF, else 0."""
    if state != MOTION_PF or drift == 0.0:
        return wp.vec3(0.0, 0.0, 0.0)
    plane = plane_of(phi)
    return wp.vec3(plane[0] * drift, plane[1] * drift, 0.0)


@wp.func
def carry(s: BodyStep, u: wp.vec3) -> BodyStep:
    """The path carried along at ``u`` (m/s) for the step, its origin with it: the wind the body
    follows, or a fluttering body's own drift (Model.body_motion, along its plane of flutter;
    where the drift starts, stops or turns at a splice, the change blends out: :func:`splice`)."""
    s.rel = s.rel + u * s.step
    s.shift = s.shift + u * s.step
    s.u_carry = s.u_carry + u
    return s


@wp.func
def carry_drift(s: BodyStep, u: wp.vec3) -> BodyStep:
    """:func:`carry` for the flutter's drift ``u`` (m/s), over the part of the step in the current
    segment (a splice adds the old segment's part), so that the path does not depend on the step."""
    s.rel = s.rel + u * s.left
    s.shift = s.shift + u * s.left
    s.u_carry = s.u_carry + u
    return s


@wp.func
def settle_slide(step: float, p0: wp.vec3, q0: wp.quat, p1: wp.vec3, q: wp.quat, consts: MotionConstants) -> wp.vec3:
    """The slide a settle starts with, (v_x, v_y (m/s), yaw rate (rad/s)): the kept shares of
    the step's mean horizontal velocity and yaw rate (differences over the ``step`` s from
    (``p0``, ``q0``) to (``p1``, ``q``): the still-air rates are only evaluated on output
    substeps; the yaw rate is the span's heading change, which a tumble about the span leaves
    alone, at most settle_spin_max)."""
    v = (p1 - p0) / step
    yaw_rate = heading_turn(q0, q) / step
    spin = wp.clamp(yaw_rate * consts.settle_spin, -consts.settle_spin_max, consts.settle_spin_max)
    return wp.vec3(v[0] * consts.settle_slide, v[1] * consts.settle_slide, spin)


@wp.func
def touch_down(s: BodyStep, i: int, flags: int, p1: wp.vec3, q: wp.quat, clearance: float, half_size: wp.vec2,
               outline: int, bodies: Bodies, consts: MotionConstants) -> SettleStart:
    """Body ``i``'s lowest outline point reaches the ground in this step (``clearance`` <= 0 m
    at its end, at position ``p1`` and orientation ``q``): the contact where the clearance,
    linear over the step from its start, is 0; the settle (lightfall.kernels.landing) starts
    there from ``q``, with :func:`settle_slide`, and has run for the rest of the step. A body
    that starts the step on or below the ground settles from where it is. The settle's state is stored; its pose is
    the caller's to write."""
    ground = consts.ground_height
    p0 = bodies.position[i]
    q0 = bodies.orientation[i]
    f = contact_fraction(p0[2] - ground - outline_depth(q0, half_size, outline) - 0.5 * bodies.thickness[i], clearance)
    contact = p0 + (p1 - p0) * f
    slide = settle_slide(s.step, p0, q0, p1, q, consts)
    contact = wp.vec3(contact[0], contact[1], ground)
    bodies.splice[i].segment_origin = contact
    bodies.splice[i].blend_velocity = slide
    bodies.splice_offset[i].splice_orientation = q
    st = SettleStart()
    st.flags = flags | FLAG_SETTLING
    st.elapsed = (1.0 - f) * s.step
    st.contact = contact
    st.slide = slide
    st.q = q
    return st


@wp.func
def touch_surface(s: BodyStep, i: int, flags: int, p1: wp.vec3, q: wp.quat, c: Contact, half_size: wp.vec2,
                  outline: int, bodies: Bodies, consts: MotionConstants) -> SettleStart:
    """:func:`touch_down` on a collider's or the terrain's tangent plane at contact ``c``
    (lightfall.kernels.landing.find_contact): the reference point where the outline meets it,
    then by the collider's response a settle against the plane's normal (its normal stored in
    segment_angle), a stick (at rest in the pose it arrived in, the outline on the plane) or a
    removal (hidden: no longer released, at rest)."""
    p0 = bodies.position[i]
    q0 = bodies.orientation[i]
    pc = p0 + (p1 - p0) * c.fraction
    contact = pc - c.normal * wp.dot(pc - c.point, c.normal)
    if c.response == RESPONSE_SETTLE:
        slide = settle_slide(s.step, p0, q0, p1, q, consts)
        bodies.splice[i].segment_origin = contact
        bodies.splice[i].blend_velocity = slide
        bodies.splice_offset[i].splice_orientation = q
        r = bodies.segment[i]
        r.segment_angle = pack_normal(c.normal)
        bodies.segment[i] = r
        st = SettleStart()
        st.flags = flags | FLAG_SETTLING
        st.elapsed = (1.0 - c.fraction) * s.step
        st.contact = contact
        st.slide = slide
        st.q = q
        return st
    landed = flags | FLAG_LANDED
    if c.response == RESPONSE_REMOVE:
        landed = landed - (landed & FLAG_RELEASED)
    bodies.position[i] = contact + c.normal * outline_support(q, c.normal, half_size, outline)
    bodies.orientation[i] = q
    bodies.velocity[i] = wp.vec3(0.0, 0.0, 0.0)
    bodies.angular_velocity[i] = wp.vec3(0.0, 0.0, 0.0)
    bodies.flags[i] = landed
    return SettleStart()


@wp.func
def settle_step(i: int, flags_in: int, bodies: Bodies, launch: Launch) -> SettleStart:
    """A step of body ``i``'s settle: its state in the fields the flight no longer uses
    (lightfall.simulation.types.State: segment_origin, blend_velocity, splice_orientation, segment_time);
    no wind moves it."""
    st = SettleStart()
    st.flags = flags_in
    st.elapsed = bodies.segment_time[i] + launch.dt
    st.contact = bodies.splice[i].segment_origin
    st.slide = bodies.splice[i].blend_velocity
    st.q = bodies.splice_offset[i].splice_orientation
    return st


@wp.func
def settle_write(i: int, flags_in: int, flags: int, elapsed: float, contact: wp.vec3, slide: wp.vec3,
                 q_contact: wp.quat, bodies: Bodies, consts: MotionConstants, launch: Launch, colliders: Any,
                 pile: PileInput):
    """Body ``i``'s settle pose ``elapsed`` s after contact written (its rates on a frame's last
    substep); once at rest the body is landed. With collider meshes the settle is on the
    contact's tangent plane (its normal in segment_angle), pushed out of every surface: each
    step's pose by its reference point, the rest pose also by its outline points, that
    push-out spread over the settle's steps from its second on (rest_push_budget: so that no
    thread makes thirteen queries in one step; docs/design.md §13) and written at rest."""
    half_size = bodies.half_size[i]
    outline = int(bodies.outline[i])
    pose = SettlePose()
    normal = wp.vec3(0.0, 0.0, 1.0)
    if pile.records.shape[0] > 0:  # the pile (lightfall.kernels.pile): on the bodies below it
        if mesh_count(colliders) > 0:
            normal = unpack_normal(bodies.segment[i].segment_angle)
        pose = pile_settle(pile.records[0], i, elapsed, consts.settle_time, contact, slide, q_contact, half_size, outline,
                           normal, launch.clock[0] * launch.substeps + launch.substep)
    elif mesh_count(colliders) > 0:
        normal = unpack_normal(bodies.segment[i].segment_angle)
        pose = settle_pose_on(elapsed, consts.settle_time, contact, slide, q_contact, half_size, outline, normal)
    else:
        pose = settle_pose(elapsed, consts.settle_time, contact, slide, q_contact, half_size, outline,
                           consts.ground_height)
    bodies.orientation[i] = pose.orientation
    bodies.segment_time[i] = elapsed
    if launch.write_output != 0:
        bodies.velocity[i] = pose.velocity
        bodies.angular_velocity[i] = pose.angular_velocity
    position = pose.position
    if pile.records.shape[0] > 0 or mesh_count(colliders) > 0:
        # the step's push-outs, in one call (its mesh queries inlined once): on a mesh outside
        # a pile first the rest pose's (the settle's at x = 1, the same at rest bit for bit),
        # whose outline points a thread made one after another at rest: rest_push_budget of
        # them a step from the settle's second step on, the rest at rest; then this step's pose
        # (its reference point; on a pile at rest its outline points too)
        progress = PushProgress()
        progress.next = PUSH_DONE
        settling = (flags_in & FLAG_SETTLING) != 0
        rest = SettlePose()
        first = int(1)  # 0: the rest pose's push-out goes on
        last = int(1)  # 1: this step's pose is pushed out
        if pile.records.shape[0] == 0:
            progress.next = 0
            if settling:
                r = bodies.splice_offset[i]
                progress.next = int(r.rest_next)
                progress.point = r.splice_rate
            if pose.at_rest != 0:
                first = 0
                last = 0
                rest = pose
            elif settling and progress.next != PUSH_DONE:
                first = 0
                rest = settle_pose_on(consts.settle_time, consts.settle_time, contact, slide, q_contact, half_size,
                                      outline, normal)
            if first == 0 and progress.next == 0:
                progress.point = rest.position
        for k in range(first, last + 1):
            p = position
            q = pose.orientation
            points = pose.at_rest
            resume = int(0)
            budget = int(-1)
            if k == 0:
                p = progress.point
                q = rest.orientation
                points = 1
                resume = progress.next
                if pose.at_rest == 0:
                    budget = rest_push_budget(elapsed, consts.settle_time, launch.dt, outline)
            pushed = push_out_from(colliders, p, q, half_size, outline, points, resume, budget)
            if k == 0:
                progress = pushed
            else:
                position = pushed.point
        if pose.at_rest != 0 and pile.records.shape[0] == 0:
            position = progress.point  # at rest: the rest pose pushed out
        elif pile.records.shape[0] == 0 and (first == 0 or not settling):
            # how far the rest pose's push-out has come (0 at the touchdown: not begun)
            r = bodies.splice_offset[i]
            r.splice_rate = progress.point
            r.rest_next = progress.next
            bodies.splice_offset[i] = r
    bodies.position[i] = position
    if pose.at_rest != 0:
        flags = (flags - (flags & FLAG_SETTLING)) | FLAG_LANDED
    if flags != flags_in:
        bodies.flags[i] = flags


# ----------------------------------------------------------------------------------------------
# the pile (lightfall.kernels.pile): a resting body set moving again


@wp.func
def restart_hop(i: int, bodies: Bodies, consts: MotionConstants) -> Hop:
    """How body ``i`` flies when :func:`restart_flight` sets it moving again (the pile's hops,
    lightfall.kernels.pile.hop_speed): its transient when transients are on, else its first
    segment with the splice blend's time constant blend_fraction pi / Omega (s)."""
    h = Hop()
    h.transient = consts.transient
    h.speed = bodies.motion[i].speed
    h.gravity = consts.gravity
    h.flight_time = consts.blend_fraction * PI / bodies.motion[i].omega
    return h


@wp.func
def restart_flight(i: int, flags_in: int, velocity: wp.vec3, bodies: Bodies, db: Database, consts: MotionConstants,
                   launch: Launch):
    """Body ``i``, resting, flies again from its pose: a new first segment of its main regime
    drawn as at release (:func:`begin_bodies`) from its own stream, its plane along the span's
    heading, the velocity mismatch from ``velocity`` (m/s) blending out and the orientation
    turning out from the resting one (FLAG_SLERP); with transients on, first its transient
    from ``velocity``, as at release."""
    r = bodies.segment[i]
    rng = r.rng
    k = get_regime(flags_in)
    side = int(1)
    if wp.randf(rng) < 0.5:
        side = -1
    state = initial_state(consts, k, wp.randf(rng))
    d = draw_segment(consts, state, rng)
    omega = bodies.motion[i].omega * d.variety[0]
    g = start_segment(db, consts, state, side, d, omega, bodies.motion[i].speed / omega,
                      bodies.variety[i].amplitude, bodies.motion[i].bank)
    q = bodies.orientation[i]
    span = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    g.phase = wp.atan2(span[1], span[0])
    if not is_planar(state):
        g.angle = wp.vec2(g.phase, 0.0)
    start = still_eval(db, consts, g, 0.0, WANT_ORIENTATION | WANT_VELOCITY)
    bodies.splice[i].segment_origin = bodies.position[i] - start.offset
    bodies.segment_time[i] = 0.0
    store_segment(g, i, r.segment_count, d.rng, d.variety[0], bodies)
    bodies.splice[i].blend_velocity = velocity - start.velocity - drift_velocity(state, g.phase, bodies.motion[i].drift)
    bodies.splice_offset[i].splice_orientation = wp.quat_inverse(start.orientation) * q
    flags = state | (k << REGIME_SHIFT) | FLAG_RELEASED | FLAG_SLERP
    if side > 0:
        flags = flags | FLAG_SIDE
    bodies.flags[i] = flags
    if launch.write_output != 0 or consts.transient != 0:
        bodies.velocity[i] = velocity
        bodies.angular_velocity[i] = wp.vec3(0.0, 0.0, 0.0)
    if consts.transient != 0:
        # in its transient, as at release (lightfall.kernels.transient): the air at its height
        # (wind, jets) carries it until it hands over to the segment drawn here
        bodies.splice[i].segment_origin = bodies.position[i]
        bodies.splice[i].blend_velocity = wp.vec3(0.0, 0.0, 0.0)
        bodies.flags[i] = flags | FLAG_TRANSIENT


@wp.func
def path_step(s: BodyStep, i: int, bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
              launch: Launch, colliders: Any, volume: Any) -> BodyStep:
    """The step's path: its segments' (:func:`segment_step`), or in its release transient the
    drag's (lightfall.kernels.transient.transient_step, handed the first segment's start), and
    where the transient ends within the step, the first segment's for the rest of it."""
    if (s.flags & FLAG_TRANSIENT) == 0:
        return segment_step(s, i, bodies, db, consts, launch, 0)
    t = transient_step(s, i, bodies, consts, wind, launch, colliders, volume,
                       still_eval(db, consts, s.segment, 0.0, WANT_ORIENTATION | WANT_VELOCITY),
                       drift_velocity(s.segment.motion, s.segment.phase, s.drift))
    if (t.flags & FLAG_TRANSIENT) != 0:
        return t
    return segment_step(t, i, bodies, db, consts, launch, 0)  # handed over: the rest of the step on its path


@wp.struct
class NoWind:
    """Still air for the common step's kernel (:func:`flying_step`): the wind's code not
    compiled in (``wind_on`` constant 0, dropped), so that a scene without wind runs the
    smallest kernel; a scene with wind passes its WindInput."""

    unused: int


@wp.func
def wind_on(wind: NoWind) -> int:
    return 0


@wp.func
def wind_on(wind: WindInput) -> int:
    return wind.enabled


@wp.func
def flying_wind(s: BodyStep, i: int, bodies: Bodies, wind: NoWind, launch: Launch, volume: Any) -> BodyStep:
    return s


@wp.func
def flying_wind(s: BodyStep, i: int, bodies: Bodies, wind: WindInput, launch: Launch, volume: Any) -> BodyStep:
    """The wind carries the common step's path (the grid's, plus the user's wind ``volume``'s
    where it has one) and tilts the body, as in advance_rest (out of any roof's shadow: the
    exposure there is 1)."""
    ws = wind_sample(i, s.step, bodies, wind, launch)
    u = ws.u
    if volume_enabled(volume) != 0:
        t0 = step_start(launch)
        u = u + volume_wind(volume, bodies.position[i], t0)
    s = carry(s, u)
    if wind.mean_speed > 0.0 and wind.noise_amplitude != 0.0:
        s = wind_tilt(s, ws, wind, launch, bodies.variety[i])
    return s


@wp.func
def wind_lag(i: int, bodies: Bodies, wind: NoWind) -> wp.vec3:
    return wp.vec3(0.0)


@wp.func
def wind_lag(i: int, bodies: Bodies, wind: WindInput) -> wp.vec3:
    """Body ``i``'s wind response state (m/s), which :func:`wind_sample` moves on."""
    return bodies.wind_velocity[i]


@wp.func
def restore_lag(i: int, bodies: Bodies, wind: NoWind, lag: wp.vec3):
    return


@wp.func
def restore_lag(i: int, bodies: Bodies, wind: WindInput, lag: wp.vec3):
    """Put body ``i``'s wind response state back (a step left to advance_rest, which samples
    the wind again from it)."""
    bodies.wind_velocity[i] = lag


@wp.struct
class SplicesQueued:
    """The common step's kernel leaves a step with a splice to :func:`advance_rest` (its
    segment's closed form evaluated once: the smallest kernel)."""

    unused: int


@wp.struct
class SplicesInline:
    """The common step's kernel splices too (:func:`segment_step`: the Markov step, the next
    segment and the splice's offsets in it), so that a flying body's splice does not queue for
    the rest's kernel; a larger kernel that every warp with a splicing body runs through."""

    unused: int


@wp.struct
class SplicesAhead:
    """As SplicesQueued, and a written step whose next step ends its segment is marked
    STEP_WRITTEN_DUE (_ROSE: :func:`written_due`): the split "ahead" commits that splice at the next step's start
    (:func:`splice_ahead`), so that its step is the common kernel's too."""

    unused: int


#: What :func:`flying_step` does with a splice (:func:`splice_mode` of its ``splices`` type).
SPLICES_QUEUED = wp.constant(0)
SPLICES_INLINE = wp.constant(1)
SPLICES_AHEAD = wp.constant(2)


@wp.func
def splice_mode(splices: SplicesQueued) -> int:
    return SPLICES_QUEUED


@wp.func
def splice_mode(splices: SplicesInline) -> int:
    return SPLICES_INLINE


@wp.func
def splice_mode(splices: SplicesAhead) -> int:
    return SPLICES_AHEAD


@wp.func
def resume_ahead(s: BodyStep, i: int, bodies: Bodies, splices: SplicesQueued) -> BodyStep:
    return s


@wp.func
def resume_ahead(s: BodyStep, i: int, bodies: Bodies, splices: SplicesInline) -> BodyStep:
    return s


@wp.func
def resume_ahead(s: BodyStep, i: int, bodies: Bodies, splices: SplicesAhead) -> BodyStep:
    """Body ``i``'s step as :func:`load_step` loaded it, where its splices were committed ahead
    (FLAG_AHEAD: :func:`splice_ahead`): going on where they left it (only the split "ahead"'s
    kernels have this code: it costs the others' registers)."""
    if (s.flags & FLAG_AHEAD) == 0:
        return s
    p = bodies.pending[i]
    s.flags = s.flags - FLAG_AHEAD
    s.shift = p.shift
    s.tau = p.tau
    s.left = p.left
    s.segment.omega = p.omega
    s.segment.ell = p.ell
    s.spliced = p.spliced
    s.count = s.count - p.spliced  # the record counts them already
    s.ahead = 1
    return s


#: The flags of a body :func:`flying_step` may take (of those under FLYING_MASK): released,
#: neither in its transient, settling nor landed.
FLYING_MASK = wp.constant(int(FLAG_RELEASED | FLAG_TRANSIENT | FLAG_SETTLING | FLAG_LANDED))
#: What :func:`flying_step` did with a body's step: left it to :func:`advance_rest`, wrote it,
#: or left it as a step near a mesh (a settle, or a step that reaches below a mesh's height
#: bound: its mesh queries cost many times another step's; :func:`enqueue` puts it apart).
STEP_LEFT = wp.constant(0)
STEP_WRITTEN = wp.constant(1)
STEP_LEFT_NEAR = wp.constant(2)
#: (under SplicesAhead) written, and the next step ends the segment: :func:`enqueue_ahead`.
STEP_WRITTEN_DUE = wp.constant(3)
#: The same for a body on Eq. 7's rose (:func:`enqueue_ahead` queues the two kinds apart).
STEP_WRITTEN_DUE_ROSE = wp.constant(5)


@wp.func
def written_due(motion: int) -> int:
    """What :func:`flying_step` returns for a written step whose next step ends its segment of
    ``motion``: STEP_WRITTEN_DUE for a planar motion, STEP_WRITTEN_DUE_ROSE for a rose."""
    if is_planar(motion):
        return STEP_WRITTEN_DUE
    return STEP_WRITTEN_DUE_ROSE


@wp.func
def flying_step(i: int, flags_in: int, bodies: Bodies, db: Database, consts: MotionConstants, wind: Any,
                launch: Launch, colliders: Any, volume: Any, pile: PileInput, splices: Any) -> int:
    """The common step, on its own so that it stays small: a released body flying (in the grid's
    wind, out of any roof's shadow) whose step ends inside its segment and above the ground
    (its segment's path at the step's end, the splice offset turning out, the flutter's drift,
    the wind's carry and tilt), in a shot also clear of every
    mesh by their bounding boxes and height bounds (lightfall.kernels.landing.clear_of_colliders);
    and the steps in which nothing moves (a body not released yet, a landed one outside a pile).
    With ``splices`` a SplicesInline, also the steps in which its segment ends (the splices).
    Returns STEP_WRITTEN with the step written; STEP_LEFT (STEP_LEFT_NEAR: a settle or a step
    near a mesh in a shot), having written nothing, for every other step (a splice
    under SplicesQueued, a touchdown, a step near a mesh or a moving collider, a transient, a settle, a roof's wind
    shadow, a wind volume in a kernel without the wind's code (the volume is sampled with the
    grid's wind: ``wind`` a WindInput), a pile's resting bodies: :func:`advance_rest`'s). The same functions as
    advance_rest's path in the same order: the same results."""
    if volume_enabled(volume) != 0 and wind_on(wind) == 0:
        return STEP_LEFT  # a volume's wind: the kernel with the wind's code (its volume sampled in flying_wind)
    if (flags_in & (FLAG_RELEASED | FLAG_LANDED | FLAG_SETTLING)) == 0:
        if release_step(i, flags_in, bodies, launch) < 0.0:
            return STEP_WRITTEN  # not released by the step's end: nothing moves
        return STEP_LEFT
    if (flags_in & FLAG_LANDED) != 0 and pile.records.shape[0] == 0:
        if launch.write_output != 0:
            bodies.velocity[i] = wp.vec3(0.0, 0.0, 0.0)
            bodies.angular_velocity[i] = wp.vec3(0.0, 0.0, 0.0)
        return STEP_WRITTEN  # at rest
    if (flags_in & FLYING_MASK) != FLAG_RELEASED:
        if (flags_in & FLAG_SETTLING) != 0 and mesh_count(colliders) > 0:
            return STEP_LEFT_NEAR  # a settle on a mesh: a query every step
        return STEP_LEFT
    if mesh_count(colliders) > 0:
        if pile.records.shape[0] > 0 and near_moving(colliders, bodies.position[i], 0.2):
            return STEP_LEFT  # a moving collider may knock it on (advance_rest's flying_push)
        if wind_on(wind) != 0 and under_shadow(colliders, bodies.position[i]):
            return STEP_LEFT  # a roof's wind shadow: a ray (advance_rest's wind_exposure)
    s = resume_ahead(load_step(i, flags_in, launch.dt, bodies, db), i, bodies, splices)
    if s.tau >= s.dur:
        if splice_mode(splices) != SPLICES_INLINE:
            return STEP_LEFT  # a splice
        s = segment_step(s, i, bodies, db, consts, launch, 0)  # the splices in this kernel
    else:
        b_tau = consts.blend_fraction * PI  # as segment_step's single pass
        want = WANT_ORIENTATION
        if launch.write_output != 0:
            want = WANT_ORIENTATION | WANT_VELOCITY | WANT_ANGULAR_VELOCITY
        ev = still_eval(db, consts, s.segment, s.tau, want)
        e_t = wp.exp(-s.tau / b_tau)
        s.rel = s.shift + ev.offset + s.dv * (b_tau / s.segment.omega) * (1.0 - e_t)
        s = segment_end_pose(s, ev, e_t)
    s = splice_orientation_blend(s, s.count + s.spliced, consts, launch)
    if s.segment.motion == MOTION_PF and s.drift != 0.0:
        s = carry_drift(s, drift_velocity(s.segment.motion, s.segment.phase, s.drift))
    lag = wp.vec3(0.0)
    if wind_on(wind) != 0:
        # the wind carries the path and tilts the body, as in advance_rest (its response lag's
        # state, which wind_sample moves on, put back where the step is left to advance_rest)
        lag = wind_lag(i, bodies, wind)
        s = flying_wind(s, i, bodies, wind, launch, volume)
    origin = bodies.splice[i].segment_origin
    p1 = origin + s.rel
    clear = True
    if mesh_count(colliders) > 0:
        # the shot: no contact with the floor or a mesh, known without a mesh query
        # (a QueryColliders: the meshes queried, lightfall.kernels.motion.near_step)
        clear = clear_of_colliders(colliders, bodies.position[i], bodies.orientation[i], p1, s.q,
                                   bodies.half_size[i], int(bodies.outline[i]))
    elif p1[2] - consts.ground_height <= consts.reach_bound:  # (higher: its outline is not read)
        if ground_clearance(i, p1, s.q, bodies.half_size[i], int(bodies.outline[i]), bodies, consts) <= 0.0:
            clear = False  # a touchdown
    if not clear:  # near a surface or touching down: advance_rest's
        if wind_on(wind) != 0:
            restore_lag(i, bodies, wind, lag)
        if mesh_count(colliders) > 0:
            return STEP_LEFT_NEAR  # its mesh queries
        return STEP_LEFT
    if s.spliced != 0:
        store_splices(s, i, bodies)
    write_flight(s, i, flags_in, origin, p1, 0, bodies, launch)
    if splice_mode(splices) == SPLICES_AHEAD and s.tau + s.segment.omega * launch.dt >= s.dur:
        return written_due(s.segment.motion)  # (a hint: splice_ahead checks it again)
    return STEP_WRITTEN


@wp.func
def near_place(queue: wp.array(dtype=wp.int32), j: int) -> int:
    """The place in ``queue`` of the j-th step near a mesh (:func:`enqueue` fills them from the
    queue's end)."""
    return queue.shape[0] - 1 - j


#: Bits an axis of the grid the steps near a mesh are sorted by before their launch
#: (:func:`near_cells`, :func:`near_scatter`): 64 x 64 cells over the meshes' box, in Z order,
#: the settles' cells first, then the flights' (:func:`near_key`).
NEAR_SORT_BITS = 6
NEAR_SORT_SIDE = wp.constant(1 << NEAR_SORT_BITS)
NEAR_SORT_GRID = wp.constant((1 << NEAR_SORT_BITS) ** 2)
#: The sort's keys (the length of its counts: lightfall.simulation.simulator): a grid's cells
#: for the settles and for the flights.
NEAR_SORT_CELLS = 2 * (1 << NEAR_SORT_BITS) ** 2


@wp.func
def near_cell(p: wp.vec3, origin: wp.vec2, inv_cell: float) -> int:
    """The cell of position ``p`` (m) in the grid of :data:`NEAR_SORT_SIDE` cells a side from
    ``origin`` (m, x and y) at ``inv_cell`` cells a metre, outside it the nearest edge cell, its
    index along a Z-order curve (cells near each other mostly get near indices)."""
    top = float(NEAR_SORT_SIDE - 1)
    cx = int(wp.clamp(wp.floor((p[0] - origin[0]) * inv_cell), 0.0, top))
    cy = int(wp.clamp(wp.floor((p[1] - origin[1]) * inv_cell), 0.0, top))
    key = int(0)
    for b in range(wp.static(NEAR_SORT_BITS)):
        key = key | (((cx >> b) & 1) << (2 * b)) | (((cy >> b) & 1) << (2 * b + 1))
    return key


@wp.func
def near_key(i: int, bodies: Bodies, origin: wp.vec2, inv_cell: float) -> int:
    """Body ``i``'s key in the sort of the steps near a mesh: a settle's cell (:func:`near_cell`),
    a flight's after every settle's, so that a near launch's warp runs one of the two code
    paths (a settle's push-out or a flight's contact search), not both one after the other."""
    key = near_cell(bodies.position[i], origin, inv_cell)
    if (bodies.flags[i] & FLAG_SETTLING) == 0:
        key = key + NEAR_SORT_GRID
    return key


@wp.kernel(enable_backward=False)
def near_cells(bodies: Bodies, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), origin: wp.vec2,
               inv_cell: float, cell_count: wp.array(dtype=wp.int32), body: wp.array(dtype=wp.int32),
               rank: wp.array(dtype=wp.int32), stride: int):
    """The first of the two launches that sort the steps near a mesh by kind and place
    (``stride`` threads in turn over the queue's near part, :func:`enqueue`): each step's body
    kept (``body``), its key (:func:`near_key`) counted (``cell_count``, zero before) and its
    rank among the key's (``rank``). On a GPU the common step's warps queue them in whatever
    order they run, so that a near launch's warp took settles and flights 37 m apart, mostly
    running one code path at a time with a few of its lanes; sorted, a warp's bodies take one
    path in one or two cells, their queries reading the same nodes. Each body's step is its
    own: the order changes no result."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        i = queue[near_place(queue, j)]
        body[j] = i
        rank[j] = wp.atomic_add(cell_count, near_key(i, bodies, origin, inv_cell), 1)
        j += stride


@wp.kernel(enable_backward=False)
def near_scatter(bodies: Bodies, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), origin: wp.vec2,
                 inv_cell: float, cell_start: wp.array(dtype=wp.int32), body: wp.array(dtype=wp.int32),
                 rank: wp.array(dtype=wp.int32), stride: int):
    """The second: each kept body placed back into the queue's near part at its cell's start
    (``cell_start``: the exclusive prefix sum of :func:`near_cells`' counts) plus its rank."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        i = body[j]
        queue[near_place(queue, cell_start[near_key(i, bodies, origin, inv_cell)] + rank[j])] = i
        j += stride


@wp.func
def enqueue(queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), i: int, left: int):
    """Queue body ``i`` for a later launch as :func:`flying_step` left it (``left``): a step
    near a mesh from the queue's end (``queued[1]`` of them), any other from its start
    (``queued[0]``); a written step not at all."""
    if left == STEP_LEFT_NEAR:
        queue[near_place(queue, wp.atomic_add(queued, 1, 1))] = i
    elif left == STEP_LEFT:
        queue[wp.atomic_add(queued, 0, 1)] = i


@wp.func
def enqueue_ahead(ahead: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), i: int, left: int):
    """Queue body ``i`` for the next step's :func:`splice_ahead` where :func:`flying_step` wrote
    its step and its next step ends its segment (:func:`written_due`): a planar motion's from the
    queue's start (``count[0]`` of them), an Eq. 7 rose's from its end (``count[1]``), so that a
    warp of the splices' kernel (:func:`queued_body`) mostly runs one of the two kinds' code
    (their segment's path, its next segment's start) instead of both one after the other: the
    queue's order comes from the common kernel's warps, each of which queues the few of its
    bodies that are due, in whatever order the warps run. The order changes no result."""
    if left == STEP_WRITTEN_DUE:
        ahead[wp.atomic_add(count, 0, 1)] = i
    elif left == STEP_WRITTEN_DUE_ROSE:
        ahead[near_place(ahead, wp.atomic_add(count, 1, 1))] = i


@wp.func
def queue_due(i: int, bodies: Bodies, db: Database, launch: Launch, ahead: wp.array(dtype=wp.int32),
              count: wp.array(dtype=wp.int32)):
    """After its step in the rest's launch, body ``i`` queued for the next step's
    :func:`splice_ahead` where it flies on and its next step ends its segment (as that loads it)."""
    flags = bodies.flags[i]
    if (flags & FLYING_MASK) == FLAG_RELEASED:
        s = load_step(i, flags, launch.dt, bodies, db)
        if s.tau >= s.dur:
            enqueue_ahead(ahead, count, i, written_due(s.segment.motion))


@wp.func
def splice_ahead(i: int, flags: int, bodies: Bodies, db: Database, consts: MotionConstants, launch: Launch,
                 colliders: Any, pile: PileInput):
    """At the step's start, body ``i``'s splices in the step, committed (the split "ahead", flat
    ground): a flying body whose segment ends in the step splices as :func:`segment_step` would
    (the same code, the same order), stores the segment it is left in (:func:`store_splices`)
    and what the step goes on from (PendingRecord; FLAG_AHEAD), so that the step's own launch
    (:func:`load_step`) ends the step in the common kernel, written in order with every other
    body's, and the splicing bodies, scattered, read and write only their records here: the
    same results. A splice depends only on the segment that ends, never on the wind or the
    ground. A body not flying, near a moving collider of a pile (which may knock it on before
    its path: :func:`advance_rest`), whose segment does not end in the step, or with more
    splices than a step takes (MAX_SPLICES_PER_STEP), is left as it is."""
    if (flags & FLYING_MASK) != FLAG_RELEASED:
        return
    if pile.records.shape[0] > 0 and near_moving(colliders, bodies.position[i], 0.2):
        return
    s = load_step(i, flags, launch.dt, bodies, db)
    if s.tau < s.dur:
        return
    s = segment_step(s, i, bodies, db, consts, launch, 1)
    if s.tau >= s.dur:
        return  # (nothing stored: the step's own launch splices on)
    store_splices(s, i, bodies)
    p = PendingRecord()
    p.shift = s.shift
    p.tau = s.tau
    p.left = s.left
    p.omega = s.segment.omega
    p.ell = s.segment.ell
    p.spliced = s.spliced
    bodies.pending[i] = p
    bodies.flags[i] = s.flags | FLAG_AHEAD


@wp.func
def queued_count(queued: wp.array(dtype=wp.int32)) -> int:
    """The bodies in a queue (:func:`enqueue`)."""
    return queued[0] + queued[1]


@wp.func
def queued_body(queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), j: int) -> int:
    """The queue's ``j``-th body (j < :func:`queued_count`), the steps near a mesh first (in the
    splices' queue the roses: :func:`enqueue_ahead`): a
    launch's threads, each taking the bodies j, j + stride, ..., share those out one or two a
    thread (placed among the rest by the order their warps queued them, a few threads would
    take many: the launch lasts as long as its slowest thread)."""
    near = queued[1]
    if j < near:
        return queue[near_place(queue, j)]
    return queue[j - near]


@wp.func
def near_step(i: int, bodies: Bodies, db: Database, consts: MotionConstants, wind: Any, launch: Launch,
              colliders: Colliders, volume: Any, pile: PileInput, splices: Any) -> int:
    """Body ``i``'s step near a mesh (:func:`flying_step` left it STEP_LEFT_NEAR), taken apart
    from the rest's kernel where it needs none of the rest's code: a settle on a mesh outside a
    pile (:func:`settle_step`, :func:`settle_write`: a closest-point query a step, and one or
    two more of its rest pose's push-out until that is done: rest_push_budget), or a flying body's
    common step whose outline meets no surface (:func:`flying_step` with the meshes queried: a
    QueryColliders, one query where the outline reaches the surface, two where the step's ray
    is cast). Returns what flying_step
    returns (STEP_WRITTEN, STEP_WRITTEN_DUE or _ROSE: written); any other step (a touchdown, a steep
    face, a splice under SplicesQueued, a pile's settle) is left, having written nothing, to
    :func:`advance_rest`. The same functions as advance_rest's in the same order: the same
    results."""
    flags = bodies.flags[i]
    if (flags & (FLAG_SETTLING | FLAG_LANDED)) == FLAG_SETTLING and pile.records.shape[0] == 0:
        st = settle_step(i, flags, bodies, launch)
        settle_write(i, flags, st.flags, st.elapsed, st.contact, st.slide, st.q, bodies, consts, launch, colliders,
                     pile)
        return STEP_WRITTEN
    meshes = QueryColliders()
    meshes.meshes = colliders
    return flying_step(i, flags, bodies, db, consts, wind, launch, meshes, volume, pile, splices)


@wp.func
def near_written(left: int) -> bool:
    """Whether :func:`near_step` wrote the step."""
    return left == STEP_WRITTEN or left == STEP_WRITTEN_DUE or left == STEP_WRITTEN_DUE_ROSE


@wp.func
def advance_body(i: int, bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                 colliders: Any, volume: Any, pile: PileInput):
    """Advance body ``i`` by one step of ``launch.dt`` seconds: substep ``launch.substep`` of the
    frame ``launch.clock[0]`` (landed and not yet released bodies do not move, settling ones
    settle); ``colliders`` the meshes it lands on and that may shadow the wind (a Colliders, or
    a NoColliders: the flat ground), ``volume`` the user's wind volume added to the wind (a
    VolumeWind, or a NoVolume). The common step first (:func:`flying_step`, in still air), the
    rest after."""
    flags_in = bodies.flags[i]
    if wind.enabled == 0:  # the common step in still air only: in one launch the wind's is the rest's
        if flying_step(i, flags_in, bodies, db, consts, NoWind(), launch, colliders, volume, pile,
                       SplicesQueued()) == STEP_WRITTEN:
            return
    advance_rest(i, flags_in, bodies, db, consts, wind, launch, colliders, volume, pile, SplicesQueued())


@wp.func
def advance_rest(i: int, flags_in: int, bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                 launch: Launch, colliders: Any, volume: Any, pile: PileInput, splices: Any):
    """Body ``i``'s step (flags ``flags_in`` as it starts) in every case :func:`flying_step`
    leaves: the pile's resting bodies, the release, the transient, splices, wind, meshes, the
    landing and the settle."""
    if (flags_in & (FLAG_LANDED | FLAG_SETTLING)) != 0 and pile.records.shape[0] > 0:
        # the pile (lightfall.kernels.pile): a resting body pushed, carried or lifted again
        r = resting_step(pile.records[0], i, int((flags_in & FLAG_LANDED) != 0), bodies.position[i],
                         bodies.orientation[i], restart_hop(i, bodies, consts), colliders, wind.enabled, wind.grid,
                         wind.origin, wind.cell_size, consts.jets, step_start(launch), launch.dt)
        if r.moved != 0:
            bodies.splice[i].segment_origin = bodies.splice[i].segment_origin + (r.point - bodies.position[i])
            bodies.position[i] = r.point
        if r.go != 0:
            restart_flight(i, flags_in, r.velocity, bodies, db, consts, launch)
            leave_pile(pile.records[0], i)
            return
    if (flags_in & FLAG_LANDED) != 0:
        if launch.write_output != 0:
            bodies.velocity[i] = wp.vec3(0.0, 0.0, 0.0)
            bodies.angular_velocity[i] = wp.vec3(0.0, 0.0, 0.0)
        return
    st = SettleStart()
    if (flags_in & FLAG_SETTLING) != 0:
        st = settle_step(i, flags_in, bodies, launch)
    else:
        if (flags_in & FLAG_RELEASED) != 0 and near_moving(colliders, bodies.position[i], 0.2) and pile.records.shape[0] > 0:
            # the pile: a moving collider that moved into a flying body knocks it on (lightfall.kernels.pile)
            r = flying_push(pile.records[0], i, bodies.position[i], bodies.orientation[i], restart_hop(i, bodies, consts),
                            colliders)
            if r.go != 0:
                bodies.splice[i].segment_origin = bodies.splice[i].segment_origin + (r.point - bodies.position[i])
                bodies.position[i] = r.point
                restart_flight(i, flags_in, r.velocity, bodies, db, consts, launch)
                return
        step = release_step(i, flags_in, bodies, launch)
        if step < 0.0:
            return
        s = resume_ahead(load_step(i, flags_in | FLAG_RELEASED, step, bodies, db), i, bodies, splices)
        s = path_step(s, i, bodies, db, consts, wind, launch, colliders, volume)
        if s.spliced != 0:
            store_splices(s, i, bodies)
        s = splice_orientation_blend(s, s.count + s.spliced, consts, launch)
        if s.segment.motion == MOTION_PF and s.drift != 0.0:
            s = carry_drift(s, drift_velocity(s.segment.motion, s.segment.phase, s.drift))
        if wind.enabled != 0 and (flags_in & FLAG_TRANSIENT) == 0:
            ws = wind_sample(i, s.step, bodies, wind, launch)
            u = ws.u
            if volume_enabled(volume) != 0:
                t0 = step_start(launch)
                u = u + volume_wind(volume, bodies.position[i], t0)
            if mesh_count(colliders) > 0:
                u = u * wind_exposure(colliders, bodies.position[i])  # a roof's wind shadow
            s = carry(s, u)
            if wind.mean_speed > 0.0 and wind.noise_amplitude != 0.0:
                s = wind_tilt(s, ws, wind, launch, bodies.variety[i])
        st = finish_step(s, i, flags_in, bodies, consts, wind, launch, colliders)
    # a settling body's pose, written at one place (the settle's code is inlined once)
    if st.flags != 0:
        settle_write(i, flags_in, st.flags, st.elapsed, st.contact, st.slide, st.q, bodies, consts, launch, colliders,
                     pile)


def _advance_bodies(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                    pile: PileInput):
    """Advance every body by one step (``launch``) over the flat ground, splices inline;
    velocities written on a frame's last substep; ``pile`` the landed bodies' contact structure
    (one record; none: no pile)."""
    advance_body(wp.tid(), bodies, db, consts, wind, launch, NoColliders(), NoVolume(), pile)


def _advance_bodies_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                         pile: PileInput, colliders: Colliders, volume: VolumeWind):
    """The same inside the user's shot: landing on the ``colliders`` meshes, blown by ``volume``
    (no common step of its own: :func:`flying_step` is the flat ground's)."""
    i = wp.tid()
    advance_rest(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume, pile, SplicesQueued())


def _advance_flying(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                   pile: PileInput):
    """The split step's first launch over every body (flat ground): the common step
    (:func:`flying_step`); every other body marked FLAG_DEFERRED for :func:`_advance_deferred`."""
    i = wp.tid()
    flags_in = bodies.flags[i]
    done = STEP_LEFT
    if wind.enabled == 0:  # (the wind's bodies all deferred: this kernel has no wind code)
        done = flying_step(i, flags_in, bodies, db, consts, NoWind(), launch, NoColliders(), NoVolume(), pile,
                           SplicesQueued())
    if done != STEP_WRITTEN:
        bodies.flags[i] = flags_in | FLAG_DEFERRED


def _advance_deferred(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                      pile: PileInput):
    """The split step's second launch: the bodies :func:`_advance_flying` deferred, their mark
    cleared (:func:`advance_rest`)."""
    i = wp.tid()
    flags = bodies.flags[i]
    if (flags & FLAG_DEFERRED) == 0:
        return
    flags_in = flags - FLAG_DEFERRED
    bodies.flags[i] = flags_in
    advance_rest(i, flags_in, bodies, db, consts, wind, launch, NoColliders(), NoVolume(), pile, SplicesQueued())


# The queued split's launches. The first queues what the common step leaves (:func:`enqueue`:
# a queue and its two counts, zero before the launch); a later one loops ``stride`` threads over
# the queue (thread j takes its bodies j, j + stride, ... below :func:`queued_count`, the steps
# near a mesh first: :func:`queued_body`). On a GPU the stride is the threads the
# multiprocessors hold at once: the queue's length is known only on the device, and a launch
# over every body spent most of its time in blocks of threads with nothing to do. Each body's
# step is its own, so neither the queue's order nor the stride changes anything.


def _advance_flying_queue(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                          pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32)):
    """The queued split step's first launch over every body (flat ground, still air): the
    common step (:func:`flying_step`); every other body queued for the next launch."""
    i = wp.tid()
    left = STEP_LEFT
    if wind.enabled == 0:  # (the wind's bodies all queued: this kernel has no wind code)
        left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, NoColliders(), NoVolume(), pile,
                           SplicesQueued())
    enqueue(queue, queued, i, left)


def _advance_flying_queue_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, queue: wp.array(dtype=wp.int32),
                               queued: wp.array(dtype=wp.int32)):
    """The same in the grid's wind (the wind's code compiled in: a larger kernel)."""
    i = wp.tid()
    enqueue(queue, queued, i, flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch, NoColliders(),
                                          NoVolume(), pile, SplicesQueued()))


def _advance_ahead(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                   pile: PileInput, ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32),
                   stride: int):
    """The split "ahead"'s first launch: the splices the step before queued
    (:func:`enqueue_ahead`), committed (:func:`splice_ahead`), ``stride`` threads in turn."""
    j = wp.tid()
    count = queued_count(ahead_count)
    while j < count:
        i = queued_body(ahead, ahead_count, j)
        splice_ahead(i, bodies.flags[i], bodies, db, consts, launch, NoColliders(), pile)
        j += stride


def _advance_flying_ahead(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                          pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                          ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """The split "ahead"'s common step (still air) over every body, the splices committed ahead
    among them: every other body queued as :func:`_advance_flying_queue` queues it, and a body
    whose next step ends its segment queued for the next step's :func:`_advance_ahead`."""
    i = wp.tid()
    left = STEP_LEFT
    if wind.enabled == 0:  # (the wind's bodies all queued: this kernel has no wind code)
        left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, NoColliders(), NoVolume(), pile,
                           SplicesAhead())
    enqueue(queue, queued, i, left)
    enqueue_ahead(ahead, ahead_count, i, left)


def _advance_flying_ahead_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, queue: wp.array(dtype=wp.int32),
                               queued: wp.array(dtype=wp.int32), ahead: wp.array(dtype=wp.int32),
                               ahead_count: wp.array(dtype=wp.int32)):
    """The same in the grid's wind."""
    i = wp.tid()
    left = flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch, NoColliders(), NoVolume(), pile,
                       SplicesAhead())
    enqueue(queue, queued, i, left)
    enqueue_ahead(ahead, ahead_count, i, left)


def _advance_spliced(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                     pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                     queue_rest: wp.array(dtype=wp.int32), queued_rest: wp.array(dtype=wp.int32), stride: int):
    """The three-launch split's second launch (still air) over the bodies the first queued: a
    flying body's step with its splices (:func:`flying_step` under SplicesInline), in warps of
    splicing bodies only; every other body (the release, transients, touchdowns, settles,
    piles) queued again (``queue_rest``) for :func:`_advance_queued`."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        left = STEP_LEFT
        if wind.enabled == 0:  # (the wind's bodies all queued on: this kernel has no wind code)
            left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, NoColliders(), NoVolume(),
                               pile, SplicesInline())
        enqueue(queue_rest, queued_rest, i, left)
        j += stride


def _advance_spliced_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                          pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                          queue_rest: wp.array(dtype=wp.int32), queued_rest: wp.array(dtype=wp.int32),
                          stride: int):
    """The same in the grid's wind."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        enqueue(queue_rest, queued_rest, i, flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch,
                                                        NoColliders(), NoVolume(), pile, SplicesInline()))
        j += stride


def _advance_queued(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                    pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                    stride: int):
    """The queued split step's last launch over the bodies queued before it (:func:`advance_rest`)."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        advance_rest(i, bodies.flags[i], bodies, db, consts, wind, launch, NoColliders(), NoVolume(), pile,
                     SplicesQueued())
        j += stride


def _advance_queued_ahead(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                          pile: PileInput, queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                          stride: int, ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """The split "ahead"'s last launch: :func:`_advance_queued`, a step whose splices were
    committed ahead going on where they left it (:func:`resume_ahead`); a body flying on whose
    next step ends its segment queued for the next step's :func:`_advance_ahead` (a body that
    splices every step or two would else always be this kernel's)."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        advance_rest(i, bodies.flags[i], bodies, db, consts, wind, launch, NoColliders(), NoVolume(), pile,
                     SplicesAhead())
        queue_due(i, bodies, db, launch, ahead, ahead_count)
        j += stride


def _advance_flying_queue_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                               queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32)):
    """:func:`_advance_flying_queue` inside the user's shot: the common step of a body clear of
    every mesh; every other body queued (a settle or a step near a mesh apart: :func:`enqueue`)."""
    i = wp.tid()
    left = STEP_LEFT
    if wind.enabled == 0:  # (the wind's bodies all queued: this kernel has no wind code)
        left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, colliders, volume, pile,
                           SplicesQueued())
    enqueue(queue, queued, i, left)


def _advance_flying_queue_shot_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                                    launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                                    queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32)):
    """The same in the grid's wind (and a wind volume)."""
    i = wp.tid()
    enqueue(queue, queued, i, flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume,
                                          pile, SplicesQueued()))


def _advance_spliced_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                          pile: PileInput, colliders: Colliders, volume: VolumeWind, queue: wp.array(dtype=wp.int32),
                          queued: wp.array(dtype=wp.int32), queue_rest: wp.array(dtype=wp.int32),
                          queued_rest: wp.array(dtype=wp.int32), stride: int):
    """:func:`_advance_spliced` inside the user's shot: the splices of bodies clear of every
    mesh; the steps near a mesh passed on as they are."""
    j = wp.tid()
    count = queued_count(queued)
    near = queued[1]
    while j < count:
        i = queued_body(queue, queued, j)
        left = STEP_LEFT_NEAR  # a step near a mesh: passed on as it is
        if j >= near:
            left = STEP_LEFT
            if wind.enabled == 0:  # (the wind's bodies all queued on: this kernel has no wind code)
                left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, colliders, volume,
                                   pile, SplicesInline())
        enqueue(queue_rest, queued_rest, i, left)
        j += stride


def _advance_spliced_shot_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                               queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                               queue_rest: wp.array(dtype=wp.int32), queued_rest: wp.array(dtype=wp.int32),
                               stride: int):
    """The same in the grid's wind (and a wind volume)."""
    j = wp.tid()
    count = queued_count(queued)
    near = queued[1]
    while j < count:
        i = queued_body(queue, queued, j)
        left = STEP_LEFT_NEAR  # a step near a mesh: passed on as it is
        if j >= near:
            left = flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume, pile,
                               SplicesInline())
        enqueue(queue_rest, queued_rest, i, left)
        j += stride


# A shot's queued split launches the steps near a mesh (the queue's near part, :func:`enqueue`)
# in a kernel of their own before the rest's (:func:`near_step`: the common step with the
# meshes queried, or a settle's step): it holds none of the rest's code (the release, the
# transient, the touchdown, the splices, the pile), so that more of its threads, each waiting
# on its BVH queries, fit on a multiprocessor. A step it writes of body i leaves -1 - i in its
# place in the queue; the rest's kernel takes the others.


def _advance_near_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                       pile: PileInput, colliders: Colliders, volume: VolumeWind, queue: wp.array(dtype=wp.int32),
                       queued: wp.array(dtype=wp.int32), stride: int):
    """The steps near a mesh the common step queued (still air; ``stride`` threads in turn):
    :func:`near_step`; a step of body i written leaves -1 - i in its place in the queue."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        k = near_place(queue, j)
        i = queue[k]
        if wind.enabled == 0:  # (the wind's bodies all left to the rest: this kernel has no wind code)
            if near_written(near_step(i, bodies, db, consts, NoWind(), launch, colliders, volume, pile,
                                      SplicesQueued())):
                queue[k] = -1 - i
        j += stride


def _advance_near_shot_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                            launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                            queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), stride: int):
    """The same in the grid's wind (and a wind volume)."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        k = near_place(queue, j)
        i = queue[k]
        if near_written(near_step(i, bodies, db, consts, wind, launch, colliders, volume, pile, SplicesQueued())):
            queue[k] = -1 - i
        j += stride


def _advance_near_ahead_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                             launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                             queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), stride: int,
                             ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """:func:`_advance_near_shot` under the split "ahead": a step whose splices were committed
    ahead goes on where they left it; a body written whose next step ends its segment queued
    for the next step's :func:`_advance_ahead_shot`."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        k = near_place(queue, j)
        i = queue[k]
        if wind.enabled == 0:  # (the wind's bodies all left to the rest: this kernel has no wind code)
            left = near_step(i, bodies, db, consts, NoWind(), launch, colliders, volume, pile, SplicesAhead())
            if near_written(left):
                queue[k] = -1 - i
                enqueue_ahead(ahead, ahead_count, i, left)
        j += stride


def _advance_near_ahead_shot_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                                  launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                                  queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), stride: int,
                                  ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """The same in the grid's wind (and a wind volume)."""
    j = wp.tid()
    near = queued[1]
    while j < near:
        k = near_place(queue, j)
        i = queue[k]
        left = near_step(i, bodies, db, consts, wind, launch, colliders, volume, pile, SplicesAhead())
        if near_written(left):
            queue[k] = -1 - i
            enqueue_ahead(ahead, ahead_count, i, left)
        j += stride


def _advance_queued_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                         pile: PileInput, colliders: Colliders, volume: VolumeWind, queue: wp.array(dtype=wp.int32),
                         queued: wp.array(dtype=wp.int32), stride: int):
    """:func:`_advance_queued` inside the user's shot (the steps near a mesh the near launch
    left, the settles, the splices, the wind: their mesh queries in dense warps, shared out over
    the threads first; a place the near launch wrote, -1 - i, skipped)."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        if i >= 0:
            advance_rest(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume, pile,
                         SplicesQueued())
        j += stride


def _advance_ahead_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput, launch: Launch,
                        pile: PileInput, colliders: Colliders, volume: VolumeWind, ahead: wp.array(dtype=wp.int32),
                        ahead_count: wp.array(dtype=wp.int32), stride: int):
    """:func:`_advance_ahead` inside the user's shot (a splice needs no mesh: the same code)."""
    j = wp.tid()
    count = queued_count(ahead_count)
    while j < count:
        i = queued_body(ahead, ahead_count, j)
        splice_ahead(i, bodies.flags[i], bodies, db, consts, launch, colliders, pile)
        j += stride


def _advance_flying_ahead_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                               queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                               ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """:func:`_advance_flying_ahead` inside the user's shot (the common step of a body clear of
    every mesh, the rest queued as :func:`_advance_flying_queue_shot` queues them)."""
    i = wp.tid()
    left = STEP_LEFT
    if wind.enabled == 0:  # (the wind's bodies all queued: this kernel has no wind code)
        left = flying_step(i, bodies.flags[i], bodies, db, consts, NoWind(), launch, colliders, volume, pile,
                           SplicesAhead())
    enqueue(queue, queued, i, left)
    enqueue_ahead(ahead, ahead_count, i, left)


def _advance_flying_ahead_shot_wind(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                                    launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                                    queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32),
                                    ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """The same in the grid's wind (and a wind volume)."""
    i = wp.tid()
    left = flying_step(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume, pile, SplicesAhead())
    enqueue(queue, queued, i, left)
    enqueue_ahead(ahead, ahead_count, i, left)


def _advance_queued_ahead_shot(bodies: Bodies, db: Database, consts: MotionConstants, wind: WindInput,
                               launch: Launch, pile: PileInput, colliders: Colliders, volume: VolumeWind,
                               queue: wp.array(dtype=wp.int32), queued: wp.array(dtype=wp.int32), stride: int,
                               ahead: wp.array(dtype=wp.int32), ahead_count: wp.array(dtype=wp.int32)):
    """:func:`_advance_queued_ahead` inside the user's shot."""
    j = wp.tid()
    count = queued_count(queued)
    while j < count:
        i = queued_body(queue, queued, j)
        if i >= 0:  # (-1 - i: the near launch wrote it)
            advance_rest(i, bodies.flags[i], bodies, db, consts, wind, launch, colliders, volume, pile,
                         SplicesAhead())
            queue_due(i, bodies, db, launch, ahead, ahead_count)
        j += stride


#: The parts of the flat step a kernel of :func:`advance_kernel` runs: the whole step, or a
#: split step's launches (lightfall.simulation.types.LaunchOptions.split): marked in the flags,
#: queued, or queued twice (the splices apart); ``"<part>_wind"`` a queued split's launch with the
#: grid's wind compiled in.
ADVANCE_PARTS = {"step": _advance_bodies, "flying": _advance_flying, "deferred": _advance_deferred,
                 "flying_queue": _advance_flying_queue, "flying_queue_wind": _advance_flying_queue_wind,
                 "spliced": _advance_spliced, "spliced_wind": _advance_spliced_wind, "queued": _advance_queued,
                 "ahead": _advance_ahead, "flying_ahead": _advance_flying_ahead,
                 "flying_ahead_wind": _advance_flying_ahead_wind, "queued_ahead": _advance_queued_ahead}
#: The same inside the user's shot: the whole step, or queued (the splices apart, or ahead).
SHOT_PARTS = {"step": _advance_bodies_shot, "flying_queue": _advance_flying_queue_shot,
              "flying_queue_wind": _advance_flying_queue_shot_wind,
              "spliced": _advance_spliced_shot, "spliced_wind": _advance_spliced_shot_wind,
              "queued": _advance_queued_shot, "ahead": _advance_ahead_shot, "flying_ahead": _advance_flying_ahead_shot,
              "flying_ahead_wind": _advance_flying_ahead_shot_wind, "queued_ahead": _advance_queued_ahead_shot,
              "near": _advance_near_shot, "near_wind": _advance_near_shot_wind, "near_ahead": _advance_near_ahead_shot,
              "near_ahead_wind": _advance_near_ahead_shot_wind}
#: The kernels (parts) of each LaunchOptions.split, launched in this order.
SPLIT_PARTS = {"none": ("step",), "mark": ("flying", "deferred"), "queue": ("flying_queue", "queued"),
               "splice": ("flying_queue", "spliced", "queued"), "ahead": ("ahead", "flying_ahead", "queued_ahead")}
#: In a shot with meshes, the launch of the steps near a mesh before a queued split's last one
#: (that part's: the near launch's part).
NEAR_PARTS = {"queued": "near", "queued_ahead": "near_ahead"}
#: The parts built with the grid's wind compiled in as ``"<part>_wind"`` in wind or a wind volume.
WIND_PARTS = ("flying_queue", "spliced", "flying_ahead", "near", "near_ahead")


@functools.cache
def advance_kernel(fast_math: bool = True, max_registers: int = 0, shot: bool = False,
                   part: str = "step") -> wp.Kernel:
    """The advance kernel (``advance_bodies``, launched over the bodies with inputs (Bodies,
    Database, MotionConstants, WindInput, Launch), and with ``shot`` also (Colliders,
    VolumeWind): the user's meshes and wind volume, lightfall.kernels.landing / wind; without,
    the flat ground's step, none of their code compiled in) built for these CUDA options, in a
    Warp module of its own (fast math is a module option), once per triple:

    - ``fast_math``: ``--use_fast_math`` on a GPU (hardware sin, cos, exp, log, approximate
      division and square root, denormals flushed). Nearly every warp runs the splice path for
      the one or few of its bodies that splice, and the precise functions' long code (sin and
      cos with their large-argument reduction) would run in it. The hardware sin and cos are
      good to about 1e-6 within +-100 pi and lose about |x| * 6e-8 beyond (Eq. 7's phase is
      wrapped at splices when k is whole; else it grows by about pi a segment). The CPU backend
      ignores it: CPU results are the same either way.
    - ``max_registers``: CUDA ``__maxnreg__`` of the kernel, 0 for the compiler's own choice.

    Both take the pile after the Launch (:class:`~lightfall.kernels.pile.PileInput`: one record
    or none; a struct of many arrays, read only by resting bodies, never copied into a flying
    body's step).
    ``part``: ``"step"`` the whole step in one launch; ``"flying"`` and
    ``"deferred"`` the split step's two launches, one after the other over every body (the
    common step, then the rest: :func:`flying_step`, :func:`advance_rest`), so that the common
    step's kernel is built without the rest's registers; ``"flying_queue"`` and ``"queued"`` the
    same with the rest's bodies queued (the second launch's threads each take one queued body;
    both take the queue and its length after the pile, and in a shot after the colliders and
    the volume): :data:`SPLIT_PARTS`; a shot has one launch or the queue (:data:`SHOT_PARTS`).
    ``lightfall.simulation.types.LaunchOptions`` validates and documents them; benchmarks/kernel_build.py
    shows what each pair compiles to."""
    if shot and part not in SHOT_PARTS:
        raise ValueError(f"advance_kernel: part {part!r} is not allowed with shot; allowed: "
                         f"{', '.join(map(repr, SHOT_PARTS))}")
    name = ("advance_bodies" + ("_shot" if shot else "") + ("" if part == "step" else f"_{part}")
            + ("" if fast_math else "_precise") + (f"_r{max_registers}" if max_registers else ""))
    caps = {"cuda_max_registers": int(max_registers)} if max_registers else {}
    fn = SHOT_PARTS[part] if shot else ADVANCE_PARTS[part]
    return wp.kernel(fn, name=name, enable_backward=False, module="unique",
                     module_options={"fast_math": bool(fast_math), "enable_backward": False}, **caps)

@wp.kernel
def tick(clock: wp.array(dtype=wp.int32)):
    """Count one frame (the last launch of a frame)."""
    clock[0] = clock[0] + 1


@wp.kernel
def gather_rows(
    # Data in: per-body rows in the order given, and each slot's body (Model.body_order)
    rows_in: wp.array(dtype=Any),
    order: wp.array(dtype=wp.int64),
    # Data out: the rows in the slots' order
    rows_out: wp.array(dtype=Any),
):
    """A Model's per-body array put in its slots' order on the device (build_model groups a
    GPU's bodies by regime and release time: a gather of random rows, far slower on the host)."""
    j = wp.tid()
    rows_out[j] = rows_in[order[j]]


#: gather_rows for the dtypes of the Model's per-body arrays, declared with the module (an
#: overload first made at a launch marks the module changed: rebuilt, and loaded again, once per dtype)
GATHER_DTYPES = (wp.int32, wp.float32, wp.uint8, wp.vec2, wp.vec3, wp.vec4, BodyMotion, BodyVariety)
for _dtype in GATHER_DTYPES:
    wp.overload(gather_rows, {"rows_in": wp.array(dtype=_dtype), "order": wp.array(dtype=wp.int64),
                              "rows_out": wp.array(dtype=_dtype)})


@wp.kernel
def gather_frame(
    # Model: the slot of each body in the order given (the inverse of Model.body_order), and
    # the first body of this chunk:
    body_slot: wp.array(dtype=wp.int32),
    first: int,
    # State in (the simulator's body order):
    position_in: wp.array(dtype=wp.vec3),
    orientation_in: wp.array(dtype=wp.quat),
    velocity_in: wp.array(dtype=wp.vec3),
    angular_velocity_in: wp.array(dtype=wp.vec3),
    flags_in: wp.array(dtype=wp.int32),
    # Frame out (the given order, bodies first .. first + launch size - 1):
    position_out: wp.array(dtype=wp.vec3),
    orientation_out: wp.array(dtype=wp.quat),
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    flags_out: wp.array(dtype=wp.int32),
):
    """A chunk of a frame's fields in the order the bodies were given (a grouped model stores
    them by regime and release time)."""
    j = wp.tid()
    i = body_slot[first + j]
    position_out[j] = position_in[i]
    orientation_out[j] = orientation_in[i]
    velocity_out[j] = velocity_in[i]
    angular_velocity_out[j] = angular_velocity_in[i]
    flags_out[j] = flags_in[i]
