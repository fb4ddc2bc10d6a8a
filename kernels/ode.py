"""Classical fourth-order Runge-Kutta of the planar falling-plate ODEs, one thread per parameter set.

Two models, both in float64 (the RK4 order test needs the round-off far below the truncation
error). Host code (parameters, launching, analysis) is :mod:`lightfall.physics.orientation`.

**Eq. 4** of Xie & Miyata 2013 (the Tanabe-Kaneko form) in the nondimensional reading of
docs/design.md (Eq. 4 conventions): mass, gravity and chord are 1, gravity ``-gravity`` is added to the vertical
acceleration, ``lift`` is K = pi rho_f L^2 / m and ``torque`` is K_theta (the paper's 3 pi rho_f).
State ``(x, y, theta, u, v, omega)``: position (y up), tilt theta counter-clockwise from the +x
axis, and their rates. alpha = arctan(u / v) (in (-pi/2, pi/2]), beta = alpha + theta, and
Eq. 5's k = +1 when sign(v) sin(beta) >= 0, else -1. The printed lift term is multiplied by
``lift_sign``: -1 is the sign correction of docs/design.md (as printed, +1, the lift pushes the plate along its own
normal velocity and every run decays to a steady glide). Note that k makes the right-hand side
discontinuous (the lift jumps by 2 K V^2 cos(beta) where sin(beta) changes sign), so RK4 is
fourth order only between such instants.

Parameter row (``eq4_rk4`` ``params[i, :]``): ``a_perp, a_par, lift, torque, lift_sign, gravity``.

**Andersen-Pesavento-Wang** (JFM 541, 2005) quasi-steady model, nondimensional with the half
chord a as length (so the plate is 2 long), velocities in body axes: ``(x, y, theta, u, v, omega)``
with (u, v) the velocity along the chord and along its normal, theta counter-clockwise from +x,
lab velocity (u cos theta - v sin theta, u sin theta + v cos theta)::

    (I* + beta^2) du/dt = (I* + 1) v omega - Gamma v - sin(theta) - F_u
    (I* + 1)      dv/dt = -(I* + beta^2) u omega + Gamma u - cos(theta) - F_v
    1/4 (I* (1 + beta^2) + 1/2 (1 - beta^2)^2) domega/dt = -(1 - beta^2) u v - tau
    Gamma = 2/pi (-C_T u v / |V| + C_R omega)
    F_(u,v) = 1/pi (A - B (u^2 - v^2) / |V|^2) |V| (u, v)
    tau = (mu1 + mu2 |omega|) omega

with beta = b/a the thickness ratio (0: a thin plate) and I* = rho_s b / (rho_f a).

Parameter row (``apw_rk4`` ``params[i, :]``): ``i_star, beta, c_t, c_r, a, b, mu1, mu2``.

Both kernels advance ``state`` (``[N, 6]``, read and written in place) by ``n_steps`` steps of
``dt`` starting at global step ``step_offset`` (so a long run may be cut into several launches);
the state *before* global step j is recorded into ``records[i, r, :]`` for every
j = record_start + r * record_every (0 <= r < records.shape[1]) that falls in this launch, or
in its last state (j = step_offset + n_steps).
"""

import warp as wp

vec6d = wp.types.vector(length=6, dtype=wp.float64)

_ZERO = wp.constant(wp.float64(0.0))
_HALF = wp.constant(wp.float64(0.5))
_QUARTER = wp.constant(wp.float64(0.25))
_ONE = wp.constant(wp.float64(1.0))
_TWO = wp.constant(wp.float64(2.0))
_SIXTH = wp.constant(wp.float64(1.0 / 6.0))
_PI = wp.constant(wp.float64(3.141592653589793))
_HALF_PI = wp.constant(wp.float64(1.5707963267948966))


@wp.func
def eq4_rhs(
    s: vec6d,
    a_perp: wp.float64,
    a_par: wp.float64,
    lift: wp.float64,
    torque: wp.float64,
    lift_sign: wp.float64,
    gravity: wp.float64,
) -> vec6d:
    """d/dt (x, y, theta, u, v, omega) of Eq. 4 with Eq. 5's k (nondimensional; docs/design.md, Eq. 4 conventions)."""
    th = s[2]
    u = s[3]
    v = s[4]
    w = s[5]
    alpha = _ZERO
    if v != _ZERO:
        alpha = wp.atan(u / v)
    elif u > _ZERO:
        alpha = _HALF_PI
    elif u < _ZERO:
        alpha = -_HALF_PI
    beta = alpha + th
    sb = wp.sin(beta)
    cb = wp.cos(beta)
    sv = _ZERO
    if v > _ZERO:
        sv = _ONE
    elif v < _ZERO:
        sv = -_ONE
    k = _ONE
    if sv * sb < _ZERO:
        k = -_ONE
    v2 = u * u + v * v
    st = wp.sin(th)
    ct = wp.cos(th)
    lf = lift_sign * k * lift * v2 * cb
    ax = -(a_perp * st * st + a_par * ct * ct) * u + (a_perp - a_par) * st * ct * v - lf * wp.cos(alpha)
    ay = -(a_perp * ct * ct + a_par * st * st) * v + (a_perp - a_par) * st * ct * u + lf * wp.sin(alpha) - gravity
    aw = -a_perp * w - torque * v2 * cb * sb
    return vec6d(u, v, w, ax, ay, aw)


@wp.func
def apw_rhs(
    s: vec6d,
    i_star: wp.float64,
    beta: wp.float64,
    c_t: wp.float64,
    c_r: wp.float64,
    a: wp.float64,
    b: wp.float64,
    mu1: wp.float64,
    mu2: wp.float64,
) -> vec6d:
    """d/dt (x, y, theta, u, v, omega) of the Andersen-Pesavento-Wang model (body-axis u, v)."""
    th = s[2]
    u = s[3]
    v = s[4]
    w = s[5]
    vv = wp.sqrt(u * u + v * v)
    uv_over = _ZERO
    aniso = _ZERO
    if vv > _ZERO:
        uv_over = u * v / vv
        aniso = (u * u - v * v) / (vv * vv)
    gam = (_TWO / _PI) * (-c_t * uv_over + c_r * w)
    f = (a - b * aniso) * vv / _PI
    tau = (mu1 + mu2 * wp.abs(w)) * w
    st = wp.sin(th)
    ct = wp.cos(th)
    b2 = beta * beta
    du = ((i_star + _ONE) * v * w - gam * v - st - f * u) / (i_star + b2)
    dv = (-(i_star + b2) * u * w + gam * u - ct - f * v) / (i_star + _ONE)
    inertia = _QUARTER * (i_star * (_ONE + b2) + _HALF * (_ONE - b2) * (_ONE - b2))
    dw = (-(_ONE - b2) * u * v - tau) / inertia
    return vec6d(u * ct - v * st, u * st + v * ct, w, du, dv, dw)


@wp.func
def eq4_step(s: vec6d, dt: wp.float64, p0: wp.float64, p1: wp.float64, p2: wp.float64, p3: wp.float64,
             p4: wp.float64, p5: wp.float64) -> vec6d:
    """One classical RK4 step of Eq. 4."""
    k1 = eq4_rhs(s, p0, p1, p2, p3, p4, p5)
    k2 = eq4_rhs(s + (_HALF * dt) * k1, p0, p1, p2, p3, p4, p5)
    k3 = eq4_rhs(s + (_HALF * dt) * k2, p0, p1, p2, p3, p4, p5)
    k4 = eq4_rhs(s + dt * k3, p0, p1, p2, p3, p4, p5)
    return s + (dt * _SIXTH) * (k1 + _TWO * k2 + _TWO * k3 + k4)


@wp.func
def apw_step(s: vec6d, dt: wp.float64, p0: wp.float64, p1: wp.float64, p2: wp.float64, p3: wp.float64,
             p4: wp.float64, p5: wp.float64, p6: wp.float64, p7: wp.float64) -> vec6d:
    """One classical RK4 step of the Andersen-Pesavento-Wang model."""
    k1 = apw_rhs(s, p0, p1, p2, p3, p4, p5, p6, p7)
    k2 = apw_rhs(s + (_HALF * dt) * k1, p0, p1, p2, p3, p4, p5, p6, p7)
    k3 = apw_rhs(s + (_HALF * dt) * k2, p0, p1, p2, p3, p4, p5, p6, p7)
    k4 = apw_rhs(s + dt * k3, p0, p1, p2, p3, p4, p5, p6, p7)
    return s + (dt * _SIXTH) * (k1 + _TWO * k2 + _TWO * k3 + k4)


@wp.func
def _record(records: wp.array3d(dtype=wp.float64), i: int, j: int, record_start: int, record_every: int, s: vec6d):
    """Store ``s`` as the record of global step ``j`` of thread ``i``, if that step is recorded."""
    if j >= record_start:
        d = j - record_start
        if d % record_every == 0:
            r = d // record_every
            if r < records.shape[1]:
                for c in range(6):
                    records[i, r, c] = s[c]


@wp.func
def _load(state: wp.array2d(dtype=wp.float64), i: int) -> vec6d:
    return vec6d(state[i, 0], state[i, 1], state[i, 2], state[i, 3], state[i, 4], state[i, 5])


@wp.func
def _store(state: wp.array2d(dtype=wp.float64), i: int, s: vec6d):
    for c in range(6):
        state[i, c] = s[c]


@wp.kernel
def eq4_rk4(
    params: wp.array2d(dtype=wp.float64),
    state: wp.array2d(dtype=wp.float64),
    dt: wp.float64,
    n_steps: int,
    step_offset: int,
    record_start: int,
    record_every: int,
    records: wp.array3d(dtype=wp.float64),
):
    """Advance every parameter set of Eq. 4 by ``n_steps`` RK4 steps (one thread each)."""
    i = wp.tid()
    p0 = params[i, 0]
    p1 = params[i, 1]
    p2 = params[i, 2]
    p3 = params[i, 3]
    p4 = params[i, 4]
    p5 = params[i, 5]
    s = _load(state, i)
    for n in range(n_steps):
        _record(records, i, step_offset + n, record_start, record_every, s)
        s = eq4_step(s, dt, p0, p1, p2, p3, p4, p5)
    _record(records, i, step_offset + n_steps, record_start, record_every, s)
    _store(state, i, s)


@wp.kernel
def apw_rk4(
    params: wp.array2d(dtype=wp.float64),
    state: wp.array2d(dtype=wp.float64),
    dt: wp.float64,
    n_steps: int,
    step_offset: int,
    record_start: int,
    record_every: int,
    records: wp.array3d(dtype=wp.float64),
):
    """Advance every parameter set of the Andersen-Pesavento-Wang model by ``n_steps`` RK4 steps."""
    i = wp.tid()
    p0 = params[i, 0]
    p1 = params[i, 1]
    p2 = params[i, 2]
    p3 = params[i, 3]
    p4 = params[i, 4]
    p5 = params[i, 5]
    p6 = params[i, 6]
    p7 = params[i, 7]
    s = _load(state, i)
    for n in range(n_steps):
        _record(records, i, step_offset + n, record_start, record_every, s)
        s = apw_step(s, dt, p0, p1, p2, p3, p4, p5, p6, p7)
    _record(records, i, step_offset + n_steps, record_start, record_every, s)
    _store(state, i, s)
