"""The files of one or more device calls of benchmarks/gpu_run.sh, filed as results:
``python -m benchmarks.gpu_results DIR [DIR ...] [--out benchmarks/results] [--suffix S]``.

Each DIR holds what a call brought back (log.txt, gpu.json / gpu.md, shot.jsonl,
end-to-end.jsonl, cuda-tests.txt, ncu.txt; any of them may be missing: a call cut short, or a
part skipped). The card and the revision are read from the files (``meta.device_name`` and
``meta.git`` of gpu.json, a shot line's, cuda-tests.txt's header), and the results written as

- ``<card>-<rev><suffix>.json`` / ``.md``: the benchmark runner's figures (gpu.json / gpu.md;
  several calls' one after another, each call's command line in ``meta.calls``);
- ``<card>-<rev><suffix>-shot-<split>.json``: one a line of shot.jsonl (``{"device_name",
  "git", "body_steps_per_s": {case: [...]}, ...}``), a staged baseline's line (``SHOT_OLD``)
  as ``...-shot-<split>-baseline-<its rev>.json``;
- ``<card>-<rev><suffix>-end-to-end.json``: ``{"device_name", "git", "runs": [...]}``;
- ``<card>-<rev><suffix>-cuda-tests.txt``: the CUDA pass of the tests, whole;
- ``<card>-<rev><suffix>-log.md``: every call's log.txt and the Nsight Compute summaries.

and a summary printed (the figures docs/performance.md quotes). Nothing is measured here.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: Lines of ncu.txt that the log keeps (the rest is in the call's ncu.txt, not filed).
NCU_LINES = re.compile(r"^==|profile_advance|advance_|Duration|Registers Per|Achieved Occupancy|Branch Efficiency|"
                       r"Avg\. Divergent|thread_inst_executed_per|Memory Throughput|DRAM Throughput|Local|Stall|"
                       r"Warp Cycles Per|No Eligible")


def card_name(device_name: str) -> str:
    """``"NVIDIA H200"`` -> ``"h200"``: the results' file prefix."""
    words = [w for w in re.split(r"[^A-Za-z0-9]+", device_name) if w and w.lower() not in ("nvidia", "tesla")]
    return "-".join(w.lower() for w in words[:1]) or "gpu"


def _lines(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def collect(dirs: list[Path]) -> dict:
    """What the calls' folders hold: meta (device_name, git), the benchmark runner's results,
    the shot lines, the end-to-end runs, the test log, the logs and the Nsight summaries."""
    got = {"device_name": None, "git": None, "bench": None, "bench_md": None, "shot": [], "runs": [],
           "tests": [], "logs": [], "ncu": []}
    for d in dirs:
        bench = d / "gpu.json"
        if bench.is_file():
            one = json.loads(bench.read_text())
            meta = one.get("meta", {})
            got["device_name"] = got["device_name"] or meta.get("device_name")
            got["git"] = got["git"] or meta.get("git")
            md = (d / "gpu.md").read_text() if (d / "gpu.md").is_file() else None
            if got["bench"] is None:
                got["bench"], got["bench_md"] = one, md
            else:
                # a later call's cases after the earlier's, each call's command line in meta.calls
                first = got["bench"]["meta"]
                first.setdefault("calls", [{"argv": first.get("argv"), "date": first.get("date")}])
                first["calls"].append({"argv": meta.get("argv"), "date": meta.get("date")})
                first["complete"] = bool(first.get("complete")) and bool(meta.get("complete"))
                got["bench"]["results"] = got["bench"].get("results", []) + one.get("results", [])
                if md:
                    got["bench_md"] = (got["bench_md"] + "\n" if got["bench_md"] else "") + md
        for line in _lines(d / "shot.jsonl"):
            got["shot"].append(line)
            got["device_name"] = got["device_name"] or line.get("device_name")
            if not line.get("baseline"):  # a staged baseline's line carries its own revision
                got["git"] = got["git"] or line.get("git")
        got["runs"].extend(_lines(d / "end-to-end.jsonl"))
        tests = d / "cuda-tests.txt"
        if tests.is_file() and "== shard" in tests.read_text():
            text = tests.read_text()
            got["tests"].append(text)
            head = text.splitlines()[:3]
            if len(head) > 1 and not got["device_name"]:
                got["device_name"] = head[1].strip()
            rev = next((h.split()[1] for h in head if h.startswith("revision ")), None)
            got["git"] = got["git"] or rev
        if (d / "log.txt").is_file():
            got["logs"].append((d.name, (d / "log.txt").read_text()))
        if (d / "ncu.txt").is_file():
            got["ncu"].append((d.name, [x for x in (d / "ncu.txt").read_text().splitlines() if NCU_LINES.search(x)]))
    return got


def summary(got: dict) -> list[str]:
    """The figures docs/performance.md quotes, a line each."""
    out = [f"device {got['device_name']}, revision {got['git']}"]
    for log in got["logs"]:
        out += [line for line in log[1].splitlines() if line.startswith("baseline ")]
    for r in (got["bench"] or {}).get("results", []):
        name = r.get("name", "")
        if (name.startswith(("advance", "setup.", "setup_w")) and r.get("metric") in ("body_steps_per_s", "s")) \
                or name.startswith("terrain_query."):
            out.append(f"{r['name']} {r['metric']} {r['median']:.4g} (min {r['min']:.4g}, max {r['max']:.4g})")
    for line in got["shot"]:
        rates = {k: sorted(v)[len(v) // 2] for k, v in line.get("body_steps_per_s", {}).items()}
        flat = rates.get("flat")
        cases = ", ".join(f"{k} {v:.3g} ({v / flat:.3f})" if flat else f"{k} {v:.3g}" for k, v in rates.items())
        which = f" (baseline {line['baseline']})" if line.get("baseline") else ""
        if line.get("triangle_grid", "on") != "on":
            which += f" (triangle grid {line['triangle_grid']})"
        if line.get("near_max_registers") is not None:
            which += f" (near launch capped at {line['near_max_registers']})"
        out.append(f"shot split {line.get('split')}{which}: {cases}")
    for run in got["runs"]:
        out.append(f"end to end: {run.get('frames')} frames, {run.get('writers')} writer(s): wall {run.get('wall_s', 0):.2f} s, "
                   f"set-up {run.get('wall_s', 0) - run.get('loop_s', 0):.2f} s, frame loop "
                   f"{run.get('loop_body_frames_per_s', 0):.3g} body-frames/s")
    for text in got["tests"]:
        ends = [line for line in text.splitlines() if re.search(r"\d+ (passed|failed)", line) and "==" not in line[:2]]
        total = {k: sum(int(m) for line in ends for m in re.findall(rf"(\d+) {k}", line))
                 for k in ("passed", "failed", "skipped")}
        out += ends + [f"CUDA tests: {total['passed']} passed, {total['failed']} failed, {total['skipped']} skipped "
                       f"({len(ends)} shards)"]
    return out


def write(got: dict, out: Path, suffix: str = "") -> list[Path]:
    """The results files (module docstring); returns their paths."""
    if not got["device_name"] or not got["git"]:
        raise SystemExit("gpu_results: no device name or revision in these folders (no gpu.json, shot.jsonl or "
                         "cuda-tests.txt)")
    stem = f"{card_name(got['device_name'])}-{got['git']}{suffix}"
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def put(name: str, text: str) -> None:
        path = out / name
        path.write_text(text)
        written.append(path)

    if got["bench"] is not None:
        put(f"{stem}.json", json.dumps(got["bench"], indent=1))
        if got["bench_md"]:
            put(f"{stem}.md", got["bench_md"])
    for line in got["shot"]:
        name = f"{stem}-shot-{line.get('split', 'default')}"
        if line.get("triangle_grid", "on") != "on":
            name += f"-grid-{line['triangle_grid']}"
        if line.get("near_max_registers") is not None:
            name += f"-near-r{line['near_max_registers']}"
        if line.get("baseline"):
            name += f"-baseline-{line['baseline']}"
        put(f"{name}.json", json.dumps(line, indent=1))
    if got["runs"]:
        put(f"{stem}-end-to-end.json", json.dumps({"device_name": got["device_name"], "git": got["git"],
                                                  "runs": got["runs"]}, indent=1))
    if got["tests"]:
        put(f"{stem}-cuda-tests.txt", "\n".join(got["tests"]))
    if got["logs"] or got["ncu"]:
        parts = [f"# {stem}: device log ({got['device_name']})", ""]
        for name, text in got["logs"]:
            parts += [f"## log.txt ({name})", "", "```", text.rstrip(), "```", ""]
        for name, lines in got["ncu"]:
            parts += [f"## Nsight Compute ({name})", "", "```", *lines, "```", ""]
        put(f"{stem}-log.md", "\n".join(parts))
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="the folders the device calls' files came back in, in order")
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--suffix", default="", help="after <card>-<rev> in every file name (e.g. --suffix=-near)")
    args = ap.parse_args(argv)
    got = collect(args.dirs)
    for path in write(got, args.out, args.suffix):
        print(f"wrote {path}")
    print("\n".join(summary(got)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
