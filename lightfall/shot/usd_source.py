"""The user's USD assets read into lightfall's internal frame (metres, z up), and the override
layer that hides the instances that lightfall detaches from a source instancer.

- :func:`read_mesh`: a ``UsdGeom.Mesh``'s triangles in world space (the prim's local-to-world
  transform at a time code, the stage's ``metersPerUnit`` and ``upAxis`` honoured), with each
  triangle's source face; optionally only the faces of a ``GeomSubset`` or where a uniform /
  per-face primvar is non-zero. For terrains, colliders and emission from a surface.
- :func:`read_points`: a ``UsdGeom.Points`` prim's points in world space.
- :func:`read_instances`: a ``UsdGeom.PointInstancer``'s instances at a time code: world
  positions, orientations (xyzw, internal frame), scales, prototype indices, ids and the
  prototypes' prim paths.

Every problem is one :class:`~lightfall.errors.LightfallError` line naming the key, the value
and what is allowed (``name`` is the key path used in messages).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pxr import Usd, UsdGeom
from scipy.spatial.transform import Rotation

from lightfall.errors import LightfallError

#: Prim types each reader accepts.
MESH, POINTS, INSTANCER = "Mesh", "Points", "PointInstancer"


def open_prim(path: str | Path, prim: str | None, name: str, kinds: tuple[str, ...]) -> tuple[Usd.Stage, Usd.Prim]:
    """The stage of ``path`` and its prim ``prim`` (None: the default prim), which must be one
    of the types ``kinds``."""
    p = Path(path)
    if not p.is_file():
        raise LightfallError(f"{name}.asset: {str(path)!r} is not a readable file; a USD file is required")
    try:
        stage = Usd.Stage.Open(str(p), Usd.Stage.LoadAll)
    except Exception as e:  # pxr raises Tf.ErrorException with a multi-line text
        first = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise LightfallError(f"{name}.asset: {str(path)!r} cannot be opened as USD ({first.strip()})") from None
    if stage is None:
        raise LightfallError(f"{name}.asset: {str(path)!r} cannot be opened as USD")
    target = stage.GetPrimAtPath(prim) if prim else stage.GetDefaultPrim()
    allowed = " or ".join(kinds)
    if not target or not target.IsValid():
        what = repr(prim) if prim else "(the default prim)"
        raise LightfallError(f"{name}.prim: {what} is not a prim of {p.name}; the path of a {allowed} is required")
    if target.GetTypeName() not in kinds:
        raise LightfallError(f"{name}.prim: {str(target.GetPath())!r} is a {target.GetTypeName() or 'typeless prim'}, "
                             f"not a {allowed}")
    return stage, target


def stage_to_internal(stage: Usd.Stage) -> np.ndarray:
    """The 3 x 3 matrix taking the stage's points (its units, its up axis) to metres, z up."""
    m = float(UsdGeom.GetStageMetersPerUnit(stage))
    axes = np.eye(3)
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y:
        axes = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # (x, y, z)_Y -> (x, -z, y)
    return axes * m


def _world(prim: Usd.Prim, time) -> np.ndarray:
    """The prim's local-to-world 4 x 4 (row vectors, USD's convention) at ``time``."""
    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), dtype=np.float64)


def _to_internal(points: np.ndarray, world: np.ndarray, axes: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return (p @ world[:3, :3] + world[3, :3]) @ axes.T


@dataclass(frozen=True)
class SourceMesh:
    """A mesh's triangles in the internal frame."""

    #: Vertices (V, 3) float64, m, z up.
    vertices: np.ndarray
    #: Triangles (T, 3) int64, counter-clockwise seen from the side the mesh's normals face.
    triangles: np.ndarray
    #: Source face of each triangle (T,) int64.
    face: np.ndarray
    #: Vertex velocities (V, 3) float64, m/s, where the mesh moves at the time read, else None.
    velocity: np.ndarray | None = None
    #: Bodies it can give (None: any number) and what they are called in messages.
    count = None
    what = "faces"

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lowest and highest corner (m) of the triangles' vertices."""
        v = self.vertices[np.unique(self.triangles)]
        return v.min(axis=0), v.max(axis=0)


@dataclass(frozen=True)
class SourcePoints:
    """A Points prim's points in the internal frame."""

    #: Points (N, 3) float64, m, z up.
    points: np.ndarray
    #: Their velocities (N, 3) float64, m/s, where they move at the time read, else None.
    velocity: np.ndarray | None = None
    what = "points"

    @property
    def count(self) -> int:
        return len(self.points)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(axis=0), self.points.max(axis=0)


def read_mesh(path: str | Path, prim: str | None, name: str, *, time=Usd.TimeCode.Default(),
              subset: str | None = None, primvar: str | None = None) -> SourceMesh:
    """A ``UsdGeom.Mesh`` of ``path`` in the internal frame at ``time``: its polygons fanned into
    triangles (a leftHanded mesh's winding reversed, so that every triangle turns
    counter-clockwise about the mesh's own normals); only the faces of the ``GeomSubset``
    child named ``subset`` or where the uniform (per-face) primvar ``primvar`` is non-zero."""
    stage, target = open_prim(path, prim, name, (MESH,))
    mesh = UsdGeom.Mesh(target)
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    where = f"{name}.prim: {str(target.GetPath())!r}"
    if points is None or counts is None or indices is None or len(counts) == 0 or len(points) < 3:
        raise LightfallError(f"{where} has no faces; a mesh with at least one polygon is required")
    counts = np.asarray(counts, dtype=np.int64)
    indices = np.asarray(indices, dtype=np.int64)
    if np.any(counts < 3) or counts.sum() != len(indices) or indices.min() < 0 or indices.max() >= len(points):
        raise LightfallError(f"{where} has malformed faces (faceVertexCounts / faceVertexIndices do not match its "
                             f"{len(points)} points); a valid polygon mesh is required")
    keep = np.ones(len(counts), dtype=bool)
    if subset is not None:
        subsets = {s.GetPrim().GetName(): s for s in UsdGeom.Subset.GetAllGeomSubsets(UsdGeom.Imageable(target))}
        if subset not in subsets:
            have = ", ".join(sorted(subsets)) or "none"
            raise LightfallError(f"{name}.subset: {subset!r} is not a GeomSubset of {str(target.GetPath())!r}; "
                                 f"it has: {have}")
        keep[:] = False
        faces = np.asarray(subsets[subset].GetIndicesAttr().Get(time) or [], dtype=np.int64)
        keep[faces[(faces >= 0) & (faces < len(counts))]] = True
    if primvar is not None:
        pv = UsdGeom.PrimvarsAPI(target).GetPrimvar(primvar)
        if not pv or not pv.HasValue() or pv.GetInterpolation() != UsdGeom.Tokens.uniform:
            raise LightfallError(f"{name}.primvar: {primvar!r} is not a uniform (per-face) primvar of "
                                 f"{str(target.GetPath())!r}; a primvar with one value per face is required")
        values = np.asarray(pv.ComputeFlattened(time), dtype=np.float64).reshape(len(counts), -1)
        keep &= np.any(values != 0.0, axis=1)
    # fan each polygon: corners (start, start + k, start + k + 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    fans = counts - 2
    face = np.repeat(np.arange(len(counts)), fans)
    k = np.arange(fans.sum()) - np.repeat(np.cumsum(fans) - fans, fans)
    s = start[face]
    tri = np.stack([indices[s], indices[s + k + 1], indices[s + k + 2]], axis=1)
    if mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
        tri = tri[:, ::-1]
    rows = keep[face]
    tri, face = tri[rows], face[rows]
    if len(tri) == 0:
        raise LightfallError(f"{where} has no faces{' in the chosen subset / primvar' if not keep.all() else ''}; "
                             "a mesh with at least one polygon is required")
    verts = _to_internal(np.asarray(points), _world(target, time), stage_to_internal(stage))
    if np.linalg.det(_world(target, time)[:3, :3]) < 0:  # a mirroring transform turns the winding
        tri = tri[:, ::-1]
    return SourceMesh(verts, tri, face)


def read_points(path: str | Path, prim: str | None, name: str, *, time=Usd.TimeCode.Default()) -> np.ndarray:
    """A ``UsdGeom.Points`` prim's points (N, 3) in the internal frame (m, z up) at ``time``."""
    stage, target = open_prim(path, prim, name, (POINTS,))
    points = UsdGeom.Points(target).GetPointsAttr().Get(time)
    if points is None or len(points) == 0:
        raise LightfallError(f"{name}.prim: {str(target.GetPath())!r} has no points; at least one is required")
    return _to_internal(np.asarray(points), _world(target, time), stage_to_internal(stage))


@dataclass(frozen=True)
class SourceInstances:
    """A PointInstancer's instances at one time, internal frame."""

    #: The instancer's prim path in its file.
    path: str
    #: World positions (N, 3) float64, m, z up.
    position: np.ndarray
    #: World orientations (N, 4) float64, xyzw, unit (the instancer's and the axes' rotation applied).
    orientation: np.ndarray
    #: Scales (N, 3) float64 along the prototype's axes (the instancer's own scale and units folded in).
    scale: np.ndarray
    #: Prototype index (N,) int64 into :attr:`prototypes`.
    proto_index: np.ndarray
    #: Instance ids (N,) int64: the ``ids`` attribute, else the indices.
    ids: np.ndarray
    #: The prototypes' prim paths.
    prototypes: tuple[str, ...]
    #: The source file (absolute).
    asset: Path = Path()
    #: The source stage's up axis ("Y" or "Z") and metres per unit.
    up_axis: str = "Z"
    meters_per_unit: float = 1.0
    #: World velocities (N, 3) float64, m/s, where the instances move at the time read, else None.
    velocity: np.ndarray | None = None
    what = "instances"

    @property
    def count(self) -> int:
        return len(self.ids)

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.position.min(axis=0), self.position.max(axis=0)


def _quat_xyzw(m: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) xyzw of rotation matrices (N, 3, 3) acting on column vectors."""

    return Rotation.from_matrix(m).as_quat()


def _finite_rows(attr, time, n: int) -> np.ndarray | None:
    """Rows (indices) of the array attribute ``attr`` at ``time`` with a non-finite component,
    or None when it has no value."""
    v = attr.Get(time) if attr else None
    if v is None or len(v) == 0:
        return None
    a = np.asarray(v, dtype=np.float64).reshape(len(v), -1)[:n]
    return np.nonzero(~np.all(np.isfinite(a), axis=1))[0]


def read_instances(path: str | Path, prim: str | None, name: str, *, time=Usd.TimeCode.Default()) -> SourceInstances:
    """A ``UsdGeom.PointInstancer``'s instances at ``time`` in the internal frame: each
    instance's world pose (the instancer's local-to-world transform times the instance's own
    translate / orient / scale; ``ComputeInstanceTransformsAtTime``) split into position,
    rotation and scale (a shear-free transform), its prototype index and id.

    Instances the source hides at ``time`` (its ``invisibleIds``) are not bodies: they are not
    on the tree to fall from it (lightfall.output.detach keeps them hidden). A mirrored instance
    (a negative scale, or a mirroring instancer transform) is a rotation times a scale whose
    z (the prototype's normal axis) is negative. Non-finite instance data and a zero scale are
    refused, one line naming the attribute and the instance."""
    stage, target = open_prim(path, prim, name, (INSTANCER,))
    inst = UsdGeom.PointInstancer(target)
    protos = tuple(str(p) for p in inst.GetPrototypesRel().GetTargets())
    idx = inst.GetProtoIndicesAttr().Get(time)
    where = f"{name}.prim: {str(target.GetPath())!r}"
    if idx is None or len(idx) == 0 or not protos:
        raise LightfallError(f"{where} has no instances (protoIndices or prototypes empty); at least one is required")
    n = len(idx)
    ids_attr = inst.GetIdsAttr().Get(time)
    ids = np.asarray(ids_attr, dtype=np.int64) if ids_attr is not None and len(ids_attr) == n else np.arange(n)
    for attr in (inst.GetPositionsAttr(), inst.GetOrientationsfAttr(), inst.GetOrientationsAttr(),
                 inst.GetScalesAttr()):
        bad = _finite_rows(attr, time, n) if attr.HasAuthoredValue() else None
        if bad is not None and len(bad):
            raise LightfallError(f"{where}: {attr.GetName()} of instance id {int(ids[bad[0]])} (and {len(bad) - 1} "
                                 f"more) is not finite; finite instance data is required")
    xforms = inst.ComputeInstanceTransformsAtTime(time, time, UsdGeom.PointInstancer.IncludeProtoXform,
                                                  UsdGeom.PointInstancer.IgnoreMask)
    if not xforms or len(xforms) != n:
        raise LightfallError(f"{where}: its instance transforms cannot be computed (positions missing?); "
                             "positions and protoIndices of equal length are required")
    world = _world(target, time)
    axes = stage_to_internal(stage)
    m = np.array([np.array(x) for x in xforms], dtype=np.float64) @ world  # row-vector 4 x 4 each
    if not np.all(np.isfinite(m)):
        raise LightfallError(f"{where}: its transform (or a prototype's) is not finite; a finite transform is required")
    mask = np.asarray(inst.ComputeMaskAtTime(time) or [True] * n, dtype=bool)
    keep = np.nonzero(mask)[0]
    if len(keep) == 0:
        raise LightfallError(f"{where} hides all its {n} instances (invisibleIds); at least one shown is required")
    m = m[keep]
    lin = np.einsum("ij,njk->nik", axes, np.transpose(m[:, :3, :3], (0, 2, 1)))  # column-vector linear parts
    pos = m[:, 3, :3] @ axes.T
    scale = np.linalg.norm(lin, axis=1)  # column norms: the scale along each prototype axis
    zero = np.nonzero(~np.all(scale > 0, axis=1))[0]
    if len(zero):
        raise LightfallError(f"{where}: instance id {int(ids[keep[zero[0]]])} has a zero scale; a non-degenerate "
                             "instance transform is required")
    rot = lin / scale[:, None, :]
    mirrored = np.linalg.det(rot) < 0  # a reflection: its normal axis (z) takes the sign
    rot[mirrored, :, 2] *= -1.0
    scale[mirrored, 2] *= -1.0
    return SourceInstances(str(target.GetPath()), pos, _quat_xyzw(rot), scale,
                           np.asarray(idx, dtype=np.int64)[keep], ids[keep], protos, Path(path).resolve(),
                           str(UsdGeom.GetStageUpAxis(stage)).upper(), float(UsdGeom.GetStageMetersPerUnit(stage)))


def read_source(path: str | Path, prim: str | None, name: str, *, time=None, subset: str | None = None,
                primvar: str | None = None):
    """An emitter's source prim read at USD time code ``time`` (None: the earliest): a
    :class:`SourceMesh`, :class:`SourcePoints` or :class:`SourceInstances` by the prim's type."""
    _, target = open_prim(path, prim, name, (MESH, POINTS, INSTANCER))
    t = Usd.TimeCode.EarliestTime() if time is None else Usd.TimeCode(float(time))
    kind = target.GetTypeName()
    prim = str(target.GetPath())
    if kind != MESH and (subset is not None or primvar is not None):
        raise LightfallError(f"{name}.{'subset' if subset is not None else 'primvar'}: only used with a Mesh prim, not "
                             f"the {kind} {prim!r}")

    def read(at):
        if kind == MESH:
            return read_mesh(path, prim, name, time=at, subset=subset, primvar=primvar)
        if kind == POINTS:
            return SourcePoints(read_points(path, prim, name, time=at))
        return read_instances(path, prim, name, time=at)

    src = read(t)
    first = _first_motion_sample(target, kind)
    if first is None:
        return src
    # a moving source: its velocity at t, the difference over half a time code each way
    # (forward from the earliest time: the source read at its first sample)
    stage = target.GetStage()
    lo = first if t.IsEarliestTime() else float(t.GetValue()) - SOURCE_VELOCITY_STEP
    hi = lo + 2.0 * SOURCE_VELOCITY_STEP
    a, b = read(Usd.TimeCode(lo)), read(Usd.TimeCode(hi))
    field = {SourceMesh: "vertices", SourcePoints: "points", SourceInstances: "position"}[type(src)]
    pa, pb = getattr(a, field), getattr(b, field)
    if pa.shape != pb.shape:
        return src  # the topology changes: no velocity to follow
    return replace(src, velocity=(pb - pa) * (stage.GetTimeCodesPerSecond() / (hi - lo)))


#: Half the time codes over which a moving source's velocity is differenced.
SOURCE_VELOCITY_STEP = 0.5


def _first_motion_sample(prim: Usd.Prim, kind: str) -> float | None:
    """The first time code at which the source prim's points or instances, or a transform above
    them, are time-sampled; None for a source that does not move."""
    if kind == INSTANCER:
        inst = UsdGeom.PointInstancer(prim)
        attrs = [inst.GetPositionsAttr(), inst.GetOrientationsAttr()]
    else:
        attrs = [UsdGeom.PointBased(prim).GetPointsAttr()]
    p = prim
    while p and not p.IsPseudoRoot():
        if p.IsA(UsdGeom.Xformable) and UsdGeom.Xformable(p).TransformMightBeTimeVarying():
            attrs += UsdGeom.Xformable(p).GetOrderedXformOps()
        p = p.GetParent()
    samples = [float(x.GetTimeSamples()[0]) for x in attrs
               if x and (x.ValueMightBeTimeVarying() if hasattr(x, "ValueMightBeTimeVarying") else True)
               and x.GetTimeSamples()]
    return min(samples) if samples else None
