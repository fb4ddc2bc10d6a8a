"""Piles (docs/design.md §15): landed bodies rest on each other, moving colliders push them,
the wind lifts them again; measured from the written USD (lightfall.analysis.stats reads it back)."""

from __future__ import annotations

import subprocess
import sys
import tomllib

import numpy as np
import pytest
import warp as wp

from lightfall.analysis.reader import read_tracks
from lightfall.analysis.stats import emitter_metrics
from lightfall.output.run import run_scene
from lightfall.scene.schema import load_scene
from lightfall.simulation.simulator import Simulator

SCENE = """fluid = "air"
[scene]
name = "{name}"
fps = 24
duration = {duration}
substeps = 2
seed = 4
[[emitter]]
name = "leaf"
shape = "leaf"
length = [0.06, 0.09]
width = [0.035, 0.05]
thickness = 0.0003
density = 600
count = {count}
region = {region}
release = {{ start = 0.0, end = {end} }}
{extra}
"""
POINT = '{ kind = "disc", center = [0.0, 0.0, 0.6], radius = 0.03 }'
BED = '{ kind = "box", center = [0.0, 0.0, 0.12], size = [1.2, 1.0, 0.14] }'


def run(tmp_path, database, *, name="pile", count=120, duration=2.0, region=POINT, end=0.6, extra=""):
    path = tmp_path / f"{name}.toml"
    path.write_text(SCENE.format(name=name, count=count, duration=duration, region=region, end=end, extra=extra))
    out = tmp_path / f"{name}.usdc"
    run_scene(load_scene(path), out, progress=False, database=database)
    return out


def metrics(out):
    tracks, _ = read_tracks(out)
    _, rows = emitter_metrics(tracks[0])
    return tracks[0], {m.key: m.value for m in rows}


def test_drop_from_one_point_stacks_without_interpenetrating(tmp_path, database):
    """120 leaves dropped over a 3 cm disc: no landed pair interpenetrates, many lie one on the
    other, their heights spread over layers, every mid-plane at least half a thickness above
    the ground; the settled pile written as a static instancer of the landed bodies."""
    out = run(tmp_path, database, extra="[pile]\nwrite_rest = true\n")
    tr, m = metrics(out)
    assert m["pile_interpenetrating_pairs"] == 0
    assert m["pile_stacked_pairs"] >= 20
    assert m["pile_height_spread"] > 0.1  # mm: 0.3 mm leaves in layers (alone: 0)
    z = tr.position[-1, :, 2]
    assert z.min() >= 0.5 * 0.0003 - 2e-5
    from pxr import Usd, UsdGeom

    rest = Usd.Stage.Open(str(out.with_name("pile.pile.usda")))
    inst = UsdGeom.PointInstancer(rest.GetPrimAtPath("/Pile/leaf"))
    assert len(inst.GetPositionsAttr().Get()) >= 100
    assert rest.GetPrimAtPath("/Pile/leaf/Prototypes/leaf").IsA(UsdGeom.Mesh)
    # the prototypes keep the output's material (a target outside the referenced prototypes,
    # which a reference drops, referenced into the pile layer too)
    from pxr import UsdShade

    bound, _ = UsdShade.MaterialBindingAPI(rest.GetPrimAtPath("/Pile/leaf/Prototypes/leaf")).ComputeBoundMaterial()
    assert bound and bound.GetPrim().GetTypeName() == "Material" and bound.GetPath().HasPrefix("/Pile")
    source = Usd.Stage.Open(str(out))
    src_bound, _ = UsdShade.MaterialBindingAPI(source.GetPrimAtPath("/World/leaf/Prototypes/leaf")).ComputeBoundMaterial()
    assert src_bound and bound.GetPath().name == src_bound.GetPath().name


def test_pile_same_whatever_the_cpu_split(database, monkeypatch):
    """The pile's rest poses do not depend on how the bodies are split into CPU launches, nor
    on the split "ahead" over three ranges of bodies taken in turn (LaunchOptions.overlap, which
    a GPU runs on streams side by side)."""
    device = "cpu"
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation import build
    from lightfall.simulation.types import LaunchOptions

    text = SCENE.format(name="split", count=96, duration=1.5, region=POINT, end=0.4, extra="")
    scene = parse_scene(tomllib.loads(text), source="split.toml")
    finals, ranges = [], []
    for per_thread, options in ((10**9, LaunchOptions()), (16, LaunchOptions()),
                                (10**9, LaunchOptions(split="ahead", overlap=3))):
        monkeypatch.setattr(Simulator, "MIN_BODIES_PER_THREAD", per_thread)
        sim = build.scene_simulator(scene, device=device, database=database, options=options)
        ranges.append(len(sim._ranges))
        sim.run(36)
        finals.append(sim.frame_arrays().position)
    assert ranges[1] > 1 and ranges[2] == 3  # (a machine of one core splits nothing: this test needs two)
    assert (finals[0][:, 2] < 0.2).mean() > 0.5  # most of them rest in the pile
    assert np.array_equal(finals[0], finals[1]) and np.array_equal(finals[0], finals[2])


def box_asset(path, *, x0=-1.0, x1=1.0, speed=3.0, t0=1.0, fps=24.0):
    """A 0.4 m wide (y), 0.15 m high box translated along x at ``speed`` from t0 (time code 1 + t fps)."""
    from pxr import Gf, Usd, UsdGeom, Vt

    from tests.test_shot import box

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    v, t = box((-0.15, -0.2, -0.05), (0.15, 0.2, 0.15))
    m = UsdGeom.Mesh.Define(stage, "/Box")
    stage.SetDefaultPrim(m.GetPrim())
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(t)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray(t.reshape(-1).tolist()))
    op = m.AddTranslateOp()
    op.Set(Gf.Vec3d(x0, 0, 0), 1 + t0 * fps)
    op.Set(Gf.Vec3d(x1, 0, 0), 1 + (t0 + (x1 - x0) / speed) * fps)
    stage.GetRootLayer().Save()
    return lambda t: np.clip(x0 + (t - t0) * speed, x0, x1)


def test_moving_box_pushes_the_bed_aside(tmp_path, database):
    """A box swept at 3 m/s through a settled bed: no leaf centre inside it at any frame, the
    leaves in its path moved, those well beside it left where they lay."""
    box_x = box_asset(tmp_path / "box.usda")
    out = run(tmp_path, database, name="sweep", count=150, duration=1.8, region=BED, end=0.1,
              extra='[[collider]]\nasset = "box.usda"\n')
    tr, _ = metrics(out)
    p = tr.position
    for k, t in enumerate(tr.times):
        depth = np.minimum.reduce([0.15 - np.abs(p[k, :, 0] - box_x(t)), 0.2 - np.abs(p[k, :, 1]), 0.15 - p[k, :, 2]])
        assert depth.max() < 0.01, (t, depth.max())
    before = p[int(0.95 * 24)]
    moved = np.linalg.norm(p[-1] - before, axis=1)
    path = (np.abs(before[:, 1]) < 0.2) & (np.abs(before[:, 0]) < 0.5)
    beside = (np.abs(before[:, 1]) > 0.4) & (np.abs(before[:, 0]) < 0.5)
    assert path.sum() >= 10 and beside.sum() >= 5
    assert np.mean(moved[path] > 0.1) >= 0.3
    assert np.median(moved[beside]) < 0.01


def test_queued_step_with_a_pile_and_a_moving_box_gives_the_one_launch_pile(tmp_path, database, device, monkeypatch):
    """The queued split step (the GPU's default) in a shot with a pile and a moving box: the
    same bodies as one launch, frame by frame (bit for bit on the CPU; on a GPU within float32
    rounding): a flying body near the moving box, the pile's resting ones and the settles all
    take the queue."""
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation import types
    from lightfall.simulation.build import scene_simulator

    box_asset(tmp_path / "box.usda", t0=0.5)
    text = SCENE.format(name="queued", count=80, duration=1.5, region=BED, end=0.1,
                        extra=f'[[collider]]\nasset = "{tmp_path / "box.usda"}"\n')
    scene = parse_scene(tomllib.loads(text), source=str(tmp_path / "queued.toml"))
    runs = []
    for split in ("none", "queue", "splice", "ahead"):
        monkeypatch.setitem(types.DEFAULT_SHOT_SPLITS, wp.get_device(device).is_cuda, split)  # (a collider: a shot)
        sim = scene_simulator(scene, device=device, database=database)
        assert (len(sim._advance) > 1) == (split != "none")
        frames = []
        for _ in range(36):
            sim.step()
            frames.append(sim.frame_arrays())
        runs.append(frames)
    assert runs[0][-1].landed.sum() >= 30  # a pile, the box through it
    exact = wp.get_device(device).is_cpu
    for a, *others in zip(*runs):
        for b in others:
            assert np.array_equal(a.landed, b.landed)
            if exact:
                assert np.array_equal(a.position, b.position) and np.array_equal(a.orientation, b.orientation)
            else:
                np.testing.assert_allclose(b.position, a.position, rtol=0, atol=1e-4)


@pytest.mark.parametrize("speed, carried", [(2.0, False), (9.0, True)])
def test_wind_relifts_a_settled_bed_over_its_threshold(tmp_path, database, speed, carried):
    """A bed settled by 0.5 s in a steady wind at 2 m: at 9 m/s (u* 0.86 m/s, over the leaves'
    0.52 m/s) at least 10 % are carried more than 0.3 m in the next 1.5 s; at 2 m/s (u* 0.19
    m/s) at most 2 %."""
    out = run(tmp_path, database, name=f"bed{speed:g}", count=80, duration=2.0, region=BED, end=0.1,
              extra=f"[wind]\nspeed = {speed}\nreference_height = 2.0\n")
    tr, _ = metrics(out)
    moved = np.linalg.norm((tr.position[-1] - tr.position[12])[:, :2], axis=1)
    share = np.mean(moved > 0.3)
    assert (share >= 0.10) if carried else (share <= 0.02)


def test_relifted_fast_spinning_needles_start_no_faster_than_the_current(database, device):
    """Needles of a fast Omega (365 rad/s: a short splice blend) lying on the bed of a 5 m/s
    current are lifted again (u* far over their threshold): their flight starts no faster than
    the water that lifts them (at 1.2 km/s before, whose hop the blend would reach in 2 ms),
    so every frame's velocity and position stay within what the current can do."""
    from lightfall.kernels.flags import BodyFlags
    from lightfall.scene.population import sample_population
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    doc = {"scene": {"fps": 36, "frames": 12, "substeps": 1, "seed": 0}, "fluid": "water",
           "emitter": [{"name": "needles", "shape": "ellipse", "count": 12, "thickness": 0.0039, "density": 1328.0,
                        "length": 0.125, "width": 0.00025,
                        "region": {"kind": "box", "center": [0.0, 0.0, 0.0], "size": [1.0, 1.0, 0.0]},
                        "release": {"at": 0.0}}],
           "wind": {"speed": 5.0, "cells": 16, "direction": 0.0, "reference_height": 1.0}}
    scene = parse_scene(doc, "<needles>")
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database)
    settled, relifted, fastest, highest = False, 0, 0.0, 0.0
    for _ in range(scene.frames):
        was = sim.state.flags.numpy().copy()  # (on the CPU a view of the State)
        sim.step()
        f = sim.frame_arrays()
        now = sim.state.flags.numpy()
        settled |= bool(np.any(was & int(BodyFlags.SETTLING)))
        relifted += int(np.sum((was & int(BodyFlags.SETTLING) != 0) & (now & int(BodyFlags.SETTLING) == 0)
                               & (now & int(BodyFlags.LANDED) == 0)))
        fastest = max(fastest, float(np.linalg.norm(f.velocity, axis=1).max()))
        highest = max(highest, float(f.position[:, 2].max()))
    assert settled and relifted > 0, (settled, relifted)
    assert fastest < 2.0 * 5.0, fastest  # (the current and its gusts)
    assert highest < 0.125, highest  # a hop of less than a length, not 0.4-0.6 m


def test_relifted_small_dense_disks_hop_lengths_not_metres(database, device):
    """3 mm disks of 482 kg/m^3 (U about 5 m/s, a fast Omega: a splice blend of a few ms) lying
    on the ground in a 30 m/s wind are lifted again and skip along: in their transient (the
    default) a hop's upward start is what makes its peak the hop's height (at most 10 lengths),
    not that height over the blend's time constant capped at the air's speed, which threw
    them 1.7 m up in two frames and 5 m at the peak (found by test_robustness's random scenes)."""
    from lightfall.kernels.flags import BodyFlags
    from lightfall.scene.population import sample_population
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    doc = {"scene": {"fps": 24, "frames": 24, "substeps": 3, "seed": 1}, "fluid": "air",
           "emitter": [{"name": "grit", "shape": "disk", "count": 8, "thickness": 0.0039, "density": 482.0,
                        "diameter": 0.003, "region": {"kind": "box", "center": [0.0, 0.0, 0.0], "size": [1.0, 1.0, 0.0]},
                        "release": {"at": 0.0}}],
           "wind": {"speed": 30.0, "cells": 16, "direction": 0.0, "reference_height": 2.0}}
    scene = parse_scene(doc, "<grit>")
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database)
    start = sim.frame_arrays().position.copy()
    lifted, highest = 0, 0.0
    for _ in range(scene.frames - 1):
        was = sim.state.flags.numpy().copy()  # (on the CPU a view of the State)
        sim.step()
        now = sim.state.flags.numpy()
        lifted += int(np.sum((was & int(BodyFlags.SETTLING | BodyFlags.LANDED) != 0)
                             & (now & int(BodyFlags.SETTLING | BodyFlags.LANDED) == 0)))
        highest = max(highest, float(sim.frame_arrays().position[:, 2].max()))
    moved = np.linalg.norm((sim.frame_arrays().position - start)[:, :2], axis=1)
    assert lifted > 0 and np.all(moved > 0.05), (lifted, moved)  # they skip along with the wind
    # 10 lengths and the disk's own half thickness standing on its edge; the transient's
    # implicit drag step and the gusts at a few cm (Eq. 18 near z0) within a quarter more
    assert highest < 1.25 * (10.0 * 0.003 + 0.0039), highest


def test_pushed_fast_spinning_needles_hop_no_faster_than_the_box(tmp_path, database, device):
    """Needles of a fast Omega (365 rad/s) lying on the bed of still water, a box swept through
    them at 3 m/s: the push sets them moving at the box's velocity and a hop whose upward start
    is at most the box's speed (at 73 m/s before: the hop over a 2 ms splice blend), so no
    frame's velocity is faster than twice the box's."""
    from lightfall.scene.population import sample_population
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    box_asset(tmp_path / "box.usda", t0=0.5)
    doc = {"scene": {"fps": 24, "frames": 30, "substeps": 2, "seed": 0}, "fluid": "water",
           "emitter": [{"name": "needles", "shape": "ellipse", "count": 16, "thickness": 0.0039, "density": 1328.0,
                        "length": 0.125, "width": 0.00025,
                        "region": {"kind": "box", "center": [0.0, 0.0, 0.0], "size": [0.6, 0.3, 0.0]},
                        "release": {"at": 0.0}}],
           "collider": [{"asset": str(tmp_path / "box.usda")}]}
    scene = parse_scene(doc, str(tmp_path / "needles.toml"))
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device, database=database)
    start = sim.frame_arrays().position.copy()
    fastest = 0.0
    for _ in range(scene.frames - 1):
        sim.step()
        fastest = max(fastest, float(np.linalg.norm(sim.frame_arrays().velocity, axis=1).max()))
    moved = np.linalg.norm((sim.frame_arrays().position - start)[:, :2], axis=1)
    assert np.sum(moved > 0.1) >= 4, moved  # the box swept some along
    assert fastest <= 2.0 * 3.0, fastest


def test_broken_collider_time_samples_refused(tmp_path):
    """A collider whose points change count between time samples: one line, exit 2, no output."""
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(tmp_path / "bad.usda"))
    m = UsdGeom.Mesh.Define(stage, "/Bad")
    stage.SetDefaultPrim(m.GetPrim())
    m.CreateFaceVertexCountsAttr(Vt.IntArray([3]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2]))
    tri = Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(0, 1, 0)])
    pts = m.CreatePointsAttr(tri)  # a valid default (read statically), broken samples
    pts.Set(tri, 1)
    pts.Set(Vt.Vec3fArray([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(0, 1, 0), Gf.Vec3f(1, 1, 0)]), 5)
    stage.GetRootLayer().Save()
    scene = tmp_path / "bad.toml"
    scene.write_text(SCENE.format(name="bad", count=5, duration=0.5, region=POINT, end=0.1,
                                  extra='[[collider]]\nasset = "bad.usda"\n'))
    r = subprocess.run([sys.executable, "-m", "lightfall", "run", str(scene), "-o", str(tmp_path / "bad.usdc")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    lines = [x for x in r.stderr.splitlines() if x.strip() and "Warp" not in x]
    assert len(lines) == 1 and "collider[0].asset" in lines[0] and "time code 5" in lines[0], r.stderr
    assert not (tmp_path / "bad.usdc").exists()


def test_lawn_scene_builds_and_its_ball_moves(tmp_path, database):
    """scenes/lawn: its asset script builds the ball, which the scene reads as a moving collider
    (time-sampled), and a few frames of a tenth of the scene run."""
    import importlib.util
    import shutil
    from pathlib import Path

    from lightfall.scene.schema import scaled

    root = Path(__file__).resolve().parents[1] / "scenes" / "lawn"
    spec = importlib.util.spec_from_file_location("make_assets", root / "make_assets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.make_assets(tmp_path)
    shutil.copy(root / "lawn.toml", tmp_path / "lawn.toml")
    scene = scaled(load_scene(tmp_path / "lawn.toml", {"scene.frames": 4}), 0.05)
    motion = scene.colliders[0].motion
    assert motion is not None
    at_start, _ = motion.at(1 + 4.0 * 24, 24.0)
    at_end, v = motion.at(1 + 6.0 * 24, 24.0)
    assert at_end[:, 0].mean() - at_start[:, 0].mean() == pytest.approx(5.0, abs=0.05)  # 2.5 m/s for 2 s
    assert np.linalg.norm(v, axis=1).max() > 2.5  # the rolling ball's top moves faster than its centre
    out = tmp_path / "lawn.usdc"
    run_scene(scene, out, progress=False, database=database)
    assert out.is_file() and out.with_name("lawn.pile.usda").is_file()


def test_frame_captured_as_a_graph_matches_stepping(tmp_path, database, device):
    """A frame's launches with a pile, a moving collider and wind, captured once as a graph and
    replayed every frame, give bit for bit the bodies of stepping: nothing of the pile or the
    moving mesh is a host value fixed at capture. On a GPU the Simulator's own CUDA graph
    against none; on the CPU Warp's CPU capture (which records what a CUDA graph does)."""
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    box_asset(tmp_path / "box.usda", t0=0.5)
    text = SCENE.format(name="graph", count=60, duration=1.5, region=BED, end=0.1,
                        extra=f'[[collider]]\nasset = "{tmp_path / "box.usda"}"\n[wind]\nspeed = 3.0\n')
    scene = parse_scene(tomllib.loads(text), source=str(tmp_path / "graph.toml"))
    finals = []
    for graph in (False, True):
        sim = scene_simulator(scene, device=device, database=database, use_graph=graph)
        if device.is_cuda:
            assert sim.use_graph == graph
            sim.run(30)
            assert sim.use_graph == graph  # the graph was instantiated and replayed, not given up
            finals.append(sim.frame_arrays())
            continue
        assert len(sim._ranges) == 1  # one launch a step: a capture records one thread's launches
        capture = None
        for _ in range(30):
            if not graph:
                sim.step()
                continue
            if capture is None:
                with wp.ScopedCapture(device="cpu") as capture:
                    sim._launch_frame()
            wp.capture_launch(capture.graph)
            sim.frame += 1
        finals.append(sim.frame_arrays())
    assert finals[0].landed.sum() >= 20 and finals[0].position[:, 0].max() > 0.0  # a pile, the box through it
    assert np.array_equal(finals[0].position, finals[1].position)


@pytest.mark.parametrize("refused", ["capture", "instantiate"])
def test_a_frame_that_cannot_be_captured_steps_without_graphs(tmp_path, database, monkeypatch, refused):
    """Where a frame's capture as a CUDA graph fails (a driver without conditional nodes), or
    the driver refuses to instantiate the captured graph at its first launch (a library
    allocating inside a conditional body), the simulator says so once and steps without
    graphs: the run goes on, its bodies those of a simulator that never tried."""
    import warnings


    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    text = SCENE.format(name="nograph", count=30, duration=1.0, region=BED, end=0.1, extra="")
    scene = parse_scene(tomllib.loads(text), source=str(tmp_path / "nograph.toml"))
    plain = scene_simulator(scene, device="cpu", database=database)
    plain.run(20)
    sim = scene_simulator(scene, device="cpu", database=database)
    sim.use_graph = True  # as on a GPU

    class Refused:
        def __init__(self, **kw):
            pass

        def __enter__(self):
            raise RuntimeError("capture refused")

        def __exit__(self, *exc):
            return False

    def launch(graph):  # the frame was captured (Warp's CPU capture records, runs nothing)
        raise RuntimeError("Graph creation error: invalid argument")

    if refused == "capture":
        monkeypatch.setattr(wp, "ScopedCapture", Refused)
    else:
        assert len(sim._ranges) == 1  # one launch a step: a capture records one thread's launches
        monkeypatch.setattr(wp, "capture_launch", launch)
    with warnings.catch_warnings(record=True) as said:
        warnings.simplefilter("always")
        sim.run(20)
    assert [str(w.message) for w in said if "CUDA graph" in str(w.message)][:1] and len(said) == 1
    assert not sim.use_graph
    assert np.array_equal(sim.frame_arrays().position, plain.frame_arrays().position)


def test_body_falls_when_its_support_leaves(database, device):
    """Leaves stacked over a point; the bodies others rest on taken out of the pile (as a gust
    or a collider takes them): the bodies that rested on them fall and land again, lower."""
    from lightfall.scene.schema import parse_scene
    from lightfall.simulation.build import scene_simulator

    text = SCENE.format(name="support", count=60, duration=2.0, region=POINT, end=0.3, extra="")
    sim = scene_simulator(parse_scene(tomllib.loads(text), source="support.toml"), device=device, database=database)
    sim.run(40)
    pile = sim.pile
    support = pile.support.numpy()
    landed = (sim.state.flags.numpy() & 16) != 0
    gone = np.unique(support[(support >= 0) & landed])
    resting_on = landed & np.isin(support, gone) & ~np.isin(np.arange(len(support)), gone)
    assert resting_on.sum() >= 5
    z0 = sim.state.position.numpy()[:, 2].copy()
    far = np.float32(50.0)
    for a in (pile.rest_rank, pile.next_rank):
        r = a.numpy()
        r[gone] = -1
        a.assign(r)
    for a in (pile.rest_point, pile.next_point, sim.state.position):
        p = a.numpy()
        p[gone] = far  # away from the pile, for good
        a.assign(p)
    pile.stale.fill_(1)
    sim.run(24)
    z1 = sim.state.position.numpy()[:, 2]
    back = (sim.state.flags.numpy() & 16) != 0
    # most fell by at least a third of a thickness (a few land on a neighbour that stayed, ranked
    # below them now); without the re-check every one would stay in the air where it lay
    drop = z0[resting_on] - z1[resting_on]
    assert np.mean(drop > 1e-4) >= 0.75 and np.median(drop) > 1e-4
    assert np.mean(back[resting_on]) >= 0.9


def test_leaf_blower_jet_relifts_a_settled_bed(tmp_path, database):
    """A jet grazing a settled bed from 0.6 s (a leaf blower: 40 m/s from a 0.1 m nozzle, no
    wind) carries at least half of the leaves where it meets the ground more than 0.3 m within
    a second (lifted, then blown on in their transient), and leaves those well beside it where
    they lay (no wind: without the jets in the threshold none moves)."""
    jet = ('[[jet]]\norigin = [-1.2, 0.0, 0.3]\ndirection = [1.0, 0.0, -0.25]\nspeed = 40.0\ndiameter = 0.1\n'
           'start = 0.6\n')
    out = run(tmp_path, database, name="blower", count=150, duration=1.6, region=BED, end=0.1, extra=jet)
    tr = read_tracks(out)[0][0]
    before = tr.position[int(0.55 * 24)]
    moved = np.linalg.norm((tr.position[-1] - before)[:, :2], axis=1)
    hit = (np.abs(before[:, 1]) < 0.08) & (np.abs(before[:, 0]) < 0.25)
    beside = np.abs(before[:, 1]) > 0.35
    assert hit.sum() >= 4 and beside.sum() >= 20
    assert np.mean(moved[hit] > 0.3) >= 0.5
    assert np.median(moved[beside]) < 0.01
