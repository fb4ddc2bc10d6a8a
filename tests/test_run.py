"""The main job end to end: bundled scenes -> `lightfall run` -> a valid USD stage that reads
back as the simulator's state; interruptions and bad scenes leave no file and say why."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lightfall.cli import main
from lightfall.errors import LightfallError
from lightfall.output.run import check_memory, run_scene
from lightfall.scene.schema import load_scene, scaled
from lightfall.simulation.build import scene_simulator

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted((ROOT / "scenes").glob("*.toml"))


def small(path, frames=6, bodies=400):
    scene = load_scene(path, {"scene.frames": frames})
    if scene.total_count > bodies:
        scene = scaled(scene, bodies / scene.total_count)
    return scene


def test_every_scene_is_bundled():
    names = {p.stem for p in SCENES}
    assert {"coin_in_water", "paper_in_air", "leaf_in_air", "leaf_in_wind_3ms", "leaf_in_wind_5ms", "tree",
            "confetti_burst", "autumn_forest"} <= names


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_bundled_scene_runs_and_validates(path, tmp_path, device, database):
    from pxr import Usd, UsdGeom

    from lightfall.analysis.reader import validation_errors

    scene = small(path)
    out = tmp_path / f"{path.stem}.usdc"
    summary = run_scene(scene, out, device=device, progress=False, database=database)
    assert out.is_file() and summary["file_bytes"] == out.stat().st_size
    assert validation_errors(out) == []
    stage = Usd.Stage.Open(str(out))
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert UsdGeom.GetStageUpAxis(stage) == scene.up_axis
    assert stage.GetTimeCodesPerSecond() == stage.GetFramesPerSecond() == scene.fps
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (scene.start_frame, scene.end_frame)
    for e in scene.emitters:
        inst = UsdGeom.PointInstancer(stage.GetPrimAtPath(f"/World/{e.name}"))
        assert inst
        for name in ("positions", "orientations", "velocities", "angularVelocities", "invisibleIds", "extent"):
            attr = inst.GetPrim().GetAttribute(name)
            assert attr.HasAuthoredValue(), name
            if name not in ("invisibleIds",):
                assert len(attr.GetTimeSamples()) == scene.frames, name
        for name in ("ids", "protoIndices", "scales", "primvars:displayColor"):
            assert inst.GetPrim().GetAttribute(name).HasAuthoredValue(), name
        assert len(inst.GetPrototypesRel().GetTargets()) >= 1
        pos = np.asarray(inst.GetPositionsAttr().Get(scene.end_frame))
        assert pos.shape == (e.count, 3) and np.all(np.isfinite(pos))


@pytest.mark.parametrize("name, fps", [("tree", None), ("confetti_burst", 480)])
def test_read_back_equals_the_simulator(tmp_path, device, database, name, fps):
    """Positions, orientations, angular velocities and hidden ids read back as simulated; at a
    frame rate where central differences resolve the motion (Omega dt << 1) so do velocities."""
    from pxr import Usd, UsdGeom

    scene = small(ROOT / "scenes" / f"{name}.toml", frames=30, bodies=300)
    if fps:
        scene = load_scene(ROOT / "scenes" / f"{name}.toml", {"scene.frames": 30, "scene.fps": fps, "scene.substeps": 1})
        scene = scaled(scene, 300 / scene.total_count)
    out = tmp_path / f"{name}.usdc"
    run_scene(scene, out, device=device, progress=False, database=database)
    sim = scene_simulator(scene, device=device, database=database)
    frames = [sim.frame_arrays()]
    for _ in range(scene.frames - 1):
        sim.step()
        frames.append(sim.frame_arrays())
    stage = Usd.Stage.Open(str(out))
    instancers = [UsdGeom.PointInstancer(stage.GetPrimAtPath(f"/World/{e.name}")) for e in scene.emitters]

    def read(attr, t):
        return np.concatenate([np.asarray(i.GetPrim().GetAttribute(attr).Get(t), dtype=np.float64) for i in instancers])

    mpu = scene.meters_per_unit
    assert scene.up_axis == "Y"
    for k in (0, 7, 15, 29):
        t = scene.start_frame + k
        f = frames[k]
        pos = read("positions", t) * mpu
        expect = np.column_stack([f.position[:, 0], f.position[:, 2], -f.position[:, 1]])  # z-up -> Y-up
        assert np.allclose(pos, expect, rtol=1e-6, atol=1e-6)
        q = read("orientations", t)  # half precision
        assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=2e-3)
        ang = read("angularVelocities", t)
        w = np.degrees(f.angular_velocity)
        assert np.allclose(ang, np.column_stack([w[:, 0], w[:, 2], -w[:, 1]]), rtol=1e-5, atol=1e-3)
        hidden = set(np.concatenate([np.asarray(i.GetInvisibleIdsAttr().Get(t), dtype=np.int64) for i in instancers]).tolist())
        # bodies wait drawn at their release pose by default; "hidden" emitters hide them until
        # their release time (those released at t = 0 are drawn on the first frame)
        release = read("lightfall:releaseTime", t)
        assert np.all(release[~f.released] >= k / scene.fps - 1e-6) and np.all(release[f.released] <= k / scene.fps)
        waits = np.concatenate([np.full(e.count, e.before_release == "hidden") for e in scene.emitters])
        assert hidden == set(scene.body_ids[waits & (release > k / scene.fps + 1e-6)].tolist())
    if not fps:
        return
    # velocities (units/s) agree with central differences of the positions: the difference is
    # the O((Omega dt)^2) error of the central difference, a small fraction of the speed
    errors, speeds = [], []
    for k in range(5, 28):
        p0, p2 = (read("positions", scene.start_frame + j) for j in (k - 1, k + 1))
        v1 = read("velocities", scene.start_frame + k)
        moving = frames[k - 1].released & ~frames[k + 1].landed
        central = (p2 - p0) * scene.fps / 2
        errors.append(np.linalg.norm(v1 - central, axis=1)[moving])
        speeds.append(np.linalg.norm(central, axis=1)[moving])
    errors, speeds = np.concatenate(errors), np.concatenate(speeds)
    assert np.median(errors / speeds) < 0.02
    assert np.percentile(errors / speeds, 95) < 0.1


def test_run_cli_summary_and_json(tmp_path, capsys):
    out = tmp_path / "coin.usda"
    js = tmp_path / "summary.json"
    code = main(["run", str(ROOT / "scenes" / "coin_in_water.toml"), "-o", str(out), "--frames", "5",
                 "--device", "cpu", "--format", "usda", "--summary-json", str(js), "--no-progress"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "body-frames/s" in captured.out and "wrote" in captured.out
    summary = json.loads(js.read_text())
    assert summary["bodies"] == 1 and summary["frames"] == 5 and summary["file_bytes"] > 0
    assert out.read_text().startswith("#usda")


@pytest.mark.parametrize("samples", [1, 3])
def test_parallel_writers_give_the_same_animation(tmp_path, capsys, samples):
    """`--writers 2` (value clips of 3 frames) reads back as the one-file run at every time
    code, the motion samples across the shutter (frame -1/4, +1/4) included."""
    from pxr import Usd, UsdGeom

    scene = ROOT / "scenes" / "confetti_burst.toml"
    outs = []
    for writers in (1, 2):
        out = tmp_path / f"w{writers}" / "confetti.usdc"
        js = tmp_path / f"w{writers}.json"
        code = main(["run", str(scene), "-o", str(out), "--frames", "8", "--device", "cpu", "--count-scale", "0.002",
                     "--writers", str(writers), "--frames-per-clip", "3", "--summary-json", str(js), "--no-progress",
                     "--motion-samples", str(samples)])
        assert code == 0, capsys.readouterr().err
        summary = json.loads(js.read_text())
        assert summary["writers"] == writers and summary["usd_write"]["writers"] == writers
        files = [out] + (sorted(Path(summary["clip_folder"]).iterdir()) if writers > 1 else [])
        assert summary["file_bytes"] == sum(p.stat().st_size for p in files)
        outs.append(Usd.Stage.Open(str(out)))
    (folder,) = (tmp_path / "w2").glob("confetti.clips.*")
    assert sorted(p.name for p in folder.iterdir()) == [
        "confetti.0000.usdc", "confetti.0001.usdc", "confetti.0002.usdc", "manifest.usda"]
    codes = sorted(f + o for f in range(1, 9) for o in ((0.0,) if samples == 1 else (-0.25, 0.0, 0.25)))
    names = ("positions", "orientations", "velocities", "invisibleIds", "extent") + (
        ("accelerations",) if samples > 1 else ())
    instancers = [p for p in outs[0].GetPrimAtPath("/World").GetChildren() if p.IsA(UsdGeom.PointInstancer)]
    assert len(instancers) == 3
    for prim in instancers:
        other = outs[1].GetPrimAtPath(prim.GetPath())
        for name in names:
            a, b = prim.GetAttribute(name), other.GetAttribute(name)
            assert a.GetTimeSamples() == b.GetTimeSamples() == codes, name
            assert all(a.Get(t) == b.Get(t) for t in codes + [4.1, 6.9]), name
    assert "2 writer processes" in capsys.readouterr().out


def test_fault_in_the_writer_leaves_nothing(tmp_path, device, database):
    scene = small(ROOT / "scenes" / "tree.toml", frames=20)
    out = tmp_path / "tree.usdc"
    out.write_bytes(b"precious")

    def fault(writer, k):
        if k == 10:
            raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        run_scene(scene, out, device=device, progress=False, database=database, writer_hook=fault)
    assert out.read_bytes() == b"precious"
    assert [p.name for p in tmp_path.iterdir()] == ["tree.usdc"]


def test_memory_refused_before_allocation(monkeypatch):
    import warp as wp

    monkeypatch.setattr(os, "sysconf", lambda name: {"SC_AVPHYS_PAGES": 1 << 18, "SC_PAGE_SIZE": 4096}[name])
    with pytest.raises(LightfallError, match=r"bodies: 10000000 bodies need about .* GiB of host memory, 1.00 GiB is free; at most about \d+ bodies fit"):
        check_memory(10_000_000, wp.get_device("cpu"))
    check_memory(100_000, wp.get_device("cpu"))
    # parallel writers hold a ring of frames: the same bodies need more host memory, and the
    # message says what to lower
    monkeypatch.setattr(os, "sysconf", lambda name: {"SC_AVPHYS_PAGES": 1 << 20, "SC_PAGE_SIZE": 4096}[name])
    check_memory(1_000_000, wp.get_device("cpu"))
    with pytest.raises(LightfallError, match=r"4.00 GiB is free; at most about \d+ bodies fit .*fewer --writers"):
        check_memory(1_000_000, wp.get_device("cpu"), writers=12, frames_per_clip=8)


@pytest.mark.slow
@pytest.mark.parametrize("sig, writers", [(signal.SIGINT, 1), (signal.SIGTERM, 1), (signal.SIGINT, 2), (signal.SIGHUP, 1),
                                         (signal.SIGHUP, 2)])
def test_signal_mid_run_leaves_no_file(tmp_path, sig, writers):
    out = tmp_path / "big.usdc"
    out.write_bytes(b"old")
    proc = subprocess.Popen([sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / "confetti_burst.toml"),
                             "-o", str(out), "--frames", "3000", "--count-scale", "0.1", "--device", "cpu", "--no-progress",
                             "--writers", str(writers)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(p.name.startswith(".big.usdc") for p in tmp_path.iterdir()):
        time.sleep(0.2)
    time.sleep(1.0)  # some frames written
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err[-3000:]  # the command's own exit, not a death by the signal
    assert "interrupted" in err and "nothing was written" in err and "Traceback" not in err
    assert out.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["big.usdc"]


def test_bad_scene_gives_the_validation_message(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[scene]\nfps = 24\nframes = 5\n\n[[emitter]]\nshape = "disk"\ndiameter = 0.02\n'
                   'thickness = -0.0003\ndensity = 2700\ncount = 3\ncolour = [1, 0, 0]\n'
                   'region = { kind = "point", center = [0, 0, 1] }\n')
    code = main(["run", str(bad), "-o", str(tmp_path / "x.usdc"), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert "emitter[0].thickness: -0.0003 must be in 1e-06 .. 10 m" in err
    assert "did you mean 'color'" in err
    assert "Traceback" not in err and not (tmp_path / "x.usdc").exists()


def test_preview_of_a_scene_and_of_its_usd(tmp_path, capsys):
    scene = ROOT / "scenes" / "leaf_in_wind_3ms.toml"
    usd = tmp_path / "leaf.usdc"
    assert main(["run", str(scene), "-o", str(usd), "--frames", "24", "--device", "cpu", "--no-progress"]) == 0
    for src, png in ((scene, tmp_path / "scene.png"), (usd, tmp_path / "usd.png")):
        code = main(["preview", str(src), "-o", str(png), "--frames", "24", "--device", "cpu"])
        assert code == 0, capsys.readouterr().err
        data = png.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 30_000
    bad = tmp_path / "bad.usda"
    bad.write_text("not usd")
    assert main(["preview", str(bad), "-o", str(tmp_path / "x.png")]) == 2
    assert "could not be opened as USD" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--writers", "0"], "tree.toml: output.writers: 0 must be in 1 .. 64 (given as --writers)\n"),
    (["--writers", "65"], "tree.toml: output.writers: 65 must be in 1 .. 64 (given as --writers)\n"),
    (["--writers", "2", "--frames-per-clip", "0"], "tree.toml: output.frames_per_clip: 0 must be in 1 .. 10000 (given as "
                                                   "--frames-per-clip)\n"),
    (["--frames", "0"], "tree.toml: scene.frames: 0 must be in 1 .. 10000000 (given as --frames)\n"),
    (["--seed", "-3"], "tree.toml: scene.seed: -3 must be in 0 .. 9223372036854775807 (given as --seed)\n")])
def test_bad_writer_flags_are_named(tmp_path, capsys, flags, message):
    code = main(["run", str(ROOT / "scenes" / "tree.toml"), "-o", str(tmp_path / "x.usdc"), "--no-progress", *flags])
    err = capsys.readouterr().err
    assert code == 2 and message in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("cores", [1, 8])
def test_run_beside_gives_both_results_and_the_background_error(monkeypatch, cores):
    """The set-up's two blocks (the wind's synthesis beside the model): both results in order,
    at once on a host of many cores (the background on another thread) or in turn on few; an
    error of the background is raised (after the foreground ended, when they ran at once)."""
    import threading

    from lightfall import threads

    monkeypatch.setattr(threads, "available_cores", lambda: cores)
    where = {}

    def background():
        where["background"] = threading.current_thread() is threading.main_thread()
        return "wind"

    assert threads.run_beside(background, lambda: "model") == ("wind", "model")
    assert where["background"] is (cores < threads.BESIDE_MIN_CORES)
    done = []

    def fails():
        raise LightfallError("wind: failed")

    with pytest.raises(LightfallError, match="wind: failed"):
        threads.run_beside(fails, lambda: done.append(True))
    assert done == ([True] if cores >= threads.BESIDE_MIN_CORES else [])


def test_setup_pools_take_at_most_setup_threads(monkeypatch):
    """On a host of many cores a pool of the set-up's blocks takes at most SETUP_THREADS threads
    (more only contend for the GIL between numpy's loops), on a host of few one a core, and the
    blocks give what one thread gives."""
    import threading

    from lightfall import streams, threads

    n, block = 40_000, 1_000
    for cores, most in ((64, threads.SETUP_THREADS), (2, 2), (1, 1)):
        monkeypatch.setattr(threads, "available_cores", lambda cores=cores: cores)
        assert threads.setup_workers(n // block) == most and threads.setup_workers(1) == 1
        names, out = set(), np.empty(n)

        def fill(a, b):
            names.add(threading.current_thread().name)
            out[a:b] = streams.uniform(7, np.arange(a, b), 3)

        streams.for_blocks(fill, n, block)
        assert 1 <= len(names) <= most
        np.testing.assert_array_equal(out, streams.uniform(7, np.arange(n), 3))
