"""Peak host memory of `lightfall run` as the number of frames grows (streaming: it must stay
flat), and the end-to-end split simulate / copy / USD write, each run in its own process."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(device="cpu", scene: str = "confetti_burst", frame_counts=(50, 200), count_scale: float = 1.0,
        repeat: int = 1, writers=(1,), frames_per_clip: int = 8, memory: bool = True) -> list[dict]:
    """Each (frames, writers) pair is one `lightfall run` process; ``writers`` > 1 writes value
    clips in parallel (names then end in ``.w<writers>``)."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for frames in frame_counts:
            for w in writers:
                tag = f"{scene}.{frames}" + (f".w{w}" if w > 1 else "")
                summary = Path(tmp) / f"s{frames}-{w}.json"
                cmd = [sys.executable, "-m", "lightfall", "run", str(ROOT / "scenes" / f"{scene}.toml"), "-o",
                       str(Path(tmp) / f"out{w}.usdc"), "--frames", str(frames), "--device", str(device), "--no-progress",
                       "--count-scale", str(count_scale), "--summary-json", str(summary), "--writers", str(w),
                       "--frames-per-clip", str(frames_per_clip)]
                subprocess.run(cmd, check=True, capture_output=True)
                s = json.loads(summary.read_text())
                if memory:
                    peak = s["peak_host_bytes"] / 2**20
                    out.append({"name": f"run_peak_host_memory.{tag}", "metric": "MiB", "value": peak, "min": peak,
                                "median": peak, "max": peak, "frames": frames, "bodies": s["bodies"],
                                "note": f"{s['bodies']} bodies, file {s['file_bytes'] / 2**20:.0f} MiB"})
                bf = s["body_frames_per_s"]
                u = s["usd_write"]
                note = (f"{s['bodies']} bodies, {s['frames_per_s']:.3g} frames/s (loop alone {s['loop_frames_per_s']:.3g}); "
                        f"simulate {s['simulate_s']:.2f} s, copy {s['copy_s']:.2f} s, write {s['write_s']:.2f} s, "
                        f"set-up {s['setup_s']:.2f} s; writer time prepare {u.get('prepare_s', 0):.2f} s, "
                        f"author {u.get('author_s', 0):.2f} s, save {u.get('save_s', 0):.2f} s")
                out.append({"name": f"run_end_to_end.{tag}", "metric": "body_frames_per_s", "value": bf,
                            "min": bf, "median": bf, "max": bf, "writers": w, "frames_per_s": s["frames_per_s"],
                            "loop_frames_per_s": s["loop_frames_per_s"], "note": note})
                for folder in Path(tmp).glob(f"out{w}.clips.*"):
                    shutil.rmtree(folder, ignore_errors=True)
                (Path(tmp) / f"out{w}.usdc").unlink(missing_ok=True)
    return out
