"""`lightfall stats`: the motion metrics on synthetic tracks with known answers, the USD reader's
axes and units, and a bundled scene measured end to end through the command line."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from lightfall.analysis import stats
from lightfall.cli import main

ROOT = Path(__file__).resolve().parents[1]

#: A unit square plate in the body frame (x-y plane, normal z), prototype units.
SQUARE = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])


def quat_x(angle):
    """xyzw quaternion of a rotation by ``angle`` (rad) about x."""
    return np.array([math.sin(angle / 2), 0.0, 0.0, math.cos(angle / 2)])


def circle_tracks(phases, fps=60.0, radius=0.1, freq=2.0, speed=1.0, height=3.0, rest=0.5, size=0.05, tilt=0.0):
    """Bodies falling at ``speed`` (m/s) from ``height`` (m) on horizontal circles (radius m,
    freq Hz), each from the origin at its start phase, then at rest on z = 0 for ``rest`` s."""
    n = len(phases)
    t = np.arange(0.0, height / speed + rest + 1e-9, 1.0 / fps)
    w = 2 * math.pi * freq
    ph = np.asarray(phases)[None, :]
    tt = np.minimum(t, height / speed)[:, None]
    x = radius * (np.cos(w * tt + ph) - np.cos(ph))
    y = radius * (np.sin(w * tt + ph) - np.sin(ph))
    z = np.broadcast_to(height - speed * tt, x.shape)
    pos = np.stack([x, y, z], axis=-1)
    air = (t < height / speed - 1e-9)[:, None]
    vel = np.stack([-radius * w * np.sin(w * tt + ph), radius * w * np.cos(w * tt + ph),
                    np.full(x.shape, -speed)], axis=-1) * air[..., None]
    q = np.broadcast_to(quat_x(tilt), (len(t), n, 4)).copy()
    return stats.Tracks(name="circles", times=t, position=pos, orientation=q, visible=np.ones((len(t), n), bool),
                        scale=np.tile([size, size, 0.0], (n, 1)), outlines=[SQUARE], velocity=vel,
                        angular_velocity=np.zeros(pos.shape))


def metrics(tr, rest=0.0):
    counts, ms = stats.emitter_metrics(tr, rest)
    return counts, {m.key: m for m in ms}


def test_circle_gives_its_period_amplitude_and_descent():
    counts, m = metrics(circle_tracks([0.0]))
    assert counts == {"bodies": 1, "measured": 1, "released": 1, "landed": 1}
    assert m["descent_speed_mean"].value == pytest.approx(1.0, rel=2e-3)
    assert m["period_mean"].value == pytest.approx(0.5, rel=5e-3)
    assert m["amplitude_mean"].value == pytest.approx(0.1, rel=0.03)
    assert m["period_cv_cycles"].value < 1.0 and m["period_cv_cycles"].n == 1
    assert m["airborne_time_mean"].value == pytest.approx(3.0, abs=1.0 / 60)
    # sideways speed 2 pi r f = 1.257 m/s against a descent of 1 m/s
    assert m["sideways_speed_mean"].value == pytest.approx(2 * math.pi * 0.1 * 2.0, rel=1e-3)
    assert m["sideways_ratio_over_1"].value == 100.0
    # one body: no spread between bodies
    assert m["descent_speed_cv"].value is None and m["period_cv_bodies"].value is None


def test_coarse_frames_still_give_the_period():
    """At 24 fps (12 frames a cycle) the parabolic refinement keeps the period within 1 %."""
    _, m = metrics(circle_tracks([0.3], fps=24.0))
    assert m["period_mean"].value == pytest.approx(0.5, rel=0.01)
    assert m["amplitude_mean"].value == pytest.approx(0.1, rel=0.05)


def test_identical_bodies_are_coherent_and_random_phases_are_not():
    _, same = metrics(circle_tracks([0.7, 0.7]))
    assert same["same_point_groups"].value == 1 and same["same_point_group_size"].value == 2
    for k in (1, 2, 4):
        assert same[f"coherence_{k}p"].value == pytest.approx(1.0, abs=1e-9) and same[f"coherence_{k}p"].n == 2
    assert same["descent_speed_cv"].value == pytest.approx(0.0, abs=1e-9)
    n = 200
    phases = np.random.default_rng(3).uniform(0, 2 * math.pi, n)
    _, rnd = metrics(circle_tracks(phases))
    assert rnd["same_point_group_size"].value == n
    # |mean of n random unit phasors| is about sqrt(pi / 4n) = 0.063; P(> 0.2) ~ exp(-n 0.04) = 3e-4
    for k in (1, 2, 4):
        assert rnd[f"coherence_{k}p"].value < 0.2 and rnd[f"coherence_{k}p"].n == n


def test_spread_of_descent_and_landing():
    """Two bodies at 1.0 and 1.25 m/s from 3 m: descent CV 11.1 %, airborne 3.0 and 2.4 s."""
    a, b = circle_tracks([0.0], speed=1.0), circle_tracks([0.0], speed=1.25)
    F = len(a.times)
    pad = lambda arr: np.concatenate([arr, np.repeat(arr[-1:], F - len(arr), axis=0)])  # noqa: E731
    tr = stats.Tracks("two", a.times, np.concatenate([a.position, pad(b.position)], axis=1),
                      np.concatenate([a.orientation, pad(b.orientation)], axis=1), np.ones((F, 2), bool),
                      np.tile([0.05, 0.05, 0.0], (2, 1)), [SQUARE],
                      velocity=np.concatenate([a.velocity, pad(b.velocity)], axis=1))
    _, m = metrics(tr)
    U = np.array([1.0, 1.25])
    assert m["descent_speed_mean"].value == pytest.approx(U.mean(), rel=2e-3)
    assert m["descent_speed_cv"].value == pytest.approx(100 * U.std() / U.mean(), rel=0.01)
    T = 3.0 / U
    assert m["landing_time_spread"].value == pytest.approx(100 * T.std() / T.mean(), rel=0.02)


def test_landing_scatter_of_a_same_point_group():
    """Circles from one point at different phases rest at different points: the scatter is the
    std per axis of those points (mean of x and y); one body alone has none."""
    tr = circle_tracks(np.linspace(0.0, 2 * math.pi, 12, endpoint=False), freq=1.3)
    _, m = metrics(tr)
    rest = tr.position[-1, :, :2]
    assert m["landing_scatter"].value == pytest.approx(rest.std(axis=0).mean(), rel=1e-9)
    assert m["landing_scatter"].value > 0.02 and m["landing_scatter"].n == 12
    _, m1 = metrics(circle_tracks([0.3]))
    assert m1["landing_scatter"].value is None


def test_landing_snap_tilt_and_sinking_outline():
    """A body tilted 30 deg that snaps flat, 150 deg about x, in its arrival frame: landing turn
    150, tilt 30 with no spread, and its outline sinks while the centre is near the ground."""
    tr = circle_tracks([0.0], fps=30.0, tilt=math.radians(30), size=0.1)
    f_land = int(np.argmax(tr.velocity[:, 0, 2] == 0))
    tr.orientation[f_land:, 0] = quat_x(math.radians(30 + 150))
    _, m = metrics(tr)
    assert m["landing_turn_max"].value == pytest.approx(150.0, abs=0.01)
    assert m["landing_turn_p95"].value == pytest.approx(150.0, abs=0.01)
    assert m["landing_snap_p95"].value == pytest.approx(150.0, abs=0.01)
    assert m["landing_plane_snap_p95"].value == pytest.approx(30.0, abs=0.01)  # 180 deg: the plane itself
    assert m["tilt_mean"].value == pytest.approx(30.0, abs=1e-6)
    assert m["tilt_std_min"].value == pytest.approx(0.0, abs=1e-6) and m["tilt_std_varied"].value == 0.0
    # the corner 0.05 sin 30 = 25 mm below the centre: above the ground at the last airborne
    # frame (33.3 mm up), then flat at rest
    assert m["lowest_outline"].value == pytest.approx(0.0, abs=1e-6) and m["lowest_outline_sunk"].value == 0.0
    tr.position[f_land - 1, 0, 2] = 0.01  # 10 mm up there: the corner 15 mm below the ground
    _, m = metrics(tr)
    assert m["lowest_outline"].value == pytest.approx(10.0 - 25.0, abs=1e-6)
    assert m["lowest_outline_sunk"].value == 100.0


def test_heading_change_of_a_turning_glide():
    """A body gliding at 0.5 m/s whose heading turns steadily by 90 deg over its fall."""
    fps, T = 30.0, 4.0
    t = np.arange(0.0, T + 1e-9, 1.0 / fps)
    head = np.radians(90.0) * t / T
    vh = 0.5 * np.stack([np.cos(head), np.sin(head)], axis=1)
    xy = np.cumsum(vh, axis=0) / fps
    pos = np.column_stack([xy, 4.0 - 0.8 * t])[:, None, :]
    vel = np.column_stack([vh, np.full(len(t), -0.8)])[:, None, :]
    tr = stats.Tracks("glide", t, pos, np.broadcast_to([0.0, 0, 0, 1], (len(t), 1, 4)).copy(),
                      np.ones((len(t), 1), bool), np.array([[0.02, 0.01, 0.0]]), [SQUARE], velocity=vel)
    counts, m = metrics(tr, rest=None)
    assert counts["landed"] == 0  # still moving at the last frame
    assert m["descent_speed_mean"].value == pytest.approx(0.8, rel=1e-6)
    # the 0.5 s window's average lags the heading by 0.25 s a side: 90 deg less 2 x 0.25 s of turn
    assert m["heading_change_median"].value == pytest.approx(90.0 * (T - 0.5) / T, abs=1.0)
    assert m["heading_turn_share"].value == 100.0
    assert m["lowest_outline"].value is None  # no rest plane


def test_cloud_spread_and_exclusions():
    """Bodies never released are left out; the cloud's spread is over the airborne bodies."""
    tr = circle_tracks([0.0, 1.0, 2.0, 3.0])
    tr.visible[:, 3] = False
    tr.position[:, 1, 2] += 0.2  # body 1 starts 0.2 m higher
    counts, m = metrics(tr)
    assert counts == {"bodies": 4, "measured": 4, "released": 3, "landed": 3}
    assert m["descent_speed_mean"].n == 3
    z = np.array([2.5, 2.7, 2.5])  # at 0.5 s
    assert m["spread_z_0.5s"].value == pytest.approx(z.std(), rel=1e-6) and m["spread_z_0.5s"].n == 3
    assert m["spread_z_1s"].value == pytest.approx(z.std(), rel=1e-6)
    r = np.sqrt(np.mean(np.sum((tr.position[30, :3, :2] - tr.position[30, :3, :2].mean(0)) ** 2, axis=1)))
    assert m["spread_r_0.5s"].value == pytest.approx(r, rel=1e-6)
    assert m["spread_z_3s"].n == 0 and m["spread_z_3s"].value is None  # all landed at 3 s
    assert m["spread_z_ratio"].value is None


def test_reader_undoes_y_up_and_units(tmp_path):
    """A Y-up stage in centimetres, written as lightfall writes (x, y, z) -> (x, z, -y) and
    q -> c q (c: -90 deg about x), reads back in z-up metres and rad/s."""
    from pxr import Gf, Usd, UsdGeom, Vt

    from lightfall.analysis.reader import read_tracks

    rng = np.random.default_rng(5)
    n, frames = 3, 4
    p_z = rng.normal(size=(frames, n, 3))
    w_z = rng.normal(size=(frames, n, 3))
    q_z = rng.normal(size=(frames, n, 4))
    q_z /= np.linalg.norm(q_z, axis=-1, keepdims=True)
    c = np.array([-math.sqrt(0.5), 0, 0, math.sqrt(0.5)])

    def to_y(v):
        return np.stack([v[..., 0], v[..., 2], -v[..., 1]], axis=-1)

    def qmul(a, b):
        ax, ay, az, aw = np.moveaxis(a, -1, 0)
        bx, by, bz, bw = np.moveaxis(b, -1, 0)
        return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)

    path = tmp_path / "y_up.usda"
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetTimeCodesPerSecond(25)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    inst = UsdGeom.PointInstancer.Define(stage, "/World/bits")
    mesh = UsdGeom.Mesh.Define(stage, "/World/bits/Prototypes/plate")
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in SQUARE])
    inst.CreatePrototypesRel().AddTarget(mesh.GetPath())
    inst.CreateProtoIndicesAttr([0] * n)
    inst.CreateIdsAttr(Vt.Int64Array([10, 11, 12]))
    inst.CreateScalesAttr([Gf.Vec3f(5.0, 2.0, 0.1)] * n)  # cm
    for k in range(frames):
        inst.CreatePositionsAttr().Set(Vt.Vec3fArray.FromNumpy(np.float32(to_y(p_z[k]) / 0.01)), k + 1)
        inst.CreateVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.float32(to_y(p_z[k]) / 0.01)), k + 1)
        inst.CreateAngularVelocitiesAttr().Set(Vt.Vec3fArray.FromNumpy(np.float32(np.degrees(to_y(w_z[k])))), k + 1)
        q_y = qmul(np.broadcast_to(c, (n, 4)), q_z[k])
        inst.CreateOrientationsfAttr().Set(Vt.QuatfArray.FromNumpy(np.float32(q_y)), k + 1)
        inst.CreateInvisibleIdsAttr().Set(Vt.Int64Array([11] if k == 0 else []), k + 1)
    stage.GetRootLayer().Save()

    (tr,), info = read_tracks(path)
    assert (info.up_axis, info.meters_per_unit, info.time_codes_per_second, info.ground) == ("Y", 0.01, 25.0, None)
    assert tr.name == "bits" and np.allclose(tr.times, np.arange(frames) / 25.0)
    assert np.allclose(tr.position, p_z, atol=1e-6)
    assert np.allclose(tr.velocity, p_z, atol=1e-6)
    assert np.allclose(tr.angular_velocity, w_z, atol=1e-5)
    same = np.abs(np.sum(tr.orientation * q_z, axis=-1))
    assert np.allclose(same, 1.0, atol=1e-6)
    assert tr.visible[0].tolist() == [True, False, True] and tr.visible[1:].all()
    assert np.allclose(tr.scale, [0.05, 0.02, 0.001]) and np.allclose(tr.outlines[0], SQUARE)
    chord, length, thin = stats.body_geometry(tr)
    assert np.allclose(chord, 0.02) and np.allclose(length, 0.05) and (thin == 2).all()


@pytest.mark.parametrize("name, content, message", [
    ("in.usdc", None, "is not a file"),
    ("in.png", "not an image either", "is not a USD file; allowed: .usd, .usda, .usdc"),
    ("in.usda", "this is not USD", "could not be opened as USD (<"),
    ("in.usdc", "short", "could not be opened as USD (File too small"),
    ("in.usda", "#usda 1.0\ndef Xform \"World\" {}\n", "has no PointInstancer"),
])
def test_bad_input_is_one_line(tmp_path, capsys, name, content, message):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    assert main(["stats", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("lightfall: error: stats: ") and message in err and "\n" not in err


def test_coin_in_water_end_to_end(tmp_path, capsys):
    """The bundled coin (U = 0.158 m/s from the paper's formulas), 135 frames (4.5 s) so that it
    lands and settles (the pile's settle, docs/design.md §15), its mid-plane half its 1.5 mm
    thickness above the ground."""
    out = tmp_path / "coin.usdc"
    assert main(["run", str(ROOT / "scenes" / "coin_in_water.toml"), "-o", str(out), "--frames", "135",
                 "--device", "cpu", "--count-scale", "3", "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["stats", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["up_axis"] == "Y" and report["meters_per_unit"] == 0.01 and report["frames"] == 135
    coin = report["emitters"]["coin"]
    assert coin["bodies"] == coin["measured"] == coin["released"] == coin["landed"] == 3
    m = {k: v["value"] for k, v in coin["metrics"].items()}
    assert m["descent_speed_mean"] == pytest.approx(0.158, rel=0.15)
    assert m["airborne_time_mean"] == pytest.approx(0.5 / 0.158, rel=0.15)
    assert m["chord_mean"] == pytest.approx(0.02, rel=1e-6)
    assert report["rest_height"] == pytest.approx(0.0, abs=1e-6)  # the ground: the outline lies t/2 above it
    assert m["same_point_group_size"] == 3
    assert coin["metrics"]["descent_speed_mean"]["unit"] == "m/s"
    assert main(["stats", str(out)]) == 0
    text = capsys.readouterr().out
    assert "emitter coin: 3 bodies, 3 released, 3 landed" in text and "descent speed mean" in text
    # a sample of the bodies: the first and the last
    assert main(["stats", str(out), "--json", "--bodies", "2"]) == 0
    sample = json.loads(capsys.readouterr().out)["emitters"]["coin"]
    assert (sample["bodies"], sample["measured"], sample["released"]) == (3, 2, 2)
    assert main(["stats", str(out), "--bodies", "-1"]) == 2
    assert "--bodies: -1 is not allowed" in capsys.readouterr().err


def test_locked_bank_has_no_robust_spread():
    """Body 0 is flat for its first 5 frames, then banked at 45 deg for the rest of its fall;
    body 1 swings 45 +- 10 deg: the plain std sees the entry transient, the robust one does not."""
    tr = circle_tracks([0.0, 0.0], fps=30.0)
    F = len(tr.times)
    f_land = int(np.argmax(tr.velocity[:, 0, 2] == 0))
    tilt0 = np.where(np.arange(F) < 5, 0.0, 45.0)
    tilt1 = 45.0 + 10.0 * np.sin(2 * math.pi * 1.3 * tr.times)
    for i, tilt in enumerate((tilt0, tilt1)):
        tr.orientation[:, i] = np.array([quat_x(math.radians(a)) for a in tilt])
    tr.orientation[f_land:] = quat_x(0.0)
    _, m = metrics(tr)
    air = slice(0, f_land)
    assert m["tilt_std_min"].value == pytest.approx(min(np.std(tilt0[air]), np.std(tilt1[air])), rel=1e-6)
    assert np.std(tilt0[air]) > 3.0
    assert m["tilt_robust_std_min"].value == pytest.approx(0.0, abs=1e-6)
    assert m["tilt_mean"].value == pytest.approx(45.0, abs=0.2)  # the bodies' medians
    # a sine of amplitude A has median absolute deviation A sin(pi / 4): robust std 1.048 A
    rob = 1.4826 * np.median(np.abs(tilt1[air] - np.median(tilt1[air])))
    assert rob == pytest.approx(10.48, rel=0.05)  # 3.9 cycles sampled: not exactly
    assert m["tilt_robust_std_mean"].value == pytest.approx(rob / 2, rel=1e-6)
    assert m["tilt_std_varied"].value == 50.0


def test_z_up_metres_and_y_up_centimetres_measure_the_same(tmp_path, capsys):
    """The coin written z-up in metres and (as bundled) Y-up in centimetres: the reader undoes
    the writer's axes and units, so every metric agrees to float32 rounding of the file (angles to
    the half precision of its orientations)."""
    text = (ROOT / "scenes" / "coin_in_water.toml").read_text()
    z_scene = tmp_path / "coin_z.toml"
    z_scene.write_text(text.replace('up_axis = "Y"', 'up_axis = "Z"').replace(
        "meters_per_unit = 0.01", "meters_per_unit = 1.0"))
    assert 'up_axis = "Z"' in z_scene.read_text()
    reports = []
    for scene in (ROOT / "scenes" / "coin_in_water.toml", z_scene):
        out = tmp_path / f"{scene.stem}.usdc"
        assert main(["run", str(scene), "-o", str(out), "--frames", "120", "--device", "cpu", "--count-scale", "4",
                     "--no-progress"]) == 0
        capsys.readouterr()
        assert main(["stats", str(out), "--json"]) == 0
        reports.append(json.loads(capsys.readouterr().out))
    assert [r["up_axis"] for r in reports] == ["Y", "Z"]
    y, z = (r["emitters"]["coin"]["metrics"] for r in reports)
    assert y.keys() == z.keys()
    for key in y:
        a, b = y[key]["value"], z[key]["value"]
        assert (a is None) == (b is None), key
        if a is not None:  # from the half-float orientations, rounded in each frame's axes: <= 0.07 deg a
            # sample, 12 um at the 1 cm radius of an outline
            tol = {"deg": 0.1, "mm": 0.02}.get(y[key]["unit"].split("/")[0], 1e-6)
            assert b == pytest.approx(a, rel=1e-3, abs=tol), key
