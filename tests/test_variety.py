"""Believable motion: the order of motions per main regime (lightfall.physics.markov), every body its own
motion (lightfall.physics.primitives.MotionParams' variety knobs), helices at physical rates, tumbling
in 3D. Statistical tests on small body counts; each tolerance says why it is what it is."""

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.kernels.flags import Motion
from lightfall.physics.primitives import MotionParams
from lightfall.simulation.simulator import Simulator, build_model

U_COIN, L_COIN = 0.158, 0.02  # the aluminium coin in water (docs/design.md, example bodies)


def run(database, device, n, seconds, fps=30, regime=Motion.PF, matrix=None, height=1e4, speed=U_COIN, chord=L_COIN,
        seed=7, params=None, record=("motion",)):
    """n identical bodies dropped from one point; the recorded frame fields stacked (frames, n, ...)."""
    kw = {} if params is None else {"params": params}
    model = build_model(speed=np.full(n, speed), chord=np.full(n, chord), regime=regime,
                        release_position=np.tile([0.0, 0.0, height], (n, 1)), database=database, seed=seed,
                        matrix=matrix, device=device, **kw)
    sim = Simulator(model, fps=fps)
    out = {k: [] for k in record}
    for _ in range(int(seconds * fps)):
        sim.step()
        f = sim.frame_arrays()
        for k in record:
            out[k].append(getattr(f, k))
    return {k: np.array(v) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# 1. the order of motions per main regime


@pytest.mark.slow
def test_fluttering_coins_drift_and_scatter_face_up(database, device):
    """The flutter's drift (flutter_drift_sigma): 200 coins dropped 0.5 m in water (the bundled
    coin) land 7-15 cm apart (std per axis): 1-yen coins dropped 50 cm land about 11-13 cm apart
    in experiments; 200 coins estimate a std to about 5 %, one seed's drifts and plane walks to
    about 10 % (9.8-11 cm over three seeds), hence the band. They land face up (fluttering disks
    do not flip; the release tilt and the landing tip a few): under 10 % upside down. Their
    written velocities carry the drift: each body's mean horizontal velocity over its fall is
    its displacement over the time (within 15 %: the frames' velocities sample the flutter's
    swing). Without the drift they land within 4 cm."""
    n, fps = 200, 30
    scatter = {}
    default = MotionParams().flutter_drift_sigma
    for sigma in (default, 0.0):
        model = build_model(speed=np.full(n, U_COIN), chord=np.full(n, L_COIN), regime=Motion.PF,
                            release_position=np.tile([0.0, 0.0, 0.5], (n, 1)), database=database, seed=15,
                            device=device, params=MotionParams(flutter_drift_sigma=sigma))
        sim = Simulator(model, fps=fps)
        v, p = [], []
        for _ in range(int(2.5 * fps)):  # before any lands (0.5 m at 0.158 m/s: 3.2 s)
            sim.step()
            f = sim.frame_arrays()
            v.append(f.velocity.astype(np.float64))
            p.append(f.position.astype(np.float64))
        for _ in range(int(2.5 * fps)):
            sim.step()
        f = sim.frame_arrays()
        scatter[sigma] = f.position[:, :2].std(axis=0)
        if sigma > 0:
            q = f.orientation
            up = 1 - 2 * (q[:, 0] ** 2 + q[:, 1] ** 2)
            assert (up < 0).mean() < 0.1
            v, p = np.array(v), np.array(p)
            moved = (p[-1, :, :2] - p[0, :, :2]) / ((len(p) - 1) / fps)
            mean_v = v[1:, :, :2].mean(axis=0)
            far = np.linalg.norm(moved, axis=1) > 0.02
            assert np.median(np.linalg.norm(mean_v[far] - moved[far], axis=1) / np.linalg.norm(moved[far], axis=1)) < 0.15
    assert np.all((0.07 < scatter[default]) & (scatter[default] < 0.15)), scatter
    assert np.all(scatter[0.0] < 0.04), scatter


def test_fluttering_coin_never_tumbles(database, device):
    """A PF coin's own chain is SD -> PF: no body of 200 enters PT or TC in 15 half periods (6 s,
    pi / Omega = 0.4 s); with Table 1 ("paper") the SD row sends 38 % of them to PT, so about 76
    of 200 do (fewer than 40 has a binomial probability far below 1e-9)."""
    motion = run(database, device, 200, seconds=6.0)["motion"]
    assert not np.isin(motion, (Motion.PT, Motion.TC)).any()
    assert (motion[-1] == Motion.PF).all()  # SD is short: P(still SD after 15 half periods) = 0.3^15
    paper = run(database, device, 200, seconds=6.0, matrix="paper")["motion"]
    assert np.isin(paper, (Motion.PT, Motion.TC)).any(axis=0).sum() > 40


@pytest.mark.parametrize("k, allowed", [(Motion.PT, {Motion.SD, Motion.PT}), (Motion.TC, {Motion.SD, Motion.TC}),
                                       (Motion.TH, {Motion.SD, Motion.PF, Motion.TH}),
                                       (Motion.PS, {Motion.SD, Motion.PF, Motion.TH, Motion.PS})])
def test_each_regime_shows_only_its_own_motions(database, device, k, allowed):
    """Each regime's chain visits only the states listed in lightfall.physics.markov.REGIME_CHAINS and
    ends in its own (absorbing) state: after 30 half periods (12 s) all but a few of 100 bodies
    are there (the slowest paths stay with probability <= 0.6 a half period: a body of PS is
    still short of it with probability below 1e-4)."""
    motion = run(database, device, 100, seconds=12.0, regime=k)["motion"].astype(int)
    assert set(np.unique(motion)) <= allowed
    assert np.all(np.diff(motion, axis=0) >= 0)
    assert (motion[-1] == k).mean() > 0.95


def test_unknown_table_is_refused(database, device):
    from lightfall.errors import LightfallError

    with pytest.raises(LightfallError, match="markov.table: 'table1' is not allowed; allowed: regime, paper"):
        build_model(speed=[U_COIN], chord=[L_COIN], regime=Motion.PF, database=database, matrix="table1", device=device)


# ----------------------------------------------------------------------------------------------
# 2. every body its own motion

N_SAME = 100  # identical coins from one point


@pytest.fixture(scope="module")
def same_point(database, device):
    """100 identical PF coins dropped from one point, 12 s (about 30 half periods) at 60 fps:
    per frame the position, velocity, the segment count and the stored amplitude."""
    n, fps = N_SAME, 60
    model = build_model(speed=np.full(n, U_COIN), chord=np.full(n, L_COIN), regime=Motion.PF,
                        release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database, seed=11,
                        device=device)
    sim = Simulator(model, fps=fps)
    out = {"position": [], "velocity": [], "orientation": [], "count": [], "amplitude": []}
    for _ in range(12 * fps):
        sim.step()
        f = sim.frame_arrays()
        out["position"].append(f.position)
        out["velocity"].append(f.velocity)
        out["orientation"].append(f.orientation)
        out["count"].append(sim.body_values("segment_count"))
        out["amplitude"].append(sim.body_values("amplitude"))
    out = {k: np.array(v) for k, v in out.items()}
    out["fps"] = fps
    return out


def _segment_durations(count, fps):
    """Per body, the durations (s) of its whole segments from the frames where its count steps."""
    out = []
    for b in range(count.shape[1]):
        edges = np.flatnonzero(np.diff(count[:, b]) > 0) / fps
        out.append(np.diff(edges))
    return out


def test_identical_bodies_fall_at_their_own_speed(same_point):
    """Descent CV between identical bodies >= 3 % (the per-body log-normal sigma 0.09 gives
    about 9 %; the CV's standard error with 100 bodies is about 0.7 %), the emitter's mean
    within 15 % of U (the factor's mean is 1: the sample mean is within 2 % of it)."""
    z = same_point["position"][:, :, 2]
    t = np.arange(1, len(z) + 1) / same_point["fps"]
    speed = (100.0 - z[-1]) / t[-1]
    assert speed.std() / speed.mean() > 0.03
    assert abs(speed.mean() / U_COIN - 1.0) < 0.15


def test_periods_differ_between_bodies_and_between_cycles(same_point):
    """Period CV between bodies >= 10 % (Omega's factors: sigma 0.09 and 0.12, 15 % together;
    each body's mean over its ~30 half periods is quantised to a frame, 1/24 of one); within a
    body the half periods differ (per-segment sigma 0.1: the CV of ~30 durations is near
    10 %, more than 3 % in every body but a rare one)."""
    durations = _segment_durations(same_point["count"], same_point["fps"])
    means = np.array([d.mean() for d in durations])
    assert means.std() / means.mean() > 0.10
    within = np.array([d.std() / d.mean() for d in durations])
    assert np.median(within) > 0.05 and (within > 0.03).mean() > 0.9


def test_amplitudes_differ_between_cycles(same_point):
    """Each new segment draws its own amplitude (sigma 0.12): a body's stored amplitudes over
    its segments have a CV > 5 % in nearly every body; between bodies the means differ by the
    amplitude factor (sigma 0.15) and Omega's (l = U / Omega)."""
    amp, count = same_point["amplitude"], same_point["count"]
    cv = []
    for b in range(amp.shape[1]):
        a = amp[np.flatnonzero(np.diff(count[:, b]) > 0) + 1, b]
        cv.append(a.std() / a.mean())
    assert np.median(cv) > 0.07 and (np.array(cv) > 0.05).mean() > 0.9
    means = amp.mean(axis=0)
    assert means.std() / means.mean() > 0.1


def test_same_point_drops_lose_their_phase(same_point):
    """Phase coherence |mean exp(i phase)| of the horizontal velocity's direction after 4 and 8
    mean half periods is below 0.3: 100 independent phases give about 0.09 (the mean of a
    Rayleigh |z|, sqrt(pi / 4n)); bodies in step would give 1."""
    fps = same_point["fps"]
    half = np.mean([d.mean() for d in _segment_durations(same_point["count"], fps)])
    v = same_point["velocity"]
    for k in (4, 8):
        f = int(round(k * half * fps))
        phase = np.arctan2(v[f, :, 1], v[f, :, 0])
        assert np.abs(np.exp(1j * phase).mean()) < 0.3


def test_release_pose_is_random_and_blends_in(same_point):
    """Released from a random tilt (up to release_tilt 0.6 rad about a random horizontal
    axis): the first frame's tilts spread over tens of degrees, where a level release gives
    one; the pose turns into the motion without a jump (no frame-to-frame turn above 0.5 rad
    in the first half second; the coin turns at most about 0.1 rad a frame at 60 fps)."""
    from rotations import rotation_between

    q = same_point["orientation"].astype(np.float64)
    normal_z = 1 - 2 * (q[0, :, 0] ** 2 + q[0, :, 1] ** 2)
    tilt = np.degrees(np.arccos(np.clip(np.abs(normal_z), 0, 1)))
    assert tilt.std() > 5.0 and tilt.max() > 20.0
    turn = np.linalg.norm(rotation_between(q[:30 - 1], q[1:30]), axis=-1)
    assert turn.max() < 0.5


def test_variety_is_deterministic_whatever_the_batch(database, device):
    """A body's own motion depends on (seed, body id) only: body 7 of a batch of 3 moves as
    body 7 of a batch of 40 in another order."""
    def last(ids):
        n = len(ids)
        model = build_model(speed=np.full(n, U_COIN), chord=np.full(n, L_COIN), regime=Motion.PF,
                            release_position=np.tile([0.0, 0.0, 10.0], (n, 1)), body_id=ids, database=database,
                            seed=3, device=device)
        sim = Simulator(model, fps=30)
        for _ in range(60):
            sim.step()
        return sim.frame_arrays().position[list(ids).index(7)]

    np.testing.assert_array_equal(last([7, 1, 2]), last(list(range(39, -1, -1))))


# ----------------------------------------------------------------------------------------------
# 3. helices at physical rates

U_LEAF, L_LEAF = 1.2, 0.042  # the leaf of scenes/leaf_in_air.toml


@pytest.fixture(scope="module")
def helices(database, device):
    """40 identical leaves kept in TH, 8 s at 60 fps: velocities, orientations and angular
    velocities after the first second (the release blend)."""
    n, fps = 40, 60
    init = np.zeros(6)
    init[4] = 1.0
    model = build_model(speed=np.full(n, U_LEAF), chord=np.full(n, L_LEAF), regime=Motion.TH, matrix=np.eye(6),
                        initial=init, release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database,
                        seed=4, device=device)
    sim = Simulator(model, fps=fps)
    out = {"velocity": [], "orientation": [], "angular_velocity": []}
    for _ in range(8 * fps):
        sim.step()
        f = sim.frame_arrays()
        for k in out:
            out[k].append(getattr(f, k).astype(np.float64))
    out = {k: np.array(v)[fps:] for k, v in out.items()}  # after the release blend
    return out


def test_slow_spiral_in_water_is_inclined(database, device):
    """A slow spiral in water (the disk of scenes/disk_in_water.toml: U 4.4 cm/s, 5 cm) banks
    centripetally by under a degree (A_e Omega^2 / g ~ 1e-3); its glide inclination (glide_tilt
    0.5 x sideways / fall speed ~ 0.45 U) tilts it by about 13 deg, and the bank varies within
    a fall: the wobble swings tan by 25 %, a sinusoid of about 3 deg whose robust std is about
    its amplitude; held in PS alone (no flutter between spirals, as in the scene, where the
    robust std is 5 deg) bodies of small bank factor swing less, so >= 2 deg on average.
    Without it the same disks lie within 2 deg of flat."""
    n, fps = 40, 30
    init = np.zeros(6)
    init[5] = 1.0
    tilts = {}
    for kappa in (0.5, 0.0):
        model = build_model(speed=np.full(n, 0.044), chord=np.full(n, 0.05), regime=Motion.PS, matrix=np.eye(6),
                            initial=init, release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database,
                            seed=4, device=device, params=MotionParams(glide_tilt=kappa))
        sim = Simulator(model, fps=fps)
        q = []
        for _ in range(20 * fps):
            sim.step()
            q.append(sim.frame_arrays().orientation.astype(np.float64))
        q = np.array(q)[5 * fps:]
        nz = 1 - 2 * (q[..., 0] ** 2 + q[..., 1] ** 2)
        tilts[kappa] = np.degrees(np.arccos(np.clip(np.abs(nz), 0, 1)))
    med = np.median(tilts[0.5], axis=0)
    robust = 1.4826 * np.median(np.abs(tilts[0.5] - med), axis=0)
    assert 8.0 < np.median(med) < 20.0
    assert robust.mean() >= 2.0
    assert np.median(tilts[0.0]) < 2.0


def test_helix_rotates_near_the_autorotation_rate(helices):
    """|omega| against 0.7 U / L (Smith 1970's autorotating plates): the median over bodies of
    each body's median is <= 1.5 (the goal; helical_rate 0.7 puts the circle's heading rate at
    0.7 U / L, the rose's swing and the bank's rate add a little)."""
    w = np.linalg.norm(helices["angular_velocity"], axis=-1)
    ratio = np.median(w, axis=0) / (0.7 * U_LEAF / L_LEAF)
    assert np.median(ratio) <= 1.5
    assert np.median(ratio) > 0.5  # it does rotate


def test_helix_moves_sideways_slower_than_it_falls(helices):
    """Sideways speed at most the fall speed for 95 % of the frames of every body but a rare
    one (A_e Omega = 0.55 U, times the amplitude factors and the rose's swing)."""
    v = helices["velocity"]
    ratio = np.hypot(v[..., 0], v[..., 1]) / -v[..., 2]
    assert np.percentile(ratio, 95) <= 1.0


def test_bank_varies_per_body_and_within_a_fall(helices):
    """The bank (the normal's tilt from vertical) is no longer locked at the 45 deg cap: its
    robust std over a body's fall is >= 3 deg on average (the wobble 0.25 alone swings tan
    by 25 %, about 8 deg at 40 deg), the bodies' medians differ by more than 2 deg (bank
    factor sigma 0.2), and none sits at exactly 45 deg."""
    q = helices["orientation"]
    nz = 1 - 2 * (q[..., 0] ** 2 + q[..., 1] ** 2)
    tilt = np.degrees(np.arccos(np.clip(np.abs(nz), 0, 1)))
    med = np.median(tilt, axis=0)
    robust = 1.4826 * np.median(np.abs(tilt - med), axis=0)
    assert robust.mean() >= 3.0
    assert med.std() > 2.0
    assert np.all(np.abs(med - 45.0) > 1e-3)


def test_helix_angular_velocity_is_the_orientations_rate(database, device):
    """The output angular velocity (heading rate plus the bank's own rate) matches the central
    difference of the orientations at 2000 fps away from splices and blend windows: within
    2 % of the body's Omega (the difference's error is second order, ~(Omega dt)^2)."""
    from rotations import rate_against_orientation

    n = 20
    init = np.zeros(6)
    init[4] = 1.0
    model = build_model(speed=np.full(n, U_LEAF), chord=np.full(n, L_LEAF), regime=Motion.TH, matrix=np.eye(6),
                        initial=init, release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database,
                        seed=4, device=device)
    omega = model.values("omega")
    sim = Simulator(model, fps=2000)
    diff, central, smooth, blend = rate_against_orientation(sim, 2000, 0.4)
    err = np.linalg.norm(diff, axis=-1) / omega
    ok = smooth & ~blend
    assert ok.sum() > 1000
    assert np.percentile(err[ok], 99) < 0.02


# ----------------------------------------------------------------------------------------------
# 4. tumbling in 3D


def test_tumbling_turns_its_plane(database, device):
    """The vertical plane of PT and TC turns between segments (a random walk of sigma 0.5 rad
    a segment): after 20 segments more than half of 100 bodies have turned their plane by
    more than 60 deg (the walk's std is then 0.5 sqrt(20) = 2.2 rad: P(|turn| > 60 deg) ~ 0.63;
    without the walk no body turns)."""
    n = 100
    for k in (Motion.PT, Motion.TC):
        init = np.zeros(6)
        init[k - 1] = 1.0
        model = build_model(speed=np.full(n, 0.65), chord=np.full(n, 0.005), regime=k, matrix=np.eye(6),
                            initial=init, release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database,
                            seed=9, device=device)
        sim = Simulator(model, fps=30)
        phi = [sim.body_values("plane_azimuth")]
        while sim.body_values("segment_count").min() < 20:
            sim.step()
            phi.append(sim.body_values("plane_azimuth"))
        turn = np.abs(np.unwrap(np.array(phi), axis=0)[-1] - phi[0])
        assert (turn > np.radians(60)).mean() > 0.5, k


def test_tumbling_pieces_spread_in_height(database, device):
    """Tumbling pieces of one burst fall at their own speeds (tumbling_speed_sigma 0.18): the
    height std of 200 pieces released at one height at 3 s is more than twice that at 0.5 s
    (a spread from the speeds alone grows as t: 6 x) and more than 10 cm (0.18 x 0.65 m/s x
    3 s = 35 cm expected)."""
    n = 200
    model = build_model(speed=np.full(n, 0.65), chord=np.full(n, 0.005), regime=Motion.TC,
                        release_position=np.tile([0.0, 0.0, 100.0], (n, 1)), database=database, seed=9,
                        device=device)
    sim = Simulator(model, fps=24)
    z = []
    for _ in range(72):
        sim.step()
        z.append(sim.frame_arrays().position[:, 2])
    assert np.std(z[71]) > 2.0 * np.std(z[11])
    assert np.std(z[71]) > 0.10


# ----------------------------------------------------------------------------------------------
# 5. each body its own wind lean (Eq. 19)


def _leans(database, device, params):
    """40 identical steady-descent bodies at one point in one wind (Eq. 19's tilt, W = 0.5 rad):
    per body the normal's tilt from vertical (rad) and its azimuth (rad) after 1 s."""
    from lightfall.physics.primitives import MotionParams
    from lightfall.shot.wind import Wind, WindSettings

    n = 40
    init = np.zeros(6)
    init[0] = 1.0
    wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=16, cell_size=0.5, seed=2, direction=30.0,
                             time_slices=8), device)
    model = build_model(speed=np.full(n, U_COIN), chord=np.full(n, L_COIN), regime=Motion.SD, matrix=np.eye(6),
                        initial=init, release_position=np.tile([0.0, 0.0, 3.0], (n, 1)), database=database, seed=1,
                        params=MotionParams(**params), device=device)
    sim = Simulator(model, fps=30, wind=wind, noise_amplitude=0.5)
    for _ in range(30):
        sim.step()
    q = sim.frame_arrays().orientation.astype(np.float64)
    x, y, z, w = q.T
    normal = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    return np.arccos(np.clip(normal[:, 2], -1, 1)), np.arctan2(normal[:, 1], normal[:, 0])


def test_bodies_lean_into_the_wind_each_their_own_way(database, device):
    """At one point in one wind, identical bodies lean by their own W (lean factor sigma 0.35:
    the tilts' CV is about 35 %, above 15 % with 40 bodies) about their own axis (offset sigma
    0.5 rad: the azimuths' circular spread 1 - |mean exp(i a)| ~ 0.12, above 0.05); without
    the knobs every body leans alike (the same wind, the same W, the same axis: CV below
    1 %)."""
    tilt, azimuth = _leans(database, device, {})
    assert tilt.std() / tilt.mean() > 0.15
    assert 1.0 - np.abs(np.exp(1j * azimuth).mean()) > 0.05
    off = dict(lean_sigma=0.0, lean_axis_sigma=0.0, release_tilt=0.0)
    tilt0, azimuth0 = _leans(database, device, off)
    assert tilt0.mean() > 0.05  # it does lean
    assert tilt0.std() / tilt0.mean() < 0.01


def test_scene_names_the_chain(tmp_path):
    """A scene's ``[markov] table`` picks the built-in chain ("regime" by default, "paper" for
    Table 1); an explicit matrix replaces it."""
    from lightfall.scene.schema import load_scene
    from lightfall.simulation.build import _scene_markov

    base = ('[scene]\nname = "t"\nfps = 24\nduration = 1.0\n[[emitter]]\nshape = "disk"\ndiameter = 0.02\n'
            'thickness = 0.001\ndensity = 2700\ncount = 1\nregion = { kind = "point", center = [0, 0, 1] }\n')
    cases = [("", (None, None)), ('markov = { table = "paper" }\n', ("paper", None)),
             ('markov = { initial = [1, 0, 0, 0, 0, 0] }\n', ("regime", (1, 0, 0, 0, 0, 0)))]
    for i, (extra, expected) in enumerate(cases):
        path = tmp_path / f"s{i}.toml"
        path.write_text(base + extra)
        assert _scene_markov(load_scene(path)) == expected


@pytest.mark.parametrize("field, value", [("speed_sigma", -0.1), ("plane_walk", float("nan")), ("helical_rate", 0.0),
                                          ("helical_k", 2.5), ("bank_limit", 3.0), ("bank_limit", 0.0),
                                          ("bank_wobble", 1.5), ("settle_time", 0.0),
                                          ("chaos_tumble_probability", 1.2), ("settle_slide", -0.5)])
def test_bad_motion_params_are_refused_in_one_line(field, value):
    """Every MotionParams knob is checked where it is made: one line naming the field, the
    value and what is allowed."""
    with pytest.raises(LightfallError) as err:
        MotionParams(**{field: value})
    text = str(err.value)
    assert "\n" not in text and text.startswith(f"params.{field}: {value!r}") and "allowed" in text


def test_every_bit_of_the_seed_reaches_the_kernels():
    """The kernels' random streams take 31 bits: the scene's 64-bit seed is folded, so seeds
    below 2^31 are kept and seeds 2^31 apart (which a mask would alias) differ."""
    from lightfall.simulation.simulator import constant_values, kernel_seed

    for s in (0, 1, 12345, 2**31 - 1):
        assert kernel_seed(s) == s
    for s in (0, 7, 2**40 + 3):
        assert kernel_seed(s) != kernel_seed(s + 2**31)
        assert 0 <= kernel_seed(s + 2**31) < 2**31
    assert constant_values(seed=2**63 - 1)["seed"] == kernel_seed(2**63 - 1)
