"""A scene end to end four ways, interleaved round by round (docs/design.md §14): one
`lightfall run` process; `--writers 2`; two `lightfall run --frame-range` tasks at once, then
`lightfall assemble` (the farm's tasks run by hand); and the OpenJD job of `lightfall job`,
its two tasks in two concurrent `openjd run --step Chunks --tasks ...` sessions, then
`openjd run --step Assemble`. Each figure is the wall time from the first process's start to
the last one's end, as body-frames/s. The tasks' own summaries give the fast-forward (the
steps before a task's first frame, nothing written) against their USD write time."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _stats(name: str, values: list[float], **extra) -> dict:
    s = sorted(values)
    return {"name": name, "metric": extra.pop("metric", "body_frames_per_s"), "value": s[len(s) // 2],
            "min": s[0], "median": s[len(s) // 2], "max": s[-1], "samples": values, **extra}


def _parallel(cmds: list[list[str]]) -> None:
    procs = [subprocess.Popen(c, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in cmds]
    for p, c in zip(procs, cmds):
        out, err = p.communicate()
        if p.returncode:
            raise RuntimeError(f"{' '.join(c)} failed ({p.returncode}): {err[-2000:] or out[-2000:]}")


def run(device="cpu", scene: str = "autumn_forest", count_scale: float = 0.1, frames: int = 48, rounds: int = 3,
        repeat: int | None = None) -> list[dict]:
    """``rounds`` (or ``repeat``) rounds of the four ways, the order rotated each round so that a
    change of the machine's load falls on all of them."""
    rounds = repeat or rounds
    lf = [sys.executable, "-m", "lightfall"]
    openjd = shutil.which("openjd") or str(Path(sys.executable).parent / "openjd")
    src = str(ROOT / "scenes" / f"{scene}.toml")
    common = ["--frames", str(frames), "--count-scale", str(count_scale)]
    half = frames // 2
    chunks = [f"1-{half}", f"{half + 1}-{frames}"]  # the scene's frames start at 1
    walls: dict[str, list[float]] = {"one": [], "writers2": [], "tasks2": [], "openjd2": []}
    ff: list[tuple[float, float, float]] = []  # (fast-forward s, USD write s, task wall s) of the second task
    bodies = None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)

        def clean():
            for p in tmp.iterdir():
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()

        def one():
            subprocess.run(lf + ["run", src, "-o", str(tmp / "one.usdc"), "--no-progress", "--device", str(device),
                                 "--summary-json", str(tmp / "one.json")] + common, check=True, capture_output=True)
            return json.loads((tmp / "one.json").read_text())["bodies"]

        def writers2():
            subprocess.run(lf + ["run", src, "-o", str(tmp / "w2.usdc"), "--no-progress", "--device", str(device),
                                 "--writers", "2", "--frames-per-clip", str(half)] + common, check=True,
                           capture_output=True)

        def tasks2():
            out = str(tmp / "tasks.usdc")
            _parallel([lf + ["run", src, "-o", out, "--frame-range", c, "--no-progress", "--device", str(device),
                             "--summary-json", str(tmp / f"task{k}.json")] + common for k, c in enumerate(chunks)])
            subprocess.run(lf + ["assemble", src, "-o", out] + common, check=True, capture_output=True)
            s = json.loads((tmp / "task1.json").read_text())
            ff.append((s["fast_forward_s"], s["write_s"], s["wall_s"]))

        def openjd2():
            job = tmp / "job"
            subprocess.run(lf + ["job", src, "-o", str(tmp / "jd.usdc"), "--chunk", str(half), "--job-dir", str(job),
                                 "--device", str(device)] + common, check=True, capture_output=True)
            template = str(job / "template.yaml")
            _parallel([[openjd, "run", template, "--step", "Chunks", "--tasks", json.dumps([{"Frame": c}])]
                       for c in chunks])
            subprocess.run([openjd, "run", template, "--step", "Assemble", "--no-run-dependencies"], check=True,
                           capture_output=True)

        ways = {"one": one, "writers2": writers2, "tasks2": tasks2, "openjd2": openjd2}
        names = list(ways)
        for k in range(rounds):
            for name in names[k % len(names):] + names[:k % len(names)]:
                t0 = time.perf_counter()
                got = ways[name]()
                walls[name].append(time.perf_counter() - t0)
                bodies = got or bodies
                clean()
    work = bodies * frames
    notes = {"one": "one `lightfall run` process", "writers2": f"`--writers 2 --frames-per-clip {half}`",
             "tasks2": f"2 concurrent `lightfall run --frame-range` tasks ({', '.join(chunks)}) + `lightfall assemble`",
             "openjd2": f"`lightfall job --chunk {half}`, 2 concurrent `openjd run --step Chunks` sessions + "
                        "`openjd run --step Assemble`"}
    out = [_stats(f"farm.{scene}.{name}", [work / w for w in walls[name]], bodies=bodies, frames=frames,
                  wall_s=walls[name], note=f"{notes[name]}; {bodies} bodies x {frames} frames, process start to end")
           for name in names]
    fractions = [f / w for f, w, _ in ff]
    out.append(_stats(f"farm.{scene}.fast_forward", fractions, metric="fraction_of_write",
                      note=f"task {chunks[1]}: fast-forward over frames 1-{half} (simulated, not written) / its USD "
                           f"write time; seconds (ff, write, task wall): "
                           + ", ".join(f"({a:.2f}, {b:.2f}, {c:.2f})" for a, b, c in ff)))
    return out
