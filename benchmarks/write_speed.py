"""End-to-end write speed of ``lightfall run`` side by side: another checkout (``--base``, e.g. a
clone of an earlier revision) and this one with 1, 2 and 3 motion samples, alternated in one
run so that they share the machine's state: the table of docs/performance.md ("Writing").

    python -m benchmarks.write_speed --base /tmp/base [--scene autumn_forest] [--count-scale 0.1]
        [--frames 12] [--repeat 2] [--device cpu] [--out DIR]

Each case is ``python -m lightfall run SCENE --count-scale S --frames F --summary-json ...`` in
a fresh process (the base's with PYTHONPATH at its checkout); the figure is the best of
``--repeat`` runs of body-frames/s over the whole run and over the frame loop, with the split
simulate / copy (the sub-frame samples are simulated in "copy") / USD write and the file size.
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
    args = p.parse_args(argv)
    cases = [("before (base)", Path(args.base), None), ("1 sample", None, 1), ("2 samples", None, 2),
             ("3 samples", None, 3)]
    best: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeat):
            for label, checkout, samples in cases:
                s = run_case(checkout, args.scene, args.count_scale, args.frames, samples, args.device, Path(tmp))
                print(label, json.dumps({k: s[k] for k in ("body_frames_per_s", "loop_body_frames_per_s",
                                                          "simulate_s", "copy_s", "write_s", "file_bytes")}),
                      flush=True)
                if label not in best or s["body_frames_per_s"] > best[label]["body_frames_per_s"]:
                    best[label] = s
    lines = [f"# Write speed, {args.scene} x{args.count_scale:g} ({best['1 sample']['bodies']} bodies), "
             f"{args.frames} frames, device {args.device} ({platform.processor() or platform.machine()}, "
             f"{os.cpu_count()} cores), best of {args.repeat}",
             "", "| output | body-frames/s (run) | body-frames/s (frame loop) | simulate (s) | copy + sub-frame "
             "samples (s) | USD write (s) | file (MiB) |", "|---|---|---|---|---|---|---|"]
    for label, s in best.items():
        lines.append(f"| {label} | {s['body_frames_per_s']:.3g} | {s['loop_body_frames_per_s']:.3g} | "
                     f"{s['simulate_s']:.2f} | {s['copy_s']:.2f} | {s['write_s']:.2f} | {s['file_bytes'] / 2**20:.1f} |")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{args.name}.json").write_text(json.dumps(best, indent=1))
    (out / f"{args.name}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
