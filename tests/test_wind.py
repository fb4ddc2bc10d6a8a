"""The wind field (paper Sect. 6.1, Eqs. 14-18; docs/design.md §7).

Where the tolerances come from:

- Mode amplitudes are exact (random phases only), so every synthesised slice has exactly the
  target deviations, and the frame's gain restores the variance lost to interpolation exactly
  (lightfall.shot.wind): sigma is checked to 1e-3 (float32 rounding is ~1e-6).
- The mean (f = 0) mode is zero and the interpolation weights sum to 1, so the spatial mean of a
  frame is the mean wind up to float32 rounding of the sums: 1e-4 m/s.
- Spectrum slopes: the radially averaged spectrum of an exact |f|^-8/3 field, fitted over the
  integer rings 1..N/2, gives -2.63 on a 128 grid (ring binning), inside the +-0.15 asked for.
  Interpolating the twice-finer slices keeps >= 95 % of the power up to the grid's Nyquist
  frequency at any offset (worst case computed from the spline's transfer function: -2.64; with
  the time interpolation -2.68). Without oversampling the top octave is damped at half-cell
  offsets, so that case is fitted up to half the Nyquist frequency.
- Frame-to-frame correlation at 1/24 s and 3 m/s: a shift of 0.25 cell; from the spectrum the
  expected correlation is ~0.996; > 0.95 is required.
- The gust a point moving with the mean wind meets: the modes' turning rates are normal with
  integral time T_L (lightfall.shot.wind.turning_rates), so its expected autocorrelation is
  exp(-(pi/4) (tau/T_L)^2): 0.5 at 0.94 T_L, 0.04 at 2 T_L. A few large modes hold most of the
  variance, so one seed's estimate scatters by ~0.2; averaged over 4 seeds, crossing 0.5
  between 0.5 T_L (R = 0.82 expected) and 2 T_L is asked for. (With the rates of the whole
  field's period instead, 1 cycle per minute at the largest scales, it crossed at ~10 s, 3.8 T_L.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.shot.wind import (
    BETA,
    KARMAN,
    Wind,
    WindSettings,
    friction_velocity,
    height_scale,
    log_law,
    radial_power_spectrum,
    spectral_amplitudes,
    synthesize,
)

SLOPE_2D = -(BETA + 2 - 1)  # Eq. 17 with n = 2: -8/3


@pytest.fixture(scope="module")
def wind(device):
    """3 m/s at 2 m towards 30 degrees, 128^2 cells of 0.5 m (the defaults otherwise)."""
    return Wind(WindSettings(speed=3.0, reference_height=2.0, direction=30.0), device)


def fit_slope(f, p, fmax=None):
    keep = np.ones_like(f, dtype=bool) if fmax is None else f <= fmax
    return float(np.polyfit(np.log(f[keep]), np.log(p[keep]), 1)[0])


# ----------------------------------------------------------------------------------------------
# Log law, Eq. 16, Eq. 18


def test_log_law_against_hand_computed_values():
    # 3 m/s at 2 m over z0 = 0.3 m: u* = 0.4 * 3 / ln(2 / 0.3) = 1.2 / 1.8971200 = 0.6325377
    us = friction_velocity(3.0, 2.0, 0.3)
    assert us == pytest.approx(0.6325377464579208, rel=1e-12)
    # U(10 m) = (u* / 0.4) ln(10 / 0.3) = 1.5813444 * 3.5065579 = 5.5450756
    assert log_law(10.0, us, 0.3) == pytest.approx(5.545075575487516, rel=1e-12)
    # U(1 m) = 1.5813444 * ln(3.3333) = 1.9038956
    assert log_law(1.0, us, 0.3) == pytest.approx(1.903895611112377, rel=1e-12)
    assert log_law(2.0, us, 0.3) == pytest.approx(3.0, rel=1e-14)
    # 4 m/s at 10 m over z0 = 0.1 m: u* = 1.6 / ln(100) = 0.3474356; U(5 m) = 4 ln 50 / ln 100 = 3.3979400
    us2 = friction_velocity(4.0, 10.0, 0.1)
    assert us2 == pytest.approx(0.34743558552260145, rel=1e-12)
    assert log_law(5.0, us2, 0.1) == pytest.approx(3.3979400086720375, rel=1e-12)
    assert KARMAN == 0.40


def test_mean_speed_is_zero_at_and_below_z0():
    us = friction_velocity(3.0, 2.0, 0.3)
    assert log_law(0.3, us, 0.3) == 0.0
    np.testing.assert_array_equal(log_law(np.array([-1.0, 0.0, 0.1, 0.3]), us, 0.3), 0.0)
    assert log_law(0.30001, us, 0.3) > 0.0
    np.testing.assert_array_equal(height_scale(np.array([-1.0, 0.0, 0.2, 0.3]), 2.0, 0.3), 0.0)


def test_height_scaling_eq18():
    # ln(1 / 0.3) / ln(2 / 0.3) = 1.2039728 / 1.8971200 = 0.6346319; at 4 m: 2.5902672 / 1.8971200 = 1.3653681
    assert height_scale(1.0, 2.0, 0.3) == pytest.approx(0.6346318703707924, rel=1e-12)
    assert height_scale(4.0, 2.0, 0.3) == pytest.approx(1.3653681296292077, rel=1e-12)
    assert height_scale(2.0, 2.0, 0.3) == 1.0
    # Eq. 18 applied to the mean at h0 reproduces the log law at every height
    us = friction_velocity(3.0, 2.0, 0.3)
    z = np.array([0.31, 0.5, 1.0, 3.0, 10.0])
    np.testing.assert_allclose(height_scale(z, 2.0, 0.3) * 3.0, log_law(z, us, 0.3), rtol=1e-12)


def test_spectral_amplitudes_eq16():
    us = friction_velocity(3.0, 2.0, 0.3)
    a_u, a_v, a_w = spectral_amplitudes(us, 3.0, 2.0)
    # A_u = u* (U / h)^(2/3) = 0.6325377 * 1.5^(2/3) = 0.6325377 * 1.3103707 = 0.8288589
    assert a_u == pytest.approx(0.8288589277709424, rel=1e-12)
    assert a_v / a_u == pytest.approx(0.88, rel=1e-14)
    assert a_w / a_u == pytest.approx(0.55, rel=1e-14)


def test_device_height_scale_and_log_law_of_the_grid(wind):
    """The device Eq. 18 (through wind_at) equals the host one, and the grid mean scaled to z is U(z)."""
    nx, ny = wind.shape
    ii, jj = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    xy = np.stack([ii.ravel(), jj.ravel()], axis=1) * wind.cell_size + np.asarray(wind.origin, dtype=np.float64)
    ref = wind.sample(np.column_stack([xy, np.zeros(len(xy))]), scale_height=False).astype(np.float64)
    for z in (-1.0, 0.0, 0.2, 0.3, 0.5, 1.0, 2.0, 4.0):
        got = wind.sample(np.column_stack([xy, np.full(len(xy), z)]), scale_height=True).astype(np.float64)
        s = height_scale(z, wind.reference_height, wind.z0)
        np.testing.assert_allclose(got, s * ref, rtol=2e-6, atol=1e-6)
        mean = got.mean(axis=0)
        u_z = log_law(z, wind.friction_velocity, wind.z0)
        np.testing.assert_allclose(mean[:2], u_z * wind.direction, atol=1e-4)
        if z <= wind.z0:
            assert np.all(got == 0.0)


# ----------------------------------------------------------------------------------------------
# Spectrum, deviations, mean


def test_spectrum_slope_of_one_frame(wind):
    """Any frame, the whole band up to the grid's Nyquist frequency. Besides t = 0 (whole-cell
    offset, on a slice), the worst cases of the interpolation: wind at 30 deg and 6 cells/s,
    t = 0.5 / (6 cos 30) puts x half a cell off; t = 0.9375 s is halfway between slices."""
    for t in (0.0, 0.5 / (6 * math.cos(math.radians(30))), 0.9375, 17.3):
        wind.update(t)
        fl = wind.fluctuation()
        for c in range(3):
            f, p = radial_power_spectrum(fl[..., c], wind.cell_size)
            assert fit_slope(f, p) == pytest.approx(SLOPE_2D, abs=0.15), (t, c)


def test_without_oversampling_the_slope_holds_up_to_half_nyquist(device):
    w = Wind(WindSettings(speed=3.0, direction=45.0, oversample=1, time_slices=8), device)
    t_half = 0.5 / (6 / math.sqrt(2))  # half a cell off along x and y: the top octave is damped
    for t in (0.0, t_half):
        w.update(t)
        fl = w.fluctuation()
        f, p = radial_power_spectrum(fl[..., 0], w.cell_size)
        assert fit_slope(f, p, 0.25 / w.cell_size) == pytest.approx(SLOPE_2D, abs=0.15)
        assert fl[..., 0].std() == pytest.approx(2.5 * w.friction_velocity, rel=1e-3)
    w.update(0.0)
    f, p = radial_power_spectrum(w.fluctuation()[..., 0], w.cell_size)
    assert fit_slope(f, p) == pytest.approx(SLOPE_2D, abs=0.15)


def test_one_dimensional_cut_has_kolmogorov_slope():
    """A 1D cut of the n = 2 field has Kolmogorov's |f|^-5/3 (the beta of Eq. 16)."""
    syn = synthesize(WindSettings(speed=3.0, cells=256, time_slices=8), prefilter=False, oversample=1)
    u = syn.slices[0, :, :, 0].astype(np.float64)
    p = (np.abs(np.fft.rfft(u, axis=0)) ** 2).mean(axis=1)[1:]
    f = np.arange(1, len(p) + 1)
    assert fit_slope(f, p) == pytest.approx(-BETA, abs=0.15)


def test_deviations_and_ratios_over_a_large_grid(device):
    s = WindSettings(speed=5.0, reference_height=3.0, direction=-70.0, cells=256, time_slices=8, seed=7)
    w = Wind(s, device)
    us = s.friction_velocity
    for t in (0.0, 0.41, 3.7, 31.9):
        w.update(t)
        sig = w.fluctuation().std(axis=(0, 1))
        assert sig[0] == pytest.approx(2.5 * us, rel=1e-3)
        assert sig[1] / sig[0] == pytest.approx(0.88, rel=0.05)
        assert sig[2] / sig[0] == pytest.approx(0.55, rel=0.05)


def test_deviation_does_not_depend_on_resolution(device):
    for cells, size in ((64, 1.0), (128, 0.5)):
        w = Wind(WindSettings(speed=3.0, cells=cells, cell_size=size, time_slices=8), device)
        w.update(0.3)
        assert w.fluctuation()[..., 0].std() == pytest.approx(2.5 * w.friction_velocity, rel=1e-3)


def test_mean_equals_log_law_along_the_wind(wind):
    assert wind.mean_speed == pytest.approx(3.0, rel=1e-12)
    d = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    np.testing.assert_allclose(np.asarray(wind.mean_velocity), [3.0 * d[0], 3.0 * d[1], 0.0], rtol=1e-6)
    for t in (0.0, 0.123, 7.7, 59.99):
        wind.update(t)
        mean = wind.numpy().astype(np.float64).mean(axis=(0, 1))
        np.testing.assert_allclose(mean, [3.0 * d[0], 3.0 * d[1], 0.0], atol=1e-4)


def test_release_height_differs_from_reference_height(device):
    s = WindSettings(speed=4.0, reference_height=10.0, z0=0.1, release_height=5.0, cells=32, time_slices=8)
    w = Wind(s, device)
    assert w.reference_height == 5.0
    assert w.mean_speed == pytest.approx(3.3979400086720375, rel=1e-12)
    assert w.numpy()[..., 0].astype(np.float64).mean() == pytest.approx(w.mean_speed, abs=1e-4)


# ----------------------------------------------------------------------------------------------
# Bilinear sampling (sample_wind, through the sample_wind_points kernel)


def _sample(device, grid_np, origin, cell_size, points):
    import warp as wp

    from lightfall.kernels import wind as kw

    grid = wp.array(np.asarray(grid_np, dtype=np.float32), dtype=wp.vec3, device=device)
    pts = wp.array(np.asarray(points, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)
    out = wp.zeros(len(pts), dtype=wp.vec3, device=device)
    wp.launch(kw.sample_wind_points, dim=len(pts), device=device,
              inputs=[grid, wp.vec2(*origin), float(cell_size), 2.0, 0.3, 0, pts, out])
    return out.numpy().astype(np.float64)


def _bilinear_reference(g, origin, cell_size, p):
    nx, ny = g.shape[:2]
    gx = (p[:, 0] - origin[0]) / cell_size
    gy = (p[:, 1] - origin[1]) / cell_size
    i0, j0 = np.floor(gx).astype(int), np.floor(gy).astype(int)
    tx, ty = (gx - i0)[:, None], (gy - j0)[:, None]
    i0, j0 = i0 % nx, j0 % ny
    i1, j1 = (i0 + 1) % nx, (j0 + 1) % ny
    return ((1 - tx) * (1 - ty) * g[i0, j0] + tx * (1 - ty) * g[i1, j0] + (1 - tx) * ty * g[i0, j1]
            + tx * ty * g[i1, j1])


def test_bilinear_sampling_exact_at_nodes(device):
    rng = np.random.default_rng(1)
    g = rng.normal(size=(5, 4, 3)).astype(np.float32)
    origin, h = (-1.25, 0.75), 0.5  # dyadic: node positions are exact in float32
    ii, jj = np.meshgrid(np.arange(5), np.arange(4), indexing="ij")
    p = np.column_stack([origin[0] + h * ii.ravel(), origin[1] + h * jj.ravel(), np.full(20, 7.0)])
    got = _sample(device, g, origin, h, p)
    np.testing.assert_array_equal(got, g.reshape(-1, 3).astype(np.float64))
    # any origin and spacing: exact to float32 rounding of the node position
    origin2, h2 = (0.3, -2.1), 0.37
    p2 = np.column_stack([origin2[0] + h2 * ii.ravel(), origin2[1] + h2 * jj.ravel(), np.zeros(20)])
    np.testing.assert_allclose(_sample(device, g, origin2, h2, p2), g.reshape(-1, 3), rtol=0, atol=1e-5)


def test_bilinear_sampling_linear_between_nodes(device):
    rng = np.random.default_rng(2)
    g = rng.normal(size=(6, 5, 3)).astype(np.float32)
    origin, h = (-1.25, 0.75), 0.5
    # along x between nodes (2, 3) and (3, 3), and along y between (4, 1) and (4, 2)
    t = np.linspace(0.0, 1.0, 17)
    px = np.column_stack([origin[0] + h * (2 + t), np.full_like(t, origin[1] + 3 * h), np.zeros_like(t)])
    np.testing.assert_allclose(_sample(device, g, origin, h, px),
                               (1 - t)[:, None] * g[2, 3] + t[:, None] * g[3, 3], atol=2e-6)
    py = np.column_stack([np.full_like(t, origin[0] + 4 * h), origin[1] + h * (1 + t), np.zeros_like(t)])
    np.testing.assert_allclose(_sample(device, g, origin, h, py),
                               (1 - t)[:, None] * g[4, 1] + t[:, None] * g[4, 2], atol=2e-6)
    # anywhere: the bilinear blend of the four nodes
    p = np.column_stack([rng.uniform(-1.25, 1.75, 200), rng.uniform(0.75, 3.25, 200), np.zeros(200)])
    np.testing.assert_allclose(_sample(device, g, origin, h, p), _bilinear_reference(g.astype(np.float64), origin, h, p),
                               atol=2e-5)


def test_bilinear_sampling_periodic_across_edges(device):
    rng = np.random.default_rng(3)
    g = rng.normal(size=(6, 5, 3)).astype(np.float32)
    origin, h = (-1.25, 0.75), 0.5
    lx, ly = 6 * h, 5 * h
    p = np.column_stack([rng.uniform(-1.25, 1.75, 50), rng.uniform(0.75, 3.25, 50), np.zeros(50)])
    base = _sample(device, g, origin, h, p)
    for sx, sy in ((1, 0), (0, 1), (-1, 0), (0, -2), (3, -1), (-7, 4)):
        q = p + np.array([sx * lx, sy * ly, 0.0])
        np.testing.assert_allclose(_sample(device, g, origin, h, q), base, atol=5e-5)
    # the last cell joins node nx-1 to node 0 (and ny-1 to 0)
    t = np.linspace(0.0, 1.0, 9)
    pe = np.column_stack([origin[0] + h * (5 + t), np.full_like(t, origin[1] + 2 * h), np.zeros_like(t)])
    np.testing.assert_allclose(_sample(device, g, origin, h, pe),
                               (1 - t)[:, None] * g[5, 2] + t[:, None] * g[0, 2], atol=2e-6)
    pe = np.column_stack([np.full_like(t, origin[0] + h), origin[1] - h * t, np.zeros_like(t)])
    np.testing.assert_allclose(_sample(device, g, origin, h, pe),
                               (1 - t)[:, None] * g[1, 0] + t[:, None] * g[1, 4], atol=2e-6)


# ----------------------------------------------------------------------------------------------
# Time: correlation, advection, periodicity


def test_consecutive_frames_strongly_correlated(wind):
    for t in (0.0, 3.21, wind.evolution_period - 0.01):  # the last crosses the evolution period's wrap
        wind.update(t)
        a = wind.fluctuation()
        wind.update(t + 1.0 / 24.0)
        b = wind.fluctuation()
        for c in range(3):
            r = np.corrcoef(a[..., c].ravel(), b[..., c].ravel())[0, 1]
            assert r > 0.95, (t, c, r)


def test_field_advects_at_the_mean_speed(wind):
    dt = 2.0
    wind.update(1.0)
    a = wind.fluctuation()
    wind.update(1.0 + dt)
    b = wind.fluctuation()
    expect = wind.mean_speed * dt * wind.direction / wind.cell_size  # (10.39, 6.0) cells
    for c in range(3):
        xc = np.fft.ifft2(np.conj(np.fft.fft2(a[..., c])) * np.fft.fft2(b[..., c])).real
        i, j = np.unravel_index(np.argmax(xc), xc.shape)
        n = np.array(xc.shape)
        shift = (np.array([i, j]) + n // 2) % n - n // 2
        assert np.all(np.abs(shift - expect) <= 1.0), (shift, expect)


def test_lagrangian_time_and_default_period_hand_computed():
    # 3 m/s at 2 m over the default z0 = 0.03 m: u* = 1.2 / ln(2 / 0.03) = 0.2857343,
    # sigma_w = 0.55 * 2.5 u* = 0.3928847 m/s, T_L = 0.5 * 2 / sigma_w = 2.545276 s (Hanna 1982),
    # default period 6 pi T_L = 47.98 s
    s = WindSettings(speed=3.0, reference_height=2.0)
    assert s.z0 == 0.03
    assert s.lagrangian_time == pytest.approx(2.545276, rel=1e-6)
    assert s.period == pytest.approx(47.97732, rel=1e-6)
    assert WindSettings(speed=3.0, evolution_period=20.0).period == 20.0
    assert WindSettings(speed=0.0).period == 60.0  # still air: no rates, any period


def test_turning_rates_follow_the_surface_layer_and_kolmogorov():
    """Large eddies turn at the Lagrangian rate, eddies smaller than h0 faster as l^(-2/3);
    over the modes the rates are normal with the scale sqrt(pi / 2) / T_L; nothing turns more
    than a quarter cycle between slices."""
    s = WindSettings(speed=4.0, reference_height=2.0, cells=128, time_slices=64, seed=5)
    syn = synthesize(s, prefilter=False, oversample=1)
    nx, ny = s.cells
    kx, ky = np.meshgrid(np.fft.fftfreq(nx, s.cell_size), np.fft.fftfreq(ny, s.cell_size), indexing="ij")
    fr = np.hypot(kx, ky)
    rate = 2.0 * np.pi * syn.cycles / s.period  # rad/s
    big = (fr > 0) & (fr <= 1.0 / s.height)
    expect = math.sqrt(math.pi / 2.0) / s.lagrangian_time
    # the rms of a normal sample of ~2400 modes, rounded to whole cycles, to a few per cent
    assert np.sqrt(np.mean(rate[big] ** 2)) == pytest.approx(expect, rel=0.06)
    assert np.array_equal(syn.cycles, -syn.cycles[(-np.arange(nx)) % nx][:, (-np.arange(ny)) % ny])  # real field
    assert np.abs(syn.cycles).max() <= s.time_slices // 4
    # eddies of 1..1.4 m (h0 f = 1.4..2) turn faster by (h0 f)^(2/3) = 1.25..1.59
    small = (fr >= 0.7) & (fr <= 1.0)
    ratio = np.sqrt(np.mean(rate[small] ** 2)) / expect
    assert 1.2 < ratio < 1.65


def test_deviation_is_exact_between_slices_at_the_default_rates(device):
    """With the default 32 slices the energetic modes turn up to a quarter cycle between slices;
    the frame's gain still restores sigma_u exactly at any time (the Eulerian statistics do not
    depend on the rates)."""
    s = WindSettings(speed=5.0, reference_height=2.0, cells=128, seed=2)
    w = Wind(s, device)
    step = w.evolution_period / w.time_slices
    for t in (0.5 * step, 7.25 * step, 20.9 * step):
        w.update(t)
        sig = w.fluctuation().std(axis=(0, 1))
        assert sig[0] == pytest.approx(2.5 * s.friction_velocity, rel=1e-3)
        assert sig[2] / sig[0] == pytest.approx(0.55, rel=0.05)


def follower_autocorrelation(settings, device, duration, dt, points=64):
    """Autocorrelation of (u', v', w') sampled at points moving with the mean wind at h0: lags
    (s) and r (lags, 3), averaged over the points and the start times."""
    w = Wind(settings, device)
    rng = np.random.default_rng(1)
    tile = np.array(settings.cells) * settings.cell_size
    p0 = np.array(settings.origin) + rng.uniform(0.0, 1.0, (points, 2)) * tile
    mean = w.mean_speed * w.direction
    ts = np.arange(0.0, duration + 0.5 * dt, dt)
    rec = np.empty((len(ts), points, 3))
    for k, t in enumerate(ts):
        w.update(t)
        pts = np.zeros((points, 3), np.float32)
        pts[:, :2] = p0 + mean * t
        rec[k] = w.sample(pts, scale_height=False) - np.array(w.mean_velocity)
    lags = np.arange(len(ts) // 2)
    var = (rec**2).mean(axis=(0, 1))
    r = np.array([(rec[: len(ts) - n] * rec[n:]).mean(axis=(0, 1)) / var for n in lags])
    return lags * dt, r


@pytest.mark.parametrize("speed", [3.0, 5.0])
def test_gust_met_along_the_mean_wind_decorrelates_within_a_few_lagrangian_times(device, speed):
    rs = []
    for seed in range(4):
        s = WindSettings(speed=speed, reference_height=2.0, direction=150.0, cells=64, seed=seed)
        tl = s.lagrangian_time
        lags, r = follower_autocorrelation(s, device, duration=8.0 * tl, dt=0.1 * tl)
        rs.append(r)
    r = np.mean(rs, axis=0)
    for c in range(3):
        below = lags[np.nonzero(r[:, c] < 0.5)[0][0]]
        assert 0.5 * tl < below < 2.0 * tl, (c, below / tl)


def test_periodic_in_time(device):
    """After one evolution period the moving-frame field repeats: with U T a whole number of
    cells (3 m/s x 10 s = 60 cells along x) the frame is the earlier one rolled by 60 cells."""
    w = Wind(WindSettings(speed=3.0, direction=0.0, evolution_period=10.0, cells=64, time_slices=8), device)
    w.update(2.3)
    a = w.numpy()
    w.update(12.3)
    b = w.numpy()
    np.testing.assert_allclose(b, np.roll(a, 60, axis=0), atol=1e-5)


def test_advance_matches_update(device):
    w = Wind(WindSettings(speed=3.0, direction=45.0, cells=32, time_slices=8), device)
    w.update(1.0)
    for _ in range(10):
        w.advance(0.05)
    a = w.numpy()
    assert w.time.numpy()[0] == pytest.approx(1.5, abs=1e-12)
    w.update(1.5)
    np.testing.assert_allclose(a, w.numpy(), atol=1e-5)


def test_fused_update_matches_two_launches(device):
    """update() is one launch on CUDA and two on the CPU; both give the same grid and clock."""
    w = Wind(WindSettings(speed=3.0, direction=-20.0, cells=32, time_slices=8), device)
    out = []
    for fused in (False, True):
        w.fused_update = fused
        w.update(7.77)
        out.append((w.numpy(), w.time.numpy()[0]))
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-6)
    assert out[0][1] == out[1][1] == 7.77


# ----------------------------------------------------------------------------------------------
# Zero wind, determinism, settings


def test_zero_speed_gives_an_all_zero_grid(device):
    w = Wind(WindSettings(speed=0.0, direction=30.0, cells=32, time_slices=8), device)
    for t in (0.0, 0.7, 123.4):
        w.update(t)
        g = w.numpy()
        assert np.all(g == 0.0) and not np.any(np.signbit(g))
    w.advance(0.1)
    assert np.all(w.numpy() == 0.0)
    assert w.mean_speed == 0.0 and w.friction_velocity == 0.0
    s = w.sample(np.array([[1.0, 2.0, 3.0], [-5.0, 0.2, 0.1]]))
    assert np.all(s == 0.0) and not np.any(np.signbit(s))


def test_speed_and_direction_change_transforms_the_field_as_a_new_synthesis(device, monkeypatch):
    """A wind built ``like`` an earlier one that differs in speed and direction only is the
    field synthesised afresh at the new speed and direction (float32 rounding: 1e-6 of the
    field's scale), at any time, without a synthesis; a change of anything else (the seed; the
    speed under a fixed evolution period, which changes the modes' cycles) synthesises again."""
    import lightfall.shot.wind as lw

    base = dict(cells=32, time_slices=8, seed=5, reference_height=2.0, release_height=4.0)
    first = Wind(WindSettings(speed=2.0, direction=10.0, **base), device)
    chain = [(3.5, 75.0), (0.8, -140.0), (6.0, 200.0)]  # (m/s, degrees): each derived from the one before
    fresh = [Wind(WindSettings(speed=u, direction=d, **base), device) for u, d in chain]

    def no_synthesis(*args, **kwargs):
        raise AssertionError("synthesised again")

    with monkeypatch.context() as m:
        m.setattr(lw, "synthesize", no_synthesis)
        derived, like = [], first
        for u, d in chain:
            like = Wind(WindSettings(speed=u, direction=d, **base), device, like=like)
            derived.append(like)
    for a, b in zip(derived, fresh):
        assert a.source is first
        assert (a.mean_speed, a.evolution_period) == pytest.approx((b.mean_speed, b.evolution_period), rel=1e-12)
        tol = 1e-6 * float(np.abs(b.slices.numpy()).max())
        for t in (0.0, 1.3, 0.37 * b.evolution_period):
            a.update(t)
            b.update(t)
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=0, atol=tol + 1e-6 * b.mean_speed)
        mean = a.numpy()[..., :2].mean(axis=(0, 1))  # the mean wind turned to the new direction
        np.testing.assert_allclose(mean, np.asarray(b.mean_velocity)[:2], atol=1e-3 * b.mean_speed)

    def rebuilt(settings, like=first):
        called = []
        with monkeypatch.context() as m:
            m.setattr(lw, "synthesize", lambda *a, **k: called.append(1) or synthesize(*a, **k))
            Wind(settings, device, like=like)
        return bool(called)

    assert rebuilt(WindSettings(speed=2.0, direction=10.0, **{**base, "seed": 6}))
    assert rebuilt(WindSettings(speed=0.0, direction=10.0, **base))
    assert not rebuilt(WindSettings(speed=2.5, direction=40.0, **base))
    fixed = Wind(WindSettings(speed=2.0, direction=10.0, evolution_period=30.0, **base), device)
    assert rebuilt(WindSettings(speed=3.0, direction=10.0, evolution_period=30.0, **base), fixed)
    assert not rebuilt(WindSettings(speed=2.0, direction=50.0, evolution_period=30.0, **base), fixed)


def test_deterministic_from_seed(device):
    s = WindSettings(speed=2.0, cells=32, time_slices=8, seed=11)
    a, b = Wind(s, device), Wind(s, device)
    c = Wind(WindSettings(speed=2.0, cells=32, time_slices=8, seed=12), device)
    for w in (a, b, c):
        w.update(4.2)
    np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert not np.allclose(a.numpy(), c.numpy())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(speed=-3), "wind.speed: -3 must be in 0 .. 150"),
        (dict(speed=float("nan")), "wind.speed: nan is not a finite number"),
        (dict(reference_height=0.02), "wind.reference_height: 0.02 must be > wind.z0 (0.03)"),
        (dict(z0=0.0), "wind.z0: 0 must be in 1e-06 .. 10"),
        (dict(cells=2), "wind.cells: 2 must be in 4 .. 8192 nodes"),
        (dict(cells=(64, 64, 64)), "wind.cells: [64, 64, 64] is not allowed; an integer or [nx, ny] integers"),
        (dict(cells=12.5), "wind.cells: 12.5 is not allowed; an integer or [nx, ny] integers"),
        (dict(cell_size=-0.5), "wind.cell_size: -0.5 must be in 0.001 .. 10000"),
        (dict(orientation_noise=4.0), "wind.orientation_noise: 4 must be in 0 .. 3.14159"),
        (dict(seed=-1), "wind.seed: -1 must be in 0 .. 9223372036854775807"),
        (dict(evolution_period=0), "wind.evolution_period: 0 must be in 0.001 .. 1000000"),
        (dict(time_slices=4), "wind.time_slices: 4 must be in 8 .. 1024"),
        (dict(release_height=0.01), "wind.release_height: 0.01 must be > wind.z0 (0.03)"),
        (dict(direction="north"), "wind.direction: 'north' is not a number"),
        (dict(origin=(1.0,)), "wind.origin: [1] is not a list of 2 numbers"),
    ],
)
def test_settings_validation(kwargs, message):
    with pytest.raises(LightfallError) as e:
        WindSettings(**{"speed": 1.0, **kwargs})
    assert str(e.value).startswith(message)
    assert "\n" not in str(e.value)


def test_settings_types_and_unknown_keys():
    s = WindSettings(speed=2, direction=90, cells=[64, 32], time_slices=16.0)
    assert s.speed == 2.0 and s.cells == (64, 32) and s.height == 2.0 and s.time_slices == 16
    assert WindSettings(speed=1.0, cells=48).cells == (48, 48)
    with pytest.raises(LightfallError, match=r"^wind\.sped: unknown key; did you mean 'speed'\?$"):
        WindSettings(speed=1.0, sped=2)
    with pytest.raises(LightfallError, match=r"^wind\.speed: missing; a number is required \(m/s at wind"):
        WindSettings(direction=3.0)
    with pytest.raises(LightfallError, match=r"^wind\.speed: true is not a number"):
        WindSettings(speed=True)


def test_non_square_grid(device):
    w = Wind(WindSettings(speed=3.0, direction=60.0, cells=(48, 32), time_slices=8), device)
    w.update(0.77)
    g = w.numpy()
    assert g.shape == (48, 32, 3)
    assert w.fluctuation()[..., 0].std() == pytest.approx(2.5 * w.friction_velocity, rel=1e-3)


# ----------------------------------------------------------------------------------------------
# Command line


def test_cli_wind_plot(tmp_path, capsys, device):
    pytest.importorskip("matplotlib")
    from lightfall.cli import main

    out = tmp_path / "wind.png"
    rc = main(["wind", "--speed", "3", "--height", "2", "--cells", "64", "--plot", str(out), "--device", str(device)])
    assert rc == 0
    assert out.stat().st_size > 1000
    text = capsys.readouterr().out
    assert "u*" in text and "0.6325" in text
    assert main(["wind", "--speed", "-3"]) == 2
    assert "--speed" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------
# Wind volume files read safely (lightfall.shot.wind.read_volume_file): each fault one line


def _npz(path, **arrays):
    from benchmarks.fuzz_run import write_npz

    write_npz(path, arrays)
    return path


@pytest.mark.parametrize("arrays, says", [
    ({"velocity": np.zeros((0, 3, 3, 3, 3))}, "(nt >= 1, nx, ny, nz, 3)"),  # a time sequence of no frame
    ({"velocity": np.full((3, 3, 3, 3), 1e30)}, "holds a wind of 1e+30 m/s"),
    ({"velocity": np.full((3, 3, 3, 3), 1e300)}, "holds a wind of 1e+300 m/s"),
    ({"velocity": np.full((3, 3, 3, 3), np.nan)}, "non-finite values"),
    ({"velocity": np.full((2, 2, 2, 3), "x")}, "numbers (an integer or float dtype) are required"),
    ({"voxel_size": np.float64(np.inf)}, "'voxel_size' has non-finite values"),
    ({"voxel_size": np.float64(0.0)}, "'voxel_size' is"),
    ({"origin": np.array([np.nan, 0.0, 0.0])}, "'origin' has non-finite values"),
])
def test_a_faulty_wind_npz_is_refused_in_one_line(tmp_path, arrays, says):
    from lightfall.errors import LightfallError
    from lightfall.shot.wind import read_volume_file

    base = {"velocity": np.zeros((3, 3, 3, 3)), "voxel_size": np.float64(1.0)}
    path = _npz(tmp_path / "w.npz", **{**base, **arrays})
    with pytest.raises(LightfallError) as e:
        read_volume_file(path, "wind.volume.file")
    assert str(e.value).startswith("wind.volume.file: ") and says in str(e.value) and "\n" not in str(e.value)


def test_the_wind_speed_limit_counts_scale_and_units(tmp_path):
    from lightfall.errors import LightfallError
    from lightfall.shot.assets import MAX_WIND_SPEED
    from lightfall.shot.wind import read_volume_file

    path = _npz(tmp_path / "w.npz", velocity=np.full((3, 3, 3, 3), 60.0), voxel_size=np.float64(1.0))
    (f,), digest = read_volume_file(path, "k")  # 60 m/s: a storm, allowed
    assert f.frames.shape == (1, 3, 3, 3, 3) and len(digest) == 64
    with pytest.raises(LightfallError, match=rf"180 m/s .*; at most {MAX_WIND_SPEED:g} m/s is allowed"):
        read_volume_file(path, "k", scale=-3.0, meters_per_unit=1.0)
    with pytest.raises(LightfallError, match=r"6e\+03 m/s"):
        read_volume_file(path, "k", meters_per_unit=100.0)


@pytest.mark.parametrize("damage", ["truncated", "nan"])
def test_a_damaged_nvdb_is_refused_in_one_line(tmp_path, device, damage):
    import warp as wp

    from lightfall.errors import LightfallError
    from lightfall.shot.wind import read_volume_file

    good = np.zeros((4, 4, 4, 3), dtype=np.float32)
    good[..., 0] = 2.0
    if damage == "nan":
        good[1, 1, 1, 0] = np.nan
    vol = wp.Volume.load_from_numpy(good, min_world=(0.0, 0.0, 0.0), voxel_size=1.0, bg_value=(0.0, 0.0, 0.0),
                                    device="cpu")
    path = tmp_path / "w.nvdb"
    vol.save_to_nvdb(str(path))
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(LightfallError) as e:
        read_volume_file(path, "wind.volume.file")
    assert "\n" not in str(e.value)
    assert ("not a readable NanoVDB file" if damage == "truncated" else "non-finite velocities") in str(e.value)
