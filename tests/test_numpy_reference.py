"""The NumPy reference (lightfall/reference.py) against the Warp kernels on --device:
same random streams (Warp's PCG replicated bit for bit), same Markov sequences, same paths to
float32 rounding (on a GPU also the fast-math sin, cos and division, about 1e-6)."""

import numpy as np
import pytest
import warp as wp

from lightfall.primitives import PAPER_DEVIATION_COEFFICIENTS, MotionParams
from lightfall.reference import NumpyStepper, rand_init, randf
from lightfall.simulator import Simulator, build_model

#: The knobs the reference does not mirror, off: today's arithmetic (Table 1's order of motions
#: is kept by the reference's tables, which come from the same constant_values).
CLASSIC = MotionParams(
    speed_sigma=0.0, tumbling_speed_sigma=0.0, omega_sigma=0.0, amplitude_sigma=0.0, bank_sigma=0.0,
    lean_sigma=0.0, lean_axis_sigma=0.0, flutter_drift_sigma=0.0,
    segment_rate_sigma=0.0, segment_amplitude_sigma=0.0, plane_walk=0.0, release_tilt=0.0, helical_rate=1.0,
    bank_limit=0.0, bank_wobble=0.0, helical_epsilon=0.3, helical_k=4.0, settle_time=0.0, transient=False,
    deviation=dict(PAPER_DEVIATION_COEFFICIENTS),
)


def _inputs(database, per_regime=200, seed=5, initial=None, spread=1.0):
    rng = np.random.default_rng(seed)
    n = 6 * per_regime
    return dict(
        speed=rng.uniform(0.15, 1.2, n), chord=rng.uniform(0.01, 0.06, n), regime=np.repeat(np.arange(1, 7), per_regime),
        release_time=rng.uniform(0.0, 0.3, n),
        release_position=np.column_stack([rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n),
                                          rng.uniform(0.5, 3.0, n)]),
        body_id=rng.permutation(10 * n)[:n], seed=seed, initial=initial, database=database, params=CLASSIC)


def _compare(inputs, device, fps, substeps, seconds=2.0, wind=None, noise=0.0, response=0.0):
    sim = Simulator(build_model(**inputs, device=device), fps=fps, substeps=substeps, wind=wind,
                    noise_amplitude=noise, response_time=response)
    ref = NumpyStepper(inputs, fps=fps, substeps=substeps, wind=wind, noise_amplitude=noise, response_time=response,
                       wind_now=sim.wind_input.grid_now if wind is not None else None)
    n = ref.body_count
    s = sim.body_values  # State fields in the model's order
    same_seq = (s("flags") & 7) == ref.markov_state()
    pos_err = np.abs(s("position") - ref.position).max(axis=1)
    q_w = s("orientation")
    q_err = np.minimum(np.abs(q_w - ref.orientation), np.abs(q_w + ref.orientation)).max(axis=1)
    vel_err = np.zeros(n)
    ang_err = np.zeros(n)  # in units of the body's Omega
    flags_same = s("flags") == ref.flags
    for _ in range(int(round(seconds * fps))):
        ref.step()  # first: a shared Wind is advanced by the Simulator at the end of its frame
        sim.step()
        same_seq &= (s("flags") & 7) == ref.markov_state()
        flags_same &= s("flags") == ref.flags
        pos_err = np.maximum(pos_err, np.abs(s("position") - ref.position).max(axis=1))
        q_w = s("orientation")
        q_err = np.maximum(q_err, np.minimum(np.abs(q_w - ref.orientation), np.abs(q_w + ref.orientation)).max(axis=1))
        vel_err = np.maximum(vel_err, np.abs(s("velocity") - ref.velocity).max(axis=1))
        ang_err = np.maximum(ang_err, np.abs(s("angular_velocity") - ref.angular_velocity).max(axis=1) / ref.body_omega)
    same_seq &= s("segment_count") == ref.segment_count
    return sim, ref, same_seq, flags_same, pos_err, q_err, vel_err, ang_err


def test_pcg_matches_warp(device):
    """rand_init(seed, offset) and randf replicate warp/native/rand.h bit for bit."""

    @wp.kernel
    def draws(seed: int, ids: wp.array(dtype=wp.int32), out: wp.array2d(dtype=float), st: wp.array(dtype=wp.uint32)):
        i = wp.tid()
        r = wp.rand_init(seed, ids[i])
        for j in range(4):
            out[i, j] = wp.randf(r)
        st[i] = r

    ids = np.array([0, 1, 2, 77, 123456, 2**31 - 1, -5], dtype=np.int32)
    for seed in (0, 7, 2**31 - 1):
        out = wp.zeros((len(ids), 4), dtype=float, device=device)
        st = wp.zeros(len(ids), dtype=wp.uint32, device=device)
        wp.launch(draws, dim=len(ids), inputs=[seed, wp.array(ids, dtype=wp.int32, device=device)], outputs=[out, st],
                  device=device)
        r = rand_init(np.full(len(ids), seed), ids)
        ref = []
        for _ in range(4):
            r, u = randf(r)
            ref.append(u)
        np.testing.assert_array_equal(out.numpy(), np.stack(ref, axis=1))
        np.testing.assert_array_equal(st.numpy(), r)


@pytest.mark.parametrize("fps,substeps,initial", [
    (24.0, 1, "uniform"),  # every state from the start: planar and Eq. 7 begins
    (60.0, 1, None),  # the default: released in SD
    (30.0, 2, "uniform"),
])
def test_reference_follows_kernel(database, device, fps, substeps, initial):
    init = np.full(6, 1.0 / 6.0) if initial == "uniform" else None
    inputs = _inputs(database, initial=init)
    sim, ref, same_seq, flags_same, pos_err, q_err, vel_err, ang_err = _compare(inputs, device, fps, substeps)
    n = ref.body_count
    # the run exercises the kernel: splices, every state of every regime, landings, late releases
    assert ref.segment_count.sum() > 2 * n
    for k in range(1, 7):
        assert set(np.unique(ref.markov_state()[ref.body_regime == k])) <= set(range(1, k + 1))
    assert len(np.unique(ref.markov_state())) == 6
    assert 0 < ref.landed().sum() < n
    agree = same_seq & flags_same
    assert agree.mean() >= 0.99, f"{(~agree).sum()} of {n} bodies took other Markov / flag sequences"
    assert pos_err[agree].max() < 1e-3, pos_err[agree].max()
    assert q_err[agree].max() < 1e-3, q_err[agree].max()
    assert vel_err[agree].max() < 1e-2, vel_err[agree].max()
    assert ang_err[agree].max() < 1e-3, ang_err[agree].max()
    np.testing.assert_array_equal(sim.body_values("segment_index")[agree], ref.segment_index[agree])


def test_reference_follows_kernel_in_wind(database, device):
    """Bilinear periodic wind, Eq. 18's height factor, the response lag and Eq. 19's noise."""
    from lightfall.wind import Wind, WindSettings

    wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=16, cell_size=0.5, seed=2, direction=30.0,
                             time_slices=8), device)
    inputs = _inputs(database, per_regime=60, spread=6.0)
    _, ref, same_seq, flags_same, pos_err, q_err, vel_err, ang_err = _compare(inputs, device, 30.0, 2, wind=wind,
                                                                               noise=0.3, response=0.2)
    agree = same_seq & flags_same
    assert agree.mean() >= 0.99
    assert pos_err[agree].max() < 1e-3, pos_err[agree].max()
    assert q_err[agree].max() < 1e-3, q_err[agree].max()
    assert vel_err[agree].max() < 1e-2, vel_err[agree].max()
    assert ang_err[agree].max() < 1e-3, ang_err[agree].max()
    assert np.abs(ref.wind_velocity).max() > 0.5  # the wind was felt
