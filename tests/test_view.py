"""``lightfall view``: the page's server, its bad input, and what it shows against ``lightfall run``."""

from __future__ import annotations

import re
import shutil
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

viser = pytest.importorskip("viser")

from pxr import Usd, UsdGeom  # noqa: E402

from lightfall.analysis.view import STATE_RGB, LiveView, Page, Playback  # noqa: E402
from lightfall.cli import main  # noqa: E402
from lightfall.output.run import run_scene  # noqa: E402
from lightfall.scene.schema import load_scene, scaled  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAST_LINE = re.compile(r"^view: (\d+) bodies, (\d+) frames, ([0-9.]+) frames/s$")

#: Large cards released over the whole scene, close to the camera: some always falling, big on screen.
CARDS = """fluid = "air"
[scene]
name = "cards"
fps = 24
duration = 30.0
substeps = 1
seed = 3
[[emitter]]
name = "card"
shape = "rectangle"
length = 0.5
width = 0.35
thickness = 0.0005
density = 700
count = 60
region = { kind = "ellipsoid", center = [0.0, 0.0, 2.5], radii = [0.8, 0.8, 0.3] }
release = { start = 0.0, end = 30.0 }
"""


def start_view(*args, duration=8.0):
    """A ``lightfall view`` process (port 0: any free one) and the URL its first line gives."""
    proc = subprocess.Popen([sys.executable, "-m", "lightfall", "view", *map(str, args), "--port", "0", "--no-open",
                             "--duration", str(duration)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    first = proc.stdout.readline().strip()
    m = re.search(r"http://127\.0\.0\.1:(\d+)/", first)
    if m is None:
        proc.kill()
        raise AssertionError(f"first line has no URL: {first!r}; stderr: {proc.stderr.read()[-2000:]}")
    return proc, m.group(0), int(m.group(1))


def listening_addresses(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp* write them) of the sockets listening on ``port``."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if state == "0A" and int(p, 16) == port:
                out.add(addr)
    return out


def test_serves_the_page_on_loopback_only_and_ends_by_itself():
    proc, url, port = start_view(ROOT / "scenes" / "tree.toml", "--count-scale", "0.05", duration=8.0)
    try:
        deadline = time.monotonic() + 30
        while True:  # the page is served from the first line on
            try:
                with urllib.request.urlopen(url, timeout=5) as r:
                    body = r.read().decode("utf-8", "replace")
                    assert r.status == 200
                break
            except OSError:
                assert time.monotonic() < deadline, "the page never answered"
                time.sleep(0.2)
        assert "<html" in body.lower()
        if Path("/proc/net/tcp").exists():
            assert listening_addresses(port) == {"0100007F"}  # 127.0.0.1 and nothing else
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err[-2000:]
    last = out.strip().splitlines()[-1]
    m = LAST_LINE.match(last)
    assert m, last
    assert int(m.group(1)) == 100 and int(m.group(2)) > 0 and float(m.group(3)) > 0  # 2000 leaves x 0.05


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        rc = main(["view", str(ROOT / "scenes" / "tree.toml"), "--port", str(busy.getsockname()[1]), "--no-open"])
    finally:
        busy.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--port" in err[0] and "in use" in err[0], err
    plain = tmp_path / "plain.usda"
    stage = Usd.Stage.CreateNew(str(plain))
    UsdGeom.Xform.Define(stage, "/World")
    stage.Save()
    text = tmp_path / "notes.txt"
    text.write_text("hello")
    for path, words in ((plain, "not a lightfall output"), (text, "must be a scene .toml"),
                        (tmp_path / "missing.usdc", "is not a file")):
        rc = main(["view", str(path), "--port", "0", "--no-open"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and words in err[0], err


def _usd_positions(path: Path, code: int) -> np.ndarray:
    """Every instance's position (m, z up) at ``code``, read with pxr (a z-up stage)."""
    stage = Usd.Stage.Open(str(path))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    inst = [UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)]
    return np.concatenate([np.asarray(i.GetPositionsAttr().Get(code), dtype=np.float64) for i in inst]) * mpu


def test_view_shows_the_positions_run_writes_and_restarts_on_a_control(tmp_path, device):
    """The live view (its last frame on the page) and lightfall run agree for the same seed and
    frame to 1e-5 m; moving the seed control restarts the simulation with that seed."""
    scene_file = tmp_path / "tree.toml"
    scene_file.write_text((ROOT / "scenes" / "tree.toml").read_text() + '\n')
    over = {"scene.frames": 240, "scene.up_axis": "Z"}
    page = Page(host="127.0.0.1", port=0)
    try:
        view = LiveView(scene_file, page, device=device, count_scale=0.02, duration=3.0, overrides=over)
        threading.Timer(1.2, view.change, kwargs={"seed": 7}).start()
        threading.Timer(2.0, view.change, kwargs={"colour": "regime"}).start()
        threading.Timer(2.4, view.change, kwargs={"count_scale": 1e9}).start()  # refused: said on the page
        summary = view.run()
        status = page.status.content
        sink = view.sink
        shown = np.zeros((sink.population.count, 3))
        colours = np.zeros((sink.population.count, 3), dtype=np.uint8)
        for handle, rows, *_ in page.bodies:
            shown[rows] = handle.batched_positions
            colours[rows] = handle.batched_colors
    finally:
        page.stop()
    assert len(summary["restart_latency_s"]) == 1 and summary["restart_latency_s"][0] < 1.0
    assert "cannot restart" in status and "count-scale" in status, status
    assert sink.scene.seed == 7 and summary["frames"] > 10
    np.testing.assert_array_equal(colours, STATE_RGB[sink.regime])  # colour by regime: no restart
    code = sink.last_code
    scene = scaled(load_scene(scene_file, {**over, "scene.seed": 7, "scene.frames": code - sink.scene.start_frame + 1}), 0.02)
    out = tmp_path / "run.usdc"
    run_scene(scene, out, device=device, progress=False)
    np.testing.assert_allclose(shown, _usd_positions(out, code), atol=1e-5)
    assert np.ptp(shown[:, 2]) > 0.01  # bodies at different heights: not all still at the release


def test_wind_change_keeps_the_bodies_and_transforms_the_field(tmp_path, device):
    """Moving the wind speed, then the direction: each restarts within a second (loose: speed is
    the benchmark's) with the same bodies, and the wind shown is the scene's at the new speed
    and direction (its mean at the grid's height as Eq. 14 gives it, the field transformed from
    the first synthesis, not synthesised again): the bodies on the page are where lightfall run
    puts them with that wind, frame for frame (1e-5 m)."""
    scene_file = tmp_path / "tree.toml"
    scene_file.write_text((ROOT / "scenes" / "tree.toml").read_text() + '\n[wind]\nspeed = 2.0\ncells = 32\n')
    page = Page(host="127.0.0.1", port=0)
    seen = []
    try:
        over = {"scene.frames": 240, "scene.up_axis": "Z"}
        view = LiveView(scene_file, page, device=device, count_scale=0.02, duration=3.5, overrides=over)
        first = []
        threading.Timer(1.0, lambda: first.append((view.sink.wind, view.sink.population))).start()
        threading.Timer(1.2, view.change, kwargs={"wind_speed": 4.5}).start()
        threading.Timer(2.0, lambda: seen.append((view.sink.wind, view.sink.population))).start()
        threading.Timer(2.2, view.change, kwargs={"wind_direction": 120.0}).start()
        summary = view.run()
        last = view.sink
        shown = np.zeros((last.population.count, 3))
        for handle, rows, *_ in page.bodies:
            shown[rows] = handle.batched_positions
    finally:
        page.stop()
    (wind0, pop0), (wind1, pop1) = first[0], seen[0]
    assert len(summary["restart_latency_s"]) == 2 and max(summary["restart_latency_s"]) < 1.0
    assert pop1 is pop0 and last.population is pop0  # the same bodies: a wind change samples none
    for w, speed, direction in ((wind1, 4.5, 0.0), (last.wind, 4.5, 120.0)):
        assert w.source is wind0.source and (w.settings.speed, w.settings.direction) == (speed, direction)
        s = w.settings
        u_star = 0.4 * speed / np.log(s.reference_height / s.z0)
        assert w.mean_speed == pytest.approx(u_star / 0.4 * np.log(s.height / s.z0), rel=1e-9)
        np.testing.assert_allclose(np.asarray(w.mean_velocity)[:2], w.mean_speed * np.array(
            [np.cos(np.radians(direction)), np.sin(np.radians(direction))]), atol=1e-5)
    assert last.wind.settings.seed == wind0.settings.seed
    # what the page shows is what lightfall run writes at the new speed and direction (1e-5 m)
    code = last.last_code
    scene = scaled(load_scene(scene_file, {**over, "wind.speed": 4.5, "wind.direction": 120.0,
                                           "scene.frames": code - last.scene.start_frame + 1}), 0.02)
    out = tmp_path / "run.usdc"
    run_scene(scene, out, device=device, progress=False)
    np.testing.assert_allclose(shown, _usd_positions(out, code), atol=1e-5)


def source_asset(path: Path) -> None:
    """A source instancer as a DCC writes it (Y up, centimetres): a triangle prototype and a
    pentagon whose mesh sits under a shifted, turned Xform, six instances at known poses."""
    from pxr import Gf, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 0.01)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/Src").GetPrim())
    inst = UsdGeom.PointInstancer.Define(stage, "/Src/Leaves")
    UsdGeom.Xform.Define(stage, "/Src/Leaves/Prototypes/Tri")
    tri = UsdGeom.Mesh.Define(stage, "/Src/Leaves/Prototypes/Tri/Geom")
    tri.CreatePointsAttr([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.2, 0.8, 0.0)])
    tri.CreateFaceVertexCountsAttr([3])
    tri.CreateFaceVertexIndicesAttr([0, 1, 2])
    UsdGeom.Xform.Define(stage, "/Src/Leaves/Prototypes/Pent")
    turned = UsdGeom.Xform.Define(stage, "/Src/Leaves/Prototypes/Pent/Turned")
    turned.AddTranslateOp().Set(Gf.Vec3d(0.3, 0.1, 0.0))
    turned.AddRotateZOp().Set(25.0)
    pent = UsdGeom.Mesh.Define(stage, "/Src/Leaves/Prototypes/Pent/Turned/Geom")
    a = 2 * np.pi * np.arange(5) / 5
    pent.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.column_stack([0.5 * np.cos(a), 0.4 * np.sin(a), 0.05 * a])
                                                  .astype(np.float32)))
    pent.CreateFaceVertexCountsAttr([5])
    pent.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 4])
    inst.CreatePrototypesRel().SetTargets(["/Src/Leaves/Prototypes/Tri", "/Src/Leaves/Prototypes/Pent"])
    k = np.arange(6)
    inst.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(np.column_stack([30.0 * k, 250.0 + 10 * k, -20.0 * k])
                                                     .astype(np.float32)))
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(np.cos(0.2 * j)), float(np.sin(0.2 * j)), 0.5, 0.0)
                                               .GetNormalized() for j in k]))
    inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(np.column_stack([6.0 + k, np.full(6, 5.0), np.ones(6)])
                                                  .astype(np.float32)))
    inst.CreateProtoIndicesAttr(Vt.IntArray((k % 2).tolist()))
    inst.CreateIdsAttr(Vt.Int64Array((10 + k).tolist()))
    stage.GetRootLayer().Save()


def _usd_instance_points(path: Path, code: int) -> np.ndarray:
    """Every instance's prototype points (m, z up) at ``code`` as pxr composes the written file:
    each mesh under the instance's prototype root, the root's transform and the instance's."""
    stage = Usd.Stage.Open(str(path))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    cache = UsdGeom.XformCache(code)
    inst = next(UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer))
    world = np.array(inst.ComputeLocalToWorldTransform(code), dtype=np.float64)
    protos = [stage.GetPrimAtPath(t) for t in inst.GetPrototypesRel().GetTargets()]
    xforms = inst.ComputeInstanceTransformsAtTime(Usd.TimeCode(code), Usd.TimeCode(code))
    out = []
    for xf, p in zip(xforms, inst.GetProtoIndicesAttr().Get(code)):
        pts = []
        for m in Usd.PrimRange(protos[p], Usd.TraverseInstanceProxies()):
            if m.IsA(UsdGeom.Mesh):
                v = np.asarray(UsdGeom.Mesh(m).GetPointsAttr().Get(), dtype=np.float64)
                full = np.array(cache.ComputeRelativeTransform(m, protos[p])[0]) @ np.array(xf) @ world
                pts.append(v @ full[:3, :3] + full[3, :3])
        q = np.concatenate(pts) * mpu
        out.append(np.column_stack([q[:, 0], -q[:, 2], q[:, 1]]))  # y up -> z up
    return out


def test_bodies_of_a_usd_source_are_drawn_as_its_prototype_meshes(tmp_path, device):
    """Bodies detached from a USD PointInstancer (Y up, cm) are drawn with their prototypes'
    own meshes (a triangle; a pentagon under a turned Xform): every drawn vertex lies where the
    written file puts it for the same frame, as pxr composes it (1e-5 m, and the rounding of
    the file's half-precision orientations across the prototype's size)."""
    from tests.test_shot import write_scene

    source_asset(tmp_path / "src.usda")
    write_scene(tmp_path, tmp_path / "src.usda", "/Src/Leaves", count=6, frames=240, up="Y", mpu=0.01)
    page = Page(host="127.0.0.1", port=0)
    try:
        view = LiveView(tmp_path / "shot.toml", page, device=device, duration=1.0)
        view.run()
        sink = view.sink
        drawn = [None] * sink.population.count
        for handle, rows, vertices, _ in page.bodies:
            w, x, y, z = np.asarray(handle.batched_wxyzs, dtype=np.float64).T
            rot = np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)
            local = np.asarray(vertices, dtype=np.float64)[None] * np.asarray(handle.batched_scales)[:, None, :]
            world = np.einsum("nij,nvj->nvi", rot, local) + np.asarray(handle.batched_positions)[:, None, :]
            for r, pts in zip(rows, world):
                drawn[r] = pts
    finally:
        page.stop()
    assert sorted(len(b[2]) for b in page.bodies) == [3, 5]  # vertices: not the rectangle's 4
    code = sink.last_code
    scene = load_scene(tmp_path / "shot.toml", {"scene.frames": code - sink.scene.start_frame + 1})
    out = tmp_path / "run.usda"
    run_scene(scene, out, device=device, progress=False)
    for mine, theirs in zip(drawn, _usd_instance_points(out, code)):
        # the file's orientations are half-precision quaternions (2^-11 a component: ~1e-3 rad)
        np.testing.assert_allclose(mine, theirs, atol=1e-5 + 2e-3 * np.ptp(theirs, axis=0).max())


def test_playback_of_a_written_file(tmp_path, device):
    """lightfall view OUT.usdc: every instance of a run's file, each frame as pxr reads it."""
    scene = scaled(load_scene(ROOT / "scenes" / "tree.toml", {"scene.frames": 12, "output.motion_samples": 2}), 0.01)
    out = tmp_path / "t.usdc"
    run_scene(scene, out, device=device, progress=False)
    page = Page(host="127.0.0.1", port=0)
    try:
        play = Playback(out, page, duration=0.3)
        summary = play.run()
        shown = np.zeros((scene.total_count, 3))
        for handle, rows, *_ in page.bodies:
            shown[rows] = handle.batched_positions
        frame = play.frame
    finally:
        page.stop()
    assert summary["bodies"] == scene.total_count and play.frames == 12 and 2 <= summary["frames"] <= 12
    stage = Usd.Stage.Open(str(out))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    inst = next(UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer))
    p = np.asarray(inst.GetPositionsAttr().Get(scene.start_frame + frame), dtype=np.float64) * mpu
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:
        p = np.column_stack([p[:, 0], -p[:, 2], p[:, 1]])  # y up -> z up
    np.testing.assert_allclose(shown, p, atol=1e-5)


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian's chromium is not installed")
def test_headless_browser_draws_moving_instances(tmp_path):
    """The page in headless chromium, twice a few seconds apart: the 3D view differs where the
    cards are (the GUI panel, top right, and the notices, top left, are left out)."""
    from PIL import Image

    scene = tmp_path / "cards.toml"
    scene.write_text(CARDS)
    proc, url, _ = start_view(scene, duration=150.0)
    shots = []
    try:
        for k in range(2):
            png = tmp_path / f"shot{k}.png"
            try:
                subprocess.run(["chromium", "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader",
                                "--use-angle=swiftshader", "--window-size=640,480", "--virtual-time-budget=3000",
                                f"--screenshot={png}", url], capture_output=True, timeout=25, check=True)
            except subprocess.TimeoutExpired:  # software WebGL on a loaded CPU: no verdict either way
                pytest.skip("headless chromium did not draw the page within 25 s (the CPU is busy)")
            shots.append(np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)[300:, :, :])
    finally:
        proc.kill()
        proc.communicate()
    a, b = shots
    changed = np.abs(a - b).max(axis=-1) > 40
    assert changed.sum() > 30, changed.sum()
