"""The work of a live-view restart (``lightfall view``, docs/design.md §16), in wall time and in
the process's CPU time: the CPU time does not grow with other jobs' load on a shared machine as
the wall time does. Each restart is the view's own: the scene reloaded with the control's new
value and the pipeline run to its first frame on the host (a sink that takes one frame):

- ``seed``: a new seed (the bodies sampled again; in a wind, its field synthesised again);
- ``wind_speed`` / ``wind_direction``: the bodies kept and the wind's field transformed from the
  first synthesis (``lightfall.shot.wind.Wind``'s ``like``);
- ``wind_synthesis``: the same speed changes with the field synthesised afresh (the restart
  before the transform) for comparison.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from lightfall.output.run import simulate
from lightfall.output.sinks import FrameSink
from lightfall.physics.database import load_database
from lightfall.scene.population import sample_population
from lightfall.scene.schema import load_scene, scaled

ROOT = Path(__file__).resolve().parents[1]


class FirstFrame(FrameSink):
    """Takes the first frame to the host, then is done; keeps the simulator's wind."""

    def attach(self, sim) -> None:
        self.wind = sim.wind

    def take(self, code: int, sim) -> None:
        sim.frame_to_host()
        self.done = True


def run(device="cpu", scene: str = "tree", count_scale: float = 5.0, speed: float = 2.0, restarts: int = 5,
        repeat: int | None = None) -> list[dict]:
    database = load_database()
    path = ROOT / "scenes" / f"{scene}.toml"

    def restart(seed, u, direction, *, population=None, like=None):
        t0, c0 = time.perf_counter(), time.process_time()
        s = scaled(load_scene(path, {"scene.seed": seed, "wind.speed": u, "wind.direction": direction}), count_scale)
        sink = FirstFrame()
        simulate(s, [sink], device=device, database=database, population=population, wind_like=like)
        return time.perf_counter() - t0, time.process_time() - c0, sink.wind, s

    _, _, first, s0 = restart(18, speed, 0.0)  # the view's first scene, in a wind (kernels compiled)
    population = sample_population(s0)
    kinds = {
        "seed": [restart(19 + k, speed, 0.0) for k in range(restarts)],
        "wind_speed": [restart(18, speed + 0.5 * (k + 1), 0.0, population=population, like=first)
                       for k in range(restarts)],
        "wind_direction": [restart(18, speed, 30.0 * (k + 1), population=population, like=first)
                           for k in range(restarts)],
        "wind_synthesis": [restart(18, speed + 0.5 * (k + 1), 0.0) for k in range(restarts)],
    }
    rows = []
    n = s0.total_count
    for kind, runs in kinds.items():
        for metric, values in (("wall_s", [r[0] for r in runs]), ("cpu_s", [r[1] for r in runs])):
            rows.append({"name": f"view_restart.{scene}.{n}.{kind}", "metric": metric,
                         "value": statistics.median(values), "min": min(values), "median": statistics.median(values),
                         "max": max(values), "samples": values,
                         "note": f"{restarts} restarts in a {speed:g} m/s wind, to the first frame on the host"})
    return rows


if __name__ == "__main__":
    for row in run():
        print(row["name"], row["metric"], round(row["median"], 4))
