"""The frame-sink interface (lightfall.output.sinks) and the pipeline every run is (lightfall.output.run.simulate)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom

from lightfall.output.run import run_scene, simulate
from lightfall.output.sinks import FrameSink, NullSink, PathsSink
from lightfall.scene.schema import load_scene, scaled

ROOT = Path(__file__).resolve().parents[1]


def small_scene(frames=12, bodies=40):
    scene = load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": frames})
    return scaled(scene, bodies / scene.total_count)


class Recorder(FrameSink):
    """Keeps each frame's positions from ``first`` on, and the calls in order."""

    def __init__(self, first=None, last=None, fail_at=None, stop_at=None):
        self.first, self.last, self.fail_at, self.stop_at = first, last, fail_at, stop_at
        self.calls, self.positions = [], {}

    def begin(self, scene, population, device):
        self.calls.append("begin")

    def attach(self, sim):
        self.calls.append("attach")

    def take(self, code, sim):
        if code == self.fail_at:
            raise RuntimeError("sink failed")
        self.positions[code] = sim.frame_arrays().position
        self.done = code == self.stop_at

    def close(self):
        self.calls.append("close")
        return {"frames": len(self.positions)}

    def abort(self):
        self.calls.append("abort")


def test_null_sink_takes_every_frame_once(device, database):
    scene = small_scene()
    sink = NullSink()
    out = simulate(scene, [sink], device=device, database=database)
    assert sink.codes == list(range(scene.start_frame, scene.end_frame + 1))
    assert sink.bodies == scene.total_count == out["bodies"]
    assert sink.closed and not sink.aborted
    assert out["sinks"] == [{"frames": scene.frames}] and out["steps"] == scene.frames - 1
    assert sink.time == pytest.approx((scene.frames - 1) / scene.fps, abs=1e-9)


def test_a_later_sink_sees_the_same_bodies(device, database):
    """A sink that starts later (a farm chunk, a view's restart) gets exactly the frames of one
    that takes them all: the pipeline never skips simulating."""
    scene = small_scene()
    whole, late = PathsSink(), Recorder(first=scene.start_frame + 7, last=scene.start_frame + 9)
    simulate(scene, [whole, late], device=device, database=database)
    assert sorted(late.positions) == [scene.start_frame + k for k in (7, 8, 9)]
    for code, p in late.positions.items():
        np.testing.assert_array_equal(p, whole.position[code - scene.start_frame])
    assert late.calls == ["begin", "attach", "close"]


def test_a_failing_sink_aborts_all_and_done_stops_early(device, database):
    scene = small_scene()
    good, bad = Recorder(), Recorder(fail_at=scene.start_frame + 3)
    with pytest.raises(RuntimeError, match="sink failed"):
        simulate(scene, [good, bad], device=device, database=database)
    assert good.calls[-1] == "abort" and bad.calls[-1] == "abort" and "close" not in good.calls
    stopper, null = Recorder(stop_at=scene.start_frame + 4), NullSink()
    out = simulate(scene, [stopper, null], device=device, database=database)
    assert null.codes == list(range(scene.start_frame, scene.start_frame + 5)) and out["steps"] == 4


def test_usd_sink_writes_what_the_pipeline_simulates(tmp_path, device, database):
    """run_scene is the pipeline into the USD writer's sink: the file read back with pxr holds
    the positions a paths sink saw (internal frame z up, metres; float32)."""
    scene = load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": 8, "scene.up_axis": "Z"})
    scene = scaled(scene, 30 / scene.total_count)
    out = tmp_path / "t.usdc"
    run_scene(scene, out, device=device, database=database, progress=False)
    paths = PathsSink()
    simulate(scene, [paths], device=device, database=database)
    stage = Usd.Stage.Open(str(out))
    inst = next(UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    for k in (0, 7):
        p = np.asarray(inst.GetPositionsAttr().Get(scene.start_frame + k)) * mpu
        np.testing.assert_allclose(p, paths.position[k], atol=1e-5)
