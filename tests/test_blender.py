"""Blender as a client (optional: runs where ``bpy`` is importable, or where LIGHTFALL_BPY_PYTHON
names a Python that has it, e.g. ``python3.11 -m venv V && V/bin/pip install "bpy==4.5.*"``;
too big for CI). Blender imports the tree's output (3 motion samples) as a point cloud with
Geometry Nodes instancing; at a frame where leaves are released inside the shutter it must draw
every instance where the file puts it at the shutter's open, middle and close, each index the
same leaf at both ends (what its motion blur pairs), and a Cycles render with motion blur must
cover about what the still frame covers (no streaks between different leaves)."""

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

    from lightfall.population import sample_population
    from lightfall.run import run_scene
    from lightfall.scene import load_scene, scaled
    from lightfall.usd.axes import quat_y_to_z, y_to_z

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
        cos = np.abs(np.sum(q * got[t][:, 3:], axis=1)) / np.linalg.norm(got[t][:, 3:], axis=1)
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
