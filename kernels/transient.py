"""The beginning of every fall: the release transient (docs/design.md, "Release transients:
launch, jets and wind pick-up"); host side :mod:`lightfall.scene.launch`.

A released body starts with the velocity and angular velocity it has (zero, its emitter's
launch, or its source's) and is a body in its *transient* (``FLAG_TRANSIENT``,
:mod:`lightfall.kernels.flags`), a state of the one step kernel
(:func:`lightfall.kernels.motion.advance_body` calls :func:`transient_step` for it instead of
the segment's path). In its transient the body is a point under gravity and quadratic drag
with its own terminal speed U (m/s, Eq. 3), relative to the local air u (the wind grid at its
height, the wind volume, the jets: :func:`air_velocity`):

    dv/dt = g - (g / U^2) |v - u| (v - u),      g = (0, 0, -g)

so that it never falls faster than free fall from rest, reaches U in still air over a time of
order U / g, takes the wind's speed with that lag and, thrown straight up at v0, peaks at
(U^2 / 2g) ln(1 + v0^2 / U^2). Its angular velocity (a launch's spin) decays over the same
time U / g; a body released from rest keeps its release pose (no snap in its release frame).
Once the velocity relative to the air is within ``transient_handover`` U of the steady
descent (0, 0, -U), and no jet blows harder than that where it is, the body hands over to the
Markov synthesis exactly as at a splice: its first segment (drawn at the release) starts
where the body is, the velocity mismatch blends out (``blend_velocity``) and the orientation
turns out from the body's own into the segment's (``FLAG_SLERP``).

A jet (:class:`Jet`) is a round turbulent jet, self-similar beyond its potential core (Pope
2000, ch. 5; Hussein, Capp & George 1994): along its axis x from the nozzle, the centreline
speed U_c = U_j min(1, B d / (x - x0)) with B = 5.8 and the virtual origin x0 = (6 - B) d (the
core of about 6 d ends where the decay reaches U_j), the half-width r_1/2 = max(S (x - x0),
d / 2) with S = 0.094, and a Gaussian radial profile u = U_c exp(-ln 2 (r / r_1/2)^2); zero
behind the nozzle and outside its time [start, end).
"""

from typing import Any

import warp as wp

from lightfall.kernels.flags import FLAG_SLERP, FLAG_TRANSIENT
from lightfall.kernels.landing import mesh_count, wind_exposure
from lightfall.kernels.wind import height_scale, volume_enabled, volume_wind, wind_bilinear, wind_cell

#: Centreline decay constant B of the round jet, U_c / U_j = B d / (x - x0) (Pope 2000, Table 5.1).
JET_DECAY = wp.constant(5.8)
#: Spreading rate S of the round jet, r_1/2 = S (x - x0) (Pope 2000, Table 5.1).
JET_SPREAD = wp.constant(0.094)
#: Potential core length over the nozzle diameter (the decay law meets U_j there).
JET_CORE = wp.constant(6.0)
#: ln 2: the Gaussian profile is half the centreline speed at r_1/2.
LN2 = wp.constant(0.69314718)
#: The transient's sub-step (s): a grid from each frame's start (1/960 s divides the steps of
#: 24, 30, 48, 60, 96, 120 and 240 fps).
TRANSIENT_GRID = wp.constant(1.0 / 960.0)
#: Most sub-steps of the grid in one step; a longer step takes equal sub-steps instead.
MAX_GRID_SUBSTEPS = wp.constant(256)
#: Most equal drag sub-steps of a long step (as many as keep the drag's rate times their length <= 1).
MAX_DRAG_SUBSTEPS = wp.constant(32)


@wp.struct
class Jet:
    """A round turbulent jet (lightfall.scene.launch.JetConfig), as the kernels read it."""

    origin: wp.vec3  # m, z up: the nozzle's centre
    direction: wp.vec3  # unit vector along the jet's axis
    speed: float  # m/s: U_j at the nozzle
    diameter: float  # m: the nozzle's d
    start: float  # s: the jet blows from this time ...
    end: float  # s: ... until this one


@wp.struct
class Flight:
    """The transient's state at a step's end (:func:`drag_flight`)."""

    position: wp.vec3  # m
    velocity: wp.vec3  # m/s
    orientation: wp.quat
    angular_velocity: wp.vec3  # rad/s, world frame
    rest: float  # s: the step's time left after the hand-over; -1: still in the transient


@wp.func
def jet_velocity(jet: Jet, p: wp.vec3, t: float) -> wp.vec3:
    """The air velocity (m/s) of ``jet`` at point ``p`` (m) and time ``t`` (s)."""
    if t < jet.start or t >= jet.end:
        return wp.vec3(0.0, 0.0, 0.0)
    rel = p - jet.origin
    x = wp.dot(rel, jet.direction)
    if x <= 0.0:
        return wp.vec3(0.0, 0.0, 0.0)
    d = jet.diameter
    x0 = (JET_CORE - JET_DECAY) * d
    uc = jet.speed
    if x > JET_CORE * d:
        uc = jet.speed * JET_DECAY * d / (x - x0)
    half = wp.max(JET_SPREAD * (x - x0), 0.5 * d)
    radial = rel - jet.direction * x
    r2 = wp.dot(radial, radial) / (half * half)
    return jet.direction * (uc * wp.exp(-LN2 * r2))


@wp.func
def jets_velocity(jets: wp.array(dtype=Jet), p: wp.vec3, t: float) -> wp.vec3:
    """The sum of every jet's air velocity (m/s) at ``p`` (m), time ``t`` (s)."""
    u = wp.vec3(0.0, 0.0, 0.0)
    for j in range(jets.shape[0]):
        u = u + jet_velocity(jets[j], p, t)
    return u


@wp.func
def wind_air(p: wp.vec3, t: float, wind: Any, launch: Any, colliders: Any, volume: Any) -> wp.vec3:
    """The wind (m/s) at ``p`` (m) at the step's start ``t`` (s): the grid's, blended in time
    between the frame's two grids and scaled to the height (Eq. 18), plus the wind volume's;
    zero under a collider that shadows the wind."""
    u = wp.vec3(0.0, 0.0, 0.0)
    if wind.enabled == 0:
        return u
    cell = wind_cell(wind.grid_now, wind.origin, wind.cell_size, p)
    w_next = float(launch.substep) / float(launch.substeps)
    u = wind_bilinear(wind.grid_now, cell)
    if w_next > 0.0:
        u = u * (1.0 - w_next) + wind_bilinear(wind.grid, cell) * w_next
    u = u * height_scale(p[2], wind.reference_height, wind.z0)
    if volume_enabled(volume) != 0:
        u = u + volume_wind(volume, p, t)
    if mesh_count(colliders) > 0:
        u = u * wind_exposure(colliders, p)
    return u


@wp.func
def drag_flight(p: wp.vec3, v: wp.vec3, q: wp.quat, w: wp.vec3, u: wp.vec3, speed: float, gravity: float,
                start: float, step: float, limit: float) -> Flight:
    """Position ``p`` (m), velocity ``v`` (m/s), orientation ``q`` and angular velocity ``w``
    (rad/s) moved on by ``step`` s from ``start`` (s after the frame's start) under gravity and
    quadratic drag toward the air ``u`` (m/s) with terminal speed ``speed`` U (m/s), until the
    velocity relative to the air is within ``limit`` (m/s) of the steady descent (0, 0, -U)
    (``Flight.rest``: the step's time left then; -1 if it is not).

    Sub-steps of the frame's grid of TRANSIENT_GRID s (so that the path and the hand-over time do
    not depend on the step: a frame's substeps and the shutter's samples meet the same grid),
    or for a step of more than MAX_GRID_SUBSTEPS of them, as many equal ones as keep the drag's
    rate times their length <= 1 (at most MAX_DRAG_SUBSTEPS). Each takes the drag implicitly in
    its rate, w' = (w + g h) / (1 + c), c = g |w| h / U^2 (w = v - u): stable for any h,
    exactly the solution of the drag alone along a line, at rest relative to the air exactly at
    the steady descent, never faster than free fall; the position by the trapezoid rule. The
    angular velocity decays as exp(-t / (U / g)) about its axis."""
    k = gravity / (speed * speed)
    g = wp.vec3(0.0, 0.0, -gravity)
    end = start + step
    first = int(wp.floor(start / TRANSIENT_GRID + 1.0e-3))
    n = int(wp.ceil(end / TRANSIENT_GRID - 1.0e-3)) - first
    grid = n <= MAX_GRID_SUBSTEPS
    if not grid:
        rate = k * wp.max(wp.length(v - u), speed)  # the drag's rate (1/s), at least the steady descent's g / U
        n = wp.clamp(int(wp.ceil(rate * step)), 1, MAX_DRAG_SUBSTEPS)
    n = wp.max(n, 1)
    t = start
    rest = float(-1.0)
    up = wp.vec3(0.0, 0.0, speed)
    for j in range(n):
        t_next = start + step * float(j + 1) / float(n)
        if grid:
            t_next = wp.min(float(first + j + 1) * TRANSIENT_GRID, end)
        if j == n - 1:
            t_next = end
        h = t_next - t
        if h > 0.0:
            rel = v - u
            rel_new = (rel + g * h) / (1.0 + k * wp.length(rel) * h)
            p = p + (u + 0.5 * (rel + rel_new)) * h
            v = u + rel_new
        t = t_next
        if wp.length(v - u + up) <= limit:
            rest = end - t
            break
    out = Flight()
    out.position = p
    out.velocity = v
    out.rest = rest
    tau = speed / gravity
    decay = wp.exp(-(t - start) / tau)
    out.angular_velocity = w * decay
    out.orientation = q
    spin = wp.length(w)
    if spin > 0.0:
        out.orientation = wp.normalize(wp.quat_from_axis_angle(w / spin, spin * tau * (1.0 - decay)) * q)
    return out


@wp.func
def transient_lag(response_time: float, drag_lag: float, speed: float) -> float:
    """The response time (s) of a body of terminal speed ``speed`` U (m/s) to the wind after its
    transient: the drag's own U / g (``drag_lag`` = 1 / g, s^2/m: a horizontal gust on a body
    falling at U relaxes as exp(-t g / U), the linearised quadratic drag), at least the
    scene's ``response_time`` (s); 0 with both off."""
    return wp.max(response_time, drag_lag * speed)


@wp.func
def transient_begin(i: int, velocity: wp.array(dtype=wp.vec3), spin: wp.array(dtype=wp.vec3), bodies: Any):
    """Body ``i`` starts its fall in its transient, with its release ``velocity`` (m/s) and
    ``spin`` (rad/s, world frame) at its release point where those arrays (which may be shorter than the bodies:
    the rest start at rest) have a row for it."""
    v = wp.vec3(0.0, 0.0, 0.0)
    w = wp.vec3(0.0, 0.0, 0.0)
    if i < velocity.shape[0]:
        v = velocity[i]
    if i < spin.shape[0]:
        w = spin[i]
    bodies.velocity[i] = v
    bodies.angular_velocity[i] = w
    # the transient's path is kept as its displacement from the release point (in blend_velocity,
    # unused until the hand-over): float32 keeps a small displacement exact far from the origin
    bodies.splice[i].segment_origin = bodies.position[i]
    bodies.splice[i].blend_velocity = wp.vec3(0.0, 0.0, 0.0)
    bodies.flags[i] = bodies.flags[i] | FLAG_TRANSIENT


@wp.func
def transient_step(s: Any, i: int, bodies: Any, consts: Any, wind: Any, launch: Any, colliders: Any, volume: Any,
                   start: Any, start_drift: wp.vec3):
    """A step of body ``i`` in its transient: ``s`` (lightfall.kernels.motion.BodyStep, as
    load_step made it) returned as the step's outcome for finish_step (position, orientation,
    the rates for the output), the velocity and angular velocity stored as the transient's
    state. ``start`` is the body's first segment's pose at tau = 0 (offset, velocity and
    orientation; StillPose) and ``start_drift`` its flutter drift (m/s): where the transient
    ends in this step, that segment starts at the body's position like a splice's next
    segment, from the body's velocity (the mismatch left to blend out) and orientation."""
    # the step's start: the release time in the step that releases the body (s after the frame's start)
    t_in = float(launch.substep + 1) * launch.dt - s.step
    t0 = float(launch.clock[0] * launch.substeps) * launch.dt + t_in
    p0 = bodies.position[i]  # where the air is sampled
    u_wind = wind_air(p0, t0, wind, launch, colliders, volume)
    u_jet = jets_velocity(consts.jets, p0, t0)
    speed = s.speed
    limit = consts.transient_handover * speed
    if wp.length(u_jet) > limit:
        limit = -1.0  # no hand-over in a jet
    # the displacement from the release point (segment_origin) moved on: sampled at p0, integrated relative
    f = drag_flight(bodies.splice[i].blend_velocity, bodies.velocity[i], bodies.orientation[i], bodies.angular_velocity[i],
                    u_wind + u_jet, speed, consts.gravity, t_in, s.step, limit)
    origin = bodies.splice[i].segment_origin
    s.drift = 0.0  # no flutter drift carried in a transient
    s.flags = s.flags - (s.flags & FLAG_SLERP)
    s.tau = 0.0
    s.e1 = 1.0
    s.dv = wp.vec3(0.0, 0.0, 0.0)
    s.rel = f.position
    s.q = f.orientation
    s.v_still = f.velocity
    s.w_still = f.angular_velocity
    bodies.velocity[i] = f.velocity
    bodies.angular_velocity[i] = f.angular_velocity
    bodies.splice[i].blend_velocity = f.position
    if f.rest < 0.0:
        return s
    # the hand-over: the first segment starts here, as a splice's next segment would, and the
    # rest of the step is on its path (the caller's segment_step), carried by the wind
    bodies.splice[i].segment_origin = origin + (f.position - start.offset)
    if wind.enabled != 0:
        bodies.wind_velocity[i] = u_wind  # the wind it follows from here on, with its lag (wind_sample)
    s.dv = f.velocity - start.velocity - start_drift - u_wind
    bodies.splice[i].blend_velocity = s.dv
    s.u_carry = u_wind + start_drift
    s.shift = s.u_carry * f.rest
    s.tau = s.segment.omega * f.rest
    q_splice = wp.quat_inverse(start.orientation) * f.orientation
    bodies.splice_offset[i].splice_orientation = q_splice
    s.q_splice = q_splice
    s.new_splice_q = 1
    s.flags = (s.flags - (s.flags & FLAG_TRANSIENT)) | FLAG_SLERP
    return s
