"""The step's rate inside a shot: a terrain of 1e5 and 1e6 triangles (wp.Mesh) and a wind
volume (wp.Volume), side by side with the flat ground, in one run (body-steps/s).

``python -m benchmarks.shot [--device cpu] [--bodies N] [--frames F] [--repeat R] [--out DIR]``;
``python -m benchmarks.shot --queries``: how many of the window's flying steps query the terrain
(:func:`query_share`).

The same bodies (mixed regimes and sizes, lightfall's benchmark population) are released from
0.5 to 6 m above the ground over 100 m x 100 m at t = 0; each figure times frames 2 .. F + 2
(24 fps, one substep; frames 0-1 compile and start), so the window holds bodies in flight near
the surface, touching down, settling and at rest: the rate of a shot's landing. The terrain is a
height field of the given triangles (1 m of relief, slopes under the friction angle); the wind
volume a 100 x 100 x 12 m grid at 1 m voxels (a uniform and a rotating part), alone
(``volume``) or on the terrain; ``shot_kernel_empty`` runs the shot kernel with neither (the
price of the variant itself). Cases run interleaved ``repeat`` times; the median is kept.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import warp as wp

HERE = Path(__file__).resolve().parent


def terrain(triangles: int):
    """Vertices and triangles of a 100 m x 100 m height field of about ``triangles``."""
    from lightfall.shot.colliders import heightfield_triangles

    n = int(round(np.sqrt(triangles / 2))) + 1
    x = np.linspace(-50, 50, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    h = 0.5 * np.sin(0.31 * X) * np.cos(0.27 * Y) + 0.25 * np.sin(1.7 * X + 0.5) * np.sin(1.3 * Y)
    return heightfield_triangles(h, (-50.0, -50.0), 100.0 / (n - 1))


def wind_volume(device):
    from lightfall.shot.wind import WindVolume, volume_from_grid

    ax = [np.arange(-50, 51, 1.0), np.arange(-50, 51, 1.0), np.arange(-1, 11, 1.0)]
    X = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1)
    u = np.zeros(X.shape)
    u[..., 0] = 1.0 - 0.02 * X[..., 1]
    u[..., 1] = 0.02 * X[..., 0]
    return WindVolume([volume_from_grid(u, (-50.0, -50.0, -1.0), 1.0, device)])


def bvh_options(spec: str | None) -> dict:
    """ColliderSet's BVH fields from ``--bvh CONSTRUCTOR[:LEAF]`` (e.g. ``sah``, ``lbvh:4``; no
    LEAF: Warp's for that constructor; None: ColliderSet's defaults)."""
    if not spec:
        return {}
    constructor, _, leaf = spec.partition(":")
    return {"bvh_constructor": constructor or None, "bvh_leaf_size": int(leaf) if leaf else None}


def triangle_grids(setting: str) -> dict:
    """``--triangle-grid on|off``: ColliderSet's field for it; "on" (the default) leaves the
    kernels as users get them, a static terrain's nearest surface from its triangles by cell;
    "off" builds them with the BVH's queries alone (lightfall.kernels.landing.TRIANGLE_GRIDS,
    read when their module is built: call before the first kernel is)."""
    import lightfall.kernels.landing as landing
    from lightfall.simulation.types import QUEUED_REGISTERS

    landing.TRIANGLE_GRIDS = wp.constant(int(setting == "on"))
    if setting == "off":
        # the near kernels' registers without the grid's code (NVRTC sm_90), which size their launches
        QUEUED_REGISTERS.update(near=150, near_wind=159, near_ahead=162, near_ahead_wind=168)
    return {"use_triangle_grids": setting == "on"}


def make_simulator(n: int, database, device, colliders=None, volume=None, max_registers=None, split=None,
                   sort_near=None, overlap: int = 1, options=None, near_max_registers=None):
    """The benchmark's simulator of ``n`` bodies over the shot's window (24 fps); its
    LaunchOptions from the keywords, or ``options`` whole where given (profile_advance's)."""
    from benchmarks.advance import population_arrays
    from lightfall.simulation.simulator import Simulator, build_model

    arrays = population_arrays(n)
    rng = np.random.default_rng(2)
    arrays["release_position"] = np.column_stack([rng.uniform(-48, 48, n), rng.uniform(-48, 48, n),
                                                  rng.uniform(0.5, 6.0, n)])
    arrays["half_size"] = np.column_stack([arrays["chord"], 0.6 * arrays["chord"]])
    arrays["outline"] = np.ones(n, dtype=np.int64)
    model = build_model(**arrays, database=database, seed=1, device=device)
    extra = {}
    if colliders is not None:
        extra["colliders"] = colliders
    if volume is not None:
        extra["wind_volume"] = volume
    from lightfall.simulation.types import LaunchOptions

    if options is None:
        options = LaunchOptions(max_registers=max_registers, split=split, sort_near=sort_near, overlap=overlap,
                                near_max_registers=near_max_registers)
    return Simulator(model, fps=24.0, substeps=1, options=options, **extra)


def time_case(sim, frames: int) -> float:
    """Body-steps/s over ``frames`` frames after two."""
    sim.run(2)
    wp.synchronize_device(sim.device)
    t0 = time.perf_counter()
    sim.run(frames)
    wp.synchronize_device(sim.device)
    return sim.model.body_count * frames / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bodies", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(HERE / "results"))
    ap.add_argument("--name", default=None)
    ap.add_argument("--max-registers", type=int, default=None,
                    help="the advance kernels' register cap (LaunchOptions.max_registers; default: each variant's)")
    ap.add_argument("--near-max-registers", type=int, default=None,
                    help="the register cap of the steps near a mesh's launch (LaunchOptions.near_max_registers; "
                         "default: NEAR_REGISTER_CAP, or the later launches' where their caps are given)")
    from lightfall.simulation.types import SPLITS, LaunchOptions

    ap.add_argument("--split", choices=SPLITS, default=None,
                    help="LaunchOptions.split of every case (default: the device's, lightfall.simulation.types.DEFAULT_SPLITS)")
    ap.add_argument("--sort-near", choices=("on", "off"), default=None,
                    help="sort the steps near a mesh by place (LaunchOptions.sort_near; default: on a GPU)")
    ap.add_argument("--overlap", type=int, default=1,
                    help="body ranges whose splices run beside the range before's step (LaunchOptions.overlap)")
    ap.add_argument("--bvh", default=None,
                    help="the terrain's BVH, CONSTRUCTOR[:LEAF] (wp.Mesh bvh_constructor / bvh_leaf_size; "
                         "default: ColliderSet's)")
    ap.add_argument("--triangle-grid", choices=("on", "off"), default="on",
                    help="on (the default, as users get it): the terrain's nearest surface from its triangles by cell "
                         "(ColliderSet.use_triangle_grids, the kernels built with landing.TRIANGLE_GRIDS); off: its BVH's")
    args = ap.parse_args(argv)

    from benchmarks.__main__ import git_revision
    from lightfall.physics.database import load_database
    from lightfall.shot.colliders import ColliderSet

    grids = triangle_grids(args.triangle_grid)
    device = wp.get_device(args.device)
    sort_near = None if args.sort_near is None else args.sort_near == "on"
    database = load_database()
    meshes = {}
    t_build = {}
    for tri in (100_000, 1_000_000):
        v, t = terrain(tri)
        t0 = time.perf_counter()
        cs = ColliderSet(floor=-2.0, **grids, **bvh_options(args.bvh))
        cs.add(v, t, device=device, terrain=True)
        t_build[tri] = time.perf_counter() - t0
        meshes[tri] = cs
    vol = wind_volume(device)
    cases = {
        "flat": dict(),
        "shot_kernel_empty": dict(colliders=ColliderSet(floor=0.0)),  # the shot variant, no mesh, no volume
        "terrain_1e5": dict(colliders=meshes[100_000]),
        "terrain_1e6": dict(colliders=meshes[1_000_000]),
        "volume": dict(volume=vol),
        "terrain_1e6_volume": dict(colliders=meshes[1_000_000], volume=vol),
    }
    rates = {k: [] for k in cases}
    for _ in range(args.repeat):
        for name, kw in cases.items():
            rates[name].append(time_case(make_simulator(args.bodies, database, device, max_registers=args.max_registers,
                                                        split=args.split, sort_near=sort_near, overlap=args.overlap,
                                                        near_max_registers=args.near_max_registers, **kw),
                                         args.frames))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    result = {
        "device": str(device), "device_name": device.name, "git": git_revision(),
        "cpu": platform.processor() or platform.machine(), "bodies": args.bodies, "split": args.split, "bvh": args.bvh,
        "sort_near": args.sort_near, "overlap": args.overlap, "triangle_grid": args.triangle_grid,
        "frames": args.frames, "repeat": args.repeat, "warp": wp.__version__, "max_registers": args.max_registers,
        "near_max_registers": args.near_max_registers,
        "near_register_cap": LaunchOptions(max_registers=args.max_registers,
                                           near_max_registers=args.near_max_registers).near_register_cap(True),
        "triangles": {k: int(m.triangle_counts[0]) for k, m in meshes.items()},
        "mesh_build_s": t_build, "body_steps_per_s": rates, "median": med,
        "relative_to_flat": {k: v / med["flat"] for k, v in med.items()},
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = args.name or f"shot-{'cpu' if device.is_cpu else 'gpu'}"
    (out / f"{stem}.json").write_text(json.dumps(result, indent=2))
    lines = [f"# The step's rate in a shot ({device}, {args.bodies} bodies, {args.frames} frames, median of "
             f"{args.repeat})", "", "| case | body-steps/s | vs flat |", "|---|---|---|"]
    lines += [f"| {k} | {v:.3g} | {v / med['flat']:.2f} |" for k, v in med.items()]
    lines += ["", f"wp.Mesh build (BVH, triangle grid {args.triangle_grid}) s: " + ", ".join(f"{k:.0e} triangles {v:.2f}" for k, v in t_build.items())]
    (out / f"{stem}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return result


def query_share(bodies: int = 20_000, frames: int = 24, triangles: int = 1_000_000, device="cpu") -> dict:
    """How many of the shot's flying steps query the terrain: the window of :func:`main` (frames
    2 .. frames + 2) over the height-field terrain, counted from the state after each step
    (one substep a frame: a step runs from one frame's position to the next). A flying step
    queries the mesh when the box about its end, grown by the reach (the larger of the
    outline's half extents together and the step's travel, plus margins, as
    lightfall.kernels.landing.query_reach), meets the mesh's bounding box, unless it clears the
    mesh's height grid there (clears_mesh's test on the grid's levels, redone here in NumPy),
    reading at most 16 of its cells (``clears_grid``), or 4 as the common step does before it
    leaves a step to the near launch (``clears_common_test``). ``python -m benchmarks.shot
    --queries``."""
    from lightfall.kernels.flags import BodyFlags
    from lightfall.physics.database import load_database
    from lightfall.shot.colliders import ColliderSet, height_levels

    v, t = terrain(triangles)
    cs = ColliderSet(floor=-2.0)
    cs.add(v, t, device=device, terrain=True)
    cell, heights = cs.height_grids[0]
    levels = height_levels(heights)
    box_lo, box_hi = cs.boxes[0]
    ny, nx = heights.shape
    sim = make_simulator(bodies, load_database(), device, colliders=cs)
    half = sim.model.body_half_size.numpy()
    margin = 1.0e-3  # lightfall.kernels.landing.HEIGHT_MARGIN
    counts = {"flying": 0, "in_box": 0, "clears_grid": 0, "clears_common_test": 0, "settling": 0}
    p0, f0 = sim.state.position.numpy().copy(), sim.state.flags.numpy().copy()
    for frame in range(frames + 2):
        sim.step()
        p1, f1 = sim.state.position.numpy().copy(), sim.state.flags.numpy().copy()
        if frame >= 2:
            flying = ((f0 & (BodyFlags.LANDED | BodyFlags.SETTLING)) == 0) & ((f0 & BodyFlags.RELEASED) != 0)
            # lightfall.kernels.landing.query_reach (CROSSING_MARGIN 1 mm)
            reach = np.maximum(half[:, 0] + half[:, 1], np.linalg.norm(p1 - p0, axis=1) + 1.0e-3) + 1.0e-3
            lo = p1 - reach[:, None]
            hi = p1 + reach[:, None]
            in_box = np.all(lo <= box_hi, axis=1) & np.all(hi >= box_lo, axis=1)
            i0, i1, j0, j1 = (np.clip(np.floor((x - o) / cell), 0, m - 1).astype(int) for x, o, m in (
                (lo[:, 0] - margin, box_lo[0], nx), (hi[:, 0] + margin, box_lo[0], nx),
                (lo[:, 1] - margin, box_lo[1], ny), (hi[:, 1] + margin, box_lo[1], ny)))
            # the finest level on which the box covers at most 16 cells (a level's cell i the
            # finest cells 2^k i .. 2^k (i + 1) - 1), its highest cell under the box
            # (and on the finest level of at most 4 cells: the common step's test, HEIGHT_CELLS_COMMON)
            clears = {}
            for most in (16, 4):
                top = np.full(len(p1), np.inf)
                todo = flying & in_box
                for k, level in enumerate(levels):
                    a0, a1, b0, b1 = i0 >> k, i1 >> k, j0 >> k, j1 >> k
                    fits = todo & ((a1 - a0 + 1) * (b1 - b0 + 1) <= most)
                    for b in np.flatnonzero(fits):
                        top[b] = level[b0[b]:b1[b] + 1, a0[b]:a1[b] + 1].max()
                    todo &= ~fits
                clears[most] = lo[:, 2] - margin > top
            counts["flying"] += int(flying.sum())
            counts["in_box"] += int((flying & in_box).sum())
            counts["clears_grid"] += int((flying & in_box & clears[16]).sum())
            counts["clears_common_test"] += int((flying & in_box & clears[4]).sum())
            counts["settling"] += int(((f0 & BodyFlags.SETTLING) != 0).sum())
        p0, f0 = p1, f1
    return dict(counts, bodies=bodies, frames=frames, triangles=int(cs.triangle_counts[0]), cells=[nx, ny],
                cell_m=float(cell))


if __name__ == "__main__":
    import sys

    if "--queries" in sys.argv[1:]:
        print(json.dumps(query_share(), indent=2))
    else:
        main()
