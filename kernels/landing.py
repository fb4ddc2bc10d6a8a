"""Landing: the ground contact of a body's outline and the settle that follows (Warp functions).

A body's outline is flat (its thickness neglected) and lies in the body's x-y plane: half
extents a along body x (the span or length) and b along body y (the chord), a box (rectangle)
or an ellipse (disk, ellipse, leaf). Under an orientation whose rotation matrix is R, the
outline's lowest point lies below the body's reference point by

- box: a |R_zx| + b |R_zy| (a corner),
- ellipse: sqrt((a R_zx)^2 + (b R_zy)^2) (the support function of the ellipse),

with R_zx, R_zy the heights of the body x and y axes. a = b = 0 is a point (the reference point
itself touches the ground).

The body touches the ground when its lowest outline point does; the step finds when within the
step from the clearance at the step's start and end (linear in between). From that contact the
body *settles* over ``settle_time`` T seconds, x = t / T from 0 to 1:

- the orientation q(t) = yaw(psi(t)) * turn(g(x) s) * q_c: q_c the orientation at contact, s the
  rotation vector of the smallest turn that lays the body's normal along +z or -z, whichever is
  nearer (the side it lands on; the heading kept), g = smoothstep (no rate jump at rest);
- the yaw psi(t) spins down from the contact's yaw rate r: psi' = r (1 - x)^2;
- the reference point slides horizontally from the contact point, its speed decaying from the
  contact's horizontal velocity v: v (1 - x)^2 (friction bringing it to rest with no jerk);
- its height keeps the lowest outline point on the ground: z = ground + depth(q(t)).

The velocities are the instantaneous rates of these formulas, and zero once at rest (x >= 1).
"""

from enum import IntEnum

import warp as wp


class Outline(IntEnum):
    """The outline kinds of ``Model.body_outline``."""

    BOX = 0  # rectangle (and any outline not known to be round: its bounding box)
    ELLIPSE = 1  # disk, ellipse, leaf


OUTLINE_ELLIPSE = wp.constant(int(Outline.ELLIPSE))


@wp.func
def outline_depth(q: wp.quat, half_size: wp.vec2, outline: int) -> float:
    """How far (m, >= 0) the lowest outline point lies below the reference point at orientation
    ``q``: a |R_zx| + b |R_zy| for a box, sqrt((a R_zx)^2 + (b R_zy)^2) for an ellipse."""
    zx = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))[2]
    zy = wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0))[2]
    if outline == OUTLINE_ELLIPSE:
        return wp.sqrt(half_size[0] * half_size[0] * zx * zx + half_size[1] * half_size[1] * zy * zy)
    return half_size[0] * wp.abs(zx) + half_size[1] * wp.abs(zy)


@wp.func
def outline_depth_rate(q: wp.quat, w: wp.vec3, half_size: wp.vec2, outline: int) -> float:
    """d/dt of :func:`outline_depth` (m/s) under the world angular velocity ``w`` (rad/s): the
    axes' heights change as (w x axis)_z."""
    ex = wp.quat_rotate(q, wp.vec3(1.0, 0.0, 0.0))
    ey = wp.quat_rotate(q, wp.vec3(0.0, 1.0, 0.0))
    dzx = wp.cross(w, ex)[2]
    dzy = wp.cross(w, ey)[2]
    a = half_size[0]
    b = half_size[1]
    if outline == OUTLINE_ELLIPSE:
        d = wp.sqrt(a * a * ex[2] * ex[2] + b * b * ey[2] * ey[2])
        if d < 1.0e-9:
            return 0.0
        return (a * a * ex[2] * dzx + b * b * ey[2] * dzy) / d
    return a * wp.sign(ex[2]) * dzx + b * wp.sign(ey[2]) * dzy


@wp.func
def contact_fraction(clearance_start: float, clearance_end: float) -> float:
    """Where in the step (0..1) the clearance of the lowest outline point, linear between its
    values at the step's start and end (m; the end's <= 0), reaches 0; 0 when the step starts
    on or below the ground."""
    if clearance_start <= 0.0:
        return 0.0
    return clearance_start / (clearance_start - clearance_end)


@wp.func
def flat_turn(q: wp.quat) -> wp.vec3:
    """The rotation vector (rad, world frame, horizontal) of the smallest turn that lays the body
    normal (body z) of ``q`` along +z or -z, whichever is nearer: at most pi / 2."""
    n = wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))
    target = wp.vec3(0.0, 0.0, 1.0)
    if n[2] < 0.0:
        target = wp.vec3(0.0, 0.0, -1.0)
    axis = wp.cross(n, target)
    s = wp.length(axis)
    if s < 1.0e-9:
        return wp.vec3(0.0, 0.0, 0.0)
    return axis * (wp.atan2(s, wp.abs(n[2])) / s)


@wp.func
def heading_turn(q0: wp.quat, q1: wp.quat) -> float:
    """The turn (rad, in (-pi, pi]) of the span's heading (body x projected on the ground) from
    ``q0`` to ``q1``; 0 while the span stands within about 6 deg of the vertical in either
    (its heading is then ill defined)."""
    s0 = wp.quat_rotate(q0, wp.vec3(1.0, 0.0, 0.0))
    s1 = wp.quat_rotate(q1, wp.vec3(1.0, 0.0, 0.0))
    c0 = s0[0] * s0[0] + s0[1] * s0[1]
    c1 = s1[0] * s1[0] + s1[1] * s1[1]
    if c0 < 0.01 or c1 < 0.01:
        return 0.0
    return wp.atan2(s0[0] * s1[1] - s0[1] * s1[0], s0[0] * s1[0] + s0[1] * s1[1])


@wp.struct
class SettlePose:
    """A settling body at one time: its pose and their rates."""

    position: wp.vec3  # m
    orientation: wp.quat
    velocity: wp.vec3  # m/s
    angular_velocity: wp.vec3  # rad/s, world frame
    at_rest: int  # != 0: the settle is over (x >= 1)


@wp.func
def settle_pose(elapsed: float, settle_time: float, contact: wp.vec3, slide: wp.vec3, q_contact: wp.quat,
                half_size: wp.vec2, outline: int, ground: float) -> SettlePose:
    """The settle ``elapsed`` s after contact (module docstring): ``contact`` the reference
    point's horizontal position at contact (m; its z unused), ``slide`` (v_x, v_y (m/s), yaw
    rate (rad/s)) at contact, ``q_contact`` the orientation then, ``settle_time`` T > 0 (s)."""
    out = SettlePose()
    x = wp.min(elapsed / settle_time, 1.0)
    left = 1.0 - x
    decay = left * left  # the speed's factor (1 - x)^2
    travel = settle_time * (1.0 - decay * left) / 3.0  # its integral over t, s
    turn = flat_turn(q_contact)
    g = x * x * (3.0 - 2.0 * x)
    psi = slide[2] * travel
    q_yaw = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), psi)
    q_turn = wp.quat_identity()
    a = wp.length(turn) * g
    if a > 1.0e-12:
        q_turn = wp.quat_from_axis_angle(turn / wp.length(turn), a)
    q = q_yaw * q_turn * q_contact
    w = wp.vec3(0.0, 0.0, slide[2] * decay) + wp.quat_rotate(q_yaw, turn * (6.0 * x * left / settle_time))
    out.orientation = q
    out.position = wp.vec3(contact[0] + slide[0] * travel, contact[1] + slide[1] * travel,
                           ground + outline_depth(q, half_size, outline))
    out.at_rest = 0
    if x >= 1.0:
        out.at_rest = 1
        out.velocity = wp.vec3(0.0, 0.0, 0.0)
        out.angular_velocity = wp.vec3(0.0, 0.0, 0.0)
        return out
    out.velocity = wp.vec3(slide[0] * decay, slide[1] * decay, outline_depth_rate(q, w, half_size, outline))
    out.angular_velocity = w
    return out
