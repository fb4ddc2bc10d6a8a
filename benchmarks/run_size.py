"""The size check of `lightfall run` (lightfall.output.run.check_memory) against real runs: each
configuration (bodies x frames x format x writers x wind grid) runs in its own process; its
peak host memory (VmHWM) and the bytes it wrote are compared with the estimate the run is
checked against before it starts (PROCESS_BYTES + host + device arrays on the CPU device).

    .venv/bin/python -m benchmarks.run_size [--quick]
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: (scene, count scale, format, writers, frames, wind cells, wind time slices)
CONFIGS = [
    ("confetti_burst", 0.1, "usdc", 1, 100, None, None),
    ("confetti_burst", 0.1, "usdc", 1, 400, None, None),
    ("confetti_burst", 0.1, "usda", 1, 100, None, None),
    ("confetti_burst", 0.1, "usdc", 2, 400, None, None),
    ("confetti_burst", 1.0, "usdc", 1, 40, None, None),
    ("confetti_burst", 1.0, "usda", 1, 20, None, None),
    ("leaf_in_wind_3ms", 1.0, "usdc", 1, 3, 512, 16),
    ("leaf_in_wind_3ms", 1.0, "usdc", 1, 3, 512, 32),
]


def measure(scene, scale, fmt, writers, frames, cells, slices, tmp: Path) -> dict:
    from lightfall.output.run import PROCESS_BYTES, estimate_memory
    from lightfall.scene.schema import load_scene, scaled
    from lightfall.simulation.build import scene_wind_settings

    path = ROOT / "scenes" / f"{scene}.toml"
    if cells is not None:
        text = re.sub(r"(?m)^cells = .*$", f"cells = {cells}\ntime_slices = {slices}", path.read_text())
        path = tmp / f"{scene}.toml"
        path.write_text(text)
    s = load_scene(path, {"scene.frames": frames})
    if scale != 1.0:
        s = scaled(s, scale)
    est = estimate_memory(s.total_count, writers, cuda=False, frames=frames, format=fmt, wind=scene_wind_settings(s))
    predicted_host = PROCESS_BYTES + est["host_need_bytes"]
    summary = tmp / "s.json"
    out = tmp / f"out.{fmt}"
    subprocess.run([sys.executable, "-m", "lightfall", "run", str(path), "-o", str(out), "--frames", str(frames),
                    "--count-scale", str(scale), "--writers", str(writers), "--device", "cpu", "--no-progress",
                    "--summary-json", str(summary)], check=True, capture_output=True)
    r = json.loads(summary.read_text())
    for p in tmp.glob("out*"):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    wind = f", wind {cells}^2 x {slices} slices" if cells else ""
    return {"config": f"{r['bodies']} bodies x {frames} frames, {fmt}, {writers} writer(s){wind}",
            "bodies": r["bodies"], "frames": frames, "format": fmt, "writers": writers,
            "peak_host_MiB": r["peak_host_bytes"] / 2**20, "estimate_host_MiB": predicted_host / 2**20,
            "host_error": predicted_host / r["peak_host_bytes"] - 1.0,
            "file_MiB": r["file_bytes"] / 2**20, "estimate_file_MiB": est["output_bytes"] / 2**20,
            "file_error": est["output_bytes"] / r["file_bytes"] - 1.0 if r["file_bytes"] else None}


def main(argv=None) -> int:
    quick = "--quick" in (argv or sys.argv[1:])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cfg in CONFIGS[:3] if quick else CONFIGS:
            rows.append(measure(*cfg, Path(tmp)))
            print(json.dumps(rows[-1]), flush=True)
    res = ROOT / "benchmarks" / "results"
    (res / "cpu-run-size.json").write_text(json.dumps(rows, indent=1))
    lines = ["# The size check against real runs (CPU)", "",
             "Estimate = lightfall.output.run.estimate_memory + PROCESS_BYTES (host; on the CPU device the device arrays "
             "are host memory too) and its output_bytes; measured = the run's peak VmHWM and its bytes on disk. "
             "Error = estimate / measured - 1 (> 0: the check is on the safe side). With 2 writers the estimate "
             "also holds the writer processes' unsaved samples (W x 256 MiB at most), which the parent's VmHWM "
             "does not count. Landed bodies compress: long runs write fewer bytes a body-frame.", "",
             "| run | peak host MiB | estimate | error | file MiB | estimate | error |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        fe = f"{r['file_error']:+.0%}" if r["file_error"] is not None else "-"
        lines.append(f"| {r['config']} | {r['peak_host_MiB']:.0f} | {r['estimate_host_MiB']:.0f} | {r['host_error']:+.0%} "
                     f"| {r['file_MiB']:.1f} | {r['estimate_file_MiB']:.1f} | {fe} |")
    (res / "cpu-run-size.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
