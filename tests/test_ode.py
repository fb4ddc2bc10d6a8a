"""RK4 of Eq. 4 and of the Andersen-Pesavento-Wang model in a Warp kernel (paper Eq. 4; docs/design.md, Eq. 4 conventions)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.physics.orientation import (
    APWParams,
    Eq4Params,
    apw_rhs,
    eq4_rhs,
    integrate,
    reference_solution,
    rest_state,
    summarize,
    zero_crossings,
)


def numpy_rk4(f, y0, dt, n):
    y = np.asarray(y0, dtype=np.float64)
    out = [y]
    for _ in range(n):
        k1 = f(0.0, y)
        k2 = f(0.0, y + 0.5 * dt * k1)
        k3 = f(0.0, y + 0.5 * dt * k2)
        k4 = f(0.0, y + dt * k3)
        y = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        out.append(y)
    return np.array(out)


def eq5_k(lab):
    """Eq. 5's k along a lab trajectory [R, 6] (v != 0)."""
    u, v, th = lab[:, 3], lab[:, 4], lab[:, 2]
    beta = np.arctan(u / v) + th
    return np.where(np.sign(v) * np.sin(beta) >= 0, 1, -1)


def test_kernel_is_the_numpy_rk4(device):
    """The kernel computes classical RK4 of exactly the numpy right-hand sides (both models)."""
    for p, rhs in ((Eq4Params(), eq4_rhs), (APWParams(i_star=0.5), apw_rhs)):
        r = integrate([p], 10.0, 0.01, device=device)
        ref = numpy_rk4(lambda t, y: rhs(t, y, p), rest_state(0.8 if p.model == "eq4" else 0.3), 0.01, 1000)
        if p.model == "apw":  # the kernel reports lab velocities
            from lightfall.physics.orientation import to_lab

            ref = to_lab("apw", ref)
        assert r.lab.shape == (1, 1001, 6)
        np.testing.assert_allclose(r.lab[0], ref, rtol=0, atol=1e-11)


def test_rk4_is_fourth_order_on_eq4(device):
    """Halving the step divides the error by ~16 (flutter case, before Eq. 5's k first switches)."""
    p = Eq4Params()
    T = 4.5
    dense = reference_solution(p, np.linspace(1e-3, T, 400), rtol=1e-13, atol=1e-14)
    assert len(np.unique(eq5_k(dense))) == 1  # k is constant on this window: the RHS is smooth
    ref = dense[-1]
    errors = []
    for dt in (0.02, 0.01, 0.005):
        r = integrate([p], T, dt, device=device)
        errors.append(np.abs(r.lab[0, -1] - ref).max())
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 14.0) & (ratios < 18.5)), (errors, ratios)


def test_rk4_agrees_with_solve_ivp_on_a_flutter(device):
    """Against scipy's DOP853 at rtol 1e-10: to 1e-8 while the RHS is smooth; over two flutter
    periods, across the jumps of Eq. 5's k (where classical RK4 is only first order), to ~1e-3,
    and the limit cycle's period and tilt amplitude agree to 0.1 %."""
    p = Eq4Params()
    t = np.arange(0.0, 4.5 + 1e-9, 0.05)
    ref = reference_solution(p, t, rtol=1e-10, atol=1e-12)
    r = integrate([p], 4.5, 0.005, record_every=10, device=device)
    np.testing.assert_allclose(r.lab[0], ref, rtol=0, atol=1e-8)

    t = np.arange(0.0, 20.0 + 1e-9, 0.01)
    ref = reference_solution(p, t, rtol=1e-10, atol=1e-12, max_step=0.01)
    assert np.count_nonzero(np.diff(eq5_k(ref[1:]))) >= 3  # the window crosses the jumps of k
    r = integrate([p], 20.0, 0.001, record_every=10, device=device)
    assert np.abs(r.lab[0] - ref).max() < 2e-3

    t = np.arange(150.0, 200.0 + 1e-9, 0.005)
    ref = reference_solution(p, t, rtol=1e-10, atol=1e-12, max_step=0.05)
    r = integrate([p], 200.0, 0.001, record_from=150.0, record_every=5, device=device)
    a, b = summarize(t, ref), summarize(r.t, r.lab[0])
    assert a.kind == b.kind == "flutter"
    assert b.period == pytest.approx(a.period, rel=1e-3)
    assert b.theta_max == pytest.approx(a.theta_max, rel=1e-3)


def test_eq4_as_printed_glides_and_corrected_flutters_and_tumbles(device):
    """Eq. 4 (docs/design.md, Eq. 4 conventions): the printed lift sign decays to a steady glide; flipped, K = 7, K_theta = 21
    flutters (period 9.124, descent 0.193, |theta| <= 21.7 deg) and K = 10, K_theta = 630 tumbles
    (1.223 per turn, descent 0.329, 55 deg below the horizontal)."""
    ps = [Eq4Params(lift_sign=+1.0), Eq4Params(), Eq4Params(lift=10.0, torque=630.0)]
    r = integrate(ps, 260.0, 0.002, record_from=200.0, record_every=2, device=device)
    printed, flutter, tumble = (summarize(r.t, r.lab[i]) for i in range(3))
    assert printed.kind == "steady"

    assert flutter.kind == "flutter"
    assert flutter.period == pytest.approx(9.124, abs=0.01)
    assert flutter.descent_speed == pytest.approx(0.193, abs=0.002)
    assert flutter.lateral_amplitude == pytest.approx(0.45, abs=0.01)
    assert math.degrees(flutter.theta_max) == pytest.approx(21.7, abs=0.2)
    assert math.degrees(-flutter.theta_min) == pytest.approx(21.7, abs=0.2)
    w = r.lab[1, :, 5]
    assert w.min() < 0 < w.max()  # theta oscillates and never turns over
    assert np.ptp(r.lab[1, :, 2]) < math.pi / 2

    assert tumble.kind == "tumble"
    w = r.lab[2, :, 5]
    assert np.all(w < 0) or np.all(w > 0)  # theta turns monotonically
    assert 2 * tumble.period == pytest.approx(1.223, abs=0.005)
    assert tumble.descent_speed == pytest.approx(0.329, abs=0.002)
    glide = math.degrees(math.atan2(tumble.descent_speed, abs(tumble.drift_speed)))
    assert glide == pytest.approx(55.0, abs=1.0)


def test_apw_flutters_and_tumbles(device):
    """Andersen, Pesavento and Wang (JFM 541, 2005): APW I* = 0.5 flutters (period 6.377, |theta| <= 42.3 deg, lateral +-1.12);
    I* = 1.35 tumbles cleanly (half-turn ~7.30, descent ~0.408, drift ~0.825)."""
    ps = [APWParams(i_star=0.5), APWParams(i_star=1.35)]
    r = integrate(ps, 300.0, 0.005, record_from=200.0, device=device)
    f, t = summarize(r.t, r.lab[0]), summarize(r.t, r.lab[1])
    assert f.kind == "flutter"
    assert f.period == pytest.approx(6.377, abs=0.005)
    assert math.degrees(f.theta_max) == pytest.approx(42.3, abs=0.1)
    assert f.lateral_amplitude == pytest.approx(1.12, abs=0.01)
    assert t.kind == "tumble"
    assert t.period == pytest.approx(7.30, abs=0.02)
    assert t.period_spread < 1e-3
    assert t.descent_speed == pytest.approx(0.408, abs=0.005)
    assert abs(t.drift_speed) == pytest.approx(0.825, abs=0.02)
    w = r.lab[1, :, 5]
    assert np.all(w < 0) or np.all(w > 0)


def test_many_parameter_sets_in_one_launch(device):
    """One thread per parameter set: a batch equals the runs one by one; chunked launches equal one."""
    ps = [Eq4Params(lift=k, torque=3 * k) for k in (2.0, 5.0, 8.0)]
    batch = integrate(ps, 5.0, 0.01, device=device)
    chunked = integrate(ps, 5.0, 0.01, chunks=7, device=device)
    np.testing.assert_array_equal(batch.lab, chunked.lab)
    for i, p in enumerate(ps):
        np.testing.assert_array_equal(integrate([p], 5.0, 0.01, device=device).lab[0], batch.lab[i])


def test_zero_crossings():
    t = np.linspace(0, 2 * math.pi, 2001)
    times, dirs = zero_crossings(t, np.sin(t + 0.1))
    np.testing.assert_allclose(times, [math.pi - 0.1, 2 * math.pi - 0.1], atol=1e-6)
    assert list(dirs) == [-1, 1]


def test_parameter_errors():
    with pytest.raises(LightfallError, match="i_star"):
        APWParams(i_star=0.0)
    with pytest.raises(LightfallError, match="lift"):
        Eq4Params(lift=float("nan"))
    with pytest.raises(LightfallError, match="different models"):
        integrate([Eq4Params(), APWParams()], 1.0, 0.01)
