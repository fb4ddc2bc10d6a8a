"""Peak device memory per body: what the Model, State and (shared) database and wind grid take,
measured from Warp's allocator on CUDA (the mempool's high-water mark, in a fresh process per
size, so that no earlier allocation of the runner counts) and from the arrays' sizes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import warp as wp


def device_bytes(n: int, device: str) -> int:
    """Mempool high-water mark (bytes) of this process after building a Simulator of ``n``
    bench bodies on ``device`` and advancing it one frame."""
    from benchmarks.advance import population
    from lightfall.physics.database import load_database
    from lightfall.simulation.simulator import Simulator

    wp.config.log_level = wp.LOG_WARNING
    device = wp.get_device(device)
    before = wp.get_mempool_used_mem_current(device)
    sim = Simulator(population(n, load_database(), device), fps=60.0, use_graph=False)
    sim.step()
    wp.synchronize_device(device)
    return wp.get_mempool_used_mem_high(device) - before


def run(device="cpu", n_values=(1_000_000,), repeat: int = 1) -> list[dict]:
    from lightfall.output.run import estimate_memory

    device = wp.get_device(device)
    out = []
    for n in n_values:
        n = int(n)
        if device.is_cuda:
            code = ("import sys, json; from benchmarks.memory import device_bytes; "
                    "print(json.dumps(device_bytes(int(sys.argv[1]), sys.argv[2])))")
            proc = subprocess.run([sys.executable, "-c", code, str(n), str(device)], capture_output=True, text=True,
                                  cwd=Path(__file__).resolve().parent.parent, check=True)
            used = json.loads(proc.stdout.strip().splitlines()[-1])
            note = "CUDA mempool high-water mark of a fresh process (Model, State, database, gather scratch)"
        else:
            used = estimate_memory(n)["device_bytes"]
            note = "sum of the Model and State array sizes"
        per = used / n
        out.append({"name": f"device_memory.{n}", "metric": "bytes_per_body", "value": per, "min": per,
                    "median": per, "max": per, "n": n, "note": note})
    return out
