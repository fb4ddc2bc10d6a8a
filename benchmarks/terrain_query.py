"""What a closest-point query over the shot benchmark's terrain costs, alone and in a chain.

A step near a mesh makes its queries one after another in one thread (a settle's step: its
pose's push-out and one or two of its rest pose's; a touchdown: the step's end, its start, its
ray), each from where the one before left it, so on a GPU a launch of such steps lasts about as
long as its longest chain of dependent BVH descents (docs/performance.md, "The overlap, the rest
push-out and the clear test, timed"). Here each of ``n`` threads makes ``chain`` queries
(``mesh_query_point_sign_normal``, as :func:`lightfall.kernels.landing.mesh_surface` does, or
without the sign), each from a point a few centimetres above the surface point the one before
found, starting from points 3 cm below to 5 cm above the terrain spread over it, with the shot's BVH
(ColliderSet's constructor and leaf size). Beside them, ``grid``: the same nearest point found
from the terrain's triangles by cell (``ColliderSet.use_triangle_grids``,
lightfall.kernels.landing.grid_nearest: a few dependent loads instead of a BVH descent), with
its agreement with the BVH's face, point and side. Reported a (triangles, n, chain, kind): the launch's time
over ``chain`` (the latency of one query in a chain where ``n`` threads fit on the device at
once) and the queries a second. The queries are the simulator's own (lightfall.kernels.landing.nearest_face,
grid_nearest), whichever ``TRIANGLE_GRIDS`` the kernels are built with.

``python -m benchmarks --filter '^terrain_query$'`` (cases.toml), or
``python -m benchmarks.terrain_query --device cuda:0``."""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import warp as wp

from lightfall.kernels.landing import Colliders, NearestFace, grid_nearest, nearest_face


@wp.kernel(enable_backward=False)
def _surface_below(mesh: wp.uint64, xy: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3)):
    """Each start point: the terrain's surface under ``xy`` (from 100 m above), raised by its z (m)."""
    i = wp.tid()
    a = xy[i]
    hit = wp.mesh_query_ray(mesh, wp.vec3(a[0], a[1], 100.0), wp.vec3(0.0, 0.0, -1.0), 1000.0)
    z = float(0.0)
    if hit.result:
        z = 100.0 - hit.t
    out[i] = wp.vec3(a[0], a[1], z + a[2])


@wp.kernel(enable_backward=False)
def _agreement(bvh: Colliders, grid: Colliders, start: wp.array(dtype=wp.vec3), reach: float,
               same_face: wp.array(dtype=wp.int32), apart: wp.array(dtype=float), same_side: wp.array(dtype=wp.int32)):
    """Each start point: whether the grid's nearest face is the BVH's, how far apart (m) their
    nearest points lie, and whether their sides agree."""
    i = wp.tid()
    p = start[i]
    q = nearest_face(bvh, bvh.meshes[0], p, reach)
    h = grid_nearest(grid, grid.meshes[0], p, reach)
    same_face[i] = 0
    apart[i] = 0.0
    same_side[i] = 1
    if q.found != 0 and h.found != 0:
        if q.face == h.face:
            same_face[i] = 1
        if q.sign != h.sign:
            same_side[i] = 0
        mesh = bvh.meshes[0].mesh
        apart[i] = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - wp.mesh_eval_position(mesh, h.face, h.u, h.v))
    elif q.found != 0 or h.found != 0:
        apart[i] = 1.0e6  # one found a surface and the other none


@wp.kernel(enable_backward=False)
def _query_chain(bvh: Colliders, grid: Colliders, start: wp.array(dtype=wp.vec3), reach: float, chain: int,
                 kind: int, out: wp.array(dtype=wp.vec3)):
    """``chain`` closest-point queries within ``reach`` (m), each from 2 cm above (and a
    centimetre beside) the surface point the one before found; ``kind`` 0 the BVH's with the
    sign (lightfall.kernels.landing.nearest_face without a grid), 1 without the sign, 2 the
    terrain's triangles by cell (grid_nearest)."""
    i = wp.tid()
    p = start[i]
    mesh = bvh.meshes[0].mesh
    for k in range(chain):
        found = bool(False)
        c = wp.vec3(0.0)
        if kind == 1:
            q0 = wp.mesh_query_point_no_sign(mesh, p, reach)
            found = q0.result
            if found:
                c = wp.mesh_eval_position(mesh, q0.face, q0.u, q0.v)
        else:
            h = NearestFace()
            if kind == 0:
                h = nearest_face(bvh, bvh.meshes[0], p, reach)
            else:
                h = grid_nearest(grid, grid.meshes[0], p, reach)
            found = h.found != 0
            if found:
                c = wp.mesh_eval_position(mesh, h.face, h.u, h.v)
        if found:
            s = float(k % 4) - 1.5
            p = c + wp.vec3(0.01 * s, 0.01 * (1.5 - s), 0.02)
    out[i] = p


KINDS = ("sign", "nosign", "grid")


def run(device="cpu", triangles=(100_000, 1_000_000), n_values=(8_192,), chains=(1, 4), kinds=KINDS,
        reaches=(0.06,), lifts=(0.05,), repeat: int = 5) -> list[dict]:
    """One row per (triangles, n, reach, chain, kind): seconds a query in the chain (the launch's time
    over ``chain``, median of ``repeat``) and queries a second; and a (triangles, n) the grid's
    agreement with the BVH (the share of start points with the same nearest face, the largest
    distance between the two nearest points). ``reaches`` (m): how far each query looks (a
    step's query_reach: the outline's a + b or its travel; rows of a reach other than 6 cm
    carry it in their name, ``.r0.3``); ``lifts`` (m): the start points lie from 3 cm below
    the surface to this high above it (the steps near a mesh: up to a reach above the surface
    where its coarse height bound lies higher; a lift other than 5 cm in the name, ``.lift0.4``)."""
    from benchmarks.shot import terrain
    from lightfall.shot.colliders import ColliderSet

    device = wp.get_device(device)
    rows = []
    for tri in triangles:
        vertices, triangles_ = terrain(tri)
        colliders = ColliderSet(floor=-2.0, use_triangle_grids=False)
        colliders.add(vertices, triangles_, device=device, terrain=True)
        mesh = colliders.meshes[0]
        bvh = colliders.kernel_view(device)
        with_grid = ColliderSet(floor=-2.0, use_triangle_grids=True)
        with_grid.add(vertices, triangles_, device=device, terrain=True)
        grid = with_grid.kernel_view(device)
        for n, lift, reach in itertools.product(n_values, lifts, reaches):
            rng = np.random.default_rng(7)
            xy = np.column_stack([rng.uniform(-48, 48, n), rng.uniform(-48, 48, n), rng.uniform(-0.03, lift, n)])
            xy_d = wp.array(xy.astype(np.float32), dtype=wp.vec3, device=device)
            start = wp.zeros(n, dtype=wp.vec3, device=device)
            out = wp.zeros(n, dtype=wp.vec3, device=device)
            wp.launch(_surface_below, dim=n, inputs=[mesh.id, xy_d], outputs=[start], device=device)
            same = wp.zeros(n, dtype=wp.int32, device=device)
            apart = wp.zeros(n, dtype=float, device=device)
            side = wp.zeros(n, dtype=wp.int32, device=device)
            wp.launch(_agreement, dim=n, inputs=[bvh, grid, start, float(reach)], outputs=[same, apart, side],
                      device=device)
            base = (f"terrain_query.t{tri}.n{n}" + ("" if reach == 0.06 else f".r{reach:g}")
                    + ("" if lift == 0.05 else f".lift{lift:g}"))
            share = float(same.numpy().mean())
            rows.append({"name": f"{base}.grid_same_face", "metric": "share", "value": share, "min": share,
                         "median": share, "max": share,
                         "notes": "start points whose nearest face the grid and the BVH agree on"})
            sides = float(side.numpy().mean())
            rows.append({"name": f"{base}.grid_same_side", "metric": "share", "value": sides, "min": sides,
                         "median": sides, "max": sides,
                         "notes": "start points on the side of the grid's face that the BVH's signed query gives"})
            worst = float(apart.numpy().max())
            rows.append({"name": f"{base}.grid_apart", "metric": "m", "value": worst, "min": worst, "median": worst,
                         "max": worst, "notes": "the largest distance between the grid's and the BVH's nearest point"})
            for chain in chains:
                for kind in kinds:
                    args = [bvh, grid, start, float(reach), int(chain), KINDS.index(kind)]
                    wp.launch(_query_chain, dim=n, inputs=args, outputs=[out], device=device)  # built, warm
                    times = []
                    for _ in range(repeat):
                        wp.synchronize_device(device)
                        if device.is_cuda:
                            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
                        t0 = time.perf_counter()
                        wp.launch(_query_chain, dim=n, inputs=args, outputs=[out], device=device)
                        wp.synchronize_device(device)
                        elapsed = time.perf_counter() - t0
                        if device.is_cuda:
                            elapsed = sum(r.elapsed for r in wp.timing_end()) * 1e-3
                        times.append(elapsed / chain)
                    times.sort()
                    name = f"{base}.chain{chain}.{kind}"
                    mid = times[len(times) // 2]
                    rows.append({"name": name, "metric": "s", "value": mid, "min": times[0], "median": mid,
                                 "max": times[-1], "triangles": int(colliders.triangle_counts[0]), "n": n,
                                 "chain": chain, "reach_m": reach,
                                 "notes": "a query's share of a launch of n threads making chain queries each"})
                    rows.append({"name": name, "metric": "queries_per_s", "value": n / mid,
                                 "min": n / times[-1], "median": n / mid, "max": n / times[0]})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.terrain_query", description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--triangles", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--n", type=int, nargs="+", default=[8_192])
    ap.add_argument("--chains", type=int, nargs="+", default=[1, 4])
    ap.add_argument("--reaches", type=float, nargs="+", default=[0.06], help="m")
    ap.add_argument("--lifts", type=float, nargs="+", default=[0.05], help="m")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    for r in run(args.device, tuple(args.triangles), tuple(args.n), tuple(args.chains), reaches=tuple(args.reaches),
                 lifts=tuple(args.lifts), repeat=args.repeat):
        print(f"{r['name']:<50} {r['median']:.4g} {r['metric']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
