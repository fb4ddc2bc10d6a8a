"""The beginning of every fall (lightfall.kernels.transient, lightfall.scene.launch): drops from rest,
throws, launch cones, jets, wind pick-up, instancer sources; measured from the written USD,
read back with pxr alone."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from lightfall.cli import main
from tests.test_shot import tree_asset, write_scene

G = 9.81
COIN = 'shape = "disk"\ndiameter = 0.02325\nthickness = 0.00233\nmass = 0.0075'
LEAF = 'shape = "leaf"\nlength = [0.05, 0.08]\nwidth = [0.03, 0.045]\nthickness = 0.0003\ndensity = 600'
TISSUE = 'shape = "rectangle"\nlength = 0.012\nwidth = 0.008\nthickness = 8e-5\ndensity = 250'
#: U of the coin in air (m/s), ``lightfall classify --shape disk --diameter 0.02325 --thickness
#: 0.00233 --mass 0.0075 --fluid air``.
COIN_U = 11.997
JET = """
[[jet]]
origin = [0.0, 0.0, 1.0]
direction = [0.0, 0.0, 1.0]
speed = 30.0
diameter = 0.06
duration = 0.4
"""


def scene(tmp_path, name, body, *, count, z, fps=60, duration=1.0, extra="", tail=""):
    p = tmp_path / f"{name}.toml"
    p.write_text(f"""fluid = "air"
[scene]
fps = {fps}
duration = {duration}
substeps = 2
seed = 7
up_axis = "Z"
[[emitter]]
name = "bodies"
{body}
count = {count}
region = {{ kind = "point", center = [0.0, 0.0, {z}] }}
release = {{ at = 0.0 }}
{extra}
{tail}""")
    return p


def simulate(path, tmp_path, *args) -> dict:
    out = tmp_path / f"{path.stem}.usdc"
    assert main(["run", str(path), "-o", str(out), "--no-progress", "--device", "cpu", *args]) == 0
    return read(out)


def read(path) -> dict:
    """Times (F,) s, positions (F, N, 3) m and orientations (F, N, 4) xyzw of a Z-up metre stage."""
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    inst = next(UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer))
    codes = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5)
    pos = np.array([np.asarray(inst.GetPositionsAttr().Get(c), dtype=np.float64) for c in codes])
    attr = inst.GetPrim().GetAttribute("orientationsf")
    attr = attr if attr and attr.HasAuthoredValue() else inst.GetOrientationsAttr()
    q = np.array([[[*x.GetImaginary(), x.GetReal()] for x in attr.Get(c)] for c in codes], dtype=np.float64)
    rel = inst.GetPrim().GetAttribute("lightfall:releaseTime")
    release = np.asarray(rel.Get(codes[0]), dtype=np.float64) if rel and rel.HasAuthoredValue() else None
    return {"t": (codes - codes[0]) / stage.GetTimeCodesPerSecond(), "p": pos, "q": q, "release": release}


def lightfall_stats(path) -> dict:
    """The first emitter's metrics of ``lightfall stats --json`` on ``path``, by key."""
    import contextlib
    import io
    import json

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["stats", str(path), "--json"]) == 0
    doc = json.loads(out.getvalue())
    metrics = next(iter(doc["emitters"].values()))["metrics"]
    return {key: m["value"] for key, m in metrics.items()}


def turn(q0, q1):
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(q0 * q1, axis=-1)), 0.0, 1.0))


def test_drop_from_rest_never_faster_than_free_fall(tmp_path):
    """Leaves released at rest in still air drop at most free fall's 49 mm (+3 mm) in 0.1 s, and
    (drag) noticeably less than it."""
    d = simulate(scene(tmp_path, "drop", LEAF, count=100, z=3.0, duration=0.2), tmp_path)
    k = int(np.argmin(np.abs(d["t"] - 0.1)))
    drop = d["p"][0, :, 2] - d["p"][k, :, 2]
    assert drop.max() <= 0.5 * G * 0.1**2 + 0.003
    assert np.median(drop) < 0.5 * G * 0.1**2 and drop.min() > 0.03  # U ~ 1.2 m/s: about 44 mm
    stats = lightfall_stats(tmp_path / "drop.usdc")  # lightfall stats reports the same
    assert stats["first_drop_max"] == pytest.approx(1e3 * drop.max(), abs=1.0)
    assert stats["launch_apex_median"] == pytest.approx(0.0, abs=1e-6) and stats["wind_response_time"] is None


def test_coin_dropped_from_two_metres(tmp_path):
    """A 1-euro-sized coin from 2 m takes at least free fall's 0.639 s (less 1 %) and lands
    within 10 cm of the drop point (std per axis)."""
    d = simulate(scene(tmp_path, "coin", COIN, count=60, z=2.0, fps=120, duration=1.0), tmp_path)
    z = d["p"][:, :, 2]
    touch = np.argmax(z <= z[-1][None] + 0.012, axis=0)  # within a coin's radius of where it rests
    assert np.median(d["t"][touch]) >= 0.63
    assert d["p"][-1, :, :2].std(axis=0).max() <= 0.10


def test_wind_picked_up_with_the_drag_lag(tmp_path):
    """Leaves released in a 3 m/s wind move at <= 0.65 of it 0.042 s later and >= 0.6 after 0.5 s."""
    wind = ('[wind]\nspeed = 3.0\nreference_height = 3.0\ndirection = 0\nz0 = 0.03\ncells = 32\n'
            'cell_size = 1.0\n')
    d = simulate(scene(tmp_path, "wind", LEAF, count=100, z=3.0, fps=48, duration=1.6, tail=wind), tmp_path)
    x = d["p"][:, :, 0].mean(axis=1)
    v = np.gradient(x, d["t"])
    assert v[2] / 3.0 <= 0.65  # 0.042 s (quadratic drag: about 0.4-0.5)
    assert v[24] / 3.0 >= 0.6  # 0.5 s
    # lightfall stats: the drift reaches 1 - 1/e of its later mean within the drag's time scale
    assert 0.02 <= lightfall_stats(tmp_path / "wind.usdc")["wind_response_time"] <= 0.2


def test_coin_thrown_up_peaks_as_quadratic_drag(tmp_path):
    """A coin thrown straight up at 8 m/s peaks within 15 % of (U^2 / 2g) ln(1 + v0^2 / U^2),
    clearly below the 3.26 m of no drag."""
    extra = 'launch = { speed = 8.0, direction = [0, 0, 1] }'
    d = simulate(scene(tmp_path, "up", COIN, count=40, z=0.5, fps=120, duration=0.9, extra=extra), tmp_path)
    apex = np.median(d["p"][:, :, 2].max(axis=0) - 0.5)
    want = COIN_U**2 / (2 * G) * math.log(1 + 64.0 / COIN_U**2)
    assert abs(apex / want - 1) <= 0.15 and apex < 0.9 * 64 / (2 * G)


def test_launch_directions_uniform_in_the_cone(tmp_path):
    """Coins thrown into a 20 degree cone: median angle 14.1 degrees (uniform over the cap: cos
    uniform in [cos 20, 1]), none outside; the first frame's displacement less gravity's sag."""
    extra = 'launch = { speed = 12.0, direction = [0, 0, 2], cone = 20.0 }'
    d = simulate(scene(tmp_path, "cone", COIN, count=400, z=1.0, fps=240, duration=0.01, extra=extra), tmp_path)
    step = d["p"][1] - d["p"][0]
    step[:, 2] += 0.5 * G * d["t"][1] ** 2
    ang = np.degrees(np.arccos(step[:, 2] / np.linalg.norm(step, axis=1)))
    median = math.degrees(math.acos(0.5 * (1 + math.cos(math.radians(20)))))
    assert abs(np.median(ang) - median) < 1.5  # 4 standard errors of the median over 400
    assert ang.max() < 20.5


def test_cannon_jet_carries_tissue_metres_up(tmp_path):
    """Tissue confetti thrown up at 20 m/s rises <= 0.4 m on its own (drag), 1.5-25 m (median)
    inside a 30 m/s, 6 cm, 0.4 s jet."""
    extra = 'launch = { speed = 20.0, direction = [0, 0, 1], cone = 4.0 }'
    alone = simulate(scene(tmp_path, "alone", TISSUE, count=60, z=1.0, duration=1.0, extra=extra), tmp_path)
    assert np.median(alone["p"][:, :, 2].max(axis=0) - 1.0) <= 0.4
    jet = simulate(scene(tmp_path, "jet", TISSUE, count=60, z=1.0, duration=1.5, extra=extra, tail=JET), tmp_path)
    assert 1.5 <= np.median(jet["p"][:, :, 2].max(axis=0) - 1.0) <= 25.0


def test_instancer_leaves_do_not_snap_at_release(tmp_path):
    """Leaves detached from a PointInstancer turn over their release frame by at most half their
    median turn a frame in flight."""
    tree_asset(tmp_path / "tree.usda")
    s = write_scene(tmp_path, tmp_path / "tree.usda", "/Tree/Leaves", count=24, frames=40, end=0.3)
    out = tmp_path / "leaves.usdc"
    from lightfall.output.run import run_scene

    run_scene(s, out, device="cpu", progress=False)
    d = read(out)
    n = d["p"].shape[1]
    k = np.searchsorted(d["t"], d["release"], side="right")
    released = k < len(d["t"])
    rows = np.flatnonzero(released)
    at_release = turn(d["q"][k[rows] - 1, rows], d["q"][k[rows], rows])
    turns = turn(d["q"][:-1], d["q"][1:])
    flight = np.array([np.median(turns[k[i] + 8:, i]) for i in rows])
    assert n == 24 and len(rows) >= 20
    assert np.all(at_release <= 0.5 * flight)


def test_bad_launch_and_jet_one_line_each(tmp_path, capsys):
    """A launch or jet key out of range, a zero direction, a nozzle inside the ground: exit 2,
    one line naming the key."""
    cases = [
        ("launch = { speed = -1.0 }", "", "emitter[0].launch.speed"),
        ("launch = { speed = 5.0, cone = 200.0 }", "", "emitter[0].launch.cone"),
        ("launch = { speed = 5.0, direction = [0, 0, 0] }", "", "emitter[0].launch.direction"),
        ("launch = { spin = [5.0, 1.0] }", "", "emitter[0].launch.spin"),
        ("", JET.replace("speed = 30.0", "speed = 0.0"), "jet[0].speed"),
        ("", JET.replace("direction = [0.0, 0.0, 1.0]", "direction = [0.0, 0.0, 0.0]"), "jet[0].direction"),
        ("", JET.replace("origin = [0.0, 0.0, 1.0]", "origin = [0.0, 0.0, -0.5]"), "jet[0].origin"),
        ("", JET.replace("duration = 0.4", "duration = -0.4"), "jet[0].duration"),
    ]
    for extra, tail, key in cases:
        p = scene(tmp_path, "bad", COIN, count=1, z=1.0, extra=extra, tail=tail)
        capsys.readouterr()
        assert main(["run", str(p), "-o", str(tmp_path / "bad.usdc"), "--no-progress"]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and f": {key}:" in err[0], (key, err)
        assert not (tmp_path / "bad.usdc").exists()


def test_launch_and_jet_paths_do_not_depend_on_count_scale(tmp_path):
    """Thrown bodies in a jet and a wind keep their paths when the emitter has twice the bodies."""
    extra = 'launch = { speed = [10.0, 20.0], direction = [0.2, 0, 1], cone = 10.0, spin = [0.0, 30.0] }'
    wind = JET + '\n[wind]\nspeed = 2.0\nreference_height = 2.0\ncells = 32\ncell_size = 1.0\n'
    p = scene(tmp_path, "det", TISSUE, count=20, z=1.0, duration=0.5, extra=extra, tail=wind)
    one = simulate(p, tmp_path)
    two = simulate(p, tmp_path, "--count-scale", "2")
    assert two["p"].shape[1] == 40
    np.testing.assert_allclose(two["p"][:, :20], one["p"], atol=1e-5)
    a, b = two["q"][:, :20], one["q"]  # written as half-precision quaternions: compared as unit ones
    a, b = a / np.linalg.norm(a, axis=-1, keepdims=True), b / np.linalg.norm(b, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.abs(np.sum(a * b, axis=-1)), 1.0, atol=1e-5)


def test_moving_source_gives_its_velocity(tmp_path):
    """Leaves shaken off an instancer moving at 2 m/s (an animated transform) start at its
    velocity: their first 1/240 s moves them 2 m/s x dt downwind, less the drag's little."""
    from pxr import Gf, Vt

    stage = Usd.Stage.CreateNew(str(tmp_path / "moving.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(24)
    op = UsdGeom.Xform.Define(stage, "/Tree").AddTranslateOp()
    for f in (1, 48):
        op.Set(Gf.Vec3d(2.0 * (f - 1) / 24, 0, 0), f)
    inst = UsdGeom.PointInstancer.Define(stage, "/Tree/Leaves")
    proto = UsdGeom.Mesh.Define(stage, "/Tree/Leaves/Prototypes/Leaf")
    proto.CreatePointsAttr([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0)])
    proto.CreateFaceVertexCountsAttr([3])
    proto.CreateFaceVertexIndicesAttr([0, 1, 2])
    inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(0, float(i), 3.0) for i in range(10)]))
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * 10))
    stage.GetRootLayer().Save()
    region = 'region = { kind = "usd", asset = "moving.usda", prim = "/Tree/Leaves", time = 12 }'
    p = scene(tmp_path, "moving", LEAF.replace("[0.05, 0.08]", "0.07"), count=10, z=0, fps=240, duration=0.01)
    p.write_text(p.read_text().replace('region = { kind = "point", center = [0.0, 0.0, 0] }', region))
    d = simulate(p, tmp_path)
    v = (d["p"][1] - d["p"][0]) / d["t"][1]
    assert np.all(np.abs(v[:, 0] / 2.0 - 1.0) < 0.1) and np.all(np.abs(v[:, 1]) < 0.05)
