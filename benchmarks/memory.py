"""Peak device memory per body: what the Model, State and (shared) database and wind grid take,
measured from Warp's allocator on CUDA (mempool high-water mark) and from the arrays' sizes."""

from __future__ import annotations

import warp as wp


def run(device="cpu", n_values=(1_000_000,), repeat: int = 1) -> list[dict]:
    from benchmarks.advance import population
    from lightfall.database import load_database
    from lightfall.run import estimate_memory
    from lightfall.simulator import Simulator

    device = wp.get_device(device)
    db = load_database()
    out = []
    for n in n_values:
        n = int(n)
        before = wp.get_mempool_used_mem_current(device) if device.is_cuda else 0
        sim = Simulator(population(n, db, device), fps=60.0, use_graph=False)
        sim.step()
        wp.synchronize_device(device)
        if device.is_cuda:
            used = wp.get_mempool_used_mem_high(device) - before
            note = "CUDA mempool high-water mark over the run's allocations"
        else:
            used = estimate_memory(n)["device_bytes"]
            note = "sum of the Model and State array sizes"
        per = used / n
        out.append({"name": f"device_memory.{n}", "metric": "bytes_per_body", "value": per, "min": per,
                    "median": per, "max": per, "n": n, "note": note})
        del sim
    return out
