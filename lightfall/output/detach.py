"""The detach layers: for an emitter whose bodies are a source PointInstancer's instances (a
``usd`` region on a PointInstancer), a layer beside the output that hides on the source each
instance lightfall detached, from the first time code at which the output draws its body
(docs/design.md §13).

``<output stem>.<emitter>.detach.usda`` sublayers the source file by a path relative to itself
(the shot folder can move or go to another machine) and overrides the source instancer's
``invisibleIds`` with time samples:

- at every time code where the set changes: each sample time of the output (all its motion
  samples, read from the output itself) at which a body is first drawn, and each time sample
  of the source's own ``invisibleIds``; ``invisibleIds`` is an int64 array, so USD holds each
  value until the next sample: composed with the output, every instance is at every sample time
  either on the tree or falling, never both, never neither;
- each value is the source's own hidden ids at that time (kept: a dressed set may hide some
  instances already, also animated) plus the ids detached by then.

A client that imports an instancer as static unless its ``positions``, ``orientations``,
``scales`` or ``protoIndices`` vary in time (Blender 4.5: it reads ``invisibleIds`` only for an
animated point cloud) would draw every fallen leaf on the tree too; when the source's own
instancer has none of those sampled, the layer samples ``protoIndices`` at its first and last
time code with the source's own values (nothing changes, and every client re-reads the mask).

The layer has its own stage metadata, the source's ``defaultPrim``, ``upAxis`` and
``metersPerUnit`` and the output's time codes, so it opens, and composes, on its own. It is
written under a temporary name unique to the process and write (lightfall.output.files) and renamed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, Vt

from lightfall.errors import LightfallError
from lightfall.output import files
from lightfall.scene.schema import ID_STRIDE
from lightfall.shot.assets import unique_temp

#: Seconds a body's release may precede its sample time and still count as drawn there: the
#: writer's own test (lightfall.output.run.ShutterSampler: release_time <= max(t, 0) + 1e-9).
RELEASE_SLACK = 1e-9


def relative_asset_path(asset: Path, folder: Path) -> str:
    """``asset`` as an asset path relative to ``folder`` (``./x`` or ``../x``, forward slashes),
    or absolute where no relative path exists (another drive)."""
    asset = Path(asset).resolve()
    try:
        rel = os.path.relpath(asset, Path(folder).resolve())
    except ValueError:
        return asset.as_posix()
    rel = rel.replace(os.sep, "/")
    return rel if rel.startswith("..") else f"./{rel}"


def output_sample_times(output: Path, instancer: str) -> np.ndarray:
    """The time codes (float64, increasing) at which the output samples the instancer's
    ``positions``: its frames, and with motion samples each of a frame's shutter samples."""
    stage = Usd.Stage.Open(str(output), Usd.Stage.LoadNone)
    prim = stage.GetPrimAtPath(instancer) if stage else None
    if not prim:
        raise LightfallError(f"detach layer: {str(output)!r} has no instancer {instancer}")
    codes = np.asarray(UsdGeom.PointInstancer(prim).GetPositionsAttr().GetTimeSamples(), dtype=np.float64)
    if not len(codes):
        codes = np.array([stage.GetStartTimeCode()])
    return codes


def first_drawn(codes: np.ndarray, release_time: np.ndarray, *, start_frame: int, fps: float,
                hidden_before_release: bool) -> np.ndarray:
    """For each body, the first of the output's sample ``codes`` at which it is drawn (NaN if
    never): the first code for bodies drawn waiting ("wait"), else the first code at or after
    its release (the writer's test: release_time <= max((code - start) / fps, 0) + slack)."""
    release_time = np.asarray(release_time, dtype=np.float64)
    if not hidden_before_release:
        return np.full(len(release_time), codes[0])
    t = np.maximum((codes - start_frame) / fps, 0.0) + RELEASE_SLACK
    k = np.searchsorted(t, release_time, side="left")
    out = np.full(len(release_time), np.nan)
    shown = k < len(codes)
    out[shown] = codes[k[shown]]
    return out


def write_detach_layer(path: str | Path, source: str | Path, instancer: str, ids: np.ndarray, times: np.ndarray,
                       *, fps: float, start_frame: int, end_frame: int) -> Path:
    """Write ``path``: over the source file (sublayered by a relative path) the instancer
    ``instancer``'s ``invisibleIds``: the source's own hidden ids plus each of ``ids`` from its
    time code in ``times`` on (NaN: never); see the module docstring. Returns ``path``."""
    path = Path(path)
    source = Path(source).resolve()
    src_stage = Usd.Stage.Open(str(source), Usd.Stage.LoadNone)
    src = UsdGeom.PointInstancer(src_stage.GetPrimAtPath(instancer))
    own_attr = src.GetInvisibleIdsAttr()
    ids = np.asarray(ids, dtype=np.int64)
    times = np.asarray(times, dtype=np.float64)
    shown = ~np.isnan(times)
    ids, times = ids[shown], times[shown]
    order = np.lexsort((ids, times))
    ids, times = ids[order], times[order]
    own_times = [float(t) for t in own_attr.GetTimeSamples()]
    first = float(times[0]) if len(times) else float(start_frame)
    codes = sorted(set(np.unique(times).tolist()) | set(own_times) | {min(first, float(start_frame))})

    def own(t: float) -> np.ndarray:
        v = own_attr.Get(Usd.TimeCode(t)) if own_attr.HasAuthoredValue() else None
        return np.asarray(v if v is not None else [], dtype=np.int64)

    tmp = unique_temp(path)
    try:
        layer = Sdf.Layer.CreateNew(str(tmp))
        if layer is None:
            raise LightfallError(f"detach layer: cannot create {str(tmp)!r}")
        layer.subLayerPaths.append(relative_asset_path(source, path.parent))
        src_layer = src_stage.GetRootLayer()
        root = src_layer.defaultPrim or Sdf.Path(instancer).GetPrefixes()[0].name
        layer.defaultPrim = root
        layer.documentation = (f"Hides on {source.name} the instances of {instancer} that lightfall detached "
                               "(compose with the output).")
        stage = Usd.Stage.Open(layer)
        stage.SetStartTimeCode(start_frame)
        stage.SetEndTimeCode(end_frame)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.GetStageUpAxis(src_stage))
        UsdGeom.SetStageMetersPerUnit(stage, UsdGeom.GetStageMetersPerUnit(src_stage))
        over = UsdGeom.PointInstancer(stage.OverridePrim(instancer))
        attr = over.CreateInvisibleIdsAttr()
        k = 0
        for t in codes:
            while k < len(times) and times[k] <= t:
                k += 1
            hidden = np.unique(np.concatenate([own(t), ids[:k]]))
            attr.Set(Vt.Int64Array.FromNumpy(hidden), Usd.TimeCode(t))
        animated = any(a.ValueMightBeTimeVarying() for a in (src.GetPositionsAttr(), src.GetOrientationsAttr(),
                                                             src.GetScalesAttr(), src.GetProtoIndicesAttr()))
        if not animated:  # make every client re-read the mask at each time (Blender: a static import otherwise)
            proto = src.GetProtoIndicesAttr().Get()
            last = max(codes[-1], float(end_frame))
            for t in (codes[0], last if last > codes[0] else codes[0] + 1.0):
                over.CreateProtoIndicesAttr().Set(proto, Usd.TimeCode(t))
        if not layer.Save():
            raise LightfallError(f"detach layer: could not write {str(tmp)!r}")
        os.replace(tmp, path)
    except (Tf.ErrorException, OSError) as e:
        raise LightfallError(f"detach layer: writing {str(path)!r} failed ({files.failure_text(e)}); the output was "
                             "written, the source is not hidden where its bodies fall") from None
    finally:
        files.remove(str(tmp))
    return path


def write_detach_layers(scene, population, output) -> list[Path]:
    """For each emitter whose bodies are a source instancer's instances, the layer
    ``<output stem>.<emitter>.detach.usda`` beside the output (:func:`write_detach_layer`)
    that hides each instance on the source from the first sample time its body is drawn in the
    output (its release, or the first time code for bodies that wait drawn at their release
    pose). Returns the layers' paths."""
    output = Path(output)
    out = []
    for k, e in enumerate(scene.emitters):
        src = e.region.source if e.region.kind == "usd" else None
        if not getattr(src, "prototypes", None):
            continue
        rows = population.rows(k)
        codes = output_sample_times(output, str(Sdf.Path(scene.output.root).AppendChild(e.name)))
        times = first_drawn(codes, population.release_time[rows], start_frame=scene.start_frame, fps=scene.fps,
                            hidden_before_release=e.before_release == "hidden")
        local = population.ids[rows] - k * ID_STRIDE
        path = output.with_name(f"{output.stem}.{e.name}.detach.usda")
        out.append(write_detach_layer(path, src.asset, src.path, src.ids[local], times, fps=scene.fps,
                                      start_frame=scene.start_frame, end_frame=scene.end_frame))
    return out
