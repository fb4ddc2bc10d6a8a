"""Golden trajectories of the two advance kernels, committed beside this module as small .npz
files and compared frame by frame by tests/test_golden.py:

- ``default.npz``: the default kernel (flat ground) with 12 bodies, two of each main regime,
  started in every motion, some landing, in a 2D turbulent wind with the response lag and
  Eq. 19's orientation noise; 48 frames at 24 fps, 2 substeps;
- ``shot.npz``: the shot kernel (a height-field terrain collider, a box collider that keeps what
  touches it, a wind volume) with 8 bodies released over the terrain; the same frames.

Each holds, per frame and body, the position, orientation, velocity, angular velocity
(float32), the flags and the database segment index. They are the kernels' own output, not an
independent model: they catch any change of a path. When a change is meant to move paths
(say so in the commit), regenerate both from the repository root with

    python -m tests.golden regen

(CPU, the default trajectory database).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import warp as wp

from lightfall.kernels.flags import MOTION_COUNT, Motion
from lightfall.kernels.landing import Outline, Response
from lightfall.physics.database import load_database
from lightfall.shot.colliders import ColliderSet, heightfield_triangles
from lightfall.shot.wind import Wind, WindSettings, WindVolume, volume_from_grid
from lightfall.simulation.simulator import Simulator, build_model

FOLDER = Path(__file__).resolve().parent
CASES = ("default", "shot")
FRAMES = 48
FLOATS = ("position", "orientation", "velocity", "angular_velocity")


def _bodies(n: int, regime, xy: float, heights, rng) -> dict:
    """build_model's per-body arguments of ``n`` bodies (SI units)."""
    return dict(speed=rng.uniform(0.3, 1.2, n), chord=rng.uniform(0.01, 0.06, n), regime=regime,
                release_time=rng.uniform(0.0, 0.3, n),
                release_position=np.column_stack([rng.uniform(-xy, xy, n), rng.uniform(-xy, xy, n),
                                                  rng.uniform(*heights, n)]),
                half_size=np.column_stack([rng.uniform(0.01, 0.04, n), rng.uniform(0.005, 0.02, n)]),
                outline=np.arange(n) % 2 * int(Outline.ELLIPSE), body_id=rng.permutation(10 * n)[:n])


def simulator(case: str, database, device) -> Simulator:
    """The Simulator of golden case ``case`` (one of :data:`CASES`)."""
    rng = np.random.default_rng(5)
    if case == "default":
        regime = np.repeat(np.arange(1, MOTION_COUNT + 1), 2)
        model = build_model(**_bodies(len(regime), regime, 1.0, (0.6, 2.5), rng), seed=5, database=database,
                            initial=np.full(MOTION_COUNT, 1.0 / MOTION_COUNT), device=device, group_bodies=False)
        wind = Wind(WindSettings(speed=3.0, reference_height=3.0, cells=16, cell_size=0.5, seed=2, direction=30.0,
                                 time_slices=8), device)
        return Simulator(model, fps=24.0, substeps=2, wind=wind, noise_amplitude=0.3, response_time=0.2)
    if case != "shot":
        raise ValueError(f"golden case {case!r}: allowed {', '.join(CASES)}")
    x = -1.5 + 0.1 * np.arange(31)
    X, Y = np.meshgrid(x, x, indexing="ij")
    colliders = ColliderSet()
    colliders.add(*heightfield_triangles(0.2 + 0.1 * X + 0.15 * np.sin(2.0 * X) * np.cos(1.7 * Y), (-1.5, -1.5), 0.1),
                  device=device, terrain=True)
    box = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], float) * [0.4, 0.4, 0.5] + [0.2, -0.2, 0.1]
    tri = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7],
                    [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    colliders.add(box, tri, device=device, response=Response.STICK)
    g = np.stack(np.meshgrid(*(np.arange(9) * 0.5 - 2.0,) * 2, np.arange(7) * 0.5, indexing="ij"), axis=-1)
    swirl = np.stack([0.8 - 0.4 * g[..., 1], 0.4 * g[..., 0], 0.1 * np.sin(g[..., 2])], axis=-1)  # m/s
    volume = WindVolume([volume_from_grid(swirl, (-2.0, -2.0, 0.0), 0.5, device)])
    regime = np.array([Motion.PT, Motion.TC, Motion.PF, Motion.TH, Motion.PS, Motion.PF, Motion.TH, Motion.PT])
    model = build_model(**_bodies(len(regime), regime, 0.8, (0.6, 1.2), rng), seed=9, database=database,
                        device=device, group_bodies=False)
    return Simulator(model, fps=24.0, substeps=2, colliders=colliders, wind_volume=volume)


def record(case: str, database, device) -> dict:
    """Golden case ``case`` run for :data:`FRAMES` frames: arrays (frames, bodies, ...)."""
    sim = simulator(case, database, device)
    out = {name: [] for name in (*FLOATS, "flags", "segment_index")}
    for _ in range(FRAMES):
        sim.step()
        frame = sim.frame_arrays()
        for name in FLOATS:
            out[name].append(getattr(frame, name).astype(np.float32))
        out["flags"].append(sim.body_values("flags").astype(np.int16))
        out["segment_index"].append(sim.body_values("segment_index").astype(np.int16))
    return {name: np.stack(v) for name, v in out.items()}


def path(case: str) -> Path:
    return FOLDER / f"{case}.npz"


def regen(device: str = "cpu") -> list[Path]:
    """Write every case's golden file (CPU by default); returns the paths."""
    wp.config.quiet = True
    wp.init()
    database = load_database()
    written = []
    for case in CASES:
        np.savez_compressed(path(case), **record(case, database, wp.get_device(device)))
        written.append(path(case))
    return written
