"""On the farm: frame-chunked tasks (`lightfall run --frame-range`), `lightfall assemble`, and the
jobs of `lightfall job` (docs/design.md §14). A chunked run must read back exactly as one run."""

from __future__ import annotations

import ast
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd  # noqa: E402

from lightfall import __version__  # noqa: E402
from lightfall.cli import main  # noqa: E402
from lightfall.errors import LightfallError  # noqa: E402
from lightfall.output.farm import (  # noqa: E402
    FrameRange,
    assemble,
    chunk_dir,
    chunk_path,
    chunk_problem,
    parse_frame_range,
    seal_chunk,
    stamp_path,
)
from lightfall.output.run import run_scene  # noqa: E402
from lightfall.scene.schema import load_scene  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]

# 40 leaves released over frames 1..15 from 0.4-0.8 m: every body is released by frame 15 and
# they land from frame 20 on, so chunks of 7 and 12 frames cut both a release and a landing
SCENE = """
fluid = "air"
[scene]
name = "farm_test"
fps = 24
frames = 30
seed = 7
[[emitter]]
name = "leaves"
shape = "leaf"
length = 0.06
width = 0.035
thickness = 0.0003
density = 600
count = 40
region = { kind = "box", center = [0.0, 0.0, 0.6], size = [1.0, 1.0, 0.4] }
release = { start = 0.0, end = 0.6 }
[wind]
speed = 1.0
"""


def ranges(scene, chunk: int) -> list[FrameRange]:
    """Chunks of ``chunk`` frames from the scene's start (OpenCue's cut)."""
    return [FrameRange(a, min(a + chunk - 1, scene.end_frame), scene.end_frame)
            for a in range(scene.start_frame, scene.end_frame + 1, chunk)]


def all_values(path: Path, times) -> dict:
    """{attribute path: (its time samples, its value at each time)} of every attribute."""
    stage = Usd.Stage.Open(str(path))
    return {str(a.GetPath()): (a.GetTimeSamples(), [a.Get(t) for t in times])
            for prim in stage.Traverse() for a in prim.GetAttributes()}


def every_time(scene) -> list:
    """The default time and every frame and half frame, half a frame beyond both ends too."""
    return [Usd.TimeCode.Default()] + [t / 2 for t in range(2 * scene.start_frame - 1, 2 * scene.end_frame + 2)]


@pytest.fixture(scope="module")
def farm(tmp_path_factory, device, database):
    """The scene, its one-process run, and a writer of chunks into a folder."""
    folder = tmp_path_factory.mktemp("farm")
    (folder / "farm_test.toml").write_text(SCENE)
    scene = load_scene(folder / "farm_test.toml")
    one = folder / "one.usdc"
    run_scene(scene, one, device=device, progress=False, database=database)

    def task(out: Path, r: FrameRange, sc=None):
        return run_scene(sc or scene, chunk_path(out, r), device=device, progress=False, database=database,
                         frame_range=r, writers=1)

    return scene, one, task


@pytest.fixture(scope="module")
def chunked12(farm, tmp_path_factory):
    """A complete job of 12-frame chunks, to copy and break."""
    scene, _, task = farm
    out = tmp_path_factory.mktemp("job12") / "farm.usdc"
    for r in ranges(scene, 12):
        task(out, r)
    return out


def copy_job(out: Path, to: Path) -> Path:
    shutil.copytree(chunk_dir(out), chunk_dir(to / out.name))
    return to / out.name


@pytest.mark.parametrize("chunk", [7, 12])
def test_chunked_run_is_the_single_run(farm, tmp_path, chunk):
    """Chunk tasks + assemble give every attribute the same time samples and the same value at
    every frame and half frame as one run, across chunk boundaries that fall inside the release
    and inside the landings."""
    scene, one, task = farm
    rs = ranges(scene, chunk)
    stage = Usd.Stage.Open(str(one))
    prim = stage.GetPrimAtPath("/World/leaves")
    release = np.asarray(prim.GetAttribute("lightfall:releaseTime").Get())  # s (bodies wait drawn until then)
    released = {t: int((release <= (t - scene.start_frame) / scene.fps + 1e-9).sum()) for t in range(1, 31)}
    landed = {t: int((np.linalg.norm(np.asarray(prim.GetAttribute("velocities").Get(t)), axis=1) == 0).sum())
              for t in range(16, 31)}  # all released from 15 on: a zero velocity is a body at rest
    cuts = [r.first for r in rs[1:]]
    assert any(0 < released[b - 1] < released[b] < 40 for b in cuts)  # bodies still being released
    assert any(b > 16 and 0 < landed[b - 1] < landed[b] < 40 for b in cuts)  # and landing

    out = tmp_path / "farm.usdc"
    for r in rs:
        summary = task(out, r)
        assert summary["frames"] == r.write_last - r.first + 1
    assert sorted(p.name for p in chunk_dir(out).iterdir()) == sorted(
        n for r in rs for n in (chunk_path(out, r).name, chunk_path(out, r).name + ".stamp"))  # each with its stamp
    summary = assemble(scene, out)
    assert summary["chunks"] == [str(r) for r in rs] and summary["missing"] == []
    times = every_time(scene)
    single, chunked = all_values(one, times), all_values(out, times)
    assert single.keys() == chunked.keys()
    for name in single:
        assert single[name] == chunked[name], name
    assert single["/World/leaves.positions"][0] == list(range(1, 31))
    from lightfall.analysis.reader import validation_errors

    assert validation_errors(out) == []
    # no temporaries: the chunks, the assembly's own folder of links to them, the output
    assembled = Path(summary["assembled_folder"])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["farm.clips.usdc-chunks", assembled.name, "farm.usdc"])
    assert sorted(p.name for p in assembled.iterdir()) == sorted([chunk_path(out, r).name for r in rs] + ["manifest.usda"])


@pytest.mark.slow
def test_chunked_run_with_motion_samples_is_the_single_run(tmp_path, device, database):
    """With 3 motion samples a frame (and accelerations), the chunks' sub-frame samples are those
    of one run: the first frame of a chunk has its early samples (frame - 1/4) from the frames the
    task simulated without writing."""
    (tmp_path / "s.toml").write_text(SCENE + "[output]\nmotion_samples = 3\n")
    scene = load_scene(tmp_path / "s.toml")
    one = tmp_path / "one.usdc"
    run_scene(scene, one, device=device, progress=False, database=database)
    out = tmp_path / "farm.usdc"
    for r in ranges(scene, 7):
        run_scene(scene, chunk_path(out, r), device=device, progress=False, database=database, frame_range=r,
                  writers=1)
    assemble(scene, out)
    times = [t / 4 for t in range(4 * scene.start_frame - 1, 4 * scene.end_frame + 2)]
    single, chunked = all_values(one, times), all_values(out, times)
    assert single.keys() == chunked.keys() and "/World/leaves.accelerations" in single
    for name in single:
        assert single[name] == chunked[name], name
    assert 8 - 0.25 in single["/World/leaves.positions"][0]  # the sub-frame samples are there


def test_a_task_rewrites_only_its_own_chunk(farm, chunked12, tmp_path):
    scene, _, task = farm
    out = copy_job(chunked12, tmp_path)
    rs = ranges(scene, 12)
    before = {r.first: chunk_path(out, r).stat().st_mtime_ns for r in rs}
    time.sleep(0.01)
    task(out, rs[1])
    after = {r.first: chunk_path(out, r).stat().st_mtime_ns for r in rs}
    assert after[rs[1].first] > before[rs[1].first]
    assert {k: v for k, v in after.items() if k != rs[1].first} == {k: v for k, v in before.items() if k != rs[1].first}
    assert all(chunk_problem(chunk_path(out, r), scene, r) is None for r in rs)


def test_assemble_refuses_missing_stale_and_truncated_chunks(farm, chunked12, tmp_path):
    """Each bad chunk is refused in one line naming it, and the output already there stays as it
    was; --partial writes the stage without it and says which frames it lacks."""
    scene, one, task = farm
    out = copy_job(chunked12, tmp_path)
    assemble(scene, out)
    good = out.read_bytes()
    mid = ranges(scene, 12)[1]
    path = chunk_path(out, mid)
    saved = path.read_bytes()

    def refused(match):
        with pytest.raises(LightfallError, match=match) as e:
            assemble(scene, out)
        assert "\n" not in str(e.value)
        assert out.read_bytes() == good
        path.write_bytes(saved)

    path.unlink()
    refused(r"no chunk file of frames 13-24 in .*farm\.clips\.usdc")
    stamp = stamp_path(path)
    sealed = stamp.read_text()
    stamp.unlink()
    refused(r"farm\.0013_0024\.usdc' \(frames 13-24\) has no stamp file 'farm\.0013_0024\.usdc\.stamp'")
    stamp.write_text(sealed)
    path.write_bytes(saved[: len(saved) // 2])
    refused(r"farm\.0013_0024\.usdc' \(frames 13-24\) was altered after its task wrote it")
    flipped = bytearray(saved)  # edited by hand: same size, other bytes
    flipped[len(saved) // 2] ^= 0x01
    path.write_bytes(bytes(flipped))
    refused(r"was altered after its task wrote it \(its content digest differs from its stamp\)")
    path.write_bytes(saved[: len(saved) // 2])
    seal_chunk(path, scene, mid)  # a task that wrote a truncated file (its own digest)
    refused(r"farm\.0013_0024\.usdc' \(frames 13-24\) cannot be read \(truncated")
    stamp.write_text(sealed)
    other = load_scene(one.parent / "farm_test.toml", {"scene.seed": 6})
    task(out, mid, other)
    refused(r"farm\.0013_0024\.usdc' \(frames 13-24\) is stale: written for another scene")
    stamp.write_text(sealed.replace(f'"{__version__}"', '"0.0.1"'))
    refused(rf"is stale: written by lightfall 0\.0\.1, this is {__version__}")
    stamp.write_text(sealed)
    layer = Sdf.Layer.FindOrOpen(str(path))
    layer.Reload(force=True)
    layer.EraseTimeSample(Sdf.Path("/World/leaves.positions"), 20.0)
    layer.Save()
    seal_chunk(path, scene, mid)
    refused(r"is partial: /World/leaves\.positions has no samples at frames 20\.\.20")
    stamp.write_text(sealed)

    # on the command line: exit 2, one line; with --partial the stage lacks those frames
    path.unlink()
    args = ["assemble", str(one.parent / "farm_test.toml"), "-o", str(out)]
    assert main(args) == 2
    assert main(args + ["--partial"]) == 0
    stage = Usd.Stage.Open(str(out))
    assert stage.GetRootLayer().customLayerData["lightfall:missing_frames"] == "13-24"
    positions = stage.GetPrimAtPath("/World/leaves").GetAttribute("positions")
    single_stage = Usd.Stage.Open(str(one))
    single = single_stage.GetPrimAtPath("/World/leaves").GetAttribute("positions")
    assert positions.Get(5) == single.Get(5) and positions.Get(27) == single.Get(27)


def test_resume_skips_only_valid_chunks(farm, chunked12, tmp_path, capsys):
    scene, one, _ = farm
    out = copy_job(chunked12, tmp_path)
    src = str(one.parent / "farm_test.toml")
    first, mid = ranges(scene, 12)[:2]
    chunk_path(out, mid).write_bytes(b"not a crate")
    mtime = chunk_path(out, first).stat().st_mtime_ns
    for r in (first, mid):
        assert main(["run", src, "-o", str(out), "--frame-range", str(r), "--resume", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "farm.0001_0012.usdc: complete and valid for this scene; task skipped" in printed
    assert "wrote " in printed and "farm.0013_0024.usdc" in printed
    assert chunk_path(out, first).stat().st_mtime_ns == mtime
    assert chunk_problem(chunk_path(out, mid), scene, mid) is None


@pytest.mark.parametrize("flags, message", [
    (["--frame-range", "20-40"], "--frame-range: '20-40' is outside the scene or reversed; allowed: A-B (or A) with 1 <= A <= B <= 30"),
    (["--frame-range", "9-3"], "--frame-range: '9-3' is outside"),
    (["--frame-range", "1..4"], "--frame-range: '1..4' is not a frame range"),
    (["--frame-range", "1-4", "--writers", "2"], "--writers: 2 with --frame-range; a task writes one chunk file"),
    (["--resume"], "--resume: only with --frame-range"),
])
def test_bad_task_flags_are_named(farm, tmp_path, capsys, flags, message):
    _, one, _ = farm
    assert main(["run", str(one.parent / "farm_test.toml"), "-o", str(tmp_path / "x.usdc")] + flags) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and "\n" not in err
    assert list(tmp_path.iterdir()) == []


def test_single_frame_range(farm):
    scene = farm[0]
    assert parse_frame_range("30", scene) == FrameRange(30, 30, 30)
    assert parse_frame_range(" 4 - 9 ", scene).write_last == 10


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_killed_task_leaves_no_chunk_and_a_rerun_completes_the_job(farm, chunked12, tmp_path, sig):
    """A task killed while it writes leaves no chunk file (SIGTERM: nothing at all; SIGKILL
    cannot be caught: only its temporary file); assemble refuses the job until the task is
    rerun, and the job's resume then completes it, equal to one run."""
    scene, one, _ = farm
    out = copy_job(chunked12, tmp_path)
    mid = ranges(scene, 12)[1]
    chunk_path(out, mid).unlink()
    cmd = [sys.executable, "-m", "lightfall", "run", str(one.parent / "farm_test.toml"), "-o", str(out),
           "--frame-range", str(mid), "--no-progress", "--device", "cpu"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not any(p.name.startswith(".") for p in chunk_dir(out).iterdir()):  # its temporary file: writing
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)
    proc.send_signal(sig)
    proc.communicate(timeout=60)
    assert not chunk_path(out, mid).exists()
    left = sorted(p.name for p in chunk_dir(out).iterdir() if p.name.startswith("."))
    assert left == [] if sig == signal.SIGTERM else len(left) == 1
    with pytest.raises(LightfallError, match="no chunk file of frames 13-24"):
        assemble(scene, out)
    done = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assemble(scene, out)
    times = every_time(scene)
    assert all_values(out, times) == all_values(one, times)


def openjd(*args, cwd) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).parent / "openjd"
    if not exe.exists():
        pytest.skip("openjd-cli is not installed (the test extra has it)")
    return subprocess.run([str(exe), *args], cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_openjd_bundle_checks_and_runs_to_the_single_run(farm, tmp_path):
    """`lightfall job --format openjd` writes a bundle that `openjd check` accepts and that
    `openjd run --step Assemble --run-dependencies` runs to the same stage as one run (OpenJD
    evens out the chunks: 30 frames in chunks of at most 16 are 1-15 and 16-30); a second run
    skips every chunk."""
    import yaml

    scene, one, _ = farm
    out = tmp_path / "out" / "farm.usdc"
    src = one.parent / "farm_test.toml"
    assert main(["job", str(src), "-o", str(out), "--chunk", "16", "--job-dir", str(tmp_path / "job")]) == 0
    template = tmp_path / "job" / "template.yaml"
    doc = yaml.safe_load(template.read_text())
    assert doc["specificationVersion"] == "jobtemplate-2023-09" and doc["extensions"] == ["TASK_CHUNKING"]
    (chunks, assemble_step) = doc["steps"]
    (frame,) = chunks["parameterSpace"]["taskParameterDefinitions"]
    assert frame["type"] == "CHUNK[INT]" and frame["range"] == "1-30"
    assert assemble_step["dependencies"] == [{"dependsOn": chunks["name"]}]
    assert {p["name"]: p["type"] for p in doc["parameterDefinitions"]}["SceneFile"] == "PATH"
    checked = openjd("check", str(template), cwd=tmp_path)
    assert checked.returncode == 0, checked.stdout + checked.stderr
    ran = openjd("run", str(template), "--step", "Assemble", "--run-dependencies", cwd=tmp_path)
    assert ran.returncode == 0, ran.stdout + ran.stderr
    assert sorted(p.name for p in chunk_dir(out).iterdir()) == ["farm.0001_0015.usdc", "farm.0001_0015.usdc.stamp",
                                                                 "farm.0016_0030.usdc", "farm.0016_0030.usdc.stamp"]
    times = every_time(scene)
    assert all_values(out, times) == all_values(one, times)
    again = openjd("run", str(template), "--step", "Assemble", "--run-dependencies", cwd=tmp_path)
    assert again.returncode == 0 and again.stdout.count("task skipped (--resume)") == 2, again.stdout

    # with one GPU a task asked for, the template still checks
    assert main(["job", str(src), "-o", str(out), "--chunk", "16", "--gpu", "--job-dir", str(tmp_path / "gpu")]) == 0
    gpu = yaml.safe_load((tmp_path / "gpu" / "template.yaml").read_text())
    assert gpu["steps"][0]["hostRequirements"] == {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}
    assert openjd("check", str(tmp_path / "gpu" / "template.yaml"), cwd=tmp_path).returncode == 0


STUB = {
    "outline/__init__.py": '''
class Outline:
    def __init__(self, name, frame_range=None, **args):
        self.name, self.frame_range, self.layers = name, frame_range, []
    def add_layer(self, layer):
        self.layers.append(layer)
''',
    "outline/cuerun.py": "def launch(ol, use_pycuerun=True, **args):\n    raise AssertionError('not launched')\n",
    "outline/layer.py": '''
SYSTEM = []
class Layer:
    def __init__(self, name, **args):
        self.name, self.args, self.depends = name, dict(args), []
    def get_arg(self, key, default=None):
        return self.args.get(key, default)
    def depend_all(self, on_layer):
        self.depends.append(on_layer)
    @staticmethod
    def system(cmd, ignore_error=False, frame=None):
        SYSTEM.append(list(cmd))
class Frame(Layer):
    pass
''',
    "outline/modules/__init__.py": "",
    "outline/modules/shell.py": '''
from outline.layer import Frame
class ShellCommand(Frame):
    def _execute(self, frames):
        self.system(self.get_arg("command"), frame=frames[0])
''',
}


def test_opencue_outline_builds_the_same_two_layers(farm, tmp_path, monkeypatch):
    """The pyoutline script (pyoutline itself is not on PyPI) is valid Python; run against a stub
    of the few pyoutline names it uses (Outline, Layer, ShellCommand, depend_all, system), it
    builds a chunks layer over the scene's frames with the chunk size and one GPU, and an
    assemble layer depending on all of it, and a chunk frame runs the same command as an OpenJD
    task of the same frames."""
    import runpy

    scene, one, _ = farm
    src, out = (one.parent / "farm_test.toml").resolve(), (tmp_path / "farm.usdc").resolve()
    args = ["-o", str(out), "--chunk", "12", "--frames", "30"]
    assert main(["job", str(src), *args, "--format", "opencue", "--gpu", "--job-dir", str(tmp_path / "cue")]) == 0
    assert main(["job", str(src), *args, "--job-dir", str(tmp_path / "jd")]) == 0
    script = (tmp_path / "cue" / "outline.py").read_text()
    ast.parse(script)
    for rel, text in STUB.items():
        (tmp_path / "stub" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / "stub" / rel).write_text(text)
    monkeypatch.syspath_prepend(str(tmp_path / "stub"))
    for name in [n for n in sys.modules if n == "outline" or n.startswith("outline.")]:
        monkeypatch.delitem(sys.modules, name)  # (none: pyoutline is not installed)
    try:
        check_outline(runpy.run_path(str(tmp_path / "cue" / "outline.py"))["build"](), tmp_path, src, out)
    finally:
        for name in [n for n in sys.modules if n == "outline" or n.startswith("outline.")]:
            del sys.modules[name]


def check_outline(ol, tmp_path: Path, src: Path, out: Path) -> None:
    import yaml

    chunks, assemble_layer = ol.layers
    assert (ol.frame_range, chunks.args["range"], chunks.args["chunk"], chunks.args["gpus"]) == ("1-30", "1-30", 12, 1)
    assert assemble_layer.depends == [chunks]
    import outline.layer

    chunks._execute([13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24])
    assemble_layer._execute([1])
    (task, asm) = outline.layer.SYSTEM
    doc = yaml.safe_load((tmp_path / "jd" / "template.yaml").read_text())
    jd_task = doc["steps"][0]["script"]["actions"]["onRun"]["args"]
    jd_asm = doc["steps"][1]["script"]["actions"]["onRun"]["args"]
    values = {"{{Param.SceneFile}}": str(src), "{{Param.OutputFile}}": str(out), "{{Task.Param.Frame}}": "13-24"}
    assert task == [sys.executable] + [values.get(a, a) for a in jd_task]
    assert asm == [sys.executable] + [values.get(a, a) for a in jd_asm]


# ----------------------------------------------------------------------------------------------
# Integrity: stamps that cover the assets' contents and the chunks' own bytes, assemblies that a
# rerun never alters, and every failure in one line (issue reproductions)


@pytest.fixture
def wind_job(tmp_path):
    """A tiny scene reading a wind volume (w.npz) and the run of a task of it."""
    import random

    from benchmarks.fuzz_run import asset_scene, toml_text, write_npz

    job = tmp_path / "job"
    job.mkdir()
    write_npz(job / "w.npz", {"velocity": np.full((3, 3, 3, 3), 1.5), "voxel_size": np.float64(2.0),
                              "origin": np.array([-3.0, -3.0, 0.0])})
    doc = asset_scene("volume", random.Random(1))
    doc["scene"]["frames"] = 6
    (job / "s.toml").write_text(toml_text(doc))

    def cli(*args, folder=None):
        folder = folder or job
        return main([args[0], str(folder / "s.toml"), "-o", str(folder / "out.usdc"), *args[1:]]
                    + (["--device", "cpu", "--no-progress"] if args[0] == "run" else []))

    return job, cli, write_npz


def test_an_asset_edited_between_tasks_makes_the_earlier_chunk_stale(wind_job, capsys):
    job, cli, write_npz = wind_job
    assert cli("run", "--frame-range", "1-3") == 0
    write_npz(job / "w.npz", {"velocity": np.full((3, 3, 3, 3), -4.0), "voxel_size": np.float64(2.0),
                              "origin": np.array([-3.0, -3.0, 0.0])})
    assert cli("run", "--frame-range", "4-6") == 0
    capsys.readouterr()
    assert cli("assemble") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "out.0001_0003.usdc' (frames 1-3) is stale: written for another scene or other asset contents" in line
    assert not (job / "out.usdc").exists()
    assert cli("run", "--frame-range", "1-3", "--resume") == 0  # not "complete and valid": run again
    assert "task skipped" not in capsys.readouterr().out
    assert cli("assemble") == 0


def test_a_rerun_task_never_alters_an_assembled_output(wind_job, capsys):
    job, cli, _ = wind_job
    assert cli("run", "--frame-range", "1-3") == 0 and cli("run", "--frame-range", "4-6") == 0
    assert cli("assemble") == 0
    out = job / "out.usdc"
    times = list(range(1, 7))
    before = (out.read_bytes(), all_values(out, times))
    assert cli("run", "--frame-range", "4-6", "--seed", "99") == 0  # another seed into the same chunk folder
    assert (out.read_bytes(), all_values(out, times)) == before
    capsys.readouterr()
    assert cli("assemble") == 2 and "is stale" in capsys.readouterr().err  # and assemble will not mix them
    assert (out.read_bytes(), all_values(out, times)) == before


def test_a_moved_job_folder_keeps_its_chunks_valid(wind_job, tmp_path):
    job, cli, _ = wind_job
    assert cli("run", "--frame-range", "1-3") == 0 and cli("run", "--frame-range", "4-6") == 0
    moved = tmp_path / "elsewhere" / "job"
    moved.parent.mkdir()
    job.rename(moved)
    assert cli("assemble", folder=moved) == 0
    assert cli("run", "--frame-range", "1-3", "--resume", folder=moved) == 0


def test_assemble_failures_are_one_line_and_keep_the_output(wind_job, monkeypatch, capsys):
    import errno

    from lightfall.output import farm

    job, cli, _ = wind_job
    assert cli("run", "--frame-range", "1-3") == 0 and cli("run", "--frame-range", "4-6") == 0
    assert cli("assemble") == 0
    out = job / "out.usdc"
    good = out.read_bytes()
    listing = sorted(p.name for p in job.iterdir())
    capsys.readouterr()
    assert cli("assemble", "--summary-json", str(job)) == 2  # a folder
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("lightfall: error: --summary-json: ") and "is not a regular file" in line
    assert cli("assemble", "-o", str(job / "w.npz")) == 2
    assert "is an input of this command" in capsys.readouterr().err

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(farm.os, "replace", full)  # the disk filled up
    assert cli("assemble") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "No space left on device" in line and "the output was left as it was" in line
    monkeypatch.undo()
    assert out.read_bytes() == good and sorted(p.name for p in job.iterdir()) == listing


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_a_signal_stops_assemble_with_the_output_as_it_was(wind_job, monkeypatch, capsys, sig, code):
    from lightfall.output import farm

    job, cli, _ = wind_job
    assert cli("run", "--frame-range", "1-3") == 0 and cli("run", "--frame-range", "4-6") == 0
    assert cli("assemble") == 0
    out = job / "out.usdc"
    good = out.read_bytes()
    listing = sorted(p.name for p in job.iterdir())
    original = farm.write_manifest

    def signalled(*a, **kw):
        original(*a, **kw)
        os.kill(os.getpid(), sig)

    monkeypatch.setattr(farm, "write_manifest", signalled)
    assert cli("assemble") == code
    assert "interrupted" in capsys.readouterr().err
    assert out.read_bytes() == good and sorted(p.name for p in job.iterdir()) == listing


def test_job_onto_an_unwritable_folder_is_one_line(wind_job, monkeypatch, capsys):
    import errno
    import pathlib

    job, cli, _ = wind_job

    def read_only(self, *a, **kw):
        raise OSError(errno.EROFS, "Read-only file system", str(self))

    assert cli("job", "--job-dir", str(job / "s.toml" / "bundle")) == 2  # under a file
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("lightfall: error: --job-dir: ")
    monkeypatch.setattr(pathlib.Path, "write_text", read_only)
    assert cli("job", "--job-dir", str(job / "bundle"), "--format", "opencue") == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("lightfall: error: --job-dir: ") and "Read-only file system" in line
    monkeypatch.undo()
    assert [p.name for p in (job / "bundle").iterdir()] == []
    assert cli("job", "--job-dir", str(job / "bundle"), "--format", "opencue") == 0
    assert [p.name for p in (job / "bundle").iterdir()] == ["outline.py"]


@pytest.mark.slow
def test_assemble_onto_a_full_disk_is_one_line(wind_job):
    """A file-size limit (``ulimit -f``: writes fail as on a full disk) stops assemble with one
    line, the output and the folder as they were."""
    import resource

    job, cli, _ = wind_job
    assert cli("run", "--frame-range", "1-3") == 0 and cli("run", "--frame-range", "4-6") == 0
    listing = sorted(p.name for p in job.iterdir())
    r = subprocess.run([sys.executable, "-m", "lightfall", "assemble", str(job / "s.toml"), "-o", str(job / "out.usdc")],
                       cwd=ROOT, capture_output=True, text=True, timeout=120,
                       preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024)))
    err = [line for line in r.stderr.splitlines() if "CUDA" not in line]
    assert r.returncode == 2 and len(err) == 1 and err[0].startswith("lightfall: error: "), r.stderr[-2000:]
    assert "File too large" in err[0]
    assert sorted(p.name for p in job.iterdir()) == listing


def test_a_signal_stops_job_with_nothing_written(wind_job, monkeypatch, capsys):
    from lightfall.cli import job as job_command

    job, cli, _ = wind_job
    original = job_command.yaml.safe_dump

    def signalled(*a, **kw):
        text = original(*a, **kw)
        os.kill(os.getpid(), signal.SIGTERM)
        return text

    monkeypatch.setattr(job_command.yaml, "safe_dump", signalled)
    assert cli("job", "--job-dir", str(job / "bundle")) == 143
    assert "interrupted" in capsys.readouterr().err
    assert not (job / "bundle" / "template.yaml").exists()
    assert [p.name for p in (job / "bundle").iterdir() if p.name.startswith(".")] == []
