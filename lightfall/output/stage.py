"""The scene part of the output: stage metadata, one PointInstancer per emitter under the
output's root prim, its prototypes (with a ``UsdPreviewSurface`` material reading
``displayColor`` on the built-in ones) and its constant per-instance attributes
(docs/design.md §9, §12).

What does not change over time is authored once, as default values: ``ids`` (int64, the body
ids of the scene), ``protoIndices``, ``scales`` (each body's (length, chord, thickness) over
metres per unit; the built-in prototypes are unit-sized, see :mod:`lightfall.scene.prototypes`)
and ``primvars:displayColor`` (color3f[], ``vertex`` interpolation: one colour per instance,
the PointInstancer rule for per-instance primvars). Stage metadata: ``upAxis``,
``metersPerUnit``, ``timeCodesPerSecond`` = ``framesPerSecond`` = fps, ``startTimeCode``,
``endTimeCode``, ``defaultPrim`` = the root path's first prim (``World``; ``shot`` for a root
``/shot/fx/leaves``), so that the layer can be referenced or sublayered into a shot. The root
prim has the output's kind (``assembly`` by default), its ancestors ``group``, the instancers
and their prototype scopes ``group``. Each instancer also has ``lightfall:releaseTime``
(float[], s): when each body is released (a body waits at its release pose, visible or hidden,
until then).
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, UsdShade, Vt

from lightfall.errors import LightfallError
from lightfall.scene.prototypes import AssetPrototype, ProtoMesh

#: Vt array classes whose Python buffer is a view of the array's own storage (checked once each).
_BUFFER_IS_STORAGE: dict = {}


def vt_array(cls, a):
    """``cls.FromNumpy(a)`` (``cls`` a Vt array class, ``a`` an array of its element layout:
    float32 (n, 3) for Vec3fArray, float16 (n, 4) for QuathArray, int64 (n,) for Int64Array,
    ...), the same bytes, in one memory copy: FromNumpy converts scalar by scalar (about ten
    times slower at 10^6 bodies), while a new array's storage, uniquely owned until it is
    returned, is filled here through its buffer (read-only to Python, a view of that storage:
    checked once per class). Any other layout goes through FromNumpy."""
    a = np.ascontiguousarray(a)  # (held here: memmove reads it)
    if cls not in _BUFFER_IS_STORAGE:
        probe = cls(2)
        one, two = np.asarray(probe), np.asarray(probe)  # (both alive: a copy's memory is not reused)
        _BUFFER_IS_STORAGE[cls] = not one.flags.owndata and one.ctypes.data == two.ctypes.data
    out = cls(len(a))
    view = np.asarray(out)
    if not _BUFFER_IS_STORAGE[cls] or view.shape != a.shape or view.dtype != a.dtype:
        return cls.FromNumpy(a)
    if a.nbytes:
        ctypes.memmove(view.ctypes.data, a.ctypes.data, a.nbytes)
    return out


@dataclass(frozen=True)
class EmitterSpec:
    """One emitter's instancer: its prototypes and its constant per-body data."""

    #: Prim name (USD identifier): the instancer is ``/World/<name>``.
    name: str
    #: Prototypes in proto-index order.
    prototypes: Sequence[ProtoMesh | AssetPrototype]
    #: Number of bodies (instances).
    count: int
    #: Per-body display colour (float32 (n, 3)), or None for none.
    colors: np.ndarray | None = field(default=None, repr=False)
    #: Per-body prototype index (int32 (n,)), or None for all 0.
    proto_indices: np.ndarray | None = field(default=None, repr=False)
    #: Per-body size (float32 (n, 3), metres): the scale of the unit-size prototype along its
    #: x, y, z; None for 1 m.
    scales: np.ndarray | None = field(default=None, repr=False)
    #: Per-body ids (int64 (n,)); None for consecutive ids after the previous emitters'.
    ids: np.ndarray | None = field(default=None, repr=False)
    #: Extra constant per-instance primvars (name -> (n,) or (n, k) array), vertex interpolation.
    primvars: dict = field(default_factory=dict, repr=False)
    #: Per-body release time (float (n,), s), or None for 0.
    release_time: np.ndarray | None = field(default=None, repr=False)
    #: Whether bodies are hidden until released ("hidden") or wait visible at their release
    #: pose ("wait").
    before_release: str = "wait"
    #: The time-varying built-in primvars written (of "age", "landed", "primitive").
    frame_primvars: tuple = ()


class Instancer:
    """What the sample writers need of one emitter's instancer (plain numpy data: it is sent to
    the clip writer processes as it is)."""

    def __init__(self, name: str, start: int, ids: np.ndarray, scales: np.ndarray,
                 proto_indices: np.ndarray, colors: np.ndarray | None, proto_lo: np.ndarray,
                 proto_hi: np.ndarray, root: str = "/World", release_time: np.ndarray | None = None,
                 hidden_before_release: bool = False, frame_primvars: tuple = ()):
        self.name = name
        #: The root prim the instancer is under.
        self.root = root
        #: The emitter's bodies are rows start .. stop - 1 of a frame.
        self.start = start
        self.stop = start + len(ids)
        self.ids = ids
        #: (n, 3) float32, stage units.
        self.scales = scales
        self.proto_indices = proto_indices
        self.colors = colors
        #: The prototypes' boxes (P, 3), in their own units, as ComputeExtentAtTime sees them.
        self.proto_lo = proto_lo
        self.proto_hi = proto_hi
        #: Release times (n,) float32, s.
        self.release_time = (np.zeros(len(ids), np.float32) if release_time is None
                              else np.ascontiguousarray(release_time, dtype=np.float32))
        #: True: listed in invisibleIds until released; False: visible at the release pose.
        self.hidden_before_release = bool(hidden_before_release)
        #: The time-varying built-in primvars sampled each frame.
        self.frame_primvars = tuple(frame_primvars)

    @property
    def path(self) -> Sdf.Path:
        return Sdf.Path(self.root).AppendChild(self.name)

    def attr(self, name: str) -> Sdf.Path:
        return self.path.AppendProperty(name)


def build_stage(layer, specs: Sequence[EmitterSpec], *, fps: float, start_frame: int, end_frame: int,
                up_axis: str, meters_per_unit: float, metadata: dict, out_dir: Path,
                defaults: bool, root: str = "/World", kind: str = "assembly",
                accelerations: bool = False) -> list[Instancer]:
    """Author the stage metadata, ``/World`` and every emitter's PointInstancer with its
    prototypes and constants into ``layer``; the per-frame attributes are declared, not set.
    ``defaults=False`` leaves the constants without default values (they are then time-sampled
    in value clips, where a default here would hide them). Returns the instancers in order."""
    stage = Usd.Stage.Open(layer)
    stage.SetStartTimeCode(start_frame)
    stage.SetEndTimeCode(end_frame)
    stage.SetTimeCodesPerSecond(fps)
    stage.SetFramesPerSecond(fps)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if up_axis == "Y" else UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
    root_path = Sdf.Path(root)
    for p in root_path.GetPrefixes():
        xf = UsdGeom.Xform.Define(stage, p)
        Usd.ModelAPI(xf.GetPrim()).SetKind(kind if p == root_path else Kind.Tokens.group)
    stage.SetDefaultPrim(stage.GetPrimAtPath(root_path.GetPrefixes()[0]))
    layer.documentation = "Falling lightweight bodies written by lightfall (Xie & Miyata 2013)."
    if metadata:
        layer.customLayerData = {str(k): v for k, v in metadata.items()}

    instancers: list[Instancer] = []
    start = 0
    for spec in specs:
        n = int(spec.count)
        ids = (np.arange(start, start + n, dtype=np.int64) if spec.ids is None
               else np.ascontiguousarray(spec.ids, dtype=np.int64))
        pidx = (np.zeros(n, dtype=np.int32) if spec.proto_indices is None
                else np.ascontiguousarray(spec.proto_indices, dtype=np.int32))
        scales = (np.ones((n, 3)) if spec.scales is None else np.asarray(spec.scales, dtype=np.float64))
        scales = np.ascontiguousarray(scales / meters_per_unit, dtype=np.float32)
        colors = None if spec.colors is None else np.ascontiguousarray(spec.colors, dtype=np.float32)
        for what, arr, shape in (("ids", ids, (n,)), ("proto_indices", pidx, (n,)), ("scales", scales, (n, 3)),
                                 ("colors", colors, (n, 3))):
            if arr is not None and arr.shape != shape:
                raise ValueError(f"emitter {spec.name!r}: {what} has shape {arr.shape}, expected {shape}")
        if pidx.size and (pidx.min() < 0 or pidx.max() >= len(spec.prototypes)):
            raise ValueError(f"emitter {spec.name!r}: proto indices must be in 0 .. {len(spec.prototypes) - 1}")

        path = root_path.AppendChild(spec.name)
        inst = UsdGeom.PointInstancer.Define(stage, path)
        Usd.ModelAPI(inst.GetPrim()).SetKind(Kind.Tokens.group)
        protos = UsdGeom.Scope.Define(stage, path.AppendChild("Prototypes"))
        Usd.ModelAPI(protos.GetPrim()).SetKind(Kind.Tokens.group)
        rel = inst.CreatePrototypesRel()
        proto_paths = []
        for proto in spec.prototypes:
            ppath = protos.GetPath().AppendChild(proto.name)
            if isinstance(proto, ProtoMesh):
                _define_mesh(stage, ppath, proto)
                if colors is not None:
                    _bind_display_color_material(stage, ppath, root_path.AppendChild("Looks"))
            else:
                _define_asset(stage, ppath, proto, out_dir)
            rel.AddTarget(ppath)
            proto_paths.append(ppath)

        inst.CreateIdsAttr(vt_array(Vt.Int64Array, ids) if defaults else None)
        inst.CreateProtoIndicesAttr(vt_array(Vt.IntArray, pidx) if defaults else None)
        inst.CreateScalesAttr(vt_array(Vt.Vec3fArray, scales) if defaults else None)
        pv = UsdGeom.PrimvarsAPI(inst.GetPrim())
        if colors is not None:
            color = pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex)
            if defaults:
                color.Set(vt_array(Vt.Vec3fArray, colors))
        for pname, parr in spec.primvars.items():
            parr = np.asarray(parr)
            if len(parr) != n:
                raise ValueError(f"emitter {spec.name!r}: primvar {pname!r} has {len(parr)} rows, expected {n}")
            tname, vt, dt = _primvar_type(parr)
            pv.CreatePrimvar(pname, tname, UsdGeom.Tokens.vertex).Set(vt_array(vt, np.ascontiguousarray(parr, dt)))
        release = (np.zeros(n, np.float32) if spec.release_time is None
                   else np.ascontiguousarray(spec.release_time, dtype=np.float32))
        inst.GetPrim().CreateAttribute("lightfall:releaseTime", Sdf.ValueTypeNames.FloatArray, custom=True).Set(
            vt_array(Vt.FloatArray, release))
        for name in spec.frame_primvars:
            pv.CreatePrimvar(name, Sdf.ValueTypeNames.FloatArray if name == "age" else Sdf.ValueTypeNames.IntArray,
                             UsdGeom.Tokens.vertex)
        for create in (inst.CreatePositionsAttr, inst.CreateOrientationsAttr,
                       inst.CreateVelocitiesAttr, inst.CreateAngularVelocitiesAttr, inst.CreateInvisibleIdsAttr,
                       inst.CreateExtentAttr) + ((inst.CreateAccelerationsAttr,) if accelerations else ()):
            create()

        lo, hi = _prototype_boxes(stage, spec, proto_paths)
        instancers.append(Instancer(spec.name, start, ids, scales, pidx, colors, lo, hi, str(root_path), release,
                                    spec.before_release == "hidden", spec.frame_primvars))
        start += n
    return instancers


def _prototype_boxes(stage, spec: EmitterSpec, proto_paths: list) -> tuple[np.ndarray, np.ndarray]:
    """The prototypes' boxes (lo, hi: (P, 3)) as ComputeExtentAtTime sees them: the
    untransformed bound, then the prototype's own transform, which for our prims is at most a
    scale. A prototype without geometry (an asset with nothing to draw) is refused."""
    cache = UsdGeom.BBoxCache(Usd.TimeCode.EarliestTime(),
                              [UsdGeom.Tokens.default_, UsdGeom.Tokens.proxy, UsdGeom.Tokens.render])
    lo, hi = [], []
    for proto, ppath in zip(spec.prototypes, proto_paths):
        rng = cache.ComputeUntransformedBound(stage.GetPrimAtPath(ppath)).ComputeAlignedRange()
        if rng.IsEmpty():
            raise LightfallError(f"emitter {spec.name!r}: prototype {ppath} has no geometry (empty bounds)")
        ps = np.asarray(proto.scale if isinstance(proto, AssetPrototype) else (1.0, 1.0, 1.0))
        a, b = np.asarray(rng.GetMin()) * ps, np.asarray(rng.GetMax()) * ps
        lo.append(np.minimum(a, b))
        hi.append(np.maximum(a, b))
    return np.array(lo), np.array(hi)


def _define_mesh(stage, path: Sdf.Path, proto: ProtoMesh) -> None:
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(proto.points, np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(proto.face_vertex_counts, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.ascontiguousarray(proto.face_vertex_indices, np.int32)))
    mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(proto.extent))
    mesh.CreateDoubleSidedAttr(bool(proto.double_sided))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    if proto.normals is not None:
        mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(proto.normals, np.float32)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    if proto.st is not None:
        UsdGeom.PrimvarsAPI(mesh.GetPrim()).CreatePrimvar(
            "st", Sdf.ValueTypeNames.TexCoord2fArray, UsdGeom.Tokens.vertex).Set(
            Vt.Vec2fArray.FromNumpy(np.ascontiguousarray(proto.st, np.float32)))


def _bind_display_color_material(stage, mesh_path: Sdf.Path, looks: Sdf.Path) -> None:
    """Bind to the prototype mesh the ``UsdPreviewSurface`` material ``<root>/Looks/DisplayColor``
    (defined once) whose diffuse colour reads the ``displayColor`` primvar (a
    ``UsdPrimvarReader_float3``: the instancer's per-instance primvar reaches it)."""
    mpath = looks.AppendChild("DisplayColor")
    if stage.GetPrimAtPath(mpath):
        UsdShade.MaterialBindingAPI.Apply(stage.GetPrimAtPath(mesh_path)).Bind(UsdShade.Material.Get(stage, mpath))
        return
    UsdGeom.Scope.Define(stage, looks)
    material = UsdShade.Material.Define(stage, mpath)
    reader = UsdShade.Shader.Define(stage, mpath.AppendChild("displayColor"))
    reader.CreateIdAttr("UsdPrimvarReader_float3")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
    reader.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set(Gf.Vec3f(0.5, 0.5, 0.5))
    surface = UsdShade.Shader.Define(stage, mpath.AppendChild("PreviewSurface"))
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
        reader.ConnectableAPI(), "result", UsdShade.AttributeType.Output, Sdf.ValueTypeNames.Float3)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.6)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    prim = stage.GetPrimAtPath(mesh_path)
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def _define_asset(stage, path: Sdf.Path, proto: AssetPrototype, out_dir: Path) -> None:
    """An Xform referencing the asset by a path relative to the output's folder ``out_dir`` (so
    output and asset can move together), with the prototype's scale."""
    # a typeless prim: the referenced root gives the type (an Xform, or a Mesh itself); a root
    # that cannot hold a transform (a Scope, no type) becomes an Xform for the scale
    prim = stage.DefinePrim(path)
    asset = Path(proto.asset).resolve()
    try:
        rel = os.path.relpath(asset, out_dir)
        ref = rel if rel.startswith("..") else f"./{rel}"
    except ValueError:  # another drive
        ref = str(asset)
    ref = ref.replace(os.sep, "/")
    if proto.prim:
        prim.GetReferences().AddReference(ref, Sdf.Path(proto.prim))
    else:
        prim.GetReferences().AddReference(ref)
    if not prim.IsA(UsdGeom.Xformable):
        prim.SetTypeName("Xform")
    if tuple(proto.scale) != (1.0, 1.0, 1.0):
        UsdGeom.Xformable(prim).AddScaleOp().Set(Gf.Vec3f(*[float(s) for s in proto.scale]))


def _primvar_type(arr: np.ndarray):
    """(USD type name, Vt array type, numpy dtype) of an extra per-instance primvar."""
    if arr.ndim == 1:
        if np.issubdtype(arr.dtype, np.floating):
            return Sdf.ValueTypeNames.FloatArray, Vt.FloatArray, np.float32
        if arr.dtype == np.int64:
            return Sdf.ValueTypeNames.Int64Array, Vt.Int64Array, np.int64
        if np.issubdtype(arr.dtype, np.integer) or arr.dtype == np.bool_:
            return Sdf.ValueTypeNames.IntArray, Vt.IntArray, np.int32
    elif arr.ndim == 2 and np.issubdtype(arr.dtype, np.floating) and arr.shape[1] in (2, 3, 4):
        t = {2: (Sdf.ValueTypeNames.Float2Array, Vt.Vec2fArray), 3: (Sdf.ValueTypeNames.Float3Array, Vt.Vec3fArray),
             4: (Sdf.ValueTypeNames.Float4Array, Vt.Vec4fArray)}[arr.shape[1]]
        return t[0], t[1], np.float32
    raise ValueError(f"primvar arrays must be (n,) numbers or (n, 2..4) floats; got {arr.dtype} {arr.shape}")


def usd_version() -> str:
    """The version of the USD library that writes the output (usd-core), e.g. "0.25.11"."""
    return ".".join(map(str, Usd.GetVersion()))
