"""How bodies ride the wind (paper Sect. 6.2): p1 = p0 + u(p0) dt + (p' - p0), Eq. 18, Eq. 19."""

import math
from pathlib import Path

import numpy as np
import pytest
import warp as wp

from lightfall.errors import LightfallError
from lightfall.physics.primitives import MotionParams
from lightfall.shot.wind import Wind, WindSettings, height_scale
from lightfall.simulation.simulator import Simulator, build_model
from lightfall.simulation.types import LaunchOptions

U_BODY, L_BODY = 1.2, 0.04  # a leaf-like body in air
SCENES = Path(__file__).resolve().parent.parent / "scenes"


class UniformWind:
    """A wind of one constant velocity on the shared grid (duck-types lightfall.shot.wind.Wind)."""

    def __init__(self, velocity, device, reference_height=3.0, z0=0.3, cells=8, cell_size=0.5):
        self.grid = wp.array(np.tile(np.asarray(velocity, np.float32), (cells, cells, 1)), dtype=wp.vec3, device=device)
        self.origin = wp.vec2(0.0, 0.0)
        self.cell_size = cell_size
        self.reference_height = reference_height
        self.z0 = z0
        self.mean_speed = float(np.linalg.norm(velocity))

    def advance(self, dt):
        pass


#: The synthesis from the release on: the paper's wind model (instant, or the scene's response
#: time), without the release transient and its drag lag (tests/test_transient.py tests those).
SYNTHESIS = MotionParams(transient=False)


def bodies(database, device, n=32, regime=4, height=3.0, seed=3):
    return build_model(speed=np.full(n, U_BODY), chord=np.full(n, L_BODY), regime=regime,
                       release_position=np.tile([0.0, 0.0, height], (n, 1)), database=database, seed=seed, device=device,
                       params=SYNTHESIS)


def trajectory(sim, frames):
    out = []
    for _ in range(frames):
        sim.step()
        out.append(sim.frame_arrays())
    return out


@pytest.mark.parametrize("regime", [3, 4, 6])
def test_uniform_wind_drifts_bodies_downwind_at_the_wind_speed(database, device, regime):
    wind_v = np.array([3.0, -1.0, 0.0])
    fps = 60
    still = trajectory(Simulator(bodies(database, device, regime=regime), fps=fps), 90)
    windy = trajectory(Simulator(bodies(database, device, regime=regime), fps=fps,
                                 wind=UniformWind(wind_v, device)), 90)
    for a, b in zip(still[1:], windy[1:]):
        # same still-air path underneath (same random choices); the offset is the integrated wind
        assert np.array_equal(a.motion, b.motion)
    # the drift velocity is u scaled to the body's height by Eq. 18 (instant response)
    for f in range(1, 89):
        drift_v = windy[f + 1].velocity - still[f + 1].velocity
        z = windy[f].position[:, 2]
        expect = wind_v[None, :] * height_scale(z, 3.0, 0.3)[:, None]
        assert np.allclose(drift_v[:, :2], expect[:, :2], atol=0.02 * 3.0)
    # the wind adds no velocity jumps: the drift velocity changes by little per frame
    drift = np.array([w.velocity - s.velocity for w, s in zip(windy, still)])
    assert np.abs(np.diff(drift[2:], axis=0)).max() < 0.05 * np.linalg.norm(wind_v)


def test_zero_wind_is_still_air_bit_for_bit(database, device):
    zero = Wind(WindSettings(speed=0.0, reference_height=3.0, cells=16), device)
    assert not np.any(zero.numpy())
    still = trajectory(Simulator(bodies(database, device), fps=24), 48)
    calm = trajectory(Simulator(bodies(database, device), fps=24, wind=zero, noise_amplitude=0.3), 48)
    for a, b in zip(still, calm):
        assert np.array_equal(a.position, b.position)
        assert np.array_equal(a.orientation, b.orientation)


def test_turbulent_wind_orientation_noise_and_c1(database, device):
    wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=64, seed=4), device)
    sim = Simulator(bodies(database, device, n=64), fps=60, wind=wind, noise_amplitude=0.4)
    frames = trajectory(sim, 120)
    p = np.array([f.position for f in frames])
    q = np.array([f.orientation for f in frames])
    v = np.array([f.velocity for f in frames])
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(q))
    assert np.allclose(np.linalg.norm(q, axis=2), 1.0, atol=1e-4)
    # it travels downwind (+x) at about the mean wind speed at its height
    assert p[-1, :, 0].mean() > 0.5 * wind.mean_speed * 1.0
    calm = trajectory(Simulator(bodies(database, device, n=64), fps=60), 120)
    drift = v - np.array([f.velocity for f in calm])
    # the wind's contribution is continuous: per-frame changes are gust-sized, not jumps, while
    # both bodies fly (a landing stops a body: a jump that is not the wind's)
    lowest = np.minimum(p[:, :, 2], np.array([f.position[:, 2] for f in calm]))
    flying = (lowest[2:-1] > 0.05) & (lowest[3:] > 0.05)
    jumps = np.abs(np.diff(drift[2:], axis=0)).max(axis=2)
    assert flying.mean() > 0.5 and jumps[flying].max() < 0.5 * wind.mean_speed


def test_bodies_released_below_the_papers_roughness_length_drift(database, device):
    """Released at 0.2 m: under the paper's z0 = 0.3 m the wind there is 0 and they drop
    straight; over the default open-ground z0 = 0.03 m it is ln(0.2/0.03) / ln(2/0.03) = 0.45 of
    the wind at 2 m, and they drift. Each step moves a body by its Eq. 18 wind, so the drift is
    sum(h(z) (U + u') dt) over the fall; all bodies start at one point and meet one gust, whose
    u' / U = sigma_u / U = 2.5 u* / U = 0.24 here: within 3 sigma the drift is 0.28 .. 1.72 times
    sum(h(z) U dt)."""
    fps, frames = 120, 60
    still = trajectory(Simulator(bodies(database, device, n=16, height=0.2), fps=fps), frames)
    for z0 in (0.3, None):
        given = {} if z0 is None else {"z0": z0}
        wind = Wind(WindSettings(speed=3.0, reference_height=2.0, cells=32, seed=4, **given), device)
        windy = trajectory(Simulator(bodies(database, device, n=16, height=0.2), fps=fps, wind=wind), frames)
        drift = windy[-1].position[:, 0] - still[-1].position[:, 0]
        if z0 == 0.3:
            assert np.abs(drift).max() < 1e-6
            continue
        assert wind.z0 == 0.03
        z = np.array([f.position[:, 2] for f in windy[:-1]])
        assert z[-1].max() < 0.05  # landed within the frames
        expect = (height_scale(z, 2.0, wind.z0) * wind.mean_speed / fps).sum(axis=0)
        assert np.all(drift > 0.28 * expect) and np.all(drift < 1.72 * expect), (drift, expect)


@pytest.mark.slow  # 32 scene runs, ~10 s on the CPU
def test_stronger_wind_carries_the_leaf_farther_over_seeds(database, device):
    """The leaf of leaf_in_wind (released at 2 m) at 3 and 5 m/s, 16 seeds each (the same 16:
    the same phases, paired). A stronger wind must carry it farther on average: the mean of the
    paired differences more than 3 of its standard errors above 0 (a one-sided t-test, p < 0.5 %).
    Each run stops once the leaf is on the ground (within the scene's 8 s); at 5 m/s a landed
    leaf may be lifted again and hop along (re-lift, docs/design.md §20): its place then."""
    from lightfall.scene.schema import load_scene
    from lightfall.simulation.build import scene_simulator

    travel = {}
    for speed in (3, 5):
        out = []
        for seed in range(16):
            scene = load_scene(SCENES / f"leaf_in_wind_{speed}ms.toml", {"scene.seed": seed})
            sim = scene_simulator(scene, device=device, database=database)
            for _ in range((scene.frames - 1) // 15):
                sim.run(15)
                p = sim.state.position.numpy()[0]
                if p[2] < 0.05:  # landed: it lies on the ground and stays
                    break
            # on the ground, or hopping along it: a re-lifted leaf flies in its release transient
            # with the air at its height (docs/design.md §20); at 5 m/s its hops reach about 0.7 m,
            # never back up to the 2 m it fell from
            assert p[2] < 1.0, (speed, seed, p)
            out.append(-p[0])  # the wind blows toward -x
        travel[speed] = np.array(out)
    d = travel[5] - travel[3]
    assert d.mean() > 3.0 * d.std(ddof=1) / math.sqrt(len(d)), (travel, d)


def test_response_time_lags_behind_the_wind(database, device):
    wind_v = np.array([3.0, 0.0, 0.0])
    tau = 0.5
    sim = Simulator(bodies(database, device, regime=1, height=100.0), fps=60,
                    wind=UniformWind(wind_v, device, reference_height=100.0), response_time=tau)
    still = Simulator(bodies(database, device, regime=1, height=100.0), fps=60)
    a = trajectory(sim, 60)
    b = trajectory(still, 60)
    t = 1.0
    drift_x = (a[-1].position - b[-1].position)[:, 0]
    expect = 3.0 * (t - tau * (1 - math.exp(-t / tau)))  # integral of u (1 - exp(-t / tau))
    assert np.allclose(drift_x, expect, rtol=0.03)


def test_cpu_thread_split_is_bit_identical(database, monkeypatch):
    """On the CPU backend the bodies are split over threads: 1, 2 or 3 ranges give the same
    state bit for bit, in turbulent wind with substeps (every body computed the same way), the
    release on each thread's range too (some bodies with a release pose, velocity and spin)."""
    monkeypatch.setattr(Simulator, "MIN_BODIES_PER_THREAD", 50)
    draws = np.random.default_rng(5)
    pose = draws.normal(size=(300, 4))
    pose /= np.linalg.norm(pose, axis=1, keepdims=True)
    pose[::3] = np.nan  # these take the motion's own pose
    velocity, spin = draws.normal(size=(300, 3)), draws.normal(size=(300, 3))
    runs = []
    for threads in (1, 2, 3):
        wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=32, seed=4), "cpu")
        model = build_model(speed=np.linspace(0.3, 1.5, 300), chord=np.full(300, L_BODY), regime=np.arange(300) % 6 + 1,
                            release_position=np.tile([0.0, 0.0, 4.0], (300, 1)), database=database, seed=9, device="cpu",
                            release_orientation=pose, release_velocity=velocity, release_spin=spin)
        sim = Simulator(model, fps=24, substeps=2, wind=wind, noise_amplitude=0.3, cpu_threads=threads)
        assert len(sim._ranges) == threads
        runs.append(trajectory(sim, 60))
    for other in runs[1:]:
        for a, b in zip(runs[0], other):
            for name in ("position", "orientation", "velocity", "angular_velocity", "motion"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_grouped_bodies_match_model_order(database, device):
    """Grouping the bodies by main regime and release time (the GPU's default) changes only
    where a body is stored: frames (fresh and reused buffers) and State fields read through
    body_values come back in the model's order, the same bit for bit as the ungrouped run."""
    n = 240
    speed = np.random.default_rng(3).uniform(0.3, 1.5, n)
    # released over 6 x 6 x 1 m: within a release step the grouped slots go by the release
    # point's cell (lightfall.simulation.simulator.release_cells), not by index
    release = np.random.default_rng(4).uniform([-3.0, -3.0, 3.5], [3.0, 3.0, 4.5], (n, 3))
    runs = []
    for grouped in (False, True):
        wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=32, seed=4), device)
        model = build_model(speed=speed, chord=np.full(n, L_BODY),
                            regime=(np.arange(n) * 7) % 6 + 1, release_time=(np.arange(n) % 5) * 0.05,
                            release_position=release, database=database, seed=9, device=device,
                            group_bodies=grouped)
        sim = Simulator(model, fps=24, substeps=2, wind=wind, noise_amplitude=0.3)
        sim.GATHER_CHUNK = 100  # three gathers a frame, the last one short
        assert (model.body_order is not None) is grouped
        frames = []
        for _ in range(40):
            sim.step()
            a, b = sim.frame_arrays(), sim.frame_to_host()  # b: views that the next call overwrites
            for name in ("position", "orientation", "velocity", "angular_velocity", "released", "landed", "motion"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name
            frames.append((a, sim.body_values("segment_count"), sim.body_values("flags")))
        runs.append(frames)
    if grouped:
        assert np.array_equal(np.sort(model.body_order), np.arange(n))
        regime = sim.model.body_regime.numpy()
        assert np.all(np.diff(regime) >= 0)  # grouped by regime
        times = sim.model.body_release_time.numpy()  # then by release time (steps apart here)
        assert all(np.all(np.diff(times[regime == k]) >= 0) for k in range(1, 7))
        ids = np.asarray(model.body_order)
        assert any(np.any(np.diff(ids[(regime == k) & (times == t)]) < 0)  # within a step not by index
                   for k in range(1, 7) for t in np.unique(times))
    for (a0, c0, f0), (a1, c1, f1) in zip(*runs):
        assert np.array_equal(c0, c1) and np.array_equal(f0, f1)
        for name in ("position", "orientation", "velocity", "angular_velocity", "released", "landed", "motion"):
            assert np.array_equal(getattr(a0, name), getattr(a1, name)), name


def test_group_order_sorts_by_regime_then_release_step():
    """The grouped slots' order: a permutation, by main regime, then by release time within a
    step (1/240 s; ties by the release point's cell along a Z-order curve, then by index), also
    for releases spread over far more steps than the 16-bit key holds (coarser buckets: still in
    order of them), and None where nothing moves."""
    from lightfall.simulation.simulator import GROUP_TIME_BUCKETS, GROUP_TIME_QUANTUM, group_order, release_cells

    rng = np.random.default_rng(2)
    for span, spread in ((3.0, False), (600.0, False), (0.0, True), (600.0, True)):
        n = 20000
        regime, times = rng.integers(1, 7, n), rng.uniform(0.0, span, n)
        position = rng.uniform(-40.0, 40.0, (n, 3)) * [1.0, 1.0, 0.1] if spread else None
        order = group_order(regime, times, position)
        assert np.array_equal(np.sort(order), np.arange(n))
        r, t = regime[order], times[order]
        cell = np.zeros(n) if position is None else release_cells(position)[order].astype(np.int64)
        assert np.all(np.diff(r) >= 0)
        quantum = max(GROUP_TIME_QUANTUM, (times.max() - times.min()) / (GROUP_TIME_BUCKETS - 1))
        for k in range(1, 7):
            bucket = np.floor((t[r == k] - times.min()) / quantum)
            assert np.all(np.diff(bucket) >= 0)
            same = np.diff(bucket) == 0
            assert np.all(np.diff(cell[r == k])[same] >= 0)  # ties by the release point's cell
            same &= np.diff(cell[r == k]) == 0
            assert np.all(np.diff(order[r == k])[same] > 0)  # then by index
    assert group_order(np.repeat(np.arange(1, 7), 5), np.zeros(30)) is None
    assert group_order(np.repeat(np.arange(1, 7), 5), np.zeros(30), np.zeros((30, 3))) is None
    # 2*10^5 bodies released at once over 80 x 80 x 8 m (64 x 64 x 16 cells, about half a body of
    # a regime a cell): a warp's 32 from a few neighbouring cells along the curve, some metres
    # across, not from all over the box (given in random order: 76 m)
    n = 200_000
    position = rng.uniform(-40.0, 40.0, (n, 3)) * [1.0, 1.0, 0.1]
    order = group_order(rng.integers(1, 7, n), np.zeros(n), position)
    width = np.median(np.ptp(position[order][: n // 32 * 32].reshape(-1, 32, 3)[:, :, :2], axis=1))
    assert width < 0.15 * 80.0, width


def test_release_cells_follow_the_z_order_curve():
    """The release points' cells: 6, 6 and 4 bits along x, y, z over the points' box,
    interleaved x, y, z from the lowest bit (z only in the four lowest levels); a box flat along
    an axis puts every point in its first cell there."""
    from lightfall.simulation.simulator import release_cells

    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]], dtype=float)
    x_bits = sum(1 << p for p in (0, 3, 6, 9, 12, 14))
    y_bits = sum(1 << p for p in (1, 4, 7, 10, 13, 15))
    z_bits = sum(1 << p for p in (2, 5, 8, 11))
    assert release_cells(corners).tolist() == [0, x_bits, y_bits, z_bits, (1 << 16) - 1]
    # the first cells along x: 0, 1, 8 (bit 0, then bit 3 of the key)
    x = np.column_stack([np.array([0.0, 1.0, 2.0, 64.0]) + 0.5, np.zeros(4), np.zeros(4)])
    assert release_cells(x).tolist()[:3] == [0, 1, 8]
    assert release_cells(np.zeros((4, 3))).tolist() == [0, 0, 0, 0]
    assert len(release_cells(np.zeros((0, 3)))) == 0
    # boxes whose reciprocal or whose extent overflows a float (a scene may release at 1e-313 m
    # or span the float range): the same cells as a box of ordinary size, corner for corner
    for scale in (2.2250738585e-313, 5e-324, 1.0e308):
        assert release_cells(corners * scale).tolist() == [0, x_bits, y_bits, z_bits, (1 << 16) - 1], scale
    wide = np.array([[-1.7e308, 0.0, 0.0], [1.7e308, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert release_cells(wide).tolist() == [0, sum(1 << p for p in (0, 3, 6, 9, 12, 14)), 1 << 14]


def test_frame_to_host_matches_frame_arrays(database, device):
    """The run loop's reused host buffers hold the same frame as the fresh copies, frame after
    frame (the buffers are rewritten, not stale)."""
    sim = Simulator(bodies(database, device, n=64), fps=24)
    for _ in range(3):
        sim.step()
        a, b = sim.frame_arrays(), sim.frame_to_host()
        for name in ("position", "orientation", "velocity", "angular_velocity", "released", "landed", "motion"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        assert a.time == b.time


def test_angular_velocity_includes_the_wind_tilt_rate(database, device):
    """In turbulent wind the orientation noise of Eq. 19 turns the body as the wind it meets
    changes (the grid's field in time and along the body's path, and its direction): the
    angular velocity a frame reports is the rate of the whole orientation, tilt included. The
    central difference of the orientations of the frames either side agrees with it to the
    difference's own error, which falls faster than dt (as dt^2 where the rate is smooth); a
    rate that left the tilt out would be off by the tilt's rate (about 0.13 rad/s here, for
    every body in steady descent) whatever dt. The frame rates keep that error well above
    float32's (and a GPU's fast-math sin and cos, ~1e-6) in the difference."""
    from rotations import rate_against_orientation

    errors, rates = [], []
    for fps in (2000, 4000):
        n = 240
        model = build_model(speed=np.linspace(0.3, 1.5, n), chord=np.full(n, L_BODY), regime=np.arange(n) % 6 + 1,
                            release_position=np.tile([0.0, 0.0, 3.0], (n, 1)), database=database, seed=9, device=device,
                            params=SYNTHESIS)
        wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=32, seed=4), device)
        sim = Simulator(model, fps=fps, wind=wind, noise_amplitude=0.3)
        diff, central, smooth, _ = rate_against_orientation(sim, fps, 0.15)
        errors.append(np.linalg.norm(diff, axis=-1)[smooth])
        rates.append(np.linalg.norm(central, axis=-1)[smooth])
    (coarse, fine), rate = errors, np.median(rates[1])
    assert rate > 0.05  # the bodies do turn (most are in steady descent: the tilt alone)
    assert np.median(fine) < 0.05 * rate
    assert np.percentile(coarse, 99) > 2.5 * np.percentile(fine, 99)  # first order would give 2x


@pytest.mark.parametrize("field, value, allowed", [
    ("fast_math", 1, "allowed: True or False"),
    ("max_registers", -1, r"allowed: a whole number 0\.\.255 \(0: no cap\)"),
    ("max_registers", 300, r"allowed: a whole number 0\.\.255"),
    ("near_max_registers", 256, r"allowed: a whole number 0\.\.255 \(0: no cap\), or None"),
    ("block_dim", 100, "allowed: 32, 64, 128, 256, 512, 1024$"),
    ("sort_near", 1, r"allowed: True, False or None \(on a GPU\)$"),
])
def test_bad_launch_options_are_refused(field, value, allowed):
    """A launch option out of range is refused with one line naming the field, the value and
    what is allowed; so is a block whose registers do not fit a multiprocessor (1024 threads
    need a cap of at most 64 registers; an uncapped kernel may take 255, so 256 threads at most)."""
    with pytest.raises(LightfallError, match=rf"^options\.{field}: {value!r} is not allowed; {allowed}"):
        LaunchOptions(**{field: value})
    with pytest.raises(LightfallError, match=r"^options\.block_dim: 1024 is not allowed with max_registers 0; "
                                             r"allowed: 32, 64, 128, 256 \(block_dim x 256 registers at most "
                                             r"65536\)$"):
        LaunchOptions(block_dim=1024, max_registers=0)
    with pytest.raises(LightfallError, match=r"^options\.block_dim: 512 is not allowed with max_registers 0"):
        LaunchOptions(block_dim=512, max_registers=0)
    assert LaunchOptions(block_dim=1024, max_registers=64).block_dim == 1024
    assert LaunchOptions(block_dim=512, max_registers=127).block_dim == 512
    # the split step's second launch takes the same blocks: its cap counts too
    with pytest.raises(LightfallError, match=r"^options\.block_dim: 1024 is not allowed with max_registers 64 and "
                                             r"rest_max_registers 0; allowed: 32, 64, 128, 256 "):
        LaunchOptions(block_dim=1024, max_registers=64, rest_max_registers=0)
    assert LaunchOptions(block_dim=1024, max_registers=64, rest_max_registers=64).block_dim == 1024
    # not the near launch's (a shot's steps near a mesh: its launch sizes its own blocks)
    assert LaunchOptions(block_dim=1024, max_registers=64, near_max_registers=128).block_dim == 1024


@pytest.mark.parametrize("windy", [False, True])
def test_splice_split_takes_the_flying_splices_in_its_own_launch(database, device, windy):
    """LaunchOptions.split "splice": of the bodies the common step's kernel queues, the flying
    ones whose segment ends in the step splice in the second launch (a kernel half the rest's
    size); none is left for the rest's while they fly high, in still air or wind, and they
    splice (their segments move on)."""
    n = 400
    model = build_model(speed=np.linspace(0.4, 1.5, n), chord=np.full(n, L_BODY), regime=np.arange(n) % 6 + 1,
                        release_position=np.tile([0.0, 0.0, 50.0], (n, 1)), database=database, seed=3, device=device)
    wind = dict(wind=Wind(WindSettings(speed=3.0, reference_height=2.0, cells=32, seed=4), device),
                noise_amplitude=0.3, response_time=0.2) if windy else {}
    sim = Simulator(model, fps=60, options=LaunchOptions(split="splice"), **wind)
    assert len(sim._advance) == 3
    sim.run(150)  # past the release transients (in the gusty wind they take up to 2 s)
    before = sim.body_values("segment_count").copy()
    spliced, rest = 0, 0
    for _ in range(20):
        sim.step()
        spliced += int(sim._queues[0][1].numpy().sum())
        rest += int(sim._queues[1][1].numpy().sum())
    assert spliced > n, spliced  # about a sixth of the bodies splice a step at 60 fps
    assert rest == 0
    assert (sim.body_values("segment_count") > before).mean() > 0.5


def test_default_split_per_device_and_wind():
    """The step's split by default: one launch on the CPU over the flat ground, the queue in a
    shot (DEFAULT_SHOT_SPLITS); on a GPU the splices committed ahead, the common step apart
    and the rest queued, in the grid's wind over the flat ground too (DEFAULT_WIND_SPLIT), in a
    shot too; a split given is taken everywhere."""
    from lightfall.simulation.types import DEFAULT_SHOT_SPLITS, DEFAULT_SPLITS, DEFAULT_WIND_SPLIT

    o = LaunchOptions()
    assert [o.step_split(False), o.step_split(False, wind=True)] == ["none"] * 2
    assert o.step_split(False, shot=True) == o.step_split(False, True, shot=True) == DEFAULT_SHOT_SPLITS[False] == "queue"
    assert o.step_split(True) == DEFAULT_SPLITS[True] == "ahead"
    assert o.step_split(True, wind=True) == DEFAULT_WIND_SPLIT == "ahead"
    assert o.step_split(True, shot=True) == o.step_split(True, wind=True, shot=True) == DEFAULT_SHOT_SPLITS[True] == "ahead"
    for split in ("none", "mark", "queue", "splice", "ahead"):
        given = LaunchOptions(split=split)
        assert {given.step_split(c, w, s) for c in (False, True) for w in (False, True) for s in (False, True)} == {split}


def test_launch_options_do_not_change_cpu_results(database, device):
    """The Simulator takes its launch options keyword-only; every (fast math, register cap)
    pair is a kernel module of its own. The CPU backend ignores them: the same motion bit for
    bit. On a GPU the variants are compiled apart (other FMA contractions, fast or IEEE
    transcendentals): the same primitive motions, poses within float32 rounding accumulated
    over 120 steps and fast math's approximate sin and cos (1e-4 m of a 4 m fall, 1e-4 of a
    unit quaternion)."""
    runs = []
    for options in (LaunchOptions(), LaunchOptions(fast_math=False, max_registers=128, block_dim=64)):
        wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=32, seed=4), device)
        model = build_model(speed=np.linspace(0.3, 1.5, 300), chord=np.full(300, L_BODY), regime=np.arange(300) % 6 + 1,
                            release_position=np.tile([0.0, 0.0, 4.0], (300, 1)), database=database, seed=9, device=device)
        sim = Simulator(model, fps=24, substeps=2, wind=wind, noise_amplitude=0.3, options=options)
        assert sim.options == options
        runs.append(trajectory(sim, 60))
    exact = wp.get_device(device).is_cpu
    tolerance = {"position": 1e-4, "orientation": 1e-4, "velocity": 1e-3, "angular_velocity": 1e-2}  # m, 1, m/s, rad/s
    for a, b in zip(*runs):
        for name in ("motion", "landed"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
        for name, atol in tolerance.items():
            if exact:
                assert np.array_equal(getattr(a, name), getattr(b, name)), name
            else:
                np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=atol, err_msg=name)
    model = build_model(speed=np.full(4, 0.5), chord=np.full(4, L_BODY), regime=4, database=database, device=device)
    with pytest.raises(TypeError):
        Simulator(model, 24.0, 1, None, 0.0, 0.0, None, None, LaunchOptions())  # keyword only
    with pytest.raises(LightfallError, match=r"^simulator: options 'fast' is not allowed; allowed: a LaunchOptions$"):
        Simulator(model, options="fast")


def test_splices_ahead_give_the_one_launch_results(database, device, monkeypatch):
    """LaunchOptions.split "ahead" commits the splices the step before found due at the step's
    start (lightfall.kernels.motion.splice_ahead) and the common kernel ends their steps: the
    one launch's bodies bit for bit on the CPU, through intermittent bodies' flutter and tumble
    episodes, segments shorter than a step (a few splices in one), motion samples between
    frames (Simulator.sample_ahead: its probe's steps, of another length, queue their own due
    splices), the bodies split over three CPU threads and over four ranges taken in turn
    (LaunchOptions.overlap; on a GPU the ranges' launches on streams of their own). Almost every splice is committed
    ahead: the rest's queue keeps the few other steps."""
    n = 200
    episode = np.where(np.arange(n)[:, None] % 3 == 0, [[0.3, 0.4]], [[0.0, 0.0]])
    monkeypatch.setattr(Simulator, "MIN_BODIES_PER_THREAD", 50)  # (three ranges of the 200 on the CPU)
    runs, queued = [], []
    for split, threads, overlap in (("none", 1, 1), ("ahead", 1, 1), ("ahead", 3, 1), ("ahead", 1, 4)):
        model = build_model(speed=np.linspace(0.4, 1.5, n), chord=np.full(n, L_BODY),
                            regime=np.arange(n) % 6 + 1, release_position=np.tile([0.0, 0.0, 30.0], (n, 1)),
                            episode=episode, database=database, seed=21, device=device)
        sim = Simulator(model, fps=12, substeps=1,
                        options=LaunchOptions(split=split, overlap=overlap), cpu_threads=threads)
        frames, counts = [], []
        for f in range(40):
            sim.step()
            frames.append(sim.frame_arrays())
            if f % 5 == 4:
                frames.extend(sim.sample_ahead([0.25, 0.5]))
            if sim._queues:
                counts.append(int(sim._queues[0][1].numpy().sum()))
        runs.append(frames)
        queued.append(counts)
    for a, *others in zip(*runs):
        for b in others:
            for name in ("position", "orientation", "velocity", "angular_velocity", "motion"):
                if wp.get_device(device).is_cpu:
                    assert np.array_equal(getattr(a, name), getattr(b, name)), name
                else:  # (other kernels: other FMA contractions)
                    np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=1e-2, err_msg=name)
    # at 12 fps about a third of the bodies splice a step (some twice): all but a few ahead
    assert np.mean(queued[1][5:]) < 0.05 * n, queued[1]


@pytest.mark.parametrize("windy", [False, True])
def test_split_step_gives_the_one_launch_results(database, device, windy):
    """LaunchOptions.split runs the flat step as two launches (the common flying step, then every
    other step, marked or queued, or queued twice with the flying bodies' splices apart; the
    queues taken by as many threads as there are bodies or by a few in turn; under "ahead" also
    the bodies in three ranges, on a GPU each range's splices on a stream of their own beside the
    range before's common step: LaunchOptions.overlap): the same motion as one launch, bit for bit on the CPU, in still air and in a
    gusty wind followed with a response lag and tilting the bodies (Eq. 19), through splices,
    releases spread over the run, release transients, touchdowns and settles. On a GPU the two
    kernels are compiled apart (other FMA contractions): within float32 rounding accumulated
    over the run."""
    n = 240
    release_velocity = np.random.default_rng(5).normal(0.0, 1.0, (n, 3))
    runs, sims = [], []
    variants = [(LaunchOptions(split="none"), None), (LaunchOptions(split="mark"), None),
                (LaunchOptions(split="queue"), None), (LaunchOptions(split="queue"), 7),
                (LaunchOptions(split="splice"), None), (LaunchOptions(split="splice"), 7),
                (LaunchOptions(split="ahead"), None), (LaunchOptions(split="ahead"), 7),
                (LaunchOptions(split="ahead", overlap=3), None)]
    for options, threads in variants:
        model = build_model(speed=np.linspace(0.4, 1.5, n), chord=np.full(n, L_BODY), regime=np.arange(n) % 6 + 1,
                            release_time=np.linspace(0.0, 0.5, n),
                            release_position=np.column_stack([np.zeros(n), np.zeros(n), np.linspace(0.05, 2.0, n)]),
                            release_velocity=release_velocity, database=database, seed=11, device=device)
        wind = {}
        if windy:
            wind = dict(wind=Wind(WindSettings(speed=3.0, reference_height=2.0, cells=32, seed=4), device),
                        noise_amplitude=0.3, response_time=0.2)
        sim = Simulator(model, fps=30, substeps=2, options=options, **wind)
        if threads is not None:  # a few threads take the queue in turn (as a GPU's do at 10^6 bodies)
            sim._queue_threads = [(block, threads) for block, _ in sim._queue_threads]
            if sim._ahead is not None:
                kernel, (block, _), queues = sim._ahead
                sim._ahead = (kernel, (block, threads), queues)
        if options.overlap > 1:  # three ranges, on a GPU each range's launches on streams of their own
            assert len(sim._ranges) == 3 and (sim._streams is not None) == wp.get_device(device).is_cuda
        runs.append(trajectory(sim, 75))
        sims.append(sim)
    landed = runs[0][-1].landed
    assert 0.2 * n < landed.sum() < n  # both flying and landed bodies at the end
    assert (sims[0].body_values("segment_count") > 2).sum() > n // 2  # most bodies spliced
    exact = wp.get_device(device).is_cpu
    tolerance = {"position": 1e-4, "orientation": 1e-4, "velocity": 1e-3, "angular_velocity": 1e-2}  # m, 1, m/s, rad/s
    for a, *others in zip(*runs):
        for b in others:
            for name in ("motion", "landed", "released"):
                assert np.array_equal(getattr(a, name), getattr(b, name)), name
            for name, atol in tolerance.items():
                if exact:
                    assert np.array_equal(getattr(a, name), getattr(b, name)), name
                else:
                    np.testing.assert_allclose(getattr(b, name), getattr(a, name), rtol=0, atol=atol, err_msg=name)
