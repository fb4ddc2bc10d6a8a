"""What a closest-point query over the shot benchmark's terrain costs, alone and in a chain.

A step near a mesh makes its queries one after another in one thread (a settle's step: its
pose's push-out and one or two of its rest pose's; a touchdown: the step's end, its start, its
ray), each from where the one before left it, so on a GPU a launch of such steps lasts about as
long as its longest chain of dependent BVH descents (docs/performance.md, "The overlap, the rest
push-out and the clear test, timed"). Here each of ``n`` threads makes ``chain`` queries
(``mesh_query_point_sign_normal``, as :func:`lightfall.kernels.landing.mesh_surface` does, or
without the sign), each from a point a few centimetres above the surface point the one before
found, starting from points 0-5 cm above the terrain spread over it, with the shot's BVH
(ColliderSet's constructor and leaf size). Reported a (triangles, n, chain, sign): the launch's
time over ``chain`` (the latency of one query in a chain where ``n`` threads fit on the device at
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


@wp.kernel(enable_backward=False)
def _query_chain(mesh: wp.uint64, start: wp.array(dtype=wp.vec3), reach: float, chain: int, with_sign: int,
                 out: wp.array(dtype=wp.vec3)):
    """``chain`` closest-point queries within ``reach`` (m), each from 2 cm above (and a
    centimetre beside) the surface point the one before found."""
    i = wp.tid()
    p = start[i]
    for k in range(chain):
        found = bool(False)
        face = int(0)
        u = float(0.0)
        v = float(0.0)
        if with_sign != 0:
            q = wp.mesh_query_point_sign_normal(mesh, p, reach)
            found = q.result
            face = q.face
            u = q.u
            v = q.v
        else:
            q0 = wp.mesh_query_point_no_sign(mesh, p, reach)
            found = q0.result
            face = q0.face
            u = q0.u
            v = q0.v
        if found:
            c = wp.mesh_eval_position(mesh, face, u, v)
            s = float(k % 4) - 1.5
            p = c + wp.vec3(0.01 * s, 0.01 * (1.5 - s), 0.02)
    out[i] = p


def run(device="cpu", triangles=(100_000, 1_000_000), n_values=(8_192,), chains=(1, 4), signed=(1, 0),
        reach: float = 0.06, repeat: int = 5) -> list[dict]:
    """One row per (triangles, n, chain, sign): seconds a query in the chain (the launch's time
    over ``chain``, median of ``repeat``) and queries a second."""
    from benchmarks.shot import terrain
    from lightfall.shot.colliders import ColliderSet

    device = wp.get_device(device)
    rows = []
    for tri in triangles:
        colliders = ColliderSet(floor=-2.0)
        colliders.add(*terrain(tri), device=device, terrain=True)
        mesh = colliders.meshes[0]
        for n in n_values:
            rng = np.random.default_rng(7)
            xy = np.column_stack([rng.uniform(-48, 48, n), rng.uniform(-48, 48, n), rng.uniform(0.0, 0.05, n)])
            xy_d = wp.array(xy.astype(np.float32), dtype=wp.vec3, device=device)
            start = wp.zeros(n, dtype=wp.vec3, device=device)
            out = wp.zeros(n, dtype=wp.vec3, device=device)
            wp.launch(_surface_below, dim=n, inputs=[mesh.id, xy_d], outputs=[start], device=device)
            for chain in chains:
                for sign in signed:
                    args = [mesh.id, start, float(reach), int(chain), int(sign)]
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
                    name = f"terrain_query.t{tri}.n{n}.chain{chain}.{'sign' if sign else 'nosign'}"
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
