"""Piles measured from the written USD (docs/design.md §15, docs/look.md): an analysis that
reads the output stage back with pxr and shares no code with the simulator.

    python -m benchmarks.piles stack OUT.usdc            # resting pairs: interpenetrating, stacked; heights
    python -m benchmarks.piles sweep [--count 400]       # a box swept at 3 m/s through a settled bed
    python -m benchmarks.piles wind [--speeds 2 9]       # a settled bed in a steady wind
    (sweep and wind: --python OTHER/.venv/bin/python runs another checkout's lightfall)
    python -m benchmarks.piles cost [--count 1000000] [--device cuda:0]  # a step of a 10^6-body pile

Each body's outline is its prototype mesh's outline (the mesh's points in its x-y plane times
the instance's scale), placed by the instance's position and orientation; its thickness the
instance's z scale. A resting body has zero written velocity and angular velocity. A resting
pair *interpenetrates* where a sample of one (its outline's points and a grid inside it) lies
inside the other's outline, closer to that one's mid-surface than a quarter of their summed
thicknesses; it is *stacked* where such a sample lies over the other within four summed
thicknesses (touching, one on the other).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# ----------------------------------------------------------------------------------------------
# reading the stage


def _to_internal(stage):
    """The matrix taking stage points to metres, z up."""
    from pxr import UsdGeom

    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:
        return mpu * np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    return mpu * np.eye(3)


def _quat_matrix(q):
    """Rotation matrices (N, 3, 3) of (w, x, y, z) quaternions (N, 4)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def _outline(proto_prim):
    """The 2D outline (M, 2) of a prototype: the convex hull of its meshes' points in x-y."""
    from pxr import Usd, UsdGeom
    from scipy.spatial import ConvexHull

    pts = []
    for p in Usd.PrimRange(proto_prim):
        if p.IsA(UsdGeom.Mesh):
            pts.append(np.asarray(UsdGeom.Mesh(p).GetPointsAttr().Get(), dtype=np.float64)[:, :2])
    pts = np.concatenate(pts)
    return pts[ConvexHull(pts).vertices]


def read_bodies(path, time=None) -> dict:
    """Every instance of every PointInstancer of ``path`` at ``time`` (default the last time
    code): centre (N, 3) m, axes (N, 3, 3) (columns body x, y, z, internal frame), half sizes
    (N, 2) m, thickness (N,) m, outline polygon per prototype (unit), resting (N,) bool, id."""
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(path))
    t = stage.GetEndTimeCode() if time is None else time
    m = _to_internal(stage)
    out = {k: [] for k in ("centre", "axes", "scale", "outline", "resting", "id")}
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        inst = UsdGeom.PointInstancer(prim)
        pos = np.asarray(inst.GetPositionsAttr().Get(t), dtype=np.float64)
        if len(pos) == 0:
            continue
        full = prim.GetAttribute("orientationsf")  # float orientations where written (else the half ones)
        quats = full.Get(t) if full and full.Get(t) is not None else inst.GetOrientationsAttr().Get(t)
        q = np.array([[o.GetReal(), *o.GetImaginary()] for o in quats], dtype=np.float64)
        sc = np.asarray(inst.GetScalesAttr().Get(t), dtype=np.float64)
        vel = inst.GetVelocitiesAttr().Get(t)
        ang = inst.GetAngularVelocitiesAttr().Get(t)
        vel = np.zeros_like(pos) if vel is None else np.asarray(vel, dtype=np.float64)
        ang = np.zeros_like(pos) if ang is None else np.asarray(ang, dtype=np.float64)
        ids = inst.GetIdsAttr().Get(t)
        ids = np.arange(len(pos)) if ids is None else np.asarray(ids)
        protos = [stage.GetPrimAtPath(p) for p in inst.GetPrototypesRel().GetTargets()]
        outlines = [_outline(p) for p in protos]
        pidx = np.asarray(inst.GetProtoIndicesAttr().Get(t))
        world = np.asarray(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t), dtype=np.float64)
        xf, shift = world[:3, :3].T, world[3, :3]  # USD's row vectors as column vectors
        axes = np.einsum("ij,njk->nik", m @ xf, _quat_matrix(q))
        out["centre"].append((m @ (xf @ pos.T + shift[:, None])).T)
        unit = np.linalg.norm(m @ xf, axis=0)[0]
        out["axes"].append(axes / np.linalg.norm(axes, axis=1, keepdims=True))
        out["scale"].append(sc * unit)
        out["outline"].extend(outlines[k] for k in pidx)
        out["resting"].append((np.linalg.norm(vel, axis=1) < 1e-7) & (np.linalg.norm(ang, axis=1) < 1e-7))
        out["id"].append(ids)
    return {k: (np.concatenate(v) if k != "outline" else v) for k, v in out.items()}


def _samples(outline, scale, grid=7):
    """Sample points (S, 2) in body units (m) of an outline: its vertices and a grid inside."""
    from matplotlib.path import Path as Polygon  # the analyses' only (the GPU machine's set has none)

    u = np.linspace(-0.5, 0.5, grid)
    g = np.stack(np.meshgrid(u, u), -1).reshape(-1, 2)
    poly = Polygon(outline)
    inside = g[poly.contains_points(g)]
    pts = np.concatenate([outline, inside * 1.0, [[0.0, 0.0]]])
    return pts * scale[:2]


def pair_stats(b: dict) -> dict:
    """Interpenetrating and stacked resting pairs, and the resting mid-plane heights."""
    from matplotlib.path import Path as Polygon  # as in _samples
    from scipy.spatial import cKDTree

    rest = np.flatnonzero(b["resting"])
    c, ax, sc = b["centre"][rest], b["axes"][rest], b["scale"][rest]
    reach = 0.5 * np.linalg.norm(sc[:, :2], axis=1)
    tree = cKDTree(c[:, :2])
    pairs = tree.query_pairs(2.0 * reach.max() if len(rest) else 0.0, output_type="ndarray")
    world = []
    for k in range(len(rest)):
        s = _samples(b["outline"][rest[k]], sc[k])
        world.append(c[k] + s[:, :1] * ax[k][:, 0] + s[:, 1:2] * ax[k][:, 1])
    bad = stacked = 0
    for a, bb in pairs:
        if np.linalg.norm(c[a, :2] - c[bb, :2]) > reach[a] + reach[bb]:
            continue
        t_sum = sc[a, 2] + sc[bb, 2]
        hit_bad = hit_stack = False
        for x, y in ((a, bb), (bb, a)):
            d = (world[x] - c[y]) @ ax[y][:, 2]
            proj = world[x] - d[:, None] * ax[y][:, 2] - c[y]
            local = np.column_stack([proj @ ax[y][:, 0], proj @ ax[y][:, 1]]) / sc[y, :2]
            inside = Polygon(b["outline"][rest[y]]).contains_points(local)
            hit_bad |= bool(np.any(inside & (np.abs(d) < 0.25 * t_sum)))
            hit_stack |= bool(np.any(inside & (np.abs(d) < 4.0 * t_sum)))
        bad += hit_bad
        stacked += hit_stack and not hit_bad
    z = c[:, 2] if len(rest) else np.zeros(1)
    return {"resting": int(len(rest)), "interpenetrating_pairs": int(bad), "stacked_pairs": int(stacked),
            "height_spread_mm": float(np.std(z) * 1e3), "height_max_mm": float(np.max(z) * 1e3),
            "height_p10_p90_mm": [float(np.percentile(z, 10) * 1e3), float(np.percentile(z, 90) * 1e3)]}


# ----------------------------------------------------------------------------------------------
# scenarios (scene files written to a temporary folder and run with the repository's CLI)

LEAF = """
[[emitter]]
name = "leaf"
shape = "leaf"
length = [0.06, 0.09]
width = [0.035, 0.05]
thickness = 0.0003
density = 600
count = {count}
region = {region}
release = {{ start = 0.0, end = {release_end} }}
"""


def run_scene(text: str, folder: Path, name: str, python=sys.executable) -> Path:
    scene = folder / f"{name}.toml"
    scene.write_text(text)
    out = folder / f"{name}.usdc"
    r = subprocess.run([python, "-m", "lightfall", "run", str(scene), "-o", str(out)], cwd=folder, capture_output=True,
                       text=True)
    if r.returncode != 0:
        raise SystemExit(f"{scene}: lightfall run failed:\n{r.stderr[-2000:]}")
    return out


def box_asset(path: Path, *, width=0.4, height=0.15, length=0.3, speed=3.0, x0=-1.6, x1=1.6, t0=1.8, fps=24.0,
              start_frame=1) -> None:
    """A box (``width`` along y, ``height``, ``length`` along x; m) whose translate moves from x0
    to x1 at ``speed`` m/s from time t0 (s; time codes start_frame + t fps), Z up, metres."""
    from pxr import Gf, Usd, UsdGeom, Vt

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Sweep")
    stage.SetDefaultPrim(root.GetPrim())
    lo, hi = np.array([-length / 2, -width / 2, -0.05]), np.array([length / 2, width / 2, height])
    v = np.array([[lo[0] if i & 1 == 0 else hi[0], lo[1] if i & 2 == 0 else hi[1], lo[2] if i & 4 == 0 else hi[2]]
                  for i in range(8)])
    t = [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4], [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6],
         [1, 3, 5], [3, 7, 5]]
    m = UsdGeom.Mesh.Define(stage, "/Sweep/Box")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(v.astype(np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(t)))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray(np.asarray(t).reshape(-1).tolist()))
    op = m.AddTranslateOp()
    t1 = t0 + (x1 - x0) / speed
    op.Set(Gf.Vec3d(x0, 0, 0), start_frame + t0 * fps)
    op.Set(Gf.Vec3d(x1, 0, 0), start_frame + t1 * fps)
    stage.GetRootLayer().Save()


def positions_over_time(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(time codes, ids, centres (F, N, 3) m) of every frame of the output."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(path))
    times = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5)
    frames, ids = [], None
    for t in times:
        b = _centres(stage, t)
        frames.append(b[0])
        ids = b[1]
    return times, ids, np.stack(frames)


def _centres(stage, t):
    from pxr import UsdGeom

    m = _to_internal(stage)
    cs, ids = [], []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.PointInstancer):
            inst = UsdGeom.PointInstancer(prim)
            cs.append((m @ np.asarray(inst.GetPositionsAttr().Get(t), dtype=np.float64).T).T)
            ids.append(np.asarray(inst.GetIdsAttr().Get(t)))
    return np.concatenate(cs), np.concatenate(ids)


def sweep(args) -> dict:
    """A 0.4 m wide, 0.15 m high box swept along +x at 3 m/s through a settled bed of leaves."""
    folder = Path(tempfile.mkdtemp(prefix="lightfall-sweep-"))
    fps, t0, speed = 24.0, 2.0, 3.0
    box_asset(folder / "box.usda", speed=speed, t0=t0, fps=fps)
    region = '{ kind = "box", center = [0.0, 0.0, 0.2], size = [2.0, 1.6, 0.3] }'
    text = (f'fluid = "air"\n[scene]\nname = "sweep"\nfps = {fps}\nduration = 3.4\nsubsteps = 4\nseed = 5\n'
            + LEAF.format(count=args.count, region=region, release_end=0.2)
            + '\n[[collider]]\nasset = "box.usda"\nprim = "/Sweep/Box"\n')
    out = run_scene(text, folder, "sweep", args.python)
    times, ids, c = positions_over_time(out)
    before = c[int(round(t0 * fps)) - 1]
    after = c[-1]
    # the box at every frame (its translate from the asset's own samples)
    x0, x1 = -1.6, 1.6
    tc = (times - 1) / fps
    bx = np.clip(x0 + (tc - t0) * speed, x0, x1)
    inside = 0.0
    for k in range(len(times)):
        d = np.stack([0.15 - np.abs(c[k, :, 0] - bx[k]), 0.2 - np.abs(c[k, :, 1]), 0.15 - c[k, :, 2],
                      c[k, :, 2] + 0.05], 1).min(axis=1)
        inside = max(inside, float(d.max()))
    moved = np.linalg.norm(after - before, axis=1)
    path = (np.abs(before[:, 1]) < 0.2) & (before[:, 0] > -0.9) & (before[:, 0] < 0.9)
    beside = (np.abs(before[:, 1]) > 0.4) & (before[:, 0] > -0.9) & (before[:, 0] < 0.9)
    return {"leaves": int(len(ids)), "deepest_centre_inside_cm": inside * 100.0,
            "in_path": int(path.sum()), "in_path_moved_10cm_pct": float(100.0 * np.mean(moved[path] > 0.1)),
            "beside": int(beside.sum()), "beside_median_moved_cm": float(100.0 * np.median(moved[beside]))}


def wind(args) -> dict:
    """A bed of settled leaves in a steady wind (speed at 2 m): the share carried
    more than 0.3 m from t = 1.5 s (the bed settled: released from at most 25 cm) to the end."""
    out = {}
    for speed in args.speeds:
        folder = Path(tempfile.mkdtemp(prefix="lightfall-wind-"))
        region = '{ kind = "box", center = [0.0, 0.0, 0.15], size = [2.0, 2.0, 0.2] }'
        text = ('fluid = "air"\n[scene]\nname = "bed"\nfps = 24\nduration = 4.5\nsubsteps = 2\nseed = 9\n'
                + LEAF.format(count=args.count, region=region, release_end=0.2)
                + f'\n[wind]\nspeed = {speed}\nreference_height = 2.0\n')
        usd = run_scene(text, folder, "bed", args.python)
        times, ids, c = positions_over_time(usd)
        before = c[int(1.5 * 24) - 1]
        moved = np.linalg.norm((c[-1] - before)[:, :2], axis=1)
        out[f"{speed:g} m/s"] = {"carried_0.3m_pct": float(100.0 * np.mean(moved > 0.3))}
    return out


def cost(args, device="cpu") -> dict:
    """Time of a step of ``count`` leaves settling into and lying in a pile on ``device`` (the
    Simulator API, 24 fps, one step a frame; a GPU's frames captured as CUDA graphs): dropped
    from 2-12 cm over a square holding about three layers, timed while they settle and once
    all rest; the flat step of the same bodies without a pile for reference; and both while
    every body is still airborne (dropped from 20 m) (docs/performance.md)."""
    import warp as wp

    from lightfall.physics.database import load_database
    from lightfall.scene.pile import PileConfig, PileState
    from lightfall.simulation.simulator import Simulator, build_model

    n = args.count
    rng = np.random.default_rng(3)
    side = float(np.sqrt(n * 0.0035 / 3.0))  # m: ~3 layers of 0.0035 m^2 leaves
    half = np.column_stack([rng.uniform(0.03, 0.045, n), rng.uniform(0.018, 0.025, n)])
    pos = np.column_stack([rng.uniform(-side / 2, side / 2, n), rng.uniform(-side / 2, side / 2, n),
                           rng.uniform(0.02, 0.12, n)])
    kw = dict(speed=rng.uniform(0.8, 1.2, n), chord=2 * half[:, 1], regime=rng.integers(2, 5, n), release_position=pos,
              half_size=half, outline=np.ones(n, dtype=np.int64), database=load_database(), seed=3, device=device)
    out = {"bodies": n, "side_m": round(side, 2)}

    def simulator(model, with_pile):
        pile = None
        if with_pile:
            order = model.body_order if model.body_order is not None else np.arange(n)
            pile = PileState(n=n, device=model.device, body_id=model.body_id.numpy(), thickness=np.full(n, 3e-4),
                             half_size=model.body_half_size.numpy(), outline=model.body_outline.numpy(),
                             threshold=np.full(n, 0.52)[order], config=PileConfig(), ustar_per_speed=0.0)
        return Simulator(model, fps=24.0, pile=pile), pile

    # every body airborne (dropped from 20 m): what the pile costs before anything rests
    high = dict(kw, release_position=pos + np.array([0.0, 0.0, 20.0]))
    for with_pile in (False, True):
        sim, _ = simulator(build_model(**high), with_pile)
        airborne = []
        for _ in range(12):
            t = time.perf_counter()
            sim.step()
            wp.synchronize_device(sim.device)
            airborne.append(time.perf_counter() - t)
        out["pile_airborne" if with_pile else "no_pile_airborne"] = {
            "step_s_median": _s(np.median(airborne[2:]))}
        del sim
    for with_pile in (False, True):
        model = build_model(**kw)
        sim, pile = simulator(model, with_pile)
        times = []
        for _ in range(36):  # 1.5 s: every body lands and settles
            t = time.perf_counter()
            sim.step()
            wp.synchronize_device(sim.device)
            times.append(time.perf_counter() - t)
        landed = float(np.mean(sim.frame_arrays().landed))
        rest = []
        for _ in range(5):
            t = time.perf_counter()
            sim.step()
            wp.synchronize_device(sim.device)
            rest.append(time.perf_counter() - t)
        key = "pile" if with_pile else "no_pile"
        out[key] = {"settling_step_s_max": _s(max(times[2:])), "settling_step_s_median": _s(np.median(times[2:])),
                    "resting_step_s_median": _s(np.median(rest)), "landed_share": round(landed, 3)}
        if with_pile:
            out[key]["grid_bodies"] = pile.resting()
            out[key]["grid_build_s"] = _time_grid(pile)
        del sim, model
    return out


def run(device="cpu", counts=(1_000_000,), repeat: int = 1) -> list[dict]:
    """The benchmark cases' rows (benchmarks/cases.toml ``piles``): :func:`cost` of each count
    ``repeat`` times, seconds a frame of each phase (value the median over the repeats; the
    settle's worst frame its own row)."""
    phases = {"airborne": ("no_pile_airborne", "step_s_median"), "airborne_pile": ("pile_airborne", "step_s_median"),
              "settling_worst": ("no_pile", "settling_step_s_max"), "settling_worst_pile": ("pile", "settling_step_s_max"),
              "resting": ("no_pile", "resting_step_s_median"), "resting_pile": ("pile", "resting_step_s_median")}
    rows = []
    for n in counts:
        runs = [cost(argparse.Namespace(count=int(n)), device=device) for _ in range(max(1, int(repeat)))]
        for name, (part, field) in phases.items():
            v = sorted(r[part][field] for r in runs)
            rows.append({"name": f"pile_step_{name}.{n}", "metric": "s", "value": v[len(v) // 2], "min": v[0],
                         "median": v[len(v) // 2], "max": v[-1], "n": int(n)})
    return rows


def _s(seconds) -> float:
    """Seconds to four significant digits (a CPU's seconds and a GPU's milliseconds alike)."""
    return float(f"{float(seconds):.4g}")


def _time_grid(pile) -> float:
    """Seconds of one full rebuild of the pile's hash grid (what a frame pays after a rest pose
    changed; an unchanged pile skips it)."""
    import warp as wp

    wp.synchronize_device(pile.device)
    t = time.perf_counter()
    pile._build_grid()
    wp.synchronize_device(pile.device)
    return _s(time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.piles")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("stack")
    s.add_argument("usd", type=Path)
    w = sub.add_parser("sweep")
    w.add_argument("--count", type=int, default=400)
    v = sub.add_parser("wind")
    v.add_argument("--count", type=int, default=400)
    v.add_argument("--speeds", type=float, nargs="+", default=[2.0, 9.0])
    for p in (w, v):  # another checkout's interpreter (its lightfall): the figures before a change
        p.add_argument("--python", default=sys.executable)
    c = sub.add_parser("cost")
    c.add_argument("--count", type=int, default=1_000_000)
    c.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    t = time.perf_counter()
    if args.cmd == "stack":
        result = pair_stats(read_bodies(args.usd))
    elif args.cmd == "sweep":
        result = sweep(args)
    elif args.cmd == "wind":
        result = wind(args)
    else:
        result = cost(args, device=args.device)
    result["seconds"] = round(time.perf_counter() - t, 1)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
