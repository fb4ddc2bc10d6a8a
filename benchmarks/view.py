"""The live view (``lightfall view``, docs/design.md §15): R, the frames simulated and sent to the
page per second of wall time (from the first frame shown; the view never goes faster than the
scene's fps), with a browser on the page where Debian's chromium is installed (headless, software
WebGL on the same CPU: the worst case for the simulator's share of it), and the latency of a
control change: from the seed's (or the wind's) change to the first frame of the
restarted simulation sent to the page (a wind speed or direction change transforms the
wind's field; the first switch from still air synthesises it)."""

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


def _changes(view, control: str, values: list, seconds: float, first: float = 1.0) -> dict:
    """``values`` of ``control`` set over ``seconds`` of the view (the first after ``first`` s,
    then evenly, each given time to show its first frame): the view's summary."""
    view.duration = seconds
    timers = [threading.Timer(first + k * (seconds - first - 1.0) / len(values), view.change, kwargs={control: x})
              for k, x in enumerate(values)]
    for t in timers:
        t.start()
    try:
        return view.run()
    finally:
        for t in timers:
            t.cancel()


def run(device="cpu", scene: str = "tree", count_scale: float = 5.0, seconds: float = 30.0, restarts: int = 5,
        fps: float | None = None, browser: bool = True, repeat: int | None = None) -> list[dict]:
    """One view of ``scene`` for ``seconds``: the first half plain, then ``restarts`` seed
    changes over a quarter; then (on a scene in still air) the wind switched on 4 s after the
    last seed change (the view synthesises that wind in the background after 2 s of a seed),
    and ``restarts`` wind speed changes and as many direction changes over a quarter each (the
    field transformed, not synthesised again); ``fps`` overrides the scene's."""
    from lightfall.analysis.view import LiveView, Page

    page = Page(host="127.0.0.1", port=0)
    over = {"scene.fps": fps} if fps else {}
    proc = _browser(page.url) if browser else None
    try:
        view = LiveView(ROOT / "scenes" / f"{scene}.toml", page, device=device, count_scale=count_scale,
                        overrides=over, duration=seconds / 2)
        plain = view.run()  # the first half: no restart, the figure R
        c = view.controls
        restarted = {"seed": _changes(view, "seed", [c.seed + k + 1 for k in range(restarts)], seconds / 4)}
        if c.wind_speed == 0.0:
            # after 4 s at one seed: the wind the control switches on was synthesised meanwhile
            restarted["wind_on"] = _changes(view, "wind_speed", [2.0], 6.0, first=4.0)
        speed = c.wind_speed
        restarted["wind_speed"] = _changes(view, "wind_speed", [speed + 0.5 * (k + 1) for k in range(restarts)],
                                           seconds / 4)
        direction = c.wind_direction
        restarted["wind_direction"] = _changes(view, "wind_direction",
                                               [direction + 30.0 * (k + 1) for k in range(restarts)], seconds / 4)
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
    what = {"seed": "seed change", "wind_on": "wind speed 0 -> 2 m/s (the field synthesised in the background)",
            "wind_speed": "wind speed change (the field rescaled)",
            "wind_direction": "wind direction change (the field rotated)"}
    for control, summary in restarted.items():
        lat = sorted(summary["restart_latency_s"]) or [float("nan")]
        rows.append({"name": f"{stem}.restart_{control}", "metric": "latency_s", "value": lat[len(lat) // 2],
                     "min": lat[0], "median": lat[len(lat) // 2], "max": lat[-1], "samples": lat,
                     "note": f"{what[control]} to the restarted simulation's first frame sent"})
    return rows


if __name__ == "__main__":
    for row in run():
        print(row)
