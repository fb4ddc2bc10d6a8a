"""Scene files (lightfall.scene.schema), the population (lightfall.scene.population) and the prototypes."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lightfall.errors import LightfallError
from lightfall.physics.phase import Regime
from lightfall.scene.population import sample_population
from lightfall.scene.prototypes import builtin_prototype, emitter_prototypes, plate_mesh, prototype_for_body
from lightfall.scene.schema import ID_STRIDE, MAX_COUNT, Scene, SceneError, load_scene, parse_scene, scaled
from lightfall.streams import GOLDEN, _mix_int, hash_u64, stream_key, uniform

SCENES = sorted((Path(__file__).resolve().parent.parent / "scenes").glob("*.toml"))

GOOD = """
fluid = "air"

[scene]
name = "t"
fps = 24
frames = 10

[[emitter]]
name = "a"
shape = "leaf"
length = 0.07
width = 0.04
thickness = 0.0003
density = 600
count = 5
region = { kind = "point", center = [0, 0, 2] }

[[emitter]]
name = "b"
shape = "disk"
diameter = 0.02
thickness = 0.0003
density = 600
count = 3
region = { kind = "box", center = [0, 0, 2], size = [1, 1, 1] }
"""


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def problems(tmp_path: Path, text: str, overrides=None) -> list[str]:
    p = write(tmp_path, text)
    with pytest.raises(SceneError) as info:
        load_scene(p, overrides)
    assert isinstance(info.value, LightfallError)
    assert str(info.value) == "\n".join(info.value.problems)
    return info.value.problems


# ----------------------------------------------------------------------------------------------
# bundled scenes


def test_all_bundled_scenes_exist():
    names = {p.stem for p in SCENES}
    assert {"coin_in_water", "paper_in_air", "leaf_in_air", "leaf_in_wind_3ms", "leaf_in_wind_5ms", "tree",
            "confetti_burst", "autumn_forest"} <= names


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_bundled_scene_parses(path):
    text = path.read_text()
    assert text.lstrip().startswith("#"), "each bundled scene starts with a comment saying what it shows"
    s = load_scene(path)
    assert s.name == path.stem
    assert s.frames >= 2 and s.total_count >= 1
    assert s.output.path.name == f"{path.stem}.usdc"
    small = scaled(s, min(1.0, 200 / s.total_count))
    pop = sample_population(small)
    assert pop.count == small.total_count
    for e in s.emitters:
        assert e.region.lowest > s.ground_height


def test_bundled_scene_contents():
    coin = load_scene(SCENES[[p.stem for p in SCENES].index("coin_in_water")])
    (e,) = coin.emitters
    assert coin.fluid.name == "water" and e.shape == "disk" and e.diameter.lo == 0.02
    assert e.thickness.lo == 0.0015 and e.density.lo == 2700 and e.region.center[2] == 0.5
    assert e.re is None and e.i_star is None
    paper = load_scene(SCENES[[p.stem for p in SCENES].index("paper_in_air")])
    assert paper.emitters[0].i_star == 2.2e-3 and paper.emitters[0].re == 6.8e3
    assert "tumble" in SCENES[[p.stem for p in SCENES].index("paper_in_air")].read_text()
    leaf = load_scene(SCENES[[p.stem for p in SCENES].index("leaf_in_air")])
    assert leaf.emitters[0].i_star == 6.3e-3 and leaf.emitters[0].re == 1.2e4 and leaf.wind is None
    for name, speed in (("leaf_in_wind_3ms", 3.0), ("leaf_in_wind_5ms", 5.0)):
        w = load_scene(SCENES[[p.stem for p in SCENES].index(name)]).wind
        assert w.speed == speed and w.direction == 180
    tree = load_scene(SCENES[[p.stem for p in SCENES].index("tree")])
    assert tree.total_count == 2000 and tree.emitters[0].region.kind == "ellipsoid"
    assert tree.emitters[0].release.kind == "interval" and tree.emitters[0].release.end == 10.0
    confetti = load_scene(SCENES[[p.stem for p in SCENES].index("confetti_burst")])
    assert confetti.total_count == 100_000 and {e.shape for e in confetti.emitters} >= {"rectangle", "disk"}
    forest = load_scene(SCENES[[p.stem for p in SCENES].index("autumn_forest")])
    assert forest.total_count == 1_000_000 and len(forest.emitters) >= 3 and forest.wind.speed > 5


# ----------------------------------------------------------------------------------------------
# the schema


def test_good_scene_values(tmp_path):
    s = load_scene(write(tmp_path, GOOD))
    assert (s.name, s.fps, s.frames, s.substeps, s.seed, s.up_axis, s.meters_per_unit, s.ground_height) == (
        "t", 24.0, 10, 1, 0, "Y", 1.0, 0.0)
    assert s.emitter_offsets == (0, 5, 8) and s.total_count == 8
    a, b = s.emitters
    assert a.shape == "leaf" and a.length.lo == a.length.hi == 0.07 and a.chord.lo == 0.04
    assert b.region.half_extents == (0.5, 0.5, 0.5) and b.release.kind == "at" and b.release.start == 0.0
    assert s.wind is None and s.output.format == "usdc" and s.output.path == Path("t.usdc")
    assert abs(a.body.chord - 0.04) < 1e-12 and a.prototype.kind == "builtin"


def test_duration_gives_frames(tmp_path):
    s = load_scene(write(tmp_path, GOOD.replace("frames = 10", "duration = 2.0")))
    assert s.frames == 49 and s.duration == 2.0 and s.end_frame == s.start_frame + 48


def test_full_schema(tmp_path):
    (tmp_path / "a.usda").write_text('#usda 1.0\n(defaultPrim = "L")\ndef Xform "L" {}\n')
    (tmp_path / "b.usda").write_text('#usda 1.0\n(defaultPrim = "L")\ndef Xform "L" {}\n')
    text = """
[scene]
name = "full"
fps = 30
frames = 5
start_frame = 101
substeps = 3
seed = 7
up_axis = "z"
meters_per_unit = 0.01
ground_height = -1.0

[fluid]
preset = "water"
viscosity = 1e-6

[[emitter]]
name = "leaves"
shape = "ellipse"
length = [0.06, 0.08]
width = [0.02, 0.03]
thickness = [0.0002, 0.0004]
mass = [2e-3, 3e-3]
count = 10
region = { kind = "ellipsoid", center = [1, 2, 3], radii = [1, 2, 0.5] }
release = { rate = 5, start = 1 }
prototype = { asset = ["a.usda", "b.usda"], prim = "/L", scale = 2 }
color = { palette = [[1, 0, 0], [0, 1, 0]], weights = [3, 1] }
re = 1e4
i_star = 3e-3
regime = "PS"
markov = { initial = [1, 0, 0, 0, 0, 0], matrix = [[1,0,0,0,0,0],[0,1,0,0,0,0],[0,0,1,0,0,0],[0,0,0,1,0,0],[0,0,0,0,1,0],[0,0,0,0,0,1]] }

[[emitter]]
shape = "disk"
diameter = 0.01
thickness = 0.001
density = 3000
region = { kind = "disc", center = [0, 0, 1], radius = 2 }
release = { start = 0, end = 4 }
color = { min = [0, 0, 0], max = [0.5, 1, 1] }

[wind]
speed = 4
reference_height = 5
direction = 90
z0 = 0.1
cells = [64, 32]
cell_size = 1.0
orientation_noise = 0.3
evolution_period = 20
time_slices = 16
oversample = 1
release_height = 3
origin = [-10, -5]
seed_offset = 3

[output]
format = "usda"
"""
    s = load_scene(write(tmp_path, text))
    assert (s.fps, s.frames, s.start_frame, s.end_frame, s.substeps, s.seed) == (30.0, 5, 101, 105, 3, 7)
    assert (s.up_axis, s.meters_per_unit, s.ground_height) == ("Z", 0.01, -1.0)
    assert s.fluid.density == 997.0 and s.fluid.kinematic_viscosity == 1e-6
    e, d = s.emitters
    assert e.mass.lo == 2e-3 and e.density is None and e.release.kind == "rate" and e.release.rate == 5.0
    assert e.prototype.kind == "asset" and len(e.prototype.assets) == 2 and e.prototype.scale == (2.0, 2.0, 2.0)
    assert e.prototype.assets[0] == (tmp_path / "a.usda").resolve() and e.prototype.prim == "/L"
    assert e.color.kind == "palette" and e.color.weights == (0.75, 0.25)
    assert (e.re, e.i_star, e.regime) == (1e4, 3e-3, Regime.PS)
    assert e.markov.initial == (1, 0, 0, 0, 0, 0) and len(e.markov.matrix) == 6
    assert d.name == "emitter_1" and d.count == 1 and d.region.half_extents == (2.0, 2.0, 0.0)
    assert d.release.kind == "interval" and d.color.kind == "range"
    w = s.wind
    assert (w.speed, w.reference_height, w.direction, w.z0, w.cells, w.cell_size, w.orientation_noise,
            w.evolution_period, w.time_slices, w.oversample, w.release_height, w.origin, w.seed_offset) == (
        4.0, 5.0, 90.0, 0.1, (64, 32), 1.0, 0.3, 20.0, 16, 1, 3.0, (-10.0, -5.0), 3)
    ws = w.settings(s.seed)
    assert ws.seed == 10 and ws.cells == (64, 32) and ws.release_height == 3.0 and not hasattr(ws, "seed_offset")
    assert s.output.format == "usda" and s.output.path == Path("full.usda")
    names = [p.name for p in emitter_prototypes(e)]
    assert names == ["a", "b"]


def test_mesh_emitter(tmp_path):
    # a closed 4 x 2 x 0.1 cm box
    v = [(x, y, z) for x in (-0.02, 0.02) for y in (-0.01, 0.01) for z in (-0.0005, 0.0005)]
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    obj = "\n".join([*(f"v {a} {b} {c}" for a, b, c in v), *(f"f {a} {b} {c} {d}" for a, b, c, d in faces)])
    (tmp_path / "card.obj").write_text(obj)
    text = GOOD.replace('shape = "leaf"\nlength = 0.07\nwidth = 0.04\nthickness = 0.0003',
                        'shape = "mesh"\nmesh = "card.obj"\nscale = [1, 2]')
    s = load_scene(write(tmp_path, text))
    e = s.emitters[0]
    assert e.shape == "mesh" and e.thickness is None and e.mesh_path == (tmp_path / "card.obj").resolve()
    assert abs(e.body.length - 0.06) < 1e-12 and abs(e.span.lo - 0.04) < 1e-12 and abs(e.chord.hi - 0.04) < 1e-12
    pop = sample_population(s)
    r = pop.rows(0)
    ratio = pop.length[r] / 0.04
    assert np.all((ratio >= 1) & (ratio <= 2))
    assert np.allclose(pop.chord[r], 0.02 * ratio) and np.allclose(pop.thickness[r], 0.001 * ratio)
    assert np.allclose(pop.volume[r], 0.04 * 0.02 * 0.001 * ratio**3)
    proto = emitter_prototypes(e)[0]
    assert not proto.double_sided and np.allclose(proto.extent, [[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])


def test_overrides(tmp_path):
    p = write(tmp_path, GOOD.replace("frames = 10", "duration = 3.0"))
    s = load_scene(p, {"scene.frames": 4, "scene.seed": 9, "output.format": "usda"})
    assert s.frames == 4 and s.seed == 9 and s.output.format == "usda" and s.output.path == Path("t.usda")
    s = load_scene(p, {"scene": {"up_axis": "Z"}, "output.path": "o/out.usdc"})
    assert s.up_axis == "Z" and s.output.path == Path("o/out.usdc")
    (msg,) = problems(tmp_path, GOOD, {"scene.frames": 0})
    assert msg == f"{tmp_path / 'x.toml'}: scene.frames: 0 must be in 1 .. 10000000 (given as an override)"


def test_scaled(tmp_path):
    s = load_scene(write(tmp_path, GOOD.replace('count = 3\n', 'count = 3\nrelease = { rate = 6 }\n')))
    t = scaled(s, 4)
    assert [e.count for e in t.emitters] == [20, 12] and t.emitters[1].release.rate == 24.0
    # the release keeps its span (3 bodies at 6 per second: 0.5 s), and body k its time
    assert t.emitters[1].release.span == s.emitters[1].release.span == 0.5
    assert np.array_equal(t.emitters[1].release.times(np.arange(12))[:3], s.emitters[1].release.times(np.arange(3)))
    assert [e.count for e in scaled(s, 1e-6).emitters] == [1, 1]
    for bad in (0, -1, math.inf, math.nan, "2"):
        with pytest.raises(LightfallError, match="count-scale"):
            scaled(s, bad)
    with pytest.raises(LightfallError, match="at most 50000000"):
        scaled(s, 2e7)


# ----------------------------------------------------------------------------------------------
# bad scenes: exact messages


def test_message_names_file_key_value(tmp_path):
    text = GOOD.replace("thickness = 0.0003\ndensity = 600\ncount = 3", "thickness = -0.0003\ndensity = 600\ncount = 3")
    assert problems(tmp_path, text) == [f"{tmp_path / 'x.toml'}: emitter[1].thickness: -0.0003 must be in 1e-06 .. 10 m"]


def test_misspelt_key_suggests(tmp_path):
    text = GOOD.replace("thickness = 0.0003\ndensity = 600\ncount = 5", "thicknes = 0.0003\ndensity = 600\ncount = 5")
    src = tmp_path / "x.toml"
    assert problems(tmp_path, text) == [
        f"{src}: emitter[0].thicknes: unknown key; did you mean 'thickness'?",
        f"{src}: emitter[0].thickness: missing; required for shape 'leaf'",
    ]
    (msg,) = problems(tmp_path, GOOD.replace("[scene]", "[scene]\ncolour_depth = 8"))
    assert msg.endswith("scene.colour_depth: unknown key; allowed: name, fps, frames, duration, start_frame, "
                        "substeps, seed, up_axis, meters_per_unit, ground_height, ground")
    (msg,) = problems(tmp_path, GOOD.replace("[[emitter]]\nname = \"a\"", "[[emitter]]\nname = \"a\"\ncolour = [1, 0, 0]"))
    assert msg.endswith("emitter[0].colour: unknown key; did you mean 'color'?")
    (msg,) = problems(tmp_path, GOOD.replace('kind = "box"', 'kind = "bx"'))
    assert msg.endswith("emitter[1].region.kind: 'bx' is not allowed (did you mean 'box'?); "
                        "allowed: point, box, disc, ellipsoid, usd")


def test_all_problems_at_once(tmp_path):
    text = GOOD.replace("fps = 24", "fps = -24").replace("count = 5", "count = 0").replace(
        "diameter = 0.02", "diameter = [0.03, 0.01]").replace('fluid = "air"', 'fluid = "air"\nwnd = 3')
    src = tmp_path / "x.toml"
    assert problems(tmp_path, text) == [
        f"{src}: wnd: unknown key; did you mean 'wind'?",
        f"{src}: scene.fps: -24 must be in 0.001 .. 10000",
        f"{src}: emitter[0].count: 0 must be in 1 .. 50000000",
        f"{src}: emitter[1].diameter: [0.03, 0.01] is not a range; [min, max] with min <= max is required",
    ]


def test_types_missing_nonfinite(tmp_path):
    src = tmp_path / "x.toml"
    text = (GOOD.replace("count = 5", 'count = "many"').replace("density = 600\ncount = 3", "density = nan\ncount = 3")
            .replace("frames = 10", "frames = 2.5").replace("[0, 0, 2] }\n\n", "[0, 0] }\n\n", 1))
    assert problems(tmp_path, text) == [
        f"{src}: scene.frames: 2.5 is not an integer; an integer in 1 .. 10000000 is required",
        f"{src}: emitter[0].count: 'many' is not an integer; an integer in 1 .. 50000000 is required",
        f"{src}: emitter[0].region.center: [0, 0] is not a list of 3 numbers; a list of 3 finite numbers is required",
        f"{src}: emitter[1].density: nan is not a finite number; a finite real number is required",
    ]
    (msg,) = problems(tmp_path, GOOD.replace("diameter = 0.02\n", ""))
    assert msg == f"{src}: emitter[1].diameter: missing; required for shape 'disk'"
    (msg,) = problems(tmp_path, GOOD.replace("frames = 10\n", ""))
    assert msg == f"{src}: scene.frames: missing; give scene.frames (an integer >= 1) or scene.duration (s)"
    (msg,) = problems(tmp_path, GOOD.replace("density = 600\ncount = 5", "count = 5"))
    assert msg == f"{src}: emitter[0].density: missing; give a density (kg/m^3) or a mass (kg)"
    (msg,) = problems(tmp_path, GOOD.replace("density = 600\ncount = 5", "density = 600\nmass = 1e-3\ncount = 5"))
    assert msg == f"{src}: emitter[0].density: both density and mass given; give one of them"
    (msg,) = problems(tmp_path, GOOD.replace("frames = 10", "frames = 10\nduration = 1.0"))
    assert msg == f"{src}: scene.frames: both scene.frames (10) and scene.duration (1) given; give one"


def test_no_emitters_and_bad_toml(tmp_path):
    src = tmp_path / "x.toml"
    assert problems(tmp_path, "[scene]\nframes = 3\n") == [
        f"{src}: emitter: none given; at least one [[emitter]] table is required"]
    assert problems(tmp_path, "[emitter]\nshape = 'disk'\n[scene]\nframes = 3\n") == [
        f"{src}: emitter: is a single table; write each emitter as [[emitter]] (double brackets)"]
    (msg,) = problems(tmp_path, "[scene]\nframes = 3\nfps = \n")
    assert msg.startswith(f"{src}: invalid TOML: ") and "line 3" in msg
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")


def test_top_level_key_after_a_header(tmp_path):
    text = GOOD.replace('fluid = "air"\n', "").replace("frames = 10", 'frames = 10\nfluid = "water"')
    (msg,) = problems(tmp_path, text)
    assert "scene.fluid: unknown key; 'fluid' is a top-level key" in msg and "before the first [table] header" in msg


def test_body_checks_through_make_body(tmp_path):
    src = tmp_path / "x.toml"
    (msg,) = problems(tmp_path, GOOD.replace("width = 0.04", "width = 0.09"))
    assert msg == (f"{src}: emitter[0].width: 0.09 must stay <= length (0.07) for every body: the width is the "
                   "chord, the short side; allowed: width max <= length min")
    (msg,) = problems(tmp_path, GOOD.replace("density = 600\ncount = 5", "density = 0.5\ncount = 5"))
    assert msg == (f"{src}: emitter[0].density: 0.5 kg/m^3 must be > the fluid's density 1.204 kg/m^3 (air); "
                   "a body lighter than the fluid does not fall")
    (msg,) = problems(tmp_path, GOOD.replace("density = 600\ncount = 5", "mass = 1e-7\ncount = 5"))
    assert msg == (f"{src}: emitter[0].mass: 1e-07 kg in the largest body (6.028e-07 m^3) is a density of 0.1659 "
                   "kg/m^3; it must be > the fluid's density 1.204 kg/m^3 (air), or the body does not fall")
    (msg,) = problems(tmp_path, GOOD.replace("count = 5", f"count = {MAX_COUNT + 1}"))
    assert msg == f"{src}: emitter[0].count: 50000001 must be in 1 .. 50000000 (the most bodies lightfall accepts per emitter)"
    (msg,) = problems(tmp_path, GOOD.replace("shape = \"leaf\"", "shape = \"leaff\""))
    assert msg.endswith("emitter[0].shape: 'leaff' is not allowed (did you mean 'leaf'?); "
                        "allowed: disk, ellipse, rectangle, leaf, mesh")
    (msg,) = problems(tmp_path, GOOD.replace("diameter = 0.02", "diameter = 0.02\nlength = 0.02"))
    assert msg == f"{src}: emitter[1].length: not used by shape 'disk'; it takes diameter, thickness"


def test_region_release_color_prototype_problems(tmp_path):
    src = tmp_path / "x.toml"
    text = GOOD.replace('{ kind = "point", center = [0, 0, 2] }',
                        '{ kind = "point", center = [0, 0, -1] }\nrelease = { start = 3, end = 1 }\n'
                        'color = { min = [0, 0, 2], max = [1, 1, 1] }\nprototype = { asset = "nope.usd" }\n'
                        'regime = "wobble"\nmarkov = { initial = [1, 0] }\nname = "9a"')
    text = text.replace('name = "a"\n', "")
    got = problems(tmp_path, text)
    assert got == [
        f"{src}: emitter[0].name: '9a' is not a USD prim name; letters, digits and underscores, not starting "
        "with a digit, are required",
        f"{src}: emitter[0].release.end: 1 must be >= release.start (3)",
        f"{src}: emitter[0].color.min: [0, 0, 2]: every element must be <= 1",
        f"{src}: emitter[0].regime: 'wobble' is not a regime; allowed: SD (L1), PT (L2), TC (L3), PF (L4), "
        "TH (L5), PS (L6)",
        f"{src}: emitter[0].markov.initial: [1, 0] is not a list of 6 numbers; a list of 6 finite numbers is required",
    ]
    # files are read once the scene's data is valid (resolve): a missing one is then reported
    (msg,) = problems(tmp_path, GOOD.replace('{ kind = "point", center = [0, 0, 2] }',
                                             '{ kind = "point", center = [0, 0, 2] }\nprototype = { asset = "nope.usd" }'))
    assert msg == (f"{src}: emitter[0].prototype.asset: {str(tmp_path / 'nope.usd')!r} is not a readable file; a USD "
                   "file is required")
    (msg,) = problems(tmp_path, GOOD.replace('name = "b"', 'name = "a"'))
    assert msg == f"{src}: emitter[1].name: 'a' is already the name of emitter[0]; emitter names must be unique"
    assert problems(tmp_path, GOOD.replace("size = [1, 1, 1]", "radius = 1")) == [
        f"{src}: emitter[1].region.radius: not used by region kind 'box'; give size",
        f"{src}: emitter[1].region.size: missing; a list of 3 numbers is required",
    ]


def test_fluid_wind_output_problems(tmp_path):
    src = tmp_path / "x.toml"
    (msg,) = problems(tmp_path, GOOD.replace('fluid = "air"', 'fluid = "honey"'))
    assert msg == (f"{src}: fluid: 'honey' is not a known fluid; allowed: air, water, or a table "
                   "{preset, density, viscosity}")
    (msg,) = problems(tmp_path, GOOD.replace('fluid = "air"', "[fluid]\ndensity = 1000\n"))
    assert msg.startswith(f"{src}: fluid.viscosity: missing")
    text = GOOD + "\n[wind]\nspeed = -1\nreference_height = 0.02\ncells = 2\n\n[output]\nformat = 'usdz'\n"
    assert problems(tmp_path, text) == [
        f"{src}: wind.speed: -1 must be in 0 .. 150",
        f"{src}: wind.reference_height: 0.02 must be > wind.z0 (0.03): the log law is 0 at z0",
        f"{src}: wind.cells: 2 must be in 4 .. 8192 nodes",
        f"{src}: output.format: 'usdz' is not allowed (did you mean 'usdc'?); allowed: usdc, usda",
    ]
    assert load_scene(write(tmp_path, GOOD + "\n[wind]\nenabled = false\nspeed = 3\n")).wind is None
    assert load_scene(write(tmp_path, 'wind = "off"\n' + GOOD)).wind is None
    (msg,) = problems(tmp_path, GOOD + "\n[output]\nformat = 'usdc'\npath = 'a.usda'\n")
    assert msg == f"{src}: output.path: 'a.usda' does not match output.format 'usdc'; use a .usdc or .usd file"
    assert problems(tmp_path, GOOD + "\n[output]\nwriters = 0\nframes_per_clip = 2.5\n") == [
        f"{src}: output.writers: 0 must be in 1 .. 64",
        f"{src}: output.frames_per_clip: 2.5 is not an integer; an integer in 1 .. 10000 is required",
    ]
    out = load_scene(write(tmp_path, GOOD + "\n[output]\nwriters = 6\nframes_per_clip = 3\n")).output
    assert (out.writers, out.frames_per_clip) == (6, 3)
    assert load_scene(write(tmp_path, GOOD)).output.writers == 1


def test_parse_scene_directly():
    import tomllib

    s = parse_scene(tomllib.loads(GOOD), "inline.toml")
    assert s.source == "inline.toml" and s.total_count == 8
    with pytest.raises(SceneError) as info:
        parse_scene({"scene": 3}, "inline.toml")
    assert info.value.problems[0] == "inline.toml: scene: 3 is not a table; a table {...} of keys is required"


# ----------------------------------------------------------------------------------------------
# population


def _reference_hash(seed: int, body: int, stream: int) -> int:
    """The documented splitmix64 construction, in plain Python integers."""
    mask = (1 << 64) - 1

    def mix(z):
        z &= mask
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        return z ^ (z >> 31)

    key = mix(mix(seed + GOLDEN) + (stream + 1) * GOLDEN)
    return mix(key + (body + 1) * GOLDEN)


def test_hash_is_splitmix64():
    assert _mix_int(GOLDEN) == 0xE220A8397B1DCDAF  # splitmix64's first output from state 0
    ids = np.array([0, 1, 2, 12345, 2**40 + 7])
    for seed, stream in ((0, 0), (123, 5), (2**63 + 11, 63)):
        got = hash_u64(seed, ids, stream)
        assert [int(h) for h in got] == [_reference_hash(seed, int(i), stream) for i in ids]
    assert stream_key(1, 2) != stream_key(2, 1)
    u = uniform(5, np.arange(200_000), 3)
    assert u.min() >= 0 and u.max() < 1 and abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002
    assert abs(np.corrcoef(u, uniform(5, np.arange(200_000), 4))[0, 1]) < 0.01


MIXED = """
[scene]
frames = 2
seed = 11

[[emitter]]
shape = "rectangle"
length = [0.02, 0.03]
width = [0.01, 0.015]
thickness = [1e-4, 2e-4]
density = [500, 900]
count = 400
region = { kind = "ellipsoid", center = [1, 2, 5], radii = [1, 2, 0.5] }
release = { start = 1, end = 3 }
color = { min = [0.1, 0.2, 0.3], max = [0.4, 0.5, 0.6] }

[[emitter]]
shape = "disk"
diameter = [0.005, 0.01]
thickness = 1e-4
mass = [1e-6, 2e-6]
count = COUNT
region = { kind = "disc", center = [0, 0, 3], radius = 2 }
release = { rate = 100, start = 0.5 }
color = { palette = [[1, 0, 0], [0, 1, 0], [0, 0, 1]], weights = [2, 1, 1] }

[[emitter]]
shape = "leaf"
length = 0.05
width = 0.03
thickness = 3e-4
density = 600
count = 50
region = { kind = "box", center = [0, 0, 4], size = [2, 4, 1] }
"""


def _fields(p, rows):
    return {k: getattr(p, k)[rows] for k in ("position", "release_time", "length", "chord", "thickness", "density",
                                             "color", "proto_index", "area", "volume", "emitter")}


def test_population_ranges(tmp_path):
    s = load_scene(write(tmp_path, MIXED.replace("COUNT", "3000")))
    p = sample_population(s)
    assert p.count == 3450 and p.offsets == (0, 400, 3400, 3450)
    assert np.array_equal(p.ids, np.concatenate([e * ID_STRIDE + np.arange(n) for e, n in enumerate((400, 3000, 50))]))
    assert p.position.dtype == np.float64 and p.color.dtype == np.float32 and p.emitter.dtype == np.int32
    assert p.proto_index.dtype == np.int32 and p.scales.dtype == np.float32 and p.scales.shape == (3450, 3)
    r0, r1, r2 = p.rows(0), p.rows(1), p.rows(2)
    assert np.array_equal(r0, np.arange(400)) and len(r1) == 3000
    rel = (p.position[r0] - [1, 2, 5]) / [1, 2, 0.5]
    assert np.all(np.linalg.norm(rel, axis=1) <= 1) and np.linalg.norm(rel, axis=1).max() > 0.95
    assert np.all((p.release_time[r0] >= 1) & (p.release_time[r0] <= 3))
    assert np.all((p.length[r0] >= 0.02) & (p.length[r0] <= 0.03) & (p.chord[r0] >= 0.01) & (p.chord[r0] <= 0.015))
    assert np.all((p.density[r0] >= 500) & (p.density[r0] <= 900))
    assert np.allclose(p.area[r0], p.length[r0] * p.chord[r0]) and np.allclose(p.volume[r0], p.area[r0] * p.thickness[r0])
    assert np.all((p.color[r0] >= [0.1, 0.2, 0.3]) & (p.color[r0] <= np.float32([0.4, 0.5, 0.6]) + 1e-7))
    # disc at z = 3, rate release, mass given
    assert np.all(np.hypot(p.position[r1, 0], p.position[r1, 1]) <= 2) and np.all(p.position[r1, 2] == 3)
    # 100 a second over the 30 s span (3000 / 100) from 0.5 s: the golden-ratio sequence's gaps
    # are within a factor 2 of the mean 1 / rate (three-gap theorem: at most 3 sizes)
    t = np.sort(p.release_time[r1])
    assert t[0] == 0.5 and t[-1] < 30.5 and len(np.unique(t)) == 3000
    gaps = np.diff(np.r_[t, 30.5])
    assert gaps.max() < 2 / 100 and gaps.min() > 0.5 / 100 and len(np.unique(gaps.round(9))) <= 3
    assert np.array_equal(p.length[r1], p.chord[r1])
    assert np.allclose(p.area[r1], math.pi / 4 * p.length[r1] ** 2, rtol=1e-3)
    assert np.all((p.mass[r1] >= 1e-6 * (1 - 1e-12)) & (p.mass[r1] <= 2e-6 * (1 + 1e-12)))
    share = [np.mean(np.all(p.color[r1] == c, axis=1)) for c in ([1, 0, 0], [0, 1, 0], [0, 0, 1])]
    assert abs(share[0] - 0.5) < 0.04 and abs(share[1] - 0.25) < 0.04 and abs(sum(share) - 1) < 1e-12
    # box, constants
    assert np.all(np.abs(p.position[r2] - [0, 0, 4]) <= [1, 2, 0.5]) and np.all(p.release_time[r2] == 0)
    assert np.all(p.length[r2] == 0.05) and np.all(p.density[r2] == 600)


def test_population_is_a_function_of_seed_and_id(tmp_path):
    s1 = load_scene(write(tmp_path, MIXED.replace("COUNT", "3000")))
    s2 = load_scene(write(tmp_path, MIXED.replace("COUNT", "1000"), "y.toml"))
    p1, p2 = sample_population(s1), sample_population(s2)
    # a later emitter's count changed: the earlier emitter's bodies keep every value
    a, b = _fields(p1, p1.rows(0)), _fields(p2, p2.rows(0))
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # the changed emitter keeps the values of the ids both scenes have, and the emitter after it
    # keeps its ids and every value (an id is (emitter, index in emitter), not a running count)
    for common in (ID_STRIDE + np.arange(1000), 2 * ID_STRIDE + np.arange(50)):
        rows1, rows2 = np.searchsorted(p1.ids, common), np.searchsorted(p2.ids, common)
        assert np.array_equal(p1.ids[rows1], common) and np.array_equal(p2.ids[rows2], common)
        a, b = _fields(p1, rows1), _fields(p2, rows2)
        for k in a:
            # (emitter 1's rate release spreads the file's own count over count / rate s)
            assert np.array_equal(a[k], b[k]) or (k == "release_time" and common[0] == ID_STRIDE), k
    # a subset of ids, in any order, gives the same rows
    ids = np.array([2 * ID_STRIDE + 49, 0, ID_STRIDE + 1, ID_STRIDE + 1377, 2 * ID_STRIDE, 5])
    sub = sample_population(s1, ids=ids)
    assert np.array_equal(sub.ids, ids)
    a, b = _fields(sub, np.arange(len(ids))), _fields(p1, np.searchsorted(p1.ids, ids))
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # a different seed changes them; the same seed reproduces them
    s3 = load_scene(write(tmp_path, MIXED.replace("COUNT", "3000").replace("seed = 11", "seed = 12"), "z.toml"))
    assert not np.array_equal(sample_population(s3).position[:400], p1.position[:400])
    assert np.array_equal(sample_population(s1).position, p1.position)
    for bad in (400, ID_STRIDE + 3000, 3 * ID_STRIDE, -1):  # past an emitter's count, or no emitter
        with pytest.raises(ValueError):
            sample_population(s1, ids=[bad])


def test_population_prototypes_pick(tmp_path):
    for n in ("a", "b", "c"):
        (tmp_path / f"{n}.usda").write_text('#usda 1.0\n(defaultPrim = "L")\ndef Xform "L" {}\n')
    text = GOOD.replace('region = { kind = "point", center = [0, 0, 2] }',
                        'region = { kind = "point", center = [0, 0, 2] }\n'
                        'prototype = { asset = ["a.usda", "b.usda", "c.usda"] }').replace("count = 5", "count = 3000")
    s = load_scene(write(tmp_path, text))
    p = sample_population(s)
    counts = np.bincount(p.proto_index[p.rows(0)], minlength=3)
    assert len(counts) == 3 and counts.min() > 900
    assert np.all(p.proto_index[p.rows(1)] == 0)


# ----------------------------------------------------------------------------------------------
# prototypes


@pytest.mark.parametrize("shape", ["disk", "ellipse", "rectangle", "leaf"])
def test_builtin_prototypes(shape):
    m = builtin_prototype(shape)
    assert m.double_sided and m.points.dtype == np.float32 and m.face_vertex_indices.dtype == np.int32
    assert np.allclose(m.extent, [[-0.5, -0.5, 0], [0.5, 0.5, 0]], atol=1e-6)
    tri = m.points[m.face_vertex_indices.reshape(-1, 3)].astype(np.float64)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normal[:, 2] > 0) and np.allclose(normal[:, :2], 0)  # counter-clockwise seen from +z
    assert np.all(m.face_vertex_counts == 3) and np.allclose(m.normals, [0, 0, 1])
    assert m.st.min() >= 0 and m.st.max() <= 1
    area = 0.5 * normal[:, 2].sum()
    expected = {"disk": math.pi / 4, "ellipse": math.pi / 4, "rectangle": 1.0}.get(shape)
    if expected:
        assert abs(area - expected) < 0.01


def test_concave_outline_is_ear_clipped():
    # an L shape: not star-shaped about its centroid
    L = np.array([[0, 0], [3, 0], [3, 1], [1, 1], [1, 3], [0, 3]], dtype=float)
    m = plate_mesh("L", L)
    tri = m.points[m.face_vertex_indices.reshape(-1, 3)].astype(np.float64)
    z = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    assert len(tri) == 4 and np.all(z > 0) and abs(0.5 * z.sum() - 5.0) < 1e-9


def test_prototype_for_body_is_unit_size():
    from lightfall.physics.bodies import make_body

    b = make_body("leaf", length=0.08, width=0.05, thickness=3e-4, density=600)
    m = prototype_for_body(b)
    assert m.name == "leaf" and np.allclose(m.extent[:, :2], [[-0.5, -0.5], [0.5, 0.5]], atol=1e-6)


ODD_VALUES = ["x", -1, 0, 1e400, float("nan"), True, [], [1], [1, 2, 3, 4], ["a", "b"], {}, {"q": 1}, [[1, 2], [3]]]


def _paths(node, prefix=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield prefix + (k,)
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            if isinstance(v, dict):
                yield from _paths(v, prefix + (i,))


def test_no_traceback_for_any_odd_value():
    """Every key of a full scene replaced by values of every wrong type: a SceneError, or a scene."""
    import copy
    import tomllib

    doc = tomllib.loads(MIXED.replace("COUNT", "5") + "\n[wind]\nspeed = 2\n[output]\nformat = 'usda'\n")
    tried = 0
    for path in list(_paths(doc)):
        for value in ODD_VALUES:
            d = copy.deepcopy(doc)
            node = d
            for part in path[:-1]:
                node = node[part]
            node[path[-1]] = value
            try:
                parse_scene(d, "fuzz.toml")
            except SceneError as e:
                assert e.problems and all(p.startswith("fuzz.toml: ") for p in e.problems)
            tried += 1
    assert tried > 500


def test_one_schema_more_problems(tmp_path):
    """Problems the models catch, each one line naming the key, the value and what is allowed."""
    src = tmp_path / "x.toml"
    cases = {
        ('count = 3\n', 'count = "3"\n'): "emitter[1].count: '3' is not an integer; an integer in 1 .. 50000000 is required",
        ('size = [1, 1, 1]', 'size = [1, 1, 1], radii = [1, 1, 1]'):
            "emitter[1].region.radii: not used by region kind 'box'; give size",
        ('kind = "point", center = [0, 0, 2]', 'kind = "point", center = [0, 0, 2], radius = 1'):
            "emitter[0].region.radius: not used by region kind 'point'; a point takes only center, kind",
        ('kind = "box", center = [0, 0, 2], size = [1, 1, 1]', 'kind = "ellipsoid", center = [0, 0, 2], radius = 1, '
                                                                'radii = [1, 1, 1]'):
            "emitter[1].region.radii: both radius and radii given; give one",
        ('density = 600\ncount = 3', 'density = 600\ncount = 3\nmarkov = { matrix = [[1, 0]] }'):
            "emitter[1].markov.matrix: [[1, 0]] is not a 6 x 6 matrix (6 rows of 6 numbers, L1..L6)",
        ('density = 600\ncount = 3', 'density = 600\ncount = 3\ncolor = { palette = [[1, 0, 0]], weights = [1, 2] }'):
            "emitter[1].color.weights: [1, 2] is not a list of 1 numbers; a weight per palette colour is required",
        ('density = 600\ncount = 3', 'density = 600\ncount = 3\nprototype = "teapot"'):
            "emitter[1].prototype: 'teapot' is not allowed; allowed: \"builtin\", or a table {asset = \"file.usd\" | "
            "[files], prim, scale}",
        ('fluid = "air"', 'fluid = "air"\nwind = "on"'): "wind: 'on' is not allowed; allowed: \"off\" or a [wind] table",
        ('fps = 24', 'fps = true'): "scene.fps: true is not a number; a finite real number is required",
        ('fps = 24', 'up_axis = "x"'): "scene.up_axis: 'x' is not allowed; allowed: Y, Z",
        ('density = 600\ncount = 3', 'density = 600\ncount = 3\nprototype = { prim = "/L" }'):
            "emitter[1].prototype.asset: missing; a USD file (or a list of them) is required",
        ('fluid = "air"', 'fluid = "air"\n[output]\npath = "o.abc"\n'):
            "output.path: 'o.abc' does not end in .usdc, .usda or .usd",
    }
    for (old, new), message in cases.items():
        assert old in GOOD, old
        assert problems(tmp_path, GOOD.replace(old, new, 1)) == [f"{src}: {message}"], message


def test_wind_defaults_are_the_settings_defaults(tmp_path):
    from lightfall.shot.wind import WindParameters, WindSettings

    w = load_scene(write(tmp_path, GOOD + "\n[wind]\nspeed = 3\ncells = 64\n")).wind
    assert w.cells == (64, 64) and w.enabled and w.seed_offset == 0
    assert w.settings(5) == WindSettings(speed=3.0, cells=64, seed=5)
    for name, f in WindParameters.model_fields.items():
        assert getattr(w, name) == (3.0 if name == "speed" else (64, 64) if name == "cells" else f.default), name
    src = tmp_path / "x.toml"
    assert problems(tmp_path, GOOD + "\n[wind]\nsped = 3\n") == [
        f"{src}: wind.sped: unknown key; did you mean 'speed'?",
        f"{src}: wind.speed: missing; a number is required (m/s at wind.reference_height)"]
    assert problems(tmp_path, GOOD + "\n[wind]\nspeed = 3\nseed = 4\n") == [
        f"{src}: wind.seed: unknown key; did you mean 'speed'?"]


def test_every_number_of_the_schema_is_bounded_within_float32():
    """Every float field of the scene schema (scene, fluid, regions, release, emitter, prototype,
    colour, wind, output) has a lower and an upper bound within the float32 range, written in
    the schema itself: no number reaches the simulator or the USD output unbounded."""
    import typing

    import annotated_types
    from pydantic import BaseModel

    from lightfall.validation import FLOAT32_MAX, _constraints, _strip

    def bounds(info):
        found = {}
        for m in (*info.metadata, *_constraints(info.annotation)):
            for name in ("gt", "ge", "lt", "le"):
                if isinstance(m, getattr(annotated_types, name.capitalize())):
                    found[name] = getattr(m, name)
        return found

    seen, unbounded, models = set(), [], [Scene]
    while models:
        model = models.pop()
        if model in seen:
            continue
        seen.add(model)
        for name, info in model.model_fields.items():
            tp = _strip(info.annotation)
            for sub in tp if isinstance(tp, tuple) else (tp,):
                if isinstance(sub, type) and issubclass(sub, BaseModel):
                    models.append(sub)
                elif typing.get_origin(sub) is tuple:
                    models += [a for a in typing.get_args(sub) if isinstance(a, type) and issubclass(a, BaseModel)]
            if tp in (float, int) and name not in ("cells",):
                b = bounds(info)
                lo, hi = b.get("gt", b.get("ge")), b.get("lt", b.get("le"))
                if lo is None or hi is None or max(abs(lo), abs(hi)) > FLOAT32_MAX and tp is float:
                    unbounded.append(f"{model.__name__}.{name}")
    assert len(seen) >= 10 and unbounded == []


# ----------------------------------------------------------------------------------------------
# Configuration as pure data: validating a scene reads no file; resolve(scene) reads each asset once


ASSET_DOC = {
    "scene": {"frames": 3, "ground": {"asset": "ground.npz"}}, "fluid": "air",
    "collider": [{"asset": "rock.obj"}],
    "wind": {"volume": {"file": ["w0.npz", "w1.nvdb"]}},
    "emitter": [{"name": "m", "shape": "mesh", "mesh": "card.obj", "density": 500, "count": 2,
                 "region": {"kind": "usd", "asset": "tree.usda", "prim": "/T/M"},
                 "prototype": {"asset": "leaf.usda"}}],
}


def test_validation_reads_no_file_and_resolve_reads_each_asset(tmp_path, monkeypatch):
    import builtins
    import os

    from lightfall.scene.schema import resolve

    def no_disk(*a, **kw):
        raise AssertionError(f"validation touched the disk: {a[:1]}")

    with monkeypatch.context() as m:  # pure data: no open, stat or listing while validating
        for mod, name in ((builtins, "open"), (os, "open"), (os, "stat"), (os, "lstat"), (os, "scandir")):
            m.setattr(mod, name, no_disk)
        scene = parse_scene(ASSET_DOC, str(tmp_path / "s.toml"), read_assets=False)
    assert not scene.resolved
    with pytest.raises(LightfallError, match="its files are not read yet"):
        scene.emitters[0].body
    with pytest.raises(SceneError) as e:
        resolve(scene)
    keys = [line.split(": ")[1] for line in e.value.problems]
    assert keys == ["scene.ground.asset", "collider[0].asset", "emitter[0].mesh", "wind.volume.file"], keys


def test_resolve_keeps_each_asset_digest_and_every_input(tmp_path):
    from benchmarks.fuzz_run import TETRA, _usd
    from lightfall.output.farm import scene_hash

    (tmp_path / "card.obj").write_text(TETRA)
    (tmp_path / "mid.usda").write_text("#usda 1.0\n")
    _usd(tmp_path / "proto.usda", "prototype", sublayers=["mid.usda"])
    doc = {"scene": {"frames": 3}, "fluid": "air",
           "emitter": [{"name": "m", "shape": "mesh", "mesh": "card.obj", "density": 500, "count": 2,
                        "region": {"kind": "point", "center": [0, 0, 2]}, "prototype": {"asset": "proto.usda"}}]}
    scene = parse_scene(doc, str(tmp_path / "s.toml"))
    assert set(scene.input_files) == {(tmp_path / n).resolve() for n in ("card.obj", "proto.usda", "mid.usda")}
    first = scene_hash(scene)
    (tmp_path / "mid.usda").write_text("#usda 1.0\n(\n    doc = \"edited\"\n)\n")  # a file the composition opens
    assert scene_hash(parse_scene(doc, str(tmp_path / "s.toml"))) != first
    moved = tmp_path / "moved"
    moved.mkdir()
    for n in ("card.obj", "proto.usda"):
        (moved / n).write_bytes((tmp_path / n).read_bytes())
    (moved / "mid.usda").write_text("#usda 1.0\n")
    assert scene_hash(parse_scene(doc, str(moved / "s.toml"))) == first  # the same contents elsewhere
