"""Blender as a client (optional: runs where ``bpy`` is importable, or where LIGHTFALL_BPY_PYTHON
names a Python that has it, e.g. ``python3.11 -m venv V && V/bin/pip install "bpy==4.5.*"``;
too big for CI). Blender imports the tree's output (3 motion samples) as a point cloud with
Geometry Nodes instancing; at a frame where leaves are released inside the shutter it must draw
every instance where the file puts it at the shutter's open, middle and close, each index the
same leaf at both ends (what its motion blur pairs), and a Cycles render with motion blur must
cover about what the still frame covers (no streaks between different leaves). The bundled shot
composed (tree, detach layer, output) draws in Blender exactly what pxr draws, and lightfall's
import script (``lightfall blender-script``) brings confetti its colours and every primvar."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pxr")

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def bpy_python() -> str | None:
    if importlib.util.find_spec("bpy") is not None:
        return sys.executable
    return os.environ.get("LIGHTFALL_BPY_PYTHON") or None


@pytest.mark.slow
@pytest.mark.skipif(bpy_python() is None, reason="needs bpy (Blender as a Python module) or LIGHTFALL_BPY_PYTHON")
def test_blender_draws_each_leaf_where_the_file_says_and_blur_pairs_the_same_leaf(tmp_path):
    from pxr import Usd, UsdGeom

    from lightfall.output.run import run_scene
    from lightfall.scene.population import sample_population
    from lightfall.scene.schema import load_scene, scaled
    from lightfall.shot.axes import quat_y_to_z, y_to_z

    scene = scaled(load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": 56}), 0.15)
    pop = sample_population(scene)
    # a frame with releases inside its shutter, once many leaves fall
    k = next(k for k in range(40, scene.frames - 1)
             if np.any((pop.release_time > (k - 0.25) / scene.fps) & (pop.release_time <= (k + 0.25) / scene.fps)))
    frame = scene.start_frame + k
    times = [frame - 0.25, float(frame), frame + 0.25]

    def blender(how: str):
        scene.emitters[0].before_release = how
        out = tmp_path / f"tree_{how}.usdc"
        run_scene(scene, out, progress=False, motion_samples=3)
        request = {"usd": str(out), "times": times, "render_frame": frame, "image": str(tmp_path / f"{how}.png")}
        (tmp_path / "request.json").write_text(json.dumps(request))
        subprocess.run([bpy_python(), str(HERE / "blender_client.py"), str(tmp_path / "request.json"),
                        str(tmp_path / "result.json")], check=True, capture_output=True, text=True, timeout=600)
        result = json.loads((tmp_path / "result.json").read_text())
        return out, result, {t: np.asarray(result["times"][str(float(t))]) for t in times}

    out, result, got = blender("wait")
    stage = Usd.Stage.Open(str(out))
    (pi,) = [UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)]
    expect = {t: y_to_z(np.asarray(pi.GetPositionsAttr().Get(t), dtype=np.float64)) for t in times}
    for t in times:
        assert got[t].shape == (scene.total_count, 7), t
        assert np.abs(got[t][:, :3] - expect[t]).max() < 1e-5, t  # index i is body i, where the file puts it
        # turned as the file says, to the half precision of `orientations` that Blender reads
        q = quat_y_to_z(np.array([[*o.GetImaginary(), o.GetReal()] for o in pi.GetOrientationsAttr().Get(t)]))
        cos = np.abs(np.sum(q * got[t][:, 3:], axis=1)) / np.linalg.norm(got[t][:, 3:], axis=1) \
            / np.linalg.norm(q, axis=1)
        assert np.degrees(2 * np.arccos(np.clip(cos, 0, 1))).max() < 0.5, t
    got = {t: g[:, :3] for t, g in got.items()}
    # what the blur pairs across the shutter is one leaf: it moves at most as fast as leaves fall
    speed = np.linalg.norm(np.asarray(pi.GetVelocitiesAttr().Get(frame)), axis=1).max() + 1.0
    assert np.linalg.norm(got[times[2]] - got[times[0]], axis=1).max() <= speed * 0.5 / scene.fps
    # the render: motion blur widens each leaf by its own short path only
    assert result["covered_still"] > 20
    assert result["covered_blur"] < 1.5 * result["covered_still"], result
    # leaves hidden until released: Blender's instance list changes inside the shutter and the
    # same index is another leaf, metres away (the streaks this default avoids)
    _, _, hidden = blender("hidden")
    hidden = {t: h[:, :3] for t, h in hidden.items()}
    m = min(len(hidden[times[0]]), len(hidden[times[2]]))
    assert len(hidden[times[0]]) != len(hidden[times[2]])
    assert np.linalg.norm(hidden[times[2]][:m] - hidden[times[0]][:m], axis=1).max() > 20 * speed * 0.5 / scene.fps


def run_client(tmp_path, request: dict) -> dict:
    """Run tests/blender_client.py on ``request`` in the Python that has bpy; its result."""
    (tmp_path / "request.json").write_text(json.dumps(request))
    subprocess.run([bpy_python(), str(HERE / "blender_client.py"), str(tmp_path / "request.json"),
                    str(tmp_path / "result.json")], check=True, capture_output=True, text=True, timeout=600)
    return json.loads((tmp_path / "result.json").read_text())


def pxr_drawn(stage, t: float) -> dict:
    """{instancer prim name: (m, 3) world positions (m, Blender's z up) of the instances pxr draws at t}."""
    from pxr import UsdGeom

    out = {}
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        inst = UsdGeom.PointInstancer(prim)
        xf = [np.array(m) for m in inst.ComputeInstanceTransformsAtTime(t, t)]  # masked: the drawn ones
        world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t))
        p = np.array([(m @ world)[3, :3] for m in xf]).reshape(-1, 3)
        mpu = UsdGeom.GetStageMetersPerUnit(stage)
        if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:
            p = np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])
        out[prim.GetName()] = p * mpu
    return out


@pytest.mark.slow
@pytest.mark.skipif(bpy_python() is None, reason="needs bpy (Blender as a Python module) or LIGHTFALL_BPY_PYTHON")
@pytest.mark.parametrize("before", ["hidden", "wait"])
def test_blender_draws_the_composed_shot_as_pxr_does(tmp_path, before):
    """The bundled shot (the tree, its detach layer and the output composed in one file): at 4
    frames Blender draws, per instancer, exactly the instances pxr draws (as many, each within
    0.1 mm of one of pxr's): no leaf on the tree and falling at once, none lost."""
    import importlib.util as iu
    import shutil

    from pxr import Usd
    from scipy.spatial import cKDTree

    from lightfall.output.run import run_scene
    from lightfall.scene.schema import load_scene, scaled

    shot = ROOT / "scenes" / "shot"
    spec = iu.spec_from_file_location("make_assets", shot / "make_assets.py")
    mod = iu.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.make_assets(tmp_path)
    shutil.copy(shot / "shot.toml", tmp_path / "shot.toml")
    scene = scaled(load_scene(tmp_path / "shot.toml", {"scene.frames": 100, "scene.duration": None}), 0.1)
    scene.emitters[0].before_release = before
    out = tmp_path / "shot.usdc"
    summary = run_scene(scene, out, progress=False)
    (layer,) = summary["detach_layers"]
    composed = tmp_path / "composed.usda"
    root = Usd.Stage.CreateNew(str(composed))
    root.GetRootLayer().subLayerPaths = [f"./{Path(layer).name}", f"./{out.name}"]
    root.GetRootLayer().Save()
    frames = [1, 30, 60, 100]
    got = run_client(tmp_path, {"usd": str(composed), "times": frames, "by_object": True})
    stage = Usd.Stage.Open(str(composed))
    for t in frames:
        want = pxr_drawn(stage, t)
        drawn = {name: np.asarray(p, dtype=np.float64).reshape(-1, 3) for name, p in got[str(float(t))].items()}
        assert sorted(drawn) == sorted(want) == ["Leaves", "leaves"], drawn.keys()
        for name, p in want.items():
            assert len(drawn[name]) == len(p), (t, name, len(drawn[name]), len(p))
            if len(p):
                dist, match = cKDTree(drawn[name]).query(p)
                assert dist.max() < 1e-4 and len(set(match.tolist())) == len(p), (t, name, dist.max())
        assert len(want["Leaves"]) + len(want["leaves"]) == 1500  # each leaf once: on the tree or falling


@pytest.mark.slow
@pytest.mark.skipif(bpy_python() is None, reason="needs bpy (Blender as a Python module) or LIGHTFALL_BPY_PYTHON")
def test_blender_script_gives_confetti_its_colours_and_primvars(tmp_path):
    """``lightfall blender-script``'s script under Blender's Python: every [output] primvar and
    the colour reach each point as an attribute with the file's values (the time-varying ones at
    the frame shown), and its Cycles render of the confetti shows the colours (covered pixels
    differ by >= 60 of 255 between their strongest and weakest channel; a grey render: ~0)."""
    from PIL import Image
    from pxr import Usd, UsdGeom

    from lightfall.cli import main
    from lightfall.output.run import run_scene
    from lightfall.scene.schema import load_scene, scaled

    scene = load_scene(ROOT / "scenes" / "confetti_burst.toml",
                       {"scene.frames": 24, "output.primvars": ["random", "regime", "size", "age", "landed"]})
    scene = scaled(scene, 600 / scene.total_count)
    out = tmp_path / "confetti.usdc"
    run_scene(scene, out, progress=False)
    import contextlib
    import io

    text = io.StringIO()
    with contextlib.redirect_stdout(text):
        assert main(["blender-script"]) == 0
    script = Path(text.getvalue().strip())
    assert script.is_file() and script.suffix == ".py"
    frame = 4  # still bunched: each piece a few pixels wide
    got = run_client(tmp_path, {"usd": str(out), "script": str(script), "frame": frame})
    stage = Usd.Stage.Open(str(out))
    for prim in stage.GetPrimAtPath("/World").GetChildren():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        attrs = got[prim.GetName()]
        for pv in UsdGeom.PrimvarsAPI(prim).GetPrimvarsWithValues():
            if pv.GetInterpolation() != UsdGeom.Tokens.vertex:
                continue
            want = np.asarray(pv.ComputeFlattened(frame), dtype=np.float64)
            have = np.asarray(attrs[pv.GetPrimvarName()], dtype=np.float64)
            if want.ndim == 2 and want.shape[1] == 3 and len(have) == 4 * len(want):  # colours: rgba
                have = have.reshape(-1, 4)[:, :3]
            np.testing.assert_allclose(have.reshape(want.shape), want, rtol=1e-6, atol=1e-6,
                                       err_msg=f"{prim.GetName()}.{pv.GetPrimvarName()}")
        assert {"displayColor", "random", "regime", "size", "age", "landed"} <= set(attrs)
    png = tmp_path / "confetti.png"
    run = subprocess.run([bpy_python(), str(script), str(out), str(png), "--frame", str(frame)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    pixels = np.asarray(Image.open(png).convert("RGBA"), dtype=np.float64)
    covered = pixels[pixels[..., 3] > 200][:, :3]
    assert len(covered) > 20
    spread = np.percentile(covered.max(axis=1) - covered.min(axis=1), 90)
    assert spread >= 60, spread


def test_blender_script_command_prints_the_packaged_script(capsys):
    """``lightfall blender-script`` prints the path of the import script inside the installed
    package (a Python file that compiles; it needs bpy only when run)."""
    import py_compile

    import lightfall
    from lightfall.cli import main

    assert main(["blender-script"]) == 0
    path = Path(capsys.readouterr().out.strip())
    assert path.is_file() and path.suffix == ".py"
    assert Path(lightfall.__file__).resolve().parent in path.resolve().parents
    py_compile.compile(str(path), doraise=True)
    assert "usage: python SCRIPT OUT.usdc [RENDER.png]" in path.read_text()
