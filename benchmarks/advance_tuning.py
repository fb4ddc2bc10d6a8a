"""The GPU's advance kernels under register caps, fast math, block sizes, splices deferred or
inline and bodies grouped or mixed, side by side: for each (cap, fast math) pair (CUDA
``__maxnreg__``, 0 = the compiler's choice) a fresh process imports the kernels with
LIGHTFALL_CUDA_MAX_REGISTERS and LIGHTFALL_CUDA_FAST_MATH set and times
:mod:`benchmarks.advance` for each block size, step (``fps_values``) and variant. Names:
``advance_tune.r<cap>[.fast].b<block>[.fps<f>].<defer|single>.<grouped|mixed>.<n>`` (fps
named when not 60; ``single``: splices inline, the default). GPU only."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path


def run(device="cuda:0", n_values=(4_000_000,), caps=(0, 64, 96), fast_math=(1, 0), block_dims=(256,),
        frames: int = 50, repeat: int = 2, warmup_frames: int = 300, fps_values=(60.0,),
        variants=((True, True), (False, True), (True, False), (False, False))) -> list[dict]:
    """``variants``: (defer_splices, group_bodies) pairs; every cap with every ``fast_math``."""
    import warp as wp

    device = wp.get_device(device)
    if not device.is_cuda:
        return []
    rows = []
    for cap, fast in [(c, f) for c in caps for f in fast_math]:
        tag = f"r{cap}{'.fast' if fast else ''}"
        code = ("import sys, json; import warp as wp; wp.config.log_level = wp.LOG_WARNING; "
                "from benchmarks.advance import run; rows = []\n"
                "for b in json.loads(sys.argv[2]):\n"
                "  for f in json.loads(sys.argv[9]):\n"
                "    for d, g in json.loads(sys.argv[7]):\n"
                "        rows += [dict(r, block_dim=b) for r in run(sys.argv[1], n_values=json.loads(sys.argv[3]), "
                "frames=int(sys.argv[4]), repeat=int(sys.argv[5]), block_dim=b, defer_splices=d, group_bodies=g, "
                "warmup_frames=int(sys.argv[8]), fps=f, "
                "prefix=f\"advance_tune.{sys.argv[6]}.b{b}{'' if f == 60.0 else f'.fps{f:g}'}."
                "{'defer' if d else 'single'}.{'grouped' if g else 'mixed'}\")]\n"
                "print(json.dumps(rows))")
        env = dict(os.environ, LIGHTFALL_CUDA_MAX_REGISTERS=str(cap), LIGHTFALL_CUDA_FAST_MATH=str(int(fast)))
        proc = subprocess.run([sys.executable, "-c", code, str(device), json.dumps(list(block_dims)),
                               json.dumps([int(n) for n in n_values]), str(frames), str(repeat), tag,
                               json.dumps([[bool(d), bool(g)] for d, g in variants]), str(warmup_frames),
                               json.dumps([float(f) for f in fps_values])],
                              capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parent.parent)
        if proc.returncode != 0:
            print(f"advance_tune.{tag}.error {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            continue
        for r in json.loads(proc.stdout.strip().splitlines()[-1]):
            # named by the variant's own tags
            r["name"] = re.sub(r"_graph|_deferred|_ungrouped|_fps[^_]*?(?=_|\.[0-9]+$)", "", r["name"])
            r["max_registers"] = cap
            r["fast_math"] = bool(fast)
            rows.append(r)
            print(f"{r['name']}.{r['metric']} {r['value']:.4g}", file=sys.stderr, flush=True)  # kept if cut short
    return rows
