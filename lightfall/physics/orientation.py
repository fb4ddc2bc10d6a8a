"""Orientation sources of the trajectory database: Eq. 4 and the Andersen-Pesavento-Wang model.

Paper Sect. 4.2 takes the orientation of a falling body from the 2D ODEs of Eq. 4 (the
Tanabe-Kaneko form, with Eq. 5's sign k), integrated by classical RK4. lightfall adds the
quasi-steady model of Andersen, Pesavento & Wang (JFM 541, 2005; "APW") as a better founded
second source. This module holds the host side of both:

- :class:`Eq4Params`, :class:`APWParams`: one parameter set each (frozen dataclasses);
- :func:`eq4_rhs`, :func:`apw_rhs`: the right-hand sides in numpy (the independent reference
  that the Warp kernels of :mod:`lightfall.kernels.ode` are checked against, with
  :func:`reference_solution`, scipy's ``solve_ivp``);
- :func:`integrate`: RK4 of many parameter sets in parallel on a Warp device, one thread each;
- :func:`summarize`: what a run does after its transient (flutter, tumble, steady glide), with
  its period, tilt range, descent and drift speeds.

Both models are nondimensional. State and output are ``(x, y, theta, xdot, ydot, omega)`` in the
lab frame: x horizontal, y vertical (up), theta the tilt of the chord counter-clockwise from the
+x axis (rad), their time derivatives. Eq. 4 measures lengths in chords and time in
sqrt(chord / g) (m = g = chord = 1); APW measures lengths in half-chords and time in
sqrt(a / g'), its velocities in body axes internally (:func:`integrate` returns lab velocities).

What we found (docs/design.md §4, §10), and this module reproduces (``tests/test_ode.py``):

- Eq. 4 *as printed* has the wrong sign on its lift term (:attr:`Eq4Params.lift_sign` = +1):
  the run decays to a steady glide. With the sign flipped (the default, -1), released from rest
  at theta0 = 0.8: A_perp = 4.1, A_par = 0.9, K = 7, K_theta = 21 flutters (period 9.12, descent
  0.193, |theta| <= 21.7 deg); K = 10, K_theta = 630 tumbles (descent 0.329, 55 deg below the
  horizontal). On K_theta = 3 K (the printed 3 pi rho_f) it flutters for K ~ 1.5-9.5.
- APW with C_T = 1.2, C_R = pi, A = 1.4, B = 1.0, mu1 = mu2 = 0.2 and a thin plate (beta = 0)
  flutters for I* ~ 0.2-1.2 (I* = 0.5: period 6.377, |theta| <= 42.3 deg) and tumbles cleanly at
  I* ~ 1.30-1.41 (I* = 1.35: half-turn 7.30, descent 0.407, drift 0.823).
"""

from __future__ import annotations

import math
from dataclasses import astuple, dataclass, field
from typing import Callable, Sequence

import numpy as np
import warp as wp
from pydantic import field_validator
from scipy.integrate import solve_ivp

from lightfall.errors import LightfallError, require_positive
from lightfall.kernels import ode
from lightfall.validation import config_dataclass, fail, real

MODELS = ("eq4", "apw")

#: Release tilt (rad) used when no initial state is given: 0.8 for Eq. 4 (docs/design.md §10); APW
#: is released slightly tilted (0.3) so it leaves the symmetric steady descent at once.
DEFAULT_RELEASE_THETA = {"eq4": 0.8, "apw": 0.3}


@config_dataclass("eq4.")
class Eq4Params:
    """One parameter set of Eq. 4 (paper Sect. 4.2) in our nondimensional reading (docs/design.md §4).

    Mass, gravity and chord are 1; lengths are in chords, time in sqrt(chord / g).
    """

    #: A_perp, drag coefficient normal to the plate (also the rotational damping of Eq. 4).
    a_perp: float = 4.1
    #: A_par, drag coefficient along the plate.
    a_par: float = 0.9
    #: Lift parameter K = pi rho_f L^2 / m (the lift is K k V^2 cos(beta)).
    lift: float = 7.0
    #: Torque coefficient K_theta (the printed 3 pi rho_f would be K_theta = 3 K).
    torque: float = 21.0
    #: Multiplier on the lift term as printed: -1 is our correction (docs/design.md §10), +1 the paper.
    lift_sign: float = -1.0
    #: Gravity added to the vertical acceleration (1 in these units).
    gravity: float = 1.0

    model = "eq4"

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value, info):
        return real(value, positive=info.field_name == "gravity")

    def row(self) -> tuple[float, ...]:
        """The kernel's parameter row (see :mod:`lightfall.kernels.ode`)."""
        return tuple(float(x) for x in astuple(self))


@config_dataclass("apw.")
class APWParams:
    """One parameter set of the Andersen-Pesavento-Wang quasi-steady model (JFM 541, 2005).

    Lengths are in half-chords a, time in sqrt(a / g'), g' the buoyancy-reduced gravity.
    Defaults are the published coefficients (docs/design.md §4) for a thin plate.
    """

    #: Dimensionless moment of inertia I* = rho_s b / (rho_f a) (b the half-thickness).
    i_star: float = 0.5
    #: Thickness ratio b / a (0: a thin plate).
    beta: float = 0.0
    #: C_T, translational circulation coefficient.
    c_t: float = 1.2
    #: C_R, rotational circulation coefficient.
    c_r: float = math.pi
    #: A, drag coefficient (isotropic part).
    a: float = 1.4
    #: B, drag anisotropy coefficient.
    b: float = 1.0
    #: mu1, linear rotational damping.
    mu1: float = 0.2
    #: mu2, quadratic rotational damping.
    mu2: float = 0.2

    model = "apw"

    @field_validator("*", mode="before")
    @classmethod
    def _finite(cls, value, info):
        x = real(value, positive=info.field_name == "i_star")
        if info.field_name == "beta" and not 0.0 <= x < 1.0:
            raise fail(f"{value!r} must be in [0, 1)")
        return x

    def row(self) -> tuple[float, ...]:
        """The kernel's parameter row (see :mod:`lightfall.kernels.ode`)."""
        return tuple(float(x) for x in astuple(self))


ModelParams = Eq4Params | APWParams


# ----------------------------------------------------------------------------------------------
# Right-hand sides in numpy (the reference the kernels are checked against)


def eq4_rhs(t: float, y, p: Eq4Params) -> np.ndarray:
    """d/dt of the lab state (x, y, theta, u, v, omega) under Eq. 4 with Eq. 5's k.

    alpha = arctan(u / v) (in (-pi/2, pi/2]; 0 at rest), beta = alpha + theta, k = +1 where
    sign(v) sin(beta) >= 0 else -1; the printed lift term is multiplied by ``p.lift_sign``.
    """
    _, _, th, u, v, w = (float(c) for c in y)
    if v != 0.0:
        alpha = math.atan(u / v)
    elif u > 0.0:
        alpha = math.pi / 2
    elif u < 0.0:
        alpha = -math.pi / 2
    else:
        alpha = 0.0
    beta = alpha + th
    sb, cb = math.sin(beta), math.cos(beta)
    sv = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    k = -1.0 if sv * sb < 0.0 else 1.0
    v2 = u * u + v * v
    st, ct = math.sin(th), math.cos(th)
    lf = p.lift_sign * k * p.lift * v2 * cb
    ax = -(p.a_perp * st * st + p.a_par * ct * ct) * u + (p.a_perp - p.a_par) * st * ct * v - lf * math.cos(alpha)
    ay = -(p.a_perp * ct * ct + p.a_par * st * st) * v + (p.a_perp - p.a_par) * st * ct * u + lf * math.sin(alpha) - p.gravity
    aw = -p.a_perp * w - p.torque * v2 * cb * sb
    return np.array([u, v, w, ax, ay, aw])


def apw_rhs(t: float, y, p: APWParams) -> np.ndarray:
    """d/dt of the APW state (x, y, theta, u, v, omega), (u, v) in body axes (chord, normal)."""
    _, _, th, u, v, w = (float(c) for c in y)
    vv = math.hypot(u, v)
    uv_over = u * v / vv if vv > 0.0 else 0.0
    aniso = (u * u - v * v) / (vv * vv) if vv > 0.0 else 0.0
    gam = (2.0 / math.pi) * (-p.c_t * uv_over + p.c_r * w)
    f = (p.a - p.b * aniso) * vv / math.pi
    tau = (p.mu1 + p.mu2 * abs(w)) * w
    st, ct = math.sin(th), math.cos(th)
    b2 = p.beta * p.beta
    du = ((p.i_star + 1.0) * v * w - gam * v - st - f * u) / (p.i_star + b2)
    dv = (-(p.i_star + b2) * u * w + gam * u - ct - f * v) / (p.i_star + 1.0)
    inertia = 0.25 * (p.i_star * (1.0 + b2) + 0.5 * (1.0 - b2) ** 2)
    dw = (-(1.0 - b2) * u * v - tau) / inertia
    return np.array([u * ct - v * st, u * st + v * ct, w, du, dv, dw])


def rhs(p: ModelParams) -> Callable:
    """The numpy right-hand side ``f(t, y)`` of one parameter set (either model)."""
    if isinstance(p, Eq4Params):
        return lambda t, y: eq4_rhs(t, y, p)
    if isinstance(p, APWParams):
        return lambda t, y: apw_rhs(t, y, p)
    raise LightfallError(f"orientation model: {type(p).__name__} is not Eq4Params or APWParams")


def to_lab(model: str, raw: np.ndarray) -> np.ndarray:
    """Lab state (x, y, theta, xdot, ydot, omega) from a model's raw state (``[..., 6]``)."""
    raw = np.asarray(raw, dtype=np.float64)
    if model == "eq4":
        return raw.copy()
    if model != "apw":
        raise LightfallError(f"orientation model: {model!r} is not one of {', '.join(MODELS)}")
    out = raw.copy()
    th, u, v = raw[..., 2], raw[..., 3], raw[..., 4]
    c, s = np.cos(th), np.sin(th)
    out[..., 3] = u * c - v * s
    out[..., 4] = u * s + v * c
    return out


def rest_state(theta0: float) -> np.ndarray:
    """Released from rest at tilt ``theta0`` (rad) at the origin."""
    return np.array([0.0, 0.0, float(theta0), 0.0, 0.0, 0.0])


def reference_solution(p: ModelParams, t_eval, state0=None, rtol: float = 1e-10, atol: float = 1e-12,
                       max_step: float = np.inf) -> np.ndarray:
    """An independent solution (scipy ``solve_ivp``, DOP853) at times ``t_eval``: lab ``[R, 6]``."""
    t_eval = np.asarray(t_eval, dtype=np.float64)
    y0 = rest_state(DEFAULT_RELEASE_THETA[p.model]) if state0 is None else np.asarray(state0, dtype=np.float64)
    sol = solve_ivp(rhs(p), (0.0, float(t_eval[-1])), y0, method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol,
                    max_step=max_step)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return to_lab(p.model, sol.y.T)


# ----------------------------------------------------------------------------------------------
# RK4 on a Warp device


@dataclass
class Runs:
    """Recorded RK4 runs of one model, many parameter sets (:func:`integrate`)."""

    #: ``"eq4"`` or ``"apw"``.
    model: str
    #: The parameter sets, one per run.
    params: tuple
    #: Step (model time units).
    dt: float
    #: Record times, float64[R] (model time units).
    t: np.ndarray
    #: Lab state (x, y, theta, xdot, ydot, omega) at the record times, float64[N, R, 6]
    #: (model length and time units, theta in rad).
    lab: np.ndarray
    #: The state at the end of the run as the model holds it (APW: body-axis velocities), float64[N, 6].
    final: np.ndarray = field(repr=False)


def _warp():
    wp.config.quiet = True
    wp.init()
    return wp


def warp_device(device):
    """``device`` (a Warp device or its name, e.g. ``"cpu"``, ``"cuda:0"``) as a Warp device, or a
    :class:`LightfallError` naming the devices there are."""
    wp = _warp()
    try:
        return wp.get_device(device)
    except (ValueError, RuntimeError) as e:
        names = ", ".join(d.alias for d in wp.get_devices())
        raise LightfallError(f"device: {device!r} is not a Warp device here ({e}); available: {names}") from None


def integrate(
    params: Sequence[ModelParams],
    t_end: float,
    dt: float,
    state0=None,
    record_from: float = 0.0,
    record_every: int = 1,
    device="cpu",
    chunks: int = 1,
    progress: Callable[[int], None] | None = None,
) -> Runs:
    """Classical RK4 of one model over many parameter sets in parallel (one Warp thread each).

    ``params``: parameter sets of one model. ``t_end``: run length and ``dt`` the step (model
    time units; ``t_end`` is rounded to whole steps). ``state0``: ``[N, 6]`` (or ``[6]``) initial
    model states, by default at rest at :data:`DEFAULT_RELEASE_THETA`. Every ``record_every``-th
    step from ``record_from`` on is recorded. ``chunks`` splits the run into that many launches
    and calls ``progress(steps_done)`` after each (for a progress bar). ``device``: a Warp device
    or its name.
    """
    params = tuple(params)
    if not params:
        raise LightfallError("integrate: no parameter sets given")
    model = params[0].model
    if any(p.model != model for p in params):
        raise LightfallError("integrate: parameter sets of different models; integrate each model separately")
    dt = require_positive("dt", dt)
    t_end = require_positive("t_end", t_end)
    n_steps = int(round(t_end / dt))
    if n_steps < 1:
        raise LightfallError(f"t_end: {t_end!r} is shorter than one step dt = {dt!r}")
    record_every = int(record_every)
    if record_every < 1:
        raise LightfallError(f"record_every: {record_every!r} must be >= 1")
    record_start = min(max(int(math.ceil(record_from / dt - 1e-9)), 0), n_steps)
    n_records = (n_steps - record_start) // record_every + 1
    n = len(params)
    if state0 is None:
        s0 = np.tile(rest_state(DEFAULT_RELEASE_THETA[model]), (n, 1))
    else:
        try:
            s0 = np.array(np.broadcast_to(np.asarray(state0, dtype=np.float64), (n, 6)))
        except ValueError:
            raise LightfallError(f"state0: shape {np.shape(state0)} is not [6] or [{n}, 6]") from None

    _warp()
    kernel = ode.eq4_rk4 if model == "eq4" else ode.apw_rk4
    dev = warp_device(device)
    p_arr = wp.array(np.array([p.row() for p in params], dtype=np.float64), dtype=wp.float64, device=dev)
    state = wp.array(s0, dtype=wp.float64, device=dev)
    records = wp.zeros((n, n_records, 6), dtype=wp.float64, device=dev)
    chunks = max(1, min(int(chunks), n_steps))
    bounds = np.linspace(0, n_steps, chunks + 1).round().astype(int)
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            wp.launch(kernel, dim=n, inputs=[p_arr, state, float(dt), int(b - a), int(a), record_start, record_every, records],
                      device=dev)
            if progress is not None:
                wp.synchronize_device(dev)
                progress(int(b - a))
    raw = records.numpy()
    t = (record_start + record_every * np.arange(n_records)) * dt
    return Runs(model=model, params=params, dt=dt, t=t, lab=to_lab(model, raw), final=state.numpy())


# ----------------------------------------------------------------------------------------------
# Analysis


def zero_crossings(t: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times where the sampled ``f`` changes sign (linear interpolation between samples), and
    the direction of each crossing (+1 rising, -1 falling). A sample exactly 0 counts once."""
    t = np.asarray(t, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)
    pos = f > 0
    idx = np.nonzero(pos[:-1] != pos[1:])[0]
    f0, f1 = f[idx], f[idx + 1]
    w = np.where(f1 != f0, f0 / np.where(f1 != f0, f0 - f1, 1.0), 0.0)
    times = t[idx] + w * (t[idx + 1] - t[idx])
    return times, np.where(pos[idx + 1], 1, -1)


@dataclass(frozen=True)
class MotionSummary:
    """What a run does after its transient (:func:`summarize`). Model units throughout."""

    #: ``"flutter"`` (theta oscillates, never turns over), ``"tumble"`` (theta turns one way),
    #: ``"steady"`` (theta settles), or ``"irregular"``.
    kind: str
    #: Flutter: full period between like turning points; tumble: mean time of a half turn (pi).
    period: float
    #: Relative spread (max - min) / mean of the half-period (flutter) or half-turn (tumble) times.
    period_spread: float
    #: Tilt range (rad) over the window (tumble: unwrapped, so large).
    theta_min: float
    theta_max: float
    #: Mean descent speed -dy/dt and horizontal drift speed dx/dt over the window.
    descent_speed: float
    drift_speed: float
    #: Half the horizontal extent of the path over the window.
    lateral_amplitude: float


def summarize(t: np.ndarray, lab: np.ndarray, t_from: float | None = None) -> MotionSummary:
    """Classify one recorded run (``lab`` ``[R, 6]`` at times ``t``) from ``t_from`` on."""
    t = np.asarray(t, dtype=np.float64)
    lab = np.asarray(lab, dtype=np.float64)
    if t_from is not None:
        keep = t >= t_from
        t, lab = t[keep], lab[keep]
    x, y, th, w = lab[:, 0], lab[:, 1], lab[:, 2], lab[:, 5]
    span = t[-1] - t[0]
    descent = -(y[-1] - y[0]) / span
    drift = (x[-1] - x[0]) / span
    lat = 0.5 * float(x.max() - x.min())
    kind, period, spread = "irregular", math.nan, math.nan
    tw, _ = zero_crossings(t, w)
    turns = (th.max() - th.min()) / math.pi
    if turns >= 4 and len(tw) == 0:
        kind = "tumble"
        tc, _ = zero_crossings(t, np.sin(th))
        d = np.diff(tc)
        period = float(d.mean())
        spread = float(np.ptp(d) / d.mean()) if len(d) > 1 else math.nan
    elif len(tw) >= 5 and turns < 1:
        d = np.diff(tw)
        period = float(2 * d.mean())
        spread = float(np.ptp(d) / d.mean())
        kind = "flutter" if np.ptp(th) > 1e-3 else "steady"
    elif np.ptp(th[len(th) // 2:]) < 1e-3:
        kind = "steady"
    return MotionSummary(kind, period, spread, float(th.min()), float(th.max()), float(descent), float(drift), lat)
