"""The GPU's advance kernels under register caps, fast math, block sizes, the ways a step takes
its splicing bodies and bodies grouped or mixed, side by side: for each (cap, fast math,
compacting block) triple (CUDA ``__maxnreg__``, 0 = the compiler's choice; the threads per
block of ``lightfall.kernels.compacted``) a fresh process imports the kernels with
LIGHTFALL_CUDA_MAX_REGISTERS, LIGHTFALL_CUDA_FAST_MATH and LIGHTFALL_CUDA_COMPACT_BLOCK set and
times :mod:`benchmarks.advance` for each block size, step (``fps_values``) and variant. Names:
``advance_tune.r<cap>[.fast][.cb<compact block>].b<block>[.fps<f>].<splices>.<grouped|mixed>.<n>``
(fps named when not 60, the compacting block when not 256; ``<splices>``: ``inline``,
``deferred`` or ``compacted``, the last with its own block size whatever ``b``). GPU only."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path


def run(device="cuda:0", n_values=(4_000_000,), caps=(0, 64, 96), fast_math=(1, 0), block_dims=(256,),
        frames: int = 50, repeat: int = 2, warmup_frames: int = 300, fps_values=(60.0,),
        variants=(("deferred", True), ("inline", True), ("deferred", False), ("inline", False)),
        compact_blocks=(256,)) -> list[dict]:
    """``variants``: (splices, group_bodies) pairs; every cap with every ``fast_math`` and
    every ``compact_blocks``."""
    import warp as wp

    device = wp.get_device(device)
    if not device.is_cuda:
        return []
    rows = []
    for cap, fast, cb in [(c, f, b) for c in caps for f in fast_math for b in compact_blocks]:
        tag = f"r{cap}{'.fast' if fast else ''}{'' if cb == 256 else f'.cb{cb}'}"
        code = ("import sys, json; import warp as wp; wp.config.log_level = wp.LOG_WARNING; "
                "from benchmarks.advance import run; rows = []\n"
                "for b in json.loads(sys.argv[2]):\n"
                "  for f in json.loads(sys.argv[9]):\n"
                "    for d, g in json.loads(sys.argv[7]):\n"
                "        rows += [dict(r, block_dim=b) for r in run(sys.argv[1], n_values=json.loads(sys.argv[3]), "
                "frames=int(sys.argv[4]), repeat=int(sys.argv[5]), block_dim=b, splices=d, group_bodies=g, "
                "warmup_frames=int(sys.argv[8]), fps=f, "
                "prefix=f\"advance_tune.{sys.argv[6]}.b{b}{'' if f == 60.0 else f'.fps{f:g}'}."
                "{d}.{'grouped' if g else 'mixed'}\")]\n"
                "print(json.dumps(rows))")
        env = dict(os.environ, LIGHTFALL_CUDA_MAX_REGISTERS=str(cap), LIGHTFALL_CUDA_FAST_MATH=str(int(fast)),
                   LIGHTFALL_CUDA_COMPACT_BLOCK=str(cb))
        proc = subprocess.run([sys.executable, "-c", code, str(device), json.dumps(list(block_dims)),
                               json.dumps([int(n) for n in n_values]), str(frames), str(repeat), tag,
                               json.dumps([[str(d), bool(g)] for d, g in variants]), str(warmup_frames),
                               json.dumps([float(f) for f in fps_values])],
                              capture_output=True, text=True, env=env, cwd=Path(__file__).resolve().parent.parent)
        if proc.returncode != 0:
            print(f"advance_tune.{tag}.error {proc.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
            continue
        for r in json.loads(proc.stdout.strip().splitlines()[-1]):
            # named by the variant's own tags
            r["name"] = re.sub(r"_graph|_inline|_deferred|_compacted|_ungrouped|_fps[^_]*?(?=_|\.[0-9]+$)", "", r["name"])
            r["max_registers"] = cap
            r["fast_math"] = bool(fast)
            r["compact_block"] = cb
            rows.append(r)
            print(f"{r['name']}.{r['metric']} {r['value']:.4g}", file=sys.stderr, flush=True)  # kept if cut short
    return rows
