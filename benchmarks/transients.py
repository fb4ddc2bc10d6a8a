"""The beginning of every fall, measured from the written USD (issue: transients): drops from
rest, a coin dropped from 2 m, leaves released into a 3 m/s wind, a coin thrown up, launch
cones, tissue confetti with and without a cannon's jet, leaves detached from a PointInstancer.

    python -m benchmarks.transients [--lightfall CMD] [--out FILE.json] [--only NAME ...]

Each case writes a small scene, runs ``lightfall run`` on it (``--lightfall``: the command, by
default this checkout's ``python -m lightfall``; point it at another checkout's to compare) and
reads the USD back with pxr alone (not lightfall's reader): positions and orientations per
frame (z up, metres), each instance's release time. Prints one Markdown row per goal.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from pxr import Gf, Usd, UsdGeom, Vt

G = 9.81
#: U of the 1-euro-sized coin in air (m/s): ``lightfall classify --shape disk --diameter
#: 0.02325 --thickness 0.00233 --mass 0.0075 --fluid air``.
COIN_U = 11.997
COIN = """shape = "disk"
diameter = 0.02325
thickness = 0.00233
mass = 0.0075"""
LEAF = """shape = "leaf"
length = [0.05, 0.08]
width = [0.03, 0.045]
thickness = 0.0003
density = 600"""
TISSUE = """shape = "rectangle"
length = 0.012
width = 0.008
thickness = 8e-5
density = 250"""


def scene_text(name: str, body: str, *, count: int, center, fps: float = 60.0, duration: float = 1.0,
               substeps: int = 2, extra: str = "", tail: str = "", region: str | None = None) -> str:
    region = region or f'{{ kind = "point", center = [{center[0]}, {center[1]}, {center[2]}] }}'
    return f"""fluid = "air"
[scene]
name = "{name}"
fps = {fps}
duration = {duration}
substeps = {substeps}
seed = 11
up_axis = "Z"

[[emitter]]
name = "bodies"
{body}
count = {count}
region = {region}
release = {{ at = 0.0 }}
{extra}
{tail}
"""


def read_usd(path: Path) -> dict:
    """Frames of every instance of the first PointInstancer: times (F,) s, positions (F, N, 3)
    m z up, orientations (F, N, 4) xyzw z up, release times (N,) s."""
    stage = Usd.Stage.Open(str(path))
    inst = next(UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer))
    y_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    tcps = stage.GetTimeCodesPerSecond()
    codes = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5)
    pos = np.array([np.asarray(inst.GetPositionsAttr().Get(c), dtype=np.float64) for c in codes]) * mpu
    attr = inst.GetPrim().GetAttribute("orientationsf")
    if not attr or not attr.HasAuthoredValue():
        attr = inst.GetOrientationsAttr()
    q = []
    for c in codes:
        v = attr.Get(c)
        q.append([[x.GetImaginary()[0], x.GetImaginary()[1], x.GetImaginary()[2], x.GetReal()] for x in v])
    q = np.asarray(q, dtype=np.float64)
    if y_up:  # (x, y, z)_Y-up -> (x, -z, y); orientations turned by +90 degrees about x
        pos = np.stack([pos[..., 0], -pos[..., 2], pos[..., 1]], axis=-1)
        c = np.array([math.sin(math.pi / 4), 0.0, 0.0, math.cos(math.pi / 4)])
        q = quat_mul(np.broadcast_to(c, q.shape), q)
    rel = inst.GetPrim().GetAttribute("lightfall:releaseTime")
    release = np.asarray(rel.Get(codes[0]) if rel and rel.HasAuthoredValue() else np.zeros(pos.shape[1]))
    return {"t": (codes - codes[0]) / tcps, "p": pos, "q": q, "release": release.astype(np.float64)}


def quat_mul(a, b):
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv), aw * bw - np.sum(av * bv, -1, keepdims=True)], -1)


def rotation_angle(q0, q1):
    """Angle (rad) of the rotation from q0 to q1 (..., 4)."""
    d = np.abs(np.sum(q0 * q1, axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def at_time(d: dict, t: np.ndarray) -> np.ndarray:
    """Positions (N, 3) of each body at its own time t (N,) s, linear between frames."""
    f = np.interp(t, d["t"], np.arange(len(d["t"])))
    i0 = np.clip(np.floor(f).astype(int), 0, len(d["t"]) - 2)
    w = (f - i0)[:, None]
    n = np.arange(d["p"].shape[1])
    return d["p"][i0, n] * (1 - w) + d["p"][i0 + 1, n] * w


def run(cmd: list[str], text: str, work: Path, name: str) -> dict:
    toml = work / f"{name}.toml"
    toml.write_text(text)
    usd = work / f"{name}.usdc"
    subprocess.run([*cmd, "run", str(toml), "-o", str(usd), "--no-progress"], check=True, capture_output=True)
    return read_usd(usd)


def drop_still(cmd, work):
    """Leaves at rest in still air: the largest drop in the first 0.1 s (mm)."""
    d = run(cmd, scene_text("drop_still", LEAF, count=200, center=(0, 0, 3), fps=60, duration=0.2), work, "drop_still")
    drop = d["p"][0, :, 2] - at_time(d, d["release"] + 0.1)[:, 2]
    return {"first_drop_max_mm": 1000 * float(drop.max()), "first_drop_median_mm": 1000 * float(np.median(drop)),
            "free_fall_mm": 1000 * 0.5 * G * 0.01}


def coin_drop(cmd, work):
    """The 2 m coin drop: landing time and the landing points' std per axis."""
    d = run(cmd, scene_text("coin_drop", COIN, count=200, center=(0, 0, 2), fps=120, duration=1.2), work, "coin_drop")
    z = d["p"][:, :, 2]
    final = z[-1]
    landed = z <= final[None, :] + 0.012  # within the radius of the body's final height: touching
    first = np.argmax(landed, axis=0)
    xy = d["p"][-1, :, :2]
    return {"landing_time_median_s": float(np.median(d["t"][first])), "free_fall_s": math.sqrt(2 * 2.0 / G),
            "landing_std_x_m": float(np.std(xy[:, 0])), "landing_std_y_m": float(np.std(xy[:, 1]))}


def wind_pickup(cmd, work):
    """Leaves released in a 3 m/s wind at its reference height: mean downwind speed over the
    wind at 0.042 s and 0.5 s (centred differences of the positions)."""
    wind = """[wind]
speed = 3.0
reference_height = 3.0
direction = 0
z0 = 0.03
cells = 64
cell_size = 1.0
orientation_noise = 0.0"""
    text = scene_text("wind_pickup", LEAF, count=200, center=(0, 0, 3), fps=48, duration=0.6, tail=wind)
    d = run(cmd, text, work, "wind_pickup")
    out = {}
    for t in (0.042, 0.5):
        h = 1.0 / 48
        vx = (at_time(d, np.full(d["p"].shape[1], t + h))[:, 0] - at_time(d, np.full(d["p"].shape[1], t - h))[:, 0]) / (2 * h)
        out[f"wind_ratio_{t:g}s"] = float(np.mean(vx) / 3.0)
    return out


def coin_up(cmd, work):
    """A coin thrown straight up at 8 m/s: median apex over the drag formula's."""
    extra = 'launch = { speed = 8.0, direction = [0, 0, 1], cone = 0.0 }'
    d = run(cmd, scene_text("coin_up", COIN, count=100, center=(0, 0, 0.5), fps=120, duration=1.0, extra=extra),
            work, "coin_up")
    apex = d["p"][:, :, 2].max(axis=0) - d["p"][0, :, 2]
    want = COIN_U**2 / (2 * G) * math.log(1 + 64.0 / COIN_U**2)
    return {"apex_median_m": float(np.median(apex)), "apex_drag_formula_m": want, "apex_no_drag_m": 64 / (2 * G)}


def cone(cmd, work):
    """Coins thrown at 12 m/s into a 20 degree cone about +z: the median angle of their first
    frame's displacement from the axis (deg; uniform over the cap: 14.1)."""
    extra = 'launch = { speed = 12.0, direction = [0, 0, 1], cone = 20.0 }'
    d = run(cmd, scene_text("cone", COIN, count=400, center=(0, 0, 1), fps=240, duration=0.02, extra=extra), work, "cone")
    step = d["p"][1] - d["p"][0]
    step[:, 2] += 0.5 * G * d["t"][1] ** 2  # gravity's sag over the frame
    ang = np.degrees(np.arccos(np.clip(step[:, 2] / np.linalg.norm(step, axis=1), -1, 1)))
    return {"cone_median_deg": float(np.median(ang)), "cone_max_deg": float(ang.max())}


def cannon(cmd, work, jet: bool):
    """Tissue confetti launched up at 20 m/s from a nozzle 1 m up, with or without a 30 m/s,
    6 cm, 0.4 s jet: the median apex above the nozzle (m)."""
    extra = 'launch = { speed = 20.0, direction = [0, 0, 1], cone = 4.0 }'
    tail = """[[jet]]
origin = [0.0, 0.0, 1.0]
direction = [0.0, 0.0, 1.0]
speed = 30.0
diameter = 0.06
start = 0.0
duration = 0.4""" if jet else ""
    name = "cannon_jet" if jet else "cannon"
    d = run(cmd, scene_text(name, TISSUE, count=200, center=(0, 0, 1.0), fps=60, duration=2.0, extra=extra, tail=tail),
            work, name)
    apex = d["p"][:, :, 2].max(axis=0) - 1.0
    return {f"apex_median_{'jet' if jet else 'no_jet'}_m": float(np.median(apex))}


def instancer_asset(path: Path, count: int = 60) -> None:
    """A Z-up PointInstancer of ``count`` leaves 3 m up in random poses (seeded)."""
    rng = np.random.default_rng(4)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    inst = UsdGeom.PointInstancer.Define(stage, "/Tree/Leaves")
    proto = UsdGeom.Mesh.Define(stage, "/Tree/Leaves/Prototypes/Leaf")
    proto.CreatePointsAttr([(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0), (-0.5, 0.5, 0)])
    proto.CreateFaceVertexCountsAttr([4])
    proto.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    inst.CreatePrototypesRel().SetTargets([proto.GetPath()])
    p = np.column_stack([rng.uniform(-2, 2, count), rng.uniform(-2, 2, count), np.full(count, 3.0)])
    q = rng.normal(size=(count, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    inst.CreatePositionsAttr(Vt.Vec3fArray([Gf.Vec3f(*map(float, x)) for x in p]))
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(float(x[3]), float(x[0]), float(x[1]), float(x[2])) for x in q]))
    inst.CreateScalesAttr(Vt.Vec3fArray([Gf.Vec3f(0.07, 0.04, 1.0)] * count))
    inst.CreateProtoIndicesAttr(Vt.IntArray([0] * count))
    stage.GetRootLayer().Save()


def instancer(cmd, work):
    """Leaves detached from a PointInstancer through 2 s: the median rotation over the release
    frame over the median rotation per frame in flight (frames 0.5 s after release on)."""
    asset = work / "leaves_src.usda"
    instancer_asset(asset)
    region = f'{{ kind = "usd", asset = "{asset}", prim = "/Tree/Leaves" }}'
    text = scene_text("instancer", LEAF, count=60, center=None, fps=24, duration=2.0, region=region).replace(
        'release = { at = 0.0 }', 'release = { start = 0.2, end = 0.6 }')
    d = run(cmd, text, work, "instancer")
    fr = d["t"]
    n = d["p"].shape[1]
    k = np.searchsorted(fr, d["release"], side="right")  # the first frame after the release
    rows = np.arange(n)
    release_turn = rotation_angle(d["q"][k - 1, rows], d["q"][k, rows])
    turns = rotation_angle(d["q"][:-1], d["q"][1:])  # (F - 1, N)
    z = d["p"][:, :, 2]
    flying = (fr[:-1, None] > d["release"][None, :] + 0.5) & (z[1:] > 0.05)
    per_frame = np.array([np.median(turns[flying[:, j], j]) if flying[:, j].any() else np.nan for j in range(n)])
    ratio = release_turn / per_frame
    return {"release_turn_median_deg": float(np.degrees(np.median(release_turn))),
            "release_turn_max_deg": float(np.degrees(release_turn.max())),
            "release_over_flight_median": float(np.nanmedian(ratio)), "release_over_flight_p90": float(np.nanpercentile(ratio, 90))}


CASES = {
    "drop_still": drop_still, "coin_drop": coin_drop, "wind_pickup": wind_pickup, "coin_up": coin_up, "cone": cone,
    "cannon": lambda c, w: cannon(c, w, False), "cannon_jet": lambda c, w: cannon(c, w, True), "instancer": instancer,
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lightfall", default=f"{shlex.quote(sys.executable)} -m lightfall",
                    help="the lightfall command to measure (default: this Python's)")
    ap.add_argument("--out", type=Path, help="write the numbers as JSON here")
    ap.add_argument("--only", nargs="*", choices=sorted(CASES), help="run only these cases")
    args = ap.parse_args(argv)
    cmd = shlex.split(args.lightfall)
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only or CASES:
            try:
                results[name] = CASES[name](cmd, Path(tmp))
            except subprocess.CalledProcessError as e:
                results[name] = {"error": (e.stderr or b"").decode(errors="replace").strip().splitlines()[-1:]}
            for key, value in results[name].items():
                print(f"| {name} | {key} | {value if isinstance(value, list) else f'{value:.4g}'} |", flush=True)
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
