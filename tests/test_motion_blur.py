"""Output for rendering: motion samples across the shutter simulated at their times,
accelerations, release visibility that keeps the instance list fixed, per-instance primvars,
placement under a shot root that composes with a frame offset, and ``lightfall flatten``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdShade  # noqa: E402

from lightfall.analysis.reader import validation_errors  # noqa: E402
from lightfall.cli import main  # noqa: E402
from lightfall.output.run import run_scene  # noqa: E402
from lightfall.scene.population import sample_population  # noqa: E402
from lightfall.scene.schema import PrimvarConfig, load_scene, scaled  # noqa: E402
from lightfall.shot.axes import y_to_z  # noqa: E402
from lightfall.simulation.build import scene_simulator

ROOT = Path(__file__).resolve().parent.parent


def small(name: str, bodies: int, frames: int, **overrides):
    scene = load_scene(ROOT / "scenes" / f"{name}.toml", {"scene.frames": frames, **overrides})
    return scaled(scene, bodies / scene.total_count)


def instancers(stage, root="/World"):
    return [UsdGeom.PointInstancer(p) for p in stage.GetPrimAtPath(root).GetChildren() if p.IsA(UsdGeom.PointInstancer)]


def read(stage, attr, t, root="/World") -> np.ndarray:
    return np.concatenate([np.asarray(i.GetPrim().GetAttribute(attr).Get(t), dtype=np.float64)
                           for i in instancers(stage, root)])


def test_motion_samples_are_simulated_at_their_times(tmp_path):
    """Three samples a frame at frame -1/4, 0, +1/4: each is the simulation at that time (a run
    at 4x the frame rate, within float32 rounding of the positions), not an interpolation of the
    frames (which misses confetti's sub-frame turns by degrees); the frame samples are the
    one-sample output's; accelerations are the derivative of the simulated velocities."""
    scene = small("confetti_burst", 120, 10)
    out1, out3 = tmp_path / "one.usdc", tmp_path / "three.usdc"
    run_scene(scene, out1, progress=False)
    summary = run_scene(scene, out3, progress=False, motion_samples=3)
    assert summary["motion_samples"] == 3 and summary["accelerations"] is True
    assert validation_errors(out3, include_warnings=True) == []
    one, three = Usd.Stage.Open(str(out1)), Usd.Stage.Open(str(out3))
    s0 = scene.start_frame
    codes = instancers(three)[0].GetPositionsAttr().GetTimeSamples()
    assert codes == sorted(s0 + k + o for k in range(10) for o in (-0.25, 0.0, 0.25))
    fine = scene_simulator(scaled(load_scene(ROOT / "scenes" / "confetti_burst.toml", {
        "scene.frames": 40, "scene.fps": scene.fps * 4, "scene.substeps": 1}), 120 / 100000))
    ref = [fine.frame_arrays()]
    for _ in range(39):
        fine.step()
        ref.append(fine.frame_arrays())
    turn_interp, turn_sample = [], []
    for k in (3, 6, 8):
        assert np.array_equal(read(one, "positions", s0 + k), read(three, "positions", s0 + k))
        for o in (-0.25, 0.25):
            r = ref[4 * k + round(4 * o)]
            p = y_to_z(read(three, "positions", s0 + k + o))
            assert np.allclose(p, r.position, atol=2e-5), np.abs(p - r.position).max()
            # what a frame-rate output interpolates there instead
            pa, pb = (y_to_z(read(one, "positions", s0 + j)) for j in ((k - 1, k) if o < 0 else (k, k + 1)))
            turn_interp.append(np.linalg.norm(0.5 * (pa + pb) - r.position, axis=1).max())
            turn_sample.append(np.abs(p - r.position).max())
    assert min(turn_interp) > 100 * max(max(turn_sample), 1e-7)
    # accelerations: the velocities' derivative over the neighbouring quarter frames
    q = 0.25 / scene.fps
    for k in (4, 7):
        v_m, v_p = (y_to_z(read(three, "velocities", s0 + k + o)) for o in (-0.25, 0.25))
        a = y_to_z(read(three, "accelerations", s0 + k))
        assert np.allclose(a, (v_p - v_m) / (2 * q), rtol=1e-4, atol=1e-3)


def test_release_keeps_the_instance_list_and_no_pair_jumps(tmp_path):
    """The tree releases leaves all along: by default they wait drawn at their release pose, so
    invisibleIds stays empty at every sample and each instance index is one leaf across the
    shutter: no instance moves between the shutter's samples faster than the fastest leaf
    falls (an index shift would pair two leaves metres apart, Blender's streaks). Released at
    t = 0 means drawn on the first frame; a "hidden" emitter hides them until their release,
    and the extent of nothing drawn is the empty box."""
    scene = small("tree", 300, 12)
    out = tmp_path / "tree.usdc"
    run_scene(scene, out, progress=False, motion_samples=2)
    stage = Usd.Stage.Open(str(out))
    (inst,) = instancers(stage)
    pop = sample_population(scene)
    released_within = 0
    speed = float(np.max(np.linalg.norm(y_to_z(read(stage, "velocities", 2.25)), axis=1))) + 3.0
    for k in range(scene.frames):
        a, b = scene.start_frame + k - 0.25, scene.start_frame + k + 0.25
        assert list(inst.GetInvisibleIdsAttr().Get(a)) == list(inst.GetInvisibleIdsAttr().Get(b)) == []
        jump = np.linalg.norm(read(stage, "positions", b) - read(stage, "positions", a), axis=1)
        assert jump.max() <= speed * 0.5 / scene.fps
        t0, t1 = (k - 0.25) / scene.fps, (k + 0.25) / scene.fps
        released_within += int(np.sum((pop.release_time > t0) & (pop.release_time <= t1)))
    assert released_within >= 5  # releases inside the shutter were checked
    # bodies released at t = 0 are drawn on frame 1; "hidden" ones wait hidden until released
    burst = small("confetti_burst", 60, 3)
    burst.emitters[0].before_release = "hidden"
    burst.emitters[0].release = type(burst.emitters[0].release)(at=2.0 / burst.fps)
    out = tmp_path / "burst.usdc"
    run_scene(burst, out, progress=False)
    stage = Usd.Stage.Open(str(out))
    strips, dots, foil = instancers(stage)
    s0 = burst.start_frame
    for pi in (dots, foil):
        assert list(pi.GetInvisibleIdsAttr().Get(s0)) == []
    assert len(strips.GetInvisibleIdsAttr().Get(s0)) == burst.emitters[0].count
    assert np.array_equal(strips.GetExtentAttr().Get(s0), strips.ComputeExtentAtTime(s0, s0))
    assert list(strips.GetInvisibleIdsAttr().Get(s0 + 2)) == []
    assert np.allclose(np.asarray(strips.GetVelocitiesAttr().Get(s0 + 1)), 0.0)  # waiting: at rest
    assert validation_errors(out, include_warnings=True) == []


def test_primvars_material_root_and_composition(tmp_path):
    """[output] primvars and an emitter's own: per instance (vertex), the built-ins' values (age
    since release, landed 0/1, a per-body random that does not depend on the count scale, the
    main regime, the current primitive, the size); the built-in prototype's UsdPreviewSurface
    reads displayColor. Under root /shot/fx/leaves (defaultPrim shot, kinds) the layer composes
    into a shot referenced and sublayered with a frame offset of 100, clips included."""
    overrides = {"output.primvars": ["age", "landed", "random", "regime", "primitive", "size"],
                 "output.root": "/shot/fx/leaves", "output.kind": "assembly"}
    scene = scaled(load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": 24, **overrides}), 0.05)
    double = scaled(load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": 24, **overrides}), 0.1)
    for s in (scene, double):
        s.emitters[0].primvars = {"hue": PrimvarConfig(range=(0.1, 0.2)), "tex": PrimvarConfig(values=(2, 5, 7))}
    out, out2 = tmp_path / "fx.usdc", tmp_path / "fx2.usdc"
    run_scene(scene, out, progress=False, writers=2, frames_per_clip=5)
    run_scene(double, out2, progress=False)
    assert validation_errors(out, include_warnings=True) == []
    stage = Usd.Stage.Open(str(out))
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/shot")
    assert [Usd.ModelAPI(stage.GetPrimAtPath(p)).GetKind() for p in ("/shot", "/shot/fx", "/shot/fx/leaves")] == [
        "group", "group", "assembly"]
    root = "/shot/fx/leaves"
    (pi,) = instancers(stage, root)
    pv = UsdGeom.PrimvarsAPI(pi.GetPrim())
    n = scene.total_count
    for name in ("age", "landed", "random", "regime", "primitive", "size", "hue", "tex", "displayColor"):
        assert pv.GetPrimvar(name).GetInterpolation() == UsdGeom.Tokens.vertex, name
        assert len(pv.GetPrimvar(name).Get(20)) == n, name
    release = np.asarray(pi.GetPrim().GetAttribute("lightfall:releaseTime").Get())
    t = 20 - scene.start_frame
    assert np.allclose(pv.GetPrimvar("age").Get(20), np.maximum(t / scene.fps - release, 0), atol=1e-5)
    assert set(np.asarray(pv.GetPrimvar("landed").Get(20)).tolist()) <= {0, 1}
    assert set(np.asarray(pv.GetPrimvar("primitive").Get(20)).tolist()) <= set(range(1, 7))
    assert set(np.asarray(pv.GetPrimvar("regime").Get()).tolist()) <= set(range(1, 7))
    assert set(np.asarray(pv.GetPrimvar("tex").Get()).tolist()) <= {2, 5, 7}
    hue = np.asarray(pv.GetPrimvar("hue").Get())
    assert hue.min() >= 0.1 and hue.max() <= 0.2 and hue.std() > 0.01
    assert np.allclose(pv.GetPrimvar("size").Get(), sample_population(scene).length, rtol=1e-6)
    rnd = np.asarray(pv.GetPrimvar("random").Get())
    stage2 = Usd.Stage.Open(str(out2))
    rnd2 = np.asarray(UsdGeom.PrimvarsAPI(stage2.GetPrimAtPath(f"{root}/leaves")).GetPrimvar("random").Get())
    assert np.all((0 <= rnd) & (rnd < 1)) and np.array_equal(rnd, rnd2[:n])  # the same body, the same value
    proto = stage.GetPrimAtPath(pi.GetPrototypesRel().GetTargets()[0])
    material = UsdShade.MaterialBindingAPI(proto).ComputeBoundMaterial()[0]
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetIdAttr().Get() == "UsdPreviewSurface"
    source = surface.GetInput("diffuseColor").GetConnectedSources()[0][0].source
    assert UsdShade.Shader(source.GetPrim()).GetInput("varname").Get() == "displayColor"
    # the shot: referenced with an offset, and sublayered with an offset
    for how in ("reference", "sublayer"):
        shot = Usd.Stage.CreateNew(str(tmp_path / f"shot_{how}.usda"))
        if how == "reference":
            prim = shot.DefinePrim("/shot")
            prim.GetReferences().AddReference(f"./{out.name}", layerOffset=Sdf.LayerOffset(100))
        else:
            shot.GetRootLayer().subLayerPaths.append(f"./{out.name}")
            shot.GetRootLayer().subLayerOffsets[0] = Sdf.LayerOffset(100)
        shot.SetDefaultPrim(shot.GetPrimAtPath("/shot"))
        UsdGeom.SetStageUpAxis(shot, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(shot, 1.0)
        shot.GetRootLayer().Save()
        composed = Usd.Stage.Open(str(tmp_path / f"shot_{how}.usda"))
        for code in (scene.start_frame, 7.0, 12.0, scene.end_frame):
            assert np.array_equal(read(composed, "positions", 100 + code, root), read(stage, "positions", code, root))
            assert np.array_equal(read(composed, "primvars:age", 100 + code, root),
                                  read(stage, "primvars:age", code, root))
        assert validation_errors(tmp_path / f"shot_{how}.usda") == []


def test_flatten_writes_one_self_contained_file(tmp_path, capsys):
    """`lightfall flatten` of a clip output: one file with no clips or references, the same
    values at every time code; the clip folder is not needed."""
    import shutil

    scene = ROOT / "scenes" / "confetti_burst.toml"
    out = tmp_path / "c.usdc"
    assert main(["run", str(scene), "-o", str(out), "--frames", "6", "--device", "cpu", "--count-scale", "0.001",
                 "--writers", "2", "--frames-per-clip", "2", "--motion-samples", "2", "--no-progress"]) == 0
    flat = tmp_path / "flat" / "c.usdc"
    flat.parent.mkdir()
    assert main(["flatten", str(out), str(flat)]) == 0
    a = Usd.Stage.Open(str(out))
    codes = instancers(a)[0].GetPositionsAttr().GetTimeSamples()
    expect = {c: read(a, "positions", c) for c in codes}
    del a
    for p in tmp_path.glob("c.clips.*"):
        shutil.rmtree(p)
    from lightfall.output.flatten import clip_free

    assert clip_free(flat)
    b = Usd.Stage.Open(str(flat))
    assert instancers(b)[0].GetPositionsAttr().GetTimeSamples() == codes
    assert all(np.array_equal(read(b, "positions", c), expect[c]) for c in codes)
    assert validation_errors(flat, include_warnings=True) == []
    capsys.readouterr()
    assert main(["flatten", str(tmp_path / "missing.usdc"), str(tmp_path / "x.usdc")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "flatten:" in err and "missing.usdc" in err and not (tmp_path / "x.usdc").exists()


def test_bad_output_keys_are_one_line_each(tmp_path, capsys):
    """Each wrong key of the new [output] and emitter keys is one line naming it, the value and
    what is allowed; exit 2, nothing written."""
    bad = tmp_path / "bad.toml"
    bad.write_text('[scene]\nframes = 2\n[[emitter]]\nshape = "disk"\ndiameter = 0.01\nthickness = 0.001\n'
                   'density = 500\nregion = {kind = "point", center = [0, 0, 1]}\nbefore_release = "later"\n'
                   'primvars.hue = {range = [1, 0]}\nprimvars.age = {values = [1]}\n'
                   '[output]\nroot = "shot/x"\nprimvars = ["age", "colour"]\nkind = "model"\n')
    out = tmp_path / "x.usdc"
    assert main(["run", str(bad), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    expect = ["emitter[0].before_release: 'later' is not allowed; allowed: wait, hidden",
              "emitter[0].primvars.hue.range: [1, 0] is not a range",
              "emitter[0].primvars.age",
              "output.root: 'shot/x' is not an absolute prim path",
              "output.primvars: 'colour' is not allowed; allowed: age, landed, random, regime, primitive, size",
              "output.kind: 'model' is not allowed"]
    assert len(err) == len(expect), err
    for want in expect:
        assert sum(want in line for line in err) == 1, (want, err)
    assert main(["run", str(ROOT / "scenes" / "tree.toml"), "-o", str(out), "--motion-samples", "4"]) == 2
    assert "output.motion_samples: 4 must be in 1 .. 3 (given as --motion-samples)" in capsys.readouterr().err
    assert not out.exists()


def test_landing_settle_is_in_the_samples_with_consistent_rates(tmp_path):
    """Cards land and settle (0.3 s) within the run: near the ground the written velocity is the
    rate of the simulated samples across the shutter (their central difference, whose error
    over a settle of 0.3 s is O((h / 0.3 s)^2), h = 1/4 frame), and a body at rest has zero
    rates and accelerations."""
    scene = small("card_in_air", 40, 100)
    out = tmp_path / "card.usdc"
    run_scene(scene, out, progress=False, motion_samples=3)
    stage = Usd.Stage.Open(str(out))
    rel, n_settling = [], 0
    for k in range(1, scene.frames - 1):
        c = scene.start_frame + k
        pa, pb = (read(stage, "positions", c + o) for o in (-0.25, 0.25))
        v = read(stage, "velocities", c)
        central = (pb - pa) * 2 * scene.fps
        low = read(stage, "positions", c)[:, 1] < 0.05  # Y up: within 5 cm of the ground
        moving = low & (np.linalg.norm(central, axis=1) > 0.01)
        n_settling += int(moving.sum())
        rel.append(np.linalg.norm(v - central, axis=1)[moving] / np.linalg.norm(central, axis=1)[moving])
    assert n_settling > 100
    assert np.median(np.concatenate(rel)) < 0.01  # (h / 0.3 s)^2 ~ 1e-3, ten times that
    end = scene.end_frame
    resting = np.all(read(stage, "velocities", end) == 0, axis=1)
    assert resting.sum() > 20  # most have landed and rest
    assert np.all(read(stage, "accelerations", end)[resting] == 0)
    assert np.all(read(stage, "angularVelocities", end)[resting] == 0)
