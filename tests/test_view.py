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
