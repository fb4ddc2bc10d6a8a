"""Motion synthesis kernels: every body advanced in parallel (paper Sects. 4.3, 5, 6.2).

One thread per body. A body is always inside one *segment* of a primitive motion:

- planar motions (SD excepted: PT, TC, PF) play a trajectory-database segment in the vertical
  plane of azimuth phi: in-plane offset s -> s (cos phi, sin phi), tilt theta about the
  horizontal axis normal to that plane;
- Eq. 7 motions (SD, TH, PS) follow x = A_e cos psi (1 + eps sin k psi), y = A_e sin psi (...),
  z = h - U t with psi = psi0 + spin tau, banking toward the centre, heading along the path.

tau = Omega t is the segment's own time. At every segment boundary (tau >= duration) the body
takes one Markov step (Table 1 restricted to its main regime) and the trajectory-search tree
picks the next segment: PF alternates glide sides, PT keeps its side with tumbling half-turns,
TC draws side, kind and scale r at random. Splices are C1 in position: the position is
integrated incrementally (so it is continuous by construction) and the velocity jump between
the old segment's end and the new one's start is blended out exponentially (blend_velocity).
Orientation is continuous: a tilt offset that decays for planar -> planar splices, a slerp
from the splice orientation for changes between planar and Eq. 7 motions.

Wind (Sect. 6.2): p1 = p0 + u(p0) dt + (p' - p0), with u sampled bilinearly from the shared
grid and scaled to the body's height by Eq. 18; the orientation turns by W N(t) (Eq. 19)
about the horizontal axis normal to the local wind.

Every random draw comes from the body's own PCG state, seeded by (seed, body id): a body's
path does not depend on the batch it is in or its place in the arrays.
"""

import os

import warp as wp

from lightfall.kernels.wind import height_scale, sample_wind

# forward only (no adjoints: nothing differentiates through motion synthesis): smaller, faster code
wp.set_module_options({"enable_backward": False})

# flags bit layout (State.flags)
FLAG_STATE_MASK = wp.constant(7)  # bits 0-2: Markov state 1..6
FLAG_SIDE = wp.constant(8)  # bit 3: glide side +1 (set) / -1; spin direction of Eq. 7 motions
FLAG_LANDED = wp.constant(16)  # bit 4: on the ground, at rest
FLAG_RELEASED = wp.constant(32)  # bit 5: released
FLAG_SLERP = wp.constant(64)  # bit 6: orientation blends from splice_orientation
REGIME_SHIFT = wp.constant(8)  # bits 8-10: main regime k 1..6

KIND_FLUTTER = wp.constant(0)
KIND_TUMBLE = wp.constant(1)

PI = wp.constant(3.14159265358979)
MAX_SPLICES_PER_STEP = wp.constant(64)

#: Register cap (CUDA ``__maxnreg__``) of the GPU's two advance kernels (advance_common and
#: advance_spliced, which runs the full path: about 150 registers uncapped), 0 for the
#: compiler's own choice; the environment's LIGHTFALL_CUDA_MAX_REGISTERS overrides it at import
#: (``benchmarks/advance_tuning.py`` measures the choices side by side). 64 registers (from 72
#: and 150) fit 32 warps per multiprocessor: on an H100 at 4e6 bodies, 4.15e9 body-steps/s
#: against 3.59e9 uncapped (benchmarks/results/h100.md).
_cap = os.environ.get("LIGHTFALL_CUDA_MAX_REGISTERS", "64").strip() or "0"
if not _cap.isdigit():
    raise ValueError(f"LIGHTFALL_CUDA_MAX_REGISTERS: {_cap!r} is not allowed; allowed: a whole number >= 0 (0: no cap)")
ADVANCE_MAX_REGISTERS = int(_cap)
ADVANCE_CUDA_OPTIONS = {"cuda_max_registers": ADVANCE_MAX_REGISTERS} if ADVANCE_MAX_REGISTERS > 0 else {}


@wp.struct
class Database:
    """The packed trajectory database (lightfall.database), as the kernels receive it."""

    samples_per_segment: int
    segment_count: int
    class_count: int
    sample_pos: wp.array(dtype=wp.vec2)  # (T,) (s, z) over the length scale l
    sample_vel: wp.array(dtype=wp.vec2)  # (T,) d(s, z)/dtau
    sample_theta: wp.array(dtype=float)  # (T,) rad
    sample_omega: wp.array(dtype=float)  # (T,) rad per unit tau
    segment_duration: wp.array(dtype=float)  # (S,) tau
    segment_descent_rate: wp.array(dtype=float)  # (S,) -dz/dtau
    segment_kind: wp.array(dtype=wp.int32)  # (S,) 0 flutter, 1 tumble
    segment_mirror: wp.array(dtype=wp.int32)  # (S,) the same glide to the other side
    class_member_start: wp.array(dtype=wp.int32)  # (C+1,)
    class_members: wp.array(dtype=wp.int32)  # (S,)
    class_centroid: wp.array(dtype=wp.vec2)  # (C,)
    class_kind: wp.array(dtype=wp.int32)  # (C,)
    class_side: wp.array(dtype=wp.int32)  # (C,)


@wp.struct
class MotionConstants:
    """Shared constants (lightfall.primitives.MotionParams plus the Markov tables)."""

    seed: int
    markov_cdf: wp.array(dtype=float)  # (216,) [k-1][i-1][j-1] cumulative
    initial_cdf: wp.array(dtype=float)  # (36,) [k-1][j-1] cumulative
    deviation: wp.array(dtype=float)  # (7,) c_i by regime index (0 unused)
    helical_epsilon: float
    helical_k: float
    max_bank: float
    max_bank_tan: float  # tan(max_bank)
    blend_fraction: float
    chaos_sigma: float
    chaos_min: float
    chaos_max: float
    chaos_tumble_probability: float
    ground_height: float  # m
    gravity: float  # m/s^2


@wp.struct
class WindInput:
    """The shared 2D wind grid (lightfall.wind.Wind) and how bodies ride it."""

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
    return (flags >> REGIME_SHIFT) & 7


@wp.func
def is_planar(state: int) -> bool:
    return state == 2 or state == 3 or state == 4


@wp.func
def segment_locate(db: Database, seg: int, tau: float) -> wp.vec3:
    """Where ``tau`` falls in segment ``seg``: (global index of the sample before it, as a
    float; fraction f to the next sample; sample spacing h in tau)."""
    n = db.samples_per_segment
    dur = db.segment_duration[seg]
    u = wp.clamp(tau / dur, 0.0, 1.0) * float(n - 1)
    i0 = wp.clamp(int(wp.floor(u)), 0, n - 2)
    return wp.vec3(float(seg * n + i0), u - float(i0), dur / float(n - 1))


@wp.func
def segment_sample(db: Database, seg: int, tau: float) -> wp.vec4:
    """(s, z, theta, 0) of segment ``seg`` at ``tau`` (cubic Hermite between samples)."""
    loc = segment_locate(db, seg, tau)
    a = int(loc[0])
    f = loc[1]
    h = loc[2]
    pa = db.sample_pos[a]
    pb = db.sample_pos[a + 1]
    va = db.sample_vel[a]
    vb = db.sample_vel[a + 1]
    s = hermite(pa[0], pb[0], va[0] * h, vb[0] * h, f)
    z = hermite(pa[1], pb[1], va[1] * h, vb[1] * h, f)
    th = hermite(db.sample_theta[a], db.sample_theta[a + 1], db.sample_omega[a] * h, db.sample_omega[a + 1] * h, f)
    return wp.vec4(s, z, th, 0.0)


@wp.func
def segment_slope(db: Database, seg: int, tau: float) -> wp.vec4:
    """(ds, dz, dtheta, 0) per unit tau of segment ``seg`` at ``tau``."""
    loc = segment_locate(db, seg, tau)
    a = int(loc[0])
    f = loc[1]
    h = loc[2]
    pa = db.sample_pos[a]
    pb = db.sample_pos[a + 1]
    va = db.sample_vel[a]
    vb = db.sample_vel[a + 1]
    ds = hermite_slope(pa[0], pb[0], va[0] * h, vb[0] * h, f) / h
    dz = hermite_slope(pa[1], pb[1], va[1] * h, vb[1] * h, f) / h
    dth = hermite_slope(db.sample_theta[a], db.sample_theta[a + 1], db.sample_omega[a] * h, db.sample_omega[a + 1] * h, f) / h
    return wp.vec4(ds, dz, dth, 0.0)


@wp.func
def eq7_point(psi: float, amplitude: float, eps: float, k: float) -> wp.vec4:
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
def eq7_shape(state: int, consts: MotionConstants) -> wp.vec2:
    """(epsilon_e, k) of Eq. 7 for SD, TH, PS (Eq. 8)."""
    if state == 5:
        return wp.vec2(consts.helical_epsilon, consts.helical_k)
    return wp.vec2(0.0, 1.0)


@wp.func
def plane_of(phi: float) -> wp.vec4:
    """(cos phi, sin phi, cos phi/2, sin phi/2) of a plane azimuth, from one sincos."""
    c2 = wp.cos(0.5 * phi)
    s2 = wp.sin(0.5 * phi)
    return wp.vec4(1.0 - 2.0 * s2 * s2, 2.0 * s2 * c2, c2, s2)


@wp.func
def planar_position(origin: wp.vec3, plane: wp.vec4, amp: float, scale_z: float, sz: wp.vec4) -> wp.vec3:
    return origin + wp.vec3(sz[0] * amp * plane[0], sz[0] * amp * plane[1], sz[1] * scale_z)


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
def eq7_orientation(state: int, heading: float, point: wp.vec4, spin: float, amp: float, omega: float,
                    consts: MotionConstants) -> wp.quat:
    """Heading along Eq. 7's path (chord along the tangent), banked toward the centre by
    atan(A_e Omega^2 / g), at most max_bank; steady descent lies flat at a steady heading."""
    if state == 1:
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
    x = wp.min(amp * omega * omega / consts.gravity, consts.max_bank_tan)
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
    best = int(-1)
    best_d = float(1.0e30)
    for c in range(db.class_count):
        if db.class_kind[c] == kind and db.class_side[c] == side:
            d = wp.length_sq(db.class_centroid[c] - key)
            if d < best_d:
                best_d = d
                best = c
    return best


@wp.func
def search_tree_child(db: Database, consts: MotionConstants, state: int, side: int, u0: float, u1: float,
                      u2: float, u3: float) -> wp.vec2:
    """The trajectory-search tree's next child (Sect. 4.3.1) for planar state PT, TC or PF
    gliding to ``side``: (segment id as a float, in-plane scale r). The search key is the
    feature vector (side 2 c_i r, -pi); PT and PF glide by tumbling / fluttering segments, TC
    draws its kind and its Box-Muller scale r; a random member of the nearest class is taken."""
    kind = KIND_FLUTTER
    if state == 2 or (state == 3 and u0 < consts.chaos_tumble_probability):
        kind = KIND_TUMBLE
    r = float(1.0)
    if state == 3:
        r = chaos_scale(u1, u2, consts)
    key = wp.vec2(float(side) * 2.0 * consts.deviation[state] * r, -PI)
    c = nearest_class(db, kind, side, key)
    m0 = db.class_member_start[c]
    m1 = db.class_member_start[c + 1]
    return wp.vec2(float(db.class_members[m0 + wp.min(int(u3 * float(m1 - m0)), m1 - m0 - 1)]), r)


@wp.func
def chaos_scale(u1: float, u2: float, consts: MotionConstants) -> float:
    """Box-Muller normal -> log-normal r, clipped to [chaos_min, chaos_max] (Sect. 4.3.3)."""
    n = wp.sqrt(-2.0 * wp.log(u1 + 1.0e-7)) * wp.cos(2.0 * PI * u2)
    return wp.clamp(wp.exp(consts.chaos_sigma * n), consts.chaos_min, consts.chaos_max)


@wp.func
def markov_next(consts: MotionConstants, k: int, state: int, u: float) -> int:
    base = ((k - 1) * 6 + (state - 1)) * 6
    nxt = k
    for j in range(6):
        if nxt == k and j + 1 >= state and j + 1 <= k:
            if u < consts.markov_cdf[base + j]:
                nxt = j + 1
    return wp.max(nxt, state)


@wp.func
def initial_state(consts: MotionConstants, k: int, u: float) -> int:
    base = (k - 1) * 6
    s = k
    for j in range(6):
        if s == k and j + 1 <= k:
            if u < consts.initial_cdf[base + j]:
                s = j + 1
    return s


# ----------------------------------------------------------------------------------------------
# the body's still-air path: position, velocity and orientation inside its current segment


@wp.func
def still_position(db: Database, consts: MotionConstants, state: int, seg: int, tau: float, origin: wp.vec3,
                   phi: float, amp: float, angle: wp.vec2, spin: float, ell: float) -> wp.vec3:
    if is_planar(state):
        sz = segment_sample(db, seg, tau)
        return planar_position(origin, plane_of(phi), amp, ell / db.segment_descent_rate[seg], sz)
    shape = eq7_shape(state, consts)
    pt = eq7_point(phi + spin * tau, amp, shape[0], shape[1])
    return wp.vec3(origin[0] + pt[0], origin[1] + pt[1], origin[2] - ell * tau)


@wp.func
def still_velocity(db: Database, consts: MotionConstants, state: int, seg: int, tau: float, phi: float,
                   amp: float, spin: float, ell: float, omega: float) -> wp.vec3:
    """d/dt of still_position (m/s)."""
    if is_planar(state):
        d = segment_slope(db, seg, tau)
        plane = plane_of(phi)
        scale_z = ell / db.segment_descent_rate[seg]
        return wp.vec3(d[0] * amp * plane[0], d[0] * amp * plane[1], d[1] * scale_z) * omega
    shape = eq7_shape(state, consts)
    pt = eq7_point(phi + spin * tau, amp, shape[0], shape[1])
    return wp.vec3(pt[2] * spin, pt[3] * spin, -ell) * omega


@wp.func
def planar_theta(consts: MotionConstants, angle: wp.vec2, theta_seg: float, tau: float) -> float:
    """Segment tilt plus the base, plus the splice offset decaying over the blend window."""
    window = 3.0 * consts.blend_fraction * PI
    return angle[0] + theta_seg + angle[1] * (1.0 - smoothstep(tau / window))


@wp.func
def still_pose(db: Database, consts: MotionConstants, state: int, seg: int, tau: float, origin: wp.vec3,
               phi: float, amp: float, angle: wp.vec2, spin: float, ell: float, omega: float) -> wp.transform:
    """Still-air position and orientation at tau, from one database lookup."""
    if is_planar(state):
        sz = segment_sample(db, seg, tau)
        plane = plane_of(phi)
        p = planar_position(origin, plane, amp, ell / db.segment_descent_rate[seg], sz)
        return wp.transform(p, planar_orientation(plane, planar_theta(consts, angle, sz[2], tau)))
    shape = eq7_shape(state, consts)
    pt = eq7_point(phi + spin * tau, amp, shape[0], shape[1])
    p = wp.vec3(origin[0] + pt[0], origin[1] + pt[1], origin[2] - ell * tau)
    return wp.transform(p, eq7_orientation(state, angle[0], pt, spin, amp, omega, consts))


@wp.struct
class StepPose:
    """What one common step (no splice) of the still-air path gives."""

    displacement: wp.vec3  # m, from tau0 to tau1
    orientation: wp.quat  # at tau1
    velocity: wp.vec3  # m/s at tau1, when asked for


@wp.func
def still_step(db: Database, consts: MotionConstants, state: int, seg: int, tau0: float, tau1: float,
               phi: float, amp: float, angle: wp.vec2, spin: float, ell: float, omega: float,
               want_velocity: int) -> StepPose:
    """The still-air displacement from tau0 to tau1 inside one segment, the orientation and
    (if ``want_velocity``) the velocity at tau1: the common step, sharing the plane's
    trigonometry and Eq. 7's point between them."""
    out = StepPose()
    if is_planar(state):
        sz0 = segment_sample(db, seg, tau0)
        sz1 = segment_sample(db, seg, tau1)
        plane = plane_of(phi)
        scale_z = ell / db.segment_descent_rate[seg]
        ds = (sz1[0] - sz0[0]) * amp
        out.displacement = wp.vec3(ds * plane[0], ds * plane[1], (sz1[1] - sz0[1]) * scale_z)
        out.orientation = planar_orientation(plane, planar_theta(consts, angle, sz1[2], tau1))
        if want_velocity != 0:
            d = segment_slope(db, seg, tau1)
            out.velocity = wp.vec3(d[0] * amp * plane[0], d[0] * amp * plane[1], d[1] * scale_z) * omega
        return out
    shape = eq7_shape(state, consts)
    pt0 = eq7_point(phi + spin * tau0, amp, shape[0], shape[1])
    pt1 = eq7_point(phi + spin * tau1, amp, shape[0], shape[1])
    out.displacement = wp.vec3(pt1[0] - pt0[0], pt1[1] - pt0[1], -ell * (tau1 - tau0))
    out.orientation = eq7_orientation(state, angle[0], pt1, spin, amp, omega, consts)
    out.velocity = wp.vec3(pt1[2] * spin, pt1[3] * spin, -ell) * omega
    return out


@wp.func
def planar_theta_end(db: Database, seg: int, angle: wp.vec2) -> float:
    """The tilt at the end of a planar segment (the offset has decayed)."""
    n = db.samples_per_segment
    return angle[0] + db.sample_theta[seg * n + n - 1]


# ----------------------------------------------------------------------------------------------
# kernels


@wp.kernel
def begin_bodies(
    # Model:
    body_id: wp.array(dtype=wp.int32),
    body_speed: wp.array(dtype=float),
    body_omega: wp.array(dtype=float),
    body_regime: wp.array(dtype=wp.int32),
    body_release_position: wp.array(dtype=wp.vec3),
    db: Database,
    consts: MotionConstants,
    # State out:
    position_out: wp.array(dtype=wp.vec3),
    orientation_out: wp.array(dtype=wp.quat),
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    segment_time_out: wp.array(dtype=float),
    segment_index_out: wp.array(dtype=wp.int32),
    segment_origin_out: wp.array(dtype=wp.vec3),
    plane_azimuth_out: wp.array(dtype=float),
    segment_angle_out: wp.array(dtype=wp.vec2),
    amplitude_out: wp.array(dtype=float),
    blend_velocity_out: wp.array(dtype=wp.vec3),
    splice_orientation_out: wp.array(dtype=wp.quat),
    flags_out: wp.array(dtype=wp.int32),
    rng_out: wp.array(dtype=wp.uint32),
):
    """Initial state: draw the plane azimuth, glide side and initial Markov state, and start
    the first segment at the release point (hidden until the release time)."""
    i = wp.tid()
    rng = wp.rand_init(consts.seed, body_id[i])
    k = body_regime[i]
    phi = 2.0 * PI * wp.randf(rng)
    side = int(1)
    if wp.randf(rng) < 0.5:
        side = -1
    state = initial_state(consts, k, wp.randf(rng))
    flags = state | (k << REGIME_SHIFT)
    if side > 0:
        flags = flags | FLAG_SIDE
    p = body_release_position[i]
    U = body_speed[i]
    omega = body_omega[i]
    ell = U / omega
    # choose the first segment exactly as at a splice, from rest at the release point
    u0 = wp.randf(rng)
    u1 = wp.randf(rng)
    u2 = wp.randf(rng)
    u3 = wp.randf(rng)
    u4 = wp.randf(rng)
    seg = int(-1)
    amp = float(0.0)
    angle = wp.vec2(0.0, 0.0)
    origin = p
    phase = phi
    if is_planar(state):
        child = search_tree_child(db, consts, state, side, u0, u1, u2, u3)
        seg = int(child[0])
        amp = ell * child[1]
        angle = wp.vec2(0.0, 0.0)
    else:
        shape = eq7_shape(state, consts)
        amp = consts.deviation[state] * ell
        off = eq7_point(phase, amp, shape[0], shape[1])
        origin = wp.vec3(p[0] - off[0], p[1] - off[1], p[2])
        angle = wp.vec2(phi, 0.0)
    spin = float(side)
    q = wp.transform_get_rotation(still_pose(db, consts, state, seg, 0.0, origin, phase, amp, angle, spin, ell, omega))
    position_out[i] = p
    orientation_out[i] = q
    velocity_out[i] = wp.vec3(0.0, 0.0, 0.0)
    angular_velocity_out[i] = wp.vec3(0.0, 0.0, 0.0)
    segment_time_out[i] = 0.0
    segment_index_out[i] = seg
    segment_origin_out[i] = origin
    plane_azimuth_out[i] = phase
    segment_angle_out[i] = angle
    amplitude_out[i] = amp
    # released from rest: blend from zero velocity to the segment's own
    v0 = still_velocity(db, consts, state, seg, 0.0, phase, amp, spin, ell, omega)
    blend_velocity_out[i] = -v0
    splice_orientation_out[i] = q
    flags_out[i] = flags
    rng_out[i] = rng


def _advance_body(defer: bool):
    """The step of one body as a Warp function, in two variants chosen at code generation: the
    full step (splices inline: the CPU's and the single-launch path), and the deferring step of
    :func:`advance_common`, whose code ends where a splice would begin (fewer registers)."""

    def advance_body(
        i: int,

        # Model:
        body_speed: wp.array(dtype=float),
        body_omega: wp.array(dtype=float),
        body_release_time: wp.array(dtype=float),
        db: Database,
        consts: MotionConstants,
        wind: WindInput,
        clock: wp.array(dtype=wp.int32),
        substep: int,
        substeps: int,
        dt: float,
        write_output: int,
        # State in/out (each body reads and writes only its own entries):
        position: wp.array(dtype=wp.vec3),
        orientation: wp.array(dtype=wp.quat),
        segment_time: wp.array(dtype=float),
        segment_index: wp.array(dtype=wp.int32),
        segment_origin: wp.array(dtype=wp.vec3),
        plane_azimuth: wp.array(dtype=float),
        segment_angle: wp.array(dtype=wp.vec2),
        amplitude: wp.array(dtype=float),
        blend_velocity: wp.array(dtype=wp.vec3),
        splice_orientation: wp.array(dtype=wp.quat),
        wind_velocity: wp.array(dtype=wp.vec3),
        flags_arr: wp.array(dtype=wp.int32),
        rng_arr: wp.array(dtype=wp.uint32),
        segment_count: wp.array(dtype=wp.int32),
        # State out (written when write_output != 0):
        velocity_out: wp.array(dtype=wp.vec3),
        angular_velocity_out: wp.array(dtype=wp.vec3),
        # Splices deferred (the deferring variant): the bodies left to advance_spliced, and their count:
        splice_queue: wp.array(dtype=wp.int32),
        splice_count: wp.array(dtype=wp.int32),
    ):
        """Advance body ``i`` by one step of ``dt`` seconds: substep ``substep`` of the frame
        ``clock[0]``. The deferring variant only appends a body whose segment ends in this step
        to ``splice_queue`` (its state untouched): its code stops where a splice would begin."""
        time_end = float(clock[0] * substeps + substep + 1) * dt
        flags = flags_arr[i]
        flags_in = flags
        if (flags & FLAG_LANDED) != 0:
            if write_output != 0:
                velocity_out[i] = wp.vec3(0.0, 0.0, 0.0)
                angular_velocity_out[i] = wp.vec3(0.0, 0.0, 0.0)
            return
        step = dt
        if (flags & FLAG_RELEASED) == 0:
            t_rel = body_release_time[i]
            if time_end <= t_rel:
                return
            step = wp.min(dt, time_end - t_rel)
            flags = flags | FLAG_RELEASED
        U = body_speed[i]
        omega = body_omega[i]
        ell = U / omega
        p0 = position[i]
        tau = segment_time[i]
        seg = segment_index[i]
        origin = segment_origin[i]
        phi = plane_azimuth[i]
        angle = segment_angle[i]
        amp = amplitude[i]
        dv = blend_velocity[i]
        state = get_state(flags)
        spin = get_side(flags)
        b_tau = consts.blend_fraction * PI  # blend time constant in tau

        # still-air increment over the step, across any splices
        e0 = wp.exp(-tau / b_tau)
        tau_new = tau + omega * step
        increment = wp.vec3(0.0, 0.0, 0.0)
        rng = rng_arr[i]
        spliced = int(0)
        dur_now = PI
        if is_planar(state):
            dur_now = db.segment_duration[seg]
        start = wp.vec3(0.0, 0.0, 0.0)
        if wp.static(defer):
            if tau_new >= dur_now:
                # a splice this step: leave the body to advance_spliced (dense warps of splicing
                # bodies; nothing of its state was written, so it restarts this step from its input)
                slot = wp.atomic_add(splice_count, 0, 1)
                splice_queue[slot] = i
                return
        if wp.static(not defer):
            if tau_new >= dur_now:
                start = still_position(db, consts, state, seg, tau, origin, phi, amp, angle, spin, ell)
            for _splice in range(MAX_SPLICES_PER_STEP):
                dur = PI
                if is_planar(state):
                    dur = db.segment_duration[seg]
                if tau_new < dur:
                    break
                spliced = spliced + 1
                # end of the current segment
                end_p = still_position(db, consts, state, seg, dur, origin, phi, amp, angle, spin, ell)
                end_v = still_velocity(db, consts, state, seg, dur, phi, amp, spin, ell, omega)
                end_q = wp.transform_get_rotation(still_pose(db, consts, state, seg, dur, origin, phi, amp, angle, spin, ell, omega))
                e_end = wp.exp(-dur / b_tau)
                increment = increment + (end_p - start) + dv * (b_tau / omega) * (e0 - e_end)
                v_actual = end_v + dv * e_end
                theta_end = float(0.0)
                if is_planar(state):
                    theta_end = planar_theta_end(db, seg, angle)
                # one Markov step, then the search tree picks the next segment
                k = get_regime(flags)
                new_state = markov_next(consts, k, state, wp.randf(rng))
                u0 = wp.randf(rng)
                u1 = wp.randf(rng)
                u2 = wp.randf(rng)
                u3 = wp.randf(rng)
                u4 = wp.randf(rng)
                side = int(spin)
                if new_state == 4:
                    side = -side  # PF alternates gl, gr, gl, ...
                elif new_state == 3:
                    side = 1
                    if u4 < 0.5:
                        side = -1  # TC: random child
                # PT (and Eq. 7 spin) keep their side
                slerp = int(0)
                heading_prev = angle[0]  # Eq. 7 motions keep their steady heading here
                if is_planar(new_state):
                    child = search_tree_child(db, consts, new_state, side, u0, u1, u2, u3)
                    new_seg = int(child[0])
                    r = child[1]
                    if new_state == state and state == 4:
                        new_seg = db.segment_mirror[seg]  # periodic fluttering: the same glide, mirrored
                    elif new_state == state and state == 2:
                        new_seg = seg  # periodic tumbling: the same half-turn again
                    n = db.samples_per_segment
                    th0 = db.sample_theta[new_seg * n]
                    if db.segment_kind[new_seg] == KIND_TUMBLE:
                        angle = wp.vec2(theta_end - th0, 0.0)
                    else:
                        base = PI * wp.round((theta_end - th0) / PI)
                        angle = wp.vec2(base, theta_end - th0 - base)
                    if not is_planar(state):
                        # Eq. 7 (steady descent) -> planar: the plane is along the steady heading
                        slerp = 1
                        phi = heading_prev
                        angle = wp.vec2(0.0, 0.0)
                    seg = new_seg
                    amp = ell * r
                    origin = end_p
                else:
                    shape = eq7_shape(new_state, consts)
                    new_amp = consts.deviation[new_state] * ell
                    if is_planar(state):
                        slerp = 1
                        heading = phi
                        # enter the circle moving the way the body moves: the tangent spin (-sin psi0,
                        # cos psi0) along the horizontal velocity (or along the old plane from rest)
                        vh = wp.vec2(v_actual[0], v_actual[1])
                        if wp.length(vh) > 1.0e-6 * U:
                            phi = wp.atan2(-float(side) * vh[0], float(side) * vh[1])
                        else:
                            phi = phi + 0.5 * PI * float(side)
                        angle = wp.vec2(heading, 0.0)
                    else:
                        phi = phi + spin * dur
                        if new_state != state:
                            slerp = 1
                    off = eq7_point(phi, new_amp, shape[0], shape[1])
                    origin = wp.vec3(end_p[0] - off[0], end_p[1] - off[1], end_p[2])
                    amp = new_amp
                    seg = int(-1)
                state = new_state
                spin = float(side)
                flags = (flags - (flags & (FLAG_STATE_MASK | FLAG_SIDE | FLAG_SLERP))) | state
                if side > 0:
                    flags = flags | FLAG_SIDE
                if slerp != 0:
                    flags = flags | FLAG_SLERP
                    splice_orientation[i] = end_q
                v_start = still_velocity(db, consts, state, seg, 0.0, phi, amp, spin, ell, omega)
                dv = v_actual - v_start
                start = end_p
                tau_new = tau_new - dur
                tau = 0.0
                e0 = 1.0
            if spliced != 0:
                segment_index[i] = seg
                segment_origin[i] = origin
                plane_azimuth[i] = phi
                segment_angle[i] = angle
                amplitude[i] = amp
                blend_velocity[i] = dv
                rng_arr[i] = rng
                segment_count[i] = segment_count[i] + spliced
        q = wp.quat_identity()
        v_still = wp.vec3(0.0, 0.0, 0.0)  # still-air velocity at tau_new, for the output
        if spliced != 0:
            pose = still_pose(db, consts, state, seg, tau_new, origin, phi, amp, angle, spin, ell, omega)
            q = wp.transform_get_rotation(pose)
            increment = increment + (wp.transform_get_translation(pose) - start)
            if write_output != 0:
                v_still = still_velocity(db, consts, state, seg, tau_new, phi, amp, spin, ell, omega)
        else:
            common = still_step(db, consts, state, seg, tau, tau_new, phi, amp, angle, spin, ell, omega, write_output)
            q = common.orientation
            increment = common.displacement
            v_still = common.velocity
        e1 = wp.exp(-tau_new / b_tau)
        increment = increment + dv * (b_tau / omega) * (e0 - e1)

        if (flags & FLAG_SLERP) != 0:
            w = smoothstep(tau_new / (3.0 * b_tau))
            if w >= 1.0:
                flags = flags - (flags & FLAG_SLERP)
            else:
                q = wp.quat_slerp(splice_orientation[i], q, w)

        # wind (Sect. 6.2): p1 = p0 + u(p0) dt + (p' - p0); orientation noise W N(t) (Eq. 19)
        u_wind = wp.vec3(0.0, 0.0, 0.0)
        if wind.enabled != 0:
            # linear in time between the frame's two grids (a streamed linear B-spline through the
            # per-frame control fields): the wind a body feels is continuous, so its path is C1
            u_grid = sample_wind(wind.grid_now, wind.origin, wind.cell_size, p0)
            w_next = float(substep) / float(substeps)
            if w_next > 0.0:
                u_grid = u_grid * (1.0 - w_next) + sample_wind(wind.grid, wind.origin, wind.cell_size, p0) * w_next
            u = u_grid * height_scale(p0[2], wind.reference_height, wind.z0)
            if wind.response_time > 0.0:
                a = 1.0 - wp.exp(-step / wind.response_time)
                u = wind_velocity[i] + (u - wind_velocity[i]) * a
                wind_velocity[i] = u
            increment = increment + u * step
            u_wind = u
            if wind.mean_speed > 0.0 and wind.noise_amplitude != 0.0:
                horiz = wp.vec3(u[0], u[1], 0.0)
                hl = wp.length(horiz)
                if hl > 1.0e-9:
                    # Eq. 19: theta = W N(t), N = |u| / |U| (the grid's field over its mean: the height
                    # factor of Eq. 18 cancels), at most 1 so that W is the largest angle
                    noise = wp.min(wp.length(u_grid) / wind.mean_speed, 1.0)
                    axis = wp.cross(wp.vec3(0.0, 0.0, 1.0), horiz / hl)
                    q = wp.quat_from_axis_angle(axis, wind.noise_amplitude * noise) * q

        p1 = p0 + increment
        if p1[2] <= consts.ground_height:
            # landed: lies flat at the ground, keeps its heading, stays
            p1 = wp.vec3(p1[0], p1[1], consts.ground_height)
            span = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
            q = yaw(wp.atan2(span[1], span[0]))
            flags = flags | FLAG_LANDED
        if write_output != 0:
            inv = 1.0 / step
            # the instantaneous velocity at the frame time: still-air path, splice blend and wind
            v_out = wp.vec3(0.0, 0.0, 0.0)
            if (flags & FLAG_LANDED) == 0:
                v_out = v_still + dv * e1 + u_wind
            velocity_out[i] = v_out
            q_old = orientation[i]
            dq = q * wp.quat_inverse(q_old)
            if dq[3] < 0.0:
                dq = -dq
            vec = wp.vec3(dq[0], dq[1], dq[2])
            s = wp.length(vec)
            w_ang = wp.vec3(0.0, 0.0, 0.0)
            if s > 1.0e-12:
                w_ang = vec * (2.0 * wp.atan2(s, dq[3]) / s * inv)
            angular_velocity_out[i] = w_ang
        position[i] = p1
        orientation[i] = q
        segment_time[i] = tau_new
        if flags != flags_in:
            flags_arr[i] = flags

    return wp.func(advance_body, name="advance_body_defer" if defer else "advance_body_full")


advance_body_full = _advance_body(False)
advance_body_defer = _advance_body(True)


@wp.kernel
def advance_bodies(
    # Model:
    body_speed: wp.array(dtype=float),
    body_omega: wp.array(dtype=float),
    body_release_time: wp.array(dtype=float),
    db: Database,
    consts: MotionConstants,
    wind: WindInput,
    clock: wp.array(dtype=wp.int32),
    substep: int,
    substeps: int,
    dt: float,
    write_output: int,
    # State in/out (each body reads and writes only its own entries):
    position: wp.array(dtype=wp.vec3),
    orientation: wp.array(dtype=wp.quat),
    segment_time: wp.array(dtype=float),
    segment_index: wp.array(dtype=wp.int32),
    segment_origin: wp.array(dtype=wp.vec3),
    plane_azimuth: wp.array(dtype=float),
    segment_angle: wp.array(dtype=wp.vec2),
    amplitude: wp.array(dtype=float),
    blend_velocity: wp.array(dtype=wp.vec3),
    splice_orientation: wp.array(dtype=wp.quat),
    wind_velocity: wp.array(dtype=wp.vec3),
    flags_arr: wp.array(dtype=wp.int32),
    rng_arr: wp.array(dtype=wp.uint32),
    segment_count: wp.array(dtype=wp.int32),
    # State out (written when write_output != 0):
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    # Unused here (the deferring kernels' queue):
    splice_queue: wp.array(dtype=wp.int32),
    splice_count: wp.array(dtype=wp.int32),
):
    """Advance every body by one step of ``dt`` seconds: substep ``substep`` of the frame
    ``clock[0]`` (so the launches of a frame can be replayed as one CUDA graph), splices
    inline: the CPU backend's step, and the GPU's single-launch baseline (the queue is unused)."""
    advance_body_full(wp.tid(), body_speed, body_omega, body_release_time, db, consts, wind, clock,
            substep, substeps, dt, write_output, position, orientation, segment_time, segment_index,
            segment_origin, plane_azimuth, segment_angle, amplitude, blend_velocity,
            splice_orientation, wind_velocity, flags_arr, rng_arr, segment_count, velocity_out,
            angular_velocity_out, splice_queue, splice_count)


@wp.kernel(**ADVANCE_CUDA_OPTIONS)
def advance_common(
    # Model:
    body_speed: wp.array(dtype=float),
    body_omega: wp.array(dtype=float),
    body_release_time: wp.array(dtype=float),
    db: Database,
    consts: MotionConstants,
    wind: WindInput,
    clock: wp.array(dtype=wp.int32),
    substep: int,
    substeps: int,
    dt: float,
    write_output: int,
    # State in/out (each body reads and writes only its own entries):
    position: wp.array(dtype=wp.vec3),
    orientation: wp.array(dtype=wp.quat),
    segment_time: wp.array(dtype=float),
    segment_index: wp.array(dtype=wp.int32),
    segment_origin: wp.array(dtype=wp.vec3),
    plane_azimuth: wp.array(dtype=float),
    segment_angle: wp.array(dtype=wp.vec2),
    amplitude: wp.array(dtype=float),
    blend_velocity: wp.array(dtype=wp.vec3),
    splice_orientation: wp.array(dtype=wp.quat),
    wind_velocity: wp.array(dtype=wp.vec3),
    flags_arr: wp.array(dtype=wp.int32),
    rng_arr: wp.array(dtype=wp.uint32),
    segment_count: wp.array(dtype=wp.int32),
    # State out (written when write_output != 0):
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    # Splices deferred: the bodies left to advance_spliced, and their count:
    splice_queue: wp.array(dtype=wp.int32),
    splice_count: wp.array(dtype=wp.int32),
):
    """The GPU's step of every body whose segment goes on through this step; the others are
    queued for :func:`advance_spliced`. The splice path is long, and a warp with one splicing
    body would otherwise run it for all 32 (nearly every warp has one at 60 fps)."""
    advance_body_defer(wp.tid(), body_speed, body_omega, body_release_time, db, consts, wind, clock,
            substep, substeps, dt, write_output, position, orientation, segment_time, segment_index,
            segment_origin, plane_azimuth, segment_angle, amplitude, blend_velocity,
            splice_orientation, wind_velocity, flags_arr, rng_arr, segment_count, velocity_out,
            angular_velocity_out, splice_queue, splice_count)


@wp.kernel(**ADVANCE_CUDA_OPTIONS)
def advance_spliced(
    # Model:
    body_speed: wp.array(dtype=float),
    body_omega: wp.array(dtype=float),
    body_release_time: wp.array(dtype=float),
    db: Database,
    consts: MotionConstants,
    wind: WindInput,
    clock: wp.array(dtype=wp.int32),
    substep: int,
    substeps: int,
    dt: float,
    write_output: int,
    # State in/out (each body reads and writes only its own entries):
    position: wp.array(dtype=wp.vec3),
    orientation: wp.array(dtype=wp.quat),
    segment_time: wp.array(dtype=float),
    segment_index: wp.array(dtype=wp.int32),
    segment_origin: wp.array(dtype=wp.vec3),
    plane_azimuth: wp.array(dtype=float),
    segment_angle: wp.array(dtype=wp.vec2),
    amplitude: wp.array(dtype=float),
    blend_velocity: wp.array(dtype=wp.vec3),
    splice_orientation: wp.array(dtype=wp.quat),
    wind_velocity: wp.array(dtype=wp.vec3),
    flags_arr: wp.array(dtype=wp.int32),
    rng_arr: wp.array(dtype=wp.uint32),
    segment_count: wp.array(dtype=wp.int32),
    # State out (written when write_output != 0):
    velocity_out: wp.array(dtype=wp.vec3),
    angular_velocity_out: wp.array(dtype=wp.vec3),
    # Splices deferred: the bodies left to advance_spliced, and their count:
    splice_queue: wp.array(dtype=wp.int32),
    splice_count: wp.array(dtype=wp.int32),
    threads: int,
):
    """The step of the bodies :func:`advance_common` queued, ``threads`` (this launch's size)
    apart: the full step's arithmetic, so results do not depend on the split."""
    j = wp.tid()
    count = splice_count[0]
    while j < count:
        advance_body_full(splice_queue[j], body_speed, body_omega, body_release_time, db, consts, wind,
                clock, substep, substeps, dt, write_output, position, orientation, segment_time,
                segment_index, segment_origin, plane_azimuth, segment_angle, amplitude, blend_velocity,
                splice_orientation, wind_velocity, flags_arr, rng_arr, segment_count, velocity_out,
                angular_velocity_out, splice_queue, splice_count)
        j += threads


@wp.kernel
def tick(clock: wp.array(dtype=wp.int32)):
    """Count one frame (the last launch of a frame)."""
    clock[0] = clock[0] + 1
