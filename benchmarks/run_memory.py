"""Peak host memory of `lightfall run` as the number of frames grows (streaming: it must stay
flat), and the end-to-end split simulate / copy / USD write, each run in its own process."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(device="cpu", scene: str = "confetti_burst", frame_counts=(50, 200), count_scale: float = 1.0,
        repeat: int = 1) -> list[dict]:
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for frames in frame_counts:
            summary = Path(tmp) / f"s{frames}.json"
            cmd = [sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / f"{scene}.toml"), "-o",
                   str(Path(tmp) / "out.usdc"), "--frames", str(frames), "--device", str(device), "--no-progress",
                   "--count-scale", str(count_scale), "--summary-json", str(summary)]
            subprocess.run(cmd, check=True, capture_output=True)
            s = json.loads(summary.read_text())
            peak = s["peak_host_bytes"] / 2**20
            out.append({"name": f"run_peak_host_memory.{scene}.{frames}", "metric": "MiB", "value": peak, "min": peak,
                        "median": peak, "max": peak, "frames": frames, "bodies": s["bodies"],
                        "note": f"{s['bodies']} bodies, file {s['file_bytes'] / 2**20:.0f} MiB"})
            bf = s["body_frames_per_s"]
            out.append({"name": f"run_end_to_end.{scene}.{frames}", "metric": "body_frames_per_s", "value": bf,
                        "min": bf, "median": bf, "max": bf,
                        "note": f"simulate {s['simulate_s']:.2f} s, copy {s['copy_s']:.2f} s, write {s['write_s']:.2f} s, "
                                f"set-up {s['setup_s']:.2f} s"})
    return out
