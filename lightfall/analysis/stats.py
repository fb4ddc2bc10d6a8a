"""Motion statistics of a written animation: what a VFX supervisor sees in it (``lightfall stats``).

Pure numpy over the tracks of one emitter's bodies (:class:`Tracks`; :mod:`lightfall.analysis.reader`
reads them from a USD file). Everything is in the simulator's frame: z up, metres, seconds,
radians inside; the reported numbers carry their unit (``%`` for a coefficient of variation,
``deg`` for angles, ``mm`` for the lowest outline point, SI otherwise).

Release, landing, airborne frames
---------------------------------
A body is *released* at its first visible frame (t_rel, z_rel: time and height there; bodies
never visible are left out of everything). Its *release point* is where it waited hidden the
frame before (unreleased bodies wait at their start point), or its first position when it is
visible from the first frame. It has *landed* once it is at rest for good: from its
landing frame f_land to the last frame its speed is <= ``REST_SPEED`` (when velocities are given)
and it moves <= ``REST_STEP`` from frame to frame (without velocities it must also still be there
one frame later, so a body that arrives at the very last frame is not counted as landed), and at
f_land it is at its lowest height (within ``LOWEST_TOLERANCE``). The landing time t_land is
the frame before f_land plus the time its vertical speed there needs to cover the remaining drop
to the resting height (clipped to that frame interval), so it is not quantised to frames.
A landed body *touches down* at f_touch, the first frame from its release on at which its lowest
outline vertex is within ``TOUCH_TOLERANCE`` of where it rests (its lowest vertex at f_land; with
no outline, its reference point); t_touch is refined within the frame as t_land is. Between
touchdown and rest it settles on the ground. *Airborne frames* are f_rel <= f < f_touch (to the
last frame for bodies that never land).

Metrics (per emitter; ``n`` says how many bodies each number is over)
--------------------------------------------------------------------
- ``descent_speed`` (m/s) per body: (z_rel - z_end) / (t_end - t_rel), where end is the
  touchdown (z at f_touch, t_touch) or, for a body still airborne, the last frame. Mean and CV (std / mean,
  between bodies, %). The CV of the bodies' chord is given beside it (``chord_cv``): for identical
  bodies it is 0 and the descent CV is the motion's own variety.
- ``sideways_speed`` (m/s) per body: the mean horizontal speed over its airborne frames;
  ``sideways_ratio`` = that over its descent speed (p95 over bodies, and the share above 1).
- Lateral oscillation: the body's horizontal positions over its airborne frames minus their
  least-squares linear trend in time (a steady drift or glide), projected on the residual's
  principal axis, give a signal s(t). Its turning points are found with hysteresis: a maximum
  (minimum) is confirmed once s has come back from it by h = max(0.25 sqrt(2) std(s),
  0.05 chord); a turning point's time and value are refined by a parabola through the three
  frames around it. A *cycle period* is the time between every second turning point (t_{k+2} -
  t_k), a *half-swing amplitude* |s_{k+1} - s_k| / 2. ``period`` (s) and ``amplitude`` (m): the
  mean over bodies of each body's mean, with the CV between bodies (of those means) and the CV
  between cycles (each body's own CV over its cycles, mean over bodies with >= 2 cycles). A
  body falling on a circle of radius r gives period = the circle's period and amplitude r.
- ``rotation_rate`` (rad/s) per body: the median over airborne frames of |angular velocity| (from
  the file, else from successive orientations); ``rotation_ratio`` = that over 0.7 U / L, the
  autorotation rate of a plate (U the body's descent speed, L its chord): mean, median and p95.
  ``rotation_aliased`` (%): the share of bodies whose median rate is above a quarter turn a frame:
  at that frame rate their rotation, tumbling period and landing turn are aliased.
- ``tilt`` (deg): the angle of the body normal (the prototype's thinnest axis) from vertical, 0
  (flat) to 90 (edge on), over airborne frames: the mean over bodies of each body's median; the
  mean and the minimum over bodies of each body's std over its fall, and of its *robust* std
  (1.4826 x the median absolute deviation: a bank locked at one angle for more than half of the
  fall gives 0, whatever the fall did before); and the share of bodies whose robust std is
  >= 3 deg.
- ``phase_coherence``: bodies whose release points coincide to 1 mm (rounded to a 1 mm grid)
  form a same-point group (groups of >= 2). For the largest group, with P the median of its
  members' oscillation periods, the phase of a body at time t_rel + kP is the direction of its
  horizontal velocity minus its drift (the trend's slope), linearly interpolated between frames;
  the coherence is |mean exp(i phase)| over the group's bodies still airborne then, for k = 1, 2,
  4: 1 for bodies moving in step, about sqrt(pi / (4 n)) for n independent random phases.
  Copies of one motion turned about the vertical (each its own heading) have different
  directions, so they are not coherent here although they move in step; their lockstep shows in
  the descent speed CV and the landing time spread.
- ``landing_time_spread`` (%): the CV of the airborne times t_touch - t_rel of landed bodies
  (``airborne_time``, s, their mean; ``settle_time``, s, the mean of t_land - t_touch).
- ``landing_scatter`` (m): for the largest same-point group, the std of its landed bodies'
  rest points per horizontal axis, the mean of the two (a dropped coin's target spread).
- ``landing_turn`` (deg per frame): per landed body, the largest rotation angle between two
  consecutive frames of its landing: the frames after touchdown up to rest, or, where it comes
  to rest in the touchdown frame itself, that one step (a one-frame snap); p95 and maximum over
  bodies. Flight rotation before touchdown is not counted (a body that turns more than ~90 deg a
  frame in flight is aliased at that frame rate, see ``rotation_aliased``). ``landing_snap`` (deg): the
  rotation angle of the arrival step alone (the frame before f_land to f_land), p95;
  ``landing_plane_snap`` (deg): the angle between the body's plane before and at arrival (the
  normals' angle, sign ignored: a flip of a two-sided plate is not seen), p95.
- ``lowest_outline`` (mm): per body, the minimum over its visible frames of the height of its
  lowest prototype outline vertex (after scale and rotation) above the rest plane; the minimum over
  bodies (negative: below the ground) and the share of bodies ever more than 5 mm below. The rest
  plane is the ground height when given, else the median resting height of landed bodies.
- ``heading_change`` (deg) per body: the heading of its horizontal displacement over one of its
  oscillation periods (its mean; 0.5 s without one), x(t + P) - x(t) with positions linear
  between frames, so that the swing cancels and the drift remains, over its airborne frames;
  that direction is unwrapped over the times where the displacement's speed is above
  max(1 mm/s, 0.2 x the body's median horizontal speed), and the change is the largest minus the
  smallest of that angle. Bodies without such a drift (a pure flutter or helix in still air)
  have no heading and are not counted. The median over bodies and the share of bodies turning by
  more than 60 deg.
- ``cloud_spread`` at 0.5, 1 and 3 s after the emitter's first release (the nearest frame): the
  std of the heights (m) and the horizontal radius (RMS distance from the horizontal centroid, m)
  of the bodies airborne then, and the ratio of the height std at 3 s to that at 0.5 s.
- The beginning of the fall (from the frame a body leaves its release point: the last frame
  there, t_0): ``first_drop`` (mm), its drop from t_0 to t_0 + 0.1 s (linear between frames),
  median and max over bodies (free fall: 49 mm); ``launch_apex`` (m), the highest point above
  the release point over its airborne frames, median and p90; ``wind_response_time`` (s): the
  time after t_0 at which the bodies' mean horizontal velocity (at equal times since t_0) first
  reaches 1 - 1/e of its mean from 1 s after t_0 on, along that mean's direction (none when
  that mean is below 0.1 m/s: no wind to follow).
- Regime mix (``regime_*``, % of airborne frames), each frame classed from the written
  orientation and velocity alone: *tumbling* where the body turns over (the up component of its
  normal changes sign) and does so again within ``TUMBLE_GAP`` s, the frames between two such
  flips (a lone flip: ``LONE_FLIP`` s either side); else *helical* where, over +-``HELIX_WINDOW``
  s, its horizontal velocity turns one way by >= ``HELIX_TURN`` deg without dropping below
  ``HELIX_MIN_SPEED`` of its median there; else *fluttering* where in that window the horizontal
  velocity's component along its main axis changes sign. ``regime_switching`` (%): the bodies
  that both tumble and flutter for >= 10 % of their airborne frames.
- ``lateral_autocorrelation_5p``: per body with an oscillation period P (above), the largest
  normalised autocorrelation of its horizontal velocity less its mean within P / 2 of a lag of
  5 P, the mean over bodies that fall that long (a periodic motion gives about 1, a chaotic one
  decays towards 0).
- ``pops``: airborne frames whose rotation (the angle between a body's consecutive
  orientations) exceeds ``POP_FACTOR`` x the median of its ``2 POP_SIDE`` neighbours plus
  ``POP_MARGIN`` deg; their count and the rate per body-second. Meaningful at frame rates well
  above the motion's (240 fps and up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, Delaunay, cKDTree

#: Speed (m/s) at or below which a body counts as at rest.
REST_SPEED = 1.0e-6
#: Frame-to-frame movement (m) at or below which a body counts as at rest.
REST_STEP = 1.0e-6
#: How far above its lowest height (m) a body at rest may be and still count as landed.
LOWEST_TOLERANCE = 1.0e-4
#: A body has touched down once its lowest outline vertex is this close (m) to where it rests.
TOUCH_TOLERANCE = 1e-3

#: The autorotation rate of a plate is AUTOROTATION * U / L (rad/s): U descent speed, L chord.
AUTOROTATION = 0.7
#: Release positions closer than this (m, a grid of this pitch) make a same-point group.
SAME_POINT = 1.0e-3
#: Periods after release at which the phase coherence of a same-point group is measured.
COHERENCE_PERIODS = (1, 2, 4)
#: Displacement window (s) whose heading is followed, for bodies without an oscillation period.
HEADING_WINDOW = 0.5
#: A heading change above this (deg) counts as a turn.
HEADING_TURN = 60.0
#: Times (s) after the first release at which the cloud's spread is measured.
CLOUD_TIMES = (0.5, 1.0, 3.0)
#: A per-body robust tilt std of at least this (deg) counts as a varied bank.
TILT_STD_VARIED = 3.0
#: An outline point more than this (m) below the rest plane counts as sinking into the ground.
SINK_DEPTH = 5.0e-3
#: Regime mix (see the module docstring): flips of the normal this close (s) are one tumble, a
#: lone flip is tumbling this long (s) either side; the helical window (s either side), turn (deg)
#: and least speed (of the window's median).
TUMBLE_GAP = 0.6
LONE_FLIP = 0.1
HELIX_WINDOW = 0.25
HELIX_TURN = 270.0
HELIX_MIN_SPEED = 0.3
#: A body both tumbles and flutters when each takes at least this share of its airborne frames.
SWITCH_SHARE = 0.1
#: Periods of lag at which the lateral velocity's autocorrelation is reported.
AUTOCORRELATION_PERIODS = 5
#: Pops: a frame's rotation above POP_FACTOR x the median of POP_SIDE neighbours each side + POP_MARGIN deg.
POP_FACTOR = 3.0
POP_SIDE = 5
POP_MARGIN = 1.0


@dataclass
class Tracks:
    """One emitter's N bodies at F frames, in the simulator's frame (z up, SI units)."""

    #: Emitter name (the PointInstancer's prim name).
    name: str
    #: Frame times (F,), s, increasing.
    times: np.ndarray
    #: Body positions (F, N, 3), m.
    position: np.ndarray
    #: Body orientations (F, N, 4), xyzw unit quaternions (body frame to world).
    orientation: np.ndarray
    #: Whether each body is visible (released) at each frame (F, N) bool.
    visible: np.ndarray
    #: Per-body scale of its prototype along the body axes x, y, z (N, 3), m per prototype unit.
    scale: np.ndarray
    #: Each prototype's outline (vertices) in the body frame (M_p, 3), prototype units: a body's
    #: outline in metres is ``outlines[proto_index[i]] * scale[i]``.
    outlines: list = field(default_factory=list)
    #: Per-body prototype index (N,) int; None for all 0.
    proto_index: np.ndarray | None = None
    #: Body velocities (F, N, 3), m/s; None to difference the positions.
    velocity: np.ndarray | None = None
    #: Body angular velocities (F, N, 3), rad/s, world frame; None to difference orientations.
    angular_velocity: np.ndarray | None = None
    #: Bodies of the emitter when these N are a sample of them; None when they are all.
    total: int | None = None

    @property
    def count(self) -> int:
        """Number of bodies N."""
        return self.position.shape[1]


@dataclass
class Metric:
    """One reported number."""

    key: str
    label: str
    value: float | None
    unit: str
    #: How many bodies (or groups, frames) the number is over.
    n: int


# ----------------------------------------------------------------------------------------------
# geometry


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by xyzw unit quaternions q (..., 4)."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotation_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (rad) of the rotation between xyzw unit quaternions a and b (..., 4), in [0, pi]."""
    d = np.abs(np.sum(a * b, axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def body_extent(tr: Tracks) -> np.ndarray:
    """Per body, the extent of its scaled outline along the body axes x, y, z (N, 3), m."""
    ext = np.array([np.ptp(np.asarray(o, dtype=np.float64), axis=0) for o in tr.outlines])
    return ext[_proto_index(tr)] * np.abs(np.asarray(tr.scale, dtype=np.float64))


def body_geometry(tr: Tracks) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per body: its chord L (N,) m (the smaller in-plane extent of its scaled outline), its
    length (N,) m (the larger) and its thin axis (N,) int (0, 1, 2: the body axis along which
    the scaled outline is thinnest, the normal of a plate)."""
    e = body_extent(tr)
    order = np.sort(e, axis=1)
    return order[:, 1], order[:, 2], np.argmin(e, axis=1)


def _proto_index(tr: Tracks) -> np.ndarray:
    return np.zeros(tr.count, dtype=np.int64) if tr.proto_index is None else np.asarray(tr.proto_index, dtype=np.int64)


def z_row(q: np.ndarray) -> np.ndarray:
    """The third row of the rotation matrices of xyzw unit quaternions q (..., 4): the world z of
    R v is z_row . v."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)


def lowest_outline_heights(tr: Tracks, chunk: int = 64) -> np.ndarray:
    """Height (F, N), m, of each body's lowest outline vertex at each frame (z of the scaled,
    rotated prototype outline plus the body's position)."""
    F, N = tr.visible.shape
    pidx = _proto_index(tr)
    scale = np.asarray(tr.scale, dtype=np.float64)
    out = np.empty((F, N))
    q = tr.orientation
    for p, outline in enumerate(tr.outlines):
        sel = np.flatnonzero(pidx == p)
        if not len(sel):
            continue
        pts = np.asarray(outline, dtype=np.float64)
        for a in range(0, F, chunk):
            low = np.min((z_row(q[a:a + chunk, sel]) * scale[sel]) @ pts.T, axis=-1)
            out[a:a + chunk, sel] = tr.position[a:a + chunk, sel, 2] + low
    return out


# ----------------------------------------------------------------------------------------------
# release and landing


@dataclass
class Events:
    """Release and landing of every body (see the module docstring)."""

    released: np.ndarray  # (N,) bool
    f_rel: np.ndarray  # (N,) int, first visible frame
    t_rel: np.ndarray  # (N,) s
    landed: np.ndarray  # (N,) bool
    f_land: np.ndarray  # (N,) int, landing frame (at rest from it on); F for bodies not landed
    t_land: np.ndarray  # (N,) s, nan for bodies not landed
    f_end: np.ndarray  # (N,) int, one past the last airborne frame (the touchdown frame if landed)
    velocity: np.ndarray  # (F, N, 3) m/s, from the file or differenced
    start: np.ndarray  # (N, 3) m, the release point (see :func:`events`)
    f_touch: np.ndarray = None  # (N,) int, touchdown frame (<= f_land); F for bodies not landed
    t_touch: np.ndarray = None  # (N,) s, nan for bodies not landed
    low: np.ndarray | None = None  # (F, N) m, lowest outline vertex heights (None without outlines)


def _velocity(tr: Tracks) -> np.ndarray:
    if tr.velocity is not None:
        return np.asarray(tr.velocity, dtype=np.float64)
    if len(tr.times) < 2:
        return np.zeros(tr.position.shape)
    return np.gradient(np.asarray(tr.position, dtype=np.float64), tr.times, axis=0)


def events(tr: Tracks) -> Events:
    """Release and landing frames and times of every body, and its release point: where it
    waited hidden the frame before it appeared (unreleased bodies wait at their start point),
    or its first visible position when it was visible from the first frame."""
    t = np.asarray(tr.times, dtype=np.float64)
    F, N = tr.visible.shape
    vis = np.asarray(tr.visible, dtype=bool)
    pos = np.asarray(tr.position, dtype=np.float64)
    vel = _velocity(tr)
    released = vis.any(axis=0)
    f_rel = np.where(released, np.argmax(vis, axis=0), F)
    step = np.zeros((F, N))
    if F > 1:
        step[:-1] = np.linalg.norm(pos[1:] - pos[:-1], axis=2)
    rest = vis & (step <= REST_STEP)
    if tr.velocity is not None:
        rest &= np.linalg.norm(vel, axis=2) <= REST_SPEED
    elif F > 1:
        rest[-1] = rest[-2]  # still there one frame later: confirmed only before the last frame
    else:
        rest[:] = False
    # the trailing run of rest frames: rest from f on, to the end
    tail = np.flip(np.logical_and.accumulate(np.flip(rest, 0), axis=0), 0)
    landed = released & tail[-1] if F else np.zeros(N, dtype=bool)
    f_land = np.where(landed, np.argmax(tail, axis=0), F)
    idx = np.arange(N)
    if landed.any():
        zmin = np.min(np.where(vis, pos[..., 2], np.inf), axis=0)
        z_at = pos[np.minimum(f_land, F - 1), idx, 2]
        landed &= (z_at <= zmin + LOWEST_TOLERANCE) & (f_land >= f_rel)
        f_land = np.where(landed, f_land, F)
    t_land = np.full(N, np.nan)
    li = np.flatnonzero(landed)
    f = f_land[li]
    moved = f > f_rel[li]  # else at rest from its release: it lands there
    t_land[li] = t[np.minimum(f, F - 1)]
    li, f = li[moved], f[moved]
    # from the frame before: the remaining drop at that frame's vertical speed, within the frame
    drop = pos[f - 1, li, 2] - pos[f, li, 2]
    vz = -vel[f - 1, li, 2]
    dt = t[f] - t[f - 1]
    t_land[li] = t[f - 1] + np.where(vz > 0, np.minimum(drop / np.where(vz > 0, vz, 1.0), dt), dt)
    # touchdown: the first frame from release on with the lowest outline vertex where it rests
    f_touch = f_land.copy()
    t_touch = t_land.copy()
    outline_low = lowest_outline_heights(tr) if tr.outlines else None
    li = np.flatnonzero(landed & (f_land > f_rel))
    if len(li):
        low = outline_low if outline_low is not None else pos[..., 2]
        rest_low = low[f_land[li], li]
        near = (low[:, li] <= rest_low[None] + TOUCH_TOLERANCE) & (np.arange(F)[:, None] >= f_rel[li][None])
        f = np.argmax(near, axis=0)
        f_touch[li] = f
        t_touch[li] = t[f]
        m = f > f_rel[li]
        lm, fm = li[m], f[m]
        drop = low[fm - 1, lm] - low[fm, lm]
        vz = -vel[fm - 1, lm, 2]
        dt = t[fm] - t[fm - 1]
        t_touch[lm] = t[fm - 1] + np.where(vz > 0, np.minimum(drop / np.where(vz > 0, vz, 1.0), dt), dt)
    f_end = np.where(landed, f_touch, np.where(released, F, 0))
    start = pos[np.clip(np.where(f_rel > 0, f_rel - 1, f_rel), 0, max(F - 1, 0)), idx] if F else np.zeros((N, 3))
    return Events(released, f_rel, np.where(released, t[np.minimum(f_rel, F - 1)], np.nan), landed, f_land,
                  t_land, f_end, vel, start, f_touch, t_touch, outline_low)


def rest_height(tr_list: list[Tracks], ev_list: list[Events]) -> float | None:
    """The median resting height (m) of every landed body of the emitters, None if none landed."""
    z = [tr.position[ev.f_land[ev.landed], np.flatnonzero(ev.landed), 2] for tr, ev in zip(tr_list, ev_list)]
    z = np.concatenate(z) if z else np.zeros(0)
    return float(np.median(z)) if len(z) else None


# ----------------------------------------------------------------------------------------------
# per-body signals


@dataclass
class Oscillation:
    """A body's lateral oscillation (see the module docstring)."""

    turn_times: np.ndarray  # turning-point times, s
    turn_values: np.ndarray  # s at the turning points, m
    drift: np.ndarray  # (2,) the horizontal trend's slope, m/s

    @property
    def periods(self) -> np.ndarray:
        """Full-cycle periods t_{k+2} - t_k, s."""
        return self.turn_times[2:] - self.turn_times[:-2]

    @property
    def amplitudes(self) -> np.ndarray:
        """Half-swing amplitudes |s_{k+1} - s_k| / 2, m."""
        return np.abs(np.diff(self.turn_values)) / 2.0


def turning_points(s: np.ndarray, h: float) -> list[int]:
    """Indices of the confirmed interior extrema of s with hysteresis h (an extremum counts once
    s has come back from it by h; the start and an unconfirmed last extremum do not count)."""
    out = []
    direction = 0  # +1 rising (tracking a maximum), -1 falling (tracking a minimum)
    hi = lo = 0
    for i in range(1, len(s)):
        v = s[i]
        if direction == 0:
            if v > s[hi]:
                hi = i
            if v < s[lo]:
                lo = i
            if s[hi] - s[lo] >= h:
                direction = 1 if hi > lo else -1
        elif direction > 0:
            if v > s[hi]:
                hi = i
            elif s[hi] - v >= h:
                out.append(hi)
                direction, lo = -1, i
        else:
            if v < s[lo]:
                lo = i
            elif v - s[lo] >= h:
                out.append(lo)
                direction, hi = 1, i
    return out


def oscillation(t: np.ndarray, xy: np.ndarray, chord: float) -> Oscillation:
    """The lateral oscillation of horizontal positions xy (n, 2), m, at times t (n,), s."""
    n = len(t)
    if n < 3:
        return Oscillation(np.zeros(0), np.zeros(0), np.zeros(2))
    A = np.column_stack([np.ones(n), t - t[0]])
    coef, *_ = np.linalg.lstsq(A, xy, rcond=None)
    r = xy - A @ coef
    _, _, vt = np.linalg.svd(r, full_matrices=False)
    s = r @ vt[0]
    h = max(0.25 * math.sqrt(2.0) * float(np.std(s)), 0.05 * chord)
    idx = np.array([i for i in turning_points(s, h) if 0 < i < n - 1], dtype=np.int64)
    if not len(idx):
        return Oscillation(np.zeros(0), np.zeros(0), coef[1])
    # a parabola through the three frames around each turning point: its vertex
    a, b, c = s[idx - 1], s[idx], s[idx + 1]
    den = a - 2 * b + c
    d = np.clip(np.divide(0.5 * (a - c), den, out=np.zeros_like(den), where=den != 0), -0.5, 0.5)
    times = t[idx] + d * 0.5 * (t[idx + 1] - t[idx - 1])
    return Oscillation(times, b - 0.25 * (a - c) * d, coef[1])


def heading_change(t: np.ndarray, xy: np.ndarray, window: float = HEADING_WINDOW) -> float | None:
    """Largest change (deg) of the heading of the displacement over ``window`` (s), xy(t + window)
    - xy(t), of horizontal positions xy (n, 2), m, at times t (n,), s (linear between frames);
    None when fewer than two displacements are fast enough to have a heading."""
    n = len(t)
    if n < 2 or not window > 0 or t[-1] - t[0] < window:
        return None
    ts = t[t + window <= t[-1] + 1e-9]
    ahead = np.column_stack([np.interp(ts + window, t, xy[:, k]) for k in (0, 1)])
    d = ahead - xy[:len(ts)]
    speed = np.linalg.norm(d, axis=1) / window
    raw = np.linalg.norm(np.diff(xy, axis=0), axis=1) / np.diff(t)
    keep = speed > max(1.0e-3, 0.2 * float(np.median(raw)))
    if keep.sum() < 2:
        return None
    ang = np.unwrap(np.arctan2(d[keep, 1], d[keep, 0]))
    return math.degrees(float(np.ptp(ang)))


def robust_std(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of x from its median: the std of a normal sample,
    0 when more than half of x has one value."""
    return 1.4826 * float(np.median(np.abs(x - np.median(x))))


def _angular_speed(tr: Tracks) -> np.ndarray:
    """|angular velocity| (F, N), rad/s: from the file, else from successive orientations."""
    if tr.angular_velocity is not None:
        return np.linalg.norm(np.asarray(tr.angular_velocity, dtype=np.float64), axis=2)
    q = np.asarray(tr.orientation, dtype=np.float64)
    F = len(tr.times)
    out = np.zeros(q.shape[:2])
    if F > 1:
        rate = rotation_angle(q[1:], q[:-1]) / np.diff(tr.times)[:, None]
        out[1:] = rate
        out[0] = rate[0]
    return out


# ----------------------------------------------------------------------------------------------
# the metrics


def _cv(x) -> float | None:
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2 or not np.mean(x) > 0:
        return None
    return 100.0 * float(np.std(x) / np.mean(x))


def _mean(x) -> float | None:
    return float(np.mean(x)) if len(x) else None


def _pct(x, q) -> float | None:
    return float(np.percentile(x, q)) if len(x) else None


def _share(mask) -> float | None:
    return 100.0 * float(np.mean(mask)) if len(mask) else None


@dataclass
class EmitterView:
    """What every metric of one emitter reads: its tracks, events and the per-body quantities
    over the airborne frames (computed once by :func:`emitter_view`; NaN where a body has none)."""

    tr: Tracks
    ev: Events
    #: Frame times (F,), s.
    t: np.ndarray
    #: Positions (F, N, 3), m, float64.
    pos: np.ndarray
    #: Per body: chord (N,), m; thin axis (N,) int (see :func:`body_geometry`).
    chord: np.ndarray
    thin: np.ndarray
    #: Indices of the released bodies.
    rel: np.ndarray
    #: Rest plane height (m) for the lowest outline point; None to skip that metric.
    rest: float | None
    #: Per body: descent speed (m/s), mean sideways speed (m/s), median rotation rate (rad/s),
    #: median tilt, tilt std and robust tilt std (deg), heading change (deg).
    U: np.ndarray
    side: np.ndarray
    rot: np.ndarray
    tilt_mean: np.ndarray
    tilt_std: np.ndarray
    tilt_rob: np.ndarray
    heading: np.ndarray
    #: Lateral oscillation of each released body with airborne frames, by index.
    oscs: dict
    #: Same-point groups (see :func:`_same_point_groups`) and the largest of them.
    groups: list
    group: np.ndarray

    @property
    def frames(self) -> int:
        return len(self.t)


def emitter_view(tr: Tracks, rest: float | None, ev: Events) -> EmitterView:
    """Per-body quantities of one emitter over its airborne frames (see the module docstring)."""
    t = np.asarray(tr.times, dtype=np.float64)
    F, N = tr.visible.shape
    pos = np.asarray(tr.position, dtype=np.float64)
    chord, _, thin = body_geometry(tr)
    wabs = _angular_speed(tr)
    rel = np.flatnonzero(ev.released)
    U, side, rot, tilt_mean, tilt_std, tilt_rob, heading = (np.full(N, np.nan) for _ in range(7))
    oscs: dict[int, Oscillation] = {}
    # tilt (deg) of every body at every frame: the world z of its normal is z_row[thin]
    tilt_all = np.degrees(np.arccos(np.clip(np.abs(np.take_along_axis(
        z_row(tr.orientation), thin[None, :, None], axis=2)[..., 0]), 0.0, 1.0)))
    for i in rel:
        a, b = ev.f_rel[i], ev.f_end[i]
        if ev.landed[i]:
            z_end, t_end = pos[ev.f_touch[i], i, 2], ev.t_touch[i]
        else:
            z_end, t_end = pos[F - 1, i, 2], t[F - 1]
        if t_end > ev.t_rel[i]:
            U[i] = (pos[a, i, 2] - z_end) / (t_end - ev.t_rel[i])
        if b - a < 1:
            continue
        ts = t[a:b]
        vh = ev.velocity[a:b, i, :2]
        side[i] = np.mean(np.linalg.norm(vh, axis=1))
        rot[i] = np.median(wabs[a:b, i])
        tilt = tilt_all[a:b, i]
        tilt_mean[i] = np.median(tilt)
        if b - a >= 2:
            tilt_std[i] = np.std(tilt)
            tilt_rob[i] = robust_std(tilt)
        o = oscs[int(i)] = oscillation(ts, pos[a:b, i, :2], float(chord[i]))
        h = heading_change(ts, pos[a:b, i, :2], float(np.mean(o.periods)) if len(o.periods) else HEADING_WINDOW)
        if h is not None:
            heading[i] = h
    groups = _same_point_groups(pos, ev)
    group = max(groups, key=len) if groups else np.zeros(0, dtype=np.int64)
    return EmitterView(tr, ev, t, pos, chord, thin, rel, rest, U, side, rot, tilt_mean, tilt_std, tilt_rob,
                       heading, oscs, groups, group)


#: A metric row: (key, label, value or None, unit, n).
Row = tuple


def chord_metrics(v: EmitterView) -> list[Row]:
    c = v.chord[v.rel]
    return [("chord_mean", "chord mean", _mean(c), "m", len(c)),
            ("chord_cv", "chord CV", _cv(c) if len(c) > 1 else None, "%", len(c))]


def descent_metrics(v: EmitterView) -> list[Row]:
    ok, ok_s = np.isfinite(v.U), np.isfinite(v.side)
    ok_r = ok_s & ok & (v.U > 0)
    ratio = v.side[ok_r] / v.U[ok_r]
    return [("descent_speed_mean", "descent speed mean", _mean(v.U[ok]), "m/s", ok.sum()),
            ("descent_speed_cv", "descent speed CV (between bodies)", _cv(v.U[ok]), "%", ok.sum()),
            ("sideways_speed_mean", "sideways speed mean", _mean(v.side[ok_s]), "m/s", ok_s.sum()),
            ("sideways_ratio_p95", "sideways / descent speed p95", _pct(ratio, 95), "", len(ratio)),
            ("sideways_ratio_over_1", "sideways faster than descent", _share(ratio > 1.0), "%", len(ratio))]


def oscillation_metrics(v: EmitterView) -> list[Row]:
    per_b, per_cv, amp_b, amp_cv = [], [], [], []
    for o in v.oscs.values():
        p, am = o.periods, o.amplitudes
        if len(p):
            per_b.append(np.mean(p))
            if len(p) >= 2:
                per_cv.append(_cv(p))
        if len(am):
            amp_b.append(np.mean(am))
            if len(am) >= 2:
                amp_cv.append(_cv(am))
    per_cv = [c for c in per_cv if c is not None]
    amp_cv = [c for c in amp_cv if c is not None]
    return [("period_mean", "oscillation period mean", _mean(per_b), "s", len(per_b)),
            ("period_cv_bodies", "oscillation period CV between bodies", _cv(per_b), "%", len(per_b)),
            ("period_cv_cycles", "oscillation period CV between cycles", _mean(per_cv), "%", len(per_cv)),
            ("amplitude_mean", "oscillation amplitude mean", _mean(amp_b), "m", len(amp_b)),
            ("amplitude_cv_bodies", "oscillation amplitude CV between bodies", _cv(amp_b), "%", len(amp_b)),
            ("amplitude_cv_cycles", "oscillation amplitude CV between cycles", _mean(amp_cv), "%", len(amp_cv))]


def rotation_metrics(v: EmitterView) -> list[Row]:
    ok_w = np.isfinite(v.rot)
    ok_q = ok_w & np.isfinite(v.U) & (v.U > 0) & (v.chord > 0)
    rr = v.rot[ok_q] / (AUTOROTATION * v.U[ok_q] / v.chord[ok_q])
    dt = float(np.median(np.diff(v.t))) if v.frames > 1 else 0.0
    return [("rotation_rate_mean", "rotation rate mean (median |omega| a body)", _mean(v.rot[ok_w]), "rad/s",
             ok_w.sum()),
            ("rotation_ratio_mean", "rotation / (0.7 U/L) mean", _mean(rr), "", len(rr)),
            ("rotation_ratio_median", "rotation / (0.7 U/L) median", _pct(rr, 50), "", len(rr)),
            ("rotation_ratio_p95", "rotation / (0.7 U/L) p95", _pct(rr, 95), "", len(rr)),
            ("rotation_aliased", "bodies turning > 90 deg a frame (aliased)",
             _share(v.rot[ok_w] * dt > 0.5 * math.pi), "%", ok_w.sum())]


def tilt_metrics(v: EmitterView) -> list[Row]:
    ok_t, ok_ts = np.isfinite(v.tilt_mean), np.isfinite(v.tilt_std)
    std, rob = v.tilt_std[ok_ts], v.tilt_rob[ok_ts]
    n = ok_ts.sum()
    return [("tilt_mean", "tilt (median a body), mean", _mean(v.tilt_mean[ok_t]), "deg", ok_t.sum()),
            ("tilt_std_mean", "tilt std a body (whole fall), mean", _mean(std), "deg", n),
            ("tilt_std_min", "tilt std a body (whole fall), min", float(np.min(std)) if n else None, "deg", n),
            ("tilt_robust_std_mean", "tilt robust std a body, mean", _mean(rob), "deg", n),
            ("tilt_robust_std_min", "tilt robust std a body, min", float(np.min(rob)) if n else None, "deg", n),
            ("tilt_std_varied", f"bodies with tilt robust std >= {TILT_STD_VARIED:g} deg",
             _share(rob >= TILT_STD_VARIED), "%", n)]


def coherence_metrics(v: EmitterView) -> list[Row]:
    g = v.group
    rows = [("same_point_groups", "same-point groups (>= 2 bodies)", len(v.groups), "", len(v.groups)),
            ("same_point_group_size", "largest same-point group", len(g) if len(g) else None, "bodies", len(g))]
    periods = [np.mean(v.oscs[int(i)].periods) for i in g if int(i) in v.oscs and len(v.oscs[int(i)].periods)]
    P = float(np.median(periods)) if periods else None
    rows.append(("coherence_period", "coherence period (group median)", P, "s", len(periods)))
    for k in COHERENCE_PERIODS:
        c, n = (None, 0) if P is None else _coherence(v.t, v.ev, v.oscs, g, k * P)
        rows.append((f"coherence_{k}p", f"phase coherence after {k} period{'s' if k > 1 else ''}", c, "", n))
    return rows


def landing_metrics(v: EmitterView) -> list[Row]:
    ev, pos, g = v.ev, v.pos, v.group
    land = np.flatnonzero(ev.landed & (ev.f_land > ev.f_rel))
    air = ev.t_touch[land] - ev.t_rel[land]
    # where the largest same-point group lands: the std per horizontal axis of its rest points
    down = g[ev.landed[g]] if len(g) else g
    scatter = float(pos[ev.f_land[down], down, :2].std(axis=0).mean()) if len(down) >= 2 else None
    q = np.asarray(v.tr.orientation, dtype=np.float64)
    f = ev.f_land[land]
    # the pairs (g - 1, g) with g0 <= g <= f_land: g0 the frame after touchdown, or the touchdown
    # frame itself for a body at rest there (a one-frame snap)
    ft = ev.f_touch[land]
    g0 = np.maximum(ev.f_rel[land] + 1, np.where(ft < f, ft + 1, ft))
    turns = np.zeros(len(land))
    for j in range(int(np.max(f - g0)) + 1 if len(land) else 0):
        gj = f - j
        on = gj >= g0
        turns[on] = np.maximum(turns[on], rotation_angle(q[gj[on], land[on]], q[gj[on] - 1, land[on]]))
    turns = np.degrees(turns)
    snaps = np.degrees(rotation_angle(q[f, land], q[f - 1, land])) if len(land) else np.zeros(0)
    plane = np.zeros(len(land))
    if len(land):
        n0 = quat_rotate(q[f - 1, land], np.eye(3)[v.thin[land]])
        n1 = quat_rotate(q[f, land], np.eye(3)[v.thin[land]])
        plane = np.degrees(np.arccos(np.clip(np.abs(np.sum(n0 * n1, axis=1)), 0.0, 1.0)))
    return [("airborne_time_mean", "airborne time mean (release to touchdown)", _mean(air), "s", len(air)),
            ("landing_time_spread", "landing time spread (CV of airborne time)", _cv(air), "%", len(air)),
            ("settle_time_mean", "settle time mean (touchdown to rest)", _mean(ev.t_land[land] - ev.t_touch[land]),
             "s", len(land)),
            ("landing_scatter", "landing scatter of a same-point group (std per axis)", scatter, "m", len(down)),
            ("landing_turn_p95", "landing turn p95 (max a frame, touchdown to rest)", _pct(turns, 95), "deg/frame",
             len(turns)),
            ("landing_turn_max", "landing turn max", float(np.max(turns)) if len(turns) else None, "deg/frame",
             len(turns)),
            ("landing_snap_p95", "landing snap p95 (the arrival frame)", _pct(snaps, 95), "deg", len(snaps)),
            ("landing_plane_snap_p95", "landing snap of the plane p95", _pct(plane, 95), "deg", len(plane))]


def outline_metrics(v: EmitterView) -> list[Row]:
    sunk = f"bodies ever > {SINK_DEPTH * 1e3:g} mm below"
    if v.rest is None or not len(v.rel) or v.ev.low is None:
        return [("lowest_outline", "lowest outline point below rest plane", None, "mm", 0),
                ("lowest_outline_sunk", sunk, None, "%", 0)]
    low = np.where(v.tr.visible, v.ev.low, np.inf).min(axis=0)[v.rel] - v.rest
    return [("lowest_outline", "lowest outline point below rest plane", 1e3 * float(np.min(low)), "mm", len(v.rel)),
            ("lowest_outline_sunk", sunk, _share(low < -SINK_DEPTH), "%", len(v.rel))]


def heading_metrics(v: EmitterView) -> list[Row]:
    h = v.heading[np.isfinite(v.heading)]
    return [("heading_change_median", "heading change median", _pct(h, 50), "deg", len(h)),
            ("heading_turn_share", f"bodies turning heading > {HEADING_TURN:g} deg", _share(h > HEADING_TURN), "%",
             len(h))]


def cloud_metrics(v: EmitterView) -> list[Row]:
    ev, t, F = v.ev, v.t, v.frames
    rows, zstd = [], {}
    t0 = float(np.min(ev.t_rel[v.rel])) if len(v.rel) else None
    half = 0.5 * (t[1] - t[0]) if F > 1 else 0.0
    for tc in CLOUD_TIMES:
        zs = rs = None
        n = 0
        if t0 is not None and t0 + tc <= t[-1] + half:
            f = int(np.argmin(np.abs(t - (t0 + tc))))
            p = v.pos[f, ev.released & (ev.f_rel <= f) & (f < ev.f_end)]
            n = len(p)
            if n >= 2:
                zs = float(np.std(p[:, 2]))
                rs = float(np.sqrt(np.mean(np.sum((p[:, :2] - p[:, :2].mean(axis=0)) ** 2, axis=1))))
        zstd[tc] = zs
        rows.append((f"spread_z_{tc:g}s", f"cloud height std at {tc:g} s", zs, "m", n))
        rows.append((f"spread_r_{tc:g}s", f"cloud horizontal radius at {tc:g} s", rs, "m", n))
    z0, z3 = zstd.get(CLOUD_TIMES[0]), zstd.get(CLOUD_TIMES[-1])
    both = bool(z0) and z3 is not None
    rows.append(("spread_z_ratio", f"cloud height std {CLOUD_TIMES[-1]:g} s / {CLOUD_TIMES[0]:g} s",
                 z3 / z0 if both else None, "", 2 if both else 0))
    return rows


#: The first drop is measured over this long (s) after a body leaves its release point.
FIRST_DROP_TIME = 0.1
#: The wind response is against the mean horizontal velocity from this long (s) after release on.
WIND_SETTLED_TIME = 1.0
#: Below this mean horizontal speed (m/s) there is no wind response to measure.
WIND_MIN_SPEED = 0.1


def _leave_frames(v: EmitterView) -> np.ndarray:
    """Per body the last frame at its release point before it moves (F for a body that never moves)."""
    moved = np.linalg.norm(v.pos - v.ev.start[None], axis=2) > REST_STEP
    moved &= np.asarray(v.tr.visible, dtype=bool)
    return np.where(moved.any(axis=0), np.argmax(moved, axis=0) - 1, v.frames)


def transient_metrics(v: EmitterView) -> list[Row]:
    """The beginning of the fall: first drop, launch apex, wind response time (module docstring)."""
    ev, t, F = v.ev, v.t, v.frames
    f0 = _leave_frames(v)
    ok = np.flatnonzero(ev.released & (f0 >= 0) & (f0 < F))
    drops, apex = [], []
    for i in ok:
        t0 = t[f0[i]]
        if t0 + FIRST_DROP_TIME <= t[-1]:
            drops.append(ev.start[i, 2] - np.interp(t0 + FIRST_DROP_TIME, t, v.pos[:, i, 2]))
        apex.append(float(np.max(v.pos[f0[i]:max(ev.f_end[i], f0[i] + 1), i, 2])) - ev.start[i, 2])
    drops = 1e3 * np.asarray(drops)
    # the mean horizontal velocity at equal frames since leaving the release point
    k_max = int(np.max(F - f0[ok])) if len(ok) else 0
    sums, counts = np.zeros((k_max, 2)), np.zeros(k_max)
    for i in ok:
        k = np.arange(min(ev.f_end[i], F) - f0[i])
        sums[k] += ev.velocity[f0[i] + k, i, :2]
        counts[k] += 1
    response = None
    dt = t[1] - t[0] if F > 1 else 0.0
    late = (np.arange(k_max) * dt >= WIND_SETTLED_TIME) & (counts > 0)
    if late.any():
        mean = sums[counts > 0] / counts[counts > 0, None]
        settled = (sums[late] / counts[late, None]).mean(axis=0)
        speed = float(np.linalg.norm(settled))
        if speed >= WIND_MIN_SPEED:
            along = mean @ (settled / speed)
            above = np.flatnonzero(along >= (1.0 - math.exp(-1.0)) * speed)
            response = float(np.flatnonzero(counts > 0)[above[0]] * dt) if len(above) else None
    return [("first_drop_median", f"drop in the first {FIRST_DROP_TIME:g} s median", _pct(drops, 50), "mm", len(drops)),
            ("first_drop_max", f"drop in the first {FIRST_DROP_TIME:g} s max",
             float(np.max(drops)) if len(drops) else None, "mm", len(drops)),
            ("launch_apex_median", "highest point above the release point median", _pct(np.asarray(apex), 50), "m",
             len(apex)),
            ("launch_apex_p90", "highest point above the release point p90", _pct(np.asarray(apex), 90), "m",
             len(apex)),
            ("wind_response_time", "wind response time (1 - 1/e of the drift)", response, "s", len(ok))]
def frame_regimes(t: np.ndarray, up: np.ndarray, vh: np.ndarray) -> np.ndarray:
    """Per airborne frame of one body (times t (n,) s, the up component of its normal (n,),
    horizontal velocity vh (n, 2) m/s): 3 tumbling, 2 helical, 1 fluttering, 0 neither (see the
    module docstring)."""
    n = len(t)
    out = np.zeros(n, dtype=np.int8)
    if n < 3:
        return out
    flips = np.flatnonzero(np.signbit(up[1:]) != np.signbit(up[:-1])) + 1
    tumbling = np.zeros(n, dtype=bool)
    gaps = np.diff(t[flips]) if len(flips) > 1 else np.zeros(0)
    paired = np.zeros(len(flips), dtype=bool)
    for j in np.flatnonzero(gaps <= TUMBLE_GAP):
        tumbling[flips[j]:flips[j + 1] + 1] = True
        paired[j] = paired[j + 1] = True
    for f in flips[~paired]:
        tumbling[(t >= t[f] - LONE_FLIP) & (t <= t[f] + LONE_FLIP)] = True
    speed = np.linalg.norm(vh, axis=1)
    heading = np.unwrap(np.arctan2(vh[:, 1], vh[:, 0]))
    lo = np.searchsorted(t, t - HELIX_WINDOW)
    hi = np.searchsorted(t, t + HELIX_WINDOW, side="right")
    for k in np.flatnonzero(~tumbling):
        a, b = lo[k], hi[k]
        sp = speed[a:b]
        med = float(np.median(sp))
        if med > 0 and sp.min() >= HELIX_MIN_SPEED * med and abs(heading[b - 1] - heading[a]) >= math.radians(HELIX_TURN):
            out[k] = 2
        elif b - a >= 3:
            w = vh[a:b]
            axis = np.linalg.svd(w - w.mean(axis=0), full_matrices=False)[2][0]
            c = w @ axis
            out[k] = 1 if c.min() < 0.0 < c.max() else 0
    out[tumbling] = 3
    return out


def _autocorrelation(t: np.ndarray, vh: np.ndarray, period: float, k: int) -> float | None:
    """The largest normalised autocorrelation of vh (n, 2) less its mean at lags within
    ``period`` / 2 of k ``period`` (s); None when the fall is too short."""
    dt = float(np.median(np.diff(t)))
    d = vh - vh.mean(axis=0)
    lags = range(max(1, int(round((k - 0.5) * period / dt))), int(round((k + 0.5) * period / dt)) + 1)
    if not len(lags) or lags[-1] >= len(d) - 4:
        return None
    return max(float(np.sum(d[:-L] * d[L:]) / (0.5 * np.sum(d[:-L] ** 2 + d[L:] ** 2))) for L in lags)


def _pops(rot: np.ndarray) -> int:
    """How many of the frame rotations ``rot`` (deg) stand out of their neighbours (POP_*)."""
    m = POP_SIDE
    if len(rot) < 2 * m + 1:
        return 0
    win = np.lib.stride_tricks.sliding_window_view(rot, 2 * m + 1)
    med = np.median(np.delete(win, m, axis=1), axis=1)
    return int(np.count_nonzero(rot[m:-m] > POP_FACTOR * med + POP_MARGIN))


def regime_metrics(v: EmitterView) -> list[Row]:
    """Regime mix, lateral autocorrelation after AUTOCORRELATION_PERIODS periods, pops."""
    counts = np.zeros(4)
    switching, corr = [], []
    pops, seconds = 0, 0.0
    up_all = np.take_along_axis(z_row(v.tr.orientation), v.thin[None, :, None], axis=2)[..., 0]
    q = np.asarray(v.tr.orientation, dtype=np.float64)
    for i in v.rel:
        a, b = v.ev.f_rel[i], v.ev.f_end[i]
        if b - a < 3:
            continue
        ts, vh = v.t[a:b], v.ev.velocity[a:b, i, :2]
        c = np.bincount(frame_regimes(ts, up_all[a:b, i], vh), minlength=4)
        counts += c
        switching.append(c[3] >= SWITCH_SHARE * c.sum() and c[1] >= SWITCH_SHARE * c.sum())
        o = v.oscs.get(int(i))
        if o is not None and len(o.periods):
            r = _autocorrelation(ts, vh, float(np.mean(o.periods)), AUTOCORRELATION_PERIODS)
            if r is not None:
                corr.append(r)
        pops += _pops(np.degrees(rotation_angle(q[a + 1:b, i], q[a:b - 1, i])))
        seconds += float(ts[-1] - ts[0])
    total = counts.sum()
    share = [100.0 * c / total if total else None for c in counts]
    k = AUTOCORRELATION_PERIODS
    return [("regime_tumbling", "tumbling (airborne frames)", share[3], "%", int(total)),
            ("regime_fluttering", "fluttering (airborne frames)", share[1], "%", int(total)),
            ("regime_helical", "helical (airborne frames)", share[2], "%", int(total)),
            ("regime_switching", "bodies both tumbling and fluttering (>= 10 % each)", _share(switching), "%",
             len(switching)),
            (f"lateral_autocorrelation_{k}p", f"lateral velocity autocorrelation after {k} periods", _mean(corr), "",
             len(corr)),
            ("pops", "pops (frame rotations standing out of their neighbours)", float(pops), "frames", len(switching)),
            ("pops_rate", "pops per body-second", pops / seconds if seconds > 0 else None, "1/s", len(switching))]
def _outline_samples(outline: np.ndarray, scale: np.ndarray, thin: int) -> np.ndarray:
    """Points (S, 2) m in a body's plane (its two long axes): its outline's hull vertices, a
    7 x 7 grid of points inside the hull and the centre."""

    axes = [k for k in range(3) if k != thin]
    pts = np.asarray(outline, dtype=np.float64)[:, axes] * np.asarray(scale, dtype=np.float64)[axes]
    hull = pts[ConvexHull(pts).vertices]
    lo, hi = hull.min(axis=0), hull.max(axis=0)
    g = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 7), np.linspace(lo[1], hi[1], 7)), -1).reshape(-1, 2)
    return np.concatenate([hull, g[Delaunay(hull).find_simplex(g) >= 0], [[0.0, 0.0]]])


def pile_metrics(v: EmitterView) -> list[Row]:
    """The landed bodies of the last frame as a pile (docs/design.md §20): pairs
    interpenetrating (a sample of one inside the other's outline, closer to its mid-surface than
    a quarter of their summed thicknesses), pairs stacked (such a sample within four summed
    thicknesses, not interpenetrating) and the spread (std) of the landed bodies' heights."""

    tr, ev = v.tr, v.ev
    land = np.flatnonzero(ev.landed)
    keys = (("pile_interpenetrating_pairs", "landed pairs interpenetrating", ""),
            ("pile_stacked_pairs", "landed pairs lying one on the other", ""),
            ("pile_height_spread", "landed height spread (std)", "mm"))
    if len(land) < 2 or not tr.outlines:
        return [(k, label, None, unit, 0) for k, label, unit in keys]
    f = v.frames - 1
    c = v.pos[f, land]
    q = np.asarray(tr.orientation[f, land], dtype=np.float64)
    proto = _proto_index(tr)[land]
    thin = v.thin[land]
    thick = np.asarray(tr.scale, dtype=np.float64)[land, thin]
    axes = np.stack([quat_rotate(q, np.broadcast_to(np.eye(3)[k], (len(land), 3))) for k in range(3)], axis=2)
    plane = [axes[j][:, [k for k in range(3) if k != thin[j]]] for j in range(len(land))]
    normal = [axes[j][:, thin[j]] for j in range(len(land))]
    samples = [_outline_samples(tr.outlines[proto[j]], tr.scale[i], int(thin[j])) for j, i in enumerate(land)]
    world = [c[j] + samples[j] @ plane[j].T for j in range(len(land))]
    reach = np.array([np.max(np.linalg.norm(s, axis=1)) for s in samples])
    shapes = {}
    bad = stacked = 0
    for a, b in cKDTree(c[:, :2]).query_pairs(2.0 * float(reach.max()), output_type="ndarray"):
        if np.linalg.norm(c[a, :2] - c[b, :2]) > reach[a] + reach[b]:
            continue
        t_sum = thick[a] + thick[b]
        hit_bad = hit_stack = False
        for x, y in ((a, b), (b, a)):
            d = (world[x] - c[y]) @ normal[y]
            local = (world[x] - d[:, None] * normal[y] - c[y]) @ plane[y]
            if y not in shapes:
                shapes[y] = Delaunay(samples[y])
            inside = shapes[y].find_simplex(local) >= 0
            hit_bad |= bool(np.any(inside & (np.abs(d) < 0.25 * t_sum)))
            hit_stack |= bool(np.any(inside & (np.abs(d) < 4.0 * t_sum)))
        bad += hit_bad
        stacked += hit_stack and not hit_bad
    values = (float(bad), float(stacked), 1e3 * float(np.std(c[:, 2])))
    return [(k, label, value, unit, len(land)) for (k, label, unit), value in zip(keys, values)]


#: The metric groups of ``lightfall stats``, in the order they are reported: each maps an
#: :class:`EmitterView` to its rows. A new metric is one function here.
METRICS = (chord_metrics, descent_metrics, oscillation_metrics, rotation_metrics, tilt_metrics, coherence_metrics,
           landing_metrics, outline_metrics, heading_metrics, cloud_metrics, transient_metrics,
           regime_metrics, pile_metrics)


def emitter_metrics(tr: Tracks, rest: float | None = None, ev: Events | None = None) -> tuple[dict, list[Metric]]:
    """The counts ({bodies, measured, released, landed}: the emitter's bodies, those measured, and
    of those the released and landed ones) and the metrics (:data:`METRICS`) of one emitter;
    ``rest`` is the rest plane height (m) for the lowest outline point, None to skip that metric;
    ``ev`` its :func:`events` when already found."""
    ev = events(tr) if ev is None else ev
    view = emitter_view(tr, rest, ev)
    N = tr.visible.shape[1]
    counts = {"bodies": int(N if tr.total is None else tr.total), "measured": int(N),
              "released": int(len(view.rel)), "landed": int(ev.landed.sum())}
    out = []
    for group in METRICS:
        for key, label, value, unit, n in group(view):
            v = None if value is None or not np.isfinite(value) else float(value)
            out.append(Metric(key, label, v, unit, int(n)))
    return counts, out


def _same_point_groups(pos: np.ndarray, ev: Events) -> list[np.ndarray]:
    """Groups (>= 2 bodies) of released bodies whose release positions round to one 1 mm cell."""
    rel = np.flatnonzero(ev.released)
    if len(rel) < 2:
        return []
    p0 = ev.start[rel]
    keys = np.round(p0 / SAME_POINT).astype(np.int64)
    _, inv, cnt = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    return [rel[inv == k] for k in np.flatnonzero(cnt >= 2)]


def _coherence(t: np.ndarray, ev: Events, oscs: dict, group: np.ndarray, lag: float) -> tuple[float | None, int]:
    """|mean exp(i phase)| over the group's bodies airborne at t_rel + lag (phase: the direction
    of the horizontal velocity minus the drift), and how many bodies that is."""
    z = []
    for i in group:
        i = int(i)
        tq = ev.t_rel[i] + lag
        a, b = ev.f_rel[i], ev.f_end[i]
        if b - a < 2 or not (t[a] <= tq <= t[b - 1]) or i not in oscs:
            continue
        ts = t[a:b]
        v = np.array([np.interp(tq, ts, ev.velocity[a:b, i, k]) for k in (0, 1)]) - oscs[i].drift
        if np.hypot(*v) > 0:
            z.append(np.exp(1j * math.atan2(v[1], v[0])))
    if len(z) < 2:
        return None, len(z)
    return float(abs(np.mean(z))), len(z)


def file_metrics(tracks: list[Tracks], ground: float | None = None) -> dict:
    """Metrics of every emitter of a file: {"rest_height": m or None, "rest_source": "ground" /
    "landed bodies" / None, "emitters": {name: {"bodies", "released", "landed", "metrics":
    [Metric, ...]}}}. ``ground`` (m) is the ground height when the file records it."""
    evs = [events(tr) for tr in tracks]
    if ground is not None:
        rest, source = float(ground), "ground"
    else:
        rest = rest_height(tracks, evs)
        source = "landed bodies" if rest is not None else None
    emitters = {}
    for tr, ev in zip(tracks, evs):
        counts, metrics = emitter_metrics(tr, rest, ev)
        emitters[tr.name] = {**counts, "metrics": metrics}
    return {"rest_height": rest, "rest_source": source, "emitters": emitters}


def to_json(result: dict) -> dict:
    """:func:`file_metrics`'s result as plain JSON data: each metric {"value", "unit", "n"}."""
    out = {k: v for k, v in result.items() if k != "emitters"}
    out["emitters"] = {
        name: {**{k: v for k, v in e.items() if k != "metrics"},
               "metrics": {m.key: {"value": m.value, "unit": m.unit, "n": m.n} for m in e["metrics"]}}
        for name, e in result["emitters"].items()}
    return out


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    if v == 0 or 1e-3 <= abs(v) < 1e5:
        return f"{v:.4g}"
    return f"{v:.3e}"


def format_table(result: dict, header: str = "") -> str:
    """:func:`file_metrics`'s result as a text table: per emitter one metric a line (released and
    landed count the measured bodies)."""
    lines = [header] if header else []
    rest = result["rest_height"]
    where = "-" if rest is None else f"{rest:.4g} m"
    lines.append(f"rest plane: {where} ({result['rest_source'] or 'no body landed'})")
    for name, e in result["emitters"].items():
        lines.append("")
        some = "" if e["measured"] == e["bodies"] else f" ({e['measured']} measured, spread over its instances)"
        lines.append(f"emitter {name}: {e['bodies']} bodies{some}, {e['released']} released, {e['landed']} landed")
        width = max(len(m.label) for m in e["metrics"])
        for m in e["metrics"]:
            lines.append(f"  {m.label:<{width}}  {_fmt(m.value):>10} {m.unit:<9} n={m.n}")
    return "\n".join(lines)
