"""Hostile scenes through `lightfall run` (not only the parser): generated scene files, each
legal (it must run to a finite output) or with one piece of nonsense in the file or on the
command line (it must be refused with one line per problem, exit 2). Counted: tracebacks, crashes (a worker process killed by a
signal), hangs (a run past its time limit), silent acceptances (nonsense that ran), false
refusals (a legal scene refused) and stray files (temporaries or an output left by a refused
run). Every figure must be 0.

    .venv/bin/python -m benchmarks.fuzz_run [--scenes 1200] [--seed 0] [--workers 2]

Each worker process runs its share of the scenes in-process through ``lightfall.cli.main`` (the
command line's own code path, argument parsing included); the driver restarts a worker that
died after the scene it was on, which counts as a crash. Results: benchmarks/results/cpu-fuzz.json.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import random
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Seconds a single run may take before it counts as a hang.
TIME_LIMIT = 120


def toml_text(doc: dict) -> str:
    """A scene document as TOML (tables, [[emitter]] arrays, inline values)."""

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return "{ " + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + " }"

    top = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list)) or
           (isinstance(v, list) and not all(isinstance(x, dict) for x in v))]
    out = top[:]
    for k, v in doc.items():
        if isinstance(v, dict):
            out += [f"[{k}]"] + [f"{a} = {value(b)}" for a, b in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                out += [f"[[{k}]]"] + [f"{a} = {value(b)}" for a, b in x.items()]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------------------------
# The generator: a legal tiny scene, then maybe one piece of nonsense. The oracle of what is
# nonsense is written here, independently of the schema: a key's kind says which values no
# scene can mean.

#: key path (emitter keys relative to [[emitter]] 0) -> kind: "pos" (> 0; 0, negatives and
#: denormal-small values are nonsense), "nonneg" (>= 0), "signed" (any finite size), "int+"
#: (an integer >= 1), "int0" (an integer >= 0), "unit" (in [0, 1]).
KEYS = {
    "scene.fps": "pos", "scene.frames": "int+", "scene.substeps": "int+", "scene.seed": "int0",
    "scene.start_frame": "signedint", "scene.meters_per_unit": "pos", "scene.ground_height": "signed",
    "fluid.density": "pos", "fluid.viscosity": "pos",
    "emitter.count": "int+", "emitter.length": "pos", "emitter.width": "pos", "emitter.thickness": "pos",
    "emitter.density": "pos", "emitter.re": "pos", "emitter.i_star": "pos",
    "emitter.region.center.0": "signed", "emitter.region.center.2": "signed", "emitter.region.size.1": "nonneg",
    "emitter.release.at": "nonneg", "emitter.release.rate": "pos",
    "wind.speed": "nonneg", "wind.z0": "pos", "wind.reference_height": "pos", "wind.direction": "signed",
    "wind.cell_size": "pos", "wind.orientation_noise": "nonneg", "wind.evolution_period": "pos",
    "wind.time_slices": "int+", "wind.origin.0": "signed", "wind.seed_offset": "int0",
    "output.writers": "int+", "output.frames_per_clip": "int+", "emitter.color.0": "unit",
}

#: Nonsense for every kind: beyond float64's or float32's range, not a number, not a scalar.
NONSENSE_ALL = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e39, -3.5e38, 1e200, "x", True, [1, "a"], {"a": 1}]
NONSENSE = {
    "pos": NONSENSE_ALL + [0.0, -1.0, 1e-300, 1e-40, -1e-300],
    "nonneg": NONSENSE_ALL + [-1.0, -1e-3],
    "signed": NONSENSE_ALL,
    "unit": NONSENSE_ALL + [-0.5, 1.5, 255.0],
    "int+": NONSENSE_ALL + [0, -1, 2**64, 2**63, -2**63, 10**30, 1.5],
    "int0": NONSENSE_ALL + [-1, 2**64, 2**63, -2**63, 10**30, 1.5, 3.0],
    "signedint": NONSENSE_ALL + [2**64, -2**63, 10**17, 1e17, 1.5],
}


def legal_scene(rng: random.Random) -> dict:
    shape = rng.choice(["leaf", "rectangle", "ellipse", "disk"])
    e = {"name": "e", "shape": shape, "count": rng.randint(1, 6), "thickness": rng.choice([1e-4, 3e-4, 1e-3]),
         "density": rng.choice([300.0, 600.0, 2700.0]),
         "region": {"kind": "box", "center": [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(0.5, 5)],
                    "size": [1.0, rng.uniform(0, 2), 0.5]},
         "release": {"at": rng.choice([0.0, 0.05])}, "color": [0.5, 0.4, 0.2]}
    if shape == "disk":
        e["diameter"] = rng.choice([0.01, 0.02, 0.05])
    else:
        e["length"] = rng.choice([0.03, 0.07])
        e["width"] = rng.choice([0.01, 0.02])
    doc = {"scene": {"fps": rng.choice([12, 24, 30]), "frames": rng.randint(2, 4), "seed": rng.randrange(2**63),
                     "start_frame": rng.randint(-100, 100)},
           "fluid": {"density": 1.2, "viscosity": 1.5e-5}, "emitter": [e]}
    if rng.random() < 0.3:
        doc["wind"] = {"speed": rng.choice([0.0, 2.0, 8.0]), "cells": 8, "time_slices": 8}
    if rng.random() < 0.15:
        doc["output"] = {"writers": 2, "frames_per_clip": 2}
    return doc


def _set(doc: dict, path: str, value) -> None:
    parts = path.split(".")
    node = doc["emitter"][0] if parts[0] == "emitter" else doc.setdefault(parts[0], {})
    if parts[0] == "wind" and "speed" not in node:
        node.update({"speed": 2.0, "cells": 8, "time_slices": 8})
    parts = parts[1:]
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    last = parts[-1]
    if last.isdigit():
        node[int(last)] = value
    else:
        node[last] = value


#: Command-line flags with values no run can mean.
BAD_FLAGS = [("--frames", ["0", "-1", "1e3", "x", "10000001", "99999999999999999999"]),
             ("--seed", ["-1", "1.5", "18446744073709551616", "9223372036854775808"]),
             ("--count-scale", ["0", "-1", "nan", "inf", "1e300", "x"]),
             ("--writers", ["0", "65", "1.5", "-3"]),
             ("--frames-per-clip", ["0", "-2", "100001"]),
             ("--format", ["usdz", "obj", ""]),
             ("--device", ["cuda:7", "tpu", ""])]


def generate(rng: random.Random) -> tuple[str, str, bool, list[str]]:
    """(what, the scene file's text, whether it is legal, extra command-line arguments)."""
    what, text, legal = _generate(rng)
    if legal and rng.random() < 0.15:
        flag, values = rng.choice(BAD_FLAGS)
        value = rng.choice(values)
        if flag == "--frames-per-clip":
            return f"{flag} {value!r}", text, False, ["--writers", "2", flag, value]
        return f"{flag} {value!r}", text, False, [flag, value]
    return what, text, legal, []


def _generate(rng: random.Random) -> tuple[str, str, bool]:
    doc = legal_scene(rng)
    r = rng.random()
    if r < 0.35:
        return "legal", toml_text(doc), True
    if r < 0.85:
        key = rng.choice(list(KEYS))
        value = rng.choice(NONSENSE[KEYS[key]])
        if key in ("emitter.release.rate",):
            doc["emitter"][0]["release"] = {}
        _set(doc, key, value)
        return f"{key} = {value!r}", toml_text(doc), False
    kind = rng.choice(["unknown key", "missing shape", "no emitter", "deep nesting", "garbage", "not utf-8",
                       "scene not a table", "emitter a table", "huge count", "33 emitters"])
    if kind == "unknown key":
        doc["emitter"][0][rng.choice(["thicknes", "colour", "densty", "regin"])] = 1
    elif kind == "missing shape":
        doc["emitter"][0].pop("shape")
    elif kind == "no emitter":
        doc["emitter"] = []
        return kind, toml_text(doc) + "emitter = []\n", False
    elif kind == "deep nesting":
        return kind, "x = " + "[" * 3000 + "]" * 3000 + "\n", False
    elif kind == "garbage":
        return kind, "".join(chr(rng.randrange(32, 127)) for _ in range(200)), False
    elif kind == "not utf-8":
        return kind, "\udcff", False
    elif kind == "scene not a table":
        text = toml_text({k: v for k, v in doc.items() if k != "scene"})
        return kind, "scene = 5\n" + text, False
    elif kind == "emitter a table":
        doc["emitter"] = doc["emitter"][0]
    elif kind == "huge count":
        doc["emitter"][0]["count"] = rng.choice([50_000_001, 10**12])
    else:
        doc["emitter"] = [dict(doc["emitter"][0], name=f"e{i}") for i in range(33)]
    return kind, toml_text(doc), False


# ----------------------------------------------------------------------------------------------
# A worker: its scenes in-process through lightfall.cli.main


def _alarm(signum, frame):
    raise TimeoutError


def run_case(i: int, seed: int, folder: Path) -> dict:
    import numpy as np
    from pxr import Usd, UsdGeom

    from lightfall.cli import main

    rng = random.Random(seed * 1_000_003 + i)
    what, text, legal, extra = generate(rng)
    case = folder / f"c{i}"
    case.mkdir()
    scene = case / "s.toml"
    if text == "\udcff":
        scene.write_bytes(b"\xff\xfe[scene]\n")
    else:
        scene.write_text(text)
    out = case / "out.usdc"
    err, res = io.StringIO(), {"i": i, "what": what, "legal": legal}
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(TIME_LIMIT)
    t0 = time.perf_counter()
    try:
        with redirect_stderr(err), redirect_stdout(io.StringIO()):
            res["rc"] = main(["run", str(scene), "-o", str(out), "--device", "cpu", "--no-progress", *extra])
    except TimeoutError:
        res["hang"] = True
    except BaseException as e:  # noqa: BLE001 - what escaped the command line is what we count
        res["escaped"] = f"{type(e).__name__}: {e}"[:300]
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    res["seconds"] = time.perf_counter() - t0
    text_err = "\n".join(line for line in err.getvalue().splitlines() if "CUDA" not in line)
    res["stderr"] = text_err[:500]
    res["traceback"] = "Traceback" in text_err or "escaped" in res or res.get("rc") not in (0, 2, None)
    stray = [p.name for p in case.iterdir() if p.name.startswith(".")]
    if res.get("rc") == 0:
        try:
            stage = Usd.Stage.Open(str(out))
            values = [np.asarray(UsdGeom.PointInstancer(p).GetPositionsAttr().Get(t), dtype=float)
                      for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)
                      for t in (stage.GetStartTimeCode(), stage.GetEndTimeCode())]
            res["finite"] = bool(values) and all(np.all(np.isfinite(v)) for v in values)
        except Exception as e:  # noqa: BLE001
            res["finite"] = False
            res["read_error"] = str(e)[:200]
    elif out.exists() or list(case.glob("*.clips.*")):
        stray.append(out.name)
    else:
        lines = text_err.strip().splitlines()
        res["one_line"] = bool(lines) and lines[0].startswith("lightfall: error: ") and all(len(x) < 400 for x in lines)
    res["stray"] = stray
    return res


def worker(start: int, stop: int, seed: int) -> None:
    import shutil

    with tempfile.TemporaryDirectory() as tmp:
        for i in range(start, stop):
            print(json.dumps({"start": i}), flush=True)
            res = run_case(i, seed, Path(tmp))
            shutil.rmtree(Path(tmp) / f"c{i}", ignore_errors=True)
            print(json.dumps(res), flush=True)


# ----------------------------------------------------------------------------------------------
# The driver


def drive(n: int, seed: int, workers: int) -> dict:
    results: dict[int, dict] = {}
    crashes = []
    shares = [(k * n // workers, (k + 1) * n // workers) for k in range(workers)]
    pending = list(shares)
    procs = {}
    t0 = time.perf_counter()

    def launch(a, b):
        p = subprocess.Popen([sys.executable, "-m", "benchmarks.fuzz_run", "--worker", str(a), str(b), str(seed)],
                             cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        procs[p] = (a, b)

    for a, b in pending:
        launch(a, b)
    while procs:
        for p in list(procs):
            line = p.stdout.readline()
            if line:
                msg = json.loads(line)
                if "start" in msg:
                    procs[p] = (msg["start"], procs[p][1])
                else:
                    results[msg["i"]] = msg
                continue
            p.wait()
            a, b = procs.pop(p)
            if p.returncode != 0 and a < b and a not in results:  # died on scene a
                crashes.append({"i": a, "returncode": p.returncode})
                results[a] = {"i": a, "crash": True}
                if a + 1 < b:
                    launch(a + 1, b)
    rows = [results[i] for i in sorted(results)]
    legal = [r for r in rows if r.get("legal")]
    bad = [r for r in rows if r.get("legal") is False]
    figures = {
        "scenes": len(rows), "legal": len(legal), "nonsense": len(bad),
        "tracebacks": sum(bool(r.get("traceback")) for r in rows),
        "crashes": len(crashes), "hangs": sum(bool(r.get("hang")) for r in rows),
        "silent_acceptances": sum(r.get("rc") == 0 for r in bad),
        "false_refusals": sum(r.get("rc") != 0 for r in legal),
        "non_finite_outputs": sum(r.get("rc") == 0 and not r.get("finite") for r in rows),
        "refusals_not_one_line": sum(r.get("rc") == 2 and not r.get("one_line") for r in rows),
        "stray_files": sum(bool(r.get("stray")) for r in rows),
        "seconds": time.perf_counter() - t0,
        "slowest_run_s": max((r.get("seconds", 0) for r in rows), default=0),
    }
    failures = [r for r in rows if r.get("traceback") or r.get("crash") or r.get("hang") or r.get("stray")
                or (r.get("legal") is False and r.get("rc") == 0) or (r.get("legal") and r.get("rc") != 0)
                or (r.get("rc") == 0 and not r.get("finite")) or (r.get("rc") == 2 and not r.get("one_line"))]
    return {"figures": figures, "failures": failures[:50], "seed": seed}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--worker", nargs=3, type=int, help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "cpu-fuzz.json"))
    args = ap.parse_args(argv)
    if args.worker:
        worker(*args.worker)
        return 0
    report = drive(args.scenes, args.seed, args.workers)
    Path(args.out).write_text(json.dumps(report, indent=1))
    print(json.dumps(report["figures"], indent=1))
    return 0 if not report["failures"] else 1


if __name__ == "__main__":
    sys.exit(main())
