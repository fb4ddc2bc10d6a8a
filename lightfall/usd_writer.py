"""Streamed ``UsdGeom.PointInstancer`` output (SPEC section 9). The only module that imports pxr.

:class:`InstancerWriter` writes one PointInstancer per emitter at ``/World/<emitter>``, its
prototypes under ``/World/<emitter>/Prototypes``, and one time sample per frame of

- ``positions`` (point3f[], stage units), ``velocities`` (vector3f[], units/s), at the same times;
- ``orientations`` (quath[]) and ``orientationsf`` (quatf[], which readers prefer), unit;
- ``angularVelocities`` (vector3f[], degrees/s, in the instancer's space);
- ``invisibleIds`` (int64[]: the ids of bodies not yet released);
- ``extent`` (float3[2]): what ``UsdGeomPointInstancer.ComputeExtentAtTime`` gives: the
  union over visible instances of each prototype's box under the instance transform (over all
  instances while none is visible yet).

What does not change over time is authored once, as default values: ``ids`` (int64, the body
ids of the scene), ``protoIndices``, ``scales`` (each body's (length, chord, thickness) over
metres per unit; the built-in prototypes are unit-sized, see :mod:`lightfall.prototypes`) and
``primvars:displayColor`` (color3f[], ``vertex`` interpolation: one colour per instance, the
PointInstancer rule for per-instance primvars). ``time_sample_constants=True`` also writes
them at every frame, for readers that want every attribute sampled.

Axes and units. The simulator is z-up in metres (SPEC section 1). For ``up_axis="Y"`` every
point and vector (x, y, z) is written as (x, z, -y), a rotation of -90 degrees about x, and
every orientation q as c * q with c that rotation, so instances look the same as in the z-up
frame; positions, velocities and scales are divided by ``meters_per_unit``. Stage metadata:
``upAxis``, ``metersPerUnit``, ``timeCodesPerSecond`` = ``framesPerSecond`` = fps,
``startTimeCode``, ``endTimeCode``, ``defaultPrim`` = World.

Streaming and safety. The layer is created (``Sdf.Layer.CreateNew``) on a temporary file
beside the output, ``.<name>.<pid>-<random>.tmp<suffix>``; frames are authored with
``Sdf.Layer.SetTimeSample`` inside ``Sdf.ChangeBlock`` from ``Vt.*Array.FromNumpy`` arrays.
For crate (``usdc``) the layer is saved whenever about ``save_every_bytes`` of new samples
have accumulated: crate saves are incremental (only new data is appended) and saved samples
are no longer held in memory, so memory stays flat however many frames are written. Text
(``usda``) layers cannot be appended to: they are held in memory and written at ``close()``.
``close()`` saves and renames the temporary file onto the output path (``os.replace``, atomic);
an exception inside the ``with`` block, ``abort()``, or a writer that is garbage-collected
unclosed removes the temporary file, so the output path never holds a partial file and a file
already there is left untouched.
"""

from __future__ import annotations

import math
import os
import secrets
import weakref
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from pxr import Gf, Kind, Sdf, Usd, UsdGeom, Vt

from lightfall.errors import LightfallError
from lightfall.prototypes import AssetPrototype, ProtoMesh, emitter_prototypes

FORMATS = ("usdc", "usda")
#: Default amount of new sample data (bytes) after which a crate layer is saved.
SAVE_EVERY_BYTES = 256 << 20

_S = math.sqrt(0.5)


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


def _output_format(path: Path, fmt: str | None) -> str:
    suffix = path.suffix.lower()
    if suffix not in (".usd", ".usda", ".usdc"):
        raise LightfallError(f"output: {str(path)!r} does not end in .usdc, .usda or .usd")
    if fmt is None:
        return "usda" if suffix == ".usda" else "usdc"
    if fmt not in FORMATS:
        raise LightfallError(f"format: {fmt!r} is not allowed; allowed: {', '.join(FORMATS)}")
    if suffix != ".usd" and suffix[1:] != fmt:
        raise LightfallError(f"format: {fmt!r} does not match the output file {str(path)!r}; "
                             f"use a .{fmt} or .usd file name")
    return fmt


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


def _z_to_y(v: np.ndarray) -> np.ndarray:
    """Points/vectors (N, 3) from z-up to Y-up: (x, y, z) -> (x, z, -y)."""
    out = np.empty_like(v)
    out[:, 0] = v[:, 0]
    out[:, 1] = v[:, 2]
    np.subtract(0, v[:, 1], out=out[:, 2])  # 0 - y: no negative zeros in the file
    return out


def _quat_z_to_y(q: np.ndarray) -> np.ndarray:
    """Orientations (N, 4) xyzw from z-up to Y-up: c * q, c = -90 degrees about x."""
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    out = np.empty_like(q)
    np.subtract(x, w, out=out[:, 0])
    np.add(y, z, out=out[:, 1])
    np.subtract(z, y, out=out[:, 2])
    np.add(w, x, out=out[:, 3])
    out *= q.dtype.type(_S)
    return out


def _unit_quats(q: np.ndarray) -> np.ndarray:
    """Normalised xyzw quaternions (same float dtype); zero ones become the identity."""
    n2 = np.einsum("ij,ij->i", q, q)
    bad = ~(n2 > 1e-24)
    if np.any(bad):
        q = q.copy()
        q[bad] = (0.0, 0.0, 0.0, 1.0)
        n2[bad] = 1.0
    return q * (1.0 / np.sqrt(n2))[:, None].astype(q.dtype)


def instance_extent(positions: np.ndarray, orientations: np.ndarray, scales: np.ndarray,
                    proto_indices: np.ndarray, proto_lo: np.ndarray, proto_hi: np.ndarray,
                    chunk: int = 1 << 18) -> np.ndarray | None:
    """The axis-aligned box [[min], [max]] (float64 (2, 3)) of every instance's prototype box
    (``proto_lo``/``proto_hi`` (P, 3)) under scale, rotation (xyzw unit quaternions) and
    translation, as ``UsdGeomPointInstancer.ComputeExtentAtTime`` computes it (here in float32
    arithmetic: equal to it within float32 rounding); None if there are no instances."""
    n = len(positions)
    if n == 0:
        return None
    lo_all = np.full(3, np.inf)
    hi_all = np.full(3, -np.inf)
    pc = (0.5 * (proto_lo + proto_hi)).astype(np.float32)
    ph = (0.5 * (proto_hi - proto_lo)).astype(np.float32)
    centred = not np.any(pc)
    single = len(pc) == 1
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        q = orientations[a:b]
        x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        s = scales[a:b]
        h = np.abs(s) * (ph[0] if single else ph[proto_indices[a:b]])
        c = None if centred else s * (pc[0] if single else pc[proto_indices[a:b]])
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz = x * y, x * z, y * z
        wx, wy, wz = w * x, w * y, w * z
        rows = (
            (1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)),
            (2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)),
            (2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)),
        )
        p = positions[a:b]
        for i, r in enumerate(rows):
            half = np.abs(r[0]) * h[:, 0]
            half += np.abs(r[1]) * h[:, 1]
            if np.any(h[:, 2]):
                half += np.abs(r[2]) * h[:, 2]
            centre = p[:, i]
            if c is not None:
                centre = centre + r[0] * c[:, 0] + r[1] * c[:, 1] + r[2] * c[:, 2]
            lo_all[i] = min(lo_all[i], float(np.min(centre - half)))
            hi_all[i] = max(hi_all[i], float(np.max(centre + half)))
    return np.stack([lo_all, hi_all])


def _primvar_type(arr: np.ndarray):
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


class _Instancer:
    """Per-emitter bookkeeping of the writer."""

    def __init__(self, spec: EmitterSpec, start: int, ids: np.ndarray, scales: np.ndarray,
                 proto_indices: np.ndarray, colors: np.ndarray | None, path: Sdf.Path):
        self.spec = spec
        self.start = start
        self.stop = start + spec.count
        self.ids = ids
        self.scales = scales  # stage units
        self.proto_indices = proto_indices
        self.colors = colors
        self.path = path
        self.proto_lo: np.ndarray | None = None
        self.proto_hi: np.ndarray | None = None

    def attr(self, name: str) -> Sdf.Path:
        return self.path.AppendProperty(name)


class InstancerWriter:
    """Writes frames of all bodies to one USD file, one PointInstancer per emitter.

    ``emitters`` are :class:`EmitterSpec` (or tuples of its fields in order) whose counts add up
    to the N bodies of each :meth:`write_frame`, in order (emitter e owns a contiguous range).
    Use as a context manager: a clean exit calls :meth:`close`, an exception :meth:`abort`."""

    def __init__(self, path: str | Path, *, emitters: Sequence[EmitterSpec], fps: float, start_frame: int,
                 end_frame: int, up_axis: str = "Y", meters_per_unit: float = 1.0, format: str | None = None,
                 save_every_bytes: int = SAVE_EVERY_BYTES, time_sample_constants: bool = False,
                 metadata: dict | None = None):
        self.path = Path(path)
        self.format = _output_format(self.path, format)
        if up_axis not in ("Y", "Z"):
            raise LightfallError(f"up_axis: {up_axis!r} is not allowed; allowed: Y, Z")
        if not (math.isfinite(fps) and fps > 0):
            raise LightfallError(f"fps: {fps!r} must be > 0")
        if not (math.isfinite(meters_per_unit) and meters_per_unit > 0):
            raise LightfallError(f"meters_per_unit: {meters_per_unit!r} must be > 0")
        if int(end_frame) < int(start_frame):
            raise ValueError(f"end_frame {end_frame} must be >= start_frame {start_frame}")
        specs = [e if isinstance(e, EmitterSpec) else EmitterSpec(*e) for e in emitters]
        if not specs:
            raise ValueError("at least one emitter is required")
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise ValueError(f"emitter names must be unique: {names}")
        if self.path.is_dir():
            raise LightfallError(f"output: {str(self.path)!r} is a directory; a .usdc/.usda file path is required")
        self.fps = float(fps)
        self.start_frame = int(start_frame)
        self.end_frame = int(end_frame)
        self.up_axis = up_axis
        self.meters_per_unit = float(meters_per_unit)
        self.time_sample_constants = bool(time_sample_constants)
        self.save_every_bytes = int(save_every_bytes)
        self.frames_written = 0
        self.saves = 0
        self._last_frame: float | None = None
        self._pending = 0
        self._closed = False
        self._layer = None

        parent = self.path.parent if str(self.path.parent) else Path(".")
        parent.mkdir(parents=True, exist_ok=True)
        tmp = parent / f".{self.path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp{self.path.suffix}"
        self.temp_path = tmp
        self._finalizer = weakref.finalize(self, _remove, str(tmp))
        try:
            self._layer = Sdf.Layer.CreateNew(str(tmp), {"format": self.format})
            if self._layer is None:
                raise LightfallError(f"output: cannot create {str(tmp)!r}")
            self._build(specs, metadata or {})
        except BaseException:
            self.abort()
            raise

    # ------------------------------------------------------------------------------------------
    # construction

    @classmethod
    def from_scene(cls, path: str | Path, scene, population, *, format: str | None = None,
                   start_frame: int | None = None, end_frame: int | None = None, **kwargs) -> "InstancerWriter":
        """A writer for every body of ``scene`` (``population`` from ``sample_population(scene)``,
        all ids in order); frames default to the scene's start_frame .. end_frame."""
        if population.count != scene.total_count or not np.array_equal(
                population.ids, np.arange(scene.total_count)):
            raise ValueError("population must hold every body of the scene, in id order")
        path = Path(path)
        if format is None and path.suffix.lower() == ".usd":
            format = scene.output.format
        scales = population.scales
        specs = []
        for k, e in enumerate(scene.emitters):
            a, b = scene.emitter_offsets[k], scene.emitter_offsets[k + 1]
            specs.append(EmitterSpec(e.name, emitter_prototypes(e), e.count, population.color[a:b],
                                     population.proto_index[a:b], scales[a:b], population.ids[a:b]))
        from lightfall import __version__

        meta = {"lightfall:version": __version__, "lightfall:scene": scene.name, "lightfall:seed": int(scene.seed),
                "lightfall:source": str(scene.source)}
        meta.update(kwargs.pop("metadata", None) or {})
        return cls(path, emitters=specs, fps=scene.fps,
                   start_frame=scene.start_frame if start_frame is None else start_frame,
                   end_frame=scene.end_frame if end_frame is None else end_frame, up_axis=scene.up_axis,
                   meters_per_unit=scene.meters_per_unit, format=format, metadata=meta, **kwargs)

    def _build(self, specs: list[EmitterSpec], metadata: dict) -> None:
        stage = Usd.Stage.Open(self._layer)
        stage.SetStartTimeCode(self.start_frame)
        stage.SetEndTimeCode(self.end_frame)
        stage.SetTimeCodesPerSecond(self.fps)
        stage.SetFramesPerSecond(self.fps)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y if self.up_axis == "Y" else UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, self.meters_per_unit)
        world = UsdGeom.Xform.Define(stage, "/World")
        Usd.ModelAPI(world.GetPrim()).SetKind(Kind.Tokens.assembly)
        stage.SetDefaultPrim(world.GetPrim())
        self._layer.documentation = "Falling lightweight bodies written by lightfall (Xie & Miyata 2013)."
        if metadata:
            self._layer.customLayerData = {str(k): v for k, v in metadata.items()}

        self._instancers: list[_Instancer] = []
        start = 0
        out_dir = self.path.parent.resolve()
        for spec in specs:
            n = int(spec.count)
            if n < 1:
                raise ValueError(f"emitter {spec.name!r}: count must be >= 1")
            if not spec.prototypes:
                raise ValueError(f"emitter {spec.name!r}: no prototypes")
            ids = (np.arange(start, start + n, dtype=np.int64) if spec.ids is None
                   else np.ascontiguousarray(spec.ids, dtype=np.int64))
            pidx = (np.zeros(n, dtype=np.int32) if spec.proto_indices is None
                    else np.ascontiguousarray(spec.proto_indices, dtype=np.int32))
            scales = (np.ones((n, 3)) if spec.scales is None else np.asarray(spec.scales, dtype=np.float64))
            scales = np.ascontiguousarray(scales / self.meters_per_unit, dtype=np.float32)
            colors = None if spec.colors is None else np.ascontiguousarray(spec.colors, dtype=np.float32)
            for what, arr, shape in (("ids", ids, (n,)), ("proto_indices", pidx, (n,)), ("scales", scales, (n, 3)),
                                     ("colors", colors, (n, 3))):
                if arr is not None and arr.shape != shape:
                    raise ValueError(f"emitter {spec.name!r}: {what} has shape {arr.shape}, expected {shape}")
            if pidx.size and (pidx.min() < 0 or pidx.max() >= len(spec.prototypes)):
                raise ValueError(f"emitter {spec.name!r}: proto indices must be in 0 .. {len(spec.prototypes) - 1}")

            path = Sdf.Path("/World").AppendChild(spec.name)
            inst = UsdGeom.PointInstancer.Define(stage, path)
            Usd.ModelAPI(inst.GetPrim()).SetKind(Kind.Tokens.group)
            protos = UsdGeom.Scope.Define(stage, path.AppendChild("Prototypes"))
            Usd.ModelAPI(protos.GetPrim()).SetKind(Kind.Tokens.group)
            rel = inst.CreatePrototypesRel()
            proto_paths = []
            for proto in spec.prototypes:
                ppath = protos.GetPath().AppendChild(proto.name)
                if isinstance(proto, ProtoMesh):
                    self._define_mesh(stage, ppath, proto)
                else:
                    self._define_asset(stage, ppath, proto, out_dir)
                rel.AddTarget(ppath)
                proto_paths.append(ppath)

            rec = _Instancer(spec, start, ids, scales, pidx, colors, path)
            inst.CreateIdsAttr(Vt.Int64Array.FromNumpy(ids))
            inst.CreateProtoIndicesAttr(Vt.IntArray.FromNumpy(pidx))
            inst.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(scales))
            pv = UsdGeom.PrimvarsAPI(inst.GetPrim())
            if colors is not None:
                pv.CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray, UsdGeom.Tokens.vertex).Set(
                    Vt.Vec3fArray.FromNumpy(colors))
            for pname, parr in spec.primvars.items():
                parr = np.asarray(parr)
                if len(parr) != n:
                    raise ValueError(f"emitter {spec.name!r}: primvar {pname!r} has {len(parr)} rows, expected {n}")
                tname, vt, dt = _primvar_type(parr)
                pv.CreatePrimvar(pname, tname, UsdGeom.Tokens.vertex).Set(vt.FromNumpy(np.ascontiguousarray(parr, dt)))
            for create in (inst.CreatePositionsAttr, inst.CreateOrientationsAttr, inst.CreateOrientationsfAttr,
                           inst.CreateVelocitiesAttr, inst.CreateAngularVelocitiesAttr, inst.CreateInvisibleIdsAttr,
                           inst.CreateExtentAttr):
                create()

            # prototype boxes, as ComputeExtentAtTime sees them (untransformed bound, then the
            # prototype's own transform, which for our prims is at most a scale)
            cache = UsdGeom.BBoxCache(Usd.TimeCode.EarliestTime(),
                                      [UsdGeom.Tokens.default_, UsdGeom.Tokens.proxy, UsdGeom.Tokens.render])
            lo, hi = [], []
            for proto, ppath in zip(spec.prototypes, proto_paths):
                rng = cache.ComputeUntransformedBound(stage.GetPrimAtPath(ppath)).ComputeAlignedRange()
                if rng.IsEmpty():
                    raise LightfallError(f"emitter {spec.name!r}: prototype {ppath} has no geometry (empty bounds)")
                ps = np.asarray(proto.scale if isinstance(proto, AssetPrototype) else (1.0, 1.0, 1.0))
                a_, b_ = np.asarray(rng.GetMin()) * ps, np.asarray(rng.GetMax()) * ps
                lo.append(np.minimum(a_, b_))
                hi.append(np.maximum(a_, b_))
            rec.proto_lo, rec.proto_hi = np.array(lo), np.array(hi)
            self._instancers.append(rec)
            start += n
        self.count = start
        del stage  # the layer is authored directly from now on
        if self.format == "usdc":
            self._save()

    @staticmethod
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

    @staticmethod
    def _define_asset(stage, path: Sdf.Path, proto: AssetPrototype, out_dir: Path) -> None:
        xf = UsdGeom.Xform.Define(stage, path)
        asset = Path(proto.asset).resolve()
        try:
            rel = os.path.relpath(asset, out_dir)
            ref = rel if rel.startswith("..") else f"./{rel}"
        except ValueError:  # another drive
            ref = str(asset)
        ref = ref.replace(os.sep, "/")
        if proto.prim:
            xf.GetPrim().GetReferences().AddReference(ref, Sdf.Path(proto.prim))
        else:
            xf.GetPrim().GetReferences().AddReference(ref)
        if tuple(proto.scale) != (1.0, 1.0, 1.0):
            xf.AddScaleOp().Set(Gf.Vec3f(*[float(s) for s in proto.scale]))

    # ------------------------------------------------------------------------------------------
    # frames

    def _vec(self, v, name: str, frame) -> np.ndarray:
        a = np.asarray(v, dtype=np.float32)
        if a.shape != (self.count, 3):
            raise ValueError(f"frame {frame}: {name} has shape {a.shape}, expected ({self.count}, 3)")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frame {frame}: {name} contains non-finite values")
        return a

    def write_frame(self, frame: int, positions, orientations, velocities, angular_velocities, released) -> None:
        """Author the samples of one frame at time code ``frame`` (start_frame .. end_frame,
        increasing) for all N bodies: positions (N, 3) m, orientations (N, 4) xyzw unit
        quaternions, velocities (N, 3) m/s and angular velocities (N, 3) rad/s, all in the
        simulator's z-up frame; released (N,) bool (False: hidden, listed in invisibleIds)."""
        if self._closed:
            raise ValueError("write_frame on a closed writer")
        t = float(frame)
        if not (self.start_frame <= t <= self.end_frame):
            raise ValueError(f"frame {frame} is outside {self.start_frame} .. {self.end_frame}")
        if self._last_frame is not None and not t > self._last_frame:
            raise ValueError(f"frame {frame} is not after the previous frame {self._last_frame:g}")
        pos = self._vec(positions, "positions", frame)
        vel = self._vec(velocities, "velocities", frame)
        ang = self._vec(angular_velocities, "angular_velocities", frame)
        q = np.asarray(orientations, dtype=np.float32)
        if q.shape != (self.count, 4) or not np.all(np.isfinite(q)):
            raise ValueError(f"frame {frame}: orientations must be finite, shape ({self.count}, 4); got {q.shape}")
        rel = np.asarray(released, dtype=bool)
        if rel.shape != (self.count,):
            raise ValueError(f"frame {frame}: released has shape {rel.shape}, expected ({self.count},)")
        q = _unit_quats(q)
        if self.up_axis == "Y":
            pos, vel, ang, q = _z_to_y(pos), _z_to_y(vel), _z_to_y(ang), _quat_z_to_y(q)
        k = np.float32(1.0 / self.meters_per_unit)
        pos32 = np.ascontiguousarray(pos * k if self.meters_per_unit != 1.0 else pos)
        vel32 = np.ascontiguousarray(vel * k if self.meters_per_unit != 1.0 else vel)
        ang32 = np.ascontiguousarray(ang * np.float32(180.0 / math.pi))
        qf = np.ascontiguousarray(q)
        qh = qf.astype(np.float16)

        layer = self._layer
        nbytes = 0
        with Sdf.ChangeBlock():
            for r in self._instancers:
                a, b = r.start, r.stop
                vis = rel[a:b]
                if vis.all() or not vis.any():  # all visible, or none yet: every instance
                    ext = instance_extent(pos32[a:b], qf[a:b], r.scales, r.proto_indices, r.proto_lo, r.proto_hi)
                else:
                    ext = instance_extent(pos32[a:b][vis], qf[a:b][vis], r.scales[vis], r.proto_indices[vis],
                                          r.proto_lo, r.proto_hi)
                invisible = np.ascontiguousarray(r.ids[~vis])
                layer.SetTimeSample(r.attr("positions"), t, Vt.Vec3fArray.FromNumpy(pos32[a:b]))
                layer.SetTimeSample(r.attr("velocities"), t, Vt.Vec3fArray.FromNumpy(vel32[a:b]))
                layer.SetTimeSample(r.attr("orientationsf"), t, Vt.QuatfArray.FromNumpy(qf[a:b]))
                layer.SetTimeSample(r.attr("orientations"), t, Vt.QuathArray.FromNumpy(qh[a:b]))
                layer.SetTimeSample(r.attr("angularVelocities"), t, Vt.Vec3fArray.FromNumpy(ang32[a:b]))
                layer.SetTimeSample(r.attr("invisibleIds"), t, Vt.Int64Array.FromNumpy(invisible))
                layer.SetTimeSample(r.attr("extent"), t, Vt.Vec3fArray.FromNumpy(ext.astype(np.float32)))
                nbytes += (b - a) * (12 + 12 + 16 + 8 + 12) + invisible.nbytes + 24
                if self.time_sample_constants:
                    layer.SetTimeSample(r.attr("ids"), t, Vt.Int64Array.FromNumpy(r.ids))
                    layer.SetTimeSample(r.attr("protoIndices"), t, Vt.IntArray.FromNumpy(r.proto_indices))
                    layer.SetTimeSample(r.attr("scales"), t, Vt.Vec3fArray.FromNumpy(r.scales))
                    if r.colors is not None:
                        layer.SetTimeSample(r.attr("primvars:displayColor"), t, Vt.Vec3fArray.FromNumpy(r.colors))
                    nbytes += (b - a) * (8 + 4 + 12 + 12)
        self._last_frame = t
        self.frames_written += 1
        self._pending += nbytes
        if self.format == "usdc" and self._pending >= self.save_every_bytes:
            self._save()

    def _save(self) -> None:
        if not self._layer.Save():
            raise LightfallError(f"output: could not write {str(self.temp_path)!r}")
        self._pending = 0
        self.saves += 1

    @property
    def bytes_on_disk(self) -> int:
        """Size of the file written so far (the temporary file until close, then the output)."""
        p = self.path if self._closed else self.temp_path
        try:
            return p.stat().st_size
        except OSError:
            return 0

    # ------------------------------------------------------------------------------------------
    # ending

    def close(self) -> Path:
        """Save and move the file onto the output path; returns it. On failure nothing is left
        at the output path (an existing file there is untouched) and the error is re-raised."""
        if self._closed:
            return self.path
        try:
            self._save()
            self._layer = None  # release the layer (and the crate file) before the rename
            os.replace(self.temp_path, self.path)
        except BaseException:
            self.abort()
            raise
        self._closed = True
        self._finalizer.detach()
        return self.path

    def abort(self) -> None:
        """Discard everything written: the temporary file is removed, the output path untouched."""
        self._layer = None
        self._closed = True
        _remove(str(self.temp_path))
        self._finalizer.detach()

    def __enter__(self) -> "InstancerWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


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
