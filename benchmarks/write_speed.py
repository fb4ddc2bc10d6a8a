"""End-to-end write speed of ``lightfall run`` side by side: another checkout (``--base``, e.g. a
clone of an earlier revision) and this one with 1, 2 and 3 motion samples, alternated in one
run so that they share the machine's state: the table of docs/performance.md ("Writing").

    python -m benchmarks.write_speed --base /tmp/base [--scene autumn_forest] [--count-scale 0.1]
        [--frames 12] [--repeat 2] [--device cpu] [--out DIR]

Each case is ``python -m lightfall run SCENE --count-scale S --frames F --summary-json ...`` in
a fresh process (the base's with PYTHONPATH at its checkout), the cases alternated ``--repeat``
times; the figures are the medians (and the range) of body-frames/s over the whole run and over
the frame loop, and the medians of the split simulate / copy (the sub-frame samples are
simulated in "copy") / USD write, with the file size. ``--prepare`` also times, in this process,
one frame's preparation for the writer at the scene's size: on the host (NumPy, as the writer
did before) and on the device (lightfall.output.device) with the Vt arrays made from it.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def run_case(checkout: Path | None, scene: str, scale: float, frames: int, samples: int | None, device: str,
             work: Path) -> dict:
    out, js = work / "out.usdc", work / "summary.json"
    cmd = [sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / f"{scene}.toml"), "-o", str(out),
           "--count-scale", str(scale), "--frames", str(frames), "--device", device, "--no-progress",
           "--summary-json", str(js)]
    if samples is not None:
        cmd += ["--motion-samples", str(samples)]
    env = dict(os.environ)
    if checkout is not None:
        env["PYTHONPATH"] = str(checkout) + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run(cmd, check=True, capture_output=True, text=True, env=env, cwd=work)
    summary = json.loads(js.read_text())
    out.unlink()
    return summary


def prepare_times(scene_name: str, scale: float, device: str, repeat: int = 15) -> str:
    """One frame's preparation for the writer, host (NumPy) against device, alternated, median
    (ms): the arrays every frame needs, as Vt arrays (lightfall.output.samples.frame_samples)."""
    import time

    import warp as wp

    from lightfall.output.device import DeviceFrames
    from lightfall.output.samples import frame_samples
    from lightfall.output.writer import InstancerWriter
    from lightfall.scene.population import sample_population
    from lightfall.scene.schema import load_scene, scaled
    from lightfall.simulation.build import scene_simulator

    scene = scaled(load_scene(ROOT / "scenes" / f"{scene_name}.toml", {"scene.frames": 2}), scale)
    pop = sample_population(scene)
    sim = scene_simulator(scene, pop, device=device)
    sim.step()
    with tempfile.TemporaryDirectory() as tmp:
        w = InstancerWriter.from_scene(Path(tmp) / "x.usdc", scene, pop)
        prep = DeviceFrames(sim, w.instancers, scene.up_axis, scene.meters_per_unit)
        vis = np.ones(scene.total_count, dtype=bool)
        up, mpu = scene.up_axis, scene.meters_per_unit

        def host():
            f = sim.frame_to_host()
            return frame_samples(w.instancers, up, mpu, f.position, f.orientation, f.velocity, f.angular_velocity,
                                 vis, False)

        def dev():
            f = sim.frame_to_host(prep)
            return frame_samples(w.instancers, up, mpu, f.position, f.orientation, f.velocity, f.angular_velocity,
                                 vis, False, None, f.orientation_h, f.extent)

        times = {"host": [], "device": []}
        for _ in range(repeat):
            for name, fn in (("host", host), ("device", dev)):
                wp.synchronize()
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
        w.abort()
    h, d = (1e3 * float(np.median(times[k])) for k in ("host", "device"))
    return (f"One frame's copy and preparation for the writer ({scene.total_count} bodies, median of {repeat} "
            f"alternated): on the host {h:.1f} ms, on the device {d:.1f} ms.")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="checkout of the revision to compare with")
    p.add_argument("--scene", default="autumn_forest")
    p.add_argument("--count-scale", type=float, default=0.1)
    p.add_argument("--frames", type=int, default=12)
    p.add_argument("--repeat", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--name", default="write-speed-cpu")
    p.add_argument("--prepare", action="store_true", help="also time one frame's preparation, host against device")
    args = p.parse_args(argv)
    cases = [("before (base)", Path(args.base), None), ("1 sample", None, 1), ("2 samples", None, 2),
             ("3 samples", None, 3)]
    runs: dict[str, list[dict]] = {label: [] for label, _, _ in cases}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for label, checkout, samples in cases:
                s = run_case(checkout, args.scene, args.count_scale, args.frames, samples, args.device, Path(tmp))
                print(label, json.dumps({k: s[k] for k in ("body_frames_per_s", "loop_body_frames_per_s",
                                                          "simulate_s", "copy_s", "write_s", "file_bytes")}),
                      flush=True)
                runs[label].append(s)

    def med(label, key):
        return float(np.median([r[key] for r in runs[label]]))

    def span(label, key):
        v = [r[key] for r in runs[label]]
        return f"{med(label, key):.3g} ({min(v):.2g}–{max(v):.2g})"

    lines = [f"# Write speed, {args.scene} x{args.count_scale:g} ({runs['1 sample'][0]['bodies']} bodies), "
             f"{args.frames} frames, device {args.device} ({platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores), median (range) of {args.repeat} alternated runs",
             "", "| output | body-frames/s (run) | body-frames/s (frame loop) | simulate (s) | copy + sub-frame "
             "samples (s) | USD write (s) | file (MiB) |", "|---|---|---|---|---|---|---|"]
    for label in runs:
        lines.append(f"| {label} | {span(label, 'body_frames_per_s')} | {span(label, 'loop_body_frames_per_s')} | "
                     f"{med(label, 'simulate_s'):.2f} | {med(label, 'copy_s'):.2f} | {med(label, 'write_s'):.2f} | "
                     f"{runs[label][0]['file_bytes'] / 2**20:.1f} |")
    if args.prepare:
        lines += ["", prepare_times(args.scene, args.count_scale, args.device)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.json").write_text(json.dumps(runs, indent=1))
    (out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
