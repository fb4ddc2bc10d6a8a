"""``lightfall view SCENE.toml | OUT.usdc``: the scene simulated live, or a file played back, in the browser."""

from __future__ import annotations

import sys
from pathlib import Path

from lightfall.cli import positive_float
from lightfall.cli.run import pick_device
from lightfall.errors import LightfallError
from lightfall.scene.schema import load_scene, scaled


def register(sub) -> None:
    p = sub.add_parser("view", help="watch a scene simulated live (or a written USD file) in the browser",
                       description="Serve a page that shows the bodies moving: a scene .toml is simulated live "
                       "(play, pause, step, restart; wind, count scale and seed restart it; colour by regime or "
                       "primitive motion), a .usdc/.usda written by lightfall run is played back with a time slider. "
                       "The first line printed is the page's URL; Ctrl-C (or --duration) ends it.")
    p.add_argument("input", help="scene .toml, or a .usdc/.usda written by lightfall run")
    p.add_argument("--port", type=int, default=8080, help="port to serve the page on (default 8080; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--no-open", action="store_true", help="do not open a browser")
    p.add_argument("--duration", type=positive_float, help="stop after this many seconds (default: until Ctrl-C)")
    p.add_argument("--count-scale", type=positive_float, default=1.0, help="multiply every emitter's count (a scene)")
    p.add_argument("--device", help="cpu or cuda:0 (a scene; default: the GPU when there is one)")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        from lightfall.analysis import view
    except ImportError as e:
        raise LightfallError(f"view: the viewer library is not installed ({e.name}); install lightfall[dev]") from None

    src = Path(args.input)
    is_scene = src.suffix.lower() == ".toml"
    if is_scene:
        scaled(load_scene(src), args.count_scale)  # a bad scene or scale: one line, before the server starts
        device = pick_device(args.device)
    else:
        view.check_lightfall_output(src)
    page = view.Page(host=args.host, port=args.port)
    try:
        print(f"lightfall view: {page.url}", flush=True)
        if is_scene:
            shown = view.LiveView(src, page, device=device, count_scale=args.count_scale, duration=args.duration)
        else:
            shown = view.Playback(src, page, duration=args.duration)
        if not args.no_open:
            view.open_browser(page.url)
        summary = shown.run()
    finally:
        page.stop()
    lat = summary.get("restart_latency_s")
    if lat:
        print(f"  restart after a control change: median {1e3 * sorted(lat)[len(lat) // 2]:.0f} ms "
              f"({len(lat)} restart{'s' if len(lat) > 1 else ''})")
    print(f"view: {summary['bodies']} bodies, {summary['frames']} frames, {summary['frames_per_s']:.1f} frames/s")
    sys.stdout.flush()
    return 0
