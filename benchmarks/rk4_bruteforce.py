"""Baseline: brute-force RK4 of Eq. 4 for every body (what a physically based user would run
instead of the trajectory database), in Warp on the same device, one thread per body.

Eq. 4 in its nondimensional reading (m = g = chord = 1) has the time unit sqrt(L / g); for the
aluminium coin of docs/design.md's example bodies (L = 2 cm) that is 45 ms, so one 60 fps frame
is 0.37 units and, at the step dt = 0.002 the database is built with (RK4 on Eq. 4 needs it: lightfall.physics.database), 185 RK4
steps. The figure is body-frames per second (one frame of pose per body), comparable to the
advance kernel's body-steps at one step per frame.
"""

from __future__ import annotations

import math
import time

import warp as wp

FPS = 60.0
CHORD = 0.02  # m
DT = 0.002  # model time units


def run(device="cpu", n_values=(1_000, 100_000), frames: int = 2, repeat: int = 3) -> list[dict]:
    from lightfall.physics.orientation import Eq4Params, integrate

    device = wp.get_device(device)
    unit = math.sqrt(CHORD / 9.81)
    t_frame = 1.0 / FPS / unit
    results = []
    for n in n_values:
        n = int(n)
        params = [Eq4Params()] * n
        t_end = frames * t_frame
        integrate(params, t_end=DT * 4, dt=DT, record_from=DT * 4, device=device)  # compile and warm up
        rates = []
        for _ in range(repeat):
            wp.synchronize_device(device)
            t0 = time.perf_counter()
            integrate(params, t_end=t_end, dt=DT, record_from=t_end, device=device)
            wp.synchronize_device(device)
            rates.append(n * frames / (time.perf_counter() - t0))
        rates.sort()
        results.append({"name": f"rk4_eq4.{n}", "metric": "body_frames_per_s", "value": rates[len(rates) // 2],
                        "min": rates[0], "median": rates[len(rates) // 2], "max": rates[-1], "n": n,
                        "baseline": True, "rk4_steps_per_frame": round(t_frame / DT),
                        "note": f"{round(t_frame / DT)} RK4 steps of Eq. 4 per 60 fps frame"})
    return results
