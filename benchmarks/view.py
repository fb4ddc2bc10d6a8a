"""The live view (``lightfall view``, docs/design.md §15): R, the frames simulated and sent to the
page per second of wall time (from the first frame shown; the view never goes faster than the
scene's fps), with a browser on the page where Debian's chromium is installed (headless, software
WebGL on the same CPU: the worst case for the simulator's share of it), and the latency of a
control change: from the seed's (or the wind speed's) change to the first frame of the
restarted simulation sent to the page."""

from __future__ import annotations

import shutil
import subprocess
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _browser(url: str):
    """A headless chromium on the page, or None without one."""
    exe = shutil.which("chromium")
    if exe is None:
        return None
    return subprocess.Popen([exe, "--headless=new", "--no-sandbox", "--enable-unsafe-swiftshader",
                             "--use-angle=swiftshader", "--window-size=900,600", url],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run(device="cpu", scene: str = "tree", count_scale: float = 5.0, seconds: float = 30.0, restarts: int = 5,
        fps: float | None = None, browser: bool = True, repeat: int | None = None) -> list[dict]:
    """One view of ``scene`` for ``seconds``: the first half plain, then ``restarts`` seed changes
    over a quarter and as many wind speed changes over the last (the wind's synthesis is part of
    those restarts), with ``fps`` overriding the scene's."""
    from lightfall.analysis.view import LiveView, Page

    page = Page(host="127.0.0.1", port=0)
    over = {"scene.fps": fps} if fps else {}
    proc = _browser(page.url) if browser else None
    try:
        view = LiveView(ROOT / "scenes" / f"{scene}.toml", page, device=device, count_scale=count_scale,
                        overrides=over, duration=seconds / 2)
        plain = view.run()  # the first half: no restart, the figure R
        seed = view.controls.seed
        restarted = {}
        for control, values in (("seed", [seed + k + 1 for k in range(restarts)]),
                                ("wind_speed", [1.0 + 0.5 * k for k in range(restarts)])):
            view.duration = seconds / 4  # then a quarter each: seed changes, wind speed changes
            timers = [threading.Timer(1.0 + k * (seconds / 4 - 2.0) / restarts, view.change, kwargs={control: x})
                      for k, x in enumerate(values)]
            for t in timers:
                t.start()
            restarted[control] = view.run()
            for t in timers:
                t.cancel()
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
        page.stop()
    where = "headless chromium on the page" if proc is not None else "no browser on the page"
    n = plain["bodies"]
    stem = f"view.{scene}.{n}" + (f".fps{fps:g}" if fps else "")
    rows = [{"name": stem, "metric": "frames_per_s", "value": plain["frames_per_s"], "min": plain["frames_per_s"],
             "median": plain["frames_per_s"], "max": plain["frames_per_s"], "frames": plain["frames"], "bodies": n,
             "note": f"{where}; the scene's fps {fps or 'its own'}"}]
    for control, summary in restarted.items():
        lat = sorted(summary["restart_latency_s"]) or [float("nan")]
        rows.append({"name": f"{stem}.restart_{control}", "metric": "latency_s", "value": lat[len(lat) // 2],
                     "min": lat[0], "median": lat[len(lat) // 2], "max": lat[-1], "samples": lat,
                     "note": f"{control} change to the restarted simulation's first frame sent"})
    return rows


if __name__ == "__main__":
    for row in run():
        print(row)
