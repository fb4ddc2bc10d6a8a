"""The benchmark runner: ``python -m benchmarks [--device D] [--filter REGEX] [--repeat R]
[--out DIR] [--name STEM]``.

Reads the cases of ``benchmarks/cases.toml``, runs each on the device, prints one line per
figure (``name.metric value``), and writes ``DIR/STEM.json`` (default
``benchmarks/results/gpu.json`` or ``cpu.json``, by the device: the device name, versions, git
revision, every figure with min/median/max) and a Markdown table beside it.
Speed is measured here, never asserted in tests.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import json
import os
import platform
import re
import subprocess
import sys
import time
import tomllib
from pathlib import Path

HERE = Path(__file__).resolve().parent


def git_revision() -> str:
    """The checkout's commit, or LIGHTFALL_GIT_REVISION where the tree has no .git (the copy on
    the GPU machine: benchmarks/gpu_run.sh sets it from .gpu/proj/REVISION)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("LIGHTFALL_GIT_REVISION", "unknown")


def versions() -> dict:
    import numpy
    import warp

    out = {"python": platform.python_version(), "warp": warp.config.version, "numpy": numpy.__version__}
    try:
        from lightfall.output.stage import usd_version

        out["usd"] = usd_version()
    except ImportError:
        pass
    return out


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def add_derived(results: list[dict]) -> None:
    """Roofline fraction of the advance figures and ratios of baselines to lightfall."""
    bw = next((r["value"] for r in results if r["name"] == "copy_bandwidth"), None)
    lightfall = {r["n"]: r["value"] for r in results if re.fullmatch(r"advance(_graph)?\.\d+", r["name"])}
    for r in results:
        if bw and r["name"].startswith("advance") and "bytes_per_step" in r:
            r["roofline_fraction"] = r["value"] * r["bytes_per_step"] / bw
        if r.get("baseline") and r.get("n") in lightfall:
            r["lightfall_speedup"] = lightfall[r["n"]] / r["value"]


def markdown(meta: dict, results: list[dict]) -> str:
    lines = [f"# Benchmarks on {meta['device_name']} ({meta['device']})", "",
             f"git {meta['git']}, {meta['date']}, " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()), "",
             "| figure | metric | median | min | max | notes |", "|---|---|---:|---:|---:|---|"]
    for r in results:
        notes = []
        if "roofline_fraction" in r:
            notes.append(f"{r['bytes_per_step']:g} B/step, {100 * r['roofline_fraction']:.0f} % of copy bandwidth")
        if "lightfall_speedup" in r:
            notes.append(f"lightfall {r['lightfall_speedup']:.3g}x faster")
        if r.get("note"):
            notes.append(r["note"])
        lines.append(f"| {r['name']} | {r['metric']} | {r['median']:.4g} | {r['min']:.4g} | {r['max']:.4g} | {'; '.join(notes)} |")
    return "\n".join(lines) + "\n"


def _write(out: Path, stem: str, meta: dict, results: list[dict]) -> None:
    rows = [dict(r) for r in results]
    add_derived(rows)
    (out / f"{stem}.json").write_text(json.dumps({"meta": meta, "results": rows}, indent=1))
    (out / f"{stem}.md").write_text(markdown(meta, rows))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="Warp device (default: cuda:0 when there is one, else cpu)")
    ap.add_argument("--filter", default=None, help="run only cases whose name matches this regex")
    ap.add_argument("--repeat", type=int, default=None, help="timings per figure (overrides the cases)")
    ap.add_argument("--out", default=str(HERE / "results"), help="folder for the JSON and Markdown results")
    ap.add_argument("--name", default=None,
                    help="file name of the results without extension (default: gpu or cpu, by the device)")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    device = wp.get_device(args.device or ("cuda:0" if wp.is_cuda_available() else "cpu"))
    cases = tomllib.loads((HERE / "cases.toml").read_text())["case"]
    results: list[dict] = []
    meta = {"device": str(device), "device_name": device.name if device.is_cuda else cpu_name(),
            "git": git_revision(), "date": datetime.datetime.now().isoformat(timespec="seconds"), "versions": versions(),
            "argv": sys.argv[1:]}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = args.name or ("gpu" if device.is_cuda else "cpu")
    selected = [c for c in cases if not args.filter or re.search(args.filter, c["name"])]
    for case in selected:
        kw = dict(case.get("args", {}))
        kw.update(case.get("args_gpu" if device.is_cuda else "args_cpu", {}))
        if args.repeat:
            kw["repeat"] = args.repeat
        if "n_values" in kw and not kw["n_values"]:
            continue
        module = importlib.import_module(f"benchmarks.{case['module']}")
        if not case.get("host_only"):
            kw["device"] = device
        t0 = time.perf_counter()
        try:
            rows = module.run(**kw)
        except Exception as e:  # a failed case is reported, the others still run
            print(f"{case['name']}.error {type(e).__name__}: {e}", file=sys.stderr)
            continue
        for r in rows:
            print(f"{r['name']}.{r['metric']} {r['value']:.4g}", flush=True)
        print(f"{case['name']}.case_wall_s {time.perf_counter() - t0:.1f}", file=sys.stderr, flush=True)
        results.extend(rows)
        # the results so far, rewritten after every case: a run cut short still leaves its figures
        _write(out, stem, dict(meta, complete=False), results)
    _write(out, stem, dict(meta, complete=True), results)
    print(f"results: {out / (stem + '.json')}, {out / (stem + '.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
