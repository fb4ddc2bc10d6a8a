"""What a closest-point query over the shot benchmark's terrain costs, alone and in a chain.

A step near a mesh makes its queries one after another in one thread (a settle's step: its
pose's push-out and one or two of its rest pose's; a touchdown: the step's end, its start, its
ray), each from where the one before left it, so on a GPU a launch of such steps lasts about as
long as its longest chain of dependent BVH descents (docs/performance.md, "The overlap, the rest
push-out and the clear test, timed"). Here each of ``n`` threads makes ``chain`` queries
(``mesh_query_point_sign_normal``, as :func:`lightfall.kernels.landing.mesh_surface` does, or
without the sign), each from a point a few centimetres above the surface point the one before
found, starting from points 0-5 cm above the terrain spread over it, with the shot's BVH
(ColliderSet's constructor and leaf size). Beside them, ``grid``: the same nearest point found
from a list of the triangles a cell of a uniform grid over the terrain's x, y meets (cells of
about a triangle, :class:`TriangleGrid`), the cells within the reach searched triangle by
triangle (Warp's own closest point on a triangle, in the same arithmetic): a height field's
query in a few dependent loads instead of a BVH descent, measured here as a prototype for the
simulator's steps near a terrain (docs/performance.md); its agreement with the BVH's nearest
point is reported beside its time. Reported a (triangles, n, chain, kind): the launch's time
over ``chain`` (the latency of one query in a chain where ``n`` threads fit on the device at
once) and the queries a second. Nothing here is the simulator's code but the BVH it builds.

``python -m benchmarks --filter '^terrain_query$'`` (cases.toml), or
``python -m benchmarks.terrain_query --device cuda:0``."""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp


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


@wp.func
def closest_on_triangle(a: wp.vec3, b: wp.vec3, c: wp.vec3, p: wp.vec3) -> wp.vec2:
    """Barycentric (u, v) of the point of triangle a, b, c nearest to ``p`` (its weight of a and
    of b): Warp's ``closest_point_to_triangle`` (native/intersect.h) written out, the same steps."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec2(1.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec2(0.0, 1.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec2(1.0 - v, v)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec2(0.0, 0.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec2(1.0 - w, 0.0)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        v = 1.0 - w
        return wp.vec2(1.0 - v - w, v)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec2(1.0 - v - w, v)


@wp.struct
class TriangleGrid:
    """The triangles each cell of a uniform x, y grid meets (by their bounding boxes), as lists
    one after another (cell c's: ``tris[start[c]:start[c + 1]]``)."""

    points: wp.array(dtype=wp.vec3)  # (V,) m
    indices: wp.array(dtype=wp.int32)  # (3 T,)
    start: wp.array(dtype=wp.int32)  # (nx ny + 1,)
    tris: wp.array(dtype=wp.int32)  # (pairs,)
    first_cell: wp.array(dtype=wp.vec2i)  # (T,) the lowest cell (ix, iy) of each triangle's box
    origin: wp.vec2  # m
    inv_cell: float  # 1/m
    nx: int
    ny: int


def triangle_grid(vertices: np.ndarray, triangles: np.ndarray, device) -> TriangleGrid:
    """A :class:`TriangleGrid` of cells the mean size of a triangle's box."""
    v = np.asarray(vertices, dtype=np.float32)
    t = np.asarray(triangles, dtype=np.int64).reshape(-1, 3)
    corners = v[t][:, :, :2]
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    cell = float(np.mean(hi - lo))
    origin = v[:, :2].min(axis=0)
    n = np.maximum(np.ceil((v[:, :2].max(axis=0) - origin) / cell).astype(np.int64), 1)
    c0 = np.clip(np.floor((lo - origin) / cell).astype(np.int64), 0, n - 1)
    c1 = np.clip(np.floor((hi - origin) / cell).astype(np.int64), 0, n - 1)
    wx, wy = c1[:, 0] - c0[:, 0] + 1, c1[:, 1] - c0[:, 1] + 1
    tri = np.repeat(np.arange(len(t)), wx * wy)
    k = np.arange(len(tri)) - np.repeat(np.cumsum(wx * wy) - wx * wy, wx * wy)
    cx = c0[tri, 0] + k % wx[tri]
    cy = c0[tri, 1] + k // wx[tri]
    cells = cy * n[0] + cx
    order = np.argsort(cells, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(cells, minlength=int(n[0] * n[1])))])
    g = TriangleGrid()
    g.points = wp.array(v, dtype=wp.vec3, device=device)
    g.indices = wp.array(t.reshape(-1).astype(np.int32), dtype=wp.int32, device=device)
    g.start = wp.array(start.astype(np.int32), dtype=wp.int32, device=device)
    g.tris = wp.array(tri[order].astype(np.int32), dtype=wp.int32, device=device)
    g.first_cell = wp.array(c0.astype(np.int32), dtype=wp.vec2i, device=device)
    g.origin = wp.vec2(float(origin[0]), float(origin[1]))
    g.inv_cell = 1.0 / cell
    g.nx = int(n[0])
    g.ny = int(n[1])
    return g


@wp.struct
class GridHit:
    face: int  # -1: none within the reach
    point: wp.vec3  # m


@wp.func
def grid_cell(x: float, origin: float, inv_cell: float, n: int) -> int:
    return wp.clamp(int(wp.floor((x - origin) * inv_cell)), 0, n - 1)


@wp.func
def grid_closest(g: TriangleGrid, p: wp.vec3, reach: float) -> GridHit:
    """The triangle nearest to ``p`` within ``reach`` (m) and its nearest point: the triangles of
    the cells the square of half side ``reach`` about p meets, each once (in the lowest of those
    cells its box meets), skipping slivers as Warp's mesh queries do."""
    x0 = grid_cell(p[0] - reach, g.origin[0], g.inv_cell, g.nx)
    x1 = grid_cell(p[0] + reach, g.origin[0], g.inv_cell, g.nx)
    y0 = grid_cell(p[1] - reach, g.origin[1], g.inv_cell, g.ny)
    y1 = grid_cell(p[1] + reach, g.origin[1], g.inv_cell, g.ny)
    hit = GridHit()
    hit.face = -1
    best = reach * reach
    for cy in range(y0, y1 + 1):
        for cx in range(x0, x1 + 1):
            c = cy * g.nx + cx
            for k in range(g.start[c], g.start[c + 1]):
                t = g.tris[k]
                m = g.first_cell[t]
                if wp.max(m[0], x0) != cx or wp.max(m[1], y0) != cy:
                    continue  # met in a cell searched before
                a = g.points[g.indices[3 * t + 0]]
                b = g.points[g.indices[3 * t + 1]]
                d = g.points[g.indices[3 * t + 2]]
                e0 = b - a
                e1 = d - a
                e2 = d - b
                if wp.length(wp.cross(e0, e1)) / (wp.dot(e0, e0) + wp.dot(e1, e1) + wp.dot(e2, e2)) < 1.0e-6:
                    continue
                uv = closest_on_triangle(a, b, d, p)
                q = uv[0] * a + uv[1] * b + (1.0 - uv[0] - uv[1]) * d
                dist_sq = wp.length_sq(q - p)
                if dist_sq < best:
                    best = dist_sq
                    hit.face = t
                    hit.point = q
    return hit


@wp.kernel(enable_backward=False)
def _agreement(mesh: wp.uint64, g: TriangleGrid, start: wp.array(dtype=wp.vec3), reach: float,
               same_face: wp.array(dtype=wp.int32), apart: wp.array(dtype=float)):
    """Each start point: whether the grid's nearest face is the BVH's, and how far apart (m)
    their nearest points lie."""
    i = wp.tid()
    p = start[i]
    q = wp.mesh_query_point_no_sign(mesh, p, reach)
    h = grid_closest(g, p, reach)
    same_face[i] = 0
    apart[i] = 0.0
    if q.result and h.face >= 0:
        if q.face == h.face:
            same_face[i] = 1
        apart[i] = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - h.point)
    elif q.result or h.face >= 0:
        apart[i] = 1.0e6  # one found a surface and the other none


@wp.kernel(enable_backward=False)
def _query_chain(mesh: wp.uint64, g: TriangleGrid, start: wp.array(dtype=wp.vec3), reach: float, chain: int,
                 kind: int, out: wp.array(dtype=wp.vec3)):
    """``chain`` closest-point queries within ``reach`` (m), each from 2 cm above (and a
    centimetre beside) the surface point the one before found; ``kind`` 0 the BVH's with the
    sign (as the simulator's), 1 without, 2 the grid's."""
    i = wp.tid()
    p = start[i]
    for k in range(chain):
        found = bool(False)
        c = wp.vec3(0.0)
        if kind == 0:
            q = wp.mesh_query_point_sign_normal(mesh, p, reach)
            found = q.result
            if found:
                c = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        elif kind == 1:
            q0 = wp.mesh_query_point_no_sign(mesh, p, reach)
            found = q0.result
            if found:
                c = wp.mesh_eval_position(mesh, q0.face, q0.u, q0.v)
        else:
            h = grid_closest(g, p, reach)
            found = h.face >= 0
            c = h.point
        if found:
            s = float(k % 4) - 1.5
            p = c + wp.vec3(0.01 * s, 0.01 * (1.5 - s), 0.02)
    out[i] = p


KINDS = ("sign", "nosign", "grid")


def run(device="cpu", triangles=(100_000, 1_000_000), n_values=(8_192,), chains=(1, 4), kinds=KINDS,
        reach: float = 0.06, repeat: int = 5) -> list[dict]:
    """One row per (triangles, n, chain, kind): seconds a query in the chain (the launch's time
    over ``chain``, median of ``repeat``) and queries a second; and a (triangles, n) the grid's
    agreement with the BVH (the share of start points with the same nearest face, the largest
    distance between the two nearest points)."""
    from benchmarks.shot import terrain
    from lightfall.shot.colliders import ColliderSet

    device = wp.get_device(device)
    rows = []
    for tri in triangles:
        vertices, triangles_ = terrain(tri)
        colliders = ColliderSet(floor=-2.0)
        colliders.add(vertices, triangles_, device=device, terrain=True)
        mesh = colliders.meshes[0]
        grid = triangle_grid(vertices, triangles_, device)
        for n in n_values:
            rng = np.random.default_rng(7)
            xy = np.column_stack([rng.uniform(-48, 48, n), rng.uniform(-48, 48, n), rng.uniform(0.0, 0.05, n)])
            xy_d = wp.array(xy.astype(np.float32), dtype=wp.vec3, device=device)
            start = wp.zeros(n, dtype=wp.vec3, device=device)
            out = wp.zeros(n, dtype=wp.vec3, device=device)
            wp.launch(_surface_below, dim=n, inputs=[mesh.id, xy_d], outputs=[start], device=device)
            same = wp.zeros(n, dtype=wp.int32, device=device)
            apart = wp.zeros(n, dtype=float, device=device)
            wp.launch(_agreement, dim=n, inputs=[mesh.id, grid, start, float(reach)], outputs=[same, apart],
                      device=device)
            base = f"terrain_query.t{tri}.n{n}"
            share = float(same.numpy().mean())
            rows.append({"name": f"{base}.grid_same_face", "metric": "share", "value": share, "min": share,
                         "median": share, "max": share,
                         "notes": "start points whose nearest face the grid and the BVH agree on"})
            worst = float(apart.numpy().max())
            rows.append({"name": f"{base}.grid_apart", "metric": "m", "value": worst, "min": worst, "median": worst,
                         "max": worst, "notes": "the largest distance between the grid's and the BVH's nearest point"})
            for chain in chains:
                for kind in kinds:
                    args = [mesh.id, grid, start, float(reach), int(chain), KINDS.index(kind)]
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
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    for r in run(args.device, tuple(args.triangles), tuple(args.n), tuple(args.chains), repeat=args.repeat):
        print(f"{r['name']:<50} {r['median']:.4g} {r['metric']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
