"""Warp kernels of the wind field (paper Sect. 6; docs/design.md, wind); host code is :mod:`lightfall.shot.wind`.

Device layout (all float32 unless said):

- ``slices``: ``wp.array3d(dtype=wp.vec3)`` of shape (n_slices, o nx, o ny), o the oversampling
  (fine nodes per grid cell, a whole number), grid node (i, j) on fine node (o i, o j): the synthesised
  fluctuation (u', v', w') at the reference height, already rotated into the world frame (m/s),
  in the frame that moves with the mean wind, at the evolution times k * period / n_slices,
  stored as cubic B-spline coefficients (prefiltered), so the B-spline taps interpolate it.
- ``grid``: ``wp.array2d(dtype=wp.vec3)`` of shape (nx, ny): the total wind (mean + fluctuation,
  m/s, world frame, z up) at the reference height, rewritten every frame by :func:`wind_update`.
  Node (i, j) sits at ``origin + (i, j) * cell_size``; i runs along world x. The grid is periodic.
- ``frame``: ``wp.array(dtype=WindFrame)`` of one element: the per-frame constants (time slices,
  interpolation weights, advection offset, variance gain) of :func:`frame_at`, written by
  :func:`wind_prepare` from the device-side clock ``time`` (``wp.array(dtype=wp.float64)``, one
  element, seconds), so that a whole frame (prepare + update) can be captured in a CUDA graph and
  replayed. For a frame at a host time, :func:`wind_update_at` does it all in one launch.

The body kernel finds a point's cell once (:func:`wind_cell`) and reads both of a frame's grids
there (:func:`wind_bilinear`, periodic), with :func:`height_scale` (Eq. 18); for the tilt's rate
also :func:`wind_bilinear_slopes` and :func:`height_scale_slope`. :func:`sample_wind` is the one-grid sample,
:func:`wind_at` that times Eq. 18.
"""

from __future__ import annotations

import warp as wp


@wp.struct
class WindFrame:
    """Per-frame constants of the wind update, the same for every grid node."""

    #: Earlier and later time slice (indices into ``slices``).
    i0: int
    i1: int
    #: Weights of the earlier / later slice, the variance gain folded in (dimensionless).
    c0: float
    c1: float
    #: Advection offset: source (fine) node of grid node i is o i + bx (+ fraction), bx in [0, o nx).
    bx: int
    by: int
    #: Cubic B-spline weights of the four source taps along x and y (dimensionless, sum 1).
    wx: wp.vec4
    wy: wp.vec4


@wp.func
def _bspline_weights(t: float) -> wp.vec4:
    """Uniform cubic B-spline weights of taps -1, 0, 1, 2 at fraction t in [0, 1) (sum 1).
    Applied to prefiltered coefficients (see :mod:`lightfall.shot.wind`), they interpolate the samples."""
    s = 1.0 - t
    t2 = t * t
    t3 = t2 * t
    return wp.vec4(
        s * s * s / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    )


@wp.func
def _lag_products(w: wp.vec4) -> wp.vec4:
    """A[d] = sum over tap pairs (m, n) with |m - n| = d of w_m w_n, d = 0..3."""
    return wp.vec4(
        w[0] * w[0] + w[1] * w[1] + w[2] * w[2] + w[3] * w[3],
        2.0 * (w[0] * w[1] + w[1] * w[2] + w[2] * w[3]),
        2.0 * (w[0] * w[2] + w[1] * w[3]),
        2.0 * (w[0] * w[3]),
    )


@wp.func
def _wrap_shift(s: wp.float64, n: int) -> wp.float64:
    """s reduced to [0, n)."""
    fn = wp.float64(n)
    r = s - fn * wp.floor(s / fn)
    if r >= fn:
        r = r - fn
    if r < wp.float64(0.0):
        r = wp.float64(0.0)
    return r


@wp.func
def frame_at(
    t: wp.float64,
    period: wp.float64,
    n_slices: int,
    vel_cells_x: wp.float64,
    vel_cells_y: wp.float64,
    nx: int,
    ny: int,
    lag_cov: wp.mat44,
    lag_cov_next: wp.mat44,
) -> WindFrame:
    """The frame constants at time ``t`` (s).

    ``period`` (s) is the evolution period over ``n_slices`` slices; ``vel_cells_*`` the mean
    wind in (fine) cells/s and ``nx``, ``ny`` the slices' (fine) size. ``lag_cov[d, e]`` is the
    covariance of the stored slices between fine nodes (d, e) apart over the field's variance,
    ``lag_cov_next`` the same between one slice and the next; together they give the exact
    variance of the interpolated field, which the gain restores to the synthesised one."""
    # time slices, linear in time, periodic with the evolution period
    tau = t - period * wp.floor(t / period)
    s = tau * wp.float64(n_slices) / period
    fs = wp.floor(s)
    i0 = int(fs)
    a = wp.float32(s - fs)
    if i0 >= n_slices:
        i0 = i0 - n_slices
    if i0 < 0:
        i0 = 0
    i1 = i0 + 1
    if i1 >= n_slices:
        i1 = 0
    # frozen turbulence: the field at world node i is the moving-frame field at i - U t / dx
    gx = _wrap_shift(-vel_cells_x * t, nx)
    gy = _wrap_shift(-vel_cells_y * t, ny)
    bxf = wp.floor(gx)
    byf = wp.floor(gy)
    wx = _bspline_weights(wp.float32(gx - bxf))
    wy = _bspline_weights(wp.float32(gy - byf))
    # exact variance of the interpolated field (relative to the synthesised one)
    ax = _lag_products(wx)
    ay = _lag_products(wy)
    q_same = wp.dot(ax, lag_cov * ay)
    q_next = wp.dot(ax, lag_cov_next * ay)
    var = ((1.0 - a) * (1.0 - a) + a * a) * q_same + 2.0 * a * (1.0 - a) * q_next
    gain = 1.0
    if var > 0.0:
        gain = 1.0 / wp.sqrt(var)
    f = WindFrame()
    f.i0 = i0
    f.i1 = i1
    f.c0 = gain * (1.0 - a)
    f.c1 = gain * a
    f.bx = int(bxf) % nx
    f.by = int(byf) % ny
    f.wx = wx
    f.wy = wy
    return f


@wp.func
def _blend(f: WindFrame, slices: wp.array3d(dtype=wp.vec3), mean: wp.vec3, nx: int, ny: int, i: int, j: int) -> wp.vec3:
    """Grid node (i, j) of a (nx, ny) grid: mean + gain * lerp_t(bspline_xy(slice i0), bspline_xy(slice i1))."""
    mx = slices.shape[1]
    my = slices.shape[2]
    ox = mx // nx
    oy = my // ny
    acc0 = wp.vec3(0.0)
    acc1 = wp.vec3(0.0)
    for m in range(4):
        ii = (ox * i + f.bx + m - 1 + mx) % mx
        row0 = wp.vec3(0.0)
        row1 = wp.vec3(0.0)
        for n in range(4):
            jj = (oy * j + f.by + n - 1 + my) % my
            row0 += f.wy[n] * slices[f.i0, ii, jj]
            row1 += f.wy[n] * slices[f.i1, ii, jj]
        acc0 += f.wx[m] * row0
        acc1 += f.wx[m] * row1
    return mean + f.c0 * acc0 + f.c1 * acc1


@wp.kernel
def wind_prepare(
    time: wp.array(dtype=wp.float64),
    set_time: int,
    time_value: wp.float64,
    dt: wp.float64,
    period: wp.float64,
    n_slices: int,
    vel_cells_x: wp.float64,
    vel_cells_y: wp.float64,
    nx: int,
    ny: int,
    lag_cov: wp.mat44,
    lag_cov_next: wp.mat44,
    frame: wp.array(dtype=WindFrame),
):
    """One thread: set the clock ``time`` (s) to ``time_value`` if ``set_time``, else move it on by
    ``dt`` (s), and write that time's :func:`frame_at` constants (:func:`wind_update` follows;
    with ``set_time`` = 0 the pair can be captured in a CUDA graph)."""
    t = time[0] + dt
    if set_time != 0:
        t = time_value
    time[0] = t
    frame[0] = frame_at(t, period, n_slices, vel_cells_x, vel_cells_y, nx, ny, lag_cov, lag_cov_next)


@wp.kernel
def wind_update(
    frame: wp.array(dtype=WindFrame),
    slices: wp.array3d(dtype=wp.vec3),
    mean: wp.vec3,
    grid: wp.array2d(dtype=wp.vec3),
):
    """One thread per grid node, the constants from ``frame`` (written by :func:`wind_prepare`)."""
    i, j = wp.tid()
    grid[i, j] = _blend(frame[0], slices, mean, grid.shape[0], grid.shape[1], i, j)


@wp.kernel
def wind_update_at(
    time: wp.array(dtype=wp.float64),
    time_value: wp.float64,
    period: wp.float64,
    n_slices: int,
    vel_cells_x: wp.float64,
    vel_cells_y: wp.float64,
    lag_cov: wp.mat44,
    lag_cov_next: wp.mat44,
    slices: wp.array3d(dtype=wp.vec3),
    mean: wp.vec3,
    grid: wp.array2d(dtype=wp.vec3),
    frame: wp.array(dtype=WindFrame),
):
    """One launch for a frame at a host time: every thread works out the (uniform) constants of
    ``time_value`` (s) itself; node (0, 0) also sets the clock and ``frame`` to it."""
    i, j = wp.tid()
    f = frame_at(time_value, period, n_slices, vel_cells_x, vel_cells_y, slices.shape[1], slices.shape[2],
                 lag_cov, lag_cov_next)
    if i == 0 and j == 0:
        time[0] = time_value
        frame[0] = f
    grid[i, j] = _blend(f, slices, mean, grid.shape[0], grid.shape[1], i, j)


@wp.struct
class WindCell:
    """The grid cell around a point: its four nodes (i0, j0), (i1, j0), (i0, j1), (i1, j1)
    (periodic across the grid's edges) and the point's fractions tx, ty (0..1) across it."""

    i0: int
    j0: int
    i1: int
    j1: int
    tx: float
    ty: float


@wp.func
def wind_cell(grid: wp.array2d(dtype=wp.vec3), origin: wp.vec2, cell_size: float, p: wp.vec3) -> WindCell:
    """The cell of ``grid`` (node (i, j) at ``origin + (i, j) * cell_size``, m) above (p.x, p.y)
    (m); every grid of the same shape shares it."""
    nx = grid.shape[0]
    ny = grid.shape[1]
    fnx = float(nx)
    fny = float(ny)
    gx = (p[0] - origin[0]) / cell_size
    gy = (p[1] - origin[1]) / cell_size
    gx = gx - fnx * wp.floor(gx / fnx)
    gy = gy - fny * wp.floor(gy / fny)
    fx = wp.floor(gx)
    fy = wp.floor(gy)
    c = WindCell()
    c.tx = gx - fx
    c.ty = gy - fy
    # after the wrap gx, gy lie in [0, n), or a rounding step outside (-1 or n as integers):
    # conditional wraps do what an integer modulo would, more cheaply
    i0 = int(fx)
    j0 = int(fy)
    if i0 >= nx:
        i0 -= nx
    if j0 >= ny:
        j0 -= ny
    if i0 < 0:
        i0 += nx
    if j0 < 0:
        j0 += ny
    i1 = i0 + 1
    j1 = j0 + 1
    if i1 == nx:
        i1 = 0
    if j1 == ny:
        j1 = 0
    c.i0 = i0
    c.j0 = j0
    c.i1 = i1
    c.j1 = j1
    return c


@wp.func
def wind_bilinear(grid: wp.array2d(dtype=wp.vec3), c: WindCell) -> wp.vec3:
    """The grid's wind (m/s) at the point of cell ``c``: bilinear between its four nodes."""
    a = (1.0 - c.tx) * grid[c.i0, c.j0] + c.tx * grid[c.i1, c.j0]
    b = (1.0 - c.tx) * grid[c.i0, c.j1] + c.tx * grid[c.i1, c.j1]
    return (1.0 - c.ty) * a + c.ty * b


@wp.func
def wind_bilinear_slopes(grid: wp.array2d(dtype=wp.vec3), c: WindCell, cell_size: float) -> wp.mat33:
    """The grid's wind at the point of cell ``c`` and its slopes there: columns u (m/s),
    du/dx and du/dy (1/s) of the bilinear field inside the cell."""
    g00 = grid[c.i0, c.j0]
    g10 = grid[c.i1, c.j0]
    g01 = grid[c.i0, c.j1]
    g11 = grid[c.i1, c.j1]
    a = (1.0 - c.tx) * g00 + c.tx * g10
    b = (1.0 - c.tx) * g01 + c.tx * g11
    u = (1.0 - c.ty) * a + c.ty * b
    d_dx = ((1.0 - c.ty) * (g10 - g00) + c.ty * (g11 - g01)) / cell_size
    d_dy = (b - a) / cell_size
    return wp.matrix_from_cols(u, d_dx, d_dy)


@wp.func
def sample_wind(grid: wp.array2d(dtype=wp.vec3), origin: wp.vec2, cell_size: float, p: wp.vec3) -> wp.vec3:
    """Wind velocity (m/s, world frame, z up) at the grid's reference height above (p.x, p.y) (m).

    Bilinear between the four grid nodes around the point, periodic across the grid's edges
    (node (i, j) sits at ``origin + (i, j) * cell_size``, i along x). p.z is ignored: scale by
    :func:`height_scale` (Eq. 18) for other heights, or call :func:`wind_at`."""
    return wind_bilinear(grid, wind_cell(grid, origin, cell_size, p))


@wp.func
def height_scale(z: float, h0: float, z0: float) -> float:
    """Eq. 18: ln(z / z0) / ln(h0 / z0), the factor taking the wind at the reference (release)
    height h0 (m) to height z (m) under the log law; 0 at or below the roughness length z0 (m)."""
    if z <= z0:
        return 0.0
    den = wp.log(h0 / z0)
    if den <= 0.0:
        return 0.0
    return wp.log(z / z0) / den


@wp.func
def height_scale_slope(z: float, h0: float, z0: float) -> float:
    """d/dz of :func:`height_scale` (1/m): 1 / (z ln(h0 / z0)) above z0, 0 at or below it."""
    if z <= z0:
        return 0.0
    den = wp.log(h0 / z0)
    if den <= 0.0:
        return 0.0
    return 1.0 / (z * den)


@wp.func
def wind_at(grid: wp.array2d(dtype=wp.vec3), origin: wp.vec2, cell_size: float, h0: float, z0: float, p: wp.vec3) -> wp.vec3:
    """Wind velocity (m/s, world frame) at point p (m): :func:`sample_wind` times :func:`height_scale` of p.z."""
    return height_scale(p[2], h0, z0) * sample_wind(grid, origin, cell_size, p)


@wp.kernel
def sample_wind_points(
    grid: wp.array2d(dtype=wp.vec3),
    origin: wp.vec2,
    cell_size: float,
    h0: float,
    z0: float,
    scale_height: int,
    points: wp.array(dtype=wp.vec3),
    out: wp.array(dtype=wp.vec3),
):
    """Wind at each point (m/s): the bilinear sample, times Eq. 18 when ``scale_height`` != 0."""
    k = wp.tid()
    p = points[k]
    if scale_height != 0:
        out[k] = wind_at(grid, origin, cell_size, h0, z0, p)
    else:
        out[k] = sample_wind(grid, origin, cell_size, p)


@wp.kernel
def transform_slices(
    # Model:
    m: wp.mat33,
    # Data in:
    slices: wp.array3d(dtype=wp.vec3),
    # Data out:
    out: wp.array3d(dtype=wp.vec3),
):
    """One thread per row (slice k, fine row i) of stored nodes: ``out = m slices`` (m/s), the
    slices of the same field at another mean speed and direction
    (:func:`lightfall.shot.wind.restyle_matrix` gives ``m``). A row a thread: on the CPU a thread
    per node costs more in launch overhead than the product itself."""
    k, i = wp.tid()
    for j in range(slices.shape[2]):
        out[k, i, j] = m * slices[k, i, j]


# ----------------------------------------------------------------------------------------------
# The user's wind volume (lightfall.shot.wind.WindVolume): a velocity field from a file, sampled
# trilinearly with Warp's own wp.Volume (NanoVDB) sampler.


@wp.struct
class VolumeWind:
    """A velocity volume (vec3 wp.Volume grids), static or a time sequence, placed in the scene."""

    enabled: int
    volumes: wp.array(dtype=wp.uint64)  # (K,) wp.Volume ids, one per time sample (K = 1: static)
    interval: float  # s between time samples (sample k at t = k interval); held after the last
    offset: wp.vec3  # m: where the file's origin sits in the internal frame
    to_file: wp.mat33  # internal axes (m) -> the file's (its units): up axis and units per metre
    from_file: wp.mat33  # the file's velocity -> internal m/s: axes, metres per unit, scale


@wp.func
def volume_sample(volume: wp.uint64, x: wp.vec3) -> wp.vec3:
    """The grid's velocity at world point ``x`` (the file's frame and units), trilinear; the
    background (0 outside the grid's active voxels)."""
    return wp.volume_sample_v(volume, wp.volume_world_to_index(volume, x), wp.Volume.LINEAR)


@wp.func
def volume_wind(vw: VolumeWind, p: wp.vec3, t: float) -> wp.vec3:
    """The volume's wind (m/s, internal frame) at ``p`` (m) and time ``t`` (s): linear in time
    between the sequence's two samples around ``t``."""
    x = vw.to_file * (p - vw.offset)
    k = vw.volumes.shape[0]
    u = wp.vec3(0.0)
    if k == 1 or vw.interval <= 0.0:
        u = volume_sample(vw.volumes[0], x)
    else:
        s = wp.clamp(t / vw.interval, 0.0, float(k - 1))
        k0 = wp.min(int(wp.floor(s)), k - 2)
        w = s - float(k0)
        u = volume_sample(vw.volumes[k0], x) * (1.0 - w) + volume_sample(vw.volumes[k0 + 1], x) * w
    return vw.from_file * u


@wp.struct
class NoVolume:
    """No wind volume: the flat ground's kernel (its volume code constant-false, dropped)."""

    unused: int


@wp.func
def volume_enabled(vw: VolumeWind) -> int:
    return vw.enabled


@wp.func
def volume_enabled(vw: NoVolume) -> int:
    return 0


@wp.func
def volume_wind(vw: NoVolume, p: wp.vec3, t: float) -> wp.vec3:
    return wp.vec3(0.0)


@wp.kernel
def sample_volume_points(
    # Model:
    vw: VolumeWind,
    # Data in:
    points: wp.array(dtype=wp.vec3),
    time: float,
    # Data out:
    wind: wp.array(dtype=wp.vec3),
):
    """The volume's wind (m/s) at ``points`` (m) and ``time`` (s), for host checks."""
    i = wp.tid()
    wind[i] = volume_wind(vw, points[i], time)
