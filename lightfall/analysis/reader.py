"""Reading a written stage back: the ``pxr.UsdValidation`` check (:func:`validation_errors`) and
the animation in the simulator's frame (:func:`read_tracks`), for ``lightfall stats`` and
``lightfall preview``.

:func:`read_tracks` reads every ``UsdGeom.PointInstancer`` of a stage at each time sample of its
``positions`` (at each whole time code of the stage's range when they are motion samples across
the shutter): ``positions`` (stage units), ``orientationsf`` (else ``orientations``),
``velocities`` (units/s, optional), ``angularVelocities`` (degrees/s, optional), ``ids``,
``invisibleIds`` (and ``lightfall:releaseTime``: a body waiting drawn before its release is not
visible to the measures), ``scales`` and ``protoIndices``, and the points of each prototype (every
point-based prim under it, in the prototype root's parent space, so the prototype's own
transform counts, as it does for the instancer; its bounding box corners where it has no points).

It undoes what lightfall's writer does (docs/design.md §1 and §9): with ``upAxis = Y`` a z-up
point or vector (x, y, z) was written as (x, z, -y) and an orientation q as c * q with c the
rotation of -90 degrees about x, so here (x, y, z)_file -> (x, -z, y) and q -> c^-1 * q
(:mod:`lightfall.shot.axes`);
positions, velocities and scales are multiplied by ``metersPerUnit``; angular velocities are
turned from degrees/s into rad/s. Times are (time code - start time code) / timeCodesPerSecond, s.

Ground: a ``lightfall:ground_height`` entry of the root layer's customLayerData (m, z up) is
taken as the ground height; without it the caller finds the rest plane from the bodies.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Tf, Usd, UsdGeom, UsdValidation

from lightfall.analysis.stats import Tracks
from lightfall.errors import LightfallError
from lightfall.shot.axes import quat_y_to_z, y_to_z

#: File name endings read as USD.
USD_SUFFIXES = (".usd", ".usda", ".usdc")


@dataclass
class StageInfo:
    """What the stage says about its frame and time."""

    path: str
    up_axis: str
    meters_per_unit: float
    time_codes_per_second: float
    #: Time codes read (the positions' time samples), in order.
    time_codes: np.ndarray
    #: Ground height (m, z up) recorded in the file, or None.
    ground: float | None


def validation_errors(path: str | Path, include_warnings: bool = False) -> list[str]:
    """Run every registered ``pxr.UsdValidation`` validator on the stage at ``path``; return
    one line per error (and per warning when asked), empty when the stage is clean."""

    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    stage = Usd.Stage.Open(str(path))
    out = []
    for err in context.Validate(stage):
        if err.HasNoError():
            continue
        kind = err.GetType()
        if kind == UsdValidation.ValidationErrorType.Error or (
                include_warnings and kind == UsdValidation.ValidationErrorType.Warn):
            out.append(f"{err.GetValidator().GetMetadata().name if err.GetValidator() else '?'}: "
                       f"{err.GetErrorAsString()}")
    return out


def _y_to_z(v: np.ndarray) -> np.ndarray:
    """Points or vectors (F, N, 3) of a Y-up stage into z-up (:func:`~lightfall.shot.axes.y_to_z`)."""
    return y_to_z(v.reshape(-1, 3)).reshape(v.shape)


def _array(value, dtype, shape_tail: tuple, what: str, who: str) -> np.ndarray:
    a = np.asarray(value if value is not None else [], dtype=dtype)
    if a.size == 0:
        return np.zeros((0, *shape_tail), dtype=dtype)
    if a.shape[1:] != shape_tail:
        raise LightfallError(f"{who}: {what} has shape {a.shape}; expected (n, {', '.join(map(str, shape_tail))})")
    return a


def _prototype_points(stage, inst: UsdGeom.PointInstancer, where: str, who: str) -> list[np.ndarray]:
    """Each prototype's points (M, 3), prototype units, in the prototype root's parent space."""
    cache = UsdGeom.XformCache(Usd.TimeCode.EarliestTime())
    out = []
    targets = inst.GetPrototypesRel().GetTargets()
    if not targets:
        raise LightfallError(f"{who}: {where} has no prototypes")
    for target in targets:
        root = stage.GetPrimAtPath(target)
        if not root:
            raise LightfallError(f"{who}: {where}: prototype {target} does not exist")
        parent = root.GetParent()
        pts = []
        for prim in Usd.PrimRange(root, Usd.TraverseInstanceProxies()):
            if not prim.IsA(UsdGeom.PointBased):
                continue
            p = np.asarray(UsdGeom.PointBased(prim).GetPointsAttr().Get(Usd.TimeCode.EarliestTime()) or [],
                           dtype=np.float64).reshape(-1, 3)
            if not len(p):
                continue
            m, _ = cache.ComputeRelativeTransform(prim, parent)
            m = np.array(m, dtype=np.float64)  # row vectors: [p, 1] @ m
            pts.append(p @ m[:3, :3] + m[3, :3])
        if not pts:
            bbox = UsdGeom.BBoxCache(Usd.TimeCode.EarliestTime(), [UsdGeom.Tokens.default_, UsdGeom.Tokens.proxy,
                                                                    UsdGeom.Tokens.render])
            rng = bbox.ComputeRelativeBound(root, parent).ComputeAlignedRange()
            if rng.IsEmpty():
                raise LightfallError(f"{who}: {where}: prototype {target} has no geometry (no points, empty bounds)")
            lo, hi = np.asarray(rng.GetMin()), np.asarray(rng.GetMax())
            pts.append(np.array(list(itertools.product(*zip(lo, hi)))))  # the 8 corners
        out.append(np.concatenate(pts))
    return out


def read_tracks(path: str | Path, max_bodies: int | None = None, who: str = "stats") -> tuple[list[Tracks], StageInfo]:
    """Every PointInstancer of the stage at ``path`` as :class:`~lightfall.analysis.stats.Tracks` (z up,
    SI units), and the stage's frame and time. With ``max_bodies``, an instancer with more
    instances gives that many, evenly spaced over its instance order (``Tracks.total`` says how
    many it has). Bad input raises a one-line LightfallError that starts with ``who`` (the
    command reading the file)."""
    path = Path(path)
    if not path.is_file():
        raise LightfallError(f"{who}: {str(path)!r} is not a file; a .usdc/.usda/.usd written by lightfall run "
                             "is required")
    if path.suffix.lower() not in USD_SUFFIXES:
        raise LightfallError(f"{who}: {str(path)!r} is not a USD file; allowed: {', '.join(USD_SUFFIXES)} "
                             "(written by lightfall run)")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as e:
        # the first error's own text, without pxr's "Error in '<function>' at line <n> in file <f> :"
        text = " ".join(str(e).split())
        found = re.findall(r" in file \S+ : '(.*?)'(?= Error in |$)", text)
        detail = (found[0] if found else text)[:200] or type(e).__name__
        raise LightfallError(f"{who}: {str(path)!r} could not be opened as USD ({detail})") from None
    if stage is None:
        raise LightfallError(f"{who}: {str(path)!r} could not be opened as USD")
    instancers = [UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)]
    if not instancers:
        raise LightfallError(f"{who}: {str(path)!r} has no PointInstancer; lightfall run writes one per emitter")
    y_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    tcps = float(stage.GetTimeCodesPerSecond() or 24.0)
    start = float(stage.GetStartTimeCode()) if stage.HasAuthoredTimeCodeRange() else None
    names = [i.GetPrim().GetName() for i in instancers]
    tracks, codes = [], np.zeros(0)
    for inst, name in zip(instancers, names):
        label = name if names.count(name) == 1 else str(inst.GetPrim().GetPath())  # unique labels
        tr, c = _read_instancer(stage, inst, label, y_up, mpu, tcps, start, max_bodies, who)
        tracks.append(tr)
        codes = c if len(c) > len(codes) else codes
    ground = (stage.GetRootLayer().customLayerData or {}).get("lightfall:ground_height")
    info = StageInfo(str(path), "Y" if y_up else "Z", mpu, tcps, codes, None if ground is None else float(ground))
    return tracks, info


def _read_instancer(stage, inst: UsdGeom.PointInstancer, label: str, y_up: bool, mpu: float, tcps: float,
                    start: float | None, max_bodies: int | None, who: str) -> tuple[Tracks, np.ndarray]:
    """One instancer's tracks (z up, SI; at most ``max_bodies`` of its instances) and the time
    codes read."""
    prim = inst.GetPrim()
    where = f"instancer {prim.GetPath()}"
    world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
    if not np.allclose(world, np.eye(4), atol=1e-9):
        raise LightfallError(f"{who}: {where} has a transform of its own; only untransformed instancers "
                             "(as lightfall writes them) can be measured")
    pos_attr = inst.GetPositionsAttr()
    codes = np.asarray(pos_attr.GetTimeSamples(), dtype=np.float64)
    if len(codes) and np.any(np.abs(codes - np.round(codes)) > 1e-6) and stage.HasAuthoredTimeCodeRange():
        # motion samples across the shutter: the frames are the whole time codes of the range
        codes = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5, dtype=np.float64)
    if not len(codes):
        if not pos_attr.HasAuthoredValue():
            raise LightfallError(f"{who}: {where} has no positions")
        codes = np.array([stage.GetStartTimeCode()], dtype=np.float64)
    orient = prim.GetAttribute("orientationsf")
    if not orient or not orient.HasAuthoredValue():
        orient = inst.GetOrientationsAttr()
    vel_attr, ang_attr = inst.GetVelocitiesAttr(), inst.GetAngularVelocitiesAttr()
    has_vel, has_ang = vel_attr.HasAuthoredValue(), ang_attr.HasAuthoredValue()
    first = Usd.TimeCode(float(codes[0]))
    n = len(_array(pos_attr.Get(first), np.float64, (3,), f"{where} positions", who))
    ids = np.arange(n)
    if inst.GetIdsAttr().HasAuthoredValue():
        ids = _array(inst.GetIdsAttr().Get(first), np.int64, (), f"{where} ids", who)
        if len(ids) != n:
            raise LightfallError(f"{who}: {where} has {len(ids)} ids and {n} positions")
    release = prim.GetAttribute("lightfall:releaseTime")
    release = (np.asarray(release.Get(), dtype=np.float64) if release and release.HasAuthoredValue()
               else None)
    if release is not None and len(release) != n:
        raise LightfallError(f"{who}: {where} has {len(release)} lightfall:releaseTime values and {n} positions")
    pick = slice(None)
    if max_bodies is not None and n > max_bodies:
        pick = np.unique(np.linspace(0, n - 1, max_bodies).round().astype(np.int64))
    ids = ids[pick]
    release = None if release is None else release[pick]
    base = start if start is not None else float(codes[0])
    P, Q, V, W, VIS = [], [], [], [], []
    for c in codes:
        tc = Usd.TimeCode(float(c))
        p = _array(pos_attr.Get(tc), np.float64, (3,), f"{where} positions", who)
        if len(p) != n:
            raise LightfallError(f"{who}: {where} has {n} positions at time {codes[0]:g} and {len(p)} at {c:g}; "
                                 "a constant instance count is required")
        P.append(p[pick])
        Q.append(_sized(orient.Get(tc) if orient.HasAuthoredValue() else None, (4,), n, f"{where} orientations",
                        c, who)[pick])
        if has_vel:
            V.append(_sized(vel_attr.Get(tc), (3,), n, f"{where} velocities", c, who)[pick])
        if has_ang:
            W.append(_sized(ang_attr.Get(tc), (3,), n, f"{where} angularVelocities", c, who)[pick])
        hidden = np.asarray(inst.GetInvisibleIdsAttr().Get(tc) or [], dtype=np.int64)
        vis = ~np.isin(ids, hidden)
        if release is not None:  # bodies waiting drawn at their release pose are not released yet
            vis &= release <= (c - base) / tcps + 1e-6
        VIS.append(vis)
    pos = np.array(P) * mpu
    q = np.array(Q)
    q /= np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), 1e-30)
    vel = np.array(V) * mpu if has_vel else None
    ang = np.radians(np.array(W)) if has_ang else None
    if y_up:
        pos, q = _y_to_z(pos), quat_y_to_z(q)
        vel = None if vel is None else _y_to_z(vel)
        ang = None if ang is None else _y_to_z(ang)
    scales = np.ones((n, 3))
    if inst.GetScalesAttr().HasAuthoredValue():
        scales = _sized(inst.GetScalesAttr().Get(first), (3,), n, f"{where} scales", codes[0], who)
    pidx = np.zeros(n, dtype=np.int64)
    if inst.GetProtoIndicesAttr().HasAuthoredValue():
        pidx = _array(inst.GetProtoIndicesAttr().Get(first), np.int64, (), f"{where} protoIndices", who)
    outlines = _prototype_points(stage, inst, where, who)
    if len(pidx) != n or (n and (pidx.min() < 0 or pidx.max() >= len(outlines))):
        raise LightfallError(f"{who}: {where} protoIndices do not match its {n} positions and "
                             f"{len(outlines)} prototypes")
    return Tracks(name=label, times=(codes - base) / tcps, position=pos, orientation=q, visible=np.array(VIS),
                  scale=scales[pick] * mpu, outlines=outlines, proto_index=pidx[pick], velocity=vel,
                  angular_velocity=ang, total=None if len(ids) == n else n), codes


def _sized(value, tail: tuple, n: int, what: str, code: float, who: str) -> np.ndarray:
    """A per-instance array of n rows (identity quaternions for a missing orientation)."""
    if value is None and tail == (4,):
        return np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    a = _array(value, np.float64, tail, what, who)
    if len(a) != n:
        raise LightfallError(f"{who}: {what} has {len(a)} values at time {code:g} for {n} instances")
    return a
