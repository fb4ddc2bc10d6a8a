"""A vectorised NumPy port of the motion kernels (lightfall.kernels.motion): the CPU baseline
the benchmarks compare Warp against, and an independent check of the kernels (the test oracle of
tests/test_numpy_reference.py). Host code, installed with the package so that the tests and the
benchmarks (also where only the wheel is installed) import it the same way.

The inputs are packed by the Simulator's own helpers (:func:`lightfall.simulator.body_inputs`,
:func:`~lightfall.simulator.pack_bodies`, :func:`~lightfall.simulator.constant_values`,
:func:`~lightfall.simulator.database_arrays`) and the flag bits are
:mod:`lightfall.kernels.flags`: only the step itself is written twice.

:class:`NumpyStepper` runs exactly the per-step algorithm of ``begin_bodies`` (initial state)
and ``advance_bodies`` (one step), vectorised over bodies with index masks:

- planar segments (PT, TC, PF): cubic Hermite interpolation of the database samples;
- Eq. 7 motions (SD, TH, PS);
- at every segment boundary one Markov step with the same cumulative tables
  (:func:`lightfall.markov.cdf_tables`), the same search-tree choice (nearest class of the
  wanted kind and side, member picked by a uniform draw; PF -> PF plays the mirrored glide,
  PT -> PT the same half-turn), the same blend and slerp logic;
  bodies that cross a boundary in a step take a masked sub-step, repeated while any body still
  has tau >= duration (at most ``MAX_SPLICES_PER_STEP`` rounds, as the kernel);
- optional wind: the grid sampled bilinearly and periodically (``sample_wind``), Eq. 18's
  height factor, the optional response lag and Eq. 19's orientation noise;
- landing, release times; on a frame's last substep the instantaneous velocity (still-air
  path + splice blend + wind) and angular velocity (the still-air orientation's rate, with the
  splice offset's turn, rotated with the wind's tilt).

The common step (no splice) takes the displacement from the difference of two samples and the
splice step from the segment end points; the kernel takes the same differences of offsets from
the segment's origin (``still_eval``; it keeps no origin), so the two agree
to float32 rounding. Eq. 7's phase and the planar tilt base are wrapped at splices as there.

Warp's PCG generator (warp/native/rand.h) is replicated in uint32 arithmetic, with the
kernel's draw order, so a body follows the same random choices as on the device. Arithmetic
is float32 where the kernel's is; results agree with the kernel to float32 rounding (the
transcendentals of NumPy and of the device may differ in the last bits).
"""

from __future__ import annotations

import numpy as np

from lightfall.kernels.flags import REGIME_SHIFT_BITS, BodyFlags, SegmentKind
from lightfall.primitives import MotionParams
from lightfall.simulator import body_inputs, check_database, constant_values, database_arrays, pack_bodies

F = np.float32
U32 = np.uint32

FLAG_STATE_MASK = int(BodyFlags.STATE_MASK)
FLAG_SIDE = int(BodyFlags.SIDE)
FLAG_LANDED = int(BodyFlags.LANDED)
FLAG_RELEASED = int(BodyFlags.RELEASED)
FLAG_SLERP = int(BodyFlags.SLERP)
REGIME_SHIFT = REGIME_SHIFT_BITS
KIND_FLUTTER = int(SegmentKind.FLUTTER)
KIND_TUMBLE = int(SegmentKind.TUMBLE)
PI = F(3.14159265358979)
HALF_PI = F(0.5) * PI
MAX_SPLICES_PER_STEP = 64


# ----------------------------------------------------------------------------------------------
# Warp's PCG random numbers (warp/native/rand.h) in numpy uint32 arithmetic


def rand_pcg(state: np.ndarray) -> np.ndarray:
    """``rand_pcg``: one PCG hash of a uint32 array (wrapping arithmetic)."""
    s = np.asarray(state, dtype=U32)
    b = s * U32(747796405) + U32(2891336453)
    c = ((b >> ((b >> U32(28)) + U32(4))) ^ b) * U32(277803737)
    return (c >> U32(22)) ^ c


def rand_init(seed, offset) -> np.ndarray:
    """``rand_init(seed, offset)`` = pcg(uint32(seed) + pcg(uint32(offset))) (int32 arguments)."""
    seed_u = np.asarray(seed).astype(np.int64).astype(np.int32).view(U32)
    off_u = np.atleast_1d(np.asarray(offset).astype(np.int64).astype(np.int32)).view(U32)
    return rand_pcg(seed_u + rand_pcg(off_u))


def randf(state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``randf``: (new state, float32 in [0, 1 - 2^-24]) = (pcg(state) >> 8) / 2^24."""
    s = rand_pcg(state)
    return s, (s >> U32(8)).astype(F) * F(1.0 / 16777216.0)


# ----------------------------------------------------------------------------------------------
# small helpers (float32, the kernel's operation order)


def _hermite(p0, p1, m0, m1, f):
    f2 = f * f
    f3 = f2 * f
    return ((F(2.0) * f3 - F(3.0) * f2 + F(1.0)) * p0 + (f3 - F(2.0) * f2 + f) * m0
            + (F(-2.0) * f3 + F(3.0) * f2) * p1 + (f3 - f2) * m1)


def _hermite_slope(p0, p1, m0, m1, f):
    f2 = f * f
    return ((F(6.0) * f2 - F(6.0) * f) * p0 + (F(3.0) * f2 - F(4.0) * f + F(1.0)) * m0
            + (F(-6.0) * f2 + F(6.0) * f) * p1 + (F(3.0) * f2 - F(2.0) * f) * m1)


def _smoothstep(x):
    t = np.clip(x, F(0.0), F(1.0))
    return t * t * (F(3.0) - F(2.0) * t)


def _round_half_away(x):
    """C ``roundf`` (wp.round): halves away from zero, exactly."""
    t = np.trunc(x)
    frac = x - t
    return t + np.where(np.abs(frac) >= F(0.5), np.sign(x), F(0.0)).astype(F)


def _is_planar(state):
    return (state == 2) | (state == 3) | (state == 4)


def qmul(a, b):
    """Quaternion product (x, y, z, w), as warp's ``mul``."""
    ax, ay, az, aw = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bx, by, bz, bw = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.stack([
        aw * bx + bw * ax + ay * bz - by * az,
        aw * by + bw * ay + az * bx - bz * ax,
        aw * bz + bw * az + ax * by - bx * ay,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=1)


def quat_from_axis_angle(axis, angle):
    half = angle * F(0.5)
    s = np.sin(half)
    return np.stack([axis[:, 0] * s, axis[:, 1] * s, axis[:, 2] * s, np.cos(half)], axis=1)


def yaw(angle):
    half = angle * F(0.5)
    s = np.sin(half)
    z = np.zeros_like(s)
    return np.stack([z, z, s, np.cos(half)], axis=1)


def quat_rotate(q, v):
    qx, qy, qz, qw = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    c = F(2.0) * qw * qw - F(1.0)
    d = F(2.0) * (qx * x + qy * y + qz * z)
    return np.stack([
        x * c + qx * d + (qy * z - qz * y) * qw * F(2.0),
        y * c + qy * d + (qz * x - qx * z) * qw * F(2.0),
        z * c + qz * d + (qx * y - qy * x) * qw * F(2.0),
    ], axis=1)


def quat_inverse(q):
    return np.stack([-q[:, 0], -q[:, 1], -q[:, 2], q[:, 3]], axis=1)


def rotation_vector(q):
    """``rotation_vector``: axis times angle (rad) of each rotation, the shorter way round
    (within 0.1 deg of a half-turn: about the axis that points up)."""
    near_half_turn = np.abs(q[:, 3]) < F(1.0e-3)
    flip = np.where(near_half_turn, q[:, 2] < F(0.0), q[:, 3] < F(0.0))
    q = np.where(flip[:, None], -q, q)
    v = q[:, :3]
    s = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
    with np.errstate(invalid="ignore", divide="ignore"):
        fac = np.where(s > F(1.0e-12), F(2.0) * np.arctan2(s, q[:, 3]) / s, F(0.0)).astype(F)
    return v * fac[:, None]


def rotation_quat(v):
    """``rotation_quat``: the rotation by |v| rad about v (identity for v = 0)."""
    a = np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2])
    big = a > F(1.0e-12)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(big[:, None], v / a[:, None], F(0.0)).astype(F)
    q = quat_from_axis_angle(axis, a)
    q[~big] = [0.0, 0.0, 0.0, 1.0]
    return q


def _half_angle(c, sn):
    """``half_angle`` of the kernel: (cos a/2, sin a/2) from cos a, sin a, float32-stable."""
    c = c.astype(F)
    sn = sn.astype(F)
    pos = c >= F(0.0)
    ch = np.sqrt(F(0.5) * (F(1.0) + c))
    sh = np.sqrt(F(0.5) * (F(1.0) - c))
    sh = np.where(sn < F(0.0), -sh, sh)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_h = np.where(pos, ch, sn / (F(2.0) * sh))
        sin_h = np.where(pos, sn / (F(2.0) * ch), sh)
    return cos_h.astype(F), sin_h.astype(F)


# ----------------------------------------------------------------------------------------------
# the stepper


class NumpyStepper:
    """The motion kernels on the host, vectorised over bodies with NumPy.

    ``model_inputs``: a dict of :func:`lightfall.simulator.build_model`'s keyword arguments
    (numpy arrays): ``speed``, ``omega`` or ``chord``, ``regime``, and optionally
    ``release_time``, ``release_position``, ``body_id``, ``seed``, ``matrix``, ``initial``,
    ``params`` (:class:`~lightfall.primitives.MotionParams`), plus ``database`` (the host
    TrajectoryDatabase, or any object with its fields). ``fps`` and ``substeps`` as
    :class:`~lightfall.simulator.Simulator`. ``wind``: optional, a
    :class:`lightfall.wind.Wind` or any object with ``grid`` ((nx, ny, 3) numpy array or Warp
    vec3 array, read every frame), ``origin``, ``cell_size``, ``reference_height``, ``z0``,
    ``mean_speed``; ``update_wind`` moves it on at the end of every frame like the Simulator
    does (``advance(1 / fps)``, else ``update(time)``). Leave it off when a Simulator shares the
    same Wind (it advances it): then step this stepper before the Simulator in each frame, so
    both read the grid of the frame's start.

    State (numpy, float32 / int32 / uint32 as the kernel's): ``position`` (N, 3),
    ``orientation`` (N, 4) xyzw, ``velocity``, ``angular_velocity`` (N, 3), ``segment_time``,
    ``segment_index``, ``segment_origin``, ``plane_azimuth``, ``segment_angle`` (N, 2),
    ``amplitude``, ``blend_velocity``, ``splice_orientation``, ``wind_velocity``, ``flags``,
    ``rng``, ``segment_count``; ``frame`` the frames advanced (the kernel's clock)."""

    def __init__(self, model_inputs: dict, fps: float = 24.0, substeps: int = 1, wind=None,
                 noise_amplitude: float = 0.0, response_time: float = 0.0, update_wind: bool = False,
                 wind_now=None):
        mi = dict(model_inputs)
        params: MotionParams = mi.get("params") or MotionParams()
        bodies = pack_bodies(body_inputs(**{k: mi.get(k) for k in ("speed", "omega", "chord", "regime", "release_time",
                                                                   "release_position", "body_id")}, params=params))
        consts = constant_values(seed=mi.get("seed", 0) or 0, matrix=mi.get("matrix"), initial=mi.get("initial"),
                                 params=params)
        check_database(mi["database"])
        db = database_arrays(mi["database"])

        n = len(bodies["body_speed"])
        self.body_count = n
        self.fps = float(fps)
        self.substeps = int(substeps)
        self.dt = F(1.0 / (self.fps * self.substeps))
        self.frame = 0
        # Model (the order given: the reference never groups)
        self.body_id = bodies["body_id"]
        self.body_speed = bodies["body_speed"]
        self.body_omega = bodies["body_omega"]
        self.body_regime = bodies["body_regime"]
        self.body_release_time = bodies["body_release_time"]
        self.body_release_position = bodies["body_release_position"]

        # constants (MotionConstants: float32 fields)
        self.seed = consts["seed"]
        self.markov_cdf = consts["markov_cdf"]
        self.initial_cdf = consts["initial_cdf"]
        self.deviation = consts["deviation"]
        for name in ("helical_epsilon", "helical_k", "max_bank", "max_bank_tan", "blend_fraction", "chaos_sigma",
                     "chaos_min", "chaos_max", "chaos_tumble_probability", "ground_height", "gravity"):
            setattr(self, name, F(consts[name]))

        # database (Database struct: float32 / int32; classes grouped by (kind, side))
        self.n_samples = db["samples_per_segment"]
        records = db["samples"]
        self.sample_pos = np.ascontiguousarray(records[:, 0:2])
        self.sample_vel = np.ascontiguousarray(records[:, 2:4])
        self.sample_theta = np.ascontiguousarray(records[:, 4])
        self.sample_omega = np.ascontiguousarray(records[:, 5])
        self.segment_duration = np.ascontiguousarray(db["segment_scale"][:, 0])
        self.segment_descent_rate = np.ascontiguousarray(db["segment_scale"][:, 1])
        self.segment_kind = db["segment_kind"]
        self.segment_mirror = db["segment_mirror"]
        self.class_member_start = db["class_member_start"]
        self.class_members = db["class_members"]
        self.class_centroid = db["class_centroid"]
        # the classes of each (kind, side) in order (nearest_class keeps the first minimum)
        self._class_groups = {}
        for kind in (KIND_FLUTTER, KIND_TUMBLE):
            for side in (-1, 1):
                g = 2 * kind + (side > 0)
                ids = np.arange(db["class_group_start"][g], db["class_group_start"][g + 1], dtype=np.int32)
                self._class_groups[(kind, side)] = (ids, self.class_centroid[ids])

        # wind
        self.wind = wind
        self.update_wind = bool(update_wind)
        # the grid of each frame's start (the Simulator's WindInput.grid_now when sharing its
        # wind; else our own copy, and the wind moves on to the frame's end as the Simulator does)
        self.wind_now = wind_now
        if wind is not None and wind_now is None:
            self.wind_now = np.array(self._wind_grid(), copy=True)
            if update_wind and hasattr(wind, "advance"):
                wind.advance(1.0 / fps)
        self.noise_amplitude = F(noise_amplitude)
        self.response_time = F(response_time)

        # state
        z3 = lambda: np.zeros((n, 3), dtype=F)  # noqa: E731
        self.position = z3()
        self.orientation = np.zeros((n, 4), dtype=F)
        self.velocity = z3()
        self.angular_velocity = z3()
        self.segment_time = np.zeros(n, dtype=F)
        self.segment_index = np.zeros(n, dtype=np.int32)
        self.segment_origin = z3()
        self.plane_azimuth = np.zeros(n, dtype=F)
        self.segment_angle = np.zeros((n, 2), dtype=F)
        self.amplitude = np.zeros(n, dtype=F)
        self.blend_velocity = z3()
        self.splice_orientation = np.zeros((n, 4), dtype=F)
        self.wind_velocity = z3()
        self.flags = np.zeros(n, dtype=np.int32)
        self.rng = np.zeros(n, dtype=U32)
        self.segment_count = np.zeros(n, dtype=np.int32)
        with np.errstate(over="ignore"):
            self._begin()

    # ------------------------------------------------------------------------------------------
    # views like lightfall.types.State's helpers

    @property
    def time(self) -> float:
        return self.frame / self.fps

    def markov_state(self) -> np.ndarray:
        return self.flags & FLAG_STATE_MASK

    def landed(self) -> np.ndarray:
        return (self.flags & FLAG_LANDED) != 0

    def released(self) -> np.ndarray:
        return (self.flags & FLAG_RELEASED) != 0

    def side(self) -> np.ndarray:
        return np.where((self.flags & FLAG_SIDE) != 0, 1, -1)

    # ------------------------------------------------------------------------------------------
    # database sampling and the still-air path (arrays over a subset of bodies)

    def _segment_interp(self, seg, tau, slope: bool):
        n = self.n_samples
        dur = self.segment_duration[seg]
        u = np.clip(tau / dur, F(0.0), F(1.0)) * F(n - 1)
        i0 = np.clip(np.floor(u).astype(np.int32), 0, n - 2)
        f = u - i0.astype(F)
        h = dur / F(n - 1)
        a = seg * n + i0
        b = a + 1
        pa, pb = self.sample_pos[a], self.sample_pos[b]
        va, vb = self.sample_vel[a], self.sample_vel[b]
        fn = _hermite_slope if slope else _hermite
        s = fn(pa[:, 0], pb[:, 0], va[:, 0] * h, vb[:, 0] * h, f)
        z = fn(pa[:, 1], pb[:, 1], va[:, 1] * h, vb[:, 1] * h, f)
        th = fn(self.sample_theta[a], self.sample_theta[b], self.sample_omega[a] * h, self.sample_omega[b] * h, f)
        if slope:
            return s / h, z / h, th / h
        return s, z, th

    def _eq7_shape(self, state):
        five = state == 5
        return np.where(five, self.helical_epsilon, F(0.0)).astype(F), np.where(five, self.helical_k, F(1.0)).astype(F)

    @staticmethod
    def _eq7_point(psi, amp, eps, k):
        """``eq7_point``: (x, y, dx/dpsi, dy/dpsi) of Eq. 7's horizontal path about the centre."""
        c = np.cos(psi)
        s = np.sin(psi)
        skp = np.zeros_like(psi)
        ckp = np.ones_like(psi)
        h = np.nonzero(eps != F(0.0))[0]
        if h.size:
            kp = k[h] * psi[h]
            skp[h] = np.sin(kp)
            ckp[h] = np.cos(kp)
        r = amp * (F(1.0) + eps * skp)
        dr = amp * eps * k * ckp
        return r * c, r * s, dr * c - r * s, dr * s + r * c

    @staticmethod
    def _plane_of(phi):
        """``plane_of``: (cos phi, sin phi, cos phi/2, sin phi/2) from the half angle."""
        c2 = np.cos(F(0.5) * phi)
        s2 = np.sin(F(0.5) * phi)
        return F(1.0) - F(2.0) * s2 * s2, F(2.0) * s2 * c2, c2, s2

    @staticmethod
    def _planar_orientation(plane, theta):
        c, s, c2, s2 = plane
        h = F(0.70710678118654752)
        z = np.zeros_like(theta)
        q_yaw = np.stack([z, z, (s2 + c2) * h, (c2 - s2) * h], axis=1)
        st = np.sin(F(0.5) * theta)
        q_tilt = np.stack([-s * st, c * st, z, np.cos(F(0.5) * theta)], axis=1)
        return qmul(q_tilt, q_yaw)

    def _planar_theta(self, angle, theta_seg, tau):
        window = F(3.0) * self.blend_fraction * PI
        return angle[:, 0] + theta_seg + angle[:, 1] * (F(1.0) - _smoothstep(tau / window))

    def _eq7_orientation(self, state, heading, pt, spin, amp, omega):
        """``eq7_orientation``: heading along the path, banked toward the centre by
        atan(A_e Omega^2 / g); SD flat."""
        px, py, dx, dy = pt
        tx = dx * spin
        ty = dy * spin
        tl = np.sqrt(tx * tx + ty * ty)
        q = yaw(heading + HALF_PI)
        ib = np.nonzero((state != 1) & ~(tl < F(1.0e-12)))[0]
        if ib.size:
            tl = tl[ib]
            tx = tx[ib] / tl
            ty = ty[ib] / tl
            cy2, sy2 = _half_angle(ty, -tx)
            z = np.zeros_like(tx)
            q_yaw = np.stack([z, z, sy2, cy2], axis=1)
            x0, y0 = px[ib], py[ib]
            w = omega[ib]
            x = np.minimum(amp[ib] * w * w / self.gravity, self.max_bank_tan)
            cb = F(1.0) / np.sqrt(F(1.0) + x * x)
            cb2, sb2 = _half_angle(cb, x * cb)
            sb2 = np.where(ty * (-x0) - tx * (-y0) < F(0.0), -sb2, sb2)
            q_bank = np.stack([tx * sb2, ty * sb2, z, cb2], axis=1)
            q[ib] = qmul(q_bank, q_yaw)
        return q

    def _still_pose(self, state, seg, tau, origin, phi, amp, angle, spin, ell, omega, want_q=True):
        """``still_position`` (want_q False) or ``still_pose``: position (M, 3), orientation (M, 4)."""
        m = len(state)
        pos = np.empty((m, 3), dtype=F)
        q = np.empty((m, 4), dtype=F) if want_q else None
        pl = _is_planar(state)
        ip = np.nonzero(pl)[0]
        ie = np.nonzero(~pl)[0]
        if ip.size:
            sg = seg[ip]
            t = tau[ip]
            s, z, th = self._segment_interp(sg, t, False)
            plane = self._plane_of(phi[ip])
            a = amp[ip]
            o = origin[ip]
            pos[ip, 0] = o[:, 0] + s * a * plane[0]
            pos[ip, 1] = o[:, 1] + s * a * plane[1]
            pos[ip, 2] = o[:, 2] + z * (ell[ip] / self.segment_descent_rate[sg])
            if want_q:
                q[ip] = self._planar_orientation(plane, self._planar_theta(angle[ip], th, t))
        if ie.size:
            st = state[ie]
            t = tau[ie]
            sp = spin[ie]
            eps, k = self._eq7_shape(st)
            pt = self._eq7_point(phi[ie] + sp * t, amp[ie], eps, k)
            o = origin[ie]
            pos[ie, 0] = o[:, 0] + pt[0]
            pos[ie, 1] = o[:, 1] + pt[1]
            pos[ie, 2] = o[:, 2] - ell[ie] * t
            if want_q:
                q[ie] = self._eq7_orientation(st, angle[ie, 0], pt, sp, amp[ie], omega[ie])
        return pos, q

    def _still_position(self, state, seg, tau, origin, phi, amp, spin, ell):
        return self._still_pose(state, seg, tau, origin, phi, amp, None, spin, ell, None, want_q=False)[0]

    def _still_step(self, state, seg, tau0, tau1, phi, amp, angle, spin, ell, omega):
        """``still_step``: the displacement from tau0 to tau1 in one segment, the orientation at tau1."""
        m = len(state)
        dp = np.empty((m, 3), dtype=F)
        q = np.empty((m, 4), dtype=F)
        pl = _is_planar(state)
        ip = np.nonzero(pl)[0]
        ie = np.nonzero(~pl)[0]
        if ip.size:
            sg = seg[ip]
            t1 = tau1[ip]
            s0, z0, _ = self._segment_interp(sg, tau0[ip], False)
            s1, z1, th1 = self._segment_interp(sg, t1, False)
            plane = self._plane_of(phi[ip])
            ds = (s1 - s0) * amp[ip]
            dp[ip, 0] = ds * plane[0]
            dp[ip, 1] = ds * plane[1]
            dp[ip, 2] = (z1 - z0) * (ell[ip] / self.segment_descent_rate[sg])
            q[ip] = self._planar_orientation(plane, self._planar_theta(angle[ip], th1, t1))
        if ie.size:
            st = state[ie]
            t0, t1 = tau0[ie], tau1[ie]
            sp = spin[ie]
            ph = phi[ie]
            a = amp[ie]
            eps, k = self._eq7_shape(st)
            pt0 = self._eq7_point(ph + sp * t0, a, eps, k)
            pt1 = self._eq7_point(ph + sp * t1, a, eps, k)
            dp[ie, 0] = pt1[0] - pt0[0]
            dp[ie, 1] = pt1[1] - pt0[1]
            dp[ie, 2] = -ell[ie] * (t1 - t0)
            q[ie] = self._eq7_orientation(st, angle[ie, 0], pt1, sp, a, omega[ie])
        return dp, q

    def _still_velocity(self, state, seg, tau, phi, amp, spin, ell, omega):
        out = np.empty((len(state), 3), dtype=F)
        pl = _is_planar(state)
        ip = np.nonzero(pl)[0]
        ie = np.nonzero(~pl)[0]
        if ip.size:
            sg = seg[ip]
            ds, dz, _ = self._segment_interp(sg, tau[ip], True)
            plane = self._plane_of(phi[ip])
            scale_z = ell[ip] / self.segment_descent_rate[sg]
            a = amp[ip]
            w = omega[ip]
            out[ip, 0] = ds * a * plane[0] * w
            out[ip, 1] = ds * a * plane[1] * w
            out[ip, 2] = dz * scale_z * w
        if ie.size:
            eps, k = self._eq7_shape(state[ie])
            sp = spin[ie]
            pt = self._eq7_point(phi[ie] + sp * tau[ie], amp[ie], eps, k)
            w = omega[ie]
            out[ie, 0] = pt[2] * sp * w
            out[ie, 1] = pt[3] * sp * w
            out[ie, 2] = -ell[ie] * w
        return out

    def _still_angular_velocity(self, state, seg, tau, phi, amp, angle, spin, omega):
        """The angular velocity of ``still_eval``: the tilt rate about the plane's normal
        (planar), the heading's turn along Eq. 7's path (TH, PS), none in SD."""
        out = np.zeros((len(state), 3), dtype=F)
        pl = _is_planar(state)
        ip = np.nonzero(pl)[0]
        ie = np.nonzero(~pl & (state != 1))[0]
        if ip.size:
            t = tau[ip]
            _, _, dth = self._segment_interp(seg[ip], t, True)
            window = F(3.0) * self.blend_fraction * PI
            x = t / window
            inside = (x > F(0.0)) & (x < F(1.0))
            dth = np.where(inside, dth - angle[ip, 1] * F(6.0) * x * (F(1.0) - x) / window, dth).astype(F)
            c, sn, _, _ = self._plane_of(phi[ip])
            r = dth * omega[ip]
            out[ip, 0] = -sn * r
            out[ip, 1] = c * r
        if ie.size:
            eps, k = self._eq7_shape(state[ie])
            sp = spin[ie]
            psi = phi[ie] + sp * tau[ie]
            skp = np.sin(k * psi)
            r = F(1.0) + eps * skp
            dr = eps * k * np.cos(k * psi)
            ddr = -eps * k * k * skp
            d = r * r + dr * dr
            with np.errstate(invalid="ignore", divide="ignore"):
                curved = np.where(d < F(1.0e-12), F(0.0), (r * r + F(2.0) * dr * dr - r * ddr) / d)
            turn = np.where(eps == F(0.0), F(1.0), curved)
            # the tangent's length |dP/dpsi| = A_e sqrt(r^2 + r'^2), as the kernel tests the point's (dx, dy)
            ok = amp[ie] * np.sqrt(d) >= F(1.0e-12)
            out[ie, 2] = np.where(ok, turn * sp * omega[ie], F(0.0))
        return out

    # ------------------------------------------------------------------------------------------
    # the search tree and the Markov chain

    def _nearest_class(self, kind, side, key):
        best = np.full(len(kind), -1, dtype=np.int32)
        for (kd, sd), (ids, cent) in self._class_groups.items():
            rows = np.nonzero((kind == kd) & (side == sd))[0]
            if rows.size == 0 or ids.size == 0:
                continue
            for lo in range(0, rows.size, 32768):
                r = rows[lo:lo + 32768]
                dx = cent[None, :, 0] - key[r, 0][:, None]
                dy = cent[None, :, 1] - key[r, 1][:, None]
                d = dx * dx + dy * dy
                j = np.argmin(d, axis=1)
                ok = d[np.arange(r.size), j] < F(1.0e30)
                best[r] = np.where(ok, ids[j], -1)
        return best

    def _chaos_scale(self, u1, u2):
        nrm = np.sqrt(F(-2.0) * np.log(u1 + F(1.0e-7))) * np.cos(F(2.0) * PI * u2)
        return np.clip(np.exp(self.chaos_sigma * nrm), self.chaos_min, self.chaos_max)

    def _markov_next(self, k, state, u):
        base = ((k - 1) * 6 + (state - 1)) * 6
        nxt = k.copy()
        for j in range(6):
            c = (nxt == k) & (j + 1 >= state) & (j + 1 <= k)
            c &= u < self.markov_cdf[np.clip(base + j, 0, 215)]
            nxt[c] = j + 1
        return np.maximum(nxt, state)

    def _initial_state(self, k, u):
        base = (k - 1) * 6
        s = k.copy()
        for j in range(6):
            c = (s == k) & (j + 1 <= k) & (u < self.initial_cdf[np.clip(base + j, 0, 35)])
            s[c] = j + 1
        return s

    def _pick_planar(self, new_state, side, u0, u1, u2, u3):
        """The search tree: kind, scale r, nearest class, member. Returns (segment, r)."""
        kind = np.where((new_state == 2) | ((new_state == 3) & (u0 < self.chaos_tumble_probability)),
                        KIND_TUMBLE, KIND_FLUTTER)
        r = np.ones(len(new_state), dtype=F)
        tc = new_state == 3
        if tc.any():
            r[tc] = self._chaos_scale(u1[tc], u2[tc])
        key = np.stack([side.astype(F) * F(2.0) * self.deviation[new_state] * r, np.full(len(r), -PI, dtype=F)], axis=1)
        c = self._nearest_class(kind, side, key)
        m0 = self.class_member_start[c]
        m1 = self.class_member_start[c + 1]
        cnt = m1 - m0
        pick = np.minimum((u3 * cnt.astype(F)).astype(np.int32), cnt - 1)
        return self.class_members[m0 + pick], r

    # ------------------------------------------------------------------------------------------
    # begin_bodies

    def _begin(self):
        n = self.body_count
        rng = rand_init(np.full(n, self.seed, dtype=np.int64), self.body_id)
        k = self.body_regime.copy()
        rng, u = randf(rng)
        phi = F(2.0) * PI * u
        rng, u = randf(rng)
        side = np.where(u < F(0.5), -1, 1).astype(np.int32)
        rng, u = randf(rng)
        state = self._initial_state(k, u)
        flags = (state | (k << REGIME_SHIFT)).astype(np.int32)
        flags = np.where(side > 0, flags | FLAG_SIDE, flags).astype(np.int32)
        p = self.body_release_position.copy()
        omega = self.body_omega
        ell = self.body_speed / omega
        # the four draws of a splice's search-tree child, then its fifth (the TC side, drawn above
        # here) dropped, as begin_bodies does: the stream every body has always started from
        us = []
        for _ in range(5):
            rng, u = randf(rng)
            us.append(u)
        u0, u1, u2, u3 = us[:4]
        seg = np.full(n, -1, dtype=np.int32)
        amp = np.zeros(n, dtype=F)
        angle = np.zeros((n, 2), dtype=F)
        origin = p.copy()
        phase = phi.copy()
        pl = _is_planar(state)
        ip = np.nonzero(pl)[0]
        ie = np.nonzero(~pl)[0]
        if ip.size:
            sg, r = self._pick_planar(state[ip], side[ip], u0[ip], u1[ip], u2[ip], u3[ip])
            seg[ip] = sg
            amp[ip] = ell[ip] * r
        if ie.size:
            st = state[ie]
            eps, kk = self._eq7_shape(st)
            amp[ie] = self.deviation[st] * ell[ie]
            ox, oy, _, _ = self._eq7_point(phase[ie], amp[ie], eps, kk)
            origin[ie, 0] = p[ie, 0] - ox
            origin[ie, 1] = p[ie, 1] - oy
            angle[ie, 0] = phi[ie]
        spin = side.astype(F)
        tau0 = np.zeros(n, dtype=F)
        q = self._still_pose(state, seg, tau0, origin, phase, amp, angle, spin, ell, omega)[1]
        self.position[:] = p
        self.orientation[:] = q
        self.velocity[:] = 0.0
        self.angular_velocity[:] = 0.0
        self.segment_time[:] = 0.0
        self.segment_index[:] = seg
        self.segment_origin[:] = origin
        self.plane_azimuth[:] = phase
        self.segment_angle[:] = angle
        self.amplitude[:] = amp
        v0 = self._still_velocity(state, seg, tau0, phase, amp, spin, ell, omega)
        self.blend_velocity[:] = -v0
        self.splice_orientation[:] = [0.0, 0.0, 0.0, 1.0]
        self.flags[:] = flags
        self.rng[:] = rng

    # ------------------------------------------------------------------------------------------
    # advance_bodies

    def _wind_grid(self):
        g = self.wind.grid
        if hasattr(g, "numpy"):
            g = g.numpy()
        return np.asarray(g, dtype=F)

    def _wind_cell(self, grid, p):
        """The grid cell above each point: node indices i0, j0, i1, j1 and fractions tx, ty."""
        nx, ny = grid.shape[0], grid.shape[1]
        o = self.wind.origin
        ox, oy = F(o[0]), F(o[1])
        cs = F(self.wind.cell_size)
        fnx, fny = F(nx), F(ny)
        gx = (p[:, 0] - ox) / cs
        gy = (p[:, 1] - oy) / cs
        gx = gx - fnx * np.floor(gx / fnx)
        gy = gy - fny * np.floor(gy / fny)
        fx = np.floor(gx)
        fy = np.floor(gy)
        tx = (gx - fx)[:, None]
        ty = (gy - fy)[:, None]
        i0 = np.mod(fx.astype(np.int64), nx)
        j0 = np.mod(fy.astype(np.int64), ny)
        return i0, j0, (i0 + 1) % nx, (j0 + 1) % ny, tx, ty

    def _bilinear(self, grid, cell):
        i0, j0, i1, j1, tx, ty = cell
        a = (F(1.0) - tx) * grid[i0, j0] + tx * grid[i1, j0]
        b = (F(1.0) - tx) * grid[i0, j1] + tx * grid[i1, j1]
        return (F(1.0) - ty) * a + ty * b

    def _wind_slope(self, grid, cell, v):
        """d/dt of the bilinear wind for points moving with horizontal velocity v[:, :2] (m/s^2)."""
        i0, j0, i1, j1, tx, ty = cell
        cs = F(self.wind.cell_size)
        g00, g10, g01, g11 = grid[i0, j0], grid[i1, j0], grid[i0, j1], grid[i1, j1]
        d_dx = ((F(1.0) - ty) * (g10 - g00) + ty * (g11 - g01)) / cs
        d_dy = (((F(1.0) - tx) * g01 + tx * g11) - ((F(1.0) - tx) * g00 + tx * g10)) / cs
        return d_dx * v[:, 0:1] + d_dy * v[:, 1:2]

    def _sample_wind(self, grid, p):
        return self._bilinear(grid, self._wind_cell(grid, p))

    def _height_scale(self, z):
        h0 = F(self.wind.reference_height)
        z0 = F(self.wind.z0)
        den = np.log(h0 / z0)
        if den <= F(0.0):
            return np.zeros_like(z)
        out = np.zeros_like(z)
        above = z > z0
        out[above] = np.log(z[above] / z0) / den
        return out

    def _height_scale_slope(self, z):
        """d/dz of the height factor (1/m)."""
        h0 = F(self.wind.reference_height)
        z0 = F(self.wind.z0)
        den = np.log(h0 / z0)
        out = np.zeros_like(z)
        if den <= F(0.0):
            return out
        above = z > z0
        out[above] = F(1.0) / (z[above] * den)
        return out

    def _advance(self, substep: int, write_output: bool):
        dt = self.dt
        time_end = F(self.frame * self.substeps + substep + 1) * dt
        flags_all = self.flags
        landed = (flags_all & FLAG_LANDED) != 0
        if write_output:
            self.velocity[landed] = 0.0
            self.angular_velocity[landed] = 0.0
        unrel = ~landed & ((flags_all & FLAG_RELEASED) == 0)
        t_rel_all = self.body_release_time
        active = ~landed & ~(unrel & (time_end <= t_rel_all))
        idx = np.nonzero(active)[0]
        if idx.size == 0:
            return
        m = idx.size
        if m == self.body_count:
            idx = slice(None)  # every body: views instead of gathers (written back in place)
        flags = flags_all[idx]
        step = np.where(unrel[idx], np.minimum(dt, time_end - t_rel_all[idx]), dt).astype(F)
        flags = flags | FLAG_RELEASED
        omega = self.body_omega[idx]
        ell = self.body_speed[idx] / omega
        p0 = self.position[idx]
        tau = self.segment_time[idx]
        seg = self.segment_index[idx]
        origin = self.segment_origin[idx]
        phi = self.plane_azimuth[idx]
        angle = self.segment_angle[idx]
        amp = self.amplitude[idx]
        dv = self.blend_velocity[idx]
        rng = self.rng[idx]
        splice_q = self.splice_orientation[idx]
        state = flags & FLAG_STATE_MASK
        spin = np.where((flags & FLAG_SIDE) != 0, F(1.0), F(-1.0)).astype(F)
        b_tau = self.blend_fraction * PI

        start = np.zeros((m, 3), dtype=F)  # the still-air point at tau, needed only at a splice
        e0 = np.exp(-tau / b_tau)
        tau_new = tau + omega * step
        increment = np.zeros((m, 3), dtype=F)
        spliced = np.zeros(m, dtype=np.int32)
        n = self.n_samples
        cand = np.arange(m)  # bodies that may still be at a boundary (the others keep tau < dur)
        for round_ in range(MAX_SPLICES_PER_STEP):
            st = state[cand]
            sg = seg[cand]
            pl = _is_planar(st)
            dur = np.full(cand.size, PI, dtype=F)
            dur[pl] = self.segment_duration[sg[pl]]
            hit = tau_new[cand] >= dur
            c = cand[hit]
            if c.size == 0:
                break
            cand = c
            st, sg, pl, dur = st[hit], sg[hit], pl[hit], dur[hit]
            if round_ == 0:
                start[c] = self._still_position(st, sg, tau[c], origin[c], phi[c], amp[c], spin[c], ell[c])
            spliced[c] += 1
            org = origin[c]
            ph = phi[c]
            ang = angle[c]
            am = amp[c]
            sp = spin[c]
            el = ell[c]
            om = omega[c]
            dvc = dv[c]
            fl = flags[c]
            rg = rng[c]
            # end of the current segment
            end_p, end_q = self._still_pose(st, sg, dur, org, ph, am, ang, sp, el, om)
            end_v = self._still_velocity(st, sg, dur, ph, am, sp, el, om)
            e_end = np.exp(-dur / b_tau)
            increment[c] = (increment[c] + (end_p - start[c])) + (dvc * (b_tau / om)[:, None]) * (e0[c] - e_end)[:, None]
            v_actual = end_v + dvc * e_end[:, None]
            theta_end = np.zeros(c.size, dtype=F)
            theta_end[pl] = ang[pl, 0] + self.sample_theta[sg[pl] * n + n - 1]
            # one Markov step, then the search tree picks the next segment
            k = (fl >> REGIME_SHIFT) & 7
            rg, u = randf(rg)
            new_state = self._markov_next(k, st, u)
            us = []
            for _d in range(5):
                rg, u = randf(rg)
                us.append(u)
            u0, u1, u2, u3, u4 = us
            side = sp.astype(np.int32)
            side = np.where(new_state == 4, -side, side)
            side = np.where(new_state == 3, np.where(u4 < F(0.5), -1, 1), side).astype(np.int32)
            slerp = np.zeros(c.size, dtype=bool)
            new_pl = _is_planar(new_state)
            # planar next segment
            a_ = np.nonzero(new_pl)[0]
            if a_.size:
                ns = new_state[a_]
                new_seg, r = self._pick_planar(ns, side[a_], u0[a_], u1[a_], u2[a_], u3[a_])
                same = ns == st[a_]
                old = sg[a_]
                # periodic fluttering: the same glide, mirrored; periodic tumbling: the same half-turn
                new_seg = np.where(same & (ns == 4), self.segment_mirror[np.maximum(old, 0)], new_seg)
                new_seg = np.where(same & (ns == 2), old, new_seg).astype(np.int32)
                th0 = self.sample_theta[new_seg * n]
                d = theta_end[a_] - th0
                base = PI * _round_half_away(d / PI)
                tumble = self.segment_kind[new_seg] == KIND_TUMBLE
                na = np.stack([np.where(tumble, d, base), np.where(tumble, F(0.0), d - base)], axis=1).astype(F)
                # the tilt base wrapped to [-2 pi, 2 pi) (the same quaternion), so that it stays small
                na[:, 0] = (na[:, 0] - F(4.0 * PI) * np.floor((na[:, 0] + F(2.0 * PI)) / F(4.0 * PI))).astype(F)
                from_eq7 = ~pl[a_]
                # Eq. 7 (steady descent) -> planar: the plane is along the steady heading
                nph = np.where(from_eq7, ang[a_][:, 0], ph[a_]).astype(F)
                na[from_eq7] = 0.0
                slerp[a_] = from_eq7
                ph[a_] = nph
                ang[a_] = na
                sg[a_] = new_seg
                am[a_] = el[a_] * r
                org[a_] = end_p[a_]
            # Eq. 7 next segment
            b_ = np.nonzero(~new_pl)[0]
            if b_.size:
                ns = new_state[b_]
                eps, kk = self._eq7_shape(ns)
                new_amp = self.deviation[ns] * el[b_]
                from_pl = pl[b_]
                sd = side[b_].astype(F)
                php = ph[b_]
                # enter the circle moving the way the body moves (or along the old plane from rest)
                vh = v_actual[b_, :2]
                moving = np.sqrt(vh[:, 0] * vh[:, 0] + vh[:, 1] * vh[:, 1]) > F(1.0e-6) * (el[b_] * om[b_])
                entry = np.where(moving, np.arctan2(-sd * vh[:, 0], sd * vh[:, 1]), php + HALF_PI * sd)
                goes_on = (php + sp[b_] * dur[b_]).astype(F)  # the phase goes on, wrapped to [-pi, pi) for a whole k
                if self.helical_k == np.floor(self.helical_k):
                    goes_on = (goes_on - F(2.0 * PI) * np.floor((goes_on + F(PI)) / F(2.0 * PI))).astype(F)
                # steady descent -> TH / PS: the tangent along the chord steady descent kept level
                from_sd = (st[b_] == 1) & (ns != 1)
                fresh = ((ang[b_][:, 0] + PI) - (sp[b_] * F(0.5)) * PI).astype(F)
                fresh = (fresh - F(2.0 * PI) * np.floor((fresh + F(PI)) / F(2.0 * PI))).astype(F)
                nph = np.where(from_pl, entry, np.where(from_sd, fresh, goes_on)).astype(F)
                ab = ang[b_]
                ab[from_pl, 0] = php[from_pl]
                ab[from_pl, 1] = 0.0
                ang[b_] = ab
                slerp[b_] = from_pl | (ns != st[b_])
                ox, oy, _, _ = self._eq7_point(nph, new_amp, eps, kk)
                ep = end_p[b_]
                org[b_] = np.stack([ep[:, 0] - ox, ep[:, 1] - oy, ep[:, 2]], axis=1)
                ph[b_] = nph
                am[b_] = new_amp
                sg[b_] = -1
            st = new_state
            sp = side.astype(F)
            fl = (fl - (fl & (FLAG_STATE_MASK | FLAG_SIDE | FLAG_SLERP))) | st
            fl = np.where(side > 0, fl | FLAG_SIDE, fl)
            fl = np.where(slerp, fl | FLAG_SLERP, fl).astype(np.int32)
            sq = splice_q[c]
            if slerp.any():
                # the orientation at the splice as an offset from the new segment's own at its start
                j = np.nonzero(slerp)[0]
                q_start = self._still_pose(st[j], sg[j], np.zeros(j.size, dtype=F), org[j], ph[j], am[j], ang[j],
                                           sp[j], el[j], om[j])[1]
                sq[j] = qmul(quat_inverse(q_start), end_q[j])
            splice_q[c] = sq
            v_start = self._still_velocity(st, sg, np.zeros(c.size, dtype=F), ph, am, sp, el, om)
            dv[c] = v_actual - v_start
            start[c] = end_p
            tau_new[c] = tau_new[c] - dur
            e0[c] = 1.0
            state[c] = st
            seg[c] = sg
            origin[c] = org
            phi[c] = ph
            angle[c] = ang
            amp[c] = am
            spin[c] = sp
            flags[c] = fl
            rng[c] = rg
        q = np.empty((m, 4), dtype=F)
        sp_i = np.nonzero(spliced)[0]
        if sp_i.size:
            end, q_s = self._still_pose(state[sp_i], seg[sp_i], tau_new[sp_i], origin[sp_i], phi[sp_i], amp[sp_i],
                                        angle[sp_i], spin[sp_i], ell[sp_i], omega[sp_i])
            increment[sp_i] = increment[sp_i] + (end - start[sp_i])
            q[sp_i] = q_s
        ns_i = np.nonzero(spliced == 0)[0]
        if ns_i.size == m:
            increment, q = self._still_step(state, seg, tau, tau_new, phi, amp, angle, spin, ell, omega)
        elif ns_i.size:
            increment[ns_i], q[ns_i] = self._still_step(state[ns_i], seg[ns_i], tau[ns_i], tau_new[ns_i], phi[ns_i],
                                                        amp[ns_i], angle[ns_i], spin[ns_i], ell[ns_i], omega[ns_i])
        e1 = np.exp(-tau_new / b_tau)
        increment = increment + (dv * (b_tau / omega)[:, None]) * (e0 - e1)[:, None]

        w_still = None
        v_still = None  # the still-air velocity plus the splice blend's, at the frame time
        if write_output:
            w_still = self._still_angular_velocity(state, seg, tau_new, phi, amp, angle, spin, omega)
            v_still = self._still_velocity(state, seg, tau_new, phi, amp, spin, ell, omega) + dv * e1[:, None]
        sl = np.nonzero((flags & FLAG_SLERP) != 0)[0]
        if sl.size:
            x = tau_new[sl] / (F(3.0) * b_tau)
            done = x >= F(1.0)
            flags[sl[done]] = flags[sl[done]] & ~FLAG_SLERP
            go = sl[~done]
            if go.size:
                # the splice offset turning out about its fixed axis over the blend window
                xg = x[~done]
                rv = rotation_vector(splice_q[go])
                q_seg = q[go]
                q[go] = qmul(q_seg, rotation_quat(rv * (F(1.0) - _smoothstep(xg))[:, None]))
                if write_output:
                    rate = F(6.0) * xg * (F(1.0) - xg) * omega[go] / (F(3.0) * b_tau)
                    w_still[go] = w_still[go] - quat_rotate(q_seg, rv) * rate[:, None]

        # wind (Sect. 6.2)
        u = None
        if self.wind is not None:
            now = np.asarray(self.wind_now.numpy() if hasattr(self.wind_now, "numpy") else self.wind_now, dtype=F)
            nxt = self._wind_grid()
            cell = self._wind_cell(now, p0)
            g_now = self._bilinear(now, cell)
            g_next = self._bilinear(nxt, cell)
            u_grid = g_now
            w_next = F(substep) / F(self.substeps)
            if w_next > F(0.0):
                u_grid = g_now * (F(1.0) - w_next) + g_next * w_next
            hs = self._height_scale(p0[:, 2])[:, None]
            u_target = u_grid * hs
            u = u_target
            if self.response_time > F(0.0):
                a = F(1.0) - np.exp(-step / self.response_time)
                wv = self.wind_velocity[idx]
                u = wv + (u - wv) * a[:, None]
                self.wind_velocity[idx] = u
            increment = increment + u * step[:, None]
            mean_speed = F(self.wind.mean_speed)
            if mean_speed > F(0.0) and self.noise_amplitude != F(0.0):
                hl = np.sqrt(u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1])
                ok = np.nonzero(hl > F(1.0e-9))[0]
                if ok.size:
                    uh = u[ok]
                    h = hl[ok]
                    axis = np.stack([-(uh[:, 1] / h), uh[:, 0] / h, np.zeros(ok.size, dtype=F)], axis=1)
                    ug = u_grid[ok]
                    ulen = np.sqrt(ug[:, 0] * ug[:, 0] + ug[:, 1] * ug[:, 1] + ug[:, 2] * ug[:, 2])
                    noise = np.minimum(ulen / mean_speed, F(1.0))
                    theta = self.noise_amplitude * noise
                    q_noise = quat_from_axis_angle(axis, theta)
                    q[ok] = qmul(q_noise, q[ok])
                    if w_still is not None:
                        # the tilt's own rate along the body's path, plus the still-air rate turned
                        v_body = (v_still + u)[ok]
                        c_ok = tuple(x[ok] for x in cell)
                        ug_rate = ((g_next - g_now)[ok] / (self.dt * F(self.substeps))
                                   + self._wind_slope(now, c_ok, v_body) * (F(1.0) - w_next)
                                   + self._wind_slope(nxt, c_ok, v_body) * w_next)
                        if self.response_time > F(0.0):
                            u_rate = (u_target[ok] - uh) / self.response_time
                        else:
                            u_rate = ug_rate * hs[ok] + ug * (self._height_scale_slope(p0[ok, 2]) * v_body[:, 2])[:, None]
                        theta_rate = np.zeros(ok.size, dtype=F)
                        m = (ulen < mean_speed) & (ulen > F(0.0))
                        theta_rate[m] = (self.noise_amplitude * np.sum(ug[m] * ug_rate[m], axis=1)
                                         / (ulen[m] * mean_speed))
                        h_dir = np.stack([uh[:, 0] / h, uh[:, 1] / h, np.zeros(ok.size, dtype=F)], axis=1)
                        h_rate = np.stack([u_rate[:, 0], u_rate[:, 1], np.zeros(ok.size, dtype=F)], axis=1)
                        dir_rate = (h_rate - h_dir * np.sum(h_dir * h_rate, axis=1)[:, None]) / h[:, None]
                        axis_rate = np.stack([-dir_rate[:, 1], dir_rate[:, 0], np.zeros(ok.size, dtype=F)], axis=1)
                        w_still[ok] = (axis * theta_rate[:, None] + axis_rate * np.sin(theta)[:, None]
                                       + np.cross(axis, axis_rate) * (F(1.0) - np.cos(theta))[:, None]
                                       + quat_rotate(q_noise, w_still[ok]))

        p1 = p0 + increment
        down = np.nonzero(p1[:, 2] <= self.ground_height)[0]
        if down.size:
            p1[down, 2] = self.ground_height
            ex = np.zeros((down.size, 3), dtype=F)
            ex[:, 0] = 1.0
            span = quat_rotate(q[down], ex)
            q[down] = yaw(np.arctan2(span[:, 1], span[:, 0]))
            flags[down] |= FLAG_LANDED
        if write_output:
            # the instantaneous velocity at the frame time: still-air path, splice blend and wind
            v_out = v_still
            if u is not None:
                v_out = v_out + u
            v_out[(flags & FLAG_LANDED) != 0] = 0.0
            self.velocity[idx] = v_out
            w_still[(flags & FLAG_LANDED) != 0] = 0.0
            self.angular_velocity[idx] = w_still
        self.position[idx] = p1
        self.orientation[idx] = q
        self.segment_time[idx] = tau_new
        self.flags[idx] = flags
        sp_i = np.nonzero(spliced)[0]
        if sp_i.size:
            j = sp_i if isinstance(idx, slice) else idx[sp_i]
            self.segment_index[j] = seg[sp_i]
            self.segment_origin[j] = origin[sp_i]
            self.plane_azimuth[j] = phi[sp_i]
            self.segment_angle[j] = angle[sp_i]
            self.amplitude[j] = amp[sp_i]
            self.blend_velocity[j] = dv[sp_i]
            self.rng[j] = rng[sp_i]
            self.segment_count[j] += spliced[sp_i]
            self.splice_orientation[j] = splice_q[sp_i]

    def step(self) -> None:
        """Advance one frame (``substeps`` steps), like :meth:`lightfall.simulator.Simulator.step`."""
        with np.errstate(over="ignore"):
            for k in range(self.substeps):
                self._advance(k, k == self.substeps - 1)
        self.frame += 1
        if self.wind is not None and self.update_wind:
            self.wind_now = np.array(self._wind_grid(), copy=True)
            if hasattr(self.wind, "advance"):
                self.wind.advance(1.0 / self.fps)  # the grid of the next frame's end, as the Simulator
            else:
                self.wind.update(self.time + 1.0 / self.fps)

    def run(self, frames: int) -> None:
        for _ in range(frames):
            self.step()
