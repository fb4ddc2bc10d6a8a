"""Robustness: fuzzed scenes, extreme parameters, faults, determinism across processes."""

import math
import tomllib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lightfall.cli import main
from lightfall.errors import LightfallError
from lightfall.population import sample_population
from lightfall.run import scene_simulator
from lightfall.scene import SceneError, parse_scene
from lightfall.wind import height_scale

ROOT = Path(__file__).resolve().parents[1]
CASES = {"valid": 0, "invalid": 0}

finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def valid_scenes(draw):
    fluid = draw(st.sampled_from(["air", "water"]))
    rho_f = 1.204 if fluid == "air" else 997.0
    emitters = []
    for i in range(draw(st.integers(1, 3))):
        shape = draw(st.sampled_from(["disk", "ellipse", "rectangle", "leaf"]))
        e = {"name": f"e{i}", "shape": shape, "count": draw(st.integers(1, 40)),
             "thickness": draw(st.floats(1e-5, 5e-3, **finite)),
             "density": draw(st.floats(rho_f * 1.05 + 1.0, 9000.0, **finite))}
        if shape == "disk":
            e["diameter"] = draw(st.floats(0.003, 0.3, **finite))
        else:
            length = draw(st.floats(0.005, 0.3, **finite))
            e["length"] = length
            e["width"] = draw(st.floats(0.002, 1.0, **finite)) * length * 0.999 + 1e-4 * 0
            e["width"] = min(e["width"], length)
        kind = draw(st.sampled_from(["point", "box", "disc", "ellipsoid"]))
        z = draw(st.floats(-0.5, 30.0, **finite))
        region = {"kind": kind, "center": [draw(st.floats(-50, 50, **finite)), draw(st.floats(-50, 50, **finite)), z]}
        if kind == "box":
            region["size"] = [draw(st.floats(0.0, 5.0, **finite)) for _ in range(3)]
        elif kind == "disc":
            region["radius"] = draw(st.floats(0.01, 5.0, **finite))
        elif kind == "ellipsoid":
            region["radii"] = [draw(st.floats(0.01, 3.0, **finite)) for _ in range(3)]
        e["region"] = region
        release = draw(st.sampled_from(["at", "interval", "none"]))
        if release == "at":
            e["release"] = {"at": draw(st.floats(0.0, 0.2, **finite))}
        elif release == "interval":
            e["release"] = {"start": 0.0, "end": draw(st.floats(0.0, 0.3, **finite))}
        override = draw(st.sampled_from([None, "regime", "numbers"]))
        if override == "regime":
            e["regime"] = draw(st.sampled_from(["SD", "PT", "TC", "PF", "TH", "PS"]))
        elif override == "numbers":
            e["re"] = 10 ** draw(st.floats(1.0, 6.0, **finite))
            e["i_star"] = 10 ** draw(st.floats(-4.0, 1.0, **finite))
        emitters.append(e)
    doc = {"scene": {"fps": draw(st.sampled_from([12, 24, 30, 60, 120])), "frames": draw(st.integers(1, 5)),
                     "substeps": draw(st.integers(1, 3)), "seed": draw(st.integers(0, 2**31 - 1))},
           "fluid": fluid, "emitter": emitters}
    if draw(st.booleans()):
        doc["wind"] = {"speed": draw(st.sampled_from([0.0, 1.0, 5.0, 30.0])), "cells": 16,
                       "direction": draw(st.floats(-360, 360, **finite)),
                       "reference_height": draw(st.floats(0.5, 20.0, **finite))}
    return doc


def sim_wind_settings(scene, pop):
    """The wind settings the run uses (lightfall.run.scene_wind's grid height and origin), or None."""
    from lightfall.run import scene_wind_settings

    return scene_wind_settings(scene)


def simulate_doc(doc, device, database):
    scene = parse_scene(doc, "<fuzz>")
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database)
    frames = [sim.frame_arrays()]
    for _ in range(scene.frames - 1):
        sim.step()
        frames.append(sim.frame_arrays())
    return scene, pop, frames


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=valid_scenes())
def test_random_valid_scenes_run_finite(doc, device, database):
    scene, pop, frames = simulate_doc(doc, device, database)
    CASES["valid"] += 1
    for f in frames:
        for a in (f.position, f.orientation, f.velocity, f.angular_velocity):
            assert np.all(np.isfinite(a))
        assert np.allclose(np.linalg.norm(f.orientation, axis=1), 1.0, atol=1e-4)
    last = frames[-1]
    # every body is at or below its release height or landed on the ground; in wind, a vertical
    # gust may lift a light body by at most its speed times the time: the field is scaled to
    # exactly sigma_w at the grid's height h0 (Eq. 16 scaled to the neutral surface layer), so
    # 5 sigma_w bounds its largest node (a Gaussian tail of 3e-7 a node), times Eq. 18's height
    # factor at the highest the body could reach
    t = scene.duration
    lift = np.zeros(len(pop.position))
    w = sim_wind_settings(scene, pop)
    if w is not None:
        reach = 5.0 * w.sigmas[2] * max(1.0, height_scale(w.height * 4.0, w.height, w.z0)) * t
        top = np.maximum(pop.position[:, 2] + reach, w.height)
        lift = 5.0 * w.sigmas[2] * np.maximum(1.0, height_scale(top, w.height, w.z0)) * t
    # a body whose outline starts below the ground is lifted onto it while it settles: by at most
    # its outline's reach from its centre (the box's half diagonal, the leaf's enclosing ellipse:
    # < 0.75 x hypot(length, chord))
    rise = scene.ground_height + 0.75 * np.hypot(pop.length, pop.chord)
    below = last.position[:, 2] <= np.maximum(pop.position[:, 2], rise) + lift + 1e-6
    assert np.all(below | last.landed)
    assert np.all(last.position[last.released, 2] >= scene.ground_height - 1e-6)  # nothing falls through


def mutate(doc, draw):
    """One random mistake in a valid scene document."""
    kind = draw(st.sampled_from(["type", "missing", "range", "nonfinite", "empty", "huge", "proto", "unknown"]))
    e = doc["emitter"][0]
    if kind == "type":
        key = draw(st.sampled_from(["thickness", "density", "count", "region"]))
        e[key] = draw(st.sampled_from(["x", [1, "a"], {"a": 1}, True]))
    elif kind == "missing":
        e.pop(draw(st.sampled_from(["thickness", "density", "region", "shape"])))
    elif kind == "range":
        key = draw(st.sampled_from(["thickness", "density", "count"]))
        e[key] = draw(st.sampled_from([0, -1, -1e-3]))
    elif kind == "nonfinite":
        e["thickness"] = draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    elif kind == "empty":
        doc["emitter"] = []
    elif kind == "huge":
        e["count"] = 10**12
    elif kind == "proto":
        e["prototype"] = draw(st.sampled_from(["teapot", {"asset": "missing.usd"}, 7]))
    else:
        e[draw(st.sampled_from(["colour", "thicknes", "dencity"]))] = 1
    return kind


@settings(max_examples=80, deadline=None)
@given(doc=valid_scenes(), data=st.data())
def test_random_invalid_scenes_give_the_validation_message(doc, data):
    kind = mutate(doc, data.draw)
    with pytest.raises(SceneError) as e:
        parse_scene(doc, "<fuzz>")
    CASES["invalid"] += 1
    msg = str(e.value)
    assert msg.startswith("<fuzz>: ")
    for line in msg.splitlines():
        assert line.startswith("<fuzz>: ") and len(line) < 400, (kind, line)


def test_report_fuzz_case_counts(capsys):
    with capsys.disabled():
        print(f"\nfuzzed scenes run: {CASES['valid']} valid, {CASES['invalid']} invalid")


BASE = {"scene": {"fps": 24, "frames": 30, "seed": 1}, "fluid": "air",
        "emitter": [{"name": "e", "shape": "leaf", "length": 0.07, "width": 0.04, "thickness": 3e-4,
                     "density": 600, "count": 16, "region": {"kind": "box", "center": [0, 0, 3], "size": [1, 1, 1]}}]}


def with_(**changes):
    import copy

    doc = copy.deepcopy(BASE)
    for path, value in changes.items():
        node = doc
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[k] if not k.isdigit() else node[int(k)]
        node[keys[-1]] = value
    return doc


@pytest.mark.parametrize("name, doc", [
    ("Re=10", with_(emitter__0__re=10.0, emitter__0__i_star=1e-2)),
    ("Re=1e6, I*=1e-4", with_(emitter__0__re=1e6, emitter__0__i_star=1e-4)),
    ("I*=10", with_(emitter__0__re=1e4, emitter__0__i_star=10.0)),
    ("below z0", with_(emitter__0__region={"kind": "point", "center": [0, 0, 0.02]}, wind={"speed": 5.0, "cells": 16})),
    ("zero wind", with_(wind={"speed": 0.0, "cells": 16})),
    ("30 m/s wind leaves the grid", with_(wind={"speed": 30.0, "cells": 8, "cell_size": 0.5})),
    ("released below ground", with_(emitter__0__region={"kind": "point", "center": [0, 0, -2.0]})),
    ("single body, one frame", with_(emitter__0__count=1, scene__frames=1)),
    ("tiny and fast", with_(emitter__0__length=0.002, emitter__0__width=0.001, emitter__0__density=8000,
                            emitter__0__thickness=5e-4, scene__fps=12)),
])
def test_extreme_but_legal_parameters_stay_finite(name, doc, device, database):
    scene, pop, frames = simulate_doc(doc, device, database)
    for f in frames:
        for a in (f.position, f.orientation, f.velocity, f.angular_velocity):
            assert np.all(np.isfinite(a)), name
    if name == "released below ground":
        assert frames[-1].landed.all() and np.all(frames[-1].position[:, 2] == 0.0)
    if name == "30 m/s wind leaves the grid":
        assert np.ptp(frames[-1].position[:, 0]) > 0 and np.abs(frames[-1].position[:, :2]).max() > 8 * 0.5


def test_full_disk_leaves_no_file(tmp_path, monkeypatch, capsys):
    from lightfall.usd import writer as usd_writer

    original = usd_writer.InstancerWriter.write_frame
    calls = {"n": 0}

    def failing(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise OSError(28, "No space left on device")
        return original(self, *a, **k)

    monkeypatch.setattr(usd_writer.InstancerWriter, "write_frame", failing)
    out = tmp_path / "tree.usdc"
    out.write_bytes(b"keep me")
    code = main(["run", str(ROOT / "scenes" / "tree.toml"), "-o", str(out), "--frames", "10", "--device", "cpu",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "No space left on device" in err and "nothing was written" in err
    assert out.read_bytes() == b"keep me"
    assert [p.name for p in tmp_path.iterdir()] == ["tree.usdc"]


def run_process(out, seed):
    return subprocess.run([sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / "tree.toml"), "-o", str(out),
                           "--frames", "12", "--seed", str(seed), "--device", "cpu", "--no-progress"],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_same_scene_and_seed_in_two_processes_are_byte_identical(tmp_path):
    a, b, c = tmp_path / "a.usdc", tmp_path / "b.usdc", tmp_path / "c.usdc"
    for out, seed in ((a, 5), (b, 5), (c, 6)):
        r = run_process(out, seed)
        assert r.returncode == 0, r.stderr
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


# ----------------------------------------------------------------------------------------------
# Stable body identity: one id, one path, at any --count-scale

IDENTITY_SCENE = """
[scene]
fps = 24
frames = 30
seed = 7
[[emitter]]
name = "maple"
shape = "leaf"
count = 40
length = [0.05, 0.08]
width = [0.03, 0.045]
thickness = 3e-4
density = 600
region = { kind = "ellipsoid", center = [0, 0, 6], radii = [2, 2, 1] }
release = { rate = 40, start = 0.0 }
[[emitter]]
name = "confetti"
shape = "rectangle"
count = 24
length = 0.02
width = 0.01
thickness = 1e-4
density = 900
region = { kind = "box", center = [3, 1, 4], size = [1, 1, 0.5] }
release = { start = 0.0, end = 0.5 }
[[emitter]]
name = "coins"
shape = "disk"
count = 12
diameter = 0.02
thickness = 1.5e-3
density = 8900
region = { kind = "disc", center = [-2, 0, 3], radius = 0.5 }
[wind]
speed = 3.0
cells = 16
"""


def _paths_by_id(scene, device, database):
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database)
    frames = [sim.frame_arrays()]
    for _ in range(scene.frames - 1):
        sim.step()
        frames.append(sim.frame_arrays())
    pos = np.stack([f.position for f in frames], axis=1)  # (N, F, 3)
    quat = np.stack([f.orientation for f in frames], axis=1)
    return {int(i): (pos[k], quat[k], pop.release_time[k]) for k, i in enumerate(pop.ids)}


def test_same_id_same_path_at_any_count_scale(device, database):
    """A body's id depends on (emitter, index in emitter) only, and its path on its id only: with
    wind (the grid placed by the scene), a rate release and several emitters, every body of the
    scene at count scale 0.5 follows, bit for bit, the path of the body with its id at scale 1
    (and at scale 2, where every emitter has more bodies before the next one's)."""
    from lightfall.scene import ID_STRIDE, scaled

    full = parse_scene(tomllib.loads(IDENTITY_SCENE), "<identity>")
    runs = {f: _paths_by_id(scaled(full, f) if f != 1 else full, device, database) for f in (0.5, 1, 2)}
    assert len(runs[0.5]) == 38 and len(runs[1]) == 76 and len(runs[2]) == 152
    for e, n in enumerate((20, 12, 6)):  # the half scene's bodies are each emitter's first ones
        assert {i for i in runs[0.5] if i // ID_STRIDE == e} == set(range(e * ID_STRIDE, e * ID_STRIDE + n))
    moved = 0
    for small, big in ((0.5, 1), (1, 2)):
        for i, (p, q, t) in runs[small].items():
            p2, q2, t2 = runs[big][i]
            assert t == t2 and np.array_equal(p, p2) and np.array_equal(q, q2), f"body {i} at scale {small} vs {big}"
            moved += np.linalg.norm(p[-1] - p[0]) > 0.05
    assert moved > 60  # the bodies did fall (and were compared in motion, not at rest)
    # the rate release still spreads each count over the same span: the half scene's 20 maple
    # leaves are released over the 1 s span as the 40 are (no time gap wider than 3 / 20 s)
    times = np.sort([t for i, (_, _, t) in runs[0.5].items() if i < ID_STRIDE])
    assert times[0] == 0.0 and times[-1] < 1.0 and np.diff(np.r_[times, 1.0]).max() < 3 / 20
