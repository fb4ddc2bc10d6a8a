"""Intermittent regimes and smooth splices (docs/design.md §19), the kernels' side.

- **Episodes.** A body near the flutter-tumble boundary (lightfall.physics.regimes) is not of one
  primitive motion: it flutters (PF) for a while, tumbles (PT) for a while, and passes from one
  to the other now and then through a chaotic segment (TC). Its main regime is TC and its
  ``Model.body_episode`` holds (p_F, p_T): the probabilities that a flutter / tumble episode
  ends at a segment boundary (one per half period: geometric episodes of mean 1 / p segments);
  (0, 0) for every other body, which follows its regime's Markov chain (lightfall.physics.markov).
- **Smooth splices.** The orientation offset that turns out after a splice (or a release)
  starts with the rate mismatch between the old motion and the new one, so that the orientation
  and its rate are both continuous: the offset rotation vector is r(tau) = (r0 + r1 tau)
  (1 - S(tau / W)), S the smoothstep, W the blend window, r1 chosen so that the angular velocity
  at tau = 0 is the old one; the written angular velocity is the rate of that orientation,
  omega_seg + R(q_seg) J_l(r) dr/dt, J_l the left Jacobian of SO(3).
"""

import warp as wp

from lightfall.kernels.flags import MOTION_PF, MOTION_PT, MOTION_SD, MOTION_TC

#: Share of episode switches that pass through one chaotic (TC) segment (docs/design.md §19).
CHAOS_SWITCH_SHARE = wp.constant(0.5)


@wp.func
def episode_next(episode: wp.vec2, old: int, chain_next: int, u: float) -> int:
    """The next motion of a body with episodes ``episode`` = (p_F, p_T) (per-segment end
    probabilities of its flutter and tumble episodes) after ``old``, from the uniform ``u``;
    ``chain_next`` (its main regime's Markov step) where it has none ((0, 0)) or stays in its
    steady start. A flutter (tumble) episode ends with probability p_F (p_T): into a tumble
    (flutter), half the time through one chaotic segment; the steady start and a chaotic
    segment lead into a tumble with probability p_F / (p_F + p_T) (the stationary share of
    tumbling), else into a flutter."""
    pf = episode[0]
    pt = episode[1]
    if pf <= 0.0 and pt <= 0.0:
        return chain_next
    if old == MOTION_SD and chain_next == MOTION_SD:
        return MOTION_SD
    if old == MOTION_PF or old == MOTION_PT:
        p = pf
        other = MOTION_PT
        if old == MOTION_PT:
            p = pt
            other = MOTION_PF
        if u >= p:
            return old
        if u < p * CHAOS_SWITCH_SHARE:
            return MOTION_TC
        return other
    if u * (pf + pt) < pf:
        return MOTION_PT
    return MOTION_PF


@wp.func
def left_jacobian_apply(r: wp.vec3, v: wp.vec3, c1: float, c2: float) -> wp.vec3:
    """J_l(r) v of SO(3) (the world-frame angular velocity of exp(r) is J_l(r) dr/dt):
    v + c1 r x v + c2 r x (r x v), c1 = (1 - cos a) / a^2, c2 = (a - sin a) / a^3, a = |r|."""
    rv = wp.cross(r, v)
    return v + rv * c1 + wp.cross(r, rv) * c2


@wp.func
def left_jacobian_inverse_apply(r: wp.vec3, v: wp.vec3) -> wp.vec3:
    """J_l(r)^-1 v (|r| below 2 pi): v - r x v / 2 + c r x (r x v),
    c = 1 / a^2 - (1 + cos a) / (2 a sin a)."""
    a = wp.length(r)
    rv = wp.cross(r, v)
    c = float(1.0 / 12.0)  # the limit at a -> 0
    if a >= 1.0e-3:
        c = 1.0 / (a * a) - (1.0 + wp.cos(a)) / (2.0 * a * wp.sin(a))
    return v - rv * 0.5 + wp.cross(r, rv) * c


@wp.func
def offset_rate(q_seg: wp.quat, w_seg: wp.vec3, w_target: wp.vec3, r0: wp.vec3, omega: float) -> wp.vec3:
    """r1 (rad per unit tau, body frame of the new segment) that makes the orientation
    q_seg exp(r0 + r1 tau) turn at ``w_target`` (rad/s, world) at tau = 0, the new segment
    turning at ``w_seg`` there and its tau running at ``omega`` (rad/s)."""
    d = wp.quat_rotate_inv(q_seg, w_target - w_seg)
    return left_jacobian_inverse_apply(r0, d) / omega


#: An offset below this (rad, and rad per unit tau for its rate) is not turned out.
OFFSET_NEGLIGIBLE = wp.constant(1.0e-4)


@wp.func
def offset_negligible(r0: wp.vec3, r1: wp.vec3) -> bool:
    """Whether a splice offset (r0 rad, r1 rad per tau) is too small to be worth turning out."""
    return wp.length(r0) < OFFSET_NEGLIGIBLE and wp.length(r1) < OFFSET_NEGLIGIBLE


#: The release's offset (the random release tilt, a source's pose) turns out over this many
#: splice windows: a body starting from rest starts turning gently.
RELEASE_WINDOW_FACTOR = wp.constant(3.0)


@wp.func
def offset_window(window: float, segments: int) -> float:
    """The blend window (in tau) of an offset: ``window`` after a splice, RELEASE_WINDOW_FACTOR
    times it in the first segment (``segments`` = 0 segments completed since the release)."""
    if segments == 0:
        return window * RELEASE_WINDOW_FACTOR
    return window


@wp.struct
class OffsetPose:
    """The orientation with the splice offset turned out so far, and its angular velocity."""

    orientation: wp.quat
    angular_velocity: wp.vec3  # rad/s, world


@wp.func
def offset_pose(q_seg: wp.quat, w_seg: wp.vec3, r0: wp.vec3, r1: wp.vec3, tau: float, window: float,
                omega: float, want_rate: int) -> OffsetPose:
    """q_seg exp(r), r = (r0 + r1 tau) (1 - S(tau / window)) (rad), and with ``want_rate`` its
    angular velocity w_seg + R(q_seg) J_l(r) dr/dt (``omega`` rad/s the rate of tau)."""
    out = OffsetPose()
    x = wp.clamp(tau / window, 0.0, 1.0)
    keep = 1.0 - x * x * (3.0 - 2.0 * x)
    base = r0 + r1 * tau
    r = base * keep
    a = wp.length(r)
    sh = float(0.0)  # sin(a / 2) / a
    ch = float(1.0)  # cos(a / 2)
    c1 = float(0.5)  # (1 - cos a) / a^2
    c2 = float(1.0 / 6.0)  # (a - sin a) / a^3
    if a > 1.0e-3:
        s2 = wp.sin(0.5 * a)
        ch = wp.cos(0.5 * a)
        sh = s2 / a
        c1 = 2.0 * s2 * s2 / (a * a)
        c2 = (a - 2.0 * s2 * ch) / (a * a * a)
    else:
        sh = 0.5 - a * a / 48.0
        ch = 1.0 - a * a / 8.0
    out.orientation = q_seg * wp.quat(r[0] * sh, r[1] * sh, r[2] * sh, ch)
    out.angular_velocity = w_seg
    if want_rate != 0:
        dr = r1 * keep - base * (6.0 * x * (1.0 - x) / window)
        out.angular_velocity = w_seg + wp.quat_rotate(q_seg, left_jacobian_apply(r, dr, c1, c2)) * omega
    return out
