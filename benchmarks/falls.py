"""How bodies fall, measured from a written USD file alone (pxr and numpy; no lightfall code).

    python -m benchmarks.falls OUT.usdc [--json FILE]

Per PointInstancer, over the airborne frames of every body (from its first moving frame to the
frame its height stops falling for good), each frame is classed from the written orientations
and velocities:

- *tumbling*: the body turns over: the world-up component of its broadside normal (the
  prototype's thinnest axis) changes sign at a frame within TUMBLE_GAP s of another such
  flip, the frames between two flips being tumbling (a lone flip: FLIP_HALF s either side);
- *helical*: not tumbling, and over the window of +-HELIX_WINDOW s its horizontal velocity keeps
  turning one way by at least HELIX_TURN deg without slowing below HELIX_SPEED of its median
  (a zigzag reverses through zero speed, a helix does not);
- *fluttering*: neither, and the horizontal velocity reverses inside the window (its component
  along the window's mean direction of swing changes sign); other frames are *gliding*.

Also: the lateral-velocity autocorrelation (horizontal velocity less the body's mean; its largest
value within half a period of 5 and 10 of the body's own periods, the period twice the median
time between sign changes of its lateral velocity's main component less its running mean over
PERIOD_SMOOTH s; the mean over bodies whose fall lasts that long); the drift angle atan(horizontal distance from release to the
resting point / drop); the share landing face up; per body the shares of tumbling and
fluttering; and pops: frames whose rotation (the angle between consecutive written
orientations) exceeds 3 x the median of its 10 neighbours + 1 deg, with the largest miss of the
written angular velocity (mean of the two frames') against the rotation between them.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from pxr import Usd, UsdGeom

TUMBLE_GAP = 0.6
FLIP_HALF = 0.1
HELIX_WINDOW = 0.25
HELIX_TURN = 270.0
HELIX_SPEED = 0.3
POP_FACTOR = 3.0
POP_MARGIN_DEG = 1.0
POP_NEIGHBOURS = 5
PERIOD_SMOOTH = 1.0


def qmul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def qrot(q, v):
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def rotvec(q0, q1):
    """World rotation vector (rad) from q0 to q1, the shorter way."""
    d = qmul(q1, q0 * np.array([-1.0, -1.0, -1.0, 1.0]))
    d = np.where(d[..., 3:] < 0, -d, d)
    s = np.linalg.norm(d[..., :3], axis=-1)
    return d[..., :3] * np.where(s > 1e-12, 2.0 * np.arctan2(s, d[..., 3]) / np.maximum(s, 1e-30), 0.0)[..., None]


def read(path):
    """Per instancer: (name, t (F,), pos (F, N, 3) z up, q (F, N, 4) xyzw, v, w (F, N, 3), thin (N,), release (N,))."""
    stage = Usd.Stage.Open(str(path))
    up = UsdGeom.GetStageUpAxis(stage)
    mpu = UsdGeom.GetStageMetersPerUnit(stage) or 1.0
    tcps = stage.GetTimeCodesPerSecond()
    out = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.PointInstancer):
            continue
        inst = UsdGeom.PointInstancer(prim)
        qa = prim.GetAttribute("orientationsf")
        qa = qa if qa and qa.HasAuthoredValue() else inst.GetOrientationsAttr()
        times = inst.GetPositionsAttr().GetTimeSamples()
        pos = np.array([np.array(inst.GetPositionsAttr().Get(t), dtype=np.float64) for t in times]) * mpu
        quat = []
        for t in times:
            a = np.array([[x.GetImaginary()[0], x.GetImaginary()[1], x.GetImaginary()[2], x.GetReal()]
                          for x in qa.Get(t)], dtype=np.float64)
            quat.append(a)
        quat = np.array(quat)
        vel = np.array([np.array(inst.GetVelocitiesAttr().Get(t), dtype=np.float64) for t in times]) * mpu
        ang = np.radians(np.array([np.array(inst.GetAngularVelocitiesAttr().Get(t), dtype=np.float64) for t in times]))
        # the thinnest prototype axis is the broadside normal
        protos = inst.GetPrototypesRel().GetTargets()
        idx = np.array(inst.GetProtoIndicesAttr().Get(), dtype=np.int64)
        scales = np.array(inst.GetScalesAttr().Get() or np.ones((len(idx), 3)), dtype=np.float64)
        thin_p = []
        for p in protos:
            ext = None
            for d in Usd.PrimRange(stage.GetPrimAtPath(p)):
                if d.IsA(UsdGeom.Mesh):
                    pts = np.array(UsdGeom.Mesh(d).GetPointsAttr().Get(), dtype=np.float64)
                    ext = np.ptp(pts, axis=0)
                    break
            thin_p.append(ext if ext is not None else np.array([1.0, 1.0, 0.0]))
        thin = np.argmin(np.array(thin_p)[idx] * np.abs(scales), axis=1)
        rel_attr = prim.GetAttribute("lightfall:releaseTime")
        release = np.array(rel_attr.Get(), dtype=np.float64) if rel_attr and rel_attr.Get() is not None else np.zeros(len(idx))
        if up == UsdGeom.Tokens.y:  # (x, y, z) written as (x, z, -y): back to z up
            swap = lambda a: np.stack([a[..., 0], -a[..., 2], a[..., 1]], axis=-1)
            pos, vel, ang = swap(pos), swap(vel), swap(ang)
            # the rotation R' = S R with S (x, y, z) -> (x, z, -y): q = s^-1 q', s the quaternion of S
            s = np.array([np.sin(np.pi / 4), 0.0, 0.0, np.cos(np.pi / 4)])  # s^-1: +90 deg about x
            quat = qmul(np.broadcast_to(s, quat.shape), quat)
        out.append((prim.GetName(), np.array(times) / tcps, pos, quat, vel, ang, thin, release))
    return out


def airborne_span(t, pos, vel, release, i):
    """[a, b): first frame after release .. the last frame it still falls."""
    a = int(np.searchsorted(t, release[i] + 1e-9))
    z = pos[:, i, 2]
    speed = np.linalg.norm(vel[:, i], axis=1)
    moving = np.flatnonzero(speed > 1e-6)
    b = int(moving[-1]) + 1 if len(moving) else a
    # the settle's last frames (slide on the ground) are not airborne: stop where it is lowest
    zmin = z[b - 1] if b > a else 0.0
    low = np.flatnonzero(z[a:b] <= zmin + 0.01)
    if len(low):
        b = a + int(low[0])
    return a, max(a, b)


def classify_frames(t, n_z, vh):
    """Per airborne frame: 0 gliding, 1 fluttering, 2 helical, 3 tumbling."""
    F = len(t)
    cls = np.zeros(F, dtype=np.int8)
    if F < 3:
        return cls
    dt = float(np.median(np.diff(t)))
    sgn = np.sign(n_z)
    flips = np.flatnonzero(sgn[1:] * sgn[:-1] < 0) + 1
    tumble = np.zeros(F, dtype=bool)
    for j, f in enumerate(flips):
        near = [g for g in (flips[j - 1] if j else None, flips[j + 1] if j + 1 < len(flips) else None)
                if g is not None and abs(t[g] - t[f]) <= TUMBLE_GAP]
        if near:
            for g in near:
                tumble[min(f, g):max(f, g) + 1] = True
        else:
            h = int(round(FLIP_HALF / dt))
            tumble[max(0, f - h):f + h + 1] = True
    w = max(1, int(round(HELIX_WINDOW / dt)))
    speed = np.linalg.norm(vh, axis=1)
    ang = np.unwrap(np.arctan2(vh[:, 1], vh[:, 0]))
    for k in range(F):
        if tumble[k]:
            cls[k] = 3
            continue
        a, b = max(0, k - w), min(F, k + w + 1)
        sp = speed[a:b]
        med = np.median(sp)
        if med > 0 and sp.min() >= HELIX_SPEED * med and abs(ang[b - 1] - ang[a]) >= np.radians(HELIX_TURN):
            cls[k] = 2
            continue
        d = vh[a:b] - vh[a:b].mean(axis=0)
        if len(d) >= 3:
            u, s, vt = np.linalg.svd(d, full_matrices=False)
            comp = vh[a:b] @ vt[0]
            if comp.min() < 0.0 < comp.max():
                cls[k] = 1
    return cls


def pops(t, q, w):
    """(pop count, frames tested, largest pop (deg), largest miss of the written angular velocity (deg))."""
    F = len(t)
    if F < 2 * POP_NEIGHBOURS + 3:
        return 0, 0, 0.0, 0.0
    rv = rotvec(q[:-1], q[1:])
    rot = np.degrees(np.linalg.norm(rv, axis=1))
    dt = np.diff(t)
    miss = np.degrees(np.linalg.norm(rv - 0.5 * (w[:-1] + w[1:]) * dt[:, None], axis=1))
    count, tested, worst = 0, 0, 0.0
    for k in range(POP_NEIGHBOURS, len(rot) - POP_NEIGHBOURS):
        nb = np.concatenate([rot[k - POP_NEIGHBOURS:k], rot[k + 1:k + 1 + POP_NEIGHBOURS]])
        tested += 1
        if rot[k] > POP_FACTOR * np.median(nb) + POP_MARGIN_DEG:
            count += 1
            worst = max(worst, rot[k])
    return count, tested, worst, float(miss.max())


def autocorrelation(t, vh, periods=(5, 10)):
    """{k: the largest normalised autocorrelation of the lateral velocity less its mean within
    half a period of k of the body's own periods}: the period 1 / f of the strongest frequency of
    v_x + i v_y (zero excluded); bodies whose fall is too short for 10.5 periods give nothing."""
    d = vh - vh.mean(axis=0)
    n = len(d)
    if n < 16:
        return {}
    dt = float(np.median(np.diff(t)))
    # the period: twice the median time between sign changes of the main component of the
    # lateral velocity less its running mean over PERIOD_SMOOTH s
    m = max(1, min(n, int(round(PERIOD_SMOOTH / dt))))
    kernel = np.ones(m) / m
    hp = d - np.stack([np.convolve(d[:, j], kernel, mode="same") for j in (0, 1)], axis=1)
    comp = hp @ np.linalg.svd(hp, full_matrices=False)[2][0]
    cross = np.flatnonzero(np.sign(comp[1:]) * np.sign(comp[:-1]) < 0)
    if len(cross) < 3:
        return {}
    period = 2.0 * dt * float(np.median(np.diff(cross)))
    out = {}
    for k in periods:
        lo, hi = int(round((k - 0.5) * period / dt)), int(round((k + 0.5) * period / dt))
        if hi >= n - 8 or lo < 1:
            continue
        c = [np.sum(d[:-L] * d[L:]) / (0.5 * np.sum(d[:-L] ** 2 + d[L:] ** 2)) for L in range(lo, hi + 1)]
        out[k] = float(max(c))
    return out


def measure(path):
    results = {}
    for name, t, pos, q, vel, ang, thin, release in read(path):
        N = pos.shape[1]
        counts = np.zeros(4)
        per_body = []
        drift, face_up = [], []
        num = {5: 0.0, 10: 0.0}
        den = {5: 0.0, 10: 0.0}
        pop_n = pop_t = 0
        pop_max = miss_max = 0.0
        for i in range(N):
            a, b = airborne_span(t, pos, vel, release, i)
            if b - a < 5:
                continue
            normal = qrot(q[a:b, i], np.eye(3)[thin[i]])
            vh = vel[a:b, i, :2]
            cls = classify_frames(t[a:b], normal[:, 2], vh)
            c = np.bincount(cls, minlength=4)
            counts += c
            per_body.append(c / c.sum())
            # drift from the release point to the resting point, over the drop
            start, end = pos[max(a - 1, 0), i], pos[-1, i]
            drop = start[2] - end[2]
            if drop > 0.5:
                drift.append(np.degrees(np.arctan2(np.linalg.norm(end[:2] - start[:2]), drop)))
                face_up.append(qrot(q[-1, i], np.eye(3)[thin[i]])[2] > 0)
            # lateral autocorrelation's envelope at 5 and 10 own periods
            for k, c in autocorrelation(t[a:b], vh).items():
                num[k] += c
                den[k] += 1
            pc, pt, pm, mm = pops(t[a:b], q[a:b, i], ang[a:b, i])
            pop_n += pc
            pop_t += pt
            pop_max = max(pop_max, pm)
            miss_max = max(miss_max, mm)
        total = counts.sum()
        pb = np.array(per_body) if per_body else np.zeros((0, 4))
        results[name] = {
            "bodies": len(per_body),
            "airborne_frames": int(total),
            "gliding": counts[0] / total if total else None,
            "fluttering": counts[1] / total if total else None,
            "helical": counts[2] / total if total else None,
            "tumbling": counts[3] / total if total else None,
            "both_flutter_and_tumble": float(np.mean((pb[:, 1] >= 0.1) & (pb[:, 3] >= 0.1))) if len(pb) else None,
            "autocorrelation_5": num[5] / den[5] if den[5] else None,
            "autocorrelation_10": num[10] / den[10] if den[10] else None,
            "autocorrelation_bodies": den[5],
            "drift_median_deg": float(np.median(drift)) if drift else None,
            "drift_p90_deg": float(np.percentile(drift, 90)) if drift else None,
            "face_up": float(np.mean(face_up)) if face_up else None,
            "pops": pop_n,
            "pop_frames_tested": pop_t,
            "pop_max_deg": pop_max,
            "rate_miss_max_deg": miss_max,
        }
    return results


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("usd")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    res = measure(args.usd)
    for name, r in res.items():
        print(name)
        for k, v in r.items():
            print(f"  {k:26s} {v:.3f}" if isinstance(v, float) else f"  {k:26s} {v}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
