"""Reading written stages back: the ``pxr.UsdValidation`` check and the sample of instances
that ``lightfall preview`` draws."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom

from lightfall.errors import LightfallError
from lightfall.usd.axes import quat_y_to_z, y_to_z


def validation_errors(path: str | Path, include_warnings: bool = False) -> list[str]:
    """Run every registered ``pxr.UsdValidation`` validator on the stage at ``path``; return
    one line per error (and per warning when asked), empty when the stage is clean."""
    from pxr import UsdValidation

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


@dataclass
class InstanceSample:
    """Some instances of a stage at every frame, back in the simulator's frame (z up, metres)."""

    #: Frame times from the first frame (F,), s.
    times: np.ndarray
    #: Positions (F, B, 3), m.
    position: np.ndarray
    #: Orientations (F, B, 4), xyzw unit quaternions.
    orientation: np.ndarray
    #: Whether each instance is visible (released) at each frame (F, B).
    visible: np.ndarray
    #: (length, chord) of each instance (B, 2), m.
    size: np.ndarray


def read_instances(path: str | Path, bodies: int = 48) -> InstanceSample:
    """About ``bodies`` instances, spread over each PointInstancer's ids, read back from a
    lightfall USD file at every time code from start to end (errors name ``preview``, the one
    command that reads them)."""
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as e:  # pxr raises Tf errors for unreadable files
        detail = " ".join(str(e).split())[:200] or type(e).__name__
        raise LightfallError(f"preview: {str(path)!r} could not be opened as USD ({detail})") from None
    if stage is None:
        raise LightfallError(f"preview: {str(path)!r} is not a USD file lightfall can open")
    y_up = UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    instancers = [UsdGeom.PointInstancer(p) for p in stage.Traverse() if p.IsA(UsdGeom.PointInstancer)]
    if not instancers:
        raise LightfallError(f"preview: {str(path)!r} has no PointInstancer")
    t0, t1 = stage.GetStartTimeCode(), stage.GetEndTimeCode()
    codes = np.arange(t0, t1 + 0.5)
    per = max(1, bodies // len(instancers))
    P, Q, V, S = [], [], [], []
    for inst in instancers:
        ids = np.asarray(inst.GetIdsAttr().Get(codes[0]))
        pick = np.unique(np.linspace(0, len(ids) - 1, min(per, len(ids))).round().astype(int))
        scales = np.asarray(inst.GetScalesAttr().Get(codes[0]))[pick]
        S.append(scales[:, :2] * mpu)
        p_e, q_e, v_e = [], [], []
        for t in codes:
            p = np.asarray(inst.GetPositionsAttr().Get(t))[pick] * mpu
            q = np.asarray(inst.GetPrim().GetAttribute("orientationsf").Get(t), dtype=np.float64)[pick]  # xyzw
            hidden = set(np.asarray(inst.GetInvisibleIdsAttr().Get(t) or []).tolist())
            v_e.append(np.array([ids[i] not in hidden for i in pick]))
            if y_up:
                p, q = y_to_z(p), quat_y_to_z(q)
            p_e.append(p)
            q_e.append(q)
        P.append(np.array(p_e))
        Q.append(np.array(q_e))
        V.append(np.array(v_e))
    fps = stage.GetFramesPerSecond() or 24.0
    return InstanceSample((codes - codes[0]) / fps, np.concatenate(P, axis=1), np.concatenate(Q, axis=1),
                          np.concatenate(V, axis=1), np.concatenate(S))
