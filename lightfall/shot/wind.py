"""The wind field: log law, fBm spectral synthesis and the shared device grid (paper Sect. 6.1,
Eqs. 14-18; docs/design.md §7).

What is built, and the choices the paper leaves open:

- **Mean wind** (Eq. 14, the log law): u* = kappa U_ref / ln(h_ref / z0), U(h) = (u* / kappa)
  ln(h / z0), and U = 0 at or below the roughness length z0. kappa = 0.40; z0 defaults to
  0.03 m, open ground with short grass (the paper's 0.3 m is a rough suburb; see
  :attr:`WindParameters.z0` for the classes).
- **Spectrum** (Eqs. 16-17): S_p(f) = A_p / |f|^(beta + n - 1), beta = 5/3, with
  A_u = u* (U(h) / h)^(2/3), A_v = 0.88 A_u, A_w = 0.55 A_u (:func:`spectral_amplitudes`).
  Eq. 17 is used with n = 2 over the horizontal plane: every frame is a 2D periodic fBm field
  whose radially averaged power spectrum falls as |f|^-(beta + 1) = |f|^-8/3 (a 1D cut of it has
  Kolmogorov's |f|^-5/3). Each Fourier mode has the exact amplitude sqrt(S) and a uniformly random
  phase (Hermitian-symmetric, so the field is real); the mean (f = 0) mode is zero.
- **Scaling**: Eq. 16 fixes only the shape of the spectrum: its absolute level (Eq. 15 has
  u*^2 where Eq. 16 has u*, and drops phi and C) would make the variance depend on the grid. So
  each component is scaled to the neutral-surface-layer value sigma_u = 2.5 u*, with
  sigma_v / sigma_u = 0.88 and sigma_w / sigma_u = 0.55 (the paper's ratios applied to the
  standard deviations, as docs/design.md §7 says; applied to the spectral amplitudes as
  Eq. 16 prints them they would give sqrt(0.88) = 0.94 and sqrt(0.55) = 0.74). Because the mode
  amplitudes are exact, every synthesised slice has exactly these deviations, whatever the
  resolution, and so do the frames in between (see the variance gain below).
- **Time** ("synthesise over (x, y, t), periodic in t"; docs/design.md §10): rather than a 3D (x, y, t) FFT,
  whose 2D slices have the n = 2 slope only between the time and space resolutions, each spatial
  mode's phase turns at its own rate (a synthesis over (x, y, t) whose temporal spectrum is one
  line per spatial mode), a whole number m_k of cycles per evolution period T, so the field is
  exactly periodic in t. The rates are the surface layer's (:func:`turning_rates`): a mode whose
  wavelength is at least the grid's height h0 (the energetic, ground-limited eddies) turns at
  1 / T_L rad/s, T_L = 0.5 h0 / sigma_w the Lagrangian time scale of a neutral surface layer
  (Hanna 1982); a smaller eddy of wavelength l faster, by (h0 / l)^(2/3) (Kolmogorov's
  eddy-turnover time ~ l^(2/3)). Those are the rates' scales: each mode's rate is that scale
  times sqrt(pi / 2) and a standard normal draw of its own (sign included), so that modes do not
  turn in step and the gust a point moving with the mean wind meets has the autocorrelation
  exp(-(pi / 4) (tau / T_L)^2), whose integral time is T_L (below 0.5 after 0.94 T_L; a spread
  of rates with compact support would leave a negative lobe, an oscillating gust). The field's
  variance and spectrum at any instant do not depend on the rates. The default T is 6 pi T_L
  (a mode at 1 / T_L turns 3 whole cycles per period, fine enough that the rounded rates keep
  their spread; the field, and so the gust, repeats after T = 18.8 T_L); rates are capped at
  n_slices / 4 cycles per period, so nothing turns more than a quarter cycle between slices.
  The field is synthesised at ``time_slices`` times k T / n_slices (numpy FFT, once at setup).
- **Frozen turbulence** (Taylor): the slices live in the frame that moves with the mean wind.
  Each frame, the kernel :func:`lightfall.kernels.wind.wind_update` writes into the one shared
  grid the field at world node x: mean + F(x - U t, t), linear in time between the two slices
  around t, and cubic B-spline in space for the sub-cell advection offset. The slices are stored
  ``oversample`` (default 2) times finer than the grid, band-limited to the grid's own modes, and
  as B-spline coefficients (prefiltered in Fourier space at setup), so the spline interpolates
  the field: exact on the grid's nodes at whole-cell offsets, C2 in the offset, and at any offset
  it keeps the grid's whole band (at most ~5 % of the power lost at the grid's Nyquist frequency
  with oversample 2; without oversampling the top octave is damped at half-cell offsets and a
  frame's spectrum steepens to ~|f|^-2.95 over the full range). Both interpolations lower the
  variance a little; the frame's gain restores it exactly, from the stored field's covariance
  at lags of 0..3 fine cells and one slice, tabulated at setup. Consecutive frames are therefore
  strongly correlated (no flicker), and the variance and the spectrum are steady.
- **Heights** (Eq. 18): the grid holds the wind at the reference height h0, normally the release
  height; the body kernel scales it by ln(z / z0) / ln(h0 / z0) (0 at or below z0), which takes
  the mean exactly to the log law at z. It scales the fluctuations by the same factor (the paper's
  choice; in a real surface layer sigma_u ~ 2.5 u* does not change with height).
- **Directions**: u is along the mean wind, v across it (90 degrees counter-clockwise), w up.
  The spectrum is isotropic, so the slices are synthesised on the grid's own axes (periodic in
  world x and y for any direction) and (u, v) are rotated into world (x, y) at setup.

The body kernel reads :attr:`Wind.grid`, :attr:`Wind.origin`, :attr:`Wind.cell_size`,
:attr:`Wind.reference_height`, :attr:`Wind.z0` and calls ``sample_wind`` / ``height_scale`` /
``wind_at`` from :mod:`lightfall.kernels.wind`. Eq. 19's N(t) = |u| / |U| is
``length(sample_wind(...)) / Wind.mean_speed`` (the height factor cancels).
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import warp as wp
from pydantic import BeforeValidator, ConfigDict, Field, ValidationError, field_validator

from lightfall.errors import LightfallError
from lightfall.kernels import wind as kw
from lightfall.kernels.wind import VolumeWind, sample_volume_points
from lightfall.shot import assets
from lightfall.threads import run_all, setup_workers
from lightfall.validation import Config, Integer, Number, Vector, fail, fmt, problems

#: von Karman constant kappa (Eq. 14; the paper's k = 0.40).
KARMAN = 0.40
#: Default roughness length z0 (m): open ground with short grass (Davenport-Wieringa class
#: "grass", 0.03 m); the paper's 0.3 m (Sect. 6.1) is rough, suburban ground.
DEFAULT_Z0 = 0.03
#: Spectral exponent beta of Eq. 16 (Kolmogorov's 5/3).
BETA = 5.0 / 3.0
#: sigma_u / u* in a neutral surface layer (docs/design.md §7).
SIGMA_U_PER_USTAR = 2.5
#: A_v / A_u and A_w / A_u of Eq. 16, used here as sigma_v / sigma_u and sigma_w / sigma_u.
RATIO_V = 0.88
RATIO_W = 0.55
#: T_L sigma_w / z of a neutral surface layer: the Lagrangian time scale T_L = 0.5 z / sigma_w
#: of the energetic eddies (Hanna 1982), the time over which a body meets a new gust.
LAGRANGIAN_TIME_PER_HEIGHT = 0.5
#: Cycles per default evolution period of a mode turning at 1 / T_L: the default period is
#: 2 pi x this x T_L.
DEFAULT_PERIOD_CYCLES = 3

_PREFIX = "wind."


# ----------------------------------------------------------------------------------------------
# Log law and spectrum (Eqs. 14-18), plain numbers


def friction_velocity(speed: float, reference_height: float, z0: float = DEFAULT_Z0) -> float:
    """u* (m/s) from the mean wind ``speed`` (m/s) at ``reference_height`` (m > z0) over
    roughness length ``z0`` (m): u* = kappa U_ref / ln(h_ref / z0) (Eq. 14 solved for u*)."""
    if reference_height <= z0:
        raise LightfallError(f"{_PREFIX}reference_height: {reference_height!r} must be > z0 ({z0!r})")
    return KARMAN * float(speed) / math.log(reference_height / z0)


def log_law(h, u_star: float, z0: float = DEFAULT_Z0):
    """Mean wind speed U(h) (m/s) at height(s) ``h`` (m), Eq. 14: (u* / kappa) ln(h / z0);
    0 at or below z0. A float for a scalar ``h``, else a numpy array of its shape."""
    arr = np.asarray(h, dtype=np.float64)
    out = np.zeros_like(arr)
    above = arr > z0
    out[above] = (u_star / KARMAN) * np.log(arr[above] / z0)
    return float(out) if out.ndim == 0 else out


def height_scale(z, h0: float, z0: float = DEFAULT_Z0):
    """Eq. 18: the factor ln(z / z0) / ln(h0 / z0) that takes the wind at the reference height
    h0 (m) to height(s) ``z`` (m); 0 at or below z0. Same as the device ``height_scale``."""
    if h0 <= z0:
        raise LightfallError(f"{_PREFIX}reference_height: {h0!r} must be > z0 ({z0!r})")
    arr = np.asarray(z, dtype=np.float64)
    out = np.zeros_like(arr)
    above = arr > z0
    out[above] = np.log(arr[above] / z0) / math.log(h0 / z0)
    return float(out) if out.ndim == 0 else out


def spectral_amplitudes(u_star: float, mean_speed: float, height: float) -> tuple[float, float, float]:
    """(A_u, A_v, A_w) of Eq. 16 at ``height`` (m): A_u = u* (U(h) / h)^(2/3), A_v = 0.88 A_u,
    A_w = 0.55 A_u. As printed, A_u has units m s^-5/3 (Eq. 15 has u*^2 and the factor phi^(2/3)
    C); only the ratios matter here, since the field is scaled to sigma_u = 2.5 u*."""
    a_u = u_star * (mean_speed / height) ** (2.0 / 3.0)
    return a_u, RATIO_V * a_u, RATIO_W * a_u


def radial_power_spectrum(field: np.ndarray, cell_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Radially averaged power spectrum of a periodic 2D field (nx, ny).

    Returns (f, P): the centre of each ring of spatial frequency |f| (cycles/m), one ring per
    1 / (n * cell_size) up to the axis Nyquist frequency, and the mean |FFT|^2 over the modes in
    it (arbitrary units). Rings with no modes are dropped."""
    a = np.asarray(field, dtype=np.float64)
    nx, ny = a.shape
    spec = np.abs(np.fft.fft2(a - a.mean())) ** 2
    fx = np.fft.fftfreq(nx, d=cell_size)
    fy = np.fft.fftfreq(ny, d=cell_size)
    fr = np.hypot(*np.meshgrid(fx, fy, indexing="ij"))
    df = 1.0 / (max(nx, ny) * cell_size)
    ring = np.rint(fr / df).astype(np.int64)
    nmax = min(nx, ny) // 2
    keep = (ring >= 1) & (ring <= nmax)
    power = np.bincount(ring[keep], weights=spec[keep], minlength=nmax + 1)
    count = np.bincount(ring[keep], minlength=nmax + 1)
    idx = np.nonzero(count)[0]
    idx = idx[idx >= 1]
    return idx * df, power[idx] / count[idx]


# ----------------------------------------------------------------------------------------------
# Settings


def _cells(v) -> tuple[int, int]:
    """``cells``: one integer (a square grid) or [nx, ny], each 4 .. 8192 nodes."""
    pair = list(v) if isinstance(v, (list, tuple, np.ndarray)) else [v, v]
    whole = [int(x) if isinstance(x, float) and x.is_integer() else x for x in pair]
    if len(pair) != 2 or not all(isinstance(x, (int, np.integer)) and not isinstance(x, bool) for x in whole):
        raise fail(f"{fmt(v)} is not allowed; an integer or [nx, ny] integers (grid nodes) are required")
    if not all(4 <= x <= 8192 for x in whole):
        raise fail(f"{fmt(v)}{': each' if isinstance(v, (list, tuple)) else ''} must be in 4 .. 8192 nodes")
    return (int(whole[0]), int(whole[1]))


class WindParameters(Config):
    """The wind of a scene: every field of a scene's ``[wind]`` table but its own
    ``enabled`` / ``seed_offset``, with its default and range (the one place they are written)."""

    #: Mean wind speed U_ref at ``reference_height`` (m/s); 0 is still air (an all-zero grid).
    speed: Number = Field(ge=0.0, le=150.0, json_schema_extra={"missing": "a number is required (m/s at wind.reference_height)"})
    #: Roughness length z0 (m): the log law's U(z0) = 0 (Eq. 14); the wind is 0 at or below it.
    #: Typical values (Davenport-Wieringa classes): open water 0.0002, short grass 0.03 (the
    #: default), low crops 0.1, high crops and hedges 0.25, suburbs and forest 1.0; the paper's
    #: figures use 0.3.
    z0: Number = Field(DEFAULT_Z0, ge=1e-6, le=10.0)
    #: Height h_ref (m) at which ``speed`` is given, > z0.
    reference_height: Number = Field(2.0, gt=0.0, le=1e5)
    #: Height h0 (m) the grid holds the wind at (Eq. 18), normally the release height, > z0;
    #: None = ``reference_height``.
    release_height: Annotated[Number, Field(gt=0.0, le=1e5)] | None = None
    #: Direction the mean wind blows *towards*, in degrees counter-clockwise from world +x.
    direction: Number = Field(0.0, ge=-360.0, le=360.0)
    #: Grid nodes (nx, ny) of the periodic grid; a scene may give one integer for a square grid.
    cells: Annotated[tuple[int, int], BeforeValidator(_cells)] = (128, 128)
    #: Spacing of the grid nodes (m).
    cell_size: Number = Field(0.5, ge=1e-3, le=1e4)
    #: Eq. 19's maximum orientation angle W (rad): the body kernel tilts a body by W N(t).
    orientation_noise: Number = Field(0.0, ge=0.0, le=math.pi)
    #: Evolution period T (s): the turbulence (in the frame moving with the wind) repeats after T.
    #: None = 6 pi T_L, T_L = 0.5 h0 / sigma_w (see :attr:`WindSettings.period`); the rates at
    #: which the gusts change do not depend on T, only their rounding to whole cycles per T.
    evolution_period: Annotated[Number, Field(ge=1e-3, le=1e6)] | None = None
    #: Time slices synthesised over one evolution period (device memory: slices x o^2 nx ny x 12 bytes).
    time_slices: Integer = Field(32, ge=8, le=1024)
    #: Fine nodes per grid cell of the stored slices, which the advection interpolates:
    #: 2 keeps the spectrum of every frame up to the grid's Nyquist frequency (memory x o^2).
    oversample: Integer = Field(2, ge=1, le=4)
    #: World position (x, y) of grid node (0, 0) (m).
    origin: Vector(2, ge=-1e5, le=1e5) = (0.0, 0.0)

    @field_validator("reference_height", "release_height")
    @classmethod
    def _above_z0(cls, v, info):
        z0 = info.data.get("z0")
        if v is not None and z0 is not None and not v > z0:
            why = ": the log law is 0 at z0" if info.field_name == "reference_height" else ""
            raise fail(f"{fmt(v)} must be > wind.z0 ({fmt(z0)}){why}")
        return v


class WindSettings(WindParameters):
    """The settings a :class:`Wind` is built from: :class:`WindParameters` and the seed.
    Validated on construction; a mistake raises :class:`LightfallError` naming ``wind.<field>``."""

    model_config = ConfigDict(frozen=True)

    #: Seed of the random phases and turning rates: same seed, same wind.
    seed: Integer = Field(0, ge=0, le=2**63 - 1)

    def __init__(self, **data):
        try:
            super().__init__(**data)
        except ValidationError as e:
            raise LightfallError(problems(e, type(self), prefix="wind.")[0]) from None

    @property
    def height(self) -> float:
        """The grid's height h0 (m): ``release_height``, or ``reference_height`` when that is None."""
        return self.reference_height if self.release_height is None else self.release_height

    @property
    def friction_velocity(self) -> float:
        """u* (m/s), Eq. 14."""
        return friction_velocity(self.speed, self.reference_height, self.z0)

    @property
    def mean_speed(self) -> float:
        """U(h0) (m/s), the log law at the grid's height."""
        return log_law(self.height, self.friction_velocity, self.z0)

    @property
    def sigmas(self) -> tuple[float, float, float]:
        """(sigma_u, sigma_v, sigma_w) (m/s): 2.5 u*, 0.88 sigma_u, 0.55 sigma_u."""
        su = SIGMA_U_PER_USTAR * self.friction_velocity
        return su, RATIO_V * su, RATIO_W * su

    @property
    def lagrangian_time(self) -> float:
        """T_L (s) at the grid's height h0: 0.5 h0 / sigma_w (Hanna 1982, neutral surface
        layer); infinite in still air."""
        sw = self.sigmas[2]
        return LAGRANGIAN_TIME_PER_HEIGHT * self.height / sw if sw > 0.0 else math.inf

    @property
    def period(self) -> float:
        """The evolution period T (s): ``evolution_period``, or 2 pi x 3 x T_L when that is None
        (60 s in still air, where the field is zero)."""
        if self.evolution_period is not None:
            return float(self.evolution_period)
        tl = self.lagrangian_time
        return 2.0 * math.pi * DEFAULT_PERIOD_CYCLES * tl if math.isfinite(tl) else 60.0


# ----------------------------------------------------------------------------------------------
# Synthesis (numpy, once at setup)


def turning_rates(settings: WindSettings, f, xi):
    """Angular rate (rad/s) at which the phase of a mode of spatial frequency ``f`` (cycles/m)
    turns, for its standard normal draw ``xi``: xi sqrt(pi / 2) max(1, h0 |f|)^(2/3) / T_L.

    Over modes the rates are normal, so a point moving with the mean wind meets a gust whose
    autocorrelation is exp(-(pi / 4) (tau / T_L)^2) (no negative lobe; integral time T_L, the
    surface layer's Lagrangian time :attr:`WindSettings.lagrangian_time`) from the eddies of
    wavelength 1 / |f| >= h0; smaller eddies turn faster as Kolmogorov's eddy-turnover rate
    (h0 / l)^(2/3). 0 in still air."""
    tl = settings.lagrangian_time
    scale = math.sqrt(math.pi / 2.0) / tl if math.isfinite(tl) else 0.0
    return np.asarray(xi) * scale * np.maximum(1.0, settings.height * np.abs(f)) ** (2.0 / 3.0)


def turning_cycles(settings: WindSettings, f, xi):
    """:func:`turning_rates` as whole cycles per evolution period :attr:`WindSettings.period`
    (int64, signed): rounded (0, a mode frozen in the moving frame, where the rate is below half
    a cycle per period) and at most time_slices / 4 in magnitude, so that no mode turns more
    than a quarter cycle between slices."""
    per_period = turning_rates(settings, f, xi) * settings.period / (2.0 * math.pi)
    top = max(1, settings.time_slices // 4)
    return (np.sign(xi) * np.clip(np.rint(np.abs(per_period)), 0, top)).astype(np.int64)


@dataclass(frozen=True)
class Synthesis:
    """The synthesised fluctuation and the tables the device update needs."""

    #: Fluctuation at the reference height (n_slices, o nx, o ny, 3) float32 (m/s), world frame, in the
    #: frame moving with the mean wind, at times k * period / n_slices; cubic B-spline coefficients
    #: (``prefilter=True``) or the field's values at the nodes.
    slices: np.ndarray
    #: Covariance of the stored slices between fine nodes (d, e) apart, over the field's variance,
    #: (4, 4) float64, d, e = 0..3.
    lag_cov: np.ndarray
    #: The same between one slice and the next, (4, 4) float64.
    lag_cov_next: np.ndarray
    #: Turning rate of each mode in whole cycles per evolution period, signed, (nx, ny) int64 (FFT
    #: order; see :func:`turning_cycles`).
    cycles: np.ndarray
    #: Fine nodes per grid cell along each axis: slices are (n_slices, oversample nx, oversample ny).
    oversample: int = 1


def synthesize(settings: WindSettings, prefilter: bool = True, oversample: int | None = None) -> Synthesis:
    """Synthesise the fluctuation slices of ``settings`` (deterministic from ``settings.seed``).

    The random numbers are drawn on the grid's own lattice of modes, so the field on the grid's
    nodes does not depend on the oversampling (apart from the Nyquist lines, left out when
    oversampling). With ``prefilter`` the slices hold cubic B-spline coefficients (what the
    device update reads); without, the field's values at the (fine) nodes, for analysis.
    ``oversample`` overrides ``settings.oversample``."""
    nx, ny = settings.cells
    o = settings.oversample if oversample is None else int(oversample)
    mx, my = o * nx, o * ny
    ns = settings.time_slices
    dx = settings.cell_size
    kx = np.rint(np.fft.fftfreq(nx) * nx).astype(np.int64)  # integer wavenumbers, FFT order
    ky = np.rint(np.fft.fftfreq(ny) * ny).astype(np.int64)
    KX, KY = np.meshgrid(kx, ky, indexing="ij")
    fr = np.hypot(KX / (nx * dx), KY / (ny * dx))  # |f| (cycles/m)
    ineg = (-np.arange(nx)) % nx
    jneg = (-np.arange(ny)) % ny

    def mirror(a):
        """a(-f) for an (..., nx, ny) array in FFT order."""
        return a[..., ineg, :][..., jneg]

    selfconj = (ineg[:, None] == np.arange(nx)[:, None]) & (jneg[None, :] == np.arange(ny)[None, :])
    live = (fr > 0) & ~selfconj
    if o > 1:  # the fine grid tells +f_nyq from -f_nyq; the grid's nodes cannot: leave them out
        live &= (2 * np.abs(KX) != nx) & (2 * np.abs(KY) != ny)
    power = np.zeros((nx, ny))
    power[live] = fr[live] ** -(BETA + 2 - 1)  # Eq. 17, n = 2; A_p cancels in the normalisation
    weight = power / power.sum()  # each mode's share of the variance (sums to 1)
    amp = np.sqrt(weight)

    rng = np.random.default_rng(settings.seed)
    theta = rng.uniform(0.0, 2.0 * np.pi, size=(3, nx, ny))
    phase = theta - mirror(theta)  # antisymmetric: Hermitian spectrum, real field; uniform mod 2 pi
    g = rng.standard_normal(size=(nx, ny))
    xi = (g - mirror(g)) / math.sqrt(2.0)  # antisymmetric (a mode and its mirror turn together), N(0, 1)
    cycles = turning_cycles(settings, fr, xi)
    cycles[~live] = 0

    # cubic B-spline prefilter on the fine lattice: coefficient spectrum = field spectrum / (B(kx) B(ky)),
    # B(k) = (4 + 2 cos k) / 6 the spline's transfer function at the nodes
    wx = 2 * np.pi * kx / mx  # radians per fine cell
    wy = 2 * np.pi * ky / my
    if prefilter:
        gain = 1.0 / np.outer((4.0 + 2.0 * np.cos(wx)) / 6.0, (4.0 + 2.0 * np.cos(wy)) / 6.0)
    else:
        gain = np.ones((nx, ny))

    # covariance tables (of the stored field, lags in fine cells) for the exact variance of the frames
    stored = weight * gain**2
    lag = np.arange(4)
    cx = np.cos(np.outer(lag, wx))  # (4, nx)
    cy = np.cos(np.outer(lag, wy))  # (4, ny)
    lag_cov = cx @ stored @ cy.T
    lag_cov_next = cx @ (stored * np.cos(2 * np.pi * cycles / ns)) @ cy.T

    su, sv, sw = settings.sigmas
    slices = np.zeros((ns, mx, my, 3), dtype=np.float32)
    if settings.speed > 0:
        c, s = math.cos(math.radians(settings.direction)), math.sin(math.radians(settings.direction))
        coef = amp * gain
        base_uv = coef * (np.exp(1j * phase[0]) + 1j * np.exp(1j * phase[1]))  # u + i v: two real fields at once
        base_w = coef * np.exp(1j * phase[2])
        rows = kx % mx  # where each mode sits on the fine lattice
        fj = ky % my
        scale = float(mx * my)

        # a mode's turn depends on its whole cycles only (a few values): the exponential of each
        turning, which = np.unique(cycles, return_inverse=True)
        which = which.reshape(cycles.shape)

        def synthesize_slice(k):
            turn = np.exp(2j * np.pi * turning * (k / ns))[which]
            # the inverse 2-D FFT along y, then x (as numpy's ifft2): the fine lattice's rows that
            # hold no mode stay zero after the first pass, which runs on the others only
            spec = np.zeros((2, nx, my), dtype=np.complex128)
            spec[0][:, fj] = base_uv * turn
            spec[1][:, fj] = base_w * turn
            half = np.zeros((2, mx, my), dtype=np.complex128)
            half[:, rows] = np.fft.ifft(spec, axis=2)
            field = np.fft.ifft(half, axis=1)
            field *= scale
            u, v, w = su * field[0].real, sv * field[0].imag, sw * field[1].real
            slices[k, :, :, 0] = c * u - s * v
            slices[k, :, :, 1] = s * u + c * v
            slices[k, :, :, 2] = w

        # slices are independent: on the set-up's threads (numpy's FFT and array loops release
        # the GIL; each thread holds about 50 MB of FFT buffers at 256^2 cells, oversample 2)
        run_all(synthesize_slice, [(k,) for k in range(ns)], setup_workers(ns), "lightfall-wind")
    return Synthesis(slices, lag_cov, lag_cov_next, cycles, o)


def restyle_matrix(old: WindSettings, new: WindSettings) -> np.ndarray | None:
    """The 3 x 3 matrix M (float64) with synthesize(new).slices = M synthesize(old).slices, where
    the two differ only in the mean wind's speed and direction, or None where no such M exists.

    Every slice is linear in the reference speed (sigma_u, sigma_v, sigma_w are 2.5 u* times
    fixed ratios and u* is kappa U_ref / ln(h_ref / z0), Eq. 14), and its (u, v) are rotated
    into world (x, y) after the synthesis of the isotropic spectrum on the grid's own axes, so
    M is (U_new / U_old) times the rotation about z by the change of direction. The random
    phases and the modes' whole cycles per period must be the same: the same seed and grid,
    and either the same speed or the default evolution period (6 pi T_L, T_L ~ 1 / U_ref,
    which keeps each mode's cycles per period whatever the speed). Both speeds > 0."""
    same = old.model_dump(exclude={"speed", "direction"}) == new.model_dump(exclude={"speed", "direction"})
    cycles_kept = old.speed == new.speed or old.evolution_period is None
    if not (same and cycles_kept and old.speed > 0 and new.speed > 0):
        return None
    turn = math.radians(new.direction - old.direction)
    c, s = math.cos(turn), math.sin(turn)
    return (new.speed / old.speed) * np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------------------------
# The device wind


class Wind:
    """The wind of one scene on one Warp device: the shared grid and its per-frame update.

    ``Wind(settings, device)`` synthesises the field (numpy FFT; or takes ``synthesis``, that of
    :func:`synthesize` of the same settings, made meanwhile on another thread) and uploads it; every frame,
    :meth:`update` (``time_s`` from the host) or :meth:`advance` (the clock kept on the device,
    so the frame can be captured in a CUDA graph) rewrites :attr:`grid`. After construction the
    grid holds time 0. ``like``: a wind built earlier on the same device whose field differs
    from this one's only in speed and direction (:func:`restyle_matrix`; the live view's
    controls): the slices of its :attr:`source` are transformed on the device instead of
    synthesised again (else ``like`` is ignored). ``synthesis``: :func:`synthesize` of
    ``settings`` made beforehand (the live view makes one in the background)."""

    def __init__(self, settings: WindSettings, device, *, like: "Wind | None" = None,
                 synthesis: Synthesis | None = None):


        self._wp = wp
        self._kw = kw
        #: The settings this wind was built from.
        self.settings = settings
        #: The Warp device everything lives on.
        self.device = wp.get_device(device)
        nx, ny = settings.cells
        #: Grid nodes (nx, ny).
        self.shape = (nx, ny)
        #: Spacing of the grid nodes (m), float.
        self.cell_size = float(settings.cell_size)
        #: World position of node (0, 0), ``wp.vec2`` (m); node (i, j) is at origin + (i, j) * cell_size. Fixed.
        self.origin = wp.vec2(*settings.origin)
        #: Height h0 (m) of the grid's wind, the release height of Eq. 18, float.
        self.reference_height = float(settings.height)
        #: Roughness length z0 (m), float.
        self.z0 = float(settings.z0)
        #: Friction velocity u* (m/s), float (Eq. 14).
        self.friction_velocity = float(settings.friction_velocity)
        #: Mean wind speed U(h0) (m/s) at the grid's height, float.
        self.mean_speed = float(settings.mean_speed)
        d = math.radians(settings.direction)
        #: Unit vector of the mean wind in world (x, y), (2,) float64.
        self.direction = np.array([math.cos(d), math.sin(d)])
        #: Mean wind velocity at h0, ``wp.vec3`` (m/s, world frame, z up; z = 0).
        self.mean_velocity = wp.vec3(self.mean_speed * self.direction[0], self.mean_speed * self.direction[1], 0.0)
        #: (sigma_u, sigma_v, sigma_w) of the fluctuation at h0 (m/s).
        self.sigmas = settings.sigmas
        #: (A_u, A_v, A_w) of Eq. 16 at h0 (for reference; the field is scaled by ``sigmas``).
        self.amplitudes = spectral_amplitudes(self.friction_velocity, self.mean_speed, self.reference_height)
        #: Eq. 19's maximum orientation angle W (rad).
        self.orientation_noise = float(settings.orientation_noise)
        #: Lagrangian time scale T_L (s) of the gusts at h0 (:attr:`WindSettings.lagrangian_time`).
        self.lagrangian_time = float(settings.lagrangian_time)
        #: Evolution period T (s) (:attr:`WindSettings.period`) and slices per period.
        self.evolution_period = float(settings.period)
        self.time_slices = int(settings.time_slices)

        base = None if like is None or like.device != self.device else like.source
        m = None if base is None else restyle_matrix(base.settings, settings)
        #: The synthesised wind this one's slices are transformed from (itself when synthesised):
        #: a chain of control changes is one transform of one synthesis, never a product of roundings.
        self.source = self if m is None else base
        if m is None:
            syn = synthesize(settings) if synthesis is None else synthesis
            #: Fluctuation slices on the device, ``wp.array3d(dtype=wp.vec3)`` (n_slices, o nx, o ny),
            #: m/s, as cubic B-spline coefficients (see :func:`synthesize`).
            self.slices = wp.array(syn.slices, dtype=wp.vec3, device=self.device)
            self._lag_cov = wp.mat44(*syn.lag_cov.astype(np.float32).ravel())
            self._lag_cov_next = wp.mat44(*syn.lag_cov_next.astype(np.float32).ravel())
            #: Fine nodes per grid cell of :attr:`slices`.
            self.oversample = syn.oversample
        else:  # the same field at another speed and direction: its covariance tables are the source's
            self.slices = wp.empty_like(base.slices)
            wp.launch(kw.transform_slices, dim=self.slices.shape[:2], device=self.device,
                      inputs=[wp.mat33(*m.ravel().tolist()), base.slices, self.slices])
            self._lag_cov, self._lag_cov_next, self.oversample = base._lag_cov, base._lag_cov_next, base.oversample
        #: The shared grid: ``wp.array2d(dtype=wp.vec3)`` (nx, ny), total wind at h0 (m/s, world frame).
        self.grid = wp.zeros((nx, ny), dtype=wp.vec3, device=self.device)
        #: The device clock, ``wp.array(dtype=wp.float64)`` of one element (s): the time the grid holds.
        self.time = wp.zeros(1, dtype=wp.float64, device=self.device)
        self._frame = wp.zeros(1, dtype=kw.WindFrame, device=self.device)
        self._vel_cells = (self.mean_speed * self.direction * self.oversample / self.cell_size).astype(np.float64)
        #: Whether :meth:`update` is one fused launch (CUDA, where launches cost more than the
        #: per-thread arithmetic) or two (CPU, where the per-thread arithmetic costs more).
        self.fused_update = bool(self.device.is_cuda)
        self.update(0.0)

    # -- per frame ------------------------------------------------------------------------------

    def _args(self):
        wp = self._wp
        return [wp.float64(self.evolution_period), self.time_slices, wp.float64(self._vel_cells[0]),
                wp.float64(self._vel_cells[1])]

    def update(self, time_s: float) -> None:
        """Write the wind at time ``time_s`` (s) into :attr:`grid` and set the device clock to it
        (asynchronous). On CUDA one launch (each thread works out the frame's constants); on the
        CPU two (the constants once, then the grid). Inside a CUDA graph the time is frozen at
        capture; capture :meth:`advance` instead."""
        wp, kw = self._wp, self._kw
        if self.fused_update:
            wp.launch(kw.wind_update_at, dim=self.shape, device=self.device,
                      inputs=[self.time, wp.float64(float(time_s)), *self._args(), self._lag_cov,
                              self._lag_cov_next, self.slices, self.mean_velocity, self.grid, self._frame])
        else:
            self._prepare_and_update(1, float(time_s), 0.0)

    def advance(self, dt_s: float) -> None:
        """Move the device clock on by ``dt_s`` (s) and rewrite :attr:`grid` for the new time
        (two launches); safe to capture in a CUDA graph: each replay advances by ``dt_s``."""
        self._prepare_and_update(0, 0.0, float(dt_s))

    def _prepare_and_update(self, set_time: int, time_value: float, dt: float) -> None:
        wp, kw = self._wp, self._kw
        mx, my = self.slices.shape[1], self.slices.shape[2]
        wp.launch(kw.wind_prepare, dim=1, device=self.device,
                  inputs=[self.time, int(set_time), wp.float64(time_value), wp.float64(dt), *self._args(),
                          mx, my, self._lag_cov, self._lag_cov_next, self._frame])
        wp.launch(kw.wind_update, dim=self.shape, device=self.device,
                  inputs=[self._frame, self.slices, self.mean_velocity, self.grid])

    # -- reading back -----------------------------------------------------------------------------

    def numpy(self) -> np.ndarray:
        """A copy of the grid as a (nx, ny, 3) float32 array (m/s, world frame). (On the CPU
        ``grid.numpy()`` is a view that the next update overwrites.)"""
        return np.array(self.grid.numpy(), copy=True)

    def fluctuation(self) -> np.ndarray:
        """The grid minus the mean wind in the wind's own axes: (nx, ny, 3) float64 (u', v', w')
        (m/s), u' along the mean wind, v' 90 degrees counter-clockwise from it, w' up."""
        g = self.grid.numpy().astype(np.float64)
        g[..., 0] -= self.mean_velocity[0]
        g[..., 1] -= self.mean_velocity[1]
        c, s = self.direction
        out = np.empty_like(g)
        out[..., 0] = c * g[..., 0] + s * g[..., 1]
        out[..., 1] = -s * g[..., 0] + c * g[..., 1]
        out[..., 2] = g[..., 2]
        return out

    def sample(self, points, scale_height: bool = True) -> np.ndarray:
        """The wind (m/s, world frame) at ``points`` (M, 3) (m) from the current grid, bilinear
        and periodic as the body kernel sees it; times Eq. 18 of each point's z if ``scale_height``."""
        wp, kw = self._wp, self._kw
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        pts = wp.array(p, dtype=wp.vec3, device=self.device)
        out = wp.zeros(len(p), dtype=wp.vec3, device=self.device)
        wp.launch(kw.sample_wind_points, dim=len(p), device=self.device,
                  inputs=[self.grid, self.origin, self.cell_size, self.reference_height, self.z0,
                          int(bool(scale_height)), pts, out])
        return out.numpy()


# ----------------------------------------------------------------------------------------------
# The user's wind volume (``[wind] volume``): kernels in lightfall.kernels.wind (VolumeWind)

#: Suffixes of a wind volume file.
VOLUME_SUFFIXES = (".nvdb", ".npz")
_FROM_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # (x, y, z)_Y -> (x, -z, y)


def volume_from_grid(velocity: np.ndarray, origin, voxel_size, device="cpu"):
    """A vec3 ``wp.Volume`` (NanoVDB, on ``device``) of a dense velocity grid ``velocity``
    (nx, ny, nz, 3): voxel (i, j, k) centred at ``origin + (i, j, k) voxel_size`` (the file's
    units); 0 outside (``wp.Volume.load_from_numpy``)."""
    v = np.ascontiguousarray(velocity, dtype=np.float32)
    return wp.Volume.load_from_numpy(v, min_world=tuple(float(x) for x in origin), voxel_size=voxel_size,
                                     bg_value=(0.0, 0.0, 0.0), device=device)


#: Host bytes a node of a dense wind grid takes while read (float64 for the checks, the float32
#: copy kept, the NanoVDB volume built from it), per velocity component (peak resident memory
#: of a run over a 2 x 120^3 grid of random velocities, less that of the run without it: 12 B a
#: value, CPU; 20 B at 300^3 on another machine): 24, to spare.
VOLUME_BYTES_PER_VALUE = 24
#: Most grids of one NanoVDB file.
MAX_NVDB_GRIDS = 1024


@dataclass(frozen=True)
class VolumeFile:
    """One wind file as read and checked (:func:`read_volume_file`): a dense ``.npz`` grid's
    time samples ``frames`` (nt, nx, ny, nz, 3) float32 in the file's units, ``origin`` and
    ``voxel_size``, or a NanoVDB file's bytes ``nvdb``; :meth:`volumes` builds its vec3
    ``wp.Volume`` grids on a device."""

    frames: np.ndarray | None = None
    origin: tuple = (0.0, 0.0, 0.0)
    voxel_size: float | tuple = 1.0
    nvdb: bytes | None = None

    def volumes(self, device) -> list:
        if self.nvdb is None:
            return [volume_from_grid(f, self.origin, self.voxel_size, device) for f in self.frames]
        grids = [wp.Volume.load_from_nvdb(self.nvdb, device=device)]
        while (nxt := grids[-1].load_next_grid()) is not None:
            grids.append(nxt)
        return grids


def _check_speed(v: np.ndarray, where: str, scale: float, meters_per_unit: float) -> None:
    if not np.all(np.isfinite(v)):
        raise LightfallError(f"{where} has non-finite velocities (nan or inf); finite velocities are required")
    top = float(np.abs(v).max(initial=0.0)) * abs(scale) * meters_per_unit
    if not top <= assets.MAX_WIND_SPEED:
        raise LightfallError(f"{where} holds a wind of {top:.3g} m/s (velocity x scale x meters_per_unit); at most "
                             f"{assets.MAX_WIND_SPEED:g} m/s is allowed")


def _read_nvdb(path: Path, key: str, scale: float, meters_per_unit: float) -> VolumeFile:

    what = "a NanoVDB file of vec3f grids"
    data = assets.read_bytes(path, key, what)
    where = f"{key}: {str(path)!r}"
    try:
        magic, version, count, codec = struct.unpack("<QIHH", data[:16])
        if magic not in (0x304244566F6E614E, 0x324244566F6E614E) or version >> 21 != 32:
            raise ValueError("no NanoVDB signature of version 32")
        if not 1 <= count <= MAX_NVDB_GRIDS:
            raise ValueError(f"{count} grids")
        if codec not in (0, 1):
            raise ValueError(f"codec {codec} (allowed: uncompressed or zip)")
        at, total = 16, 0
        for _ in range(count):
            size = struct.unpack("<Q", data[at + 8:at + 16])[0]
            name = struct.unpack("<I", data[at + 136:at + 140])[0]
            total += size
            at += 176 + name
        if at > len(data):
            raise ValueError("truncated metadata")
        if codec == 0 and at + total > len(data):
            raise ValueError(f"truncated: the grids need {at + total} bytes, the file has {len(data)}")
        assets.check_memory(key, path, 3.0 * total, what)
        if codec == 1:  # every zip chunk must inflate, and to no more than the grids' size
            inflated = 0
            while at < len(data) and inflated < total:
                n = struct.unpack("<Q", data[at:at + 8])[0]
                inflated += len(zlib.decompressobj().decompress(data[at + 8:at + 8 + n], total - inflated + 1))
                at += 8 + n
            if inflated != total:
                raise ValueError("truncated or corrupt zip chunks")
        grids = VolumeFile(nvdb=data).volumes("cpu")
    except LightfallError:
        raise
    except Exception as e:  # noqa: BLE001 - struct, zlib and Warp's loader on bytes that are not a grid
        text = " ".join(str(e).split())[:120] or type(e).__name__
        raise LightfallError(f"{where} is not a readable NanoVDB file ({text}); {what} is required") from None
    for g in grids:
        if g.dtype != wp.vec3:
            info = g.get_grid_info()
            raise LightfallError(f"{key}: {str(path)!r} grid {info.name!r} holds {g.dtype.__name__}, not a "
                                 "velocity; a vec3f grid (Houdini: a vector 'vel' VDB) is required")
        info = g.get_grid_info()
        ijk = g.get_voxels().numpy().astype(np.float64)
        m = np.array(info.transform_matrix, dtype=np.float64).reshape(3, 3)
        world = ijk @ m.T + np.array(info.translation, dtype=np.float64)
        if not np.all(np.isfinite(world)) or (len(world) and np.abs(world).max() * meters_per_unit > assets.MAX_DISTANCE):
            raise LightfallError(f"{where} grid {info.name!r} lies beyond {assets.MAX_DISTANCE:g} m of the origin or "
                                 "has a non-finite transform; a grid within reach is required")
        if len(world):
            _check_speed(WindVolume([g]).sample(world), f"{where} grid {info.name!r}", scale, meters_per_unit)
    return VolumeFile(nvdb=data)


def read_volume_file(path: Path, key: str, *, scale: float = 1.0, meters_per_unit: float = 1.0
                     ) -> tuple[list[VolumeFile], str]:
    """One wind file read and checked before its grids are built (lightfall.shot.assets): a NanoVDB
    file (``.nvdb``, every grid a vec3f) or an ``.npz`` with ``velocity`` (nx, ny, nz, 3), or a
    time sequence (nt >= 1, nx, ny, nz, 3), ``origin`` (3,) and ``voxel_size`` (one number or 3)
    in its units; every velocity finite and, times ``scale`` and ``meters_per_unit``, at most
    lightfall.shot.assets.MAX_WIND_SPEED; every position within reach. Returns it and its digest."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".nvdb":
        f = _read_nvdb(path, key, scale, meters_per_unit)
        return [f], assets.digest_bytes(f.nvdb)
    if suffix != ".npz":
        raise LightfallError(f"{key}: {str(path)!r} is not a wind volume; allowed: .nvdb, .npz")
    what = "a velocity grid (velocity (nx, ny, nz, 3) or (nt, nx, ny, nz, 3), origin, voxel_size)"

    def cost(shapes):
        return VOLUME_BYTES_PER_VALUE * int(np.prod(shapes.get("velocity", (0,)), dtype=object))

    data, digest = assets.read_npz(path, key, what, {"velocity": ((4, 5), True), "origin": ((1,), False),
                                             "voxel_size": ((0, 1), True)}, cost)
    where = f"{key}: {str(path)!r}"
    vel = data["velocity"]
    if vel.shape[-1] != 3 or min(vel.shape[-4:-1]) < 2 or (vel.ndim == 5 and vel.shape[0] < 1):
        raise LightfallError(f"{where} 'velocity' has shape {vel.shape}; (nx, ny, nz, 3) or (nt >= 1, nx, ny, nz, 3) "
                             "with at least 2 nodes a side is required")
    _check_speed(vel, f"{where} 'velocity'", scale, meters_per_unit)
    far = assets.MAX_DISTANCE / meters_per_unit
    origin = assets.scalar(data.get("origin"), "origin", where, np.zeros(3), lo=-far, hi=far, unit=" (file units)", n=3)
    voxel = np.asarray(data["voxel_size"]).reshape(-1)
    voxel = assets.scalar(voxel, "voxel_size", where, lo=1e-6 / meters_per_unit, hi=far, unit=" (file units)",
                          n=3 if voxel.size == 3 else 1)
    reach = np.abs(origin).max() + voxel.max() * max(vel.shape[-4:-1])
    if reach > far:
        raise LightfallError(f"{where} reaches {reach * meters_per_unit:.3g} m from the origin; at most "
                             f"{assets.MAX_DISTANCE:g} m is allowed")
    size = float(voxel[0]) if voxel.size == 1 else tuple(float(x) for x in voxel)
    frames = np.ascontiguousarray(vel if vel.ndim == 5 else vel[None], dtype=np.float32)
    return [VolumeFile(frames, tuple(float(x) for x in origin), size)], digest


def load_volume(path: Path, name: str, device="cpu") -> list:
    """The vec3 ``wp.Volume`` grids of one wind file on ``device`` (:func:`read_volume_file`)."""
    files, _ = read_volume_file(Path(path), f"{name}.file")
    return [g for f in files for g in f.volumes(device)]


@dataclass
class WindVolume:
    """A velocity volume placed in the scene: ``grids`` the vec3 ``wp.Volume`` time samples
    (one: static), ``interval`` s between them, velocities times ``scale``, the file's origin at
    ``offset`` (m, internal frame), its ``up_axis`` and ``meters_per_unit``."""

    grids: list
    interval: float = 0.0
    scale: float = 1.0
    offset: tuple = (0.0, 0.0, 0.0)
    up_axis: str = "Z"
    meters_per_unit: float = 1.0

    @classmethod
    def from_files(cls, files, name: str, device="cpu", **kw) -> "WindVolume":
        grids = []
        for f in files:
            grids.extend(load_volume(Path(f), name, device))
        return cls(grids, **kw)

    @classmethod
    def from_read(cls, files: list, device="cpu", **kw) -> "WindVolume":
        """From the :class:`VolumeFile` list a scene's resolve read (``[wind] volume``)."""
        return cls([g for f in files for g in f.volumes(device)], **kw)

    def sample(self, points: np.ndarray, time: float = 0.0) -> np.ndarray:
        """The volume's wind (N, 3) m/s at internal points (N, 3) m and ``time`` s (host check)."""

        dev = self.grids[0].device
        p = wp.array(np.asarray(points, dtype=np.float32), dtype=wp.vec3, device=dev)
        out = wp.zeros(len(p), dtype=wp.vec3, device=dev)
        wp.launch(sample_volume_points, dim=len(p), inputs=[self.kernel_view(dev), p, float(time)], outputs=[out],
                  device=dev)
        return out.numpy()

    def kernel_view(self, device):
        """The kernels' :class:`lightfall.kernels.wind.VolumeWind`."""

        axes = _FROM_Y_UP if self.up_axis.upper() == "Y" else np.eye(3)
        v = VolumeWind()
        v.enabled = 1
        v.volumes = wp.array(np.array([g.id for g in self.grids], dtype=np.uint64), dtype=wp.uint64, device=device)
        v.interval = float(self.interval)
        v.offset = wp.vec3(*[float(x) for x in self.offset])
        v.to_file = wp.mat33(*(axes.T / self.meters_per_unit).reshape(-1).tolist())
        v.from_file = wp.mat33(*(axes * self.meters_per_unit * self.scale).reshape(-1).tolist())
        return v

    @staticmethod
    def kernel_off(device):
        """A disabled :class:`lightfall.kernels.wind.VolumeWind` (no volume)."""

        v = VolumeWind()
        v.enabled = 0
        v.volumes = wp.zeros(1, dtype=wp.uint64, device=device)
        v.interval = 0.0
        v.offset = wp.vec3(0.0)
        v.to_file = wp.mat33(np.eye(3).reshape(-1).tolist())
        v.from_file = wp.mat33(np.eye(3).reshape(-1).tolist())
        return v
