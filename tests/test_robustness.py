"""Robustness: fuzzed scenes, extreme parameters, faults, determinism across processes."""

import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks.fuzz_run import toml_text
from lightfall.cli import main
from lightfall.errors import LightfallError
from lightfall.scene.population import sample_population
from lightfall.scene.schema import SceneError, parse_scene
from lightfall.shot.wind import height_scale
from lightfall.simulation.build import scene_simulator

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
    """The wind settings the run uses (lightfall.simulation.build.scene_wind's grid height and origin), or None."""
    from lightfall.simulation.build import scene_wind_settings

    return scene_wind_settings(scene)


def simulate_doc(doc, device, database):
    return simulate_scene(parse_scene(doc, "<fuzz>"), device, database)


def simulate_scene(scene, device, database, **how):
    """(scene, population, every frame's arrays) of a scene run in the simulator (``how``:
    scene_simulator's ``options`` and ``group_bodies``)."""
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database, **how)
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
    # < 0.75 x hypot(length, chord)), and up on the pile of the others where it lands on them
    # (at most all of them beneath it, each its thickness); the wind lifting it again throws it
    # at most 10 lengths up (lightfall.kernels.pile.wind_relift: the peak of its transient)
    rise = (scene.ground_height + 0.75 * np.hypot(pop.length, pop.chord) + pop.thickness.sum()
            + 10.0 * np.maximum(pop.length, pop.chord))
    below = last.position[:, 2] <= np.maximum(pop.position[:, 2], rise) + lift + 1e-6
    assert np.all(below | last.landed)
    assert np.all(last.position[last.released, 2] >= scene.ground_height - 1e-6)  # nothing falls through


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=valid_scenes())
def test_random_valid_scenes_run_the_gpus_way_alike(doc, device, database):
    """A random valid scene run the way a GPU runs it by default (its bodies grouped into slots by
    regime, release time and place; the splices committed ahead of the step in a launch of their
    own) gives the same frames bit for bit as the CPU's way, whose CI would otherwise never run
    the GPU's: the slots' order and the split choose how the step runs, never what it gives."""
    from lightfall.simulation.types import LaunchOptions

    scene = parse_scene(doc, "<fuzz>")
    _, _, cpu = simulate_scene(scene, device, database)
    _, _, gpu = simulate_scene(scene, device, database, options=LaunchOptions(split="ahead"), group_bodies=True)
    for a, b in zip(cpu, gpu, strict=True):
        for name in ("position", "orientation", "velocity", "angular_velocity", "released", "landed", "motion"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name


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
        # all landed on the ground plane, piled: the lowest with its lower face on it (its mid-plane
        # half its thickness up), none higher than the stack of them all
        z, t = frames[-1].position[:, 2], scene.emitters[0].thickness.lo
        assert frames[-1].landed.all() and abs(z.min() - 0.5 * t) < 1e-6 and z.max() <= len(z) * t
    if name == "30 m/s wind leaves the grid":
        assert np.ptp(frames[-1].position[:, 0]) > 0 and np.abs(frames[-1].position[:, :2]).max() > 8 * 0.5


def test_full_disk_leaves_no_file(tmp_path, monkeypatch, capsys):
    from lightfall.output import writer as usd_writer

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
    _, pop, frames = simulate_scene(scene, device, database)
    pos = np.stack([f.position for f in frames], axis=1)  # (N, F, 3)
    quat = np.stack([f.orientation for f in frames], axis=1)
    return {int(i): (pos[k], quat[k], pop.release_time[k]) for k, i in enumerate(pop.ids)}


def test_same_id_same_path_at_any_count_scale(device, database):
    """A body's id depends on (emitter, index in emitter) only, and its path on its id only: with
    wind (the grid placed by the scene), a rate release and several emitters, every body of the
    scene at count scale 0.5 follows, bit for bit, the path of the body with its id at scale 1
    (and at scale 2, where every emitter has more bodies before the next one's)."""
    from lightfall.scene.schema import ID_STRIDE, scaled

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


# ----------------------------------------------------------------------------------------------
# Hostile scenes through `lightfall run`: each is refused with one line naming the key, or runs
# to a finite output. The cases are the ones a farm meets: beyond float32, overflowing products,
# absurd physics, malformed files.


TINY = {"scene": {"fps": 24, "frames": 3, "seed": 1}, "fluid": "air",
        "emitter": [{"name": "e", "shape": "leaf", "length": 0.07, "width": 0.04, "thickness": 3e-4,
                     "density": 600, "count": 4, "region": {"kind": "box", "center": [0, 0, 3], "size": [1, 1, 1]}}]}
DISK = {"name": "e", "shape": "disk", "diameter": 0.02, "thickness": 1e-3, "density": 900, "count": 4,
        "region": {"kind": "point", "center": [0, 0, 2]}}
WIND = {"speed": 3.0, "cells": 16}


def tiny(**changes):
    """TINY with ``a__b__0__c`` keys set (a missing table is created); a value None removes the key."""
    import copy

    doc = copy.deepcopy(TINY)
    for path, v in changes.items():
        node = doc
        keys = path.split("__")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node.setdefault(k, {})
        if v is None:
            node.pop(keys[-1], None)
        else:
            node[keys[-1]] = v
    return doc


#: (case, scene document or raw TOML text, extra `lightfall run` arguments, the key the one-line
#: refusal names -- or None: the scene is legal and must run to a finite output).
HOSTILE = [
    ("wind speed beyond float32", tiny(wind={**WIND, "speed": 1e39}), [], "wind.speed"),
    ("wind origin near float32 max", tiny(wind={**WIND, "origin": [3e38, 0]}), [], "wind.origin"),
    ("wind cell size 1e300", tiny(wind={**WIND, "cell_size": 1e300}), [], "wind.cell_size"),
    ("wind direction 1e300 degrees", tiny(wind={**WIND, "direction": 1e300}), [], "wind.direction"),
    ("wind z0 1e300", tiny(wind={**WIND, "z0": 1e300}), [], "wind.z0"),
    ("wind evolution period 1e-300", tiny(wind={**WIND, "evolution_period": 1e-300}), [], "wind.evolution_period"),
    ("wind seed offset 2^64", tiny(wind={**WIND, "seed_offset": 2**64}), [], "wind.seed_offset"),
    ("centre beyond float32", tiny(emitter__0__region__center=[1e39, 0, 5]), [], "emitter[0].region.center"),
    ("centre 1e20 m", tiny(emitter__0__region__center=[1e20, 0, 5]), [], "emitter[0].region.center"),
    ("box size 1e30 m", tiny(emitter__0__region__size=[1e30, 1, 1]), [], "emitter[0].region.size"),
    ("sphere radius 1e300", tiny(emitter__0__region={"kind": "ellipsoid", "center": [0, 0, 3], "radius": 1e300}),
     [], "emitter[0].region.radius"),
    ("ground height 1e300", tiny(scene__ground_height=1e300), [], "scene.ground_height"),
    ("density 1e300", tiny(emitter__0__density=1e300), [], "emitter[0].density"),
    ("density 1e38", tiny(emitter__0__density=1e38), [], "emitter[0].density"),
    ("density range to 1e300", tiny(emitter__0__density=[600, 1e300]), [], "emitter[0].density"),
    ("thickness 1e-300", tiny(emitter__0__thickness=1e-300), [], "emitter[0].thickness"),
    ("thickness 1e19", tiny(emitter__0__thickness=1e19), [], "emitter[0].thickness"),
    ("length 1e300", tiny(emitter__0__length=1e300), [], "emitter[0].length"),
    ("mass 1e300", tiny(emitter__0__density=None, emitter__0__mass=1e300), [], "emitter[0].mass"),
    ("diameter 1e-300", tiny(emitter=[{**DISK, "diameter": 1e-300}]), [], "emitter[0].diameter"),
    ("fluid density 1e-300", tiny(fluid={"density": 1e-300, "viscosity": 1.5e-5}), [], "fluid.density"),
    ("fluid viscosity 1e300", tiny(fluid={"density": 1.2, "viscosity": 1e300}), [], "fluid.viscosity"),
    ("Re 1e300", tiny(emitter__0__re=1e300), [], "emitter[0].re"),
    ("I* 1e300", tiny(emitter__0__i_star=1e300), [], "emitter[0].i_star"),
    ("fps and duration 1e200", tiny(scene__frames=None, scene__fps=1e200, scene__duration=1e200), [], "scene.fps"),
    ("duration 1e9 s", tiny(scene__frames=None, scene__duration=1e9), [], "scene.duration"),
    ("fps 1e300", tiny(scene__fps=1e300), [], "scene.fps"),
    ("duration x fps beyond 1e7 frames", tiny(scene__frames=None, scene__fps=1000, scene__duration=1e5), [],
     "scene.duration"),
    ("frames x substeps beyond 1e8 steps", tiny(scene__frames=10_000_000, scene__substeps=100), [], "scene.substeps"),
    ("start frame 1e17", tiny(scene__start_frame=1e17), [], "scene.start_frame"),
    ("start frame 2^63", tiny(scene__start_frame=2**63), [], "scene.start_frame"),
    ("start frame -2^63", tiny(scene__start_frame=-2**63), [], "scene.start_frame"),
    ("meters per unit 1e-300", tiny(scene__meters_per_unit=1e-300), [], "scene.meters_per_unit"),
    ("meters per unit 1e300", tiny(scene__meters_per_unit=1e300), [], "scene.meters_per_unit"),
    ("seed 2^64 (would alias seed 0)", tiny(scene__seed=2**64), [], "scene.seed"),
    ("seed 2^63", tiny(scene__seed=2**63), [], "scene.seed"),
    ("float seed", tiny(scene__seed=3.0), [], "scene.seed"),
    ("release rate 1e-300", tiny(emitter__0__release={"rate": 1e-300}), [], "emitter[0].release.rate"),
    ("release at 1e300 s", tiny(emitter__0__release={"at": 1e300}), [], "emitter[0].release.at"),
    ("release rate too slow for the count", tiny(emitter__0__release={"rate": 1e-6}), [], "emitter[0].release.rate"),
    ("count 2^70", tiny(emitter__0__count=2**70), [], "emitter[0].count"),
    ("count 1e300 (a float of 301 digits)", tiny(emitter__0__count=1e300), [], "emitter[0].count"),
    ("start frame -1e300", tiny(scene__start_frame=-1e300), [], "scene.start_frame"),
    ("prototype scale 1e300", tiny(emitter__0__prototype={"asset": "proto.usda", "scale": 1e300}), [],
     "emitter[0].prototype.scale"),
    ("palette weight 1e300", tiny(emitter__0__color={"palette": [[1, 0, 0], [0, 1, 0]], "weights": [1e300, 1]}), [],
     "emitter[0].color.weights"),
    ("frames per clip 1e12", tiny(output={"writers": 2, "frames_per_clip": 10**12}), [], "output.frames_per_clip"),
    ("count scale 1.7e308 (count x scale overflows)", tiny(), ["--count-scale", "1.7e308"], "count-scale"),
    ("seed 2^64 given as --seed", tiny(), ["--seed", str(2**64)], "scene.seed"),
    ("frames 10^7 + 1 given as --frames", tiny(), ["--frames", "10000001"], "scene.frames"),
    ("33 emitters", tiny(emitter=[{**DISK, "name": f"e{i}"} for i in range(33)]), [], "emitter"),
    ("scene = 5 with --frames", 'scene = 5\n[[emitter]]\nshape = "disk"\ndiameter = 0.02\nthickness = 1e-3\ndensity = 900\n'
     'region = { kind = "point", center = [0, 0, 2] }\n', ["--frames", "3"], "scene"),
    ("3000-deep nesting", "x = " + "[" * 3000 + "]" * 3000 + "\n", [], "nested too deeply"),
    ("prototype asset a symlink loop", tiny(emitter__0__prototype={"asset": "loop.usda"}), [], "emitter[0].prototype"),
    ("OBJ with a 2-coordinate vertex", tiny(emitter=[{"name": "m", "shape": "mesh", "mesh": "bad.obj", "density": 500,
                                                      "region": {"kind": "point", "center": [0, 0, 2]}}]), [],
     "emitter[0].mesh"),
    ("OBJ 1e30 m across", tiny(emitter=[{"name": "m", "shape": "mesh", "mesh": "huge.obj", "density": 500,
                                         "region": {"kind": "point", "center": [0, 0, 2]}}]), [], "emitter[0].mesh"),
    # legal at the edges: must run, every written number finite
    ("centre 99 km away, 1 km up", tiny(emitter__0__region__center=[99_000, -99_000, 1000], scene__ground_height=990),
     [], None),
    ("micron-thin, 10 m long", tiny(emitter__0__thickness=1e-6, emitter__0__length=10.0, emitter__0__width=5.0), [], None),
    ("density 1e5, thickness 5 mm", tiny(emitter__0__density=1e5, emitter__0__thickness=5e-3), [], None),
    ("wind at 150 m/s, 1 km cells", tiny(wind={"speed": 150.0, "cells": 8, "cell_size": 1000.0}), [], None),
    ("seed 2^63 - 1, start frame -1e9", tiny(scene__seed=2**63 - 1, scene__start_frame=-1_000_000_000), [], None),
    ("mm units, Z up", tiny(scene__meters_per_unit=1e-3, scene__up_axis="Z"), [], None),
    ("fps 10000, 3 frames", tiny(scene__fps=10_000), [], None),
    ("Re 1e9, I* 1e-6", tiny(emitter__0__re=1e9, emitter__0__i_star=1e-6), [], None),
    ("a prototype asset whose root is a Mesh", tiny(emitter__0__prototype={"asset": "proto.usda", "scale": 0.5}), [],
     None),
]

HUGE_OBJ = "v -1e30 -1e30 -1 \nv 1e30 -1e30 -1\nv 0 1e30 -1\nv 0 0 1e30\nf 1 3 2\nf 1 2 4\nf 2 3 4\nf 3 1 4\n"


def hostile_folder(tmp_path):
    """The files the cases reference: a prototype asset, a symlink loop, two bad OBJs."""
    (tmp_path / "proto.usda").write_text('#usda 1.0\n(defaultPrim = "L")\ndef Mesh "L" {\n'
                                         '  point3f[] points = [(-0.5, -0.5, 0), (0.5, -0.5, 0), (0, 0.5, 0)]\n'
                                         '  int[] faceVertexCounts = [3]\n  int[] faceVertexIndices = [0, 1, 2]\n}\n')
    (tmp_path / "loop.usda").symlink_to(tmp_path / "loop2.usda")
    (tmp_path / "loop2.usda").symlink_to(tmp_path / "loop.usda")
    (tmp_path / "bad.obj").write_text("v 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\n")
    (tmp_path / "huge.obj").write_text(HUGE_OBJ)


@pytest.mark.parametrize("case, doc, args, key", HOSTILE, ids=[c[0] for c in HOSTILE])
def test_hostile_scene_is_refused_in_one_line_or_runs_finite(case, doc, args, key, tmp_path, monkeypatch, capsys):
    from pxr import Usd, UsdGeom

    hostile_folder(tmp_path)
    monkeypatch.chdir(tmp_path)
    scene = tmp_path / "s.toml"
    scene.write_text(doc if isinstance(doc, str) else toml_text(doc))
    out = tmp_path / "out.usdc"
    code = main(["run", str(scene), "-o", str(out), "--device", "cpu", "--no-progress", *args])
    err = capsys.readouterr().err
    if key is not None:
        lines = err.strip().splitlines()  # one line per problem (both fps and duration: two)
        assert code == 2 and 1 <= len(lines) <= 2 and lines[0].startswith("lightfall: error: "), (case, err)
        assert key in lines[0] and "Traceback" not in err and all(len(x) < 300 for x in lines), (case, lines)
        assert not out.exists()
    else:
        assert code == 0, (case, err)
        stage = Usd.Stage.Open(str(out))
        seed = stage.GetRootLayer().customLayerData["lightfall:seed"]
        assert isinstance(seed, int) and seed == parse_scene(tomllib.loads(scene.read_text()), "<s>").seed  # exactly
        inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/e"))
        for t in (stage.GetStartTimeCode(), stage.GetEndTimeCode()):
            for attr in (inst.GetPositionsAttr(), inst.GetOrientationsAttr(), inst.GetVelocitiesAttr()):
                a = np.asarray(attr.Get(t), dtype=np.float64)
                assert a.size and np.all(np.isfinite(a)), (case, attr.GetName(), t)
    # nothing else left behind: no temporary file or folder
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == [], case


# ----------------------------------------------------------------------------------------------
# Faults: signals, full disks, unwritable summaries, links, stale temporaries, where outputs go


def leaf_scene(tmp_path, frames=6):
    p = tmp_path / "leaf.toml"
    p.write_text(toml_text(tiny(scene__frames=frames)))
    return p


def leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("sig, code", [(signal.SIGHUP, 129), (signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_run_leaves_the_output_and_exits_128_plus_signal(sig, code, tmp_path, monkeypatch, capsys):
    from lightfall.output import writer as usd_writer

    original = usd_writer.InstancerWriter.write_frame

    def signalled(self, frame, *a, **kw):
        original(self, frame, *a, **kw)
        if self.frames_written == 3:
            os.kill(os.getpid(), sig)

    monkeypatch.setattr(usd_writer.InstancerWriter, "write_frame", signalled)
    out = tmp_path / "out.usdc"
    out.write_bytes(b"old")
    assert main(["run", str(leaf_scene(tmp_path)), "-o", str(out), "--device", "cpu", "--no-progress"]) == code
    assert "interrupted" in capsys.readouterr().err
    assert out.read_bytes() == b"old" and leftovers(tmp_path) == []


def test_a_second_sigint_during_clean_up_lets_it_finish(tmp_path, monkeypatch, capsys):
    from lightfall.output import writer as usd_writer

    write, abort = usd_writer.InstancerWriter.write_frame, usd_writer.InstancerWriter.abort
    seen = []

    def signalled(self, frame, *a, **kw):
        write(self, frame, *a, **kw)
        if self.frames_written == 2:
            os.kill(os.getpid(), signal.SIGINT)

    def impatient_abort(self):
        os.kill(os.getpid(), signal.SIGINT)  # the user presses ^C again while the writer cleans up
        seen.append(sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")))
        abort(self)

    monkeypatch.setattr(usd_writer.InstancerWriter, "write_frame", signalled)
    monkeypatch.setattr(usd_writer.InstancerWriter, "abort", impatient_abort)
    out = tmp_path / "out.usdc"
    assert main(["run", str(leaf_scene(tmp_path)), "-o", str(out), "--device", "cpu", "--no-progress",
                 "--writers", "2", "--frames-per-clip", "2"]) == 130
    assert seen and seen[0] != []  # the temporaries were there when the second signal came
    assert not out.exists() and leftovers(tmp_path) == [] and list(tmp_path.glob("*.clips.*")) == []


def test_a_signal_after_the_output_was_replaced_exits_0(tmp_path, monkeypatch, capsys):
    from lightfall.output import writer as usd_writer

    close = usd_writer.InstancerWriter.close

    def close_then_signal(self):
        path = close(self)
        os.kill(os.getpid(), signal.SIGTERM)  # lands right after the rename
        return path

    monkeypatch.setattr(usd_writer.InstancerWriter, "close", close_then_signal)
    out = tmp_path / "out.usda"
    assert main(["run", str(leaf_scene(tmp_path)), "-o", str(out), "--device", "cpu", "--no-progress"]) == 0
    assert out.read_text().startswith("#usda") and leftovers(tmp_path) == []


def _limited(limit_bytes):
    import resource

    return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))


@pytest.mark.slow
@pytest.mark.parametrize("writers", [1, 2])
def test_a_full_disk_gives_one_line_and_keeps_the_previous_output(writers, tmp_path):
    """A file-size limit (``ulimit -f``: the write fails as on a full disk) stops the run with one
    line (the first USD or OS error, no cascade, no traceback), the previous output intact and
    no temporary left."""
    out = tmp_path / "tree.usdc"
    out.write_bytes(b"keep me")
    r = subprocess.run([sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / "tree.toml"), "-o", str(out),
                        "--frames", "40", "--device", "cpu", "--no-progress", "--writers", str(writers)],
                       capture_output=True, text=True, timeout=300, preexec_fn=_limited(300 * 1024))
    err = [line for line in r.stderr.splitlines() if "CUDA" not in line]
    assert r.returncode == 2 and len(err) == 1, r.stderr[-2000:]
    assert err[0].startswith("lightfall: error: output: writing") and "File too large" in err[0]
    assert out.read_bytes() == b"keep me" and leftovers(tmp_path) == []


def test_unwritable_summary_json_is_refused_before_the_run(tmp_path, capsys):
    out = tmp_path / "out.usda"
    for bad, why in ((tmp_path / "no" / "such" / "s.json", "does not exist"), (tmp_path, "not a regular file")):
        code = main(["run", str(leaf_scene(tmp_path)), "-o", str(out), "--device", "cpu", "--no-progress",
                     "--summary-json", str(bad)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "--summary-json" in err[0] and why in err[0], err
        assert not out.exists()


def test_a_symlinked_output_is_written_through(tmp_path):
    target = tmp_path / "store" / "shot_v3.usda"
    target.parent.mkdir()
    target.write_text("old")
    link = tmp_path / "shot.usda"
    link.symlink_to(target)
    assert main(["run", str(leaf_scene(tmp_path)), "-o", str(link), "--device", "cpu", "--no-progress"]) == 0
    assert link.is_symlink() and target.read_text().startswith("#usda")
    loop = tmp_path / "loop.usda"
    loop.symlink_to(tmp_path / "loop2.usda")
    (tmp_path / "loop2.usda").symlink_to(loop)
    with pytest.raises(LightfallError, match="symbolic link loop"):
        main_raising(["run", str(leaf_scene(tmp_path)), "-o", str(loop), "--device", "cpu", "--no-progress"])


def main_raising(argv):
    """The run command itself (its LightfallError raised, not printed)."""
    from lightfall.cli import build_parser

    args = build_parser().parse_args(argv)
    return args.func(args)


def test_temporaries_of_killed_runs_are_removed_by_the_next_run(tmp_path):
    """SIGKILL leaves a temporary file and clip folder named by the dead process's id; the next
    run into the same output removes them, and keeps those of a live process and other files."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    live = str(os.getpid())
    stale = [tmp_path / f".out.usdc.{dead}-1a2b3c4d.tmp.usdc", tmp_path / f".out.clips.0f0f0f0f.{dead}.tmp"]
    kept = [tmp_path / f".out.usdc.{live}-99999999.tmp.usdc", tmp_path / f".other.usdc.{dead}-1a2b3c4d.tmp.usdc"]
    stale[0].write_bytes(b"x")
    stale[1].mkdir()
    (stale[1] / "out.0000.usdc").write_bytes(b"x")
    for k in kept:
        k.write_bytes(b"x")
    assert main(["run", str(leaf_scene(tmp_path)), "-o", str(tmp_path / "out.usdc"), "--device", "cpu",
                 "--no-progress"]) == 0
    assert not any(p.exists() for p in stale) and all(k.exists() for k in kept)


@pytest.mark.parametrize("where", ['name = "../../escaped"', 'path = "ABS/escaped.usdc"'])
def test_without_o_the_output_stays_in_the_working_directory_or_the_scene_folder(where, tmp_path, monkeypatch,
                                                                                capsys):
    outside = tmp_path / "outside"
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    outside.mkdir()
    monkeypatch.chdir(work)
    doc = tiny()
    if where.startswith("name"):
        doc["scene"]["name"] = "../../escaped"
    else:
        doc["output"] = {"path": str(outside / "escaped.usdc")}
    scene = work / "s.toml"
    scene.write_text(toml_text(doc))
    code = main(["run", str(scene), "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "outside the working directory" in err[0], err
    assert list(tmp_path.rglob("escaped*")) == []
    # the farm's commands default to the same output, with the same check
    for command in (["assemble", str(scene)], ["job", str(scene), "--job-dir", str(work / "job")]):
        code = main(command)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and "outside the working directory" in err[0], (command, err)
    assert list(tmp_path.rglob("escaped*")) == [] and not (work / "job").exists()
    # inside the scene's folder (run from elsewhere) it writes; with -o, anywhere
    (work / "renders").mkdir()
    scene.write_text(toml_text(tiny(output={"path": str(work / "renders" / "ok.usda")})))
    monkeypatch.chdir(outside)
    assert main(["run", str(scene), "--device", "cpu", "--no-progress"]) == 0 and (work / "renders" / "ok.usda").exists()
    assert main(["run", str(scene), "-o", str(tmp_path / "x.usda"), "--device", "cpu", "--no-progress"]) == 0


# ----------------------------------------------------------------------------------------------
# The trajectory database cache: a crafted or damaged file is rebuilt with a warning, never
# trusted, never crashes or hangs

CACHE_PARAMS = dict(flutter_u=(0.2, 0.3), flutter_ax=(0.1, 0.3, 0.5), flutter_ay=(0.0, 0.1), eq4_flutter_lift=(3.0, 7.0),
                    apw_flutter_i_star=(0.5,), eq4_tumble=((10.0, 630.0),), apw_tumble_i_star=(1.35,), t_window=40.0,
                    flutter_classes=3, tumble_classes=2)


def _rehashed(db, **changes):
    """The database with arrays changed and its content hash recomputed (as an attacker can)."""
    import dataclasses

    out = dataclasses.replace(db, **{k: v for k, v in changes.items() if k != "meta"})
    return dataclasses.replace(out, content_hash=out.compute_hash())


def _crafted(db):
    """name -> a function writing a bad cache file at a path."""
    import json
    import zipfile

    def saved(**changes):
        return lambda p: _rehashed(db, **changes).save(p)

    def meta(edit):
        def write(p):
            db.save(p)
            with zipfile.ZipFile(p) as z:
                members = {n: z.read(n) for n in z.namelist()}
            m = json.loads(np.load(p)["meta"].tobytes())
            raw = json.dumps(edit(m)).encode()
            buf = __import__("io").BytesIO()
            np.save(buf, np.frombuffer(raw, dtype=np.uint8))
            members["meta.npy"] = buf.getvalue()
            with zipfile.ZipFile(p, "w") as z:
                for n, b in members.items():
                    z.writestr(n, b)
        return write

    S, n = db.num_segments, db.samples_per_segment
    members = db.class_members.copy()
    members[0] = 2**30
    return {
        "class_members 2^30": saved(class_members=members),
        "NaN samples": saved(sample_theta=np.where(np.arange(S * n) == 7, np.float32(np.nan), db.sample_theta)),
        "huge samples": saved(sample_pos=db.sample_pos * np.float32(1e30)),
        "zero durations": saved(segment_duration=np.zeros(S, np.float32)),
        "samples scaled 1.2x (rehashed)": saved(sample_pos=db.sample_pos * np.float32(1.2),
                                                segment_feature=db.segment_feature * np.float32(1.2)),
        "mirror out of range": saved(segment_mirror=np.full(S, S + 5, np.int32)),
        "meta not a record": meta(lambda m: [1, 2]),
        "meta without samples_per_segment": meta(lambda m: {k: v for k, v in m.items() if k != "samples_per_segment"}),
        "meta with bad params": meta(lambda m: {**m, "build_params": {"flutter_u": "x"}}),
        "truncated": lambda p: (db.save(p), p.write_bytes(p.read_bytes()[:1000])),
        "a FIFO": lambda p: os.mkfifo(p),
        "a device": lambda p: p.symlink_to("/dev/zero"),
    }


def test_a_crafted_cache_is_rebuilt_with_a_warning(tmp_path, device, capsys):
    from lightfall.physics.database import DatabaseParams, build_database, cache_path, load_database

    params = DatabaseParams(**CACHE_PARAMS)
    good = build_database(params, device=device)
    path = cache_path(params, tmp_path)
    for name, write in _crafted(good).items():
        path.unlink(missing_ok=True)
        write(path)
        db = load_database(params, cache_dir=tmp_path, device=device)  # a FIFO would block here forever
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("lightfall: warning: trajectory database") and "rebuilding" in err[0], \
            (name, err)
        assert db.content_hash == good.content_hash, name
        assert path.is_file() and not path.is_symlink(), name  # replaced by the rebuilt file
    assert load_database(params, cache_dir=tmp_path, device=device).content_hash == good.content_hash
    assert capsys.readouterr().err == ""  # a good cache is read silently


# ----------------------------------------------------------------------------------------------
# The size check: frames, format, writers and the wind grid counted before anything runs


def test_runs_too_big_for_memory_or_disk_are_refused_before_they_start(tmp_path, monkeypatch, capsys):
    import shutil
    from collections import namedtuple

    from lightfall.output.run import HELD_BYTES_PER_BODY_FRAME, OUTPUT_BYTES_PER_BODY_FRAME, estimate_memory

    monkeypatch.setattr(os, "sysconf", lambda name: {"SC_AVPHYS_PAGES": 4 << 20, "SC_PAGE_SIZE": 4096}[name])  # 16 GiB
    Usage = namedtuple("Usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(2**40, 2**39, 100 * 2**30))  # 100 GiB free
    confetti = str(ROOT / "scenes" / "confetti_burst.toml")
    out = str(tmp_path / "c.usdc")

    def refused(*args):
        t = time.perf_counter()
        code = main(["run", *args, "--device", "cpu", "--no-progress"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and time.perf_counter() - t < 20, err
        return err[0]

    # 10^5 bodies x 10^7 frames: one writer holds ~62 B a body-frame until its final save
    line = refused(confetti, "-o", out, "--frames", "10000000")
    assert "100000 bodies x 10000000 frames need about 56" in line and "TiB of host memory" in line
    # parallel writers free their clips, but the output (~66 B a body-frame) does not fit the disk
    line = refused(confetti, "-o", out, "--frames", "10000000", "--writers", "2")
    assert line.startswith("lightfall: error: output: 100000 bodies x 10000000 frames make about 60.0") and \
        "100.00 GiB is free" in line
    # the wind grid: 2048^2 nodes x 64 slices x 4 (oversample 2) x 12 B = 12 GiB, twice on the host, and
    # one slice's spectrum while it is synthesised (64 B a fine node: 1 GiB)
    wind = tmp_path / "wind.toml"
    wind.write_text(toml_text(tiny(wind={"speed": 3.0, "cells": 2048, "time_slices": 64})))
    assert "wind: the grid's 12.00 GiB of slices need about 25.00 GiB of host memory" in refused(str(wind), "-o", out)
    assert not list(tmp_path.glob("*.usdc")) and leftovers(tmp_path) == []
    # text keeps more bytes a body-frame on disk than the crate; the same held in memory
    a, b = (estimate_memory(1000, frames=100, format=f) for f in ("usdc", "usda"))
    assert b["output_bytes"] > 3 * a["output_bytes"] and a["host_bytes"] == b["host_bytes"]
    assert a["host_bytes"] - estimate_memory(1000, frames=0)["host_bytes"] == HELD_BYTES_PER_BODY_FRAME * 1000 * 100
    assert OUTPUT_BYTES_PER_BODY_FRAME["usdc"] < OUTPUT_BYTES_PER_BODY_FRAME["usda"]


@pytest.mark.slow
def test_sigkill_litter_is_removed_by_the_next_run(tmp_path):
    """A run killed by SIGKILL (no clean-up possible) leaves its temporary file and clip folder;
    the next run into the same output removes them and writes its own."""
    out = tmp_path / "big.usdc"
    cmd = [sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / "confetti_burst.toml"), "-o", str(out),
           "--count-scale", "0.1", "--device", "cpu", "--no-progress", "--writers", "2"]
    proc = subprocess.Popen(cmd + ["--frames", "3000"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and len(leftovers(tmp_path)) < 2:
        time.sleep(0.2)
    proc.kill()
    proc.wait()
    litter = leftovers(tmp_path)
    assert len(litter) == 2 and any(f".{proc.pid}" in name for name in litter), litter
    time.sleep(1.0)  # its writer processes notice and stop
    r = subprocess.run(cmd + ["--frames", "4"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert leftovers(tmp_path) == [] and out.is_file()


@pytest.mark.slow
def test_generated_hostile_scenes_through_lightfall_run():
    """A short run of benchmarks/fuzz_run.py (its full run: >= 1000 scenes, docs/performance.md):
    legal scenes run finite, nonsense in the file or on the command line is refused in one line;
    no traceback, crash, hang, silent acceptance or stray file."""
    from benchmarks.fuzz_run import drive

    report = drive(40, seed=11, workers=2)
    f = report["figures"]
    assert f["scenes"] == 40 and f["legal"] > 5 and f["nonsense"] > 15
    assert report["failures"] == [], report["failures"][:3]


# ----------------------------------------------------------------------------------------------
# The user's assets (benchmarks/fuzz_run.py builds them): each fault refused in one line naming
# the key, before anything is allocated or written; legal variants run; inputs never changed

#: The key each asset kind's refusal names.
ASSET_KEY = {"ground": "scene.ground.asset", "volume": "wind.volume.file", "obj": "emitter[0].mesh",
             "usd_mesh": "emitter[0].region", "usd_points": "emitter[0].region",
             "usd_instancer": "emitter[0].region", "prototype": "emitter[0].prototype.asset"}
#: (asset kind, fault): the reproductions of issue 34 and their neighbours.
ASSET_FAULTS = [
    ("volume", "zero-frame time sequence"), ("volume", "1e30 m/s"), ("volume", "200 m/s"),
    ("volume", "velocity of strings"), ("volume", "voxel_size inf"), ("volume", "NaN origin"),
    ("volume", "1e300 float64"), ("volume", "lying header"), ("volume", "truncated"), ("volume", "99 m/s"),
    ("ground", "height of strings"), ("ground", "height structured dtype"), ("ground", "empty cell_size"),
    ("ground", "1-element origin"), ("ground", "empty"), ("ground", "lying header 74.5 GiB"),
    ("ground", "int16 heights"),
    ("obj", "face index out of range"), ("obj", "face index overflowing"), ("obj", "negative indices"),
    ("usd_mesh", "NaN mesh point"), ("usd_mesh", "inf mesh point"), ("usd_mesh", "zero-area mesh"),
    ("usd_points", "NaN point"), ("usd_instancer", "NaN instance position"),
    ("usd_instancer", "NaN instance orientation"), ("usd_instancer", "negative-scale instances"),
    ("usd_mesh", "a sublayer that is a FIFO"), ("usd_instancer", "a reference that is a FIFO"),
    ("prototype", "a payload that is a FIFO"), ("prototype", "a sublayer referencing a FIFO"),
    ("usd_points", "a sublayer that is a symlink loop"), ("usd_mesh", "a legal sublayer"),
    ("ground", "a symlink loop"), ("volume", "a FIFO"), ("obj", "a device (/dev/zero)"), ("prototype", "a folder"),
]


def _asset_case(kind, fault_name, folder):
    import random

    from benchmarks import fuzz_run as fz

    fz.base_asset(kind, folder, random.Random(3))
    (folder / "s.toml").write_text(toml_text(fz.asset_scene(kind, random.Random(4))))
    faults = {n: (f, True if n not in dict(fz.FILE_FAULTS) else False) for n, f, _ in fz._faults_of(kind)}
    faults.update({n: (f, False) for n, f in fz.FILE_FAULTS})
    legal = {n: ok for n, _, ok in fz._faults_of(kind)}.get(fault_name, False)
    faults[fault_name][0](folder, fz.ASSET_FILE[kind])
    return legal


def _inputs(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file() and not p.is_symlink()}


@pytest.fixture
def no_hang():
    """Fail (instead of waiting for ever) if a command blocks on a FIFO."""
    def alarm(signum, frame):
        raise TimeoutError("blocked: a FIFO was opened")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


@pytest.mark.parametrize("kind, fault", ASSET_FAULTS, ids=[f"{k}: {f}" for k, f in ASSET_FAULTS])
def test_a_faulty_asset_is_refused_in_one_line_or_a_legal_one_runs(kind, fault, tmp_path, capsys, no_hang):
    legal = _asset_case(kind, fault, tmp_path)
    before = _inputs(tmp_path)
    out = tmp_path / "out.usdc"
    code = main(["run", str(tmp_path / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress"])
    err = capsys.readouterr().err.strip()
    if legal:
        assert code == 0, err
    else:
        lines = err.splitlines()
        assert code == 2 and len(lines) == 1 and ASSET_KEY[kind] in lines[0], (fault, err)
        assert "Traceback" not in err and len(lines[0]) < 400 and not out.exists()
    after = _inputs(tmp_path)
    assert {k: after.get(k) for k in before} == before and leftovers(tmp_path) == []


def test_zero_frame_wind_names_the_allowed_shapes(tmp_path, capsys, no_hang):
    _asset_case("volume", "zero-frame time sequence", tmp_path)
    assert main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "o.usdc"), "--device", "cpu"]) == 2
    assert "(nt >= 1, nx, ny, nz, 3)" in capsys.readouterr().err


def test_a_too_fast_wind_volume_says_what_is_allowed(tmp_path, capsys, no_hang):
    from lightfall.shot.assets import MAX_WIND_SPEED

    _asset_case("volume", "1e30 m/s", tmp_path)
    assert main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "o.usdc"), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "1e+30 m/s" in err and f"at most {MAX_WIND_SPEED:g} m/s is allowed" in err


@pytest.mark.parametrize("kind", ["usd_mesh", "usd_instancer", "prototype"])
def test_an_output_naming_an_input_is_refused_and_the_input_kept(kind, tmp_path, capsys):
    from benchmarks import fuzz_run as fz

    _asset_case(kind, "a legal sublayer", tmp_path)
    before = _inputs(tmp_path)
    for target in (fz.ASSET_FILE[kind], "mid.usda"):  # the asset, and a file its composition opens
        assert main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / target), "--device", "cpu"]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("lightfall: error: output: ") and "is an input of this command" in line
    assert _inputs(tmp_path) == before and leftovers(tmp_path) == []


def test_a_terrain_asset_cannot_be_the_output(tmp_path, capsys):
    from benchmarks.fuzz_run import _usd

    _usd(tmp_path / "terrain.usda", "usd_mesh")
    (tmp_path / "s.toml").write_text(toml_text(tiny(scene__ground={"asset": "terrain.usda", "prim": "/S/M"})))
    before = _inputs(tmp_path)
    assert main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "terrain.usda"), "--device", "cpu"]) == 2
    assert "is an input of this command" in capsys.readouterr().err
    assert _inputs(tmp_path) == before


def test_mirrored_instances_keep_their_pose(tmp_path):
    """A negative scale is a mirror, legal USD: each instance's rotation x scale is its
    transform as USD composes it."""
    from pxr import Usd, UsdGeom
    from scipy.spatial.transform import Rotation

    from lightfall.scene.schema import load_scene

    _asset_case("usd_instancer", "negative-scale instances", tmp_path)
    src = load_scene(tmp_path / "s.toml").emitters[0].region.source
    stage = Usd.Stage.Open(str(tmp_path / "src.usda"))
    xf = UsdGeom.PointInstancer(stage.GetPrimAtPath("/S/I")).ComputeInstanceTransformsAtTime(
        Usd.TimeCode.Default(), Usd.TimeCode.Default())
    linear = np.array([np.array(m) for m in xf])[:, :3, :3].transpose(0, 2, 1)  # column-vector linear parts
    ours = Rotation.from_quat(src.orientation).as_matrix() * src.scale[:, None, :]
    np.testing.assert_allclose(ours, linear, atol=1e-6)
    assert (src.scale < 0).any()


def test_an_asset_too_big_for_memory_is_refused_before_it_is_read(tmp_path, monkeypatch, capsys):
    """A 300^3 wind grid (a few hundred KiB compressed, 3 GiB once read) against 1 GiB free:
    refused from its header, nothing allocated; the assets' memory adds up across files."""
    import tracemalloc
    import zipfile

    from benchmarks.fuzz_run import _npy
    from lightfall.shot import assets

    with zipfile.ZipFile(tmp_path / "w.npz", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("velocity.npy", _npy(shape=(300, 300, 300, 3)) + bytes(300**3 * 3 * 8))
        z.writestr("voxel_size.npy", _npy(np.float64(1.0)))
    assert (tmp_path / "w.npz").stat().st_size < 2**20
    (tmp_path / "s.toml").write_text(toml_text(tiny(wind={"volume": {"file": "w.npz"}})))
    monkeypatch.setattr(assets, "available_host_bytes", lambda: 1 << 30)
    tracemalloc.start()
    code = main(["run", str(tmp_path / "s.toml"), "-o", str(tmp_path / "o.usdc"), "--device", "cpu"])
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "wind.volume.file" in line and "needs about" in line and "1.00 GiB is free" in line
    assert peak < 200 << 20  # the archive's bytes, never the 3 GiB grid
    with assets.memory_budget() as budget:  # two assets of 0.3 GiB each against 1 GiB: the second is refused
        assets.check_memory("a", "a.npz", 0.3 * 2**30, "a grid")
        with pytest.raises(LightfallError, match="with the 0.30 GiB of the scene's assets before it"):
            assets.check_memory("b", "b.npz", 0.3 * 2**30, "a grid")
    assert budget.used == 0.3 * 2**30


def test_flatten_refuses_what_is_not_usd_a_fifo_and_its_own_source(tmp_path, capsys, no_hang):
    from benchmarks.fuzz_run import _usd

    (tmp_path / "text.usda").write_text("hello\n")
    os.mkfifo(tmp_path / "fifo.usda")
    _usd(tmp_path / "top.usda", "usd_mesh", sublayers=["fifo.usda"])
    _usd(tmp_path / "ok.usda", "usd_mesh")
    for args, says in ((["text.usda", "x.usdc"], "cannot be opened as USD"),
                       (["top.usda", "x.usdc"], "fifo.usda' is a FIFO (named pipe), not a regular file"),
                       (["ok.usda", "ok.usda"], "is an input of this command"),
                       (["ok.usda", "nofolder/x.usdc"], "the folder"),
                       (["ok.usda", "text.usda/x.usdc"], "cannot be used (Not a directory)")):
        assert main(["flatten", *[str(tmp_path / a) for a in args]]) == 2
        (line,) = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("lightfall: error: ") and says in line, line
    assert leftovers(tmp_path) == [] and not (tmp_path / "x.usdc").exists()
    assert main(["flatten", str(tmp_path / "ok.usda"), str(tmp_path / "flat.usdc")]) == 0


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_stops_flatten_with_no_file_left(sig, code, tmp_path, monkeypatch, capsys):
    from pxr import Sdf

    from benchmarks.fuzz_run import _usd

    _usd(tmp_path / "ok.usda", "usd_mesh")
    original = Sdf.Layer.Export

    def export(self, path, *a, **kw):
        assert original(self, path, *a, **kw)
        os.kill(os.getpid(), sig)  # after the temporary file is written, before the rename
        return True

    monkeypatch.setattr(Sdf.Layer, "Export", export)
    assert main(["flatten", str(tmp_path / "ok.usda"), str(tmp_path / "flat.usdc")]) == code
    assert "interrupted" in capsys.readouterr().err
    assert not (tmp_path / "flat.usdc").exists() and leftovers(tmp_path) == []


def test_two_writers_of_one_file_never_share_a_temporary_name():
    from lightfall.shot.assets import unique_temp

    names = {unique_temp(Path("/x/out.leaves.detach.usda")) for _ in range(1000)}
    assert len(names) == 1000 and all(n.name.startswith(f".out.leaves.detach.usda.{os.getpid()}-") for n in names)


def test_a_failure_after_the_output_was_replaced_does_not_say_nothing_was_written(tmp_path, monkeypatch, capsys):
    """The detach layer is written after the output's rename: its failure (a USD error) must
    not claim the output was left untouched."""
    from pxr import Tf

    from lightfall.output import detach

    _asset_case("usd_instancer", "a legal sublayer", tmp_path)

    def fails(*a, **kw):
        Tf.RaiseRuntimeError("disk quota exceeded")

    monkeypatch.setattr(detach, "write_detach_layer", fails)
    out = tmp_path / "out.usdc"
    assert main(["run", str(tmp_path / "s.toml"), "-o", str(out), "--device", "cpu", "--no-progress"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "was written, but its detach layers were not" in line and "nothing was written" not in line
    assert out.is_file() and leftovers(tmp_path) == []


@pytest.mark.slow
def test_generated_asset_and_farm_faults_through_the_commands():
    """A short run of benchmarks/fuzz_run.py --family assets (its full run: >= 1000 cases,
    docs/performance.md): faulty assets refused in one line by run and flatten, legal ones run,
    farm jobs refuse stale or altered chunks; no traceback, crash, hang, silent acceptance,
    data loss or stray file."""
    from benchmarks.fuzz_run import drive

    report = drive(60, seed=12, workers=1, family="assets")
    f = report["figures"]
    assert f["scenes"] == 60 and f["legal"] > 5 and f["nonsense"] > 15 and f["farm_cases"] > 5
    assert report["failures"] == [], report["failures"][:3]
