"""Motion synthesis (paper Sects. 4.3, 5) on the Warp device of --device."""

import numpy as np
import pytest
from rotations import rate_against_orientation, rotation_between
from scipy import stats

from lightfall.errors import LightfallError
from lightfall.kernels.flags import MOTION_COUNT, BodyFlags, Motion
from lightfall.physics import markov
from lightfall.physics.primitives import MOTIONS, MotionParams
from lightfall.simulation.simulator import Simulator, build_model

U_COIN, L_COIN = 0.158, 0.02  # the aluminium coin in water (docs/design.md, example bodies)
NAMES = {int(m): m.name for m in Motion}


def only(state):
    """A matrix and initial distribution that keep every body in one primitive motion."""
    init = np.zeros(MOTION_COUNT)
    init[state - 1] = 1.0
    return np.eye(MOTION_COUNT), init


def test_motion_table_has_one_row_per_motion_and_chains_the_markov_module_uses():
    """The motion table (lightfall.physics.primitives.MOTIONS) has a row per Motion; each regime's chain
    is stochastic, never goes back and never above the regime, and is the chain the kernels'
    tables are built from; the Eq. 9 coefficients are the MotionParams defaults."""
    assert list(MOTIONS) == list(Motion) and len(Motion) == MOTION_COUNT
    tables = markov.chains("regime")
    for k, row in MOTIONS.items():
        chain = np.array(row.chain, dtype=float)
        assert chain.shape == (k, MOTION_COUNT)
        np.testing.assert_allclose(chain.sum(axis=1), 1.0)
        assert np.all(np.tril(chain[:, :k], -1) == 0) and np.all(chain[:, k:] == 0)
        np.testing.assert_array_equal(tables[k - 1, :k], chain)
        assert MotionParams().deviation[k.name] == row.deviation
        assert row.planar == (k in (Motion.PT, Motion.TC, Motion.PF))
    assert Motion.parse("L4") is Motion.parse("periodic fluttering") is Motion.parse(4) is Motion.PF


#: The primitives' own shapes: no per-segment variety (each segment's own rate and amplitude,
#: the plane's random walk, the release pose) and one descent speed; tests/test_variety.py
#: tests those.
SHAPES = MotionParams(speed_sigma=0.0, tumbling_speed_sigma=0.0, segment_rate_sigma=0.0, segment_amplitude_sigma=0.0,
                      plane_walk=0.0, release_tilt=0.0)


def simulate(database, device, n, frames, fps=120, regime=Motion.PF, matrix=None, initial=None, seed=7, height=5.0,
             body_id=None, release_time=None, record=True, params=MotionParams()):
    model = build_model(speed=np.full(n, U_COIN), chord=np.full(n, L_COIN), regime=regime,
                        release_position=np.tile([0.0, 0.0, height], (n, 1)), release_time=release_time,
                        body_id=body_id, database=database, seed=seed, matrix=matrix, initial=initial, device=device,
                        params=params)
    sim = Simulator(model, fps=fps)
    out = {"position": [], "orientation": [], "velocity": [], "motion": [], "side": [], "count": [], "landed": []}
    for _ in range(frames):
        sim.step()
        if record:
            f = sim.frame_arrays()
            out["position"].append(f.position)
            out["orientation"].append(f.orientation)
            out["velocity"].append(f.velocity)
            out["motion"].append(f.motion)
            out["landed"].append(f.landed)
            out["side"].append(np.where((sim.body_values("flags") & BodyFlags.SIDE) != 0, 1, -1))
            out["count"].append(sim.body_values("segment_count"))
    return sim, {k: np.array(v) for k, v in out.items()}


# ----------------------------------------------------------------------------------------------
# Markov chain


def test_markov_transition_frequencies_match_table_1(database, device):
    """Empirical transitions from every state match Table 1 restricted to <= k (chi-square), the
    chain of ``matrix="paper"``."""
    k = 6
    n = 3000
    init = np.full(6, 1.0 / 6.0)  # start bodies in every state so every row is visited
    _, rec = simulate(database, device, n, frames=150, fps=60, regime=k, matrix="paper", initial=init, height=1e4)
    motion, count = rec["motion"].astype(int), rec["count"]
    step = np.diff(count, axis=0)
    assert step.max() <= 1, "a step crossed two boundaries; lower the step"
    frm, to = motion[:-1][step == 1], motion[1:][step == 1]
    counts = np.zeros((6, 6))
    np.add.at(counts, (frm - 1, to - 1), 1)
    assert np.all(np.tril(counts, -1) == 0), "a transition went to a lower state"
    p_ref = markov.restricted(markov.validate_matrix(markov.TABLE_1), k)
    wrong = p_ref.copy()
    wrong[1] = np.roll(wrong[1], 1)  # a plausible mistake: row 2 shifted by one column
    wrong[1, :1] = 0
    wrong[1] /= wrong[1].sum()
    for i in range(5):  # the last state is absorbing
        row = counts[i]
        cols = p_ref[i] > 0
        assert row.sum() > 400, f"too few transitions from L{i + 1}"
        p = stats.chisquare(row[cols], p_ref[i][cols] * row.sum()).pvalue
        assert p > 0.001, (NAMES[i + 1], row, p_ref[i])
    row = counts[1]
    cols = (wrong[1] > 0) | (p_ref[1] > 0)
    expected = np.maximum(wrong[1][cols], 1e-6)
    expected *= row.sum() / expected.sum()
    assert stats.chisquare(row[cols], expected).pvalue < 0.001  # the test has the power to see it


@pytest.mark.parametrize("k", [1, 3, 4, 5])
def test_markov_sequences_non_decreasing_and_bounded_by_main_regime(database, device, k):
    _, rec = simulate(database, device, 400, frames=240, fps=30, regime=k, height=1e4)
    motion = rec["motion"].astype(int)
    assert motion.max() <= k and motion.min() >= 1
    assert np.all(np.diff(motion, axis=0) >= 0)
    if k > 1:
        assert (motion[-1] == k).mean() > 0.5  # state k is absorbing


@pytest.mark.parametrize("matrix, message", [
    (np.eye(5), "shape (5, 5) must be (6, 6)"),
    (np.where(np.eye(6) > 0, 1.0, 0.0) + np.diag([0.0] * 5, -1) * 0 + np.tril(np.full((6, 6), 0.1), -1), "must be 0: the matrix must be upper triangular"),
    (np.eye(6) * 0.5, "row sums to 0.5"),
    (np.eye(6) - 0.1 * np.eye(6, k=1), "must be >= 0"),
    (np.full((6, 6), np.nan), "is not a finite number"),
])
def test_bad_matrices_are_refused(database, device, matrix, message):
    with pytest.raises(LightfallError, match="markov.matrix") as e:
        build_model(speed=[U_COIN], chord=[L_COIN], regime=Motion.PF, database=database, matrix=matrix, device=device)
    assert message in str(e.value)


def test_any_upper_triangular_stochastic_matrix_is_accepted(database, device):
    m = np.triu(np.random.default_rng(0).random((6, 6)))
    m /= m.sum(axis=1, keepdims=True)
    _, rec = simulate(database, device, 200, frames=120, fps=30, regime=Motion.PS, matrix=m, height=1e4)
    assert np.all(np.diff(rec["motion"].astype(int), axis=0) >= 0)


# ----------------------------------------------------------------------------------------------
# shapes of the primitive motions (Fig. 8)


def run_primitive(database, device, state, n=12, seconds=4.0, fps=120):
    matrix, init = only(state)
    sim, rec = simulate(database, device, n, frames=int(seconds * fps), fps=fps, regime=state, matrix=matrix,
                        initial=init, height=100.0, params=SHAPES)
    assert np.all(rec["motion"] == state)
    return sim, rec


@pytest.mark.parametrize("state", [1, 2, 3, 4, 5, 6])
def test_mean_descent_speed_is_U(database, device, state):
    _, rec = run_primitive(database, device, state)
    z = rec["position"][:, :, 2]
    t = np.arange(len(z)) / 120.0
    half = len(z) // 4  # after the release transient
    speed = -(z[-1] - z[half]) / (t[-1] - t[half])
    assert np.all(np.abs(speed / U_COIN - 1.0) < 0.15), speed / U_COIN


def test_steady_descent_stays_near_a_point(database, device):
    _, rec = run_primitive(database, device, 1)
    xy = rec["position"][:, :, :2]
    assert np.abs(xy).max() < 0.25 * L_COIN  # a body-size fraction while it falls ~30 body sizes


@pytest.mark.parametrize("state", [2, 3, 4])
def test_planar_motions_lie_on_a_line_through_the_release_point(database, device, state):
    _, rec = run_primitive(database, device, state)
    for b in range(rec["position"].shape[1]):
        xy = rec["position"][:, b, :2]  # released at (0, 0)
        sv = np.linalg.svd(xy, compute_uv=False)
        assert sv[1] < 1e-3 * sv[0], (state, sv)
        assert np.ptp(np.linalg.norm(xy, axis=1)) > 0.2 * L_COIN  # it does move sideways


def fit_circle(xy):
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    sol, *_ = np.linalg.lstsq(A, (xy**2).sum(axis=1), rcond=None)
    c = sol[:2]
    return c, np.linalg.norm(xy - c, axis=1)


def test_spiral_lies_on_a_circle(database, device):
    _, rec = run_primitive(database, device, 6)
    for b in range(rec["position"].shape[1]):
        xy = rec["position"][60:, b, :2]  # after the release blend
        c, r = fit_circle(xy)
        assert r.std() < 0.02 * r.mean()
        assert np.linalg.norm(c) == pytest.approx(r.mean(), rel=0.1)  # the release point is on it


def test_helical_follows_the_rose_of_eq_7(database, device):
    from lightfall.physics.primitives import MotionParams

    eps, k = MotionParams().helical_epsilon, MotionParams().helical_k
    _, rec = run_primitive(database, device, 5, seconds=6.0)
    for b in range(rec["position"].shape[1]):
        xy = rec["position"][120:, b, :2]
        c, _ = fit_circle(xy)
        d = xy - c
        r = np.linalg.norm(d, axis=1)
        psi = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        # r = A_e (1 + eps sin(k psi + const)): fit in the basis (1, sin k psi, cos k psi)
        X = np.column_stack([np.ones_like(psi), np.sin(k * psi), np.cos(k * psi)])
        coef, *_ = np.linalg.lstsq(X, r, rcond=None)
        fitted = X @ coef
        assert np.hypot(coef[1], coef[2]) / coef[0] == pytest.approx(eps, rel=0.15)
        assert np.abs(r - fitted).max() < 0.08 * coef[0]


def test_fluttering_alternates_sides(database, device):
    _, rec = run_primitive(database, device, 4)
    side, count = rec["side"], rec["count"]
    step = np.diff(count, axis=0)
    changed = np.diff(side, axis=0) != 0
    assert np.all(changed[step == 1])
    assert np.all(~changed[step == 0])


def test_tumbling_keeps_one_side_while_turning(database, device):
    _, rec = run_primitive(database, device, 2)
    assert np.all(rec["side"] == rec["side"][0])
    # the broadside normal turns over and over about the plane's normal: count the flips
    q = rec["orientation"]
    normal_z = 1 - 2 * (q[..., 0] ** 2 + q[..., 1] ** 2)  # z of the rotated body z axis
    flips = (np.diff(np.sign(normal_z), axis=0) != 0).sum(axis=0)
    segments = rec["count"][-1]
    assert np.all(flips >= segments - 2)  # about one flip per half turn
    # and it drifts to one side: horizontal distance grows steadily
    dist = np.linalg.norm(rec["position"][:, :, :2], axis=2)
    assert np.all(dist[-1] > 2 * dist[len(dist) // 2] - 1e-9) or np.all(dist[-1] > 10 * L_COIN)


def test_chaotic_mixes_sides(database, device):
    _, rec = run_primitive(database, device, 3, n=40)
    side, count = rec["side"], rec["count"]
    step = np.diff(count, axis=0) == 1
    changed = (np.diff(side, axis=0) != 0)[step]
    assert 0.3 < changed.mean() < 0.7  # a fair coin per glide


# ----------------------------------------------------------------------------------------------
# robustness, ground, splices


def test_no_nan_after_long_runs_in_every_regime(database, device):
    for k in range(1, 7):
        sim, _ = simulate(database, device, 256, frames=600, fps=24, regime=k, height=1e3, record=False)
        f = sim.frame_arrays()
        for a in (f.position, f.orientation, f.velocity, f.angular_velocity):
            assert np.all(np.isfinite(a)), NAMES[k]
        assert np.allclose(np.linalg.norm(f.orientation, axis=1), 1.0, atol=1e-4)


def test_landing_stops_motion_and_lies_flat(database, device):
    _, rec = simulate(database, device, 64, frames=240, fps=24, regime=Motion.PS, height=0.5)
    landed = rec["landed"]
    assert landed[-1].all()
    first = landed.argmax(axis=0)
    for b in range(64):
        after = rec["position"][first[b]:, b]
        assert np.all(after == after[0])
        assert after[0, 2] == 0.0
        q = rec["orientation"][first[b], b]
        assert abs(1 - 2 * (q[0] ** 2 + q[1] ** 2)) == pytest.approx(1.0, abs=1e-5)  # flat, on either face
    assert np.all(rec["velocity"][-1] == 0.0)


def test_release_times_hold_bodies(database, device):
    n = 8
    release = np.linspace(0.0, 1.0, n)
    _, rec = simulate(database, device, n, frames=36, fps=24, release_time=release, height=2.0)
    for b in range(n):
        frame = int(np.floor(release[b] * 24 + 1e-6))  # frames ending at or before the release time
        if frame > 0:
            assert np.all(rec["position"][:frame, b] == [0.0, 0.0, 2.0])
        assert rec["position"][-1, b, 2] < 2.0


@pytest.mark.parametrize("k", [3, 6])
def test_splices_have_no_jumps(database, device, k):
    """Velocity is continuous: its largest frame-to-frame change halves with the frame step
    (it would stay put at a jump)."""
    jumps = []
    for fps in (120, 240):
        _, rec = simulate(database, device, 200, frames=int(3 * fps), fps=fps, regime=k, height=100.0)
        v = rec["velocity"][int(0.5 * fps):]
        jumps.append(np.abs(np.diff(v, axis=0)).max())
    assert jumps[1] < 0.7 * jumps[0], jumps  # a jump of size J would keep the maximum at J


def mixed_bodies(database, device, n=300, seed=4, initial=True, speed=(0.3, 1.5), chord=(0.01, 0.06)):
    """Bodies of every regime and many sizes, started in every state (planar, Eq. 7 and the
    blend windows between them within a fraction of a second), the synthesis from the release
    on (no release transient, whose rates tests/test_transient.py checks: it would hold them
    at rest for their first tenth of a second)."""
    rng = np.random.default_rng(seed)
    return build_model(speed=rng.uniform(*speed, n), chord=rng.uniform(*chord, n), regime=np.arange(n) % 6 + 1,
                       release_position=np.tile([0.0, 0.0, 100.0], (n, 1)),
                       initial=np.full(6, 1.0 / 6.0) if initial else None, database=database, seed=seed,
                       device=device, params=MotionParams(transient=False))


def body_omega(sim):
    """Omega (rad/s) of the simulator's bodies in the order given to build_model."""
    omega = sim.model.values("omega").astype(np.float64)
    return omega if sim.body_slot is None else omega[sim.body_slot]


def test_angular_velocity_is_the_rate_of_the_orientation(database, device):
    """The angular velocity a frame reports is the orientation's instantaneous rate: the central
    difference of the orientations of the frames either side agrees with it, in every primitive
    and blend window, to the difference's own error, which falls as dt^2 (a rate that is not
    the orientation's would leave an error that does not fall).

    The frame rates are chosen where that truncation error dominates the float32 rounding of the
    written orientations, which is a floor of about 1e-5 Omega that grows as 1/dt (at 4000 fps the
    99th percentile is about 50x that floor; at 8000 fps, on a GPU's fused multiply-adds, the floor
    reached a third of it and the ratio fell to 2.6)."""
    errors = []
    for fps in (2000, 4000):
        sim = Simulator(mixed_bodies(database, device), fps=fps)
        # long enough for a splice of every kind
        diff, _, smooth, blend = rate_against_orientation(sim, fps, 0.15)
        err = np.linalg.norm(diff, axis=-1) / body_omega(sim)  # in units of the body's Omega
        assert (smooth & blend).sum() > 1000  # blend windows are in the sample
        errors.append(err[smooth])
    coarse, fine = errors
    assert np.median(fine) < 1e-4
    assert np.percentile(fine, 99) < 1e-2
    assert np.percentile(coarse, 99) > 3.0 * np.percentile(fine, 99)  # second order: 4x
    assert coarse.max() > 3.0 * fine.max()


def test_orientation_has_no_jumps(database, device):
    """The orientation is continuous through every splice and blend window: the largest turn
    from one frame to the next halves with the frame step (a jump would keep it; a slerp towards
    a segment orientation that had turned more than pi away from the splice's flipped the body
    by up to pi in one frame, in helical motion)."""
    turns = []
    for fps in (1000, 2000):
        sim = Simulator(mixed_bodies(database, device), fps=fps)
        q = []
        for _ in range(fps):  # one second
            sim.step()
            q.append(sim.frame_arrays().orientation.astype(np.float64))
        q = np.array(q)
        turns.append(np.linalg.norm(rotation_between(q[:-1], q[1:]), axis=-1).max())
    assert turns[1] < 0.7 * turns[0], turns


def test_angular_velocity_does_not_depend_on_the_step(database, device):
    """Confetti-sized bodies turn by more than pi in a 24 fps frame: their angular velocity is
    still the instantaneous one, the same at one substep as at eight (a difference of the
    orientations over the step pointed the wrong way for a tenth of them)."""
    frames = []
    for substeps in (1, 8):
        sim = Simulator(mixed_bodies(database, device, n=400, seed=8, initial=False, speed=(0.4, 0.6),
                                     chord=(0.004, 0.006)), fps=24, substeps=substeps)
        omega = body_omega(sim)
        assert np.median(omega) / 24 > np.pi  # most turn by more than pi a frame
        rec = []
        for _ in range(24):
            sim.step()
            rec.append(sim.frame_arrays())
        frames.append(rec)
    for a, b in zip(*frames):
        moving = a.released & ~a.landed
        assert moving.all()
        err = np.linalg.norm(a.angular_velocity - b.angular_velocity, axis=1) / omega
        assert np.percentile(err, 99) < 1e-3, np.percentile(err, 99)


def test_path_does_not_depend_on_the_release_height(database, device):
    """A body's path relative to its release point is the same at 100 m and at 10^5 m, to the
    float32 rounding of the position there (ulp(10^5) = 0.0078 m, at most half of it a step):
    the segment origin moves once a step, by the sum of the step's splices taken relative to
    it. Long steps (0.5 fps, dozens of splices each) in every regime; a kernel that moved the
    stored origin at every splice (or, before, differenced absolute positions) drifted by up
    to 1.45 m here."""
    n, steps = 300, 6
    paths = []
    for z in (100.0, 1.0e5):
        rng = np.random.default_rng(5)
        model = build_model(speed=rng.uniform(0.3, 1.5, n), chord=rng.uniform(0.01, 0.06, n),
                            regime=np.arange(n) % 6 + 1, release_position=np.tile([0.0, 0.0, z], (n, 1)),
                            database=database, seed=11, device=device)
        sim = Simulator(model, fps=0.5)
        path = []
        for _ in range(steps):
            sim.step()
            path.append(sim.frame_arrays().position.astype(np.float64) - [0.0, 0.0, z])
        paths.append(np.array(path))
    assert -paths[0][-1, :, 2].max() > 0.8 * 0.3 * steps / 0.5  # they fell (U >= 0.3 m/s for 12 s)
    ulp = np.spacing(np.float32(1.0e5))
    assert np.abs(paths[1] - paths[0]).max() <= steps * ulp, np.abs(paths[1] - paths[0]).max()


# ----------------------------------------------------------------------------------------------
# determinism


def test_determinism_across_batches_and_orders(database, device):
    n = 64
    _, ref = simulate(database, device, n, frames=96, fps=24, regime=Motion.PS, seed=11)
    _, again = simulate(database, device, n, frames=96, fps=24, regime=Motion.PS, seed=11)
    assert np.array_equal(ref["position"], again["position"])
    assert np.array_equal(ref["orientation"], again["orientation"])
    # the same ten bodies inside a shuffled batch of 500 others
    pick = np.array([0, 3, 7, 12, 20, 33, 41, 50, 58, 63])
    others = np.arange(1000, 1500)
    ids = np.concatenate([others, pick])
    order = np.random.default_rng(5).permutation(len(ids))
    ids = ids[order]
    _, big = simulate(database, device, len(ids), frames=96, fps=24, regime=Motion.PS, seed=11, body_id=ids)
    where = np.array([np.nonzero(ids == p)[0][0] for p in pick])
    assert np.array_equal(big["position"][:, where], ref["position"][:, pick])
    assert np.array_equal(big["orientation"][:, where], ref["orientation"][:, pick])
    _, other_seed = simulate(database, device, n, frames=96, fps=24, regime=Motion.PS, seed=12)
    assert not np.array_equal(other_seed["position"], ref["position"])


def test_fixed_classes_are_the_nearest_to_pt_and_pf_keys(database, device):
    """MotionConstants.fixed_class (lightfall.kernels.motion.fixed_classes): the search tree's
    class for PT and PF gliding to each side, whose key (side 2 c_i, -pi) never changes, is the
    class of their kind and side whose centroid is nearest that key (NumPy, float64, each a clear
    winner), so that a splice into PT or PF may read it instead of scanning the classes."""
    from lightfall.simulation.simulator import database_arrays

    m = build_model(speed=np.full(4, U_COIN), chord=np.full(4, L_COIN), regime=np.full(4, 4),
                    release_position=np.tile([0.0, 0.0, 5.0], (4, 1)), database=database, seed=2, device=device)
    d = database_arrays(database)
    got = m.constants.fixed_class.numpy()
    params = MotionParams()
    for slot, (motion, kind, side) in enumerate(((Motion.PT, 1, -1), (Motion.PT, 1, 1), (Motion.PF, 0, -1),
                                                 (Motion.PF, 0, 1))):
        g = 2 * kind + (side > 0)
        first, last = d["class_group_start"][g], d["class_group_start"][g + 1]
        key = np.array([side * 2.0 * params.deviation[motion.name], -np.pi])
        dist = np.sum((d["class_centroid"][first:last].astype(np.float64) - key) ** 2, axis=1)
        best = int(np.argmin(dist))
        assert np.sort(dist)[1] - dist[best] > 1e-4 * dist[best]  # (no near tie for float32 to break otherwise)
        assert got[slot] == first + best, (motion.name, side, got)
        assert d["class_kind"][got[slot]] == kind and (d["class_side"][got[slot]] > 0) == (side > 0)
