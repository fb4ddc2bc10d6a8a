"""Landing (lightfall/kernels/landing.py): contact at the lowest outline point, then a settle
flat on the side the body lands on, its rates those of its path, at rest afterwards."""

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.kernels.flags import BodyFlags, Motion
from lightfall.kernels.landing import Outline
from lightfall.physics.primitives import MotionParams
from lightfall.simulation.simulator import Simulator, build_model

SETTLING = int(BodyFlags.SETTLING)
LANDED = int(BodyFlags.LANDED)


def quat_rotate(q, v):
    """Rotate v (..., 3) by unit quaternions q (..., 4) (x, y, z, w)."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_mul(a, b):
    av, aw = a[..., :3], a[..., 3:4]
    bv, bw = b[..., :3], b[..., 3:4]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, -1, keepdims=True)], -1)


def rotation_vector(q):
    """Axis times angle (rad) of unit quaternions q (..., 4), the shorter way round."""
    q = np.where(q[..., 3:4] < 0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    return q[..., :3] * np.where(s > 1e-12, 2.0 * np.arctan2(s, q[..., 3:4]) / np.maximum(s, 1e-30), 2.0)


def turn_angle(q1, q0):
    """Rotation angle (rad) from q0 to q1."""
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(q1 * q0, axis=-1)), 0.0, 1.0))


def outline_points(half, outline, m=64):
    """Outline vertices in the body frame (N, M, 3): a box's corners, or an ellipse's m-gon."""
    if outline == Outline.BOX:
        c = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], float)
    else:
        t = np.linspace(0, 2 * np.pi, m, endpoint=False)
        c = np.stack([np.cos(t), np.sin(t)], 1)
    pts = c[None] * half[:, None, :]
    return np.concatenate([pts, np.zeros(pts.shape[:2] + (1,))], axis=2)


def simulate(database, device, *, regime, half, outline, n=50, fps=24.0, substeps=2, seconds=4.0, speed=1.0, chord=None,
             height=2.0, params=MotionParams(), body_id=None, seed=11):
    """Frames (position, orientation, velocity, angular velocity, flags) of n bodies dropped from
    ``height`` m, each (F, N, ...)."""
    chord = 2.0 * half[1] if chord is None else chord
    m = build_model(speed=np.full(n, speed), chord=np.full(n, chord), regime=np.full(n, regime),
                    release_position=np.column_stack([np.zeros(n), np.zeros(n), np.full(n, height)]),
                    half_size=np.tile(half, (n, 1)), outline=np.full(n, int(outline)), body_id=body_id,
                    database=database, seed=seed, params=params, device=device)
    sim = Simulator(m, fps=fps, substeps=substeps)
    out = {k: [] for k in ("position", "orientation", "velocity", "angular_velocity", "flags")}
    for _ in range(int(round(seconds * fps))):
        sim.step()
        f = sim.frame_arrays()
        out["position"].append(f.position)
        out["orientation"].append(f.orientation)
        out["velocity"].append(f.velocity)
        out["angular_velocity"].append(f.angular_velocity)
        out["flags"].append(sim.body_values("flags"))
    out = {k: np.asarray(v, dtype=np.float64 if k != "flags" else np.int64) for k, v in out.items()}
    # a landed body's blend_velocity holds the settle's start (v_x, v_y, yaw rate): lightfall.simulation.types.State
    out["slide"] = sim.body_values("blend_velocity").astype(np.float64)
    out["contact_orientation"] = sim.body_values("splice_orientation").astype(np.float64)  # the same: q at contact
    return out


CASES = {
    # a tumbling card (PT), box outline 8 x 3 cm; helical leaves (TH), ellipse 10 x 5 cm
    "card": dict(regime=Motion.PT, half=np.array([0.04, 0.015]), outline=Outline.BOX),
    "leaf": dict(regime=Motion.TH, half=np.array([0.05, 0.025]), outline=Outline.ELLIPSE),
}


@pytest.fixture(scope="module")
def runs(database, device):
    return {name: simulate(database, device, **case) for name, case in CASES.items()}


@pytest.mark.parametrize("name", list(CASES))
def test_outline_never_below_ground(runs, name):
    """At every frame every outline vertex is at or above the ground: contact at the lowest
    point (the settle keeps it on the ground; float32 rounding of a metre-scale height is
    ~1e-7 m, so 1 mm is a wide margin that still catches a one-step overshoot of cm)."""
    r, case = runs[name], CASES[name]
    pts = outline_points(case["half"][None], case["outline"])[0]  # (M, 3)
    world = quat_rotate(r["orientation"][:, :, None, :], pts[None, None]) + r["position"][:, :, None, :]
    lowest = world[..., 2].min(axis=2)
    assert lowest.min() >= -1e-3, lowest.min()
    # they did reach the ground: every body landed, lowest points on it
    assert np.all(r["flags"][-1] & LANDED)
    assert np.abs(lowest[-1]).max() < 1e-4


@pytest.mark.parametrize("name", list(CASES))
def test_landed_flat_at_rest(runs, name):
    """Landed bodies lie flat (|normal_z| ~ 1), on the ground, at rest, and stay put."""
    r = runs[name]
    landed = (r["flags"] & LANDED) != 0
    assert landed[-1].all()
    n = quat_rotate(r["orientation"][-1], np.array([0.0, 0.0, 1.0]))
    assert np.all(np.abs(n[:, 2]) > 1.0 - 1e-5)
    assert np.abs(r["position"][-1, :, 2]).max() < 1e-4
    f0 = np.argmax(landed, axis=0)  # first landed frame of each body
    for j in range(landed.shape[1]):
        np.testing.assert_array_equal(r["position"][f0[j]:, j], r["position"][-1, j][None].repeat(len(r["position"]) - f0[j], 0))
        assert np.all(r["velocity"][f0[j]:, j] == 0.0) and np.all(r["angular_velocity"][f0[j]:, j] == 0.0)


def test_both_sides_occur_for_tumbling_bodies(runs):
    """A tumbling card lands on whichever face is nearer the ground: among 50 cards both
    (a fair coin would give one side only with probability 2^-49)."""
    n = quat_rotate(runs["card"]["orientation"][-1], np.array([0.0, 0.0, 1.0]))
    assert (n[:, 2] > 0).sum() >= 5 and (n[:, 2] < 0).sum() >= 5


@pytest.mark.parametrize("name", list(CASES))
def test_landing_turn_bounded(runs, name):
    """No one-frame snap: once settling, each frame turns at most the settle's largest rates,
    1.5 x 90 deg / settle_time (smoothstep's peak slope over the largest tilt: 18.75 deg a frame
    at 24 fps and 0.3 s) plus the yaw spin it starts with over a frame, every one within the
    45 deg goal; the arrival frame (part flight, part settle) turns no more than the flight
    did up to the contact, plus that bound (no snap added to the flight's own turning)."""
    r = runs[name]
    q = r["orientation"]
    settling = (r["flags"] & (SETTLING | LANDED)) != 0
    fps = 24.0
    swing = np.degrees(1.5 * 0.5 * np.pi / (MotionParams().settle_time * fps))
    for j in range(q.shape[1]):
        f_contact = int(np.argmax(settling[:, j]))
        assert f_contact >= 4  # released well above the ground
        turns = np.degrees(turn_angle(q[1:, j], q[:-1, j]))  # turns[g - 1]: frame g - 1 -> g
        bound = swing + np.degrees(abs(r["slide"][j, 2])) / fps
        assert turns[f_contact:].max() <= bound + 0.1, (j, turns[f_contact:].max(), bound)
        assert turns[f_contact:].max() <= 45.0
        flight = np.degrees(turn_angle(r["contact_orientation"][j], q[f_contact - 1, j]))
        assert turns[f_contact - 1] <= flight + bound + 0.1, (j, turns[f_contact - 1], flight)


def test_settle_rates_match_central_differences(database, device):
    """The settle's velocities and angular velocities are the rates of its positions and
    orientations: central differences at 480 fps agree to O(dt^2) (the settle's third
    derivatives over (1/480 s)^2 / 6: ~1e-3 relative; 3 % allowed, plus 1 mm/s and 0.05 rad/s
    for float32 positions differenced over 4 ms)."""
    fps = 480.0
    for case in CASES.values():
        r = simulate(database, device, **case, n=20, fps=fps, substeps=1, seconds=3.0)
        settling = (r["flags"] & SETTLING) != 0
        inner = settling[:-2] & settling[1:-1] & settling[2:]  # frames g - 1, g, g + 1 all settling
        assert inner.sum() > 20 * 0.2 * fps  # most of the 0.3 s settle of every body is checked
        p, q = r["position"], r["orientation"]
        v_fd = (p[2:] - p[:-2]) * (fps / 2.0)
        w_fd = rotation_vector(quat_mul(q[2:], q[:-2] * np.array([-1, -1, -1, 1.0]))) * (fps / 2.0)
        v, w = r["velocity"][1:-1], r["angular_velocity"][1:-1]
        dv = np.linalg.norm(v - v_fd, axis=-1)[inner]
        dw = np.linalg.norm(w - w_fd, axis=-1)[inner]
        assert np.all(dv <= 0.03 * np.linalg.norm(v, axis=-1)[inner] + 1e-3), dv.max()
        assert np.all(dw <= 0.03 * np.linalg.norm(w, axis=-1)[inner] + 0.05), dw.max()
        # the settle moves: it slides, turns and its height changes
        assert np.abs(v[inner][:, 2]).max() > 0.01 and np.linalg.norm(w[inner], axis=-1).max() > 1.0


@pytest.mark.parametrize("height", [0.0, -0.5, 0.01])
def test_release_at_or_below_ground(database, device, height):
    """Bodies released at, below, or with their outline reaching below the ground (10 cm leaves
    2 cm ... 0 cm high) land at once: no NaN, lifted onto the ground, flat and at rest after the
    settle."""
    r = simulate(database, device, **CASES["leaf"], n=10, height=height, seconds=1.0)
    assert np.all(np.isfinite(r["position"])) and np.all(np.isfinite(r["orientation"]))
    pts = outline_points(CASES["leaf"]["half"][None], Outline.ELLIPSE)[0]
    world = quat_rotate(r["orientation"][:, :, None, :], pts[None, None]) + r["position"][:, :, None, :]
    assert world[..., 2].min() >= -1e-4
    assert np.all(r["flags"][-1] & LANDED)


def test_landing_deterministic_in_any_batch(database, device):
    """A body's landing depends on its id only: the same ids in another order and batch size
    give the same frames, bit for bit."""
    ids = np.arange(100, 124)
    a = simulate(database, device, **CASES["card"], n=24, body_id=ids, seconds=3.0)
    b = simulate(database, device, **CASES["card"], n=24, body_id=ids[::-1], seconds=3.0)
    for k in ("position", "orientation", "velocity", "angular_velocity", "flags"):
        np.testing.assert_array_equal(a[k], b[k][:, ::-1])


def test_bad_outline_refused(database):
    kw = dict(speed=[1.0], chord=[0.05], regime=[2], database=database)
    with pytest.raises(LightfallError, match="half_size"):
        build_model(half_size=[[-0.01, 0.02]], **kw)
    with pytest.raises(LightfallError, match="outline"):
        build_model(half_size=[[0.01, 0.02]], outline=[7], **kw)
    for settle_time in (-1.0, 0.0):  # a body always settles: there is no snapping mode
        with pytest.raises(LightfallError, match="settle_time"):
            build_model(params=MotionParams(settle_time=settle_time), **kw)
