"""The GPU's deferring advance kernels under register caps and block sizes, side by side:
for each cap (CUDA ``__maxnreg__``; 0 = the compiler's choice) a fresh process imports the
kernels with LIGHTFALL_CUDA_MAX_REGISTERS set and times :mod:`benchmarks.advance` at each
block size. Names: ``advance_tune.r<cap>.b<block>.<n>``. GPU only."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def run(device="cuda:0", n_values=(4_000_000,), caps=(0, 128, 96, 64), block_dims=(256, 128), frames: int = 50,
        repeat: int = 2) -> list[dict]:
    import warp as wp

    device = wp.get_device(device)
    if not device.is_cuda:
        return []
    rows = []
    for cap in caps:
        code = ("import sys, json; import warp as wp; wp.config.log_level = wp.LOG_WARNING; "
                "from benchmarks.advance import run; rows = []\n"
                "for b in json.loads(sys.argv[2]):\n"
                "    rows += [dict(r, block_dim=b) for r in run(sys.argv[1], n_values=json.loads(sys.argv[3]), "
                "frames=int(sys.argv[4]), repeat=int(sys.argv[5]), block_dim=b, "
                "prefix=f'advance_tune.r{sys.argv[6]}.b{b}')]\n"
                "print(json.dumps(rows))")
        env = dict(os.environ, LIGHTFALL_CUDA_MAX_REGISTERS=str(cap))
        proc = subprocess.run([sys.executable, "-c", code, str(device), json.dumps(list(block_dims)),
                               json.dumps([int(n) for n in n_values]), str(frames), str(repeat), str(cap)],
                              capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parent.parent)
        if proc.returncode != 0:
            print(f"advance_tune.r{cap}.error {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            continue
        for r in json.loads(proc.stdout.strip().splitlines()[-1]):
            r["name"] = r["name"].replace("_graph", "")
            r["max_registers"] = cap
            rows.append(r)
    return rows
