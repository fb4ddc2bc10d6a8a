"""Where the advance kernels' warps wait, by source line: Nsight Compute's warp-state samples
of each profiled launch, summed per line of lightfall's kernels (the Python lines that Warp's
generated CUDA points at with ``#line``; built with line information: profile_advance
``--lineinfo``).

``python -m benchmarks.ncu_lines --skip S --count C [--top K] [--out DIR] -- N [profile_advance options]``
profiles launches S .. S + C - 1 of ``advance*`` kernels in ``python -m benchmarks.profile_advance
N ... --lineinfo`` and prints, per kernel, the K lines with the most samples (their share, the
excess L2 sectors of their global accesses where Nsight reports them) with the line's text.
``--out DIR`` keeps the source pages (``ncu_source_<view>.csv.gz``, the views ``cuda,sass`` and
``sass``). Needs ``ncu`` on the PATH (or in /usr/local/cuda/bin) and a GPU.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def find_ncu() -> str | None:
    found = shutil.which("ncu")
    if found:
        return found
    for c in [Path("/usr/local/cuda/bin/ncu"), *sorted(Path("/opt/nvidia/nsight-compute").glob("*/ncu"))]:
        if c.exists():
            return str(c)
    return None


def column(header: list[str], *needles: str) -> int | None:
    """The first column whose name holds every needle (case-insensitive)."""
    for k, name in enumerate(header):
        if all(n.lower() in name.lower() for n in needles):
            return k
    return None


def number(text: str) -> float:
    try:
        return float(text.replace(",", ""))
    except ValueError:
        return 0.0


def summarize(text: str, top: int) -> list[str]:
    """The top lines of each kernel's block of the CSV source page (``ncu --page source --csv``)."""
    lines: list[str] = []
    blocks: list[list[list[str]]] = []
    names: list[str] = []
    for row in csv.reader(io.StringIO(text)):
        if not row:
            continue
        if len(row) == 1 or (row[0].startswith("Kernel") or "advance" in row[0] and len(row) <= 3):
            names.append(" ".join(row))
            blocks.append([])
            continue
        if not blocks:
            names.append("(kernel)")
            blocks.append([])
        blocks[-1].append(row)
    for name, rows in zip(names, blocks):
        header_at = next((k for k, r in enumerate(rows) if column(r, "source") is not None
                          and column(r, "stall", "sampl") is not None), None)
        if header_at is None:
            lines.append(f"{name}: no source table (columns: {rows[0] if rows else []})")
            continue
        header = rows[header_at]
        src = column(header, "source")
        stall = column(header, "stall", "sampl", "all") or column(header, "stall", "sampl")
        excess = column(header, "excessive") or column(header, "excess")
        body = rows[header_at + 1:]
        total = sum(number(r[stall]) for r in body if len(r) > stall) or 1.0
        ranked = sorted(body, key=lambda r: -number(r[stall]) if len(r) > stall else 0.0)[:top]
        lines.append(f"== {name}: {total:.0f} samples; columns: source {header[src]!r}, {header[stall]!r}"
                     + (f", {header[excess]!r}" if excess is not None else ""))
        for r in ranked:
            share = number(r[stall]) / total
            extra = f" excess {r[excess]}" if excess is not None and len(r) > excess else ""
            lines.append(f"{share:6.1%}{extra} | {' '.join(r[src].split())[:140]}")
    return lines


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest = []
    if "--" in argv:
        k = argv.index("--")
        argv, rest = argv[:k], argv[k + 1:]
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ncu_lines")
    ap.add_argument("--skip", type=int, default=300)
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ncu = find_ncu()
    if ncu is None:
        print("ncu_lines: no ncu found (PATH, /usr/local/cuda/bin, /opt/nvidia/nsight-compute)")
        return 1
    with tempfile.TemporaryDirectory() as tmp:
        rep = os.path.join(tmp, "lines")
        cmd = [ncu, "--clock-control", "none", "-k", "regex:advance", "--launch-skip", str(args.skip),
               "--launch-count", str(args.count), "--import-source", "yes", "--section", "SourceCounters",
               "--section", "WarpStateStats", "-o", rep, sys.executable, "-m", "benchmarks.profile_advance", *rest,
               "--lineinfo"]
        run = subprocess.run(cmd, capture_output=True, text=True)
        print("\n".join(x for x in run.stdout.splitlines() if x.startswith(("profile_advance", "==ERROR"))))
        if not os.path.exists(rep + ".ncu-rep"):
            print(f"ncu_lines: no report ({run.returncode}): {run.stderr[-2000:]}")
            return 1
        # the source page with the metrics per line (cuda) and per instruction (sass, its
        # source line beside it where the build kept line information)
        found = 0
        for view in ("cuda,sass", "sass"):
            page = subprocess.run([ncu, "-i", rep + ".ncu-rep", "--page", "source", "--csv", "--print-source", view],
                                  capture_output=True, text=True)
            if args.out:
                Path(args.out).mkdir(parents=True, exist_ok=True)
                with gzip.open(Path(args.out) / f"ncu_source_{view.replace(',', '_')}.csv.gz", "wt") as f:
                    f.write(page.stdout)
            if page.returncode != 0 or not page.stdout.strip():
                print(f"ncu_lines: no source page {view} ({page.returncode}): {page.stderr[-1000:]}")
                continue
            lines = summarize(page.stdout, args.top)
            found += sum(line.startswith("==") for line in lines)
            print(f"== view {view}")
            print("\n".join(lines))
        return 0 if found else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
