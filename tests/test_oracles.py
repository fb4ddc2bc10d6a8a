"""Small oracles of the kernels' functions: each checked on its own, through a tiny test kernel,
against a closed form, a derivative taken numerically, the motion table or Warp's random stream
replicated on the host (tests/pcg.py); and the Markov chains checked statistically on simulated
bodies. (RK4 of Eq. 4 against scipy's solve_ivp: tests/test_ode.py; Eq. 6 segments:
tests/test_database.py; the wind's log law and spectrum: tests/test_wind.py; whole paths: the
golden trajectories, tests/test_golden.py.)"""

import numpy as np
import pytest
import warp as wp
from pcg import draws, rand_init
from rotations import rotation_between
from scipy import stats

from lightfall.kernels import landing as klanding
from lightfall.kernels import motion as kmotion
from lightfall.kernels import wind as kwind
from lightfall.kernels.flags import HELICAL_MOTIONS, MOTION_COUNT, PLANAR_MOTIONS, REGIME_SHIFT_BITS, BodyFlags, Motion
from lightfall.physics.primitives import MOTIONS, MotionParams
from lightfall.simulation.simulator import Simulator, build_model, kernel_seed

WANT_ALL = kmotion.WANT_ORIENTATION | kmotion.WANT_VELOCITY | kmotion.WANT_ANGULAR_VELOCITY


@wp.kernel
def _pcg(seed: int, ids: wp.array(dtype=wp.int32), out: wp.array2d(dtype=float), st: wp.array(dtype=wp.uint32)):
    i = wp.tid()
    r = wp.rand_init(seed, ids[i])
    for j in range(4):
        out[i, j] = wp.randf(r)
    st[i] = r


@wp.kernel
def _rose(psi: wp.array(dtype=float), amp: float, eps: float, k: float, point: wp.array(dtype=wp.vec4),
          turn: wp.array(dtype=float)):
    i = wp.tid()
    point[i] = kmotion.rose_point(psi[i], amp, eps, k)
    turn[i] = kmotion.rose_turn_rate(psi[i], eps, k)


@wp.kernel
def _still(db: kmotion.Database, consts: kmotion.MotionConstants, segments: wp.array(dtype=kmotion.Segment),
           tau: wp.array(dtype=float), pose: wp.array2d(dtype=float)):
    i = wp.tid()
    p = kmotion.still_eval(db, consts, segments[i], tau[i], WANT_ALL)
    for j in range(3):
        pose[i, j] = p.offset[j]
        pose[i, 7 + j] = p.velocity[j]
        pose[i, 10 + j] = p.angular_velocity[j]
    for j in range(4):
        pose[i, 3 + j] = p.orientation[j]


@wp.kernel
def _families(motion: wp.array(dtype=int), out: wp.array2d(dtype=int)):
    i = wp.tid()
    out[i, 0] = int(kmotion.is_planar(motion[i]))
    out[i, 1] = int(kmotion.is_helical(motion[i]))


@wp.kernel
def _markov(consts: kmotion.MotionConstants, k: wp.array(dtype=int), state: wp.array(dtype=int),
            u: wp.array(dtype=float), nxt: wp.array(dtype=int), first: wp.array(dtype=int)):
    i = wp.tid()
    nxt[i] = kmotion.markov_next(consts, k[i], state[i], u[i])
    first[i] = kmotion.initial_state(consts, k[i], u[i])


@wp.kernel
def _settle(elapsed: wp.array(dtype=float), settle_time: float, slide: wp.array(dtype=wp.vec3), q0: wp.quat,
            half_size: wp.vec2, pose: wp.array2d(dtype=float)):
    i = wp.tid()
    p = klanding.settle_pose(elapsed[i], settle_time, wp.vec3(0.3, -0.2, 0.0), slide[i], q0, half_size,
                             0, 0.1)  # a box outline (Outline.BOX)
    for j in range(3):
        pose[i, j] = p.position[j]
        pose[i, 7 + j] = p.velocity[j]
        pose[i, 10 + j] = p.angular_velocity[j]
    for j in range(4):
        pose[i, 3 + j] = p.orientation[j]
    pose[i, 13] = float(p.at_rest)


@wp.kernel
def _log_law(z: wp.array(dtype=float), h0: float, z0: float, out: wp.array2d(dtype=float)):
    i = wp.tid()
    out[i, 0] = kwind.height_scale(z[i], h0, z0)
    out[i, 1] = kwind.height_scale_slope(z[i], h0, z0)


def _launch(kernel, n, device, inputs, shapes):
    outs = [wp.zeros(s, dtype=d, device=device) for s, d in shapes]
    wp.launch(kernel, dim=n, inputs=inputs, outputs=outs, device=device)
    return [o.numpy() for o in outs]


def _model(database, device, n=1, **kw):
    args = dict(speed=np.full(n, 0.8), chord=np.full(n, 0.04), regime=np.full(n, Motion.PS), database=database,
                device=device, group_bodies=False)
    return build_model(**(args | kw))


def test_pcg_replica_matches_warp(device):
    """tests/pcg.py replicates warp/native/rand.h bit for bit (rand_init, randf)."""
    ids = np.array([0, 1, 2, 77, 123456, 2**31 - 1, -5], dtype=np.int32)
    for seed in (0, 7, 2**31 - 1):
        out, st = _launch(_pcg, len(ids), device, [seed, wp.array(ids, dtype=wp.int32, device=device)],
                          [((len(ids), 4), float), (len(ids), wp.uint32)])
        u, r = draws(rand_init(np.full(len(ids), seed), ids), 4)
        np.testing.assert_array_equal(out, u)
        np.testing.assert_array_equal(st, r)


def test_kernel_motion_families_are_the_hosts(device):
    """The kernels' is_planar / is_helical are kernels/flags.py's PLANAR_MOTIONS and
    HELICAL_MOTIONS."""
    m = np.array(list(Motion))
    (out,) = _launch(_families, len(m), device, [wp.array(m, dtype=int, device=device)], [((len(m), 2), int)])
    np.testing.assert_array_equal(out[:, 0], np.isin(m, PLANAR_MOTIONS))
    np.testing.assert_array_equal(out[:, 1], np.isin(m, HELICAL_MOTIONS))


def test_release_takes_its_choices_from_the_body_stream_in_order(database, device):
    """begin_bodies draws, from the stream (seed, body id): the plane azimuth 2 pi u0, the side
    (u1 < 1/2: -1), the first motion (u2 on the initial distribution), the search tree's four
    (u3..u6: TC's kind, Box-Muller r, member), the skipped TC-side draw u7, the segment's own
    Omega and amplitude factors (u8, u9), its plane turn (u10, u11) and the release tilt (u12,
    u13): 14 draws, so that the stream a body leaves with is the 14th."""
    n, params, seed = 600, MotionParams(), 11
    ids = np.random.default_rng(1).permutation(5000)[:n]
    regime = np.arange(n) % MOTION_COUNT + 1
    model = _model(database, device, n, regime=regime, body_id=ids, seed=seed, params=params,
                   initial=np.full(MOTION_COUNT, 1.0 / MOTION_COUNT))
    sim = Simulator(model, fps=24.0)
    u, rng_after = draws(rand_init(np.full(n, kernel_seed(seed)), ids), 14)
    u = u.astype(np.float64)
    flags = sim.body_values("flags")
    np.testing.assert_array_equal(sim.body_values("rng"), rng_after)
    np.testing.assert_array_equal(flags >> REGIME_SHIFT_BITS & int(BodyFlags.STATE_MASK), regime)
    np.testing.assert_allclose(sim.body_values("plane_azimuth"), 2 * np.pi * u[:, 0], rtol=2e-6)
    np.testing.assert_array_equal((flags & int(BodyFlags.SIDE)) != 0, u[:, 1] >= 0.5)
    state = np.minimum(np.floor(u[:, 2] * regime).astype(int) + 1, regime)  # uniform over L1..Lk
    np.testing.assert_array_equal(flags & int(BodyFlags.STATE_MASK), state)
    normal = np.sqrt(-2.0 * np.log(u[:, 8] + 1e-7))
    rate = np.exp(params.segment_rate_sigma * normal * np.cos(2 * np.pi * u[:, 9]))
    rate *= np.where(np.isin(state, HELICAL_MOTIONS), params.helical_rate, 1.0)
    np.testing.assert_allclose(sim.body_values("segment_rate"), rate, rtol=1e-5)
    ell = model.values("speed") / (model.values("omega") * rate)
    r = np.where(state == Motion.TC, np.clip(np.exp(params.chaos_sigma * np.sqrt(-2.0 * np.log(u[:, 4] + 1e-7))
                                                    * np.cos(2 * np.pi * u[:, 5])), params.chaos_min, params.chaos_max),
                 1.0)
    c = np.array([params.deviation[Motion(s).name] for s in state])
    amp = np.where(np.isin(state, PLANAR_MOTIONS), r, c) * ell
    amp *= np.exp(params.segment_amplitude_sigma * normal * np.sin(2 * np.pi * u[:, 9]))
    amp *= model.values("amplitude")  # the body's own amplitude factor
    np.testing.assert_allclose(sim.body_values("amplitude"), amp, rtol=2e-5)
    assert len(set(state)) == MOTION_COUNT


def test_rose_point_and_turn_rate_are_eq_7(device):
    """rose_point is Eq. 7's x = A cos psi (1 + eps sin k psi), y = A sin psi (...) and its
    d/dpsi; rose_turn_rate the turn of its tangent per radian of psi (numerically)."""
    psi = np.linspace(-3.0, 9.0, 4001)
    for amp, eps, k in ((0.3, 0.12, 2.0), (1.0, 0.0, 1.0), (0.05, 0.05, 4.0)):
        point, turn = _launch(_rose, len(psi), device, [wp.array(psi, dtype=float, device=device), amp, eps, k],
                              [(len(psi), wp.vec4), (len(psi), float)])
        r = amp * (1 + eps * np.sin(k * psi))
        dr = amp * eps * k * np.cos(k * psi)
        want = np.column_stack([r * np.cos(psi), r * np.sin(psi), dr * np.cos(psi) - r * np.sin(psi),
                                dr * np.sin(psi) + r * np.cos(psi)])
        np.testing.assert_allclose(point, want, atol=2e-6 * amp)
        heading = np.unwrap(np.arctan2(want[:, 3], want[:, 2]))
        np.testing.assert_allclose(turn[1:-1], np.gradient(heading, psi)[1:-1], atol=2e-4)


def _segments(database):
    """Segments of every kind: a flutter and a tumble glide (splice offset decaying), SD, TH, PS."""
    flutter, tumble = (int(np.flatnonzero(database.segment_kind == kind)[i]) for kind, i in ((0, 3), (1, 2)))
    out = []
    for motion, index, phase, angle, spin in ((Motion.PF, flutter, 0.7, (0.1, 0.3), 1.0),
                                              (Motion.PT, tumble, -2.0, (0.2, -0.2), -1.0),
                                              (Motion.SD, -1, 0.4, (0.9, 0.0), 1.0),
                                              (Motion.TH, -1, 1.1, (0.3, 0.0), -1.0),
                                              (Motion.PS, -1, -0.5, (2.0, 0.0), 1.0)):
        g = kmotion.Segment()
        g.motion, g.index, g.phase, g.angle, g.spin = int(motion), index, phase, wp.vec2(*angle), spin
        g.omega, g.ell, g.bank = 12.0, 0.05, 1.1
        g.amplitude = g.ell * (MOTIONS[motion].deviation if index < 0 else 0.9)
        out.append(g)
    return out


def test_still_eval_rates_are_the_derivatives_of_its_path(database, device):
    """still_eval's velocity is d offset / dt and its angular velocity the rate of its
    orientation (central differences in tau = Omega t, inside a splice's blend window and
    after it), for planar (Hermite database segments) and rose (Eq. 7) segments; the planar
    offset at a database sample is that sample scaled (s r l along the plane, z l / descent)."""
    model = _model(database, device)
    segs = _segments(database)
    tau = np.linspace(0.05, 2.9, 40)
    dt = 1e-3
    taus = np.concatenate([tau - dt, tau, tau + dt])
    g = [s for s in segs for _ in taus]
    (pose,) = _launch(_still, len(g), device, [model.database, model.constants, wp.array(g, dtype=kmotion.Segment,
                      device=device), wp.array(np.tile(taus, len(segs)), dtype=float, device=device)],
                      [((len(g), 13), float)])
    for i, s in enumerate(segs):
        a, b, c = pose[i * len(taus):(i + 1) * len(taus)].astype(np.float64).reshape(3, len(tau), 13)
        v = (c[:, :3] - a[:, :3]) / (2 * dt / s.omega)
        np.testing.assert_allclose(b[:, 7:10], v, atol=2e-3 * s.ell * s.omega, err_msg=f"velocity {Motion(s.motion)}")
        w = rotation_between(a[:, 3:7], c[:, 3:7]) / (2 * dt / s.omega)
        np.testing.assert_allclose(b[:, 10:13], w, atol=2e-3 * s.omega, err_msg=f"rate {Motion(s.motion)}")
    n = database.samples_per_segment
    f = segs[0]
    nodes = np.arange(0, n, 7)
    tau_nodes = (nodes * (database.segment_duration[f.index] / (n - 1))).astype(np.float32)
    (pose,) = _launch(_still, len(nodes), device, [model.database, model.constants, wp.array([f] * len(nodes),
                      dtype=kmotion.Segment, device=device), wp.array(tau_nodes, dtype=float, device=device)],
                      [((len(nodes), 13), float)])
    sz = database.sample_pos[f.index * n + nodes]
    want = np.column_stack([sz[:, 0] * f.amplitude * np.cos(f.phase), sz[:, 0] * f.amplitude * np.sin(f.phase),
                            sz[:, 1] * f.ell / database.segment_descent_rate[f.index]])
    np.testing.assert_allclose(pose[:, :3], want, atol=1e-6)


def test_markov_functions_invert_the_motion_table(database, device):
    """markov_next and initial_state pick, for a uniform u, the first motion j (state <= j <= k)
    whose cumulative probability in the regime's chain (the motion table) exceeds u; the
    initial distribution here is uniform over L1..Lk."""
    model = _model(database, device, initial=np.full(MOTION_COUNT, 1.0 / MOTION_COUNT))
    rows = [(k, i) for k in Motion for i in range(1, k + 1)]
    u = np.random.default_rng(3).random(200)
    k, state = (np.repeat([r[j] for r in rows], len(u)) for j in (0, 1))
    uu = np.tile(u, len(rows))
    nxt, first = _launch(_markov, len(uu), device, [model.constants] + [wp.array(x, dtype=d, device=device) for x, d in
                         ((k, int), (state, int), (uu, float))], [(len(uu), int), (len(uu), int)])
    want = []
    for kk, s, x in zip(k, state, uu):
        cdf = np.cumsum(MOTIONS[kk].chain[s - 1])
        want.append(next((j for j in range(s, kk + 1) if x < cdf[j - 1]), kk))
    np.testing.assert_array_equal(nxt, want)
    np.testing.assert_array_equal(first, np.minimum(np.floor(uu * k).astype(int) + 1, k))


@pytest.mark.parametrize("k", [Motion.TH, Motion.PS])
def test_simulated_transitions_follow_the_regime_chain(database, device, k):
    """The transitions bodies take at their splices (a frame holds at most one) match the
    regime's chain of the motion table: chi-square per row with several successors, and the
    certain rows always taken; the test sees a plausible mistake (a row's two largest
    probabilities swapped)."""
    n = 1500
    init = np.full(MOTION_COUNT, 1.0 / MOTION_COUNT)
    model = _model(database, device, n, regime=np.full(n, k), initial=init, seed=4,
                   release_position=np.tile([0.0, 0.0, 1e4], (n, 1)))
    sim = Simulator(model, fps=60.0)
    motion, count = [], []
    for _ in range(150):
        sim.step()
        motion.append(sim.body_values("flags") & int(BodyFlags.STATE_MASK))
        count.append(sim.body_values("segment_count"))
    motion, step = np.array(motion), np.diff(np.array(count), axis=0)
    assert step.max() <= 1
    counts = np.zeros((MOTION_COUNT, MOTION_COUNT))
    np.add.at(counts, (motion[:-1][step == 1] - 1, motion[1:][step == 1] - 1), 1)
    chain = np.zeros((MOTION_COUNT, MOTION_COUNT))
    chain[:k] = MOTIONS[k].chain
    branching = 0
    for i in range(k):
        row, cols = counts[i], chain[i] > 0
        assert row.sum() > 200, f"too few transitions from {Motion(i + 1).name}"
        assert row[~cols].sum() == 0, (Motion(i + 1).name, row)  # never where the chain cannot go
        if cols.sum() > 1:
            branching += 1
            p = chain[i][cols]
            assert stats.chisquare(row[cols], p * row.sum()).pvalue > 1e-3, (Motion(i + 1).name, row, p)
            wrong = p.copy()
            wrong[[np.argmin(p), np.argmax(p)]] = p.max(), p.min()  # the likeliest and the least likely swapped
            assert stats.chisquare(row[cols], wrong * row.sum()).pvalue < 1e-3
    assert branching >= 2


def test_settle_is_its_closed_form(device):
    """settle_pose: the reference point slides by v T (1 - (1 - t/T)^3) / 3 (a slide speed
    decaying as (1 - t/T)^2), spins about the normal by the same law, lies flat on the plane at
    T and rests there; its velocity and angular velocity are its pose's rates."""
    T, half = 0.3, (0.04, 0.015)
    q0 = wp.quat_from_axis_angle(wp.normalize(wp.vec3(1.0, 2.0, 0.5)), 1.1)
    t = np.concatenate([np.linspace(0.0, 0.29, 30), [0.3, 0.4]])
    dt = 1e-4
    ts = np.concatenate([t, t + dt, np.maximum(t - dt, 0.0)])
    runs = []
    for yaw in (0.0, 3.0):
        slide = np.tile([0.5, -0.25, yaw], (len(ts), 1))
        (pose,) = _launch(_settle, len(ts), device, [wp.array(ts, dtype=float, device=device), T,
                          wp.array(slide, dtype=wp.vec3, device=device), q0, wp.vec2(*half)], [((len(ts), 14), float)])
        runs.append(pose.astype(np.float64).reshape(3, len(t), 14))
    (p, up, down), (py, _, _) = runs
    travel = T * (1 - (1 - np.minimum(t / T, 1.0)) ** 3) / 3
    np.testing.assert_allclose(p[:, :2] - [0.3, -0.2], np.outer(travel, [0.5, -0.25]), atol=1e-6)
    moving = (t > dt) & (t < T - dt)
    np.testing.assert_allclose(p[moving, 7:10], (up - down)[moving, :3] / (2 * dt), atol=2e-3)
    w = rotation_between(down[moving, 3:7], up[moving, 3:7]) / (2 * dt)
    np.testing.assert_allclose(p[moving, 10:13], w, atol=2e-2)
    end = t >= T
    assert np.all(p[end, 13] == 1) and np.all(p[~end, 13] == 0) and np.all(p[end, 7:13] == 0)
    x, y = p[end, 3], p[end, 4]
    np.testing.assert_allclose(np.abs(1 - 2 * (x * x + y * y)), 1.0, atol=1e-5)  # flat: body z along +-z
    np.testing.assert_allclose(p[end, 2], 0.1, atol=1e-6)  # on the plane z = 0.1
    np.testing.assert_allclose(rotation_between(p[end, 3:7], py[end, 3:7]), [[0.0, 0.0, 3.0 * T / 3]] * end.sum(),
                               atol=1e-5)  # the spin's turn about the normal


def test_height_scale_is_the_log_law(device):
    """Eq. 18's factor ln(z / z0) / ln(h0 / z0) and its slope 1 / (z ln(h0 / z0)); 0 at and
    below the roughness length z0."""
    z = np.concatenate([np.linspace(-1.0, 0.3, 14), np.geomspace(0.3001, 40.0, 200)])
    for h0, z0 in ((2.0, 0.3), (10.0, 0.01)):
        (out,) = _launch(_log_law, len(z), device, [wp.array(z, dtype=float, device=device), h0, z0],
                         [((len(z), 2), float)])
        above = z > z0
        want = np.where(above, np.log(np.maximum(z, z0) / z0) / np.log(h0 / z0), 0.0)
        np.testing.assert_allclose(out[:, 0], want, rtol=1e-5, atol=1e-6)
        slope = np.where(above, 1.0 / (np.maximum(z, z0) * np.log(h0 / z0)), 0.0)
        np.testing.assert_allclose(out[:, 1], slope, rtol=1e-5)
        assert out[np.argmin(np.abs(z - h0)), 0] == pytest.approx(1.0, abs=1e-2)
